"""Distances and nearest points of both backends (coal, python-fcl) against independent truths:
dense sampling, closed forms (point–segment, Ericson's segment–segment, a point in a cylinder) and
the other backend's implementation. Every test that takes ``backend`` runs for both."""

from __future__ import annotations

import functools

import coal
import fcl
import numpy as np
import pytest

from armm_server.config import PlannerConfig
from planner.arm_geometry import coil_tool, probe_tool, ur_capsules
from planner.distance import (
    DISTANCE_BACKENDS,
    ArmCollisionModel,
    Part,
    box_shape,
    capsule_part,
    nearest,
    proximities,
    sphere_shape,
)
from planner.kinematics import ArmKinematics
from planner.se3 import rotvec_to_matrix

RNG = np.random.default_rng(5)

# python-fcl's GJK on a cylinder (the coil) stops short of the minimum: up to 0.7 mm long against
# a box over 60 000 random poses (coal: within 1e-6 m). Every other pair kind is held to coal's bounds.
CYLINDER_SLACK = {"coal": 2e-6, "fcl": 1e-3}


@pytest.fixture(params=sorted(DISTANCE_BACKENDS))
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


def other_distance(part: Part, other: Part, backend: str) -> float:
    """The same distance by the other implementation: python-fcl for coal, coal for the fcl backend."""
    if backend == "fcl":
        return nearest(part, other.shape(), "other", "coal").distance
    return fcl.distance(fcl_object(part), fcl_object(other), fcl.DistanceRequest(), fcl.DistanceResult())


def capsule(start: np.ndarray, end: np.ndarray, radius: float) -> Part:
    """A capsule placed in {G} as given (its link frame is the world frame)."""
    return capsule_part("capsule", 1, start, end, radius)


def fcl_object(part: Part) -> fcl.CollisionObject:
    """The same part in python-fcl, the independent GJK implementation."""
    g = part.geometry
    if part.radius > 0.0:
        shape = fcl.Capsule(part.radius, 2.0 * part.half_length)
    elif isinstance(g, coal.Cylinder):
        shape = fcl.Cylinder(g.radius, 2.0 * g.halfLength)
    else:
        shape = fcl.Box(*(2.0 * np.asarray(g.halfSide)))
    return fcl.CollisionObject(shape, fcl.Transform(part.pose.rotation, part.pose.translation))


