"""Point-set registration: the Kabsch / Arun least-squares rigid fit (no scale), the rigid-body
pose from its markers, and the workspace registration ``T_O^G`` with its error figures
(docs/algorithms.md: registration and objects).

Error figures (Fitzpatrick, West & Maurer, IEEE TMI 17(5), 1998): FRE, the fit's own residual,
does not predict the error at a target, so the fit also reports a leave-one-out TRE (each point
predicted by the fit of the others), the jackknife standard error of the rotation, and the TRE the
formula ``TRE²(r) ≈ FLE²/N · (1 + ⅓ Σ_k d_k² / f_k²)`` predicts at the fiducials' centroid and at
a given target, with FLE estimated from FRE by ``⟨FRE²⟩ ≈ (1 − 2/N) FLE²``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.se3 import make_transform, rotation_angle


class DegenerateError(ValueError):
    """Too few points, or points too close to a line, for a rigid fit."""


def check_spread(points: np.ndarray, min_spread: float = 1e-3) -> None:
    """Refuse fewer than 3 points, or points within ``min_spread`` (m, RMS) of a line."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise DegenerateError(f"points must be N×3, got shape {points.shape}")
    if len(points) < 3:
        raise DegenerateError(f"a rigid fit needs at least 3 points, got {len(points)}")
    if not np.isfinite(points).all():
        raise DegenerateError("points must be finite")
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    off_line = float(s[1] / np.sqrt(len(points)))  # RMS distance from the best line, along its 2nd axis
    if off_line < min_spread:
        raise DegenerateError(f"points are collinear: {off_line * 1e3:.3f} mm RMS off their best line "
                              f"(at least {min_spread * 1e3:g} mm needed)")


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
           min_spread: float | None = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising Σ w_i |R a_i + t − b_i|² (a = ``source``, b = ``target``, N×3 each).

    A proper rotation always (det +1): when the best orthogonal map is a reflection — a mirrored
    or planar-noisy set — the smallest singular direction is flipped (Arun, Huang & Blostein 1987;
    Umeyama 1991), unlike ``scipy.linalg.orthogonal_procrustes``. ``min_spread=None`` skips the
    degeneracy check, for callers that checked their source set once (a rigid body's template)."""
    a, b = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    if a.shape != b.shape:
        raise DegenerateError(f"source and target differ in shape: {a.shape} vs {b.shape}")
    if min_spread is not None:
        check_spread(a, min_spread)
        check_spread(b, min_spread)
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    a_mean, b_mean = w @ a, w @ b
    H = (a - a_mean).T @ ((b - b_mean) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, b_mean - R @ a_mean


# ---- the rigid body from its markers ---------------------------------------------------------

@dataclass(frozen=True)
class BodyFit:
    R: np.ndarray
    t: np.ndarray
    mean_error: float  # m: mean distance of the measured markers from the fitted template
    markers: int


def fit_body(template: np.ndarray, measured: np.ndarray, checked: bool = False) -> BodyFit:
    """The body's pose from ≥ 3 of its markers (template rows matched to measured rows).
    ``checked``: the template's markers are known not to be collinear (any 3 of them)."""
    R, t = kabsch(template, measured, min_spread=None if checked else 1e-4)
    residual = np.linalg.norm(template @ R.T + t - measured, axis=1)
    return BodyFit(R, t, float(residual.mean()), len(template))


# ---- workspace registration ------------------------------------------------------------------

@dataclass(frozen=True)
class RegistrationFit:
    T: np.ndarray  # 4×4: source frame → target frame (T_O^G)
    rms: float  # m, FRE
    max: float  # m
    residuals: np.ndarray  # m, per pair
    loo_rms: float  # m, leave-one-out target error, RMS over the pairs
    loo_max: float  # m
    rotation_se: float  # rad, jackknife standard error of the rotation
    fle: float  # m, fiducial localisation error estimated from FRE
    tre_centroid: float  # m, Fitzpatrick's predicted TRE at the fiducials' centroid
    n: int
    unchecked: int = 0  # pairs whose removal leaves a degenerate set: nothing checks them


def predicted_tre(fiducials: np.ndarray, target: np.ndarray, fle: float) -> float:
    """Fitzpatrick's expected TRE at ``target`` for these fiducials and FLE (RMS, m)."""
    f = np.asarray(fiducials, dtype=float)
    c = f.mean(axis=0)
    _, _, Vt = np.linalg.svd(f - c)
    x = f - c
    r = np.asarray(target, dtype=float) - c
    total = 0.0
    for k in range(3):
        axis = Vt[k]
        d2 = float(r @ r - (r @ axis) ** 2)  # squared distance of the target from principal axis k
        f2 = float(((x ** 2).sum(axis=1) - (x @ axis) ** 2).mean())  # mean squared distance of the fiducials
        total += d2 / f2
    return float(np.sqrt(fle ** 2 / len(f) * (1.0 + total / 3.0)))


def fit_registration(source: np.ndarray, target: np.ndarray, min_spread: float = 0.01) -> RegistrationFit:
    """``T`` mapping ``source`` points (e.g. tracker {O}) onto ``target`` points ({G}), N ≥ 3 pairs
    not collinear (``min_spread`` m RMS off their best line), with every error figure."""
    a, b = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    R, t = kabsch(a, b, min_spread=min_spread)
    residuals = np.linalg.norm(a @ R.T + t - b, axis=1)
    n = len(a)
    loo, angles = [], []
    unchecked = 0 if n >= 4 else n
    if n >= 4:
        for i in range(n):
            keep = np.arange(n) != i
            try:
                Ri, ti = kabsch(a[keep], b[keep], min_spread=min_spread)
            except DegenerateError:
                unchecked += 1
                continue
            loo.append(float(np.linalg.norm(Ri @ a[i] + ti - b[i])))
            angles.append(rotation_angle(Ri @ R.T))
    rms = float(np.sqrt((residuals ** 2).mean()))
    fle = rms / np.sqrt(1.0 - 2.0 / n) if n > 2 else float("nan")
    angles_arr = np.array(angles)
    rotation_se = float(np.sqrt((len(angles_arr) - 1) / len(angles_arr) * (angles_arr ** 2).sum())) \
        if len(angles_arr) > 1 else float("nan")
    loo_arr = np.array(loo) if loo else np.array([np.nan])
    return RegistrationFit(make_transform(t, R), rms, float(residuals.max()), residuals,
                           float(np.sqrt((loo_arr ** 2).mean())), float(loo_arr.max()), rotation_se, fle,
                           predicted_tre(a, a.mean(axis=0), fle), n, unchecked)
