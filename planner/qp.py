"""The collision-constrained joint-velocity QP of SPEC §7 (eqs. 6–10), solved with OSQP.

    min_q̇  ½‖J q̇ − (v_e, ω)‖²_W + ½ ε‖q̇‖²    s.t.  A q̇ ≤ b,   l_b ≤ q̇ ≤ u_b

The task enters as a weighted least-squares term (the paper's bare ½ q̇ᵀq̇ would be minimised by
q̇ = 0); ``A`` holds one damper row per close (arm point, obstacle) pair (see :func:`damper_row`).

OSQP's matrices are set up once with a fixed sparsity pattern — P dense upper triangle, A with
``max_rows`` dense rows above the 6×6 identity of the bounds — and only their values change each
cycle (no scipy.sparse construction on the hot path: ~185 µs per step in the reference notes).
Unused rows are inert (bounds ±∞). Warm-started; tolerances 1e-9 with polishing, so constraint
violation stays below 1e-6 (checked on every solve: a solution that violates a row by more, or is
not finite, or is not "solved", is reported as a failure and the caller commands zero velocity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

N = 6
SOLVED = 1  # OSQP_SOLVED
VIOLATION_TOLERANCE = 1e-6


@dataclass(frozen=True)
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
    """One row of A q̇ ≤ b (SPEC §7): ``−n̂ᵀ (J_c,v q̇ − v_obs) ≤ s(d) · v_approach_max``.

    Inside r1 the row demands separation: the relative speed along n̂ must be at least
    ``v_recover``. Returns (row, bound) with the obstacle's own velocity moved to the bound.
    """
    row = -(n_hat @ J_c)
    limit = -v_recover if d <= r1 else s_d * v_approach_max
    return row, float(limit - n_hat @ v_obs)


class CollisionQP:
    def __init__(self, max_rows: int = 16, epsilon: float = 1e-4, weights: np.ndarray | None = None) -> None:
        self.max_rows = max_rows
        self.epsilon = epsilon
        self.W = np.ones(N) if weights is None else np.asarray(weights, dtype=float)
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
        if m > self.max_rows:
            raise ValueError(f"{m} constraint rows exceed the {self.max_rows} allocated")
        JW = J.T * self.W
        H = JW @ J + self.epsilon * np.eye(N)
        g = -(JW @ twist)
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
        if not np.all(np.isfinite(qd)):
            return QPResult(np.zeros(N), False, f"{info.status} (non-finite)", info.iter, info.solve_time, np.inf, 0)
        slack_rows = rows @ qd - bounds if m else np.zeros(0)
        violation = float(max(np.max(slack_rows, initial=0.0), np.max(qd - upper), np.max(lower - qd), 0.0))
        ok = info.status_val == SOLVED and violation <= VIOLATION_TOLERANCE
        active = int(np.sum(slack_rows > -1e-7)) if m else 0
        return QPResult(qd if ok else np.zeros(N), ok, info.status, info.iter, info.solve_time, violation, active)
