"""The per-cycle joint-velocity box and the direction-preserving scaling into it."""

from __future__ import annotations

import numpy as np

from planner.limits import Cycle, JointLimits, scale_into_box, velocity_bounds

RNG = np.random.default_rng(3)
LIMITS = JointLimits(np.array([1.05] * 3 + [1.57] * 3), np.full(6, 3.0), np.full(6, -2 * np.pi),
                     np.full(6, 2 * np.pi))


def test_bounds_respect_velocity_and_acceleration() -> None:
    dt = 0.002
    for _ in range(500):
        q = RNG.uniform(-6, 6, 6)
        qd_prev = RNG.uniform(-1, 1, 6) * LIMITS.velocity
        lower, upper = velocity_bounds(q, qd_prev, dt, LIMITS)
        assert np.all(lower <= upper + 1e-15)
        assert np.all(upper <= LIMITS.velocity + 1e-12) and np.all(lower >= -LIMITS.velocity - 1e-12)
        assert np.all(np.abs(upper - qd_prev) <= LIMITS.acceleration * dt + 1e-12) or np.all(
            np.minimum(np.abs(upper - qd_prev), np.abs(lower - qd_prev)) <= LIMITS.acceleration * dt + 1e-12)


def test_position_bound_stops_the_joint_before_its_limit() -> None:
    # Simulate a joint driven flat out towards its upper limit; it must stop inside.
    dt = 0.002
    q = np.zeros(6)
    qd = np.zeros(6)
    limits = JointLimits(LIMITS.velocity, LIMITS.acceleration, np.full(6, -1.0), np.full(6, 1.0))
    for _ in range(3000):
        lower, upper = velocity_bounds(q, qd, dt, limits)
        qd = scale_into_box(np.full(6, 10.0), qd, lower, upper)
        q = q + qd * dt
        assert np.all(q <= 1.0 + 1e-12)
    np.testing.assert_allclose(q, 1.0, atol=2e-3)


def test_scale_into_box_stays_on_the_segment_and_inside() -> None:
    for _ in range(500):
        qd_prev = RNG.uniform(-0.5, 0.5, 6)
        wanted = RNG.uniform(-3, 3, 6)
        lower = qd_prev - RNG.uniform(0, 0.1, 6)
        upper = qd_prev + RNG.uniform(0, 0.1, 6)
        out = scale_into_box(wanted, qd_prev, lower, upper)
        assert np.all(out >= lower - 1e-15) and np.all(out <= upper + 1e-15)
        step, got = wanted - qd_prev, out - qd_prev
        alpha = (got @ step) / (step @ step)
        np.testing.assert_allclose(got, alpha * step, atol=1e-12)
        assert 0.0 <= alpha <= 1.0 + 1e-12


def test_scale_into_box_returns_the_wish_when_it_fits() -> None:
    wanted = np.array([0.1, -0.1, 0.0, 0.2, 0.0, 0.0])
    np.testing.assert_array_equal(scale_into_box(wanted, np.zeros(6), np.full(6, -1.0), np.full(6, 1.0)), wanted)


def _drive_to_the_limit(seed: int, cycle_of: object, late_states: int) -> float:
    """A joint commanded flat out towards its lower limit through the box, against a controller
    model of its own (velocity ramped to the command at a per 2 ms tick, as speedj does): states
    every 5–11 ticks, each second one answered, the command taking effect ``late_states`` states
    later. Returns the least room the joint ever had (negative: it crossed its limit)."""
    import random

    rng = random.Random(seed)
    a, tick = 3.0, 0.002
    limits = JointLimits(np.full(6, 1.57), np.full(6, a), np.full(6, -1.0), np.full(6, 1.0))
    q, qd, applied, command = -0.4, -1.25, -1.25, -1.25
    pending: list[tuple[int, float]] = []
    ticks, states, last_state_ticks, least = 0, 0, 0, 1.0
    while ticks < 1500:
        n = rng.randint(5, 11)
        for _ in range(n):
            ticks += 1
            while pending and pending[0][0] <= ticks:
                applied = pending.pop(0)[1]
            qd += max(-a * tick, min(a * tick, applied - qd))
            q += qd * tick
            least = min(least, q + 1.0)
        states += 1
        if states % 2:
            continue
        held = (ticks - last_state_ticks) * tick
        last_state_ticks = ticks
        lower, upper = velocity_bounds(np.full(6, q), np.full(6, command), min(held, 4 * tick), limits,
                                       cycle=cycle_of(held, qd))  # type: ignore[operator]
        command = min(max(-1.5, float(lower[0])), float(upper[0]))
        pending.append((ticks + late_states * n, command))
    return least


def test_a_joint_fed_late_states_stops_inside_its_limit() -> None:
    # What a simulated UR10 did on a loaded host (joint 4 past −2π at 1 rad/s): the box of a
    # nominal cycle, or one that only credits the last interval, lets the joint through; the
    # Cycle of the arm (a hold up to the robot's watchdog, the room one interval ahead) does not.
    nominal = [_drive_to_the_limit(seed, lambda held, qd: None, 1) for seed in range(10)]
    last_interval = [_drive_to_the_limit(seed, lambda held, qd: Cycle(held, held), 1) for seed in range(10)]
    assert min(nominal) < -0.01 and min(last_interval) < -0.01
    for late in (0, 1, 2):
        rooms = [_drive_to_the_limit(seed, lambda held, qd: Cycle(0.1, min(held, 0.1), np.full(6, qd)), late)
                 for seed in range(20)]
        assert min(rooms) >= 0.0, (late, min(rooms))
        assert max(rooms) < 0.05  # and it does get near it: the bound is not a wall far inside


def test_a_nominal_cycle_is_the_box_without_a_cycle() -> None:
    dt = 0.002
    for _ in range(200):
        q = RNG.uniform(-6.2, 6.2, 6)
        qd_prev = RNG.uniform(-1, 1, 6) * LIMITS.velocity
        plain = velocity_bounds(q, qd_prev, dt, LIMITS)
        nominal = velocity_bounds(q, qd_prev, dt, LIMITS, cycle=Cycle(dt, dt))
        np.testing.assert_array_equal(plain[0], nominal[0])
        np.testing.assert_array_equal(plain[1], nominal[1])


def test_slowing_is_credited_the_whole_interval_and_speeding_up_one_step() -> None:
    dt, held = 0.002, 0.02
    q = np.zeros(6)
    qd_prev = np.full(6, 0.5)
    lower, upper = velocity_bounds(q, qd_prev, 4 * dt, LIMITS, cycle=Cycle(0.1, held))
    np.testing.assert_allclose(lower, 0.5 - 3.0 * held)  # the controller's ramp shed this much
    np.testing.assert_allclose(upper, 0.5 + 3.0 * 4 * dt)