def closest_on_segment(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    ab = b - a
    t = min(max(float((c - a) @ ab) / float(ab @ ab), 0.0), 1.0)
    return a + t * ab


def closest_between_segments(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments p1q1 and p2q2 (Ericson, Real-Time Collision Detection §5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f, c, b = float(d1 @ d1), float(d2 @ d2), float(d2 @ r), float(d1 @ r), float(d1 @ d2)
    denominator = a * e - b * b
    s = min(max((b * f - c * e) / denominator, 0.0), 1.0) if denominator > 1e-18 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    return p1 + s * d1, p2 + t * d2


def point_box_distance(points: np.ndarray, center: np.ndarray, R: np.ndarray, half: np.ndarray) -> np.ndarray:
    local = (points - center) @ R
    outside = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(outside, axis=1)


def test_the_configured_backends_are_the_ones_there_are() -> None:
    choices = PlannerConfig.model_fields["distance_backend"].annotation.__args__  # type: ignore[union-attr]
    assert set(choices) == set(DISTANCE_BACKENDS)
    assert PlannerConfig().distance_backend == "coal"
    with pytest.raises(ValueError):
        ArmCollisionModel([], None, np.eye(4), backend="bullet")


def test_capsule_box_distance_matches_dense_sampling_of_the_segment(backend: str) -> None:
    checked = 0
    for _ in range(60):
        center = RNG.uniform(-0.2, 0.2, 3)
        R = rotvec_to_matrix(RNG.normal(size=3))
        half = RNG.uniform(0.03, 0.15, 3)
        start = RNG.uniform(-0.6, 0.6, 3)
        end = start + RNG.normal(size=3) * 0.2
        radius = RNG.uniform(0.02, 0.06)
        ts = np.linspace(0.0, 1.0, 4001)[:, None]
        segment = start + ts * (end - start)
        truth = float(point_box_distance(segment, center, R, half).min()) - radius
        if truth <= 0.005:
            continue
        p = nearest(capsule(start, end, radius), box_shape(center, R, half), "box", backend)
        assert p.distance == pytest.approx(truth, abs=2e-5)
        assert np.linalg.norm(p.p_r - p.p_n) == pytest.approx(p.distance, abs=1e-5)
        # p_n lies on the box surface, p_r on the capsule surface
        assert point_box_distance(p.p_n[None], center, R, half)[0] < 1e-5
        seg_dist = np.min(np.linalg.norm(segment - p.p_r, axis=1))
        assert seg_dist == pytest.approx(radius, abs=1e-4)
        # n̂ points from the obstacle towards the arm: moving p_r along it increases the distance
        assert point_box_distance((p.p_r + 1e-3 * p.normal)[None], center, R, half)[0] > \
            point_box_distance(p.p_r[None], center, R, half)[0]
        checked += 1
    assert checked > 30


def test_capsule_sphere_distance_closed_form(backend: str) -> None:
    for _ in range(100):
        start, end = RNG.uniform(-0.5, 0.5, 3), RNG.uniform(-0.5, 0.5, 3)
        c, r1, r2 = RNG.uniform(-0.8, 0.8, 3), RNG.uniform(0.02, 0.06), RNG.uniform(0.05, 0.2)
        t = np.clip((c - start) @ (end - start) / ((end - start) @ (end - start)), 0.0, 1.0)
        truth = float(np.linalg.norm(start + t * (end - start) - c)) - r1 - r2
        p = nearest(capsule(start, end, r1), sphere_shape(c, r2), "sphere", backend)
        assert p.distance == pytest.approx(truth, abs=2e-5 if truth > 0 else 1e-6)
        n = closest_on_segment(start, end, c) - c
        np.testing.assert_allclose(p.normal, n / np.linalg.norm(n), atol=1e-6)  # also when colliding
        np.testing.assert_allclose(p.p_r - p.p_n, p.distance * p.normal, atol=1e-9)


def test_penetration_is_a_negative_distance_with_an_escape_normal(backend: str) -> None:
    part = capsule(np.array([0.0, 0.0, 0.25]), np.array([0.0, 0.0, 0.6]), 0.05)
    box = box_shape(np.zeros(3), np.eye(3), np.array([0.2, 0.2, 0.25]))  # top at z = 0.25
    p = nearest(part, box, "box", backend)
    assert p.distance == pytest.approx(-0.05, abs=1e-4)  # capsule bottom at z = 0.20
    np.testing.assert_allclose(p.normal, [0, 0, 1], atol=1e-3)  # out of the box is up


def test_a_reused_result_answers_each_pair_afresh(backend: str) -> None:
    """A DistanceResult (coal's and python-fcl's) keeps the minimum over every call it saw (it
    serves broadphase): a farther pair after a nearer one must still get its own points and normal."""
    model = ArmCollisionModel([], coil_tool(0.06, 0.15), np.eye(4), backend=backend)
    near, far = capsule(np.zeros(3), np.array([0.0, 0.0, 0.3]), 0.05), capsule(np.zeros(3), np.array([0, 0, 0.3]), 0.05)
    near.set_pose(np.eye(3), np.array([0.3, 0.0, 0.0]))
    far.set_pose(np.eye(3), np.array([0.0, -0.8, 0.0]))
    box = box_shape(np.zeros(3), np.eye(3), np.full(3, 0.1))
    first, second = model.nearest(near, box, "box"), model.nearest(far, box, "box")
    assert second.distance == pytest.approx(0.8 - 0.1 - 0.05)
    np.testing.assert_allclose(second.normal, [0.0, -1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(second.p_r - second.p_n, second.distance * second.normal, atol=1e-9)
    assert first.normal[0] == pytest.approx(1.0)


def test_arm_parts_follow_the_kinematics(backend: str) -> None:
    kin = ArmKinematics("ur5")
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur5"), coil_tool(0.06, 0.15), flange, backend=backend)
    for _ in range(10):
        q = RNG.uniform(-np.pi, np.pi, 6)
        kin.update(q)
        model.place(kin)
        # a tiny sphere at joint 6's origin touches the wrist_3 capsule's axis: distance −r − r_s
        probe = sphere_shape(kin.joint_origin(6), 1e-3)
        wrist_3 = next(p for p in model.parts if p.name == "wrist_3")
        assert model.nearest(wrist_3, probe, "probe").distance == pytest.approx(-0.045 - 1e-3, abs=2e-3)
        # a sphere far along the flange axis beyond the coil: distance to the tool = gap
        pose = kin.data.oMi[6] * kin.model.frames[kin.model.getFrameId("flange")].placement
        far = pose.translation + pose.rotation[:, 2] * 0.5
        tool = next(p for p in model.parts if p.name == "tool")
        assert model.nearest(tool, sphere_shape(far, 0.01), "far").distance == pytest.approx(0.5 - 0.15 - 0.01,
                                                                                               abs=1e-4)


def test_proximities_filters_by_cutoff(backend: str) -> None:
    kin = ArmKinematics("ur10")
    kin.update(np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]))
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), None, flange, backend=backend)
    model.place(kin)
    near_box = box_shape(kin.tcp_position() - np.array([0.0, 0.0, 0.3]), np.eye(3), np.array([0.05, 0.05, 0.05]))
    far_box = box_shape(np.array([5.0, 5.0, 5.0]), np.eye(3), np.array([0.05, 0.05, 0.05]))
    close = proximities(model, [("near", near_box), ("far", far_box)], cutoff=0.5)
    assert close and all(p.other == "near" and p.distance < 0.5 for p in close)
    assert len(proximities(model, [("near", near_box), ("far", far_box)])) == 2 * len(model.parts)


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_capsule_chain_is_connected(model: str) -> None:
    """The upper arm ends where the elbow housing starts, the forearm where wrist 1 starts."""
    kin = ArmKinematics(model)
    kin.update(RNG.uniform(-np.pi, np.pi, 6))
    caps = {c.name: c for c in ur_capsules(model)}

    def world(c, point):
        M = kin.data.oMi[c.link]
        return M.rotation @ point + M.translation

    np.testing.assert_allclose(world(caps["upper_arm"], caps["upper_arm"].end),
                               world(caps["elbow"], caps["elbow"].end), atol=1e-12)
    np.testing.assert_allclose(world(caps["forearm"], caps["forearm"].end),
                               world(caps["wrist_1"], caps["wrist_1"].start), atol=1e-12)
    np.testing.assert_allclose(world(caps["wrist_1"], caps["wrist_1"].end), kin.joint_origin(5), atol=1e-12)


def test_a_tiny_sphere_on_a_capsule_end_point_does_not_hang(backend: str) -> None:
    """python-fcl's EPA spun forever on this (the fcl backend never asks it); both answer with the exact depth."""
    part = capsule(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0823]), 0.045)
    p = nearest(part, sphere_shape(np.zeros(3), 1e-3), "probe", backend)
    assert p.distance == pytest.approx(-0.046)
    assert np.linalg.norm(p.normal) == pytest.approx(1.0)


