"""Eq. 5b and the orientation term against their closed forms."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from planner.potential import attraction, clip_norm, orientation_rate
from planner.se3 import rotvec_to_matrix

RNG = np.random.default_rng(7)


def test_attraction_points_at_the_goal_with_the_eq_5b_magnitude() -> None:
    K_a, r_g = 0.25, 0.05
    for _ in range(100):
        p_e, p_g = RNG.uniform(-1, 1, 3), RNG.uniform(-1, 1, 3)
        v = attraction(p_e, p_g, K_a, r_g)
        d = np.linalg.norm(p_g - p_e)
        np.testing.assert_allclose(v / np.linalg.norm(v), (p_g - p_e) / d, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(v), K_a * (1 - np.exp(-d / r_g)), rtol=1e-12)


def test_attraction_saturates_far_away_and_vanishes_at_the_goal() -> None:
    assert np.linalg.norm(attraction(np.zeros(3), np.array([10.0, 0, 0]), 0.25, 0.05)) == 0.25
    np.testing.assert_array_equal(attraction(np.ones(3), np.ones(3), 0.25, 0.05), np.zeros(3))
    # inside r_g the field is ≈ linear: v ≈ K_a·d/r_g
    v = attraction(np.zeros(3), np.array([1e-4, 0, 0]), 0.25, 0.05)
    np.testing.assert_allclose(v[0], 0.25 * 1e-4 / 0.05, rtol=1e-3)


def test_orientation_rate_rotates_towards_the_goal() -> None:
    for _ in range(50):
        R_e = rotvec_to_matrix(RNG.normal(size=3))
        R_g = rotvec_to_matrix(RNG.normal(size=3))
        omega = orientation_rate(R_e, R_g, 2.0, 100.0)
        np.testing.assert_allclose(omega, 2.0 * pin.log3(R_g @ R_e.T), atol=1e-12)
        # a small step along ω reduces the angle to the goal
        R_next = rotvec_to_matrix(omega * 1e-3) @ R_e
        assert np.linalg.norm(pin.log3(R_g @ R_next.T)) < np.linalg.norm(pin.log3(R_g @ R_e.T))


def test_orientation_rate_is_clipped() -> None:
    omega = orientation_rate(np.eye(3), rotvec_to_matrix(np.array([0, 0, 3.0])), 2.0, 0.5)
    np.testing.assert_allclose(np.linalg.norm(omega), 0.5)


def test_clip_norm_keeps_direction() -> None:
    v = np.array([3.0, 4.0, 0.0])
    np.testing.assert_allclose(clip_norm(v, 1.0), [0.6, 0.8, 0.0])
    np.testing.assert_array_equal(clip_norm(v, 10.0), v)
