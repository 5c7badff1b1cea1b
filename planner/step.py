"""One control step of one arm in free space (docs/algorithms.md: the potential field; joint velocities): twist from the
potential field, joint
velocities by damped least squares, then the joint velocity/acceleration/position box.

The obstacle-aware QP of eqs. 6–10 replaces the damped-least-squares solve when an obstacle is
within the outer margin r2; everything around it (twist, limits, reached) stays as here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg.blas import dsyrk
from scipy.linalg.lapack import dgesdd, dgesv, dpotrf

from planner.kinematics import ArmKinematics
from planner.limits import Cycle, JointLimits, scale_into_box, velocity_bounds


@dataclass(frozen=True)
class FreeSpaceGains:
    """Gains and limits of the free-space step (SI units)."""

    K_a: float = 0.25  # attraction speed far from the goal, m/s (eq. 5b)
    r_g: float = 0.05  # goal radius, m (eq. 5b): inside it the speed falls off linearly
    K_omega: float = 2.0  # orientation gain, 1/s
    omega_max: float = 1.0  # TCP angular speed limit, rad/s
    v_tcp_max: float = 0.25  # TCP linear speed limit, m/s
    sigma_0: float = 0.04  # damping starts when the smallest singular value of J falls below this
    lambda_max: float = 0.04  # damping at a singularity (Chiaverini's singular-region DLS)
    reached_position: float = 1e-3  # m (1 mm)
    reached_angle: float = np.deg2rad(0.5)  # rad (0.5°)


@dataclass(frozen=True)
class Target:
    """A TCP goal pose in {G} with an optional per-target speed limit (m/s)."""

    p_g: np.ndarray
    R_g: np.ndarray
    max_speed: float | None = None


@dataclass(frozen=True)
class StepResult:
    qd: np.ndarray  # joint velocity command, rad/s
    v_a: np.ndarray  # attraction (eq. 5b) after the TCP speed limit, m/s
    v_e: np.ndarray  # resulting TCP linear velocity asked of the arm, m/s
    omega: np.ndarray  # TCP angular velocity asked of the arm, rad/s
    position_error: float  # ‖p_e − p_g‖, m
    angle_error: float  # angle of R_g R_eᵀ, rad
    sigma_min: float  # smallest singular value of the TCP Jacobian
    damping: float  # λ used by the damped least squares
    reached: bool


def damped_least_squares(J: np.ndarray, twist: np.ndarray, sigma_0: float, lambda_max: float
                         ) -> tuple[np.ndarray, float, float]:
    """``q̇ = V diag(σ/(σ²+λ²)) Uᵀ x`` with ``λ² = λ_max²(1 − (σ_min/σ_0)²)`` below σ_0, else 0.

    Returns (q̇, σ_min, λ). Exactly J⁻¹x away from singularities; bounded near them. The singular
    values and the solve call LAPACK directly: on a 6×6 numpy.linalg's wrappers cost several times
    the factorisations themselves (≈ 25 µs for the SVD, 13 µs for the solve against 13 and 2 µs).
    """
    _, singular, _, info = dgesdd(J, compute_uv=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (LAPACK info {info})")
    sigma_min = float(singular[-1])
    if sigma_min >= sigma_0:  # undamped: J⁻¹x, by one LU solve instead of the full decomposition
        return _solve(J, twist), sigma_min, 0.0
    U, S, Vt = np.linalg.svd(J)
    lam2 = lambda_max**2 * (1.0 - (sigma_min / sigma_0) ** 2)
    qd = Vt.T @ ((S / (S * S + lam2)) * (U.T @ twist))
    return qd, sigma_min, float(np.sqrt(lam2))


def _solve(J: np.ndarray, twist: np.ndarray) -> np.ndarray:
    _, _, x, info = dgesv(J, twist)
    if info != 0:
        raise np.linalg.LinAlgError("singular matrix")
    return x


def undamped_solution(J: np.ndarray, twist: np.ndarray, sigma_0: float) -> np.ndarray | None:
    """``J⁻¹ x`` when the smallest singular value of J is at least σ_0 — where
    :func:`damped_least_squares` is undamped — else None.

    Decided without the SVD: JᵀJ − σ_0² I has a Cholesky factorisation exactly when every σ² of J
    exceeds σ_0² (the two tests differ only in rounding at σ_min = σ_0), and the factorisation
    plus one LU solve cost a third of the SVD.
    """
    shifted = dsyrk(1.0, J, beta=-1.0, c=_shift(sigma_0), trans=1)  # upper triangle of JᵀJ − σ_0² I
    if dpotrf(shifted, overwrite_a=1)[1] != 0:
        return None
    return _solve(J, twist)


_SHIFTS: dict[float, np.ndarray] = {}


def _shift(sigma_0: float) -> np.ndarray:
    shift = _SHIFTS.get(sigma_0)
    if shift is None:
        shift = _SHIFTS[sigma_0] = np.asfortranarray(sigma_0 * sigma_0 * np.eye(6))
    return shift


def task_twist(kin: ArmKinematics, target: Target, gains: FreeSpaceGains
               ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(v_a, ω, position error, angle error) for the TCP at the kinematics' current state.

    Same maths as :func:`attraction` and :func:`orientation_rate`, with the rotation error's
    logarithm computed once and shared (this runs every cycle).
    """
    return tcp_twist(kin, target, gains)[:4]


