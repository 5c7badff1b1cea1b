"""The electromagnet and what its field does to the catheter tip (docs/algorithms.md: magnetic actuation).

- :class:`CoilModel`, a physical model of a cored coil sized for a UR10: the winding as rings of
  current (off-axis loop fields from complete elliptic integrals), the iron core as a uniformly
  magnetised cylinder — equivalently a sheet of surface current on its side — magnetised
  self-consistently, ``M = χ H₀ / (1 + χ N_m)``, with ``H₀`` the winding's mean axial field over the
  core and ``N_m`` the cylinder's magnetometric demagnetising factor computed the same way. It only
  generates the "measured" field map and checks the fit; the control loop never evaluates it.
- :class:`FieldFit`, the current-to-field map at 1 A fitted in a representation that holds from 10
  to 200 mm (a raw polynomial in distance does not: ``bench.magnetics`` shows where it fails).
  Default ``multipole``: the axisymmetric exterior expansion ``ψ = Σₙ aₙ Pₙ(cos θ) / rⁿ⁺¹`` about
  a point on the axis behind the face — a polynomial in ``1/r`` whose off-axis continuation is exact
  for a source-free field, so its divergence and curl vanish by construction. Also ``poly_u`` (a
  5th-order polynomial in (ρ, 1/(z + z₀)) per component: the paper's form in the variable that
  works) and ``poly`` (the paper's raw 5th-order polynomial in (ρ, z)), for comparison. The fit
  refuses points outside its data.
- :func:`wrench` (eq. 2), :func:`rotation_between` (Rodrigues), :func:`coil_pose` (eq. 4).
- :class:`DeflectionModel`: the distal segment as a pseudo-rigid-body cantilever (Howell) loaded at
  its tip by the magnet's torque ``μ × B`` and the gradient force ``∇(μᵀB)``.

Frames: the coil frame {C} has z along the coil axis, out of the front face at z = 0; the winding
fills z ∈ [−L, 0]. SI units throughout; fields in T per A of coil current.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq
from scipy.special import ellipe, ellipk

from planner.se3 import rotvec_to_matrix

MU0 = 4e-7 * math.pi


# ---- the physical coil -----------------------------------------------------------------------

def loop_field(radius: np.ndarray, z_loop: np.ndarray, current: np.ndarray, rho: np.ndarray,
               z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B_ρ, B_z) at points (ρ, z) (P,) of coaxial circular loops (K,) summed, by the closed form
    with complete elliptic integrals (Smythe, *Static and Dynamic Electricity* §7.10)."""
    a = np.asarray(radius, dtype=float)[:, None]
    z0 = np.asarray(z_loop, dtype=float)[:, None]
    current = np.asarray(current, dtype=float)[:, None]
    rho = np.asarray(rho, dtype=float)[None, :]
    zeta = np.asarray(z, dtype=float)[None, :] - z0
    outer = (a + rho) ** 2 + zeta ** 2
    inner = (a - rho) ** 2 + zeta ** 2
    m = np.clip(4.0 * a * rho / outer, 0.0, 1.0 - 1e-15)
    K, E = ellipk(m), ellipe(m)
    root = np.sqrt(outer)
    scale = MU0 * current / (2.0 * np.pi * root)
    Bz = scale * (K + (a ** 2 - rho ** 2 - zeta ** 2) / inner * E)
    safe_rho = np.where(rho > 1e-12, rho, 1.0)
    Br = np.where(rho > 1e-12, scale * zeta / safe_rho * (-K + (a ** 2 + rho ** 2 + zeta ** 2) / inner * E), 0.0)
    return Br.sum(axis=0), Bz.sum(axis=0)


