"""Pinhole cameras and multi-view triangulation (docs/algorithms.md: optical tracking; Hartley & Zisserman §12.2).

Every marker seen by ≥ 2 cameras is triangulated by the normalised linear DLT (image points
through K⁻¹, world centred and scaled on the rig) and then refined by a few Gauss–Newton steps
on the pixel reprojection error, which is the maximum-likelihood estimate under Gaussian centroid
noise. Written here rather than with ``scipy.optimize.least_squares`` or OpenCV because the
tracker frame must take well under its 8.3 ms: all markers of a frame are solved at once as
batched numpy (one batched SVD, one batched 3×3 solve per Gauss–Newton step), where a
least-squares call per marker costs ~1 ms each and OpenCV triangulates only two views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera: ``x_c = R X + t``, ``λ [u v 1]ᵀ = K x_c`` (pixels, origin top-left)."""

    name: str
    K: np.ndarray  # 3×3 intrinsics
    R: np.ndarray  # world → camera rotation
    t: np.ndarray  # world → camera translation, m
    width: int = 1280
    height: int = 1024
    max_range: float = 6.0  # m: beyond it a marker's reflection is too faint to detect

    @property
    def P(self) -> np.ndarray:
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @classmethod
    def looking_at(cls, name: str, position: np.ndarray, target: np.ndarray, fov_h_deg: float = 56.0,
                   fov_v_deg: float = 46.0, width: int = 1280, height: int = 1024, up: np.ndarray | None = None,
                   max_range: float = 6.0) -> Camera:
        """A camera at ``position`` with its optical axis through ``target``; image x right, y down,
        the world's ``up`` (default +z) pointing up in the image."""
        position, target = np.asarray(position, dtype=float), np.asarray(target, dtype=float)
        z = target - position
        z /= np.linalg.norm(z)
        up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=float)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-9:  # looking straight along up: any image x will do
            x = np.cross(z, np.array([1.0, 0.0, 0.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.vstack([x, y, z])
        fx = 0.5 * width / np.tan(np.radians(0.5 * fov_h_deg))
        fy = 0.5 * height / np.tan(np.radians(0.5 * fov_v_deg))
        K = np.array([[fx, 0.0, 0.5 * width], [0.0, fy, 0.5 * height], [0.0, 0.0, 1.0]])
        return cls(name, K, R, -R @ position, width, height, max_range)

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N×2) and depths along the optical axis (N,) of world points X (N×3)."""
        xc = np.asarray(X, dtype=float) @ self.R.T + self.t
        uvw = xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return uvw[:, :2] / uvw[:, 2:3], xc[:, 2]

    def in_view(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """In front of the camera, inside the image and within range."""
        distance = depth  # the range limit is on depth (≤ the ray's length: off-axis markers pass a little beyond)
        return ((depth > 0.0) & (distance <= self.max_range) & (uv[:, 0] >= 0.0) & (uv[:, 0] < self.width)
                & (uv[:, 1] >= 0.0) & (uv[:, 1] < self.height))

    def perturbed(self, rng: np.random.Generator, position_sigma: float, rotation_sigma: float) -> Camera:
        """This camera moved by N(0, σ²) per axis and turned by a small random rotation: what a
        calibration that is slightly off believes the camera to be."""
        from planner.se3 import rotvec_to_matrix

        dR = rotvec_to_matrix(rng.normal(0.0, rotation_sigma, 3))
        center = self.center + rng.normal(0.0, position_sigma, 3)
        R = dR @ self.R
        return Camera(self.name, self.K, R, -R @ center, self.width, self.height, self.max_range)


class CameraSet:
    """A rig's cameras prepared for triangulation: their pixel projections (C×3×4) and the
    normalised, conditioned ones the DLT uses. Built once per calibration."""

    def __init__(self, cameras: list[Camera]) -> None:
        self.cameras = list(cameras)
        self.P = np.stack([c.P for c in cameras])
        self.K_inv = np.stack([np.linalg.inv(c.K) for c in cameras])
        centers = np.stack([c.center for c in cameras])
        # condition the world on the rig: its middle, and the cameras' RMS distance from it
        self.center = centers.mean(axis=0)
        self.scale = float(np.sqrt(((centers - self.center) ** 2).sum(axis=1).mean())) or 1.0
        T = np.eye(4)
        T[:3, :3] *= self.scale
        T[:3, 3] = self.center
        self.Pn = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cameras]) @ T  # X' → normalised image


@dataclass(frozen=True)
class Triangulation:
    """Per marker: its position (NaN where fewer than two views), views used, RMS reprojection (px)."""

    points: np.ndarray  # M×3, m
    views: np.ndarray  # M, int
    reprojection_px: np.ndarray  # M


def triangulate(rig: CameraSet, uv: np.ndarray, seen: np.ndarray, iterations: int = 3) -> Triangulation:
    """Triangulate M markers from ``uv`` (M×C×2 pixels) where ``seen`` (M×C bool) says which
    camera saw which marker: normalised DLT, then ``iterations`` Gauss–Newton steps in pixels."""
    uv = np.asarray(uv, dtype=float)
    seen = np.asarray(seen, dtype=bool)
    M = seen.shape[0]
    views = seen.sum(axis=1)
    points = np.full((M, 3), np.nan)
    reproj = np.full(M, np.nan)
    ok = views >= 2
    if not ok.any():
        return Triangulation(points, views, reproj)
    uv_ok, seen_ok = uv[ok], seen[ok]
    with np.errstate(divide="ignore", invalid="ignore"):  # rays with no baseline: no point, not a warning
        X = dlt(rig, uv_ok, seen_ok)
        for _ in range(iterations):
            X = _gauss_newton_step(rig.P, uv_ok, seen_ok, X)
        residual = _residuals(rig.P, uv_ok, X)
    squared = np.where(seen_ok, (residual ** 2).sum(axis=2), 0.0)
    points[ok] = X
    reproj[ok] = np.sqrt(squared.sum(axis=1) / views[ok])
    bad = ~np.isfinite(points).all(axis=1) | ~np.isfinite(reproj)
    points[bad], reproj[bad] = np.nan, np.nan
    return Triangulation(points, np.where(bad, 0, views), reproj)


def dlt(rig: CameraSet, uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """The linear estimate alone (M×3): image points through K⁻¹, the world conditioned on the rig.
    An ad-hoc per-row normalisation of the design matrix instead degrades it to millimetres
    (Hartley & Zisserman's normalisation is what keeps it at the noise floor)."""
    h = np.concatenate([uv, np.ones((*uv.shape[:2], 1))], axis=2)  # M×C×3
    xn = np.einsum("cij,mcj->mci", rig.K_inv, h)
    xn = xn[..., :2] / xn[..., 2:3]
    Pn = rig.Pn[None]
    rows_u = xn[..., 0:1] * Pn[:, :, 2, :] - Pn[:, :, 0, :]  # M×C×4
    rows_v = xn[..., 1:2] * Pn[:, :, 2, :] - Pn[:, :, 1, :]
    A = np.where(np.concatenate([seen, seen], axis=1)[..., None], np.concatenate([rows_u, rows_v], axis=1), 0.0)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1, :]
    return rig.center + rig.scale * Xh[:, :3] / Xh[:, 3:4]


def _residuals(P: np.ndarray, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = np.einsum("cij,mj->mci", P[:, :, :3], X) + P[None, :, :, 3]
    return uv - x[..., :2] / x[..., 2:3]


def _gauss_newton_step(P: np.ndarray, uv: np.ndarray, seen: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = np.einsum("cij,mj->mci", P[:, :, :3], X) + P[None, :, :, 3]  # M×C×3
    w = x[..., 2:3]
    proj = x[..., :2] / w
    r = np.where(seen[..., None], uv - proj, 0.0)  # where(): an unseen camera's garbage never leaks in
    # d(proj)/dX = (P_row − proj · P_3) / w, rows 0 and 1, the 3×3 block
    J = (P[None, :, :2, :3] - proj[..., None] * P[None, :, None, 2, :3]) / w[..., None]  # M×C×2×3
    J = np.where(seen[..., None, None], J, 0.0)
    JtJ = np.einsum("mcij,mcik->mjk", J, J)
    Jtr = np.einsum("mcij,mci->mj", J, r)
    JtJ += 1e-12 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    return X + np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
