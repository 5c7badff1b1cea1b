"""Obstacles from tracked bodies (docs/algorithms.md: registration and objects, Algorithm 1): oriented bounding boxes
and safety spheres.

The marker of an object sits at the corner of its top surface farthest from the origin of {G}
(for a hand: its centre). The box is built from that corner *towards* the origin of {G}: along
each axis k it spans ``[p_o,k − s_k n_k, p_o,k]`` with ``s_k = sign(p_o,k)`` for the horizontal
axes x and y, and ``s_z = +1`` (downwards) for z — the reading of the paper's Figure 3(c); its
vertex table is garbled. The box is computed once, at registration, in the rigid body's own frame;
every frame its vertices in {G} are ``T_body(t) · vertex_local``. A safety sphere envelops it
around its centroid: radius = half-diagonal + margin, or the radius given at registration.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

# Vertex order: the 8 sign combinations of the box's half extents, x slowest.
_CORNER_SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))


def corner_box(p_o: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 in {G}: (lower corner, upper corner) of the axis-aligned box hanging off ``p_o``."""
    p_o = np.asarray(p_o, dtype=float)
    dims = np.asarray(dims, dtype=float)
    s = np.array([1.0 if p_o[0] >= 0 else -1.0, 1.0 if p_o[1] >= 0 else -1.0, 1.0])
    far = p_o - s * dims
    return np.minimum(p_o, far), np.maximum(p_o, far)


def box_vertices(center: np.ndarray, half_extents: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """The 8 vertices (8×3) of a box given by its centre, half extents and orientation."""
    local = _CORNER_SIGNS * np.asarray(half_extents, dtype=float)
    if rotation is not None:
        local = local @ np.asarray(rotation).T
    return local + np.asarray(center, dtype=float)


@dataclass(frozen=True)
class PlacedObstacle:
    """An obstacle's geometry in {G} at one instant."""

    label: str
    center: np.ndarray  # box centroid, m
    rotation: np.ndarray  # box axes in {G} (columns)
    half_extents: np.ndarray  # m
    sphere_center: np.ndarray
    sphere_radius: float
    is_hand: bool

    def vertices(self) -> np.ndarray:
        return box_vertices(self.center, self.half_extents, self.rotation)

    @property
    def z_max(self) -> float:
        """Height of the box's top in {G} (for the tangent of Algorithm 2b)."""
        return float(self.center[2] + np.abs(self.rotation[2]) @ self.half_extents)


@dataclass(frozen=True)
class Obstacle:
    """A registered object: its box in the frame of the rigid body that carries it."""

    label: str
    body: str
    dynamic: bool
    is_hand: bool
    center_local: np.ndarray  # box centroid in the body frame
    rotation_local: np.ndarray  # box axes in the body frame
    half_extents: np.ndarray
    sphere_radius: float

    @classmethod
    def register(cls, label: str, body: str, position: np.ndarray, rotation: np.ndarray, dims: np.ndarray,
                 dynamic: bool, is_hand: bool = False, safety_radius: float | None = None,
                 margin: float = 0.02) -> Obstacle:
        """Algorithm 1 at registration: the body at ``(position, rotation)`` in {G}, box ``dims`` (m).

        A hand's box is centred on its marker instead of hanging off it.
        """
        position = np.asarray(position, dtype=float)
        rotation = np.asarray(rotation, dtype=float)
        dims = np.asarray(dims, dtype=float)
        if dims.shape != (3,) or np.any(dims <= 0) or not np.all(np.isfinite(dims)):
            raise ValueError("dims must be three positive finite lengths")
        if is_hand:
            center_g = position
        else:
            lower, upper = corner_box(position, dims)
            center_g = 0.5 * (lower + upper)
        half = 0.5 * dims
        radius = float(np.linalg.norm(half)) + margin if safety_radius is None else float(safety_radius)
        return cls(label, body, dynamic, is_hand, rotation.T @ (center_g - position), rotation.T.copy(), half, radius)

    def place(self, position: np.ndarray, rotation: np.ndarray) -> PlacedObstacle:
        """The obstacle where its body is now: ``T_body(t) · (box in the body frame)``."""
        center = rotation @ self.center_local + position
        return PlacedObstacle(self.label, center, rotation @ self.rotation_local, self.half_extents, center,
                              self.sphere_radius, self.is_hand)