@dataclass(frozen=True)
class CoilModel:
    """A cored electromagnet sized for a UR10 (1500 turns, Ø40–120 mm winding 120 mm long,
    soft-iron core Ø36 × 120 mm; ≈ 3.4 Ω). ``gain`` scales the whole field: the calibration knob."""

    turns: int = 1500
    inner_radius: float = 0.020
    outer_radius: float = 0.060
    length: float = 0.120
    core_radius: float = 0.018
    core_length: float = 0.120
    core_susceptibility: float = 5000.0  # soft iron, far from saturation (linear below ~15 A)
    gain: float = 1.0
    layers: int = 10
    rings: int = 40
    sheet_rings: int = 120

    def winding(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The winding as rings: radii, heights, current per ring for 1 A."""
        dr = (self.outer_radius - self.inner_radius) / self.layers
        dz = self.length / self.rings
        radii = self.inner_radius + dr * (np.arange(self.layers) + 0.5)
        heights = -self.length + dz * (np.arange(self.rings) + 0.5)
        R, Z = np.meshgrid(radii, heights, indexing="ij")
        per_ring = self.turns / (self.layers * self.rings)
        return R.ravel(), Z.ravel(), np.full(R.size, per_ring)

    def _sheet(self, magnetisation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The core's equivalent surface current: K = M on its side, as rings."""
        dz = self.core_length / self.sheet_rings
        heights = -self.core_length + dz * (np.arange(self.sheet_rings) + 0.5)
        return (np.full(self.sheet_rings, self.core_radius), heights,
                np.full(self.sheet_rings, magnetisation * dz))

    def _core_samples(self, n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points filling the core and their volume weights (midpoint rule in ρ and z)."""
        rho = self.core_radius * (np.arange(n) + 0.5) / n
        z = -self.core_length * (np.arange(2 * n) + 0.5) / (2 * n)
        P, Z = np.meshgrid(rho, z, indexing="ij")
        return P.ravel(), Z.ravel(), P.ravel() / P.sum()

    @property
    def magnetisation(self) -> float:
        """M (A/m) of the core at 1 A coil current."""
        if self.core_radius <= 0 or self.core_susceptibility <= 0:
            return 0.0
        rho, z, w = self._core_samples()
        _, Bz = loop_field(*self.winding(), rho, z)
        H0 = float(w @ Bz) / MU0
        return self.core_susceptibility * H0 / (1.0 + self.core_susceptibility * self.demagnetising_factor)

    @property
    def demagnetising_factor(self) -> float:
        """N_m = −⟨H_z⟩ / M over a uniformly magnetised cylinder of the core's shape."""
        rho, z, w = self._core_samples()
        _, Bz = loop_field(*self._sheet(1.0), rho, z)
        return 1.0 - float(w @ Bz) / MU0  # H = B/μ0 − M inside, M = 1

    def field(self, points: np.ndarray) -> np.ndarray:
        """B (T, N×3) at 1 A at points (N×3) in {C}, outside the winding and the core."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        rho = np.hypot(p[:, 0], p[:, 1])
        Br, Bz = loop_field(*self.winding(), rho, p[:, 2])
        M = self.magnetisation
        if M:
            Br_c, Bz_c = loop_field(*self._sheet(M), rho, p[:, 2])
            Br, Bz = Br + Br_c, Bz + Bz_c
        cos, sin = _azimuth(p, rho)
        return self.gain * np.stack([Br * cos, Br * sin, Bz], axis=1)


def _azimuth(p: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    safe = np.where(rho > 1e-15, rho, 1.0)
    return np.where(rho > 1e-15, p[:, 0] / safe, 1.0), np.where(rho > 1e-15, p[:, 1] / safe, 0.0)


def thick_solenoid_on_axis(z: np.ndarray, turns: int, inner_radius: float, outer_radius: float,
                           length: float) -> np.ndarray:
    """B_z (T at 1 A) on the axis of an air-core multilayer solenoid filling z ∈ [−L, 0]
    (the closed-form thick-solenoid formula) — an independent check of the winding's rings."""
    z = np.asarray(z, dtype=float)
    b = 0.5 * length
    zc = z + b  # from the coil centre

    def term(u: np.ndarray) -> np.ndarray:
        return u * np.log((outer_radius + np.sqrt(outer_radius ** 2 + u ** 2))
                          / (inner_radius + np.sqrt(inner_radius ** 2 + u ** 2)))

    return MU0 * turns / (2.0 * length * (outer_radius - inner_radius)) * (term(zc + b) - term(zc - b))


# ---- the fitted field map --------------------------------------------------------------------

class OutsideFieldMap(ValueError):
    """A point where the field map has no data: the fit refuses rather than extrapolates."""


REPRESENTATIONS = ("multipole", "poly_u", "poly")


@dataclass
class FieldFit:
    """B₁(p) in {C} (T per A) fitted to a map measured on the coil's xz plane (axisymmetric)."""

    representation: str
    order: int
    center: float  # m on the axis: the multipole origin (z₀ < 0, behind the face), or poly_u's offset
    coefficients: np.ndarray
    rho_max: float
    z_min: float
    z_max: float
    stats: dict = field(default_factory=dict)

    # -- fitting -------------------------------------------------------------------------------

    @classmethod
    def fit(cls, x: np.ndarray, z: np.ndarray, bx: np.ndarray, bz: np.ndarray, representation: str = "multipole",
            order: int = 5, center: float = -0.06) -> FieldFit:
        """Least squares on (B_x, B_z) at points (x, 0, z) of the xz plane (x signed)."""
        if representation not in REPRESENTATIONS:
            raise ValueError(f"representation must be one of {', '.join(REPRESENTATIONS)}")
        x, z, bx, bz = (np.asarray(v, dtype=float) for v in (x, z, bx, bz))
        rho = np.abs(x)
        b_rho = np.where(x >= 0, bx, -bx)
        A_rho, A_z = _design(representation, order, center, rho, z)
        A = np.vstack([A_rho, A_z])
        target = np.concatenate([b_rho, bz])
        scale = np.abs(A).max(axis=0)
        scale[scale == 0] = 1.0
        coefficients, *_ = np.linalg.lstsq(A / scale, target, rcond=None)
        out = cls(representation, order, center, coefficients / scale, float(rho.max()), float(z.min()),
                  float(z.max()))
        out.stats = out.quality(x, z, bx, bz)
        return out

    def quality(self, x: np.ndarray, z: np.ndarray, bx: np.ndarray, bz: np.ndarray) -> dict:
        """RMSE (mT), mean relative error of |B| (%), max error (mT) against measured points."""
        B = self.field_at(np.stack([x, np.zeros_like(x), z], axis=1), check=False)
        error = np.hypot(B[:, 0] - bx, B[:, 2] - bz)
        magnitude = np.hypot(bx, bz)
        return {"rmse_mT": float(np.sqrt((error ** 2).mean()) * 1e3),
                "mean_relative_error_pct": float((error / magnitude).mean() * 100.0),
                "max_error_mT": float(error.max() * 1e3), "mean_field_mT": float(magnitude.mean() * 1e3),
                "points": len(x)}

    # -- evaluation ----------------------------------------------------------------------------

    def contains(self, points: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
        p = np.atleast_2d(points)
        rho = np.hypot(p[:, 0], p[:, 1])
        return ((rho <= self.rho_max + tolerance) & (p[:, 2] >= self.z_min - tolerance)
                & (p[:, 2] <= self.z_max + tolerance))

    def check(self, points: np.ndarray) -> None:
        inside = self.contains(points)
        if not inside.all():
            p = np.atleast_2d(points)[~inside][0]
            raise OutsideFieldMap(
                f"point ({p[0] * 1e3:.1f}, {p[1] * 1e3:.1f}, {p[2] * 1e3:.1f}) mm in the coil frame is outside the "
                f"field map (axial {self.z_min * 1e3:.0f}–{self.z_max * 1e3:.0f} mm from the face, radial ≤ "
                f"{self.rho_max * 1e3:.0f} mm)")

    def field_at(self, points: np.ndarray, check: bool = True) -> np.ndarray:
        """B₁ (T per A, N×3) at points (N×3) in {C}."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if check:
            self.check(p)
        rho = np.hypot(p[:, 0], p[:, 1])
        A_rho, A_z = _design(self.representation, self.order, self.center, rho, p[:, 2])
        b_rho, b_z = A_rho @ self.coefficients, A_z @ self.coefficients
        cos, sin = _azimuth(p, rho)
        return np.stack([b_rho * cos, b_rho * sin, b_z], axis=1)

    def field_and_gradient(self, point: np.ndarray, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
        """B₁ (3,) and G₁ = ∂B₁/∂p (3×3, G[i, j] = ∂B_i/∂p_j) at one point in {C}.

        Multipole: in closed form, scalar arithmetic (it runs in control and planning loops). An
        axial multipole's z-derivative is the next one, ``∂ψₙ/∂z = −(n+1) ψₙ₊₁``, which gives
        ∂B/∂z; the field being curl- and divergence-free and axisymmetric gives the rest.
        Polynomials: central differences of the closed form, seven points in one batch."""
        p = np.asarray(point, dtype=float)
        self.check(p[None])
        if self.representation == "multipole":
            return _multipole_field_and_gradient(self.coefficients, self.center, float(p[0]), float(p[1]),
                                                 float(p[2]))
        stencil = np.vstack([p, p + h * np.eye(3), p - h * np.eye(3)])
        B = self.field_at(stencil, check=False)
        G = (B[1:4] - B[4:7]).T / (2.0 * h)
        return B[0], G


def _design(representation: str, order: int, center: float, rho: np.ndarray, z: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Columns of (B_ρ, B_z) per coefficient at points (ρ, z)."""
    if representation == "multipole":
        return _multipole_columns(order, center, rho, z)
    if representation == "poly_u":
        u = 1.0 / (z - center)  # center < 0: u = 1/(z + |z₀|)
        return _poly_columns(order, rho, u)
    return _poly_columns(order, rho, z)


def _poly_columns(order: int, rho: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A total-degree polynomial in (ρ, s) per component, with the axisymmetric parities: B_ρ odd
    in ρ, B_z even. The two components get separate coefficients (stacked)."""
    odd = [(i, j) for i in range(1, order + 1, 2) for j in range(order + 1 - i)]
    even = [(i, j) for i in range(0, order + 1, 2) for j in range(order + 1 - i)]
    cols_rho = np.stack([rho ** i * s ** j for i, j in odd], axis=1)
    cols_z = np.stack([rho ** i * s ** j for i, j in even], axis=1)
    n_odd, n_even = cols_rho.shape[1], cols_z.shape[1]
    A_rho = np.hstack([cols_rho, np.zeros((len(rho), n_even))])
    A_z = np.hstack([np.zeros((len(rho), n_odd)), cols_z])
    return A_rho, A_z


def _multipole_field_and_gradient(a: np.ndarray, center: float, x: float, y: float, z: float
                                  ) -> tuple[np.ndarray, np.ndarray]:
    rho = math.hypot(x, y)
    zp = z - center
    r = math.hypot(rho, zp)
    c, s = zp / r, rho / r
    # Legendre P_n(c) and P'_n(c) for n = 0 … N+1 (one more for the z-derivative)
    N = len(a)
    P, dP = [1.0, c], [0.0, 1.0]
    for n in range(1, N + 1):
        P.append(((2 * n + 1) * c * P[n] - n * P[n - 1]) / (n + 1))
        dP.append(dP[n - 1] + (2 * n + 1) * P[n])
    # the unit n-pole fields (ρ, z) for n = 1 … N+1, each once: term n uses pole n for B and, as
    # ∂/∂z of term n = −(n+1) × the (n+1)-pole field, pole n+1 for the gradient
    poles = []
    for n in range(1, N + 2):
        inv = r ** -(n + 2)
        br, bt = (n + 1) * P[n] * inv, dP[n] * s * inv
        poles.append((br * s + bt * c, br * c - bt * s))
    b_rho = b_z = d_rho = d_z = 0.0
    for k, coefficient in enumerate(a):
        n = k + 1  # dipole first
        coefficient = float(coefficient)
        f_rho, f_z = poles[k]
        b_rho += coefficient * f_rho
        b_z += coefficient * f_z
        g_rho, g_z = poles[k + 1]
        d_rho -= coefficient * (n + 1) * g_rho
        d_z -= coefficient * (n + 1) * g_z
    if rho > 1e-12:
        cos, sin = x / rho, y / rho
        ratio = b_rho / rho  # B_ρ/ρ
    else:
        cos, sin = 1.0, 0.0
        ratio = -0.5 * d_z  # its limit on the axis (from ∇·B = 0)
    drho_rho = -d_z - ratio  # ∂B_ρ/∂ρ, from ∇·B = 0
    gxx = drho_rho * cos * cos + ratio * sin * sin
    gyy = drho_rho * sin * sin + ratio * cos * cos
    gxy = (drho_rho - ratio) * sin * cos
    gxz, gyz = d_rho * cos, d_rho * sin  # ∂B_x/∂z = ∂B_z/∂x (∇×B = 0)
    B = np.array([b_rho * cos, b_rho * sin, b_z])
    G = np.array([[gxx, gxy, gxz], [gxy, gyy, gyz], [gxz, gyz, d_z]])
    return B, G


def _multipole_columns(order: int, center: float, rho: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B = −∇(Pₙ(cos θ)/rⁿ⁺¹) for n = 1 … order+1 about (0, 0, center): dipole to 2^(order+1)-pole."""
    zp = z - center
    r = np.hypot(rho, zp)
    c = zp / r
    s = rho / r
    cols_rho, cols_z = [], []
    P_prev, P = np.ones_like(c), c  # P0, P1
    dP_prev, dP = np.zeros_like(c), np.ones_like(c)
    for n in range(1, order + 2):
        br = (n + 1) * P / r ** (n + 2)
        bt = dP * s / r ** (n + 2)
        cols_rho.append(br * s + bt * c)
        cols_z.append(br * c - bt * s)
        # Legendre recursion: (n+1) P_{n+1} = (2n+1) c P_n − n P_{n−1};  P'_{n+1} = P'_{n−1} + (2n+1) P_n
        P_next = ((2 * n + 1) * c * P - n * P_prev) / (n + 1)
        dP_next = dP_prev + (2 * n + 1) * P
        P_prev, P, dP_prev, dP = P, P_next, dP, dP_next
    return np.stack(cols_rho, axis=1), np.stack(cols_z, axis=1)


def read_field_map(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A map CSV (x_mm, z_mm, bx_mT, by_mT, bz_mT; header line; ``#`` comments) → SI arrays."""
    with open(path) as file:
        lines = [line for line in file if line.strip() and not line.lstrip().startswith("#")]
    if lines and lines[0].lstrip()[0] not in "+-.0123456789":
        lines = lines[1:]  # the header
    data = np.loadtxt(lines, delimiter=",", ndmin=2)
    if data.shape[1] < 5:
        raise ValueError(f"{path}: expected columns x_mm, z_mm, bx_mT, by_mT, bz_mT")
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: non-finite values")
    return data[:, 0] * 1e-3, data[:, 1] * 1e-3, data[:, 2] * 1e-3, data[:, 4] * 1e-3


def synthetic_field_map(model: CoilModel, x_mm: np.ndarray, z_mm: np.ndarray, noise_mT: float = 0.02,
                        relative_noise: float = 0.002, seed: int = 0) -> np.ndarray:
    """A teslameter survey of ``model`` at 1 A on its xz plane: rows (x_mm, z_mm, bx_mT, by_mT,
    bz_mT), each component with N(0, (noise + relative·|B|)²) noise."""
    X, Z = np.meshgrid(np.asarray(x_mm, dtype=float), np.asarray(z_mm, dtype=float), indexing="ij")
    points = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1) * 1e-3
    B = model.field(points) * 1e3
    rng = np.random.default_rng(seed)
    sigma = noise_mT + relative_noise * np.linalg.norm(B, axis=1, keepdims=True)
    B = B + rng.normal(0.0, 1.0, B.shape) * sigma
    return np.column_stack([X.ravel(), Z.ravel(), B])


# ---- wrench and pose -------------------------------------------------------------------------

def wrench(B: np.ndarray, G: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Force ``∇(mᵀB) = Gᵀ m`` (N) and torque ``m × B`` (N·m) on a point dipole ``m`` (A·m²) in a
    field B (T) with gradient ``G[i, j] = ∂B_i/∂x_j`` (eq. 2)."""
    m = np.asarray(m, dtype=float)
    return np.asarray(G).T @ m, np.cross(m, B)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation taking unit direction ``a`` to ``b`` by Rodrigues' formula
    ``R = I + sin γ [k]× + (1 − cos γ) [k]×²``; antiparallel: a half turn about an axis ⊥ a."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        k = np.cross(a, helper)
        k /= np.linalg.norm(k)
        K = _skew(k)
        return np.eye(3) + 2.0 * K @ K
    K = _skew(axis / s)
    return np.eye(3) + s * K + (1.0 - c) * K @ K


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def coil_pose(tip: np.ndarray, direction: np.ndarray, standoff: float, roll: float = 0.0,
              reference_x: np.ndarray | None = None) -> np.ndarray:
    """The coil TCP (4×4 in {G}) on the line through the tip along ``direction`` at ``standoff``
    from it, its z axis along r_μ (from the coil to the tip) so the tip sits on the coil axis
    (eq. 4). ``roll`` turns the coil about its own axis (free: the field is axisymmetric);
    ``reference_x`` (projected ⊥ the axis) fixes where roll 0 points its x axis."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z_c = -d
    R = rotation_between(np.array([0.0, 0.0, 1.0]), z_c)
    if reference_x is not None:
        x_ref = np.asarray(reference_x, dtype=float) - (np.asarray(reference_x, dtype=float) @ z_c) * z_c
        if np.linalg.norm(x_ref) > 1e-9:
            x_ref /= np.linalg.norm(x_ref)
            R = np.column_stack([x_ref, np.cross(z_c, x_ref), z_c])
    if roll:
        R = rotvec_to_matrix(roll * z_c) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(tip, dtype=float) + standoff * d
    return T


# ---- deflection ------------------------------------------------------------------------------

@dataclass(frozen=True)
class DeflectionModel:
    """The distal segment: a cantilever of free length L and bending stiffness EI, base tangent
    along the plane's x axis, with the tip magnet (moment m along the tip, length l_m) beyond it.

    Pseudo-rigid-body model (Howell, *Compliant Mechanisms*, 2001; end-moment constants γ = 0.7346,
    c_θ = 1.5164, K_Θ = 2.0643, exact for a pure end moment): a pivot at (1 − γ)L, a torsion spring
    ``K = γ K_Θ EI / L``, tip angle ``θ = c_θ Θ``. Loads: the magnet's torque ``(μ × B)_z`` and the
    gradient force acting at the magnet's centre. β is the direction from the tip to the coil, in
    the plane; the field at the tip points along β for a negative current (the coil's z axis points
    from the coil to the tip). Planning places the coil relative to the *deflected* tip (on its
    axis at the stand-off), so :meth:`tip_angle` and :meth:`current_for` need the fit on the axis
    only; :meth:`fixed_coil_path` then checks that the tip, starting straight with the coil held
    there, really follows the current ramp to that equilibrium (and that it is stable). Not
    modelled: gravity on the magnet (9 mN, a few degrees of sag for stiff shafts), contact with
    the vessel wall."""

    bending_stiffness: float = 1.5e-4  # N·m², EI (4 Fr nylon-12)
    free_length: float = 0.05  # m
    magnet_moment: float = 0.135  # A·m², N45 Ø4 × 10 mm
    magnet_length: float = 0.010  # m
    gamma: float = 0.7346
    c_theta: float = 1.5164
    k_theta: float = 2.0643

    @property
    def spring(self) -> float:
        return self.gamma * self.k_theta * self.bending_stiffness / self.free_length

    def _wrench_in_plane(self, theta: float, current: float, beta: float, B1: np.ndarray, G1: np.ndarray
                         ) -> tuple[float, tuple[float, float]]:
        """The magnet's torque (N·m about the plane's normal) and force (N, in the plane) at tip
        angle θ, the coil's field direction β; B1, G1 on the coil axis at the stand-off (in {C}).
        Scalar arithmetic: the solvers call it thousands of times per plan."""
        # the bending plane: e1 along the base tangent, e2 ⊥ it; the coil's z points from the coil
        # to the tip, i.e. −(cos β, sin β); its x axis in the plane, its y axis the plane's normal
        zx, zy = -math.cos(beta), -math.sin(beta)
        xx, xy = -zy, zx
        mx, my = self.magnet_moment * math.cos(theta), self.magnet_moment * math.sin(theta)
        mcx, mcz = mx * xx + my * xy, mx * zx + my * zy  # m in {C} (its y component is 0)
        bx, bz = current * float(B1[0]), current * float(B1[2])
        Bx, By = bx * xx + bz * zx, bx * xy + bz * zy
        torque = mx * By - my * Bx
        fx = current * (float(G1[0, 0]) * mcx + float(G1[2, 0]) * mcz)  # F = Gᵀ m
        fz = current * (float(G1[0, 2]) * mcx + float(G1[2, 2]) * mcz)
        return torque, (fx * xx + fz * zx, fx * xy + fz * zy)

    def force(self, theta: float, current: float, beta: float, B1: np.ndarray, G1: np.ndarray) -> np.ndarray:
        return np.array(self._wrench_in_plane(theta, current, beta, B1, G1)[1])

    def magnet_position(self, theta: float) -> np.ndarray:
        """The magnet's centre in the bending plane (m; the segment's base at the origin)."""
        Theta = theta / self.c_theta
        L = self.free_length
        return (np.array([(1.0 - self.gamma) * L, 0.0]) + self.gamma * L * np.array([math.cos(Theta), math.sin(Theta)])
                + 0.5 * self.magnet_length * np.array([math.cos(theta), math.sin(theta)]))

    def shape(self, theta: float, samples: int = 16) -> np.ndarray:
        """The segment's predicted centreline at tip angle θ, in the bending plane (m; base at the
        origin, along x): the beam as a circular arc of length L turning through θ (the exact
        shape under the pure end moment the pseudo-rigid-body constants are fitted to; its end
        lies within 1 % of L of the model's link end up to 75°), then the magnet straight along θ.
        ``samples`` points on the arc, then the magnet's far end: for drawing the bend."""
        L = self.free_length
        s = np.linspace(0.0, L, samples)
        if abs(theta) < 1e-9:
            arc = np.column_stack([s, np.zeros_like(s)])
        else:
            k = theta / L  # curvature
            arc = np.column_stack([np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k])
        end = arc[-1] + self.magnet_length * np.array([math.cos(theta), math.sin(theta)])
        return np.vstack([arc, end])

    def loads(self, theta: float, Theta: float, current: float, beta: float, B1: np.ndarray, G1: np.ndarray
              ) -> float:
        """Moment about the pivot (N·m) of the magnet's torque and force at tip angle θ."""
        torque, (fx, fy) = self._wrench_in_plane(theta, current, beta, B1, G1)
        gl, half = self.gamma * self.free_length, 0.5 * self.magnet_length
        lx = gl * math.cos(Theta) + half * math.cos(theta)
        ly = gl * math.sin(Theta) + half * math.sin(theta)
        return torque + lx * fy - ly * fx

    def tip_angle(self, current: float, beta: float, B1: np.ndarray, G1: np.ndarray) -> float:
        """Equilibrium tip angle θ (rad) for a coil current (A, signed) with the field direction β."""
        def residual(Theta: float) -> float:
            return self.loads(self.c_theta * Theta, Theta, current, beta, B1, G1) - self.spring * Theta

        f0 = residual(0.0)
        if abs(f0) < 1e-15:
            return 0.0
        step = math.copysign(math.radians(2.0) / self.c_theta, f0)  # bracket coarsely, then Brent
        limit = math.radians(179.0) / self.c_theta
        a, fa = 0.0, f0
        while abs(a) < limit:
            b = a + step
            fb = residual(b)
            if fa * fb <= 0:
                return self.c_theta * brentq(residual, min(a, b), max(a, b), xtol=1e-13)
            a, fa = b, fb
        return self.c_theta * a

    def fixed_coil_path(self, currents: np.ndarray, coil: np.ndarray, beta: float, fit: FieldFit
                        ) -> np.ndarray:
        """The tip angles (rad) as the current follows ``currents`` (from 0, one sign, rising) with
        the coil held where the plan put it — its face centre at ``coil`` (plane coordinates, m),
        its axis along −(cos β, sin β) — the field and gradient taken at the magnet wherever it is.
        Quasi-static: each equilibrium is continued from the one before; NaN from the point where
        the tip loses its equilibrium (it would jump) or leaves the field map."""
        zx, zy = -math.cos(beta), -math.sin(beta)
        xx, xy = -zy, zx  # the coil's in-plane x axis (any roll: the field is axisymmetric)

        def residual(Theta: float, current: float) -> float:
            theta = self.c_theta * Theta
            m = self.magnet_position(theta)
            rx, ry = m[0] - coil[0], m[1] - coil[1]
            local = np.array([rx * xx + ry * xy, 0.0, rx * zx + ry * zy])
            B1, G1 = fit.field_and_gradient(local)
            return self.loads(theta, Theta, current, beta, B1, G1) - self.spring * Theta

        out = np.full(len(currents), np.nan)
        Theta = 0.0
        step = math.radians(0.5) / self.c_theta
        for k, current in enumerate(currents):
            try:
                f = residual(Theta, current)
                if abs(f) > 1e-15:
                    direction = math.copysign(step, f)
                    a, fa = Theta, f
                    for _ in range(240):  # at most 120° of travel for one current step: beyond, a jump
                        b = a + direction
                        fb = residual(b, current)
                        if fa * fb <= 0:
                            Theta = brentq(residual, min(a, b), max(a, b), args=(current,), xtol=1e-12)
                            break
                        a, fa = b, fb
                    else:
                        return out
                h = 1e-4
                if residual(Theta + h, current) - residual(Theta - h, current) > 0:
                    return out  # an unstable equilibrium: the tip would not stay there
            except OutsideFieldMap:
                return out
            out[k] = self.c_theta * Theta
        return out

    def current_for(self, angle: float, beta: float, B1: np.ndarray, G1: np.ndarray, max_current: float
                    ) -> float | None:
        """The smallest |I| ≤ max_current (signed) bending the tip to ``angle``; None if none does."""
        sign = 1.0 if self.tip_angle(1.0, beta, B1, G1) * angle > 0 else -1.0

        def residual(current: float) -> float:
            return self.tip_angle(sign * current, beta, B1, G1) - angle

        if abs(angle) < 1e-12:
            return 0.0
        hi = residual(max_current)
        if (hi < 0) if angle > 0 else (hi > 0):
            return None
        return sign * brentq(residual, 0.0, max_current, xtol=1e-9)


@dataclass(frozen=True)
class CurrentPlan:
    current: float  # A, signed
    field_direction: float  # rad, β: from the tip to the coil, in the bending plane
    coil: np.ndarray  # m, the coil face centre in the plane
    ramp: np.ndarray  # A, 0 → current
    path: np.ndarray  # rad, the tip angle along the ramp with the coil held


def plan_current(model: DeflectionModel, fit: FieldFit, angle: float, betas: list[float], standoff: float,
                 max_current: float, tolerance: float = math.radians(0.25)
                 ) -> tuple[CurrentPlan | None, list[float]]:
    """The least-current plan over the field directions ``betas`` whose equilibrium the tip really
    reaches, stably, with the coil held at its planned place while the current ramps from 0; and,
    for a refusal, where the tip would settle for each direction that had a current."""
    best: CurrentPlan | None = None
    settled: list[float] = []
    for beta in betas:
        current = model.current_for(angle, beta, *fit.field_and_gradient(np.array([0.0, 0.0, standoff])),
                                    max_current)
        if current is None or (best is not None and abs(current) >= abs(best.current)):
            continue
        coil = model.magnet_position(angle) + standoff * np.array([math.cos(beta), math.sin(beta)])
        ramp = np.linspace(0.0, current, 41)
        path = model.fixed_coil_path(ramp, coil, beta, fit)
        settled.append(float(path[-1]))
        if np.isfinite(path[-1]) and abs(path[-1] - angle) < tolerance:
            best = CurrentPlan(current, beta, coil, ramp, path)
    return best, settled
