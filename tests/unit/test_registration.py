"""Kabsch and the workspace registration against independent truths: scipy's
``Rotation.align_vectors``, a mirrored set, degenerate input, and Fitzpatrick's FRE / TRE
predictions over many noisy trials."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.registration import (
    DegenerateError,
    fit_body,
    fit_registration,
    kabsch,
    predicted_tre,
    rotation_angle,
)

R_TRUE = Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix()
T_TRUE = np.array([0.41, -0.22, 0.93])


def cloud(n: int, seed: int = 0, size=(0.5, 0.4, 0.3)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3)) * np.array(size)


def test_kabsch_recovers_a_known_transform_exactly() -> None:
    a = cloud(12)
    R, t = kabsch(a, a @ R_TRUE.T + T_TRUE)
    np.testing.assert_allclose(R, R_TRUE, atol=1e-12)
    np.testing.assert_allclose(t, T_TRUE, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_kabsch_matches_scipy_align_vectors_under_noise(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = cloud(20, seed)
    b = a @ R_TRUE.T + T_TRUE + rng.normal(0, 1e-3, a.shape)
    w = rng.uniform(0.5, 2.0, len(a))
    R, t = kabsch(a, b, weights=w)
    a_mean, b_mean = np.average(a, axis=0, weights=w), np.average(b, axis=0, weights=w)
    expected, _ = Rotation.align_vectors(b - b_mean, a - a_mean, weights=w)  # maps the 2nd onto the 1st
    np.testing.assert_allclose(R, expected.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(t, b_mean - R @ a_mean, atol=1e-12)


def test_a_mirrored_set_gives_a_proper_rotation_not_a_reflection() -> None:
    a = cloud(10, 3)
    mirror = np.diag([1.0, 1.0, -1.0])
    b = a @ (R_TRUE @ mirror).T  # no rotation maps a onto b
    R, _ = kabsch(a, b)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    expected, _ = Rotation.align_vectors(b - b.mean(axis=0), a - a.mean(axis=0))
    np.testing.assert_allclose(R, expected.as_matrix(), atol=1e-9)  # scipy's best proper rotation too


@pytest.mark.parametrize(("points", "message"), [
    (np.zeros((2, 3)), "at least 3"),
    (np.array([[0, 0, 0], [0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]]), "collinear"),
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 1]]), "finite"),
])
def test_degenerate_input_is_refused_with_a_clear_error(points: np.ndarray, message: str) -> None:
    with pytest.raises(DegenerateError, match=message):
        kabsch(points, points)


def test_a_body_fit_reports_its_mean_marker_error() -> None:
    template = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.07, 0], [0.03, 0.02, 0.025]])
    offsets = np.array([[1e-3, 0, 0], [-1e-3, 0, 0], [0, 0, 0], [0, 0, 0]])
    fit = fit_body(template, template @ R_TRUE.T + T_TRUE + offsets @ R_TRUE.T)
    assert 0 < fit.mean_error < 1e-3 and fit.markers == 4


def test_registration_from_20_noisy_pairs_meets_fitzpatricks_predictions() -> None:
    """FLE 0.2 mm: ⟨FRE²⟩ = (1 − 2/N) FLE², TRE at the centroid = FLE/√N, and the fit's own
    estimates (FLE from FRE, predicted TRE, jackknife rotation error, leave-one-out) agree."""
    fle = 0.2e-3
    rng = np.random.default_rng(7)
    fre2, tre_c2, tre_far2, angle2, predicted, rotation_se, loo2 = [], [], [], [], [], [], []
    far = np.array([0.3, 0.0, 0.0])
    for trial in range(400):
        a = cloud(20, 100 + trial)
        b = a @ R_TRUE.T + T_TRUE
        noisy = a + rng.normal(0.0, fle / np.sqrt(3), a.shape)
        fit = fit_registration(noisy, b)
        R, t = fit.T[:3, :3], fit.T[:3, 3]
        fre2.append(fit.rms ** 2)
        c = a.mean(axis=0)
        tre_c2.append(np.sum((R @ c + t - (R_TRUE @ c + T_TRUE)) ** 2))
        tre_far2.append(np.sum((R @ (c + far) + t - (R_TRUE @ (c + far) + T_TRUE)) ** 2))
        angle2.append(rotation_angle(R @ R_TRUE.T) ** 2)
        predicted.append(fit.tre_centroid)
        rotation_se.append(fit.rotation_se)
        loo2.append(fit.loo_rms ** 2)
    n = 20
    assert np.sqrt(np.mean(fre2)) == pytest.approx(fle * np.sqrt(1 - 2 / n), rel=0.05)
    assert np.sqrt(np.mean(tre_c2)) == pytest.approx(fle / np.sqrt(n), rel=0.1)
    assert np.mean(predicted) == pytest.approx(fle / np.sqrt(n), rel=0.1)
    a0 = cloud(20, 100)
    assert np.sqrt(np.mean(tre_far2)) == pytest.approx(predicted_tre(a0, a0.mean(axis=0) + far, fle), rel=0.2)
    assert np.mean(rotation_se) == pytest.approx(np.sqrt(np.mean(angle2)), rel=0.15)
    # leaving a point out: its prediction error is its FLE plus the fit's TRE there
    assert np.sqrt(np.mean(loo2)) == pytest.approx(fle * np.sqrt(1 + 1 / n), rel=0.15)


def test_registration_refuses_collinear_pairs() -> None:
    a = np.outer(np.linspace(0, 1, 10), [1.0, 0.5, 0.2])
    with pytest.raises(DegenerateError, match="collinear"):
        fit_registration(a, a)
