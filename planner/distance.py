"""Signed distances and nearest points between the arms' parts and the obstacles (docs/algorithms.md: distances).

GJK/EPA on convex primitives — capsules for links, cylinder/box for tools, boxes for OBBs, spheres
for the hand and safety spheres, capsules and tools of the other arm — through one of two
backends, chosen by ``planner.distance_backend``. The shapes themselves are described once, as
coal geometries (what the object registry and the arm models build); a backend only answers
queries about them.

``coal`` (the default): the maintained successor of FCL (hpp-fcl), which ships with pinocchio.
coal rather than python-fcl because this runs for every close pair of both arms every control
cycle: one query with nearest points costs ≈ 1.7 µs in coal against ≈ 3.8 µs in python-fcl
(measured here), coal takes the placements as pinocchio SE3s directly, and its signed distance
(EPA) answers penetrations with a depth and an escape normal, where python-fcl returns −1 and its
own EPA was seen to spin forever on a small sphere centred on a capsule's end point (tests keep
that case). Its weak spot, measured: a sphere whose centre is inside the coil's cylinder gets an
EPA depth up to 48 mm off (the fcl backend's is right; a test keeps the case, expected to fail
on coal) — only a hand already deep in the coil.

``fcl``: python-fcl, an independent implementation for a second opinion. What it does, and what
it does not:

- Separated pairs are python-fcl's own distance with nearest points (its ``GST_INDEP`` GJK). A
  rounded shape is queried by its core — a sphere by its centre, a capsule by its axis segment —
  and its radius subtracted: python-fcl's GJK on a capsule itself stops up to 0.6 mm long, on the
  cores it agrees with coal to 1e-15 m. Measured against coal over 60 000 random poses: every pair
  kind without the coil within 5e-7 m, but the transducer's box against a box (3 of 5 700 pairs
  off, by up to 63 µm); the coil's cylinder, which has no core, up to 0.7 mm long
  against a box and 1.8 mm against a capsule (long: the clearance reported is too large by that
  much), normals up to 7° off (coal is within 1e-6 m). Cores nearer than 1 nm are a contact, below.
- Contact and penetration: python-fcl answers −1, without a depth, and its signed-distance EPA is
  never asked. The depth is computed here from the cores: for two rounded shapes in closed form
  (segment–segment); otherwise as the smallest overlap over the separating axes of the cores'
  polytopes — exact for a sphere or a capsule against a box and for box–box; a cylinder enters as
  its circumscribed 64-gon prism, so its depth errs by at most 0.12 % of its radius (72 µm on the
  60 mm coil), on the deep side. In a polytope penetration the point reported on the arm is the
  centre of the arm's deepest feature along n̂ (vertex, edge or face), not necessarily inside the
  overlap.
- Only spheres, capsules, boxes and cylinders (every shape built here): any other coal geometry
  is refused (TypeError).

A collision is a negative distance, never a small positive number. ``p_r`` is the nearest point
on the arm, ``p_n`` the one on the obstacle, ``p_r − p_n = d n̂``, and ``n̂`` points from the
obstacle towards the arm — for a penetration, the direction the arm must move to get out.

Broadphase: before any GJK, one distance matrix between bounding spheres (parts × obstacles)
discards every pair that cannot be within its cutoff, so the cost grows with the pairs that
matter, not with parts × obstacles. Of the pairs computed, only those kept fetch their nearest
points (:meth:`DistanceBackend.last`), and coal keeps one solver per geometry pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import coal
import fcl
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


class DistanceBackend(Protocol):
    """What the planner asks of a distance backend (one instance per arm: it keeps scratch state).

    ``distance`` answers one pair and keeps it; ``last`` then gives that pair's nearest points as a
    :class:`Proximity` — fetched only for the pairs the caller keeps."""

    name: str

    def distance(self, part: Part, other: Shape | Part) -> float: ...

    def last(self, part: Part, other_name: str) -> Proximity: ...

    def signed_distance(self, part: Part, other: Shape | Part) -> float: ...

    def nearest_within(self, part: Part, other: Shape | Part, other_name: str, within: float
                       ) -> Proximity | None: ...


class CoalDistance:
    """coal's GJK, and its EPA for penetrations (depth and escape normal).

    Each (part, obstacle) geometry pair keeps its ``coal.ComputeDistance``: the shape pair's solver
    looked up once instead of at every call (≈ 1.7 µs a query against ≈ 2.9 µs through
    ``coal.distance``, answers bitwise the same). The functors hold raw pointers to the two
    geometries, so the cache holds the geometries too (its keys).
    """

    name = "coal"

    def __init__(self) -> None:
        self._result = coal.DistanceResult()
        self._functors: dict[coal.CollisionGeometry, dict[coal.CollisionGeometry, coal.ComputeDistance]] = {}

    def _functor(self, a: coal.CollisionGeometry, b: coal.CollisionGeometry) -> coal.ComputeDistance:
        per_part = self._functors.get(a)
        if per_part is None:
            if len(self._functors) >= 64:  # an arm has a dozen parts; a caller of nearest() may make many
                self._functors.clear()
            per_part = self._functors[a] = {}
        functor = per_part.get(b)
        if functor is None:
            if len(per_part) >= 256:  # the hand's sphere is built anew every frame
                per_part.clear()
            functor = per_part[b] = coal.ComputeDistance(a, b)
        return functor

    def distance(self, part: Part, other: Shape | Part) -> float:
        """The signed distance of the pair; :meth:`last` has its points until the next query."""
        res = self._result
        res.clear()  # a DistanceResult keeps the minimum over the calls it has seen: start afresh
        per_part = self._functors.get(part.geometry)
        functor = None if per_part is None else per_part.get(other.geometry)
        if functor is None:
            functor = self._functor(part.geometry, other.geometry)
        d = functor(part.pose, other.pose, _REQUEST, res)
        if not math.isfinite(d):
            raise ArithmeticError(f"non-finite distance between {part.name} and {other.geometry}")
        return d

    def last(self, part: Part, other_name: str) -> Proximity:
        res = self._result
        # coal: p2 − p1 = d · normal, normal from the first shape (the arm) towards the second. (res.normal
        # is a view of the result, which the next query overwrites: the negation is the copy kept.)
        return Proximity(part.name, part.link, other_name, res.min_distance, res.getNearestPoint1(),
                         res.getNearestPoint2(), -res.normal)

    signed_distance = distance

    def nearest_within(self, part: Part, other: Shape | Part, other_name: str, within: float) -> Proximity | None:
        """The pair's Proximity, or None when the distance is ``within`` or more (no points fetched then)."""
        return None if self.distance(part, other) >= within else self.last(part, other_name)


