"""The CiA 402 amplifier driver against the simulated coil drive over CANopen on python-can's
virtual bus: the current follows a ramp (never a step), faults and a silent drive end at 0 A and
are reported, shutdown ramps to 0 before it disables."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import numpy as np
import pytest

from drivers.base import LinkState
from drivers.cia402 import statemachine as sm
from drivers.cia402.driver import Cia402AmplifierDriver
from drivers.config import Cia402AmplifierDriverConfig
from simulators.amplifier import CoilDriveSimulator

CHANNELS = (f"test-coil-{k}" for k in itertools.count())


@contextlib.asynccontextmanager
async def drive(**sim):
    channel = next(CHANNELS)
    simulator = CoilDriveSimulator(channel=channel, **sim)
    simulator.start()
    driver = Cia402AmplifierDriver(Cia402AmplifierDriverConfig(kind="cia402", channel=channel))
    await driver.connect()
    try:
        yield driver, simulator
    finally:
        await driver.close()
        simulator.stop()


async def settle(driver: Cia402AmplifierDriver, predicate, timeout: float = 3.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate(driver.status()):
        assert asyncio.get_running_loop().time() < deadline, driver.status()
        await asyncio.sleep(0.01)


async def test_the_current_follows_a_ramp_at_the_slew_limit_never_a_step() -> None:
    async with drive() as (driver, simulator):
        assert driver.state == sm.State.OPERATION_ENABLED and driver.link.state == LinkState.CONNECTED
        assert simulator.mode == sm.CYCLIC_SYNCHRONOUS_TORQUE
        driver.set_current(4.0)
        await settle(driver, lambda s: abs(s.current_a - 4.0) < 0.05)
        history = np.array(simulator.history)
        targets = history[:, 1]
        # the setpoint the drive saw climbed by at most slew · cycle per exchange (10 A/s at 100 Hz)
        steps = np.diff(targets[targets > 0])
        assert steps.max() <= 10.0 / 100.0 + 0.015  # one ‰ of rounding at 15 A rated
        rise = history[(targets > 0) & (targets < 3.9)]
        assert rise[-1, 0] - rise[0, 0] > 0.3  # 4 A at 10 A/s: about 0.4 s, not an instant
        # the coil current tracked the ramp within the current loop's lag, and ended on the target
        assert np.max(np.abs(rise[:, 2] - rise[:, 1])) < 0.3
        assert abs(history[-1, 2] - 4.0) < 0.05
        driver.set_current(-2.0)
        await settle(driver, lambda s: abs(s.current_a + 2.0) < 0.05)
        with pytest.raises(ValueError, match=r"limit of 15\.0 A"):
            driver.set_current(20.0)


@pytest.mark.parametrize("fault", ["over_current", "over_temperature"])
async def test_a_drive_fault_ends_at_zero_amps_is_reported_and_current_does_not_come_back(fault: str) -> None:
    async with drive() as (driver, simulator):
        driver.set_current(3.0)
        await settle(driver, lambda s: s.current_a > 2.9)
        simulator.inject(fault)
        await settle(driver, lambda s: s.fault is not None and abs(s.current_a) < 1e-3)
        code = {"over_current": "0x2310", "over_temperature": "0x4210"}[fault]
        assert code in driver.status().fault and code in (driver.link.last_error or "")
        await asyncio.sleep(0.3)  # reset and re-enabled by the driver, at 0 A until asked again
        assert driver.state == sm.State.OPERATION_ENABLED
        assert driver.status().target_current_a == 0.0 and abs(simulator.current_a) < 1e-3
        assert driver.status().fault is not None  # still reported
        driver.set_current(1.0)  # asked again: ramps up, the fault report is cleared
        await settle(driver, lambda s: s.current_a > 0.95 and s.fault is None)


async def test_the_i2t_limit_trips_a_long_overcurrent() -> None:
    async with drive(continuous_current_a=2.0, i2t_limit_a2s=5.0) as (driver, _simulator):
        driver.set_current(6.0)  # (36 − 4) A² over 5 A²s: trips about 0.16 s after the ramp
        await settle(driver, lambda s: s.fault is not None, timeout=3.0)
        assert "over-temperature" in driver.status().fault
        await settle(driver, lambda s: abs(s.current_a) < 1e-3)


async def test_a_silent_drive_is_a_lost_link_at_zero_target_and_the_drive_cuts_its_own_output() -> None:
    async with drive() as (driver, simulator):
        driver.set_current(3.0)
        await settle(driver, lambda s: s.current_a > 2.9)
        simulator.silent = True  # the drive stops answering
        await settle(driver, lambda s: s.target_current_a == 0.0 and s.fault is not None)
        assert driver.link.state == LinkState.LOST and "not answering" in driver.status().fault
        simulator.silent = False
        # no controlword reached it for longer than its life-guard time: the drive faulted and opened
        await settle(driver, lambda s: driver.link.state == LinkState.CONNECTED and abs(simulator.current_a) < 1e-3)
        assert simulator.error_code in (0, 0x8130)


async def test_estop_ramp_and_shutdown_ramp_to_zero_before_disabling() -> None:
    channel = next(CHANNELS)
    simulator = CoilDriveSimulator(channel=channel)
    simulator.start()
    driver = Cia402AmplifierDriver(Cia402AmplifierDriverConfig(kind="cia402", channel=channel))
    await driver.connect()
    try:
        driver.set_current(2.0)
        await settle(driver, lambda s: s.current_a > 1.95)
        driver.ramp_to_zero()
        await settle(driver, lambda s: abs(s.current_a) < 0.02)
        descent = np.array(simulator.history)
        down = descent[descent[:, 1] < 1.99]
        assert np.max(np.abs(np.diff(down[:, 1]))) <= 0.1 + 0.015  # ramped down, not dropped
        driver.set_current(2.0)
        await settle(driver, lambda s: s.current_a > 1.95)
    finally:
        await driver.close()
    assert abs(simulator.current_a) < 0.05 and simulator.state != sm.State.OPERATION_ENABLED
    tail = np.array(simulator.history)[-400:]
    assert np.max(np.abs(np.diff(tail[:, 1]))) <= 0.1 + 0.015  # close ramped down first
    simulator.stop()


async def test_in_the_daemon_an_amplifier_fault_shows_in_the_catheter_status_and_estop_ramps_to_zero() -> None:
    from tests.conftest import config_with, lifespan_client, until

    async with lifespan_client(config_with(simulation={"process": "in_daemon"})) as (client, system):  # injects
        system.amplifier.set_current(2.0)
        await settle(system.amplifier, lambda s: s.current_a > 1.95)
        assert (await client.get("/api/v1/catheter")).json()["coil_current_a"] > 1.9
        system.sim.amplifier.inject("over_current")
        await settle(system.amplifier, lambda s: s.fault is not None and abs(s.current_a) < 1e-3)
        status = (await client.get("/api/v1/catheter")).json()
        assert status["state"] == "fault" and "0x2310" in status["fault"] and status["coil_current_a"] == 0.0
        refused = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20})
        assert refused.status_code == 409 and "faulted" in refused.json()["detail"]  # until someone clears it

        async def cleared() -> bool:  # the driver re-enables the drive (at 0 A) within a few cycles
            return (await client.post("/api/v1/catheter/coil/reset")).status_code == 200

        await until(cleared, 5.0)
        assert system.amplifier.status().fault is None and system.amplifier.status().target_current_a == 0.0
        assert (await client.get("/api/v1/catheter")).json()["fault"] is None  # a deflection may start again
        system.amplifier.set_current(1.5)
        await settle(system.amplifier, lambda s: s.current_a > 1.45)
        assert (await client.post("/api/v1/estop")).status_code == 200
        await settle(system.amplifier, lambda s: abs(s.current_a) < 0.02)
        assert system.amplifier.status().target_current_a == 0.0


async def test_a_late_reply_to_an_earlier_transfer_costs_no_cycle() -> None:
    """A reply that arrives after its request timed out (a busy host) is read by canopen as the
    answer to the next request. The transport tries that transfer again: no cycle is missed, the
    link stays up and the current follows its ramp."""
    async with drive() as (driver, _simulator):
        sdo = driver.transport._node.sdo
        send = sdo.send_request
        injected, last_cycle = [0], [-1]

        def late_reply_after(request: bytes) -> None:
            command = request[0] & 0xE0
            due = driver.cycles % 7 == 3 and driver.cycles != last_cycle[0]
            if command in (0x20, 0x40) and injected[0] < 5 and due:
                injected[0] += 1
                last_cycle[0] = driver.cycles  # one late reply in a cycle
                # the earlier transfer's reply, there before this one's (canopen emptied the queue
                # just before sending): an upload's answer to a download, a download's to an upload,
                # or an upload's for another object
                where = bytes(request[1:4])
                if command == 0x20:
                    stale = b"\x4b"
                elif injected[0] % 2:
                    stale = b"\x60"
                else:  # an upload's answer for another object ("Node returned a value for … instead")
                    stale, where = b"\x4b", bytes([request[1] ^ 0x01, request[2], request[3]])
                sdo.responses.put(stale + where + b"\x00\x00\x00\x00")
            send(request)

        missed = driver.link.missed
        sdo.send_request = late_reply_after
        driver.set_current(2.0)
        await settle(driver, lambda s: abs(s.current_a - 2.0) < 0.05)
        while injected[0] < 5:
            await asyncio.sleep(0.02)
        sdo.send_request = send
        assert driver.transport.stale_replies == 5
        assert driver.link.missed == missed and driver.link.state == LinkState.CONNECTED and driver.fault is None
