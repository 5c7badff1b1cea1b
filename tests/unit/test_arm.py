"""One arm's state machine and control step, driven through the inert mock driver."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterator

import numpy as np
import pytest

from armm_server.arm import Arm, ArmState, CommandRefused, Surroundings
from armm_server.arms.blocks import RoomBlocks
from armm_server.arms.runtime import ArmRuntime
from armm_server.config import ArmmConfig, PlannerConfig
from armm_server.events import EventLog
from drivers.base import ArmSample, ArmSpec, LinkState
from drivers.mock import MockArm
from tests.conftest import config_with


def make_arm(config: ArmmConfig, name: str = "ur10", planner: PlannerConfig | None = None) -> tuple[Arm, MockArm]:
    arm_config = config.arms[name]
    spec = ArmSpec(name, arm_config.model, float(arm_config.control_rate_hz), tuple(arm_config.initial_q_rad),
                   tuple(map(tuple, np.eye(4))), tuple(map(tuple, np.eye(4))),
                   tuple(arm_config.joint_acceleration_limits_rad_s2))
    driver = MockArm(spec)
    arm = Arm(name, arm_config, planner or config.planner, driver, EventLog())
    return arm, driver


@contextlib.contextmanager
def runtime_of(arm: Arm, config: ArmmConfig) -> Iterator[ArmRuntime]:
    """The arm under the runtime that runs every arm's loop, over blocks of its own."""
    blocks = RoomBlocks(config)
    runtime = ArmRuntime(arm, config, blocks.for_arm(arm.name))
    try:
        yield runtime
    finally:
        runtime.close()
        blocks.close()


