"""Signed distances and nearest points between the arms' links and the obstacles (SPEC §5).

python-fcl (GJK) on convex primitives: capsules for links, cylinder/box for tools, boxes for OBBs.
The fcl objects are built once and only their transforms change each cycle. A collision is
reported as a negative distance, never as a small positive number: fcl's unsigned distance says
"colliding" (−1), then ``fcl.collide`` with contacts gives the penetration depth and normal.
fcl's own signed distance (EPA) is not used: it was seen to spin forever on a small sphere centred
on a capsule's end point, which in a control loop is a frozen arm. Capsule–sphere pairs (a link
and the hand or a safety sphere) have a closed form and do not go through fcl at all.

``p_r`` is the nearest point on the arm, ``p_n`` the one on the obstacle, and
``n̂ = (p_r − p_n)/‖p_r − p_n‖`` points from the obstacle towards the arm (SPEC §6).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import fcl
import numpy as np

from planner.arm_geometry import LinkCapsule, ToolShape
from planner.kinematics import ArmKinematics

_DISTANCE = fcl.DistanceRequest(enable_nearest_points=True)
_CONTACT = fcl.CollisionRequest(enable_contact=True, num_max_contacts=1)


def _z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking z onto ``direction`` (unit), for placing fcl's z-aligned capsules."""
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
class Part:
    """One convex part of an arm: its fcl object and where it sits in its link frame.

    Capsules also keep their segment in {G} (``a``, ``b``) and ``radius`` for the closed forms.
    """

    name: str
    link: int
    obj: fcl.CollisionObject
    R_local: np.ndarray
    p_local: np.ndarray
    half_length: float = 0.0
    radius: float = 0.0  # > 0 for capsules
    bound_radius: float = 0.0  # radius of a sphere about ``center`` that holds the whole part
    a: np.ndarray | None = None
    b: np.ndarray | None = None
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    stale: bool = True  # the fcl object's transform lags the pose until someone needs it

    def set_pose(self, R: np.ndarray, p: np.ndarray) -> None:
        """Record the pose; the fcl transform is only updated when fcl is asked about this part
        (capsule–sphere and capsule–capsule pairs use closed forms and never need it)."""
        self.R = R
        self.center = p
        self.stale = True
        if self.radius > 0.0:
            axis = R[:, 2] * self.half_length
            self.a = p - axis
            self.b = p + axis

    def synced(self) -> fcl.CollisionObject:
        if self.stale:
            self.obj.setTransform(fcl.Transform(self.R, self.center))
            self.stale = False
        return self.obj


@dataclass(frozen=True)
class CapsuleShape:
    """A capsule obstacle (a link of the other arm): closed form against this arm's capsules."""

    part: Part


@dataclass(frozen=True)
class Sphere:
    """A sphere obstacle (the hand, a safety sphere): handled in closed form against capsules."""

    center: np.ndarray
    radius: float
    obj: fcl.CollisionObject


@dataclass(frozen=True, eq=False)
class Proximity:
    """The nearest pair between one arm part and one obstacle (or a part of the other arm)."""

    part: str
    link: int  # the joint index whose frame carries the arm part (for J_c,v)
    other: str
    distance: float  # signed, m: ≤ 0 is a collision
    p_r: np.ndarray  # nearest point on the arm, {G}
    p_n: np.ndarray  # nearest point on the obstacle, {G}

    @functools.cached_property
    def normal(self) -> np.ndarray:
        """n̂: unit vector from the obstacle towards the arm (for a collision: the escape direction)."""
        r = self.p_r - self.p_n
        n = math.sqrt(float(r @ r))
        if n < 1e-12:
            return np.zeros(3)
        return r / n if self.distance >= 0 else -r / n


