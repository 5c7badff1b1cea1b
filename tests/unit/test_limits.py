"""The per-cycle joint-velocity box and the direction-preserving scaling into it."""

from __future__ import annotations

import numpy as np

from planner.limits import JointLimits, scale_into_box, velocity_bounds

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