def reachable_target(arm: Arm, dx: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    T = arm.kin.forward(np.array(arm.config.initial_q_rad))
    return T[:3, 3] + np.array([dx, 0.05, -0.05]), T[:3, :3]


def run_closed_loop(arm: Arm, driver: MockArm, q: np.ndarray, cycles: int) -> np.ndarray:
    """Feed the arm its own commands back as an ideal robot would."""
    qd = np.zeros(6)
    for _ in range(cycles):
        driver.push_sample(q, qd)
        arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
        last = driver.commands[-1]
        qd = last.qd
        q = q + qd * arm.dt
        if arm.state == ArmState.REACHED:
            break
    return q


def test_target_moves_the_arm_until_reached(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    q = np.array(arm.config.initial_q_rad)
    driver.push_sample(q)
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    assert arm.state == ArmState.IDLE and driver.commands[-1].stop
    p_g, R_g = reachable_target(arm)
    arm.set_target(p_g, R_g, None)
    assert arm.state == ArmState.MOVING and arm.reason == "new target"
    q = run_closed_loop(arm, driver, q, 5000)
    assert arm.state == ArmState.REACHED
    arm.kin.update(q)
    assert np.linalg.norm(arm.kin.tcp_position() - p_g) < 1.1e-3
    kinds = [e.data.get("state") for e in arm.events.recent() if e.kind == "transition"]
    assert kinds == ["moving", "reached"]


def test_standby_stops_at_once_and_resume_continues(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    q = np.array(arm.config.initial_q_rad)
    driver.push_sample(q)
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    arm.set_target(*reachable_target(arm), None)
    run_closed_loop(arm, driver, q, 50)
    assert arm.state == ArmState.MOVING
    count = len(driver.commands)
    arm.standby()
    assert arm.state == ArmState.STANDBY
    assert len(driver.commands) == count + 1 and driver.commands[-1].stop  # sent now, not next cycle
    assert driver.commands[-1].acceleration == arm.stop_acceleration
    driver.push_sample(q)
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    assert driver.commands[-1].stop
    arm.resume()
    assert arm.state == ArmState.MOVING and arm.reason == "resumed"


def test_estop_latches_and_refuses_targets(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    arm.set_target(*reachable_target(arm), None)
    arm.estop("test")
    assert arm.state == ArmState.ESTOP and driver.commands[-1].stop
    with pytest.raises(CommandRefused, match="estop"):
        arm.set_target(*reachable_target(arm), None)
    with pytest.raises(CommandRefused):
        arm.resume()
    with pytest.raises(CommandRefused):
        arm.standby()
    arm.reset_estop()
    assert arm.state == ArmState.STANDBY
    arm.resume()
    assert arm.state == ArmState.MOVING


def test_resume_is_refused_when_there_is_nothing_to_resume(config: ArmmConfig) -> None:
    arm, _ = make_arm(config)
    with pytest.raises(CommandRefused, match="idle"):
        arm.resume()


def test_protective_stop_faults_the_arm(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    arm.set_target(*reachable_target(arm), None)
    arm.on_sample(ArmSample(np.array(arm.config.initial_q_rad), np.zeros(6), 0.0, 0, protective_stop=True))
    assert arm.state == ArmState.FAULT and "protective stop" in arm.reason
    assert driver.commands[-1].stop


def test_an_arm_that_does_not_move_is_reported_stalled() -> None:
    config = config_with(planner={"stall_time_s": 0.2})
    arm, driver = make_arm(config)
    q = np.array(arm.config.initial_q_rad)
    arm.set_target(*reachable_target(arm), None)
    for _ in range(300):  # 0.6 s of robot states that never change
        driver.push_sample(q)
        arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
        if arm.state == ArmState.STALLED:
            break
        time.sleep(0.002)
    assert arm.state == ArmState.STALLED
    assert driver.commands[-1].stop
    arm.resume()
    assert arm.state == ArmState.MOVING


async def test_silent_state_stream_puts_a_moving_arm_in_standby(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    await driver.connect()
    arm.set_target(*reachable_target(arm), None)
    with runtime_of(arm, config) as runtime:
        statuses = []
        runtime.on_status = statuses.append
        task = asyncio.create_task(runtime.run(), name="arm:test")
        try:
            await asyncio.sleep(arm.silence_s * 2.5)
            assert arm.state == ArmState.STANDBY and arm.reason == "link lost"
            assert arm.stream_silent and driver.link.state == LinkState.CONNECTED  # the driver's to say
            assert statuses[-1].stream_silent and statuses[-1].state == "standby"  # the daemon was told
            assert any("stream silent" in e.message for e in arm.events.recent())
            assert driver.commands and driver.commands[-1].stop
            driver.push_sample(np.array(arm.config.initial_q_rad))
            await asyncio.sleep(0.01)
            assert not arm.stream_silent
            assert arm.state == ArmState.STANDBY  # never resumes by itself
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


async def test_a_stalled_event_loop_is_not_a_silent_state_stream(config: ArmmConfig) -> None:
    """The state that came while the loop was blocked past the silence timeout is read, not taken
    for silence (the tracking task's test has the mechanism): the moving arm carries on."""
    arm, driver = make_arm(config)
    await driver.connect()
    loop = asyncio.get_running_loop()
    q = np.array(arm.config.initial_q_rad)
    driver.push_sample(q)
    arm.set_target(*reachable_target(arm), None)
    with runtime_of(arm, config) as runtime:
        task = asyncio.create_task(runtime.run(), name="arm:test")
        try:
            await asyncio.sleep(0.01)
            for _ in range(3):
                await asyncio.sleep(0)
                loop.call_later(0.5 * arm.silence_s, driver.push_sample, q)
                loop.call_soon(time.sleep, 2 * arm.silence_s)
                await asyncio.sleep(2.2 * arm.silence_s)
                driver.push_sample(q)
                await asyncio.sleep(0.01)
            assert arm.state == ArmState.MOVING, arm.reason
            assert driver.link.state == LinkState.CONNECTED
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


def test_one_owner_moves_the_arm_until_it_releases_it_and_an_estop_releases_every_hold(config: ArmmConfig) -> None:
    arm, driver = make_arm(config)
    driver.push_sample(np.array(arm.config.initial_q_rad))
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    p_g, R_g = reachable_target(arm)
    first = arm.set_target(p_g, R_g, None)  # nobody holds it: the operator moves it
    arm.acquire("catheter", "holds the coil for a deflection")
    assert (arm.owner, arm.owner_purpose) == ("catheter", "holds the coil for a deflection")
    with pytest.raises(CommandRefused) as refused:
        arm.set_target(p_g, R_g, None)
    assert refused.value.holder == "catheter" and "held by catheter" in str(refused.value)
    assert arm.target_seq == first  # the refused target changed nothing
    with pytest.raises(CommandRefused):
        arm.acquire("registration", "automatic registration")
    with pytest.raises(CommandRefused):
        arm.resume("operator")
    second = arm.set_target(p_g, R_g, None, "catheter")
    assert second == first + 1
    arm.standby()  # anyone may stop an arm
    assert arm.state == ArmState.STANDBY
    arm.release("registration")  # not the holder: nothing happens
    assert arm.owner == "catheter"
    arm.release("catheter")
    assert arm.owner is None
    arm.acquire("registration", "automatic registration")
    arm.estop("estop requested")
    assert arm.owner is None and arm.state == ArmState.ESTOP
    assert any(e.kind == "owner" and "ended (estop)" in e.message for e in arm.events.recent())


def test_the_acceleration_bound_covers_the_time_the_last_command_was_held(config: ArmmConfig) -> None:
    """States 2 ms apart by the robot's clock: one period of acceleration per step; 8 ms apart (the
    stream dropped three): four; a long gap licenses no more than MAX_HELD_PERIODS."""
    arm, driver = make_arm(config)
    q = np.array(arm.config.initial_q_rad)
    p_g, R_g = reachable_target(arm, dx=0.3)
    driver.push_sample(q, device_time_s=0.0)
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    arm.set_target(p_g, R_g, None)
    a_max = np.array(arm.config.joint_acceleration_limits_rad_s2)

    def step(device_time_s: float) -> np.ndarray:
        before = arm.qd_command.copy()
        driver.push_sample(q, before, device_time_s)
        arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
        return np.abs(driver.commands[-1].qd - before) / a_max

    assert step(0.002).max() == pytest.approx(arm.dt, rel=1e-6) and arm.step_dt == pytest.approx(arm.dt)
    assert step(0.010).max() == pytest.approx(4 * arm.dt, rel=1e-6)
    assert arm.step_dt == pytest.approx(4 * arm.dt)
    assert arm.slowing_s == pytest.approx(4 * arm.dt) and arm.hold_s == Arm.MAX_HOLD_S
    assert arm.stats.robot_missed_periods == 3  # the robot's periods that sent no state
    step(5.0)
    assert arm.step_dt == pytest.approx(Arm.MAX_HELD_PERIODS * arm.dt)
    assert arm.slowing_s == Arm.MAX_HOLD_S  # slowing is credited the hold, up to the watchdog
    step(5.0)  # the same stamp again (a repeated state): one period
    assert arm.step_dt == pytest.approx(arm.dt) and arm.slowing_s == pytest.approx(arm.dt)


def test_frame_to_command_counts_each_frame_once_from_its_arrival(config: ArmmConfig) -> None:
    """The latency is a frame's arrival → the first command computed from it: the steps that reuse
    the frame until the next one arrives are not more samples of it (their age is a frame interval
    more, which the separation distance adds on its own)."""
    arm, driver = make_arm(config)
    q = np.array(arm.config.initial_q_rad)
    arrival = time.monotonic_ns() - 3_000_000  # a frame that arrived 3 ms ago
    arm.obstacle_source = lambda _arm: Surroundings(world_stamp_ns=arrival)
    for _ in range(10):
        driver.push_sample(q)
        arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    first = arm.latency_summary()
    assert first["samples"] == 1 and first["p50"] >= 3.0
    arrival = time.monotonic_ns()  # the next frame
    for _ in range(10):
        driver.push_sample(q)
        arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    second = arm.latency_summary()
    assert second["samples"] == 2 and second["p50"] < first["p50"]
