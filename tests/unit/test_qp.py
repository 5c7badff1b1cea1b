"""The collision QP: KKT conditions, agreement with a second solver, the damper row's behaviour."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from planner.kinematics import ArmKinematics
from planner.qp import QP_SOLVERS, damper_row

RNG = np.random.default_rng(17)
V_MAX = np.array([1.05] * 3 + [1.57] * 3)


def random_problem(m: int, rng: np.random.Generator = RNG):
    kin = ArmKinematics("ur5")
    kin.update(rng.uniform(-np.pi, np.pi, 6))
    J = kin.tcp_jacobian()
    twist = rng.normal(size=6) * 0.2
    rows = rng.normal(size=(m, 6))
    bounds = rng.uniform(-0.05, 0.2, m)
    return J, twist, rows, bounds, -V_MAX, V_MAX


def scipy_reference(J, twist, rows, bounds, lower, upper, epsilon=1e-4):
    H = J.T @ J + epsilon * np.eye(6)
    g = -J.T @ twist
    constraints = [{"type": "ineq", "fun": lambda x, r=r, b=b: b - r @ x, "jac": lambda x, r=r: -r}
                   for r, b in zip(rows, bounds, strict=True)]
    res = minimize(lambda x: 0.5 * x @ H @ x + g @ x, np.zeros(6), jac=lambda x: H @ x + g, method="SLSQP",
                   bounds=list(zip(lower, upper, strict=True)), constraints=constraints,
                   options={"ftol": 1e-15, "maxiter": 1000})
    return res


SOLVERS = pytest.mark.parametrize("solver", sorted(QP_SOLVERS))


@SOLVERS
def test_solution_matches_a_second_solver_and_satisfies_kkt(solver: str) -> None:
    qp = QP_SOLVERS[solver](max_rows=8)
    rng = np.random.default_rng(17)  # the same problems for every solver
    compared = 0
    for _ in range(40):
        m = int(rng.integers(0, 8))
        J, twist, rows, bounds, lower, upper = random_problem(m, rng)
        ref = scipy_reference(J, twist, rows, bounds, lower, upper)
        if not ref.success:
            continue
        result = qp.solve(J, twist, rows, bounds, lower, upper)
        assert result.ok, result.status
        # plain Python types: the result goes into JSON telemetry as is
        assert type(result.ok) is bool and type(result.violation) is float and type(result.active_rows) is int
        assert result.violation <= 1e-6
        np.testing.assert_allclose(result.qd, ref.x, atol=1e-6)
        # KKT: H q + g + Aᵀλ + μ_u − μ_l = 0 with λ, μ ≥ 0 on active constraints only
        H = J.T @ J + 1e-4 * np.eye(6)
        grad = H @ result.qd - J.T @ twist
        active_rows = rows[rows @ result.qd - bounds > -1e-7] if m else np.zeros((0, 6))
        at_upper = np.isclose(result.qd, upper, atol=1e-8)
        at_lower = np.isclose(result.qd, lower, atol=1e-8)
        G = np.vstack([active_rows, np.eye(6)[at_upper], -np.eye(6)[at_lower]])
        if G.shape[0]:
            multipliers, *_ = np.linalg.lstsq(G.T, -grad, rcond=None)
            assert np.all(multipliers >= -1e-6)
            np.testing.assert_allclose(G.T @ multipliers, -grad, atol=1e-6)
        else:
            np.testing.assert_allclose(grad, 0.0, atol=1e-6)
        compared += 1
    assert compared >= 30


@SOLVERS
def test_damper_row_stops_approach_at_r1_and_leaves_motion_away_free(solver: str) -> None:
    # a point whose velocity is q̇ itself (J_c = [I 0]), obstacle along −x: n̂ = +x points to the arm
    J_c = np.hstack([np.eye(3), np.zeros((3, 3))])
    n_hat = np.array([1.0, 0.0, 0.0])
    qp = QP_SOLVERS[solver](max_rows=2)
    J = np.eye(6)
    towards = np.array([-0.5, 0.0, 0.0, 0.0, 0.0, 0.0])  # the task pulls the point into the obstacle
    away = -towards
    for d, expected_speed in [(0.03, 0.0), (0.04, 0.5 * 0.1), (0.06, 0.1)]:
        s = 0.0 if d <= 0.03 else (1.0 if d >= 0.05 else float(np.sin(0.5 * np.pi * (d - 0.03) / 0.02) ** 2))
        row, bound = damper_row(J_c, n_hat, d, np.zeros(3), s, 0.1, 0.0, 0.03 - 1e-9)
        result = qp.solve(J, towards, row[None], np.array([bound]), -V_MAX, V_MAX)
        assert result.ok
        assert -result.qd[0] == pytest.approx(expected_speed, abs=1e-6)  # approach capped by s(d)·v_max
        free = qp.solve(J, away, row[None], np.array([bound]), -V_MAX, V_MAX)
        assert free.qd[0] == pytest.approx(0.5 / (1 + 1e-4), abs=1e-6)  # moving away is never limited (ε shrinks it)


@SOLVERS
def test_inside_r1_the_row_demands_separation_and_follows_a_moving_obstacle(solver: str) -> None:
    J_c = np.hstack([np.eye(3), np.zeros((3, 3))])
    n_hat = np.array([1.0, 0.0, 0.0])
    qp = QP_SOLVERS[solver](max_rows=1)
    row, bound = damper_row(J_c, n_hat, 0.02, np.zeros(3), 0.0, 0.1, 0.02, 0.03)
    result = qp.solve(np.eye(6), np.zeros(6), row[None], np.array([bound]), -V_MAX, V_MAX)
    assert result.qd[0] == pytest.approx(0.02, abs=1e-6)  # pushed out at the recovery speed
    # the obstacle approaches at 0.3 m/s along +x: the point must retreat at least as fast (s = 0)
    row, bound = damper_row(J_c, n_hat, 0.03, np.array([0.3, 0.0, 0.0]), 0.0, 0.1, 0.0, 0.03)
    result = qp.solve(np.eye(6), np.zeros(6), row[None], np.array([bound]), -V_MAX, V_MAX)
    assert result.qd[0] == pytest.approx(0.3, abs=1e-6)


@SOLVERS
def test_an_infeasible_problem_is_a_failure_with_zero_velocity(solver: str) -> None:
    qp = QP_SOLVERS[solver](max_rows=2)
    rows = np.array([[1.0, 0, 0, 0, 0, 0], [-1.0, 0, 0, 0, 0, 0]])
    result = qp.solve(np.eye(6), np.ones(6) * 0.1, rows, np.array([-0.5, -0.5]), -V_MAX, V_MAX)
    assert not result.ok and np.all(result.qd == 0.0)


@SOLVERS
def test_too_many_rows_are_refused(solver: str) -> None:
    with pytest.raises(ValueError, match="exceed"):
        QP_SOLVERS[solver](max_rows=2).solve(np.eye(6), np.zeros(6), np.zeros((3, 6)), np.zeros(3), -V_MAX, V_MAX)


def test_the_two_solvers_agree() -> None:
    """OSQP (ADMM, eps 1e-8) against DAQP (exact active set) on the same 300 problems. DAQP meets
    SLSQP to ≈ 1e-8; OSQP stops on its residuals and, where ε‖q̇‖² leaves H ill-conditioned, its
    q̇ can sit up to ≈ 1e-4 rad/s off the optimum (never infeasible: its violation stays ≤ 1e-6)."""
    rng = np.random.default_rng(29)
    osqp_qp, daqp_qp = QP_SOLVERS["osqp"](max_rows=8), QP_SOLVERS["daqp"](max_rows=8)
    agreed = 0
    for _ in range(300):
        problem = random_problem(int(rng.integers(0, 9)), rng)
        a, b = osqp_qp.solve(*problem), daqp_qp.solve(*problem)
        assert a.ok == b.ok or not (a.ok and b.ok)
        if a.ok and b.ok:
            np.testing.assert_allclose(a.qd, b.qd, atol=2e-4)
            assert b.violation <= 1e-9 and a.violation <= 1e-6
            agreed += 1
    assert agreed > 200
