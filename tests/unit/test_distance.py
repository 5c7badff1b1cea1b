"""fcl distances and nearest points against independent closed forms and dense sampling."""

from __future__ import annotations

import fcl
import numpy as np
import pytest

from planner.arm_geometry import coil_tool, ur_capsules
from planner.distance import ArmCollisionModel, Part, _z_to, box_object, nearest, proximities, sphere_object
from planner.kinematics import ArmKinematics
from planner.se3 import rotvec_to_matrix

RNG = np.random.default_rng(5)


def capsule_part(start: np.ndarray, end: np.ndarray, radius: float) -> Part:
    axis = end - start
    length = float(np.linalg.norm(axis))
    R = _z_to(axis / length)
    obj = fcl.CollisionObject(fcl.Capsule(radius, length))
    part = Part("capsule", 1, obj, R, 0.5 * (start + end), 0.5 * length, radius, 0.5 * length + radius)
    part.set_pose(R, 0.5 * (start + end))
    return part


def point_box_distance(points: np.ndarray, center: np.ndarray, R: np.ndarray, half: np.ndarray) -> np.ndarray:
    local = (points - center) @ R
    outside = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(outside, axis=1)


def test_capsule_box_distance_matches_dense_sampling_of_the_segment() -> None:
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
        p = nearest(capsule_part(start, end, radius), box_object(center, R, half), "box")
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


def test_capsule_sphere_distance_closed_form() -> None:
    for _ in range(100):
        start, end = RNG.uniform(-0.5, 0.5, 3), RNG.uniform(-0.5, 0.5, 3)
        c, r1, r2 = RNG.uniform(-0.8, 0.8, 3), RNG.uniform(0.02, 0.06), RNG.uniform(0.05, 0.2)
        t = np.clip((c - start) @ (end - start) / ((end - start) @ (end - start)), 0.0, 1.0)
        truth = float(np.linalg.norm(start + t * (end - start) - c)) - r1 - r2
        p = nearest(capsule_part(start, end, r1), sphere_object(c, r2), "sphere")
        assert p.distance == pytest.approx(truth, abs=2e-5 if truth > 0 else 2e-3)


def test_penetration_is_a_negative_distance_with_an_escape_normal() -> None:
    part = capsule_part(np.array([0.0, 0.0, 0.25]), np.array([0.0, 0.0, 0.6]), 0.05)
    box = box_object(np.zeros(3), np.eye(3), np.array([0.2, 0.2, 0.25]))  # top at z = 0.25
    p = nearest(part, box, "box")
    assert p.distance == pytest.approx(-0.05, abs=1e-4)  # capsule bottom at z = 0.20
    np.testing.assert_allclose(p.normal, [0, 0, 1], atol=1e-3)  # out of the box is up


def test_arm_parts_follow_the_kinematics() -> None:
    kin = ArmKinematics("ur5")
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur5"), coil_tool(0.06, 0.15), flange)
    for _ in range(10):
        q = RNG.uniform(-np.pi, np.pi, 6)
        kin.update(q)
        model.place(kin)
        # a tiny sphere at joint 6's origin touches the wrist_3 capsule's axis: distance −r − r_s
        probe = sphere_object(kin.joint_origin(6), 1e-3)
        wrist_3 = next(p for p in model.parts if p.name == "wrist_3")
        assert nearest(wrist_3, probe, "probe").distance == pytest.approx(-0.045 - 1e-3, abs=2e-3)
        # a sphere far along the flange axis beyond the coil: distance to the tool = gap
        pose = kin.data.oMi[6] * kin.model.frames[kin.model.getFrameId("flange")].placement
        far = pose.translation + pose.rotation[:, 2] * 0.5
        tool = next(p for p in model.parts if p.name == "tool")
        assert nearest(tool, sphere_object(far, 0.01), "far").distance == pytest.approx(0.5 - 0.15 - 0.01, abs=1e-4)


def test_proximities_filters_by_cutoff() -> None:
    kin = ArmKinematics("ur10")
    kin.update(np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]))
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), None, flange)
    model.place(kin)
    near_box = box_object(kin.tcp_position() - np.array([0.0, 0.0, 0.3]), np.eye(3), np.array([0.05, 0.05, 0.05]))
    far_box = box_object(np.array([5.0, 5.0, 5.0]), np.eye(3), np.array([0.05, 0.05, 0.05]))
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


def test_a_tiny_sphere_on_a_capsule_end_point_does_not_hang() -> None:
    """fcl's EPA spun forever on this; the closed form answers at once."""
    part = capsule_part(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0823]), 0.045)
    p = nearest(part, sphere_object(np.zeros(3), 1e-3), "probe")
    assert p.distance == pytest.approx(-0.046)
    assert np.linalg.norm(p.normal) == pytest.approx(1.0)


def test_box_penetration_depth_and_escape_direction() -> None:
    box = box_object(np.zeros(3), np.eye(3), np.array([0.2, 0.2, 0.25]))
    model = ArmCollisionModel([], coil_tool(0.06, 0.15), np.eye(4))
    part = model.parts[0]
    part.set_pose(np.eye(3), np.array([0.0, 0.0, 0.3]))  # cylinder z ∈ [0.225, 0.375]: 25 mm inside the box
    p = nearest(part, box, "box")
    assert p.distance == pytest.approx(-0.025, abs=1e-6)
    np.testing.assert_allclose(p.normal, [0, 0, 1], atol=1e-6)


def test_random_penetrations_always_answer_with_a_negative_distance() -> None:
    rng = np.random.default_rng(99)
    for _ in range(3000):
        start = rng.uniform(-0.3, 0.3, 3)
        part = capsule_part(start, start + rng.normal(size=3) * 0.2, rng.uniform(0.01, 0.06))
        box = box_object(rng.uniform(-0.1, 0.1, 3), rotvec_to_matrix(rng.normal(size=3)), rng.uniform(0.01, 0.2, 3))
        p = nearest(part, box, "box")
        assert np.isfinite(p.distance) and np.all(np.isfinite(p.normal))
        result = fcl.CollisionResult()
        colliding = fcl.collide(part.obj, box, fcl.CollisionRequest(), result) > 0
        assert (p.distance <= 0.0) == colliding or abs(p.distance) < 1e-6


def test_capsule_capsule_closed_form_matches_fcl() -> None:
    from planner.distance import CapsuleShape

    rng = np.random.default_rng(23)
    for _ in range(300):
        a1, a2 = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        one = capsule_part(a1, a1 + rng.normal(size=3) * 0.2, rng.uniform(0.02, 0.06))
        two = capsule_part(a2, a2 + rng.normal(size=3) * 0.2, rng.uniform(0.02, 0.06))
        closed = nearest(one, CapsuleShape(two), "two")
        result = fcl.DistanceResult()
        by_fcl = fcl.distance(one.synced(), two.synced(), fcl.DistanceRequest(enable_nearest_points=True), result)
        if by_fcl > 1e-4:
            assert closed.distance == pytest.approx(by_fcl, abs=1e-6)
            assert np.linalg.norm(closed.p_r - closed.p_n) == pytest.approx(closed.distance, abs=1e-9)
        else:
            assert closed.distance < 1e-4  # both say touching or colliding


def test_lower_bounds_never_exceed_the_true_distance() -> None:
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
            sphere = sphere_object(centers[j], radii[j])
            for i, part in enumerate(model.parts):
                assert bounds[i, j] <= nearest(part, sphere, "s").distance + 1e-9
