"""The free-space step: DLS against the exact inverse, closed-loop convergence from random starts
with every bound checked at every step, and stall detection."""

from __future__ import annotations

import numpy as np
import pytest

from planner.ik import inverse_kinematics
from planner.kinematics import ArmKinematics
from planner.limits import JointLimits
from planner.se3 import rotation_angle
from planner.step import (
    FreeSpaceGains,
    ProgressMonitor,
    Target,
    damped_least_squares,
    free_space_step,
    undamped_solution,
)

LIMITS = JointLimits(np.array([1.05] * 3 + [1.57] * 3), np.full(6, 3.0), np.full(6, -2 * np.pi),
                     np.full(6, 2 * np.pi))


def test_dls_is_the_exact_inverse_away_from_singularities() -> None:
    kin = ArmKinematics("ur5")
    kin.update(np.array([0.3, -1.2, 1.4, -1.0, -1.5, 0.2]))
    J = kin.tcp_jacobian()
    x = np.array([0.1, -0.05, 0.02, 0.1, 0.0, -0.2])
    qd, sigma_min, damping = damped_least_squares(J, x, 0.04, 0.04)
    assert sigma_min > 0.04 and damping == 0.0
    np.testing.assert_allclose(qd, np.linalg.solve(J, x), atol=1e-10)


def test_the_undamped_solution_is_there_exactly_where_the_dls_is_undamped() -> None:
    """The Cholesky test of JᵀJ − σ₀²I against the SVD's σ_min, on Jacobians whose σ_min straddles σ₀."""
    rng = np.random.default_rng(12)
    kin = ArmKinematics("ur10")
    seen = {True: 0, False: 0}
    for _ in range(400):
        kin.update(rng.uniform(-np.pi, np.pi, 6))
        U, S, Vt = np.linalg.svd(kin.tcp_jacobian())
        S[-1] = rng.uniform(0.0, 0.08)
        J = U @ np.diag(S) @ Vt
        x = rng.normal(size=6) * 0.1
        qd, sigma_min, damping = damped_least_squares(J, x, 0.04, 0.04)
        if abs(sigma_min - 0.04) < 1e-9:
            continue
        fast = undamped_solution(J, x, 0.04)
        assert (fast is not None) == (sigma_min >= 0.04)
        if fast is not None:
            assert damping == 0.0
            np.testing.assert_allclose(fast, qd, atol=1e-12)
            np.testing.assert_allclose(fast, np.linalg.solve(J, x), atol=1e-10)
        seen[fast is not None] += 1
    assert min(seen.values()) > 100


def test_dls_stays_bounded_at_a_singularity() -> None:
    kin = ArmKinematics("ur5")
    kin.update(np.array([0.0, -1.2, 0.0, -1.0, -1.5, 0.2]))  # elbow straight: singular
    qd, sigma_min, damping = damped_least_squares(kin.tcp_jacobian(), np.array([0.1, 0, 0, 0, 0, 0]), 0.04, 0.04)
    assert sigma_min < 1e-6 and damping > 0.039
    assert np.all(np.isfinite(qd)) and np.linalg.norm(qd) < 10.0


def _closed_loop(kin: ArmKinematics, q0: np.ndarray, target: Target, dt: float, gains: FreeSpaceGains,
                 seconds: float) -> tuple[bool, int]:
    """Integrate the step with an ideal velocity-tracking arm; assert the box at every step."""
    q, qd = q0.copy(), np.zeros(6)
    for k in range(int(seconds / dt)):
        kin.update(q)
        result = free_space_step(kin, target, qd, dt, LIMITS, gains)
        assert np.all(np.abs(result.qd) <= LIMITS.velocity + 1e-12), "joint velocity limit broken"
        assert np.all(np.abs(result.qd - qd) <= LIMITS.acceleration * dt + 1e-12), "acceleration limit broken"
        assert np.linalg.norm(result.v_a) <= gains.v_tcp_max + 1e-12, "TCP speed limit broken"
        if result.reached:
            return True, k
        qd = result.qd
        q = q + qd * dt
    return False, int(seconds / dt)


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_free_space_step_converges_from_random_starts(model: str) -> None:
    rng = np.random.default_rng(42 if model == "ur5" else 43)
    kin = ArmKinematics(model)
    gains = FreeSpaceGains()
    reached = 0
    trials = 0
    while trials < 12:
        # a random start and a random goal 5–30 cm away in the same IK branch, so the straight
        # Cartesian path exists; the TCP error then has to fall below 1 mm / 0.5°
        q0 = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-2.0, -1.0), rng.uniform(0.6, 2.0),
                       rng.uniform(-2.5, -0.5), rng.uniform(-2.5, -0.8), rng.uniform(-np.pi, np.pi)])
        T0 = kin.forward(q0)
        offset = rng.normal(size=3)
        offset *= rng.uniform(0.05, 0.3) / np.linalg.norm(offset)
        q_goal = inverse_kinematics(kin, T0[:3, 3] + offset, T0[:3, :3], q0)
        if q_goal is None:
            continue
        trials += 1
        Tg = kin.forward(q_goal)
        ok, _ = _closed_loop(kin, q0, Target(Tg[:3, 3], Tg[:3, :3]), 0.002, gains, seconds=8.0)
        if ok:
            kin.update(kin.q)
            assert np.linalg.norm(kin.tcp_position() - Tg[:3, 3]) <= 1e-3 + 1e-4
            assert rotation_angle(kin.tcp_rotation() @ Tg[:3, :3].T) <= np.deg2rad(0.5) + 1e-4
        reached += ok
    assert reached >= trials - 1


def test_per_target_speed_limit_applies() -> None:
    kin = ArmKinematics("ur10")
    q0 = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    kin.update(q0)
    T = kin.forward(q0)
    target = Target(T[:3, 3] + np.array([0.3, 0, 0]), T[:3, :3], max_speed=0.05)
    result = free_space_step(kin, target, np.zeros(6), 0.002, LIMITS, FreeSpaceGains())
    np.testing.assert_allclose(np.linalg.norm(result.v_a), 0.05)


def test_progress_monitor_reports_stall_only_without_progress() -> None:
    monitor = ProgressMonitor(stall_time=2.0, min_progress=1e-3)
    monitor.reset(0.0)
    t, error = 0.0, 0.5
    while t < 10.0:  # steady progress: never stalled
        assert not monitor.update(t, error, 0.0)
        t += 0.01
        error -= 0.0004
    stalled_at = None
    while t < 20.0:  # stuck
        if monitor.update(t, error, 0.0):
            stalled_at = t
            break
        t += 0.01
    assert stalled_at is not None and 11.9 <= stalled_at <= 12.1