def test_box_penetration_depth_and_escape_direction(backend: str) -> None:
    box = box_shape(np.zeros(3), np.eye(3), np.array([0.2, 0.2, 0.25]))
    model = ArmCollisionModel([], coil_tool(0.06, 0.15), np.eye(4), backend=backend)
    part = model.parts[0]
    part.set_pose(np.eye(3), np.array([0.0, 0.0, 0.3]))  # cylinder z ∈ [0.225, 0.375]: 25 mm inside the box
    p = model.nearest(part, box, "box")
    assert p.distance == pytest.approx(-0.025, abs=1e-6)
    np.testing.assert_allclose(p.normal, [0, 0, 1], atol=1e-6)


def test_random_penetrations_always_answer_with_a_negative_distance(backend: str) -> None:
    rng = np.random.default_rng(99)
    for _ in range(3000):
        start = rng.uniform(-0.3, 0.3, 3)
        part = capsule(start, start + rng.normal(size=3) * 0.2, rng.uniform(0.01, 0.06))
        half = rng.uniform(0.01, 0.2, 3)
        box = box_shape(rng.uniform(-0.1, 0.1, 3), rotvec_to_matrix(rng.normal(size=3)), half)
        p = nearest(part, box, "box", backend)
        assert np.isfinite(p.distance) and np.linalg.norm(p.normal) == pytest.approx(1.0)
        fcl_box = fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform(box.pose.rotation, box.pose.translation))
        colliding = fcl.collide(fcl_object(part), fcl_box, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        assert (p.distance <= 0.0) == colliding or abs(p.distance) < 1e-6
        if p.distance < -1e-4:
            # the depth is the shortest way out: moving the capsule by it along n̂ just separates it,
            # moving it by a little less leaves it colliding
            for scale, outside in ((1.0 + 1e-3, True), (0.9, False)):
                moved = Part("moved", 1, part.geometry, part.pose, part.half_length, part.radius)
                moved.set_pose(part.pose.rotation, part.pose.translation - scale * p.distance * p.normal)
                assert (nearest(moved, box, "box", backend).distance > -1e-9) == outside


def test_capsule_capsule_matches_the_closed_form_and_the_other_backend(backend: str) -> None:
    rng = np.random.default_rng(23)
    for _ in range(300):
        a1, a2 = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        b1, b2 = a1 + rng.normal(size=3) * 0.2, a2 + rng.normal(size=3) * 0.2
        r1, r2 = rng.uniform(0.02, 0.06), rng.uniform(0.02, 0.06)
        one, two = capsule(a1, b1, r1), capsule(a2, b2, r2)
        p = nearest(one, two.shape(), "two", backend)
        on_one, on_two = closest_between_segments(a1, b1, a2, b2)
        truth = float(np.linalg.norm(on_one - on_two)) - r1 - r2
        assert p.distance == pytest.approx(truth, abs=1e-6)
        np.testing.assert_allclose(p.p_r - p.p_n, p.distance * p.normal, atol=1e-9)
        by_other = other_distance(one, two, backend)
        if by_other > 1e-4:
            assert p.distance == pytest.approx(by_other, abs=1e-5)


def cylinder_surface(radius: float, length: float, pitch: float = 5e-4) -> np.ndarray:
    """Points on a z-aligned cylinder's side and caps, about ``pitch`` apart."""
    theta = np.linspace(0.0, 2.0 * np.pi, int(2 * np.pi * radius / pitch), endpoint=False)
    z = np.linspace(-0.5 * length, 0.5 * length, int(length / pitch) + 1)
    side = np.stack(np.meshgrid(radius * np.cos(theta), z, indexing="ij"), -1).reshape(-1, 2)
    side = np.column_stack([side[:, 0], np.repeat(radius * np.sin(theta), len(z)), side[:, 1]])
    r = np.linspace(0.0, radius, int(radius / pitch) + 1)
    disc = np.column_stack([np.outer(r, np.cos(theta)).ravel(), np.outer(r, np.sin(theta)).ravel()])
    caps = [np.column_stack([disc, np.full(len(disc), s * 0.5 * length)]) for s in (-1.0, 1.0)]
    return np.vstack([side, *caps])


@functools.cache
def sampled_cylinder_box_cases() -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]]:
    """40 random (coil pose, box) cases and their distance over the coil's sampled surface,
    computed once for both backends (the sampling is the slow part)."""
    rng = np.random.default_rng(31)
    surface = cylinder_surface(0.06, 0.15)
    cases = []
    for _ in range(40):
        rotation, position = rotvec_to_matrix(rng.normal(size=3)), rng.uniform(-0.4, 0.4, 3)
        half, center, R = rng.uniform(0.02, 0.15, 3), rng.uniform(-0.1, 0.1, 3), rotvec_to_matrix(rng.normal(size=3))
        sampled = float(point_box_distance(surface @ rotation.T + position, center, R, half).min())
        cases.append((rotation, position, half, center, R, sampled))
    return cases


