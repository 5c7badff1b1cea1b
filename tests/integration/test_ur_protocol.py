"""The UR driver against the UR simulator over real TCP sockets on loopback (RTDE, the secondary
interface, the dashboard), its faults, and a standard RTDE client (ur_rtde) against the simulator."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.base import ArmSpec, LinkState
from drivers.config import URArmDriverConfig
from drivers.ur import rtde
from drivers.ur.client import DashboardClient, RTDEClient
from drivers.ur.driver import URArmDriver
from simulators.ur import URSimulator
from simulators.ur_controller import URControllerModel

Q0 = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
EYE = tuple(tuple(row) for row in np.eye(4))


def arm_spec(rate: float = 500.0) -> ArmSpec:
    return ArmSpec("ur10", "ur10", rate, tuple(Q0), EYE, EYE, (3.0,) * 6)


@contextlib.asynccontextmanager
async def simulator(host: str, rate: float = 500.0, powered: bool = False):
    model = URControllerModel("ur10", Q0.copy(), rate, watchdog_s=1e9)
    sim = URSimulator(model, host, powered=powered)
    task = asyncio.create_task(sim.run())
    while not sim._servers:
        await asyncio.sleep(0.01)
    try:
        yield sim
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def samples(driver: URArmDriver, n: int, qd: np.ndarray | None = None):
    last = None
    for _ in range(n):
        last = await asyncio.wait_for(driver.next_sample(), 1.0)
        if qd is not None:
            driver.command_velocity(qd, 2.0)
    return last


async def test_connect_powers_up_streams_at_the_controller_rate_and_speedj_moves() -> None:
    async with simulator("127.0.0.11") as sim:
        assert sim.robot_mode == rtde.ROBOT_MODE_POWER_OFF
        driver = URArmDriver(arm_spec(), URArmDriverConfig(kind="ur", host="127.0.0.11"))
        await driver.connect()
        try:
            assert driver.link.state == LinkState.CONNECTED
            assert sim.robot_mode == rtde.ROBOT_MODE_RUNNING and sim.program is not None
            assert sim.program.watchdog_hz == pytest.approx(10.0)
            first = await samples(driver, 1)
            skipped = driver.link.skipped
            last = await samples(driver, 250, np.array([0.2, 0, 0, 0, 0, -0.1]))
            # every state is at least 2 ms of controller time (500 Hz), those a busy reader skipped
            # included; a simulator that woke late moved through the periods it missed (whole ones)
            states = 250 + driver.link.skipped - skipped
            elapsed = last.device_time_s - first.device_time_s
            assert elapsed >= states * 0.002 - 0.003
            assert elapsed / 0.002 == pytest.approx(round(elapsed / 0.002), abs=1e-6)
            np.testing.assert_allclose(last.qd, [0.2, 0, 0, 0, 0, -0.1], atol=1e-9)
            assert last.q[0] > Q0[0] + 0.05
            driver.stop(4.0)
            stopped = await samples(driver, 50)
            np.testing.assert_allclose(stopped.qd, 0.0, atol=1e-9)
            assert sim.outputs["output_int_register_0"] == 2  # speed stop is done
        finally:
            await driver.close()
        assert driver.link.state == LinkState.DISCONNECTED
        await asyncio.sleep(0.05)
        assert sim.program is None  # the driver stopped its program on close


async def test_socket_drop_mid_motion_watchdog_stops_the_arm_reconnect_keeps_it_still() -> None:
    async with simulator("127.0.0.12") as sim:
        config = URArmDriverConfig(kind="ur", host="127.0.0.12", reconnect_min_s=0.3)
        driver = URArmDriver(arm_spec(), config)
        await driver.connect()
        try:
            await samples(driver, 100, np.array([0.3, 0, 0, 0, 0, 0]))
            assert sim.controller.qd[0] == pytest.approx(0.3)
            for session in list(sim.sessions):
                session.writer.transport.abort()  # the cable is pulled
            await asyncio.sleep(0.25)
            # the controller's RTDE watchdog (10 Hz) stopped the program and the arm
            assert any("watchdog" in e for e in sim.events)
            assert np.all(sim.controller.qd == 0.0)
            assert driver.link.state in (LinkState.LOST, LinkState.RECONNECTING)
            for _ in range(100):
                if driver.link.state == LinkState.CONNECTED:
                    break
                await asyncio.sleep(0.05)
            assert driver.link.state == LinkState.CONNECTED and driver.reconnects >= 1
            # the fresh program holds no motion: nothing moves until the daemon commands it
            still = await samples(driver, 50)
            driver.stop(4.0)
            np.testing.assert_allclose(still.qd, 0.0, atol=1e-12)
            assert sim.inputs["input_int_register_0"] in (0, 15)
        finally:
            await driver.close()


async def test_a_quiet_daemon_gets_its_arm_stopped_by_the_driver_before_the_watchdog() -> None:
    async with simulator("127.0.0.17", powered=True) as sim:
        driver = URArmDriver(arm_spec(), URArmDriverConfig(kind="ur", host="127.0.0.17"))
        await driver.connect()
        try:
            await samples(driver, 100, np.array([0.2, 0, 0, 0, 0, 0]))
            assert sim.controller.qd[0] == pytest.approx(0.2)
            await samples(driver, 200)  # 0.4 s of states, no commands: the control task went quiet
            assert driver.idle_stops >= 1
            np.testing.assert_allclose(sim.controller.qd, 0.0, atol=1e-12)
            assert sim.program is not None  # stopped by a speed stop, not by the watchdog
            assert not any("watchdog:" in e for e in sim.events)
        finally:
            await driver.close()


async def test_a_program_stopped_on_the_controller_is_a_lost_link_not_a_silent_one() -> None:
    async with simulator("127.0.0.13", powered=True) as sim:
        driver = URArmDriver(arm_spec(), URArmDriverConfig(kind="ur", host="127.0.0.13", reconnect_min_s=0.2))
        await driver.connect()
        try:
            await samples(driver, 10)
            assert sim.dashboard("stop") == "Stopped"
            seen_uncontrollable = False
            for _ in range(200):
                sample = await asyncio.wait_for(driver.next_sample(), 2.0)
                seen_uncontrollable |= not sample.controllable
                if driver.link.state != LinkState.CONNECTED:
                    break
            assert driver.link.state in (LinkState.LOST, LinkState.RECONNECTING)
            assert "program stopped" in (driver.link.last_error or "")
            assert "safety normal" in (driver.link.last_error or "")  # not a protective stop
            assert seen_uncontrollable
            driver.command_velocity(np.full(6, 0.1), 1.0)  # no link: dropped, and counted
            assert driver.dropped_commands >= 1
        finally:
            await driver.close()


async def test_a_protective_stop_is_named_as_the_reason_the_link_was_lost() -> None:
    async with simulator("127.0.0.18", powered=True) as sim:
        driver = URArmDriver(arm_spec(), URArmDriverConfig(kind="ur", host="127.0.0.18", reconnect_min_s=5.0))
        await driver.connect()
        try:
            await samples(driver, 10)
            sim.controller.trigger_protective_stop("test")
            for _ in range(200):
                await asyncio.wait_for(driver.next_sample(), 2.0)
                if driver.link.state != LinkState.CONNECTED:
                    break
            assert driver.link.last_error == "control program stopped (protective stop)"
            assert any("stopped (protective stop)" in e for e in sim.events)
        finally:
            await driver.close()


async def test_the_dashboard_client_and_a_protective_stop() -> None:
    async with simulator("127.0.0.14") as sim:
        dashboard = DashboardClient("127.0.0.14")
        assert (await dashboard.connect()).startswith("Connected")
        assert await dashboard.robot_mode() == "POWER_OFF"
        await dashboard.power_up(timeout_s=5.0)
        assert await dashboard.robot_mode() == "RUNNING"
        sim.controller.trigger_protective_stop("test")
        await asyncio.sleep(0.01)
        assert await dashboard.safety_status() == "PROTECTIVE_STOP"
        await dashboard.unlock_protective_stop()
        assert await dashboard.safety_status() == "NORMAL"
        assert (await dashboard.command("get robot model")) == "UR10"
        assert (await dashboard.command("no such command")).startswith("could not understand")
        await dashboard.close()


async def test_rtde_setup_refusals_name_the_fields() -> None:
    async with simulator("127.0.0.15", powered=True):
        first, second = RTDEClient("127.0.0.15"), RTDEClient("127.0.0.15")
        await first.connect()
        await second.connect()
        try:
            with pytest.raises(ConnectionError, match="no_such_field: NOT_FOUND"):
                await first.handshake(["timestamp", "no_such_field"], 125.0, [])
            await first.close()
            first = RTDEClient("127.0.0.15")
            await first.connect()
            await first.handshake(["timestamp"], 125.0, [["input_int_register_0"]])
            # the register belongs to the first client now
            with pytest.raises(ConnectionError, match="input_int_register_0: IN_USE"):
                await second.handshake(["timestamp"], 125.0, [["input_int_register_0"]])
            states = await first.receive()
            assert set(states[0]) == {"timestamp"}
        finally:
            await first.close()
            await second.close()


def test_a_standard_rtde_client_works_against_the_simulator() -> None:
    """ur_rtde (the C++ client most UR labs use): its receive and control interfaces, speedJ,
    speedStop and stopScript, against `armm-sim ur` in a process of its own (ur_rtde holds the GIL
    while it blocks, so the simulator cannot share this process)."""
    rtde_receive = pytest.importorskip("rtde_receive")
    rtde_control = pytest.importorskip("rtde_control")
    host = "127.0.0.16"
    sim = subprocess.Popen([sys.executable, "-m", "simulators.cli", "ur", "--host", host, "--powered"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert sim.stdout is not None and "serving" in sim.stdout.readline()
        receive = rtde_receive.RTDEReceiveInterface(host)
        control = rtde_control.RTDEControlInterface(host)
        try:
            assert receive.getRobotMode() == 7 and receive.getSafetyMode() == 1
            np.testing.assert_allclose(receive.getActualQ(), Q0, atol=1e-9)
            assert control.speedJ([0.1, 0, 0, 0, 0, 0], 0.5, 0.002)
            time.sleep(0.5)
            assert receive.getActualQd()[0] == pytest.approx(0.1)
            assert control.speedStop()
            time.sleep(0.3)
            assert receive.getActualQd()[0] == pytest.approx(0.0)
            control.stopScript()
        finally:
            control.disconnect()
            receive.disconnect()
    finally:
        sim.terminate()
        sim.wait(5)
