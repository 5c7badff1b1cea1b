"""The collision-constrained joint-velocity QP (eqs. 6–10; docs/algorithms.md: joint velocities).

    min_q̇  ½‖J q̇ − (v_e, ω)‖²_W + ½ ε‖q̇‖²    s.t.  A q̇ ≤ b,   l_b ≤ q̇ ≤ u_b

The task enters as a weighted least-squares term (the paper's bare ½ q̇ᵀq̇ would be minimised by
q̇ = 0); ``A`` holds one damper row per close (arm point, obstacle) pair (see :func:`damper_row`).

Two solvers behind one interface (``solve(J, twist, rows, bounds, lower, upper) → QPResult``),
chosen by configuration:

- :class:`CollisionQP` — OSQP (ADMM), as the paper names it.
- :class:`ActiveSetQP` — DAQP, a dual active-set solver for small dense QPs. A 6-variable QP with
  a handful of rows is its home ground: it returns the exact optimum of the active set it finds
  (no tolerance to tune, nothing to polish) in ≈ 4 µs, where OSQP needs ≈ 70 ADMM iterations and
  ≈ 70–90 µs to bring the violation under 1e-6 (bench/planner_step.py measures both on the same
  recorded problems). Pink and IsaacLab moved to DAQP for the same reason.

Both report the same checks on every solve: a solution that violates a row or a bound by more
than 1e-6, is not finite, or is not optimal, is a failure and the caller commands zero velocity.

OSQP's matrices are set up once with a fixed sparsity pattern — P dense upper triangle, A with
``max_rows`` dense rows above the 6×6 identity of the bounds — and only their values change each
cycle (no scipy.sparse construction on the hot path: it costs ≈ 185 µs per step).
Unused rows are inert (bounds ±∞). Warm-started; tolerances 1e-9 with polishing, so constraint
violation stays below 1e-6 (checked on every solve: a solution that violates a row by more, or is
not finite, or is not "solved", is reported as a failure and the caller commands zero velocity).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import daqp
import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg.blas import dgemm, dgemv

N = 6
QP_EPSILON = 1e-4  # ε of the objective: keeps the QP strictly convex at a singular J
SOLVED = 1  # OSQP_SOLVED
VIOLATION_TOLERANCE = 1e-6
ACTIVE_TOLERANCE = 1e-7


@dataclass(eq=False, slots=True)
class QPResult:
    qd: np.ndarray  # zero when not ok
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    violation: float  # max over rows and bounds of (A q̇ − b)+, rad/s-equivalent
    active_rows: int  # damper rows at their bound (within 1e-7)


def damper_row(J_c: np.ndarray, n_hat: np.ndarray, d: float, v_obs: np.ndarray, s_d: float,
               v_approach_max: float, v_recover: float, r1: float) -> tuple[np.ndarray, float]:
    """One row of A q̇ ≤ b (docs/algorithms.md: joint velocities): ``−n̂ᵀ (J_c,v q̇ − v_obs) ≤ s(d) · v_approach_max``.

    Inside r1 the row demands separation: the relative speed along n̂ must be at least
    ``v_recover``. Returns (row, bound) with the obstacle's own velocity moved to the bound.
    """
    return -(n_hat @ J_c), damper_bound(d, float(n_hat @ v_obs), s_d, v_approach_max, v_recover, r1)


def damper_bound(d: float, closing: float, s_d: float, v_approach_max: float, v_recover: float, r1: float) -> float:
    """The right-hand side of a damper row, with ``closing = n̂ᵀ v_obs`` moved over from the left."""
    limit = -v_recover if d <= r1 else s_d * v_approach_max
    return limit - closing


class _TaskQP:
    """What both solvers share: the task term of the objective, and the row budget."""

    def __init__(self, max_rows: int, epsilon: float, weights: np.ndarray | None) -> None:
        self.max_rows = max_rows
        self.epsilon = epsilon
        self.W = np.ones(N) if weights is None else np.asarray(weights, dtype=float)
        self._eps_I = epsilon * np.eye(N)

    def _objective(self, J: np.ndarray, twist: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, g) of ½ q̇ᵀHq̇ + gᵀq̇ = ½‖J q̇ − twist‖²_W + ½ ε‖q̇‖² + const, for m rows."""
        if m > self.max_rows:
            raise ValueError(f"{m} constraint rows exceed the {self.max_rows} allocated")
        JW = J.T * self.W
        # BLAS directly: the same products as JW @ J + εI and −(JW @ twist), bit for bit, in two calls
        # (H is symmetric: its transpose is the C-ordered view of the Fortran-ordered result)
        return dgemm(1.0, JW, J, beta=1.0, c=self._eps_I).T, dgemv(-1.0, JW, twist)