def test_cylinder_tool_distance_matches_dense_sampling(backend: str) -> None:
    """The coil: the cylinder–box distance against the sampled surface (python-fcl's GJK stops up to
    0.7 mm long on cylinders, so it is no reference here, and its backend is held to that)."""
    part = ArmCollisionModel([], coil_tool(0.06, 0.15), np.eye(4)).parts[0]
    slack = CYLINDER_SLACK[backend]
    checked = 0
    for rotation, position, half, center, R, sampled in sampled_cylinder_box_cases():
        if sampled < 2e-3:
            continue
        part.set_pose(rotation, position)
        p = nearest(part, box_shape(center, R, half), "box", backend)
        assert p.distance == pytest.approx(sampled, abs=max(3e-4, slack))
        assert p.distance <= sampled + slack  # the sampled minimum can only be larger (GJK stops short)
        assert point_box_distance(p.p_n[None], center, R, half)[0] < 1e-6
        checked += 1
    assert checked > 20


def test_box_tool_distance_matches_the_other_backend(backend: str) -> None:
    """The transducer: box–box against the other implementation."""
    rng = np.random.default_rng(37)
    part = ArmCollisionModel([], probe_tool(np.array([0.04, 0.08, 0.12])), np.eye(4)).parts[0]
    checked = 0
    for _ in range(200):
        part.set_pose(rotvec_to_matrix(rng.normal(size=3)), rng.uniform(-0.4, 0.4, 3))
        half = rng.uniform(0.02, 0.15, 3)
        box = box_shape(rng.uniform(-0.1, 0.1, 3), rotvec_to_matrix(rng.normal(size=3)), half)
        p = nearest(part, box, "box", backend)
        if backend == "fcl":
            by_other = nearest(part, box, "box", "coal").distance
        else:
            fcl_box = fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform(box.pose.rotation, box.pose.translation))
            by_other = fcl.distance(fcl_object(part), fcl_box, fcl.DistanceRequest(), fcl.DistanceResult())
        if by_other > 1e-4:
            assert p.distance == pytest.approx(by_other, abs=1e-5)
            checked += 1
        else:
            assert p.distance < 1e-4
    assert checked > 50