# ---- python-fcl ----------------------------------------------------------------------------------

_FCL_REQUEST = fcl.DistanceRequest(enable_nearest_points=True, gjk_solver_type=fcl.GJKSolverType.GST_INDEP)
_FCL_CONTACT = 1e-9  # cores nearer than this (python-fcl: −1 when they overlap) are a contact
_PRISM_SIDES = 64  # a cylinder's penetration depth is computed on its circumscribed prism
_NO_DIRECTIONS = np.zeros((0, 3))
_Z = np.array([[0.0, 0.0, 1.0]])


@dataclass(eq=False, slots=True)
class _FclShape:
    """A coal geometry as the fcl backend sees it: a python-fcl object for its core (a sphere's
    centre, a capsule's axis, or the shape itself), the rounding radius around that core, and the
    core as a polytope in the shape's frame (vertices, face normals, edge directions) for the
    separating-axis depth."""

    geometry: coal.ShapeBase  # kept alive: the cache is keyed on its id
    core: fcl.CollisionObject
    radius: float
    rounded: bool  # the core is a point or a segment (sphere, capsule)
    vertices: np.ndarray
    faces: np.ndarray
    edges: np.ndarray


def _fcl_shape(geometry: coal.ShapeBase) -> _FclShape:
    identity = fcl.Transform()
    if isinstance(geometry, coal.Sphere):
        return _FclShape(geometry, fcl.CollisionObject(fcl.Sphere(0.0), identity), float(geometry.radius), True,
                         np.zeros((1, 3)), _NO_DIRECTIONS, _NO_DIRECTIONS)
    if isinstance(geometry, coal.Capsule):
        h = float(geometry.halfLength)
        return _FclShape(geometry, fcl.CollisionObject(fcl.Capsule(0.0, 2.0 * h), identity), float(geometry.radius),
                         True, np.array([[0.0, 0.0, -h], [0.0, 0.0, h]]), _NO_DIRECTIONS, _Z)
    if isinstance(geometry, coal.Box):
        half = np.asarray(geometry.halfSide, dtype=float)
        corners = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)]) * half
        return _FclShape(geometry, fcl.CollisionObject(fcl.Box(*(2.0 * half)), identity), 0.0, False, corners,
                         np.eye(3), np.eye(3))
    if isinstance(geometry, coal.Cylinder):
        r, h = float(geometry.radius), float(geometry.halfLength)
        n = _PRISM_SIDES
        angles = 2.0 * np.pi * np.arange(n) / n  # face normals; the vertices sit between them
        ring = (r / math.cos(math.pi / n)) * np.column_stack([np.cos(angles + math.pi / n),
                                                             np.sin(angles + math.pi / n)])
        vertices = np.vstack([np.column_stack([ring, np.full(n, z)]) for z in (-h, h)])
        normals = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(n)])
        edges = np.column_stack([-np.sin(angles[: n // 2]), np.cos(angles[: n // 2]), np.zeros(n // 2)])
        return _FclShape(geometry, fcl.CollisionObject(fcl.Cylinder(r, 2.0 * h), identity), 0.0, False, vertices,
                         np.vstack([normals, _Z]), np.vstack([edges, _Z]))
    raise TypeError(f"the fcl distance backend has no {type(geometry).__name__}")


def _closest_between_segments(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
    """The closest points of segments p1q1 and p2q2, either of which may be a point: the
    clamped minimum of the squared distance over both parameters."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-24 and e <= 1e-24:
        return p1, p2
    if a <= 1e-24:
        return p1, p2 + min(max(f / e, 0.0), 1.0) * d2
    c = float(d1 @ r)
    if e <= 1e-24:
        return p1 + min(max(-c / a, 0.0), 1.0) * d1, p2
    b = float(d1 @ d2)
    denominator = a * e - b * b
    s = min(max((b * f - c * e) / denominator, 0.0), 1.0) if denominator > 1e-24 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    return p1 + s * d1, p2 + t * d2


def _crossing_normal(d1: np.ndarray, d2: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """A unit escape direction for two cores that meet: across both segments, or across the one
    segment there is; the side with a positive component along ``towards`` (centre to centre)."""
    n = np.cross(d1, d2)
    if float(n @ n) < 1e-18:
        axis = d1 if float(d1 @ d1) >= float(d2 @ d2) else d2
        if float(axis @ axis) < 1e-24:
            axis = towards if float(towards @ towards) > 1e-24 else np.array([1.0, 0.0, 0.0])
        n = np.cross(axis, np.eye(3)[int(np.argmin(np.abs(axis)))])
    n = n / math.sqrt(float(n @ n))
    return -n if float(n @ towards) < 0.0 else n


def _separating_axis(va: np.ndarray, fa: np.ndarray, ea: np.ndarray, vb: np.ndarray, fb: np.ndarray,
                     eb: np.ndarray) -> tuple[float, np.ndarray]:
    """(depth, n̂) of two convex polytopes given by world vertices, face normals and edge
    directions: the shortest translation of A along n̂ that clears B. The candidates — both
    sets of face normals and every edge × edge — hold every face normal of the Minkowski
    difference, so the minimum over them is the exact penetration depth (negative: apart)."""
    axes = [fa, fb]
    if len(ea) and len(eb):
        crossed = np.cross(ea[:, None, :], eb[None, :, :]).reshape(-1, 3)
        norms = np.linalg.norm(crossed, axis=1)
        keep = norms > 1e-9
        axes.append(crossed[keep] / norms[keep, None])
    u = np.vstack(axes)
    u = np.vstack([u, -u])
    overlap = (vb @ u.T).max(axis=0) - (va @ u.T).min(axis=0)
    k = int(np.argmin(overlap))
    return float(overlap[k]), u[k]


class FclDistance:
    """python-fcl's GJK for separated pairs, a computed depth for contacts (see the module docstring)."""

    name = "fcl"

    def __init__(self) -> None:
        self._shapes: dict[int, _FclShape] = {}
        self._last: tuple[float, np.ndarray, np.ndarray, np.ndarray] = (math.inf, _Z[0], _Z[0], _Z[0])

    def _shape(self, geometry: coal.ShapeBase) -> _FclShape:
        shape = self._shapes.get(id(geometry))
        if shape is None or shape.geometry is not geometry:
            if len(self._shapes) >= 512:  # the hand's sphere is built anew every frame
                self._shapes.clear()
            shape = self._shapes[id(geometry)] = _fcl_shape(geometry)
        return shape

    def distance(self, part: Part, other: Shape | Part) -> float:
        self._last = self._query(part, other, math.inf)
        return self._last[0]

    def last(self, part: Part, other_name: str) -> Proximity:
        return Proximity(part.name, part.link, other_name, *self._last)

    signed_distance = distance

    def nearest_within(self, part: Part, other: Shape | Part, other_name: str, within: float) -> Proximity | None:
        d, p_r, p_n, n = self._query(part, other, within)
        if d >= within:
            return None
        return Proximity(part.name, part.link, other_name, d, p_r, p_n, n)

    def _query(self, part: Part, other: Shape | Part, within: float
               ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        a, b = self._shape(part.geometry), self._shape(other.geometry)
        A, B = part.pose, other.pose
        a.core.setTransform(fcl.Transform(A.rotation, A.translation))
        b.core.setTransform(fcl.Transform(B.rotation, B.translation))
        result = fcl.DistanceResult()  # python-fcl keeps the minimum over the calls a result has seen
        gap = fcl.distance(a.core, b.core, _FCL_REQUEST, result)
        if not math.isfinite(gap):
            raise ArithmeticError(f"non-finite distance between {part.name} and {other.geometry}")
        rounding = a.radius + b.radius
        if gap > _FCL_CONTACT:
            if gap - rounding >= within:
                return gap - rounding, _NO_DIRECTIONS, _NO_DIRECTIONS, _NO_DIRECTIONS
            on_a, on_b = (np.asarray(p, dtype=float) for p in result.nearest_points)
            v = on_a - on_b
            length = math.sqrt(float(v @ v))
            n = v / length
            return length - rounding, on_a - a.radius * n, on_b + b.radius * n, n
        return self._contact(a, A, b, B)

    @staticmethod
    def _contact(a: _FclShape, A: pin.SE3, b: _FclShape, B: pin.SE3
                 ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The cores touch or overlap: the depth from the cores, as python-fcl gives none."""
        RA, RB = A.rotation, B.rotation
        va = a.vertices @ RA.T + A.translation
        vb = b.vertices @ RB.T + B.translation
        if a.rounded and b.rounded:
            on_a, on_b = _closest_between_segments(va[0], va[-1], vb[0], vb[-1])
            v = on_a - on_b
            length = math.sqrt(float(v @ v))
            if length > 1e-12:
                n = v / length
            else:
                n = _crossing_normal(va[-1] - va[0], vb[-1] - vb[0], A.translation - B.translation)
            d = length - a.radius - b.radius
            return d, on_a - a.radius * n, on_b + b.radius * n, n
        depth, n = _separating_axis(va, a.faces @ RA.T, a.edges @ RA.T, vb, b.faces @ RB.T, b.edges @ RB.T)
        along = va @ n
        deepest = va[along <= along.min() + 1e-9].mean(axis=0)
        d = -depth - a.radius - b.radius
        p_r = deepest - a.radius * n
        return d, p_r, p_r - d * n, n


DISTANCE_BACKENDS: dict[str, type[CoalDistance] | type[FclDistance]] = {"coal": CoalDistance, "fcl": FclDistance}
_SHARED: dict[str, DistanceBackend] = {}


def distance_backend(backend: str | DistanceBackend) -> DistanceBackend:
    """A backend by name (a fresh instance: each arm keeps its own scratch state), or as given."""
    if not isinstance(backend, str):
        return backend
    try:
        return DISTANCE_BACKENDS[backend]()
    except KeyError:
        raise ValueError(f"unknown distance backend {backend!r}: one of {sorted(DISTANCE_BACKENDS)}") from None


def _shared(backend: str | DistanceBackend) -> DistanceBackend:
    if not isinstance(backend, str):
        return backend
    found = _SHARED.get(backend)
    if found is None:
        found = _SHARED[backend] = distance_backend(backend)
    return found


class ArmCollisionModel:
    """The convex parts of one arm, placed from its kinematics each cycle."""

    # Parts near the end effector: the potential field's repulsion (eq. 5c) acts on the end
    # effector, so only these need their pairs out to r_c; the others only within the damper range.
    END_EFFECTOR = frozenset({"tool", "wrist_3", "wrist_2"})

    def __init__(self, capsules: list[LinkCapsule], tool: ToolShape | None, flange: np.ndarray,
                 backend: str | DistanceBackend = "coal") -> None:
        self.parts: list[Part] = [capsule_part(c.name, c.link, c.start, c.end, c.radius) for c in capsules]
        if tool is not None:
            self.parts.append(tool_part(tool, flange))
        self.centers = np.zeros((len(self.parts), 3))
        self.placements = np.tile(np.eye(4), (len(self.parts), 1, 1))
        self.velocities = np.zeros((len(self.parts), 3))  # of the part centres, from the last two placements
        self._placed_ns = 0
        self.bound_radii = np.array([part.bound_radius for part in self.parts])
        self.end_effector = np.array([part.name in self.END_EFFECTOR for part in self.parts])
        self._end_effector_flags = self.end_effector.tolist()  # the same, for the pair loop
        # the distinct joints carrying parts, and per part (index into them, local placement)
        self._links = sorted({part.link for part in self.parts})
        self._placement = [(self._links.index(part.link), part.local) for part in self.parts]
        self.distance: DistanceBackend = distance_backend(backend)
        self._cutoffs: dict[tuple[float, float], np.ndarray] = {}

    def set_backend(self, backend: str | DistanceBackend) -> None:
        """Answer the distance queries with another backend (``coal`` or ``fcl``) from now on."""
        self.distance = distance_backend(backend)

    def place(self, kin: ArmKinematics, stamp_ns: int | None = None) -> None:
        """Move every part to where the kinematics (already updated) put its link; with a
        monotonic ``stamp_ns``, also estimate the parts' velocities from the previous placement."""
        oMi = kin.data.oMi
        frames = [oMi[link] for link in self._links]
        poses = [frames[k].act(local) for k, local in self._placement]  # act ≡ oMi · local, a little cheaper
        for part, pose in zip(self.parts, poses, strict=True):
            part.pose = pose
        previous = self.centers
        # every placement as one (parts × 4 × 4) array: one conversion per part, for the centres
        # here and for whoever publishes the parts (armm_server/arms/shm.py)
        self.placements = np.array([pose.homogeneous for pose in poses]).reshape(-1, 4, 4)
        self.centers = np.ascontiguousarray(self.placements[:, :3, 3])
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
        p = self.distance.nearest_within(part, other, other_name, math.inf)
        assert p is not None
        return p

    def min_distance(self, other: Shape | Part) -> float:
        """The smallest signed distance from any part to ``other``."""
        signed = self.distance.signed_distance
        return min(signed(part, other) for part in self.parts)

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


def nearest(part: Part, other: Shape | Part, other_name: str, backend: str | DistanceBackend = "coal"
            ) -> Proximity:
    """Signed distance and nearest points of one (part, obstacle) pair. ``other`` may be a part
    of the other arm."""
    p = _shared(backend).nearest_within(part, other, other_name, math.inf)
    assert p is not None
    return p


def signed_distance(part: Part, other: Shape | Part, backend: str | DistanceBackend = "coal") -> float:
    """The signed distance alone (no nearest points fetched)."""
    return _shared(backend).signed_distance(part, other)


def proximities(model: ArmCollisionModel, obstacles: list[tuple[str, Shape | Part]], cutoff: float = np.inf,
                bounds: tuple[np.ndarray, np.ndarray] | None = None,
                end_effector_cutoff: float | None = None, groups: list[str] | None = None) -> list[Proximity]:
    """The nearest pair of every (arm part, obstacle) closer than ``cutoff``, and of the
    end-effector parts closer than ``end_effector_cutoff`` the nearest one per obstacle (per
    group of obstacles, ``groups`` naming each obstacle's group).

    ``bounds`` = (centres N×3, radii N) of spheres holding each obstacle. Two lower bounds of each
    pair's distance come from them: the gap between the part's bounding sphere and the
    obstacle's, which orders the pairs, and the tighter one of :meth:`ArmCollisionModel.lower_bounds`
    (a capsule's axis, not its bounding sphere), which skips them: pairs whose bound is already
    beyond the cutoff are not computed, and beyond ``cutoff`` an end-effector pair is only computed
    while its bound is below the nearest distance found so far for that obstacle (pairs are visited
    by increasing gap), which is all the potential field's repulsion needs of it. (A skipped pair
    is one that would not have been kept: the same pairs as without the tighter bound, bar exact
    ties, in fewer queries.)
    """
    parts = model.parts
    backend = model.distance
    if bounds is None or not len(obstacles):
        found = (backend.nearest_within(part, shape, name, cutoff) for part in parts for name, shape in obstacles)
        return [p for p in found if p is not None]
    centers, radii = bounds
    n = len(obstacles)
    gaps = cdist(model.centers, centers) - model.bound_radii[:, None] - radii
    tight = model.lower_bounds(centers, radii)
    far = cutoff if end_effector_cutoff is None else max(cutoff, end_effector_cutoff)
    candidates = np.flatnonzero(tight < model.cutoffs(cutoff, far))
    if not len(candidates):
        return []
    candidate_gaps = gaps.ravel()[candidates]
    order = candidate_gaps.argsort(kind="stable")  # ties in candidate order (the compiled step's too)
    end_effector = model._end_effector_flags
    distance, last = backend.distance, backend.last
    group = list(range(len(obstacles))) if groups is None else groups
    best: dict = {}
    out = []
    ordered = candidates[order]
    for flat, bound in zip(ordered.tolist(), tight.ravel()[ordered].tolist(), strict=True):
        i, j = divmod(flat, n)
        g = group[j]
        if bound >= cutoff and bound >= best.get(g, math.inf):
            continue  # an end-effector pair that cannot be this obstacle's (group's) nearest
        name, shape = obstacles[j]
        part = parts[i]
        d = distance(part, shape)
        if d >= (far if end_effector[i] else cutoff):
            continue
        nearest_so_far = best.get(g, math.inf)
        if d < nearest_so_far:
            best[g] = nearest_so_far = d
        if d < cutoff or d <= nearest_so_far:  # the points are fetched for the pairs kept only
            out.append(last(part, name))
    return out