class ArmCollisionModel:
    """The fcl parts of one arm, placed from its kinematics each cycle."""

    # Parts near the end effector: the potential field's repulsion (eq. 5c) acts on the end
    # effector, so only these need their pairs out to r_c; the others only within the damper range.
    END_EFFECTOR = frozenset({"tool", "wrist_3", "wrist_2"})

    def __init__(self, capsules: list[LinkCapsule], tool: ToolShape | None, flange: np.ndarray) -> None:
        self.parts: list[Part] = []
        for c in capsules:
            axis = c.end - c.start
            length = float(np.linalg.norm(axis))
            R = _z_to(axis / length)
            self.parts.append(Part(c.name, c.link, fcl.CollisionObject(fcl.Capsule(c.radius, length)), R,
                                   0.5 * (c.start + c.end), 0.5 * length, c.radius, 0.5 * length + c.radius))
        if tool is not None:
            if tool.kind == "cylinder":
                geometry = fcl.Cylinder(tool.size[0], tool.size[1])
                bound = float(np.hypot(tool.size[0], 0.5 * tool.size[1]))
            else:
                geometry = fcl.Box(*tool.size)
                bound = float(0.5 * np.linalg.norm(tool.size))
            R_f, p_f = flange[:3, :3], flange[:3, 3]
            self.parts.append(Part("tool", 6, fcl.CollisionObject(geometry), R_f, R_f @ tool.center + p_f,
                                   bound_radius=bound))
        self.centers = np.zeros((len(self.parts), 3))
        self.velocities = np.zeros((len(self.parts), 3))  # of the part centres, from the last two placements
        self._placed_ns = 0
        self.bound_radii = np.array([part.bound_radius for part in self.parts])
        self.end_effector = np.array([part.name in self.END_EFFECTOR for part in self.parts])
        self._segment_a = np.zeros((len(self.parts), 3))
        self._segment_b = np.zeros((len(self.parts), 3))
        self._links = np.array([part.link for part in self.parts], dtype=int)
        self._R_locals = np.array([part.R_local for part in self.parts]).reshape(-1, 3, 3)
        self._p_locals = np.array([part.p_local for part in self.parts]).reshape(-1, 3)
        self._half_lengths = np.array([part.half_length for part in self.parts])  # 0 for tools: a = b = centre
        self._link_R = np.zeros((7, 3, 3))
        self._link_p = np.zeros((7, 3))
        # capsules: the radius about the axis; tools: the bounding radius about the centre
        self._reach = np.array([part.radius if part.radius > 0.0 else part.bound_radius for part in self.parts])

    def lower_bounds(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Lower bounds (parts × obstacles) of the distances: each part's axis segment (capsules)
        or centre (tools) to each obstacle's bounding sphere, less the radii."""
        a, b = self._segment_a, self._segment_b
        ab = b - a
        length2 = np.einsum("ij,ij->i", ab, ab)
        ac = centers[None, :, :] - a[:, None, :]
        t = np.einsum("ijk,ik->ij", ac, ab) / np.maximum(length2, 1e-18)[:, None]
        t = np.clip(t, 0.0, 1.0)
        closest = a[:, None, :] + t[:, :, None] * ab[:, None, :]
        return np.linalg.norm(centers[None, :, :] - closest, axis=2) - self._reach[:, None] - radii[None, :]

    def place(self, kin: ArmKinematics, stamp_ns: int | None = None) -> None:
        """Move every part to where the kinematics (already updated) put its link; with a
        monotonic ``stamp_ns``, also estimate the parts' velocities from the previous placement."""
        oMi = kin.data.oMi
        previous = self.centers.copy() if stamp_ns is not None else None
        # one batched product for every part instead of a few small numpy calls per part
        for j in range(1, 7):
            M = oMi[j]
            self._link_R[j] = M.rotation
            self._link_p[j] = M.translation
        R_links = self._link_R[self._links]
        R = np.einsum("pij,pjk->pik", R_links, self._R_locals)
        centers = np.einsum("pij,pj->pi", R_links, self._p_locals) + self._link_p[self._links]
        axes = R[:, :, 2] * self._half_lengths[:, None]
        self._segment_a = centers - axes
        self._segment_b = centers + axes
        self.centers = centers
        for i, part in enumerate(self.parts):
            part.R = R[i]
            part.center = centers[i]
            part.stale = True
            if part.radius > 0.0:
                part.a = self._segment_a[i]
                part.b = self._segment_b[i]
        if previous is not None and stamp_ns is not None:
            if self._placed_ns and stamp_ns > self._placed_ns:
                self.velocities = (self.centers - previous) / ((stamp_ns - self._placed_ns) * 1e-9)
            self._placed_ns = stamp_ns


def box_object(center: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray) -> fcl.CollisionObject:
    return fcl.CollisionObject(fcl.Box(*(2.0 * np.asarray(half_extents))), fcl.Transform(rotation, center))


def sphere_object(center: np.ndarray, radius: float) -> Sphere:
    center = np.asarray(center, dtype=float)
    return Sphere(center, float(radius), fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(center)))