def test_lower_bounds_never_exceed_the_true_distance(backend: str) -> None:
    kin = ArmKinematics("ur10")
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), coil_tool(0.06, 0.15), flange)
    rng = np.random.default_rng(4)
    for _ in range(20):
        kin.update(rng.uniform(-np.pi, np.pi, 6))
        model.place(kin)
        centers = rng.uniform(-1.2, 1.2, (15, 3))
        radii = rng.uniform(0.02, 0.2, 15)
        bounds = model.lower_bounds(centers, radii)
        for j in range(15):
            sphere = sphere_shape(centers[j], radii[j])
            for i, part in enumerate(model.parts):
                assert bounds[i, j] <= nearest(part, sphere, "s", backend).distance + 1e-9


def test_the_broadphase_keeps_every_pair_that_matters(backend: str) -> None:
    """With bounding-sphere culling and the end-effector pruning: every pair within the cutoff,
    and per obstacle the nearest pair of those within the cutoff or end-effector pairs within the
    end-effector cutoff (what the repulsion uses), exactly as the exhaustive computation finds them."""
    from planner.avoidance import closest_by_obstacle

    kin = ArmKinematics("ur10")
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), coil_tool(0.06, 0.15), flange, backend=backend)
    rng = np.random.default_rng(8)
    compared = 0
    for _ in range(40):
        kin.update(rng.uniform(-np.pi, np.pi, 6))
        model.place(kin)
        names = [f"B{k}" for k in range(12)]
        halves = rng.uniform(0.02, 0.1, (12, 3))
        centers = kin.tcp_position() + rng.uniform(-0.6, 0.6, (12, 3))
        shapes = [box_shape(c, rotvec_to_matrix(rng.normal(size=3)), h) for c, h in zip(centers, halves, strict=True)]
        obstacles = list(zip(names, shapes, strict=True))
        culled = proximities(model, obstacles, 0.1, (centers, np.linalg.norm(halves, axis=1)), end_effector_cutoff=0.3)
        every = proximities(model, obstacles)
        within = {(p.part, p.other) for p in every if p.distance < 0.1}
        assert within <= {(p.part, p.other) for p in culled}
        ee_every = closest_by_obstacle([p for p in every if p.distance < 0.1
                                        or (p.part in model.END_EFFECTOR and p.distance < 0.3)])
        ee_culled = closest_by_obstacle(culled)
        assert ee_culled.keys() == ee_every.keys()
        for name, p in ee_every.items():
            assert ee_culled[name].distance == pytest.approx(p.distance, abs=1e-12)
        compared += len(within) + len(ee_every)
    assert compared > 40


@pytest.mark.parametrize("backend", [
    pytest.param("coal", marks=pytest.mark.xfail(strict=True, reason="coal's EPA is centimetres off on this")),
    "fcl",
])
def test_a_sphere_deep_in_the_coil_answers_with_the_depth_of_its_centre(backend: str) -> None:
    """A sphere whose centre is inside the cylinder: the depth is the centre's distance to the
    cylinder's nearest face plus the radius. The fcl backend computes it (its prism is ≤ 72 µm
    deeper); coal's EPA was measured up to 48 mm off here (a known defect of the default backend:
    it only concerns a sphere — the hand — already deep inside the coil)."""
    rng = np.random.default_rng(41)
    model = ArmCollisionModel([], coil_tool(0.06, 0.15), np.eye(4), backend=backend)
    part = model.parts[0]
    checked = 0
    for _ in range(400):
        part.set_pose(rotvec_to_matrix(rng.normal(size=3)), rng.uniform(-0.1, 0.1, 3))
        local = np.array([*rng.uniform(-0.04, 0.04, 2), rng.uniform(-0.07, 0.07)])
        rho = float(np.hypot(local[0], local[1]))
        if rho >= 0.06:
            continue
        radius = rng.uniform(0.01, 0.15)
        center = part.pose.rotation @ local + part.pose.translation
        truth = -min(0.06 - rho, 0.075 - abs(local[2])) - radius
        p = model.nearest(part, sphere_shape(center, radius), "hand")
        assert truth - 1e-4 <= p.distance <= truth + 1e-12
        np.testing.assert_allclose(p.p_r - p.p_n, p.distance * p.normal, atol=1e-9)
        checked += 1
    assert checked > 300
