"""Pinhole projection and multi-view triangulation against independent truths: exact recovery
without noise, OpenCV's two-view triangulation and projection, and the noise floor that
first-order error propagation gives for 2 and 8 cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from planner.triangulation import Camera, CameraSet, dlt, triangulate
from simulators.camera_rig import load_rig

CAMERAS = load_rig()[0]
RIG = CameraSet(CAMERAS)


def observe(cameras: list[Camera], X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv = np.stack([c.project(X)[0] for c in cameras], axis=1)
    seen = np.stack([c.in_view(*c.project(X)) for c in cameras], axis=1)
    return uv, seen


def workspace_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.3, -0.2, 0.3], [0.3, 0.2, 0.6], (n, 3))


def test_camera_intrinsics_follow_the_flex13_field_of_view() -> None:
    camera = CAMERAS[0]
    assert camera.K[0, 0] == pytest.approx(640 / np.tan(np.radians(28)), rel=1e-12)  # 1203.7 px
    assert camera.K[1, 1] == pytest.approx(512 / np.tan(np.radians(23)), rel=1e-12)  # 1206.2 px
    np.testing.assert_allclose(camera.R @ camera.R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(camera.R) == pytest.approx(1.0)
    # the aim point projects to the image centre, a point straight up from it above the centre
    uv, depth = camera.project(np.array([[0.0, 0.0, 0.3], [0.0, 0.0, 0.5]]))
    np.testing.assert_allclose(uv[0], [640, 512], atol=1e-9)
    assert uv[1, 1] < 512 and depth[0] > 0


def test_projection_matches_opencv() -> None:
    X = workspace_points(50)
    for camera in CAMERAS:
        rvec, _ = cv2.Rodrigues(camera.R)
        expected, _ = cv2.projectPoints(X, rvec, camera.t, camera.K, np.zeros(5))
        np.testing.assert_allclose(camera.project(X)[0], expected[:, 0], atol=1e-9)


def test_in_view_refuses_behind_outside_and_beyond_range() -> None:
    camera = Camera.looking_at("c", np.zeros(3), np.array([0.0, 1.0, 0.0]), max_range=3.0)
    X = np.array([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0], [5.0, 2.0, 0.0], [0.0, 4.0, 0.0]])
    np.testing.assert_array_equal(camera.in_view(*camera.project(X)), [True, False, False, False])


def test_noise_free_projections_are_triangulated_to_1e_9_m() -> None:
    X = workspace_points(30)
    uv, seen = observe(CAMERAS, X)
    assert seen.all()
    result = triangulate(RIG, uv, seen)
    assert np.abs(result.points - X).max() < 1e-9
    assert result.reprojection_px.max() < 1e-6
    np.testing.assert_array_equal(result.views, 8)


def test_any_two_views_recover_the_point_and_one_view_gives_nothing() -> None:
    X = workspace_points(10, seed=1)
    uv, seen = observe(CAMERAS, X)
    two = np.zeros_like(seen)
    two[:, [1, 4]] = True
    result = triangulate(RIG, uv, two & seen)
    assert np.abs(result.points - X).max() < 1e-9
    one = np.zeros_like(seen)
    one[:, 2] = True
    alone = triangulate(RIG, uv, one)
    assert np.isnan(alone.points).all() and (alone.views == 1).all()


def test_two_views_match_opencv_triangulate_points_under_noise() -> None:
    X = workspace_points(40, seed=2)
    uv, _ = observe(CAMERAS, X)
    rng = np.random.default_rng(3)
    noisy = uv + rng.normal(0.0, 0.2, uv.shape)
    pair = [1, 3]
    ours = dlt(CameraSet([CAMERAS[k] for k in pair]), noisy[:, pair], np.ones((len(X), 2), dtype=bool))
    P1, P2 = (CAMERAS[k].P for k in pair)
    h = cv2.triangulatePoints(P1, P2, noisy[:, pair[0]].T, noisy[:, pair[1]].T)
    theirs = (h[:3] / h[3]).T
    # both are the linear estimate (ours conditioned, OpenCV's raw): they agree far below the noise
    assert np.abs(ours - theirs).max() < 2e-5
    # the Gauss-Newton refinement reduces the reprojection error below the linear estimate's
    refined = triangulate(CameraSet([CAMERAS[k] for k in pair]), noisy[:, pair], np.ones((len(X), 2), dtype=bool))
    linear = triangulate(CameraSet([CAMERAS[k] for k in pair]), noisy[:, pair], np.ones((len(X), 2), dtype=bool),
                         iterations=0)
    assert refined.reprojection_px.mean() <= linear.reprojection_px.mean() + 1e-12


@pytest.mark.parametrize(("cameras", "floor_mm"), [([0, 4], 0.9), (list(range(8)), 0.25)])
def test_noise_floor_shrinks_with_the_number_of_cameras(cameras: list[int], floor_mm: float) -> None:
    """0.1 px centroid noise at ~2 m: 3-D RMS ≈ g σ (Z/f) / √n (about 0.34 mm for
    2 cameras and 0.13 mm for 8 on a slightly closer rig)."""
    X = workspace_points(400, seed=4)
    uv, seen = observe(CAMERAS, X)
    rng = np.random.default_rng(5)
    noisy = uv + rng.normal(0.0, 0.1, uv.shape)
    mask = np.zeros_like(seen)
    mask[:, cameras] = True
    result = triangulate(RIG, noisy, seen & mask)
    rms = np.sqrt(np.nanmean(((result.points - X) ** 2).sum(axis=1))) * 1e3
    assert 0.3 * floor_mm < rms < floor_mm
    assert result.reprojection_px.mean() < 0.15
