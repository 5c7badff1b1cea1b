"""Signed distances and nearest points between the arms' parts and the obstacles (SPEC §5).

GJK/EPA on convex primitives — capsules for links, cylinder/box for tools, boxes for OBBs, spheres
for the hand and safety spheres, capsules and tools of the other arm — through coal, the
maintained successor of FCL (hpp-fcl), which ships with pinocchio. coal rather than python-fcl
because this runs for every close pair of both arms every control cycle: one query with nearest
points costs ≈ 1.7 µs in coal against ≈ 3.8 µs in python-fcl (measured here), coal takes the
placements as pinocchio SE3s directly, and its signed distance (EPA) answers penetrations with a
depth and an escape normal, where python-fcl returns −1 and its own EPA was seen to spin forever
on a small sphere centred on a capsule's end point (tests keep that case). python-fcl remains in
the test suite as an independent implementation to check coal against.

A collision is a negative distance, never a small positive number. ``p_r`` is the nearest point
on the arm, ``p_n`` the one on the obstacle, ``p_r − p_n = d n̂``, and ``n̂`` points from the
obstacle towards the arm — for a penetration, the direction the arm must move to get out.

Broadphase: before any GJK, one distance matrix between bounding spheres (parts × obstacles)
discards every pair that cannot be within its cutoff, so the cost grows with the pairs that
matter, not with parts × obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from scipy.spatial.distance import cdist

from planner.arm_geometry import LinkCapsule, ToolShape
from planner.kinematics import ArmKinematics

_REQUEST = coal.DistanceRequest()


def _z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking z onto ``direction`` (unit), for placing z-aligned capsules."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ direction)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(z, direction)
    s = float(np.linalg.norm(axis))
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


@dataclass
class Shape:
    """A convex obstacle placed in {G}: its coal geometry and pose. Moving it is one assignment."""

    geometry: coal.ShapeBase
    pose: pin.SE3

    @property
    def center(self) -> np.ndarray:
        return self.pose.translation


@dataclass
class Part:
    """One convex part of an arm: its coal geometry, where it sits in its link frame
    (``local``), and where that puts it in {G} (``pose``, set by :meth:`ArmCollisionModel.place`).
    Capsules (``radius`` > 0) run along their local z for ±``half_length``."""

    name: str
    link: int  # pinocchio joint index whose frame carries the part
    geometry: coal.ShapeBase
    local: pin.SE3
    half_length: float = 0.0
    radius: float = 0.0  # > 0 for capsules
    bound_radius: float = 0.0  # radius of a sphere about the part's centre that holds it
    pose: pin.SE3 = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.pose is None:
            self.pose = pin.SE3(self.local)

    def set_pose(self, R: np.ndarray, p: np.ndarray) -> None:
        self.pose = pin.SE3(np.asarray(R, dtype=float), np.asarray(p, dtype=float))

    @property
    def center(self) -> np.ndarray:
        return self.pose.translation

    def segment(self) -> tuple[np.ndarray, np.ndarray]:
        """The axis segment of a capsule in {G} (a point, the centre, for a tool)."""
        axis = self.pose.rotation[:, 2] * self.half_length
        c = self.pose.translation
        return c - axis, c + axis

    def shape(self) -> Shape:
        """This part, placed where it is now, as an obstacle for the other arm."""
        return Shape(self.geometry, self.pose)


def capsule_part(name: str, link: int, start: np.ndarray, end: np.ndarray, radius: float) -> Part:
    """A capsule around the segment start → end (in the link frame)."""
    axis = np.asarray(end, dtype=float) - np.asarray(start, dtype=float)
    length = float(np.linalg.norm(axis))
    local = pin.SE3(_z_to(axis / length), 0.5 * (np.asarray(start, dtype=float) + end))
    return Part(name, link, coal.Capsule(radius, length), local, 0.5 * length, radius, 0.5 * length + radius)


def tool_part(tool: ToolShape, flange: np.ndarray) -> Part:
    """The tool on the flange (coil cylinder or transducer box), carried by joint 6."""
    if tool.kind == "cylinder":
        geometry = coal.Cylinder(float(tool.size[0]), float(tool.size[1]))
        bound = float(np.hypot(tool.size[0], 0.5 * tool.size[1]))
    else:
        geometry = coal.Box(*(float(s) for s in tool.size))
        bound = float(0.5 * np.linalg.norm(tool.size))
    R_f, p_f = flange[:3, :3], flange[:3, 3]
    return Part("tool", 6, geometry, pin.SE3(R_f, R_f @ tool.center + p_f), bound_radius=bound)


@dataclass(eq=False, slots=True)
class Proximity:
    """The nearest pair between one arm part and one obstacle (or a part of the other arm)."""

    part: str
    link: int  # the joint index whose frame carries the arm part (for J_c,v)
    other: str
    distance: float  # signed, m: ≤ 0 is a collision
    p_r: np.ndarray  # nearest point on the arm, {G}
    p_n: np.ndarray  # nearest point on the obstacle, {G}
    normal: np.ndarray  # n̂: unit, from the obstacle towards the arm (for a collision: the escape)


class ArmCollisionModel:
    """The convex parts of one arm, placed from its kinematics each cycle."""

    # Parts near the end effector: the potential field's repulsion (eq. 5c) acts on the end
    # effector, so only these need their pairs out to r_c; the others only within the damper range.
    END_EFFECTOR = frozenset({"tool", "wrist_3", "wrist_2"})

    def __init__(self, capsules: list[LinkCapsule], tool: ToolShape | None, flange: np.ndarray) -> None:
        self.parts: list[Part] = [capsule_part(c.name, c.link, c.start, c.end, c.radius) for c in capsules]
        if tool is not None:
            self.parts.append(tool_part(tool, flange))
        self.centers = np.zeros((len(self.parts), 3))
        self.velocities = np.zeros((len(self.parts), 3))  # of the part centres, from the last two placements
        self._placed_ns = 0
        self.bound_radii = np.array([part.bound_radius for part in self.parts])
        self.end_effector = np.array([part.name in self.END_EFFECTOR for part in self.parts])
        self._end_effector_flags = self.end_effector.tolist()  # the same, for the pair loop
        self._placement = [(part, part.link, part.local) for part in self.parts]
        self._result = coal.DistanceResult()
        self._cutoffs: dict[tuple[float, float], np.ndarray] = {}

    def place(self, kin: ArmKinematics, stamp_ns: int | None = None) -> None:
        """Move every part to where the kinematics (already updated) put its link; with a
        monotonic ``stamp_ns``, also estimate the parts' velocities from the previous placement."""
        oMi = kin.data.oMi
        for part, link, local in self._placement:
            part.pose = oMi[link] * local
        previous = self.centers
        self.centers = np.array([part.pose.translation for part in self.parts]).reshape(-1, 3)
        if stamp_ns is not None:
            if self._placed_ns and stamp_ns > self._placed_ns:
                self.velocities = (self.centers - previous) * (1e9 / (stamp_ns - self._placed_ns))
            self._placed_ns = stamp_ns

    def cutoffs(self, cutoff: float, end_effector_cutoff: float) -> np.ndarray:
        """Per part (a column): ``end_effector_cutoff`` for the end-effector parts, ``cutoff`` for the others."""
        key = (cutoff, end_effector_cutoff)
        cached = self._cutoffs.get(key)
        if cached is None:
            cached = self._cutoffs[key] = np.where(self.end_effector, end_effector_cutoff, cutoff)[:, None]
        return cached

    def nearest(self, part: Part, other: Shape | Part, other_name: str) -> Proximity:
        return nearest(part, other, other_name, self._result)

    def min_distance(self, other: Shape | Part) -> float:
        """The smallest signed distance from any part to ``other``."""
        return min(signed_distance(part, other, self._result) for part in self.parts)

    def lower_bounds(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Tight lower bounds (parts × obstacles) of the distances: each part's axis segment
        (capsules) or centre (tools) to each obstacle's bounding sphere, less the radii."""
        ends = [part.segment() for part in self.parts]
        a = np.array([e[0] for e in ends]).reshape(-1, 3)
        ab = np.array([e[1] for e in ends]).reshape(-1, 3) - a
        reach = np.array([part.radius if part.radius > 0.0 else part.bound_radius for part in self.parts])
        length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
        ac = centers[None, :, :] - a[:, None, :]
        t = np.clip(np.einsum("ijk,ik->ij", ac, ab) / length2[:, None], 0.0, 1.0)
        closest = a[:, None, :] + t[:, :, None] * ab[:, None, :]
        return np.linalg.norm(centers[None, :, :] - closest, axis=2) - reach[:, None] - radii[None, :]


def box_shape(center: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray) -> Shape:
    return Shape(coal.Box(*(2.0 * np.asarray(half_extents, dtype=float)).tolist()),
                 pin.SE3(np.asarray(rotation, dtype=float), np.asarray(center, dtype=float)))


def sphere_shape(center: np.ndarray, radius: float) -> Shape:
    return Shape(coal.Sphere(float(radius)), pin.SE3(np.eye(3), np.asarray(center, dtype=float)))


def nearest(part: Part, other: Shape | Part, other_name: str, result: coal.DistanceResult | None = None
            ) -> Proximity:
    """Signed distance and nearest points of one (part, obstacle) pair. ``other`` may be a part
    of the other arm."""
    p = _nearest_within(part, other, other_name, result, math.inf)
    assert p is not None
    return p


def signed_distance(part: Part, other: Shape | Part, result: coal.DistanceResult) -> float:
    """The signed distance alone (no nearest points fetched)."""
    result.clear()
    return coal.distance(part.geometry, part.pose, other.geometry, other.pose, _REQUEST, result)


def _nearest_within(part: Part, other: Shape | Part, other_name: str, result: coal.DistanceResult | None,
                    within: float) -> Proximity | None:
    """:func:`nearest`, or None when the distance is ``within`` or more (no points fetched then)."""
    if result is None:
        res = coal.DistanceResult()
    else:
        res = result
        res.clear()  # a DistanceResult keeps the minimum over the calls it has seen: start afresh
    d = coal.distance(part.geometry, part.pose, other.geometry, other.pose, _REQUEST, res)
    if not math.isfinite(d):
        raise ArithmeticError(f"non-finite distance between {part.name} and {other_name}")
    if d >= within:
        return None
    # coal: p2 − p1 = d · normal, normal from the first shape (the arm) towards the second
    return Proximity(part.name, part.link, other_name, d, res.getNearestPoint1(), res.getNearestPoint2(), -res.normal)


def proximities(model: ArmCollisionModel, obstacles: list[tuple[str, Shape | Part]], cutoff: float = np.inf,
                bounds: tuple[np.ndarray, np.ndarray] | None = None,
                end_effector_cutoff: float | None = None, groups: list[str] | None = None) -> list[Proximity]:
    """The nearest pair of every (arm part, obstacle) closer than ``cutoff``, and of the
    end-effector parts closer than ``end_effector_cutoff`` the nearest one per obstacle (per
    group of obstacles, ``groups`` naming each obstacle's group).

    ``bounds`` = (centres N×3, radii N) of spheres holding each obstacle. Their gaps to the parts'
    bounding spheres are lower bounds of the distances: pairs whose gap is already beyond the
    cutoff are skipped without running GJK, and beyond ``cutoff`` an end-effector pair is only
    computed while its gap is below the nearest distance found so far for that obstacle (pairs are
    visited by increasing gap), which is all the potential field's repulsion needs of it.
    """
    parts = model.parts
    result = model._result
    if bounds is None or not len(obstacles):
        found = (_nearest_within(part, shape, name, result, cutoff) for part in parts for name, shape in obstacles)
        return [p for p in found if p is not None]
    centers, radii = bounds
    n = len(obstacles)
    gaps = cdist(model.centers, centers) - model.bound_radii[:, None] - radii
    far = cutoff if end_effector_cutoff is None else max(cutoff, end_effector_cutoff)
    candidates = np.flatnonzero(gaps < model.cutoffs(cutoff, far))
    if not len(candidates):
        return []
    candidate_gaps = gaps.ravel()[candidates]
    order = candidate_gaps.argsort()
    end_effector = model._end_effector_flags
    group = list(range(len(obstacles))) if groups is None else groups
    best: dict = {}
    out = []
    for flat, gap in zip(candidates[order].tolist(), candidate_gaps[order].tolist(), strict=True):
        i, j = divmod(flat, n)
        g = group[j]
        if gap >= cutoff and gap >= best.get(g, math.inf):
            continue  # an end-effector pair that cannot be this obstacle's (group's) nearest
        name, shape = obstacles[j]
        p = _nearest_within(parts[i], shape, name, result, far if end_effector[i] else cutoff)
        if p is None:
            continue
        if p.distance < best.get(g, math.inf):
            best[g] = p.distance
        if p.distance < cutoff or p.distance <= best[g]:
            out.append(p)
    return out
