"""The daemon on its simulated hardware, served on a real socket: targets followed over the
telemetry WebSocket until reached, estop mid-motion, a crashed task, a client that never reads."""

from __future__ import annotations

import asyncio
import json
import logging

import httpx
import numpy as np
import pytest
import websockets

from armm_server.arm import ArmState
from armm_server.config import ArmmConfig
from tests.conftest import client_for, config_with, headers_for, served, served_daemon, telemetry_url, until

DOWN = [3.14159265, 0.0, 0.0]
TARGETS = {"ur10": [-300.0, 280.0, 420.0], "ur5": [320.0, -260.0, 330.0]}


async def test_targets_are_reached_as_seen_over_telemetry(config: ArmmConfig) -> None:
    async with served(config) as (address, _system), client_for(address, config) as client:  # noqa: SIM117
        async with websockets.connect(telemetry_url(address, config)) as ws:
            snapshot = json.loads(await ws.recv())
            assert snapshot["type"] == "snapshot" and snapshot["schema"] == 1
            assert snapshot["workspace"]["radius_mm"] == 1300.0
            assert {a["name"] for a in snapshot["arms"]} == {"ur10", "ur5"}
            for name, position in TARGETS.items():
                response = await client.post(f"/api/v1/arms/{name}/target",
                                             json={"position_mm": position, "rotvec_rad": DOWN})
                assert response.status_code == 202, response.text
            states: dict[str, str] = {}
            seen_events: list[dict] = []
            frames = 0
            async with asyncio.timeout(30):
                while set(states.values()) != {"reached"} or len(states) < 2:
                    frame = json.loads(await ws.recv())
                    assert frame["type"] == "telemetry"
                    frames += 1
                    seen_events += frame["events"]
                    for arm in frame["arms"]:
                        # a frame built before the POST was answered may still show "idle"
                        allowed = ("moving", "reached") if arm["name"] in states else ("idle", "moving", "reached")
                        assert arm["state"] in allowed, arm
                        if arm["state"] != "idle":
                            states[arm["name"]] = arm["state"]
            for arm in frame["arms"]:
                error = np.subtract(arm["tcp"]["position_mm"], TARGETS[arm["name"]])
                assert np.linalg.norm(error) <= 1.0 + 1e-6
                # reached within 0.5°; the state holds through the planner's hysteresis while it settles
                assert arm["planner"]["angle_error_deg"] <= 0.55
            reasons = [(e["data"]["arm"], e["data"]["state"]) for e in seen_events if e["kind"] == "transition"]
            assert ("ur10", "reached") in reasons and ("ur5", "reached") in reasons
            assert frames > 10


def controller_of(system, name: str):
    """The simulated controller model of an arm, behind whichever driver reaches it."""
    return system.sim.world.arms[name].controller


@pytest.fixture
def in_daemon() -> ArmmConfig:
    """The simulators on the daemon's loop: for the tests that read the controller models themselves."""
    return config_with(simulation={"process": "in_daemon"})


async def test_estop_mid_motion_stops_both_arms_within_one_cycle_and_latches(in_daemon: ArmmConfig) -> None:
    async with served(in_daemon) as (address, system), client_for(address, in_daemon) as client:
        for name, position in TARGETS.items():
            await client.post(f"/api/v1/arms/{name}/target", json={"position_mm": position, "rotvec_rad": DOWN})
        await asyncio.sleep(0.4)
        controllers = {n: controller_of(system, n) for n in system.arms}
        assert all(np.max(np.abs(c.qd)) > 0.05 for c in controllers.values()), "arms should be moving"
        response = await client.post("/api/v1/estop")
        assert response.status_code == 200
        await asyncio.sleep(0.006)  # the controller applies it at its next cycle (2 ms), after the socket
        for name, controller in controllers.items():
            # the zero-velocity command was sent by the estop handler itself
            assert np.all(controller.qd_target == 0.0), name
            assert controller.acceleration == system.arms[name].stop_acceleration
        await asyncio.sleep(1.0)  # 1.05 rad/s at 4 rad/s² stops in 0.27 s
        for name, controller in controllers.items():
            assert np.all(controller.qd == 0.0), name
            assert system.arms[name].state == ArmState.ESTOP
        refused = await client.post("/api/v1/arms/ur5/target", json={"position_mm": [300, -200, 300],
                                                                        "rotvec_rad": DOWN})
        assert refused.status_code == 409
        assert (await client.post("/api/v1/estop/reset")).status_code == 200
        q_before = {n: c.q.copy() for n, c in controllers.items()}
        await asyncio.sleep(0.5)
        for name, controller in controllers.items():  # still after reset until resumed
            np.testing.assert_array_equal(controller.q, q_before[name])
            assert system.arms[name].state == ArmState.STANDBY


