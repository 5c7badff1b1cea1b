"""Repulsion points away from obstacles, Algorithm 2b's tangents in all four cases, the turn rule,
the detour weight's clearance bound, and the damper smoothing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.potential import detour_weight, repulsion, smoothing, tangent, turn_side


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


def box_distance(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance of points to an axis-aligned box about the origin, in closed form."""
    return np.linalg.norm(points - np.clip(points, -half, half), axis=-1)


def test_detour_weight_bounds_the_clearance_of_the_straight_way() -> None:
    """Against sampled truth: the straight move's clearance to a box is never below d − a, so a weight
    of 0 means the straight way keeps r2 (or moves away); a move that cuts into the box weighs 1."""
    rng = np.random.default_rng(7)
    r1, r2 = 0.03, 0.05
    along = np.linspace(0.0, 1.0, 401)[:, None]
    cut, clear = 0, 0
    for _ in range(2000):
        half = rng.uniform(0.02, 0.15, size=3)
        p = rng.uniform(-0.4, 0.4, size=3)
        closest = np.clip(p, -half, half)
        d = float(np.linalg.norm(p - closest))
        if d < 1e-3:
            continue
        n_hat = (p - closest) / d
        to_goal = rng.normal(size=3) * rng.uniform(0.01, 0.4)
        weight = detour_weight(d, n_hat, to_goal, r1, r2)
        true_min = float(box_distance(p + along * to_goal, half).min())
        approach = -float(n_hat @ to_goal)
        assert 0.0 <= weight <= 1.0
        assert true_min >= d - max(approach, 0.0) - 1e-9  # the separating plane's bound
        if weight == 0.0:
            assert approach <= 0.0 or true_min >= r2 - 1e-9
            clear += 1
        if true_min == 0.0 and approach >= r1:
            assert weight == 1.0
            cut += 1
    assert cut > 20 and clear > 200  # both cases were exercised


def test_detour_weight_is_continuous() -> None:
    n_hat = np.array([0.0, 1.0, 0.0])
    for d in (0.02, 0.04, 0.06, 0.2):
        values = [detour_weight(d, n_hat, np.array([0.1, y, 0.0]), 0.03, 0.05) for y in np.linspace(0.05, -0.4, 4501)]
        assert max(abs(b - a) for a, b in itertools.pairwise(values)) < 0.02
        assert values[0] == 0.0  # the goal lies away from the obstacle


def test_a_moving_obstacle_closing_in_on_a_clear_way_still_repels() -> None:
    n_hat, to_goal = np.array([0.0, 1.0, 0.0]), np.array([0.3, 0.0, 0.0])  # moving past it, 20 cm clear
    assert detour_weight(0.2, n_hat, to_goal, 0.03, 0.05) == 0.0
    assert detour_weight(0.2, n_hat, to_goal, 0.03, 0.05, closing=0.19) == 1.0  # it will be there first