def closest_on_segment(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    ab = b - a
    denominator = float(ab @ ab)
    t = 0.0 if denominator < 1e-18 else min(max(float((c - a) @ ab) / denominator, 0.0), 1.0)
    return a + t * ab


def _capsule_sphere(part: Part, sphere: Sphere, name: str) -> Proximity:
    """Closed form: the sphere's centre against the capsule's axis segment.

    With n̂ from the sphere's centre towards the nearest axis point, ``p_r = axis − r_c n̂`` and
    ``p_n = centre + r_s n̂`` give ``p_r − p_n = d n̂`` for penetration (d < 0) as well.
    """
    assert part.a is not None and part.b is not None
    axis_point = closest_on_segment(part.a, part.b, sphere.center)
    r = axis_point - sphere.center
    gap = float(np.sqrt(r @ r))
    n = r / gap if gap > 1e-12 else np.array([0.0, 0.0, 1.0])
    return Proximity(part.name, part.link, name, gap - part.radius - sphere.radius,
                     axis_point - part.radius * n, sphere.center + sphere.radius * n)


def closest_between_segments(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments p1q1 and p2q2 (Ericson, Real-Time Collision Detection §5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-18 and e <= 1e-18:
        return p1, p2
    if a <= 1e-18:
        return p1, p2 + min(max(f / e, 0.0), 1.0) * d2
    c = float(d1 @ r)
    if e <= 1e-18:
        return p1 + min(max(-c / a, 0.0), 1.0) * d1, p2
    b = float(d1 @ d2)
    denominator = a * e - b * b
    s = min(max((b * f - c * e) / denominator, 0.0), 1.0) if denominator > 1e-18 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    return p1 + s * d1, p2 + t * d2


def _capsule_capsule(part: Part, other: Part, name: str) -> Proximity:
    assert part.a is not None and part.b is not None and other.a is not None and other.b is not None
    on_part, on_other = closest_between_segments(part.a, part.b, other.a, other.b)
    r = on_part - on_other
    gap = math.sqrt(float(r @ r))
    n = r / gap if gap > 1e-12 else np.array([0.0, 0.0, 1.0])
    return Proximity(part.name, part.link, name, gap - part.radius - other.radius,
                     on_part - part.radius * n, on_other + other.radius * n)


def _penetration(part: Part, other: fcl.CollisionObject, name: str) -> Proximity:
    result = fcl.CollisionResult()
    fcl.collide(part.synced(), other, _CONTACT, result)
    if not result.contacts:  # touching within fcl's tolerance: a zero-distance contact
        return Proximity(part.name, part.link, name, 0.0, part.obj.getTranslation(), part.obj.getTranslation())
    contact = result.contacts[0]
    depth = float(contact.penetration_depth)
    towards_obstacle = np.asarray(contact.normal, dtype=float)
    norm = float(np.linalg.norm(towards_obstacle))
    if norm < 1e-9:  # degenerate contact: escape straight away from the obstacle's centre
        towards_obstacle = np.asarray(other.getTranslation()) - np.asarray(part.obj.getTranslation())
        norm = float(np.linalg.norm(towards_obstacle)) or 1.0
    towards_obstacle = towards_obstacle / norm
    pos = np.asarray(contact.pos, dtype=float)
    # p_r − p_n = depth · (towards the obstacle), so Proximity.normal = −that = the escape direction
    return Proximity(part.name, part.link, name, -depth, pos + 0.5 * depth * towards_obstacle,
                     pos - 0.5 * depth * towards_obstacle)


def nearest(part: Part, other: fcl.CollisionObject | Sphere | CapsuleShape, other_name: str) -> Proximity:
    if isinstance(other, Sphere):
        if part.radius > 0.0:
            return _capsule_sphere(part, other, other_name)
        other = other.obj
    elif isinstance(other, CapsuleShape):
        if part.radius > 0.0 and other.part.radius > 0.0:
            return _capsule_capsule(part, other.part, other_name)
        other = other.part.synced()
    result = fcl.DistanceResult()
    d = fcl.distance(part.synced(), other, _DISTANCE, result)
    if d < 0.0:
        return _penetration(part, other, other_name)
    p_r, p_n = result.nearest_points
    return Proximity(part.name, part.link, other_name, float(d), np.array(p_r), np.array(p_n))


def proximities(model: ArmCollisionModel, obstacles: list[tuple[str, fcl.CollisionObject | Sphere]],
                cutoff: float = np.inf, bounds: tuple[np.ndarray, np.ndarray] | None = None,
                end_effector_cutoff: float | None = None) -> list[Proximity]:
    """The nearest pair of every (arm part, obstacle) closer than ``cutoff``.

    ``bounds`` = (centres N×3, radii N) of spheres holding each obstacle: pairs whose bounding
    spheres are already farther apart than the cutoff are skipped without asking fcl (one numpy
    distance matrix instead of parts × obstacles GJK runs). ``end_effector_cutoff``, if given,
    applies to the end-effector parts instead of ``cutoff``.
    """
    out = []
    if bounds is not None and len(obstacles):
        centers, radii = bounds
        gaps = model.lower_bounds(centers, radii)
        limits = np.full(len(model.parts), cutoff)
        if end_effector_cutoff is not None:
            limits[model.end_effector] = end_effector_cutoff
        cutoffs = limits.tolist()
        parts = model.parts
        for i, j in np.argwhere(gaps < limits[:, None]).tolist():  # plain ints: cheaper to loop over
            name, obj = obstacles[j]
            p = nearest(parts[i], obj, name)
            if p.distance < cutoffs[i]:
                out.append(p)
        return out
    for part in model.parts:
        for name, obj in obstacles:
            p = nearest(part, obj, name)
            if p.distance < cutoff:
                out.append(p)
    return out