async def test_a_crashed_task_fails_health_and_leaves_the_arms_safe() -> None:
    # a task of the daemon's own: the arms' loops on its event loop (an arm process's crash is
    # tests/integration/test_arm_process.py's)
    in_process = config_with(simulation={"process": "in_daemon"}, control={"arm_process": "in_process"})
    async with served(in_process) as (address, system), client_for(address, in_process) as client:
        await asyncio.sleep(0.3)
        assert (await client.get("/health")).status_code == 200
        await client.post("/api/v1/arms/ur10/target", json={"position_mm": TARGETS["ur10"], "rotvec_rad": DOWN})
        arm = system.local_arms["ur10"]  # the Arm itself, on this loop (system.arms holds its handle)
        await until(lambda: arm.state in (ArmState.MOVING, ArmState.REACHED), 5.0, why=lambda: (arm.state, arm.reason))

        def broken(*args: object) -> None:
            raise RuntimeError("injected planner failure")

        arm._track = broken  # type: ignore[method-assign]

        async def unhealthy():
            response = await client.get("/health")
            return response if response.status_code == 503 else None

        health = await until(unhealthy, 5.0, why=lambda: (arm.state, arm.reason))
        component = health.json()["components"]["arm:ur10"]
        assert component["status"] == "fault" and "injected planner failure" in component["error"]
        assert (await client.get("/ready")).status_code == 503
        arms = {a["name"]: a for a in (await client.get("/api/v1/arms")).json()}
        assert arms["ur10"]["state"] == "fault" and "arm:ur10:control crashed" in arms["ur10"]["reason"]
        assert arms["ur5"]["state"] == "fault"
        controller = controller_of(system, "ur10")
        await asyncio.sleep(0.006)
        assert np.all(controller.qd_target == 0.0)
        await asyncio.sleep(0.6)
        assert np.all(controller.qd == 0.0)
        events = (await client.get("/api/v1/events")).json()["events"]
        assert any(e["kind"] == "fault" and "arm:ur10:control" in e["message"] for e in events)


async def test_a_client_that_never_reads_costs_the_others_nothing(config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, daemon):
        stalled = await websockets.connect(telemetry_url(address, config), max_size=None)
        try:
            stalled.transport.pause_reading()  # type: ignore[attr-defined]
            async with websockets.connect(telemetry_url(address, config)) as reader:
                await reader.recv()
                built_before = daemon.telemetry.frames_built
                received = 0
                async with asyncio.timeout(10):
                    while received < 45:  # 1.5 s at 30 Hz
                        await reader.recv()
                        received += 1
                built = daemon.telemetry.frames_built - built_before
                assert received >= built - 3  # the reader got (nearly) every frame while the other stalled
                assert daemon.telemetry.clients == 2
        finally:
            stalled.transport.resume_reading()  # type: ignore[attr-defined]
            await stalled.close()


async def test_shutdown_stops_the_arms_before_the_tasks(in_daemon: ArmmConfig) -> None:
    async with served(in_daemon) as (address, system), client_for(address, in_daemon) as client:
        await client.post("/api/v1/arms/ur10/target", json={"position_mm": TARGETS["ur10"], "rotvec_rad": DOWN})
        await asyncio.sleep(0.3)
        controller = controller_of(system, "ur10")
        assert np.max(np.abs(controller.qd)) > 0.05
    # the server has shut down: the arm was decelerated to standstill while the simulation still ran
    assert np.all(controller.qd == 0.0)
    assert system.arms["ur10"].state == ArmState.STANDBY and system.arms["ur10"].reason == "daemon shutting down"
    assert system.events.recent(1)[0].message == "daemon stopped"


async def test_a_clean_shutdown_reports_nothing_lost_and_ends_every_link_in_order(config: ArmmConfig,
                                                                                  caplog) -> None:
    """Shutting down is not a fault: the loops that watch the links end before the links close, so
    no tracker, robot state stream or servo is reported lost; each UR program is stopped by the
    driver's stop-script command (not by the controller's watchdog) and its stream paused first."""
    caplog.set_level(logging.INFO, logger="armm")
    # the client first: building one (its TLS context) blocks this loop for ≈ 80 ms, which the daemon
    # and its embedded simulation, sharing the loop here, would rightly see as a silent tracker
    async with httpx.AsyncClient(headers=headers_for(config)) as client, served(config) as (address, system):
        await client.post(f"http://{address}/api/v1/arms/ur10/target",
                          json={"position_mm": TARGETS["ur10"], "rotvec_rad": DOWN})
        await asyncio.sleep(0.5)
        started = system.events.last_seq
    after = system.events.since(started)[0]
    assert [e.message for e in after if e.kind != "transition"] == ["daemon stopped"], [e.message for e in after]
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not warnings, warnings
    messages = [r.getMessage() for r in caplog.records]
    for name in ("UR10", "UR5"):
        assert any(m.startswith(name) and m.endswith("stopped (stop script)") for m in messages), messages
    assert not any("watchdog" in m and "stopped" in m for m in messages)
    assert not any("dropped" in m for m in messages), [m for m in messages if "dropped" in m]
