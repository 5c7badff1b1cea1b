"""Algorithm 1: OBB vertices by hand for a few poses, and their motion with the body."""

from __future__ import annotations

import numpy as np
import pytest

from planner.obstacles import Obstacle, box_vertices, corner_box
from planner.se3 import rotvec_to_matrix


def _as_set(vertices: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(np.round(v, 9)) for v in vertices}


@pytest.mark.parametrize(
    ("p_o", "lower", "upper"),
    [
        # dims (0.1, 0.2, 0.15): the box hangs towards the origin of {G} and downwards
        ((0.5, 0.3, 0.2), (0.4, 0.1, 0.05), (0.5, 0.3, 0.2)),
        ((-0.5, 0.3, 0.2), (-0.5, 0.1, 0.05), (-0.4, 0.3, 0.2)),
        ((-0.5, -0.3, 0.4), (-0.5, -0.3, 0.25), (-0.4, -0.1, 0.4)),
        ((0.5, -0.3, 0.15), (0.4, -0.3, 0.0), (0.5, -0.1, 0.15)),
    ],
)
def test_corner_box_by_hand(p_o, lower, upper) -> None:
    lo, hi = corner_box(np.array(p_o), np.array([0.1, 0.2, 0.15]))
    np.testing.assert_allclose(lo, lower, atol=1e-12)
    np.testing.assert_allclose(hi, upper, atol=1e-12)


def test_registered_box_vertices_and_sphere() -> None:
    obstacle = Obstacle.register("OBS", "OBS", np.array([0.5, 0.3, 0.2]), np.eye(3), np.array([0.1, 0.2, 0.15]),
                                 dynamic=False, margin=0.02)
    placed = obstacle.place(np.array([0.5, 0.3, 0.2]), np.eye(3))
    expected = {(x, y, z) for x in (0.4, 0.5) for y in (0.1, 0.3) for z in (0.05, 0.2)}
    assert _as_set(placed.vertices()) == _as_set(np.array(sorted(expected)))
    np.testing.assert_allclose(placed.sphere_center, [0.45, 0.2, 0.125])
    np.testing.assert_allclose(placed.sphere_radius, np.linalg.norm([0.05, 0.1, 0.075]) + 0.02)
    assert placed.z_max == pytest.approx(0.2)


def test_box_follows_its_body() -> None:
    R0 = rotvec_to_matrix(np.array([0.0, 0.0, 0.3]))  # the body's own orientation at registration
    p0 = np.array([0.5, 0.3, 0.2])
    obstacle = Obstacle.register("OBS", "OBS", p0, R0, np.array([0.1, 0.2, 0.15]), dynamic=True)
    # the body turns 90° about z around its marker and moves 0.1 m up
    turn = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    up = np.array([0.0, 0.0, 0.1])
    placed = obstacle.place(p0 + up, turn @ R0)
    at_registration = obstacle.place(p0, R0).vertices()
    expected = (at_registration - p0) @ turn.T + p0 + up
    assert _as_set(placed.vertices()) == _as_set(expected)
    # turned about z: x extents became y extents
    lo, hi = placed.vertices().min(axis=0), placed.vertices().max(axis=0)
    np.testing.assert_allclose(hi - lo, [0.2, 0.1, 0.15], atol=1e-12)


def test_hand_is_centred_on_its_marker_with_the_given_radius() -> None:
    hand = Obstacle.register("HAND", "HAND", np.array([0.2, -0.4, 0.5]), np.eye(3), np.array([0.1, 0.1, 0.1]),
                             dynamic=True, is_hand=True, safety_radius=0.15)
    placed = hand.place(np.array([0.2, -0.4, 0.5]), np.eye(3))
    np.testing.assert_allclose(placed.sphere_center, [0.2, -0.4, 0.5])
    assert placed.sphere_radius == 0.15 and placed.is_hand


def test_degenerate_dims_are_refused() -> None:
    with pytest.raises(ValueError, match="positive"):
        Obstacle.register("X", "X", np.zeros(3), np.eye(3), np.array([0.1, 0.0, 0.1]), dynamic=False)


def test_box_vertices_rotate_about_the_centre() -> None:
    R = rotvec_to_matrix(np.array([0.2, -0.4, 0.9]))
    v = box_vertices(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), R)
    np.testing.assert_allclose(v.mean(axis=0), [1.0, 2.0, 3.0], atol=1e-12)
    local = (v - [1.0, 2.0, 3.0]) @ R
    np.testing.assert_allclose(np.abs(local), np.tile([0.1, 0.2, 0.3], (8, 1)), atol=1e-12)
