"""Repulsion points away from obstacles, Algorithm 2b's tangents in all four cases, the turn rule,
and the damper smoothing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.potential import repulsion, smoothing, tangent, turn_side


def test_repulsion_points_away_from_the_obstacle() -> None:
    rng = np.random.default_rng(1)
    for _ in range(100):
        p_n = rng.normal(size=3)
        p_r = p_n + rng.normal(size=3) * 0.05
        d = float(np.linalg.norm(p_r - p_n))
        n_hat = (p_r - p_n) / d
        v = repulsion(n_hat, d, np.zeros(3), K_n=0.2, K_t=0.0, r_c=0.3)
        # a small step along v_r increases the distance to the obstacle point
        assert np.linalg.norm(p_r + 1e-3 * v - p_n) > d
        np.testing.assert_allclose(np.linalg.norm(v), 0.2 * np.exp(-d / 0.3) if d <= 0.3 else 0.0)


def test_repulsion_vanishes_beyond_the_critical_radius() -> None:
    assert np.all(repulsion(np.array([1.0, 0, 0]), 0.31, np.array([0, 1.0, 0]), 0.2, 0.1, 0.3) == 0)


N_WEST = np.array([-1.0, 0.0, 0.0])  # TCP west of the obstacle


@pytest.mark.parametrize(
    ("turn", "above", "expected"),
    [
        ("left", True, [0.0, 1.0, 0.0]),
        ("right", True, [0.0, -1.0, 0.0]),
        ("left", False, [0.0, 1 / np.sqrt(2), 1 / np.sqrt(2)]),
        ("right", False, [0.0, -1 / np.sqrt(2), 1 / np.sqrt(2)]),
    ],
)
def test_tangent_directions_of_algorithm_2b(turn: str, above: bool, expected: list[float]) -> None:
    u = tangent(N_WEST, turn, above)
    np.testing.assert_allclose(u, expected, atol=1e-12)
    assert abs(u[:2] @ N_WEST[:2]) < 1e-12  # sideways part is perpendicular to n̂


def test_turn_goes_around_the_short_way() -> None:
    obstacle, goal = np.zeros(3), np.array([2.0, 0.0, 0.0])
    for side in (+1.0, -1.0):
        p_e = np.array([-1.0, 0.1 * side, 0.0])  # slightly north (+1) or south (−1) of the path
        n_hat = (p_e - obstacle) / np.linalg.norm(p_e - obstacle)
        u = tangent(n_hat, turn_side(p_e, goal, obstacle), above_top=True)
        assert np.sign(u[1]) == side  # keeps to its own side


def test_smoothing_profile() -> None:
    r1, r2 = 0.03, 0.05
    assert smoothing(0.0, r1, r2) == 0.0 and smoothing(r1, r1, r2) == 0.0
    assert smoothing(r2, r1, r2) == 1.0 and smoothing(1.0, r1, r2) == 1.0
    assert smoothing(0.04, r1, r2) == pytest.approx(0.5)
    values = [smoothing(d, r1, r2) for d in np.linspace(r1, r2, 50)]
    assert all(b >= a for a, b in itertools.pairwise(values))