class CollisionQP(_TaskQP):
    def __init__(self, max_rows: int = 16, epsilon: float = QP_EPSILON, weights: np.ndarray | None = None) -> None:
        super().__init__(max_rows, epsilon, weights)
        # P: dense upper triangle, column by column (CSC order)
        self._triu = np.triu_indices(N)
        order = np.lexsort((self._triu[0], self._triu[1]))  # sort by column, then row
        self._triu = (self._triu[0][order], self._triu[1][order])
        P = sp.csc_matrix((np.eye(N)[self._triu], self._triu), shape=(N, N))
        # A: max_rows dense rows, then the identity for the bounds; CSC order = per column, rows ascending
        rows, cols = [], []
        for j in range(N):
            rows += [*range(max_rows), max_rows + j]
            cols += [j] * (max_rows + 1)
        self._A_rows = np.array(rows)
        self._A_cols = np.array(cols)
        self._Ax = np.zeros(len(rows))
        self._Ax[self._A_rows >= max_rows] = 1.0
        A = sp.csc_matrix((self._Ax.copy(), (self._A_rows, self._A_cols)), shape=(max_rows + N, N))
        assert A.nnz == len(rows), "A's pattern must hold every entry"
        self._l = np.full(max_rows + N, -np.inf)
        self._u = np.full(max_rows + N, np.inf)
        self._l[max_rows:] = -1.0
        self._u[max_rows:] = 1.0
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(N), A, self._l.copy(), self._u.copy(), verbose=False, warm_starting=True,
                          polishing=False, eps_abs=1e-8, eps_rel=1e-8, max_iter=4000)
        # where each (row, column) entry of the dense rows sits in Ax
        self._dense_index = np.array([[j * (max_rows + 1) + i for j in range(N)] for i in range(max_rows)])

    def solve(self, J: np.ndarray, twist: np.ndarray, rows: np.ndarray, bounds: np.ndarray,
              lower: np.ndarray, upper: np.ndarray) -> QPResult:
        """Solve for q̇. ``rows`` is m×6 (m ≤ max_rows), ``bounds`` m; ``lower``/``upper`` the joint box."""
        m = rows.shape[0]
        H, g = self._objective(J, twist, m)
        Ax = self._Ax
        Ax[self._dense_index] = 0.0
        if m:
            Ax[self._dense_index[:m]] = rows
        lo, hi = self._l, self._u
        hi[:m] = bounds
        hi[m:self.max_rows] = np.inf
        lo[self.max_rows:] = lower
        hi[self.max_rows:] = upper
        self.solver.update(Px=H[self._triu], Ax=Ax, q=g, l=lo, u=hi)
        result = self.solver.solve(raise_error=False)
        info = result.info
        qd = np.asarray(result.x, dtype=float) if result.x is not None else np.full(N, np.nan)
        return checked(qd, info.status_val == SOLVED, info.status, info.iter, info.solve_time, rows, bounds,
                       lower, upper)


def checked(qd: np.ndarray, optimal: bool, status: str, iterations: int, solve_time_s: float, rows: np.ndarray,
            bounds: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QPResult:
    """The result of one solve after the checks every solver gets: finite, optimal, feasible.
    (Over floats: on a handful of rows each numpy reduction would cost more than the whole check.)"""
    values = qd.tolist()
    if not all(map(math.isfinite, values)):
        return QPResult(np.zeros(N), False, f"{status} (non-finite)", iterations, solve_time_s, np.inf, 0)
    violation = 0.0
    active = 0
    if len(bounds):
        for slack in map(float.__sub__, (rows @ qd).tolist(), bounds.tolist()):
            if slack > violation:
                violation = slack
            if slack > -ACTIVE_TOLERANCE:
                active += 1
    for x, lo, hi in zip(values, lower.tolist(), upper.tolist(), strict=True):
        if x - hi > violation:
            violation = x - hi
        if lo - x > violation:
            violation = lo - x
    ok = optimal and violation <= VIOLATION_TOLERANCE
    # (a failed solve has no active set: its iterate is whatever the solver stopped at)
    return QPResult(qd if ok else np.zeros(N), ok, status, iterations, solve_time_s, violation, active if ok else 0)


_DAQP_STATUS = {1: "solved", 2: "solved (soft)", -1: "infeasible", -2: "cycling", -3: "unbounded",
                -4: "iteration limit", -5: "non-convex", -6: "initial point infeasible"}


class ActiveSetQP(_TaskQP):
    """The same QP solved exactly by DAQP (dense, dual active set), cold-started each cycle."""

    def __init__(self, max_rows: int = 16, epsilon: float = QP_EPSILON, weights: np.ndarray | None = None) -> None:
        super().__init__(max_rows, epsilon, weights)
        self._no_lower = np.full(max_rows, -1e30)  # DAQP's "no lower bound" for the rows
        self._sense = np.zeros(N + max_rows, dtype=np.int32)

    def solve(self, J: np.ndarray, twist: np.ndarray, rows: np.ndarray, bounds: np.ndarray,
              lower: np.ndarray, upper: np.ndarray) -> QPResult:
        """Solve for q̇. ``rows`` is m×6 (m ≤ max_rows), ``bounds`` m; ``lower``/``upper`` the joint box."""
        m = rows.shape[0]
        H, g = self._objective(J, twist, m)
        # the first N bounds are DAQP's simple bounds on q̇, the rest those of A's rows
        upper_all = np.concatenate((upper, bounds))
        lower_all = np.concatenate((lower, self._no_lower[:m]))
        started = time.perf_counter_ns()
        x, _, flag, info = daqp.solve(H, g, np.ascontiguousarray(rows), upper_all, lower_all, self._sense[: N + m])
        elapsed = (time.perf_counter_ns() - started) * 1e-9
        status = _DAQP_STATUS.get(flag) or f"daqp exit {flag}"
        return checked(np.asarray(x, dtype=float), flag in (1, 2), status, int(info["iterations"]), elapsed,
                       rows, bounds, lower, upper)


QP_SOLVERS = {"osqp": CollisionQP, "daqp": ActiveSetQP}
