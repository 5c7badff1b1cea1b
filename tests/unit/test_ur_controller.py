"""The kinematic UR controller model: speedj ramps, hardware speed limits, protective stop, watchdog."""

from __future__ import annotations

import numpy as np
import pytest

from simulators.ur_controller import URControllerModel

Q0 = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


def test_speedj_ramps_at_the_commanded_acceleration_then_holds() -> None:
    model = URControllerModel("ur5", Q0, 500.0)
    model.speedj(np.array([0.5, 0, 0, 0, 0, -0.25]), 1.0)
    speeds = []
    for _ in range(500):
        model.speedj(np.array([0.5, 0, 0, 0, 0, -0.25]), 1.0)
        speeds.append(model.tick().qd.copy())
    speeds = np.array(speeds)
    assert np.all(np.abs(np.diff(speeds, axis=0)) <= 1.0 * 0.002 + 1e-12)
    np.testing.assert_allclose(speeds[250], [0.5, 0, 0, 0, 0, -0.25], atol=1e-12)  # ramp done by 0.5 s
    # q is the integral of qd
    np.testing.assert_allclose(model.q - Q0, speeds.sum(axis=0) * 0.002, atol=1e-12)


def test_hardware_joint_speed_limit_applies() -> None:
    model = URControllerModel("ur10", Q0, 125.0, watchdog_s=10.0)
    model.speedj(np.full(6, 10.0), 100.0)
    for _ in range(100):
        state = model.tick()
    assert not state.protective_stop
    np.testing.assert_allclose(state.qd, [2 * np.pi / 3] * 2 + [np.pi] * 4)


def test_leaving_the_joint_limits_raises_a_protective_stop() -> None:
    model = URControllerModel("ur5", Q0, 500.0, q_lower=np.full(6, -2.0), q_upper=np.full(6, 2.0), watchdog_s=10.0)
    model.speedj(np.array([1.0, 0, 0, 0, 0, 0]), 5.0)
    for _ in range(2000):
        state = model.tick()
        if state.protective_stop:
            break
    assert state.protective_stop and model.protective_stop_reason == "joint 1 position limit"
    assert np.all(state.qd == 0) and state.q[0] <= 2.0
    model.speedj(np.array([1.0, 0, 0, 0, 0, 0]), 5.0)  # ignored while stopped
    assert np.all(model.tick().qd == 0)
    model.unlock_protective_stop()
    model.speedj(np.array([-1.0, 0, 0, 0, 0, 0]), 5.0)
    assert model.tick().qd[0] < 0


def test_watchdog_stops_an_arm_whose_commands_stop_coming() -> None:
    model = URControllerModel("ur5", Q0, 500.0, watchdog_s=0.1, stop_acceleration=4.0)
    model.speedj(np.array([0.4, 0, 0, 0, 0, 0]), 10.0)
    for _ in range(40):  # 80 ms: still moving
        state = model.tick()
    assert state.qd[0] > 0.39
    for _ in range(100):  # the watchdog fires at 100 ms, then the arm brakes at 4 rad/s²
        state = model.tick()
    assert state.qd[0] == 0.0


def test_invalid_speedj_arguments_stop_the_arm() -> None:
    model = URControllerModel("ur5", Q0, 500.0)
    model.speedj(np.array([np.nan, 0, 0, 0, 0, 0]), 1.0)
    assert model.protective_stop


def test_a_late_tick_moves_the_arm_through_every_missed_period_without_tripping_the_watchdog() -> None:
    one, late = (URControllerModel("ur10", np.zeros(6), 500.0, watchdog_s=0.1) for _ in range(2))
    command = np.array([0.5, 0, 0, 0, 0, 0])
    late.speedj(command, 3.0)
    for _ in range(100):  # a client that answers every state
        one.speedj(command, 3.0)
        one.tick()
    state = late.tick(100)  # 200 ms late: longer than the watchdog, but no state went out meanwhile
    assert state.time_s == pytest.approx(one.time_s)
    assert state.q == pytest.approx(one.q) and state.qd == pytest.approx(one.qd)
    assert state.qd_target[0] == 0.5  # the command still holds


def test_the_period_counter_catches_up_ordinary_lateness_and_loses_a_long_stall() -> None:
    from simulators.clock import PeriodCounter

    now = [0.0]
    counter = PeriodCounter(0.002, max_periods=5, clock=lambda: now[0])
    seen = []
    for t in (0.002, 0.004, 0.0101, 0.012, 0.5, 0.502):  # on time, on time, 3 late, on time, a stall, on time
        now[0] = t
        seen.append(counter())
    assert seen == [1, 1, 3, 1, 5, 1]  # the stall moved 5 periods (10 ms) and lost the rest
