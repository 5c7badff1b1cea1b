"""The camera-rig tracker: exact without its error terms, what hides a marker from a camera, a
body seen by too few cameras going invalid and then lost in the daemon, latency, ghosts, and the
ray tests against brute force."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from armm_server.events import EventLog
from armm_server.health import Health
from armm_server.tracking import TrackingTask
from drivers.base import TrackerFrame
from drivers.mock import MockTracker
from planner.se3 import rotvec_to_matrix, transform_from_rotvec
from planner.triangulation import Camera
from simulators.camera_rig import (
    CameraRigTracker,
    ErrorModel,
    load_rig,
    segment_hits_boxes,
    segment_segment_distance,
)
from simulators.world import SimBody, SimWorld

EXACT = ErrorModel(centroid_noise_px=0.0, dropout_rate=0.0, ghosts_per_frame=0.0, calibration_position_mm=0.0,
                   calibration_rotation_deg=0.0, marker_placement_mm=0.0, latency_frames=0)


def world_with(*bodies: SimBody) -> SimWorld:
    world = SimWorld()
    for body in bodies:
        world.add_body(body)
    return world


def body(name: str, position, box=None, rotvec=(0.0, 0.0, 0.0)) -> SimBody:
    return SimBody(name, np.array(position, dtype=float), rotvec_to_matrix(np.array(rotvec)), np.zeros((0, 3)),
                   box=box)


def test_the_bundled_rig_sees_the_workspace_with_at_least_two_cameras() -> None:
    cameras, _ = load_rig()
    assert len(cameras) == 8
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.9, -0.5, 0.1], [0.9, 0.5, 0.9], (2000, 3))
    seen = np.stack([c.in_view(*c.project(X)) for c in cameras], axis=1).sum(axis=1)
    assert (seen >= 2).mean() > 0.99 and (seen >= 3).mean() > 0.95


def test_without_its_error_terms_the_rig_reports_ground_truth() -> None:
    T_O_G = transform_from_rotvec(np.array([0.2, -0.1, 0.05]), np.array([0.0, 0.0, 0.3]))
    world = world_with(body("A", [0.1, 0.1, 0.4], rotvec=(0.2, 0.1, -0.4)), body("B", [-0.3, -0.1, 0.3]))
    rig = CameraRigTracker(world, error=EXACT, tracker_to_global=T_O_G)
    samples = {s.name: s for s in rig.measure(0.0)}
    truth = rig.last_capture.truth
    for name in ("A", "B"):
        assert samples[name].valid
        np.testing.assert_allclose(samples[name].position, truth[name][0], atol=1e-9)
        np.testing.assert_allclose(samples[name].rotation, truth[name][1], atol=1e-9)
        assert samples[name].mean_error < 1e-9
    # and in {O}: T_O^G maps the report back to the world
    p_G = T_O_G[:3, :3] @ samples["A"].position + T_O_G[:3, 3]
    np.testing.assert_allclose(p_G, world.bodies["A"].position, atol=1e-9)


def test_a_marker_behind_a_box_is_hidden_from_that_camera_only() -> None:
    cameras = [Camera.looking_at(str(k), p, np.array([0.0, 0.0, 0.3]))
               for k, p in enumerate([[0.0, -2.0, 0.3], [2.0, 0.0, 0.3], [-2.0, 0.0, 0.3]])]
    target = body("T", [0.0, 0.0, 0.3])
    wall = body("WALL", [0.0, -1.0, 0.3], box=(np.zeros(3), np.array([1.0, 0.05, 1.0])))
    rig = CameraRigTracker(world_with(target, wall), cameras, EXACT)
    rig.measure(0.0)
    np.testing.assert_array_equal(rig.last_capture.seen_by["T"], 2)  # camera 0 is behind the wall
    rig_open = CameraRigTracker(world_with(body("T", [0.0, 0.0, 0.3])), cameras, EXACT)
    rig_open.measure(0.0)
    np.testing.assert_array_equal(rig_open.last_capture.seen_by["T"], 3)
    # still two cameras per marker: reconstructed from those, exactly
    sample = {s.name: s for s in rig.last_capture.samples}["T"]
    assert sample.valid
    np.testing.assert_allclose(sample.position, target.position, atol=1e-9)


def test_a_marker_behind_an_arm_link_is_hidden() -> None:
    from planner.kinematics import ArmKinematics
    from simulators.ur_controller import URControllerModel
    from simulators.world import SimArm

    q = np.array([0.0, -1.5708, 0.0, -1.5708, 0.0, 0.0])  # upper arm and forearm straight up along z
    kin = ArmKinematics("ur10")
    world = world_with(body("T", [0.0, -0.6, 0.8]))
    world.arms["ur10"] = SimArm("ur10", URControllerModel("ur10", q, 500.0), kin, None)
    cameras = [Camera.looking_at(str(k), np.array([x, 2.0, 0.8]), np.array([0.0, 0.0, 0.8]))
               for k, x in enumerate((-0.05, 0.05))]
    rig = CameraRigTracker(world, cameras, EXACT)
    rig.measure(0.0)
    assert (rig.last_capture.seen_by["T"] == 0).all()
    world.arms["ur10"].controller.q = np.zeros(6)  # lying along −x at the height of its base
    rig.measure(1 / 120)
    assert (rig.last_capture.seen_by["T"] == 2).all()


def test_a_body_seen_by_fewer_than_two_cameras_is_invalid_then_lost_in_the_daemon() -> None:
    target = body("T", [0.0, 0.0, 0.3])
    world = world_with(target)
    rig = CameraRigTracker(world, error=EXACT)
    events = EventLog()
    task = TrackingTask(MockTracker(), np.eye(4), 0.05, 5, events, Health())
    period_ns = int(1e9 / 120)

    def frame(k: int) -> None:
        samples = rig.measure(k / 120)
        task.world.publish(task.ingest(TrackerFrame(k + 1, k / 120, k * period_ns, samples)))

    for k in range(3):
        frame(k)
    assert task.world.value.bodies["T"].valid
    # a box over the body: markers 15 mm above it stay inside, hidden from every camera
    world.bodies["COVER"] = body("COVER", [0.0, 0.0, 0.3], box=(np.array([0.0, 0.0, 0.02]), np.array([0.4, 0.4, 0.3])))
    frame(3)
    assert (rig.last_capture.seen_by["T"] < 2).all()
    assert not {s.name: s for s in rig.last_capture.samples}["T"].valid
    state = task.world.value.bodies["T"]
    assert not state.valid and not state.lost
    for k in range(4, 12):  # 8 frames = 67 ms > 50 ms
        frame(k)
    assert task.world.value.bodies["T"].lost
    assert any(e.message == "body T lost" for e in events.recent())


def test_frames_are_delivered_after_the_latency_with_their_exposure_time() -> None:
    target = body("T", [0.0, 0.0, 0.3])
    target.motion = dataclasses.replace(target.motion, kind="sine", axis=(1.0, 0.0, 0.0), amplitude=0.05, period=1.0)
    rig = CameraRigTracker(world_with(target), error=dataclasses.replace(EXACT, latency_frames=2))
    reported = [rig.measure(k / 120)[0].position.copy() for k in range(6)]
    exposures = [rig.last_capture.time_s]
    assert exposures[0] == pytest.approx(3 / 120)
    for k in range(2, 6):
        np.testing.assert_allclose(reported[k], target.position_at((k - 2) / 120), atol=1e-9)
    assert rig.latency_s == pytest.approx(2 / 120)


def test_with_every_error_term_the_static_error_is_sub_millimetre_and_ghosts_are_rejected() -> None:
    world = world_with(*(body(f"OBS{k}", [0.3 * k - 0.6, 0.1 * (k % 2), 0.35]) for k in range(5)))
    rig = CameraRigTracker(world, error=ErrorModel(ghosts_per_frame=3.0))
    errors = []
    for k in range(120):
        for s in rig.measure(k / 120):
            assert s.valid
            errors.append(np.linalg.norm(s.position - rig.last_capture.truth[s.name][0]))
    assert rig.stats["ghosts"] > 200
    assert 0.05e-3 < np.mean(errors) < 1.0e-3


def test_segment_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(1)
    s = np.linspace(0, 1, 401)
    for _ in range(50):
        p1, q1, p2, q2 = rng.normal(0, 1, (4, 3))
        if rng.random() < 0.2:
            q2 = p2 + (q1 - p1) * 0.5  # parallel
        A = p1 + s[:, None] * (q1 - p1)
        B = p2 + s[:, None] * (q2 - p2)
        brute = np.linalg.norm(A[:, None] - B[None], axis=2).min()
        assert segment_segment_distance(p1, q1, p2, q2) == pytest.approx(brute, abs=5e-3)
        assert segment_segment_distance(p1, q1, p2, q2) <= brute + 1e-12


def test_segment_box_test_matches_dense_sampling() -> None:
    rng = np.random.default_rng(2)
    R = rotvec_to_matrix(np.array([0.3, 0.2, -0.5]))
    center, half = np.array([0.1, 0.0, -0.1]), np.array([0.3, 0.2, 0.1])
    s = np.linspace(0, 1, 2001)
    agree = 0
    for _ in range(300):
        a, b = rng.normal(0, 0.6, (2, 3))
        pts = a + s[:, None] * (b - a)
        local = (pts - center) @ R
        brute = bool((np.abs(local) <= half).all(axis=1).any())
        ours = bool(segment_hits_boxes(a, b, center[None], R[None], half[None])[0])
        agree += ours == brute
    assert agree >= 298  # sampling can miss a grazing chord


def test_the_occlusion_broadphase_changes_nothing() -> None:
    from planner.kinematics import ArmKinematics
    from simulators.ur_controller import URControllerModel
    from simulators.world import SimArm

    world = world_with(*(body(f"B{k}", [0.2 * k - 0.4, 0.05 * k, 0.3]) for k in range(5)))
    for name, x in (("ur10", -0.65), ("ur5", 0.65)):
        base = transform_from_rotvec(np.array([x, 0.0, 0.0]), np.zeros(3))
        world.arms[name] = SimArm(name, URControllerModel(name, np.array([0.3, -1.2, 1.4, -1.5, -1.5, 0.0]), 500.0),
                                  ArmKinematics(name, base), None)
    rig = CameraRigTracker(world, error=EXACT)
    X = np.random.default_rng(3).uniform([-0.9, -0.5, 0.1], [0.9, 0.5, 0.9], (300, 3))
    fast = rig._occluded(X)
    occ = rig._occluders(0.0)
    origin = rig.centers[None]
    d = X[:, None] - origin
    E = origin + d * (1 - 0.015 / np.linalg.norm(d, axis=2, keepdims=True))
    brute = (segment_segment_distance(np.broadcast_to(origin, E.shape)[..., None, :], E[..., None, :], occ.seg_a,
                                      occ.seg_b) < occ.radius).any(axis=2)
    np.testing.assert_array_equal(fast, brute)
    assert brute.any() and not brute.all()


def test_a_moving_body_gets_its_velocity_from_the_rigs_frames() -> None:
    """The daemon's constant-velocity filter over the camera rig's noisy, late frames: the
    feed-forward of a 200 mm/s obstacle is right to a few per cent."""
    from simulators.world import Motion

    mover = body("M", [-0.3, 0.0, 0.35])
    mover.motion = Motion("path", waypoints=((-0.3, 0.0, 0.35), (0.3, 0.0, 0.35)), speed=0.2)
    rig = CameraRigTracker(world_with(mover), error=ErrorModel(seed=3))
    task = TrackingTask(MockTracker(), np.eye(4), 0.05, 5, EventLog(), Health())
    period_ns = int(1e9 / 120)
    velocities = []
    for k in range(240):  # 2 s: 0.4 m of the 0.6 m path, one way
        samples = rig.measure(k / 120)
        task.world.publish(task.ingest(TrackerFrame(k + 1, rig.last_capture.time_s, k * period_ns, samples)))
        if k > 20:
            velocities.append(task.world.value.bodies["M"].velocity)
    v = np.mean(velocities, axis=0)
    np.testing.assert_allclose(v, [0.2, 0.0, 0.0], atol=0.006)
    assert np.std(np.array(velocities)[:, 0]) < 0.05


def test_the_rig_file_gives_the_console_the_cameras_the_simulator_builds(tmp_path) -> None:
    """The rig as the daemon sends it (drivers.natnet.rig) and as the simulator builds it
    (planner.triangulation.Camera): the same rotations, and a frustum corner as the console
    draws it (centre ± tan(fov/2) along the image axes) lands on the image's corner."""
    from drivers.natnet.rig import read_rig

    specs, _ = read_rig()
    cameras, _ = load_rig()
    assert [s.name for s in specs] == [c.name for c in cameras]
    for spec, camera in zip(specs, cameras, strict=True):
        shown = spec.as_dict()
        np.testing.assert_allclose(shown["axes"], camera.R, atol=1e-6)
        np.testing.assert_allclose(np.array(shown["position_mm"]) * 1e-3, camera.center, atol=1e-4)
        x, y, z = np.array(shown["axes"])
        sx, sy = np.tan(np.radians(shown["fov_h_deg"] / 2)), np.tan(np.radians(shown["fov_v_deg"] / 2))
        corner = camera.center + 0.6 * (z + sx * x + sy * y)
        uv, _ = camera.project(corner[None])
        np.testing.assert_allclose(uv[0], [camera.width, camera.height], atol=0.05)
    bad = tmp_path / "rig.yaml"
    bad.write_text("cameras:\n  - {name: A, position_m: [0, 0, 1], target_m: [0, 0, 1]}\n")
    with pytest.raises(ValueError, match="its target is its own position"):
        read_rig(bad)
    bad.write_text("cameras:\n  - {name: A, position_m: [0, 0, .nan], target_m: [0, 0, 0]}\n")
    with pytest.raises(ValueError, match="camera 1 of the rig file"):
        read_rig(bad)
    bad.write_text("cameras: []\n")
    with pytest.raises(ValueError, match="non-empty 'cameras' list"):
        read_rig(bad)