def tcp_twist(kin: ArmKinematics, target: Target, gains: FreeSpaceGains
              ) -> tuple[np.ndarray, np.ndarray, float, float, np.ndarray]:
    """:func:`task_twist` and the TCP position p_e. Float arithmetic on the 3-vectors: a numpy
    call on one costs about as much as the whole scalar expression."""
    pose = kin.data.oMf[kin.tcp_frame]
    p_e = pose.translation
    v_max = gains.v_tcp_max if target.max_speed is None else min(gains.v_tcp_max, target.max_speed)
    px, py, pz = p_e.tolist()
    gx, gy, gz = target.p_g.tolist()
    ex, ey, ez = px - gx, py - gy, pz - gz
    position_error = math.sqrt(ex * ex + ey * ey + ez * ez)
    if position_error < 1e-12:  # attraction (eq. 5b), clipped to v_max
        vx = vy = vz = 0.0
    else:
        scale = -gains.K_a * (1.0 - math.exp(-position_error / gains.r_g)) / position_error
        vx, vy, vz = ex * scale, ey * scale, ez * scale
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > v_max > 0.0:
            clip = v_max / speed
            vx, vy, vz = vx * clip, vy * clip, vz * clip
    wx, wy, wz = pin.log3(target.R_g @ pose.rotation.T).tolist()
    angle_error = math.sqrt(wx * wx + wy * wy + wz * wz)
    k = gains.K_omega
    wx, wy, wz = k * wx, k * wy, k * wz
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    if rate > gains.omega_max > 0.0:
        clip = gains.omega_max / rate
        wx, wy, wz = wx * clip, wy * clip, wz * clip
    return np.array([vx, vy, vz]), np.array([wx, wy, wz]), position_error, angle_error, p_e


def dls_joint_velocities(J: np.ndarray, twist: np.ndarray, qd_prev: np.ndarray, lower: np.ndarray,
                         upper: np.ndarray, limits: JointLimits, gains: FreeSpaceGains
                         ) -> tuple[np.ndarray, float, float]:
    """Free-space joint velocities: DLS, then the velocity limits (direction-preserving), then the
    cycle's box along the segment from the previous command. Returns (q̇, σ_min, λ)."""
    qd_wanted, sigma_min, damping = damped_least_squares(J, twist, gains.sigma_0, gains.lambda_max)
    return bounded(qd_wanted, qd_prev, lower, upper, limits), sigma_min, damping


def bounded(qd_wanted: np.ndarray, qd_prev: np.ndarray, lower: np.ndarray, upper: np.ndarray,
            limits: JointLimits) -> np.ndarray:
    """The velocity limits (scaling the whole vector, so the TCP keeps its direction), then the
    cycle's box along the segment from the previous command."""
    ratio = max(abs(q) / v for q, v in zip(qd_wanted.tolist(), limits.as_lists()[0], strict=True))
    if ratio > 1.0:
        qd_wanted = qd_wanted / ratio
    return scale_into_box(qd_wanted, qd_prev, lower, upper)


def free_space_step(
    kin: ArmKinematics,
    target: Target,
    qd_prev: np.ndarray,
    dt: float,
    limits: JointLimits,
    gains: FreeSpaceGains,
    cycle: Cycle | None = None,
) -> StepResult:
    """One free-space step at the configuration last passed to ``kin.update`` (``cycle``:
    see :mod:`planner.limits`)."""
    v_a, omega, position_error, angle_error = task_twist(kin, target, gains)
    twist = np.concatenate([v_a, omega])
    lower, upper = velocity_bounds(kin.q, qd_prev, dt, limits, cycle=cycle)
    qd, sigma_min, damping = dls_joint_velocities(kin.tcp_jacobian(), twist, qd_prev, lower, upper, limits, gains)
    reached = position_error <= gains.reached_position and angle_error <= gains.reached_angle
    return StepResult(
        qd=qd,
        v_a=v_a,
        v_e=v_a,
        omega=omega,
        position_error=position_error,
        angle_error=angle_error,
        sigma_min=sigma_min,
        damping=damping,
        reached=reached,
    )


class ProgressMonitor:
    """Declares a motion ``stalled`` when neither error has improved by a margin for ``stall_time``.

    Pure bookkeeping over (time, errors): the caller passes its clock, so tests need no sleeping.
    """

    def __init__(self, stall_time: float, min_progress: float = 1e-3,
                 min_angle_progress: float = np.deg2rad(0.5)) -> None:
        self.stall_time = stall_time
        self.min_progress = min_progress
        self.min_angle_progress = min_angle_progress
        self.reset(0.0)

    def reset(self, now: float) -> None:
        self._mark_time = now
        self._mark_position = np.inf
        self._mark_angle = np.inf

    def update(self, now: float, position_error: float, angle_error: float) -> bool:
        """Record one sample; True once no progress has been made for ``stall_time`` seconds."""
        improved = (position_error <= self._mark_position - self.min_progress
                    or angle_error <= self._mark_angle - self.min_angle_progress)
        if improved:
            self._mark_time = now
            self._mark_position = position_error
            self._mark_angle = angle_error
            return False
        return now - self._mark_time >= self.stall_time
