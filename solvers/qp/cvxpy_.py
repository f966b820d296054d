"""The linearized QP through cvxpy, built once with Parameters (DPP).

The problem is the sparse multiple-shooting QP of ``solvers/qp/forms.py``: states and
controls as variables, the linearized dynamics ``x_{k+1} = A_k x_k + B_k u_k + c_k``, the
obstacle half-planes (at the nodes and, with ``obstacle_substeps``, inside each interval) with
their data as cvxpy Parameters, and the problem's weight matrices as constant factors. It is
DPP, so cvxpy compiles it once; a step only assigns parameter values and calls ``solve`` again.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.qp.forms import Layout, QpSolution, StageData, checked, failed


def factor(W: np.ndarray) -> np.ndarray:
    """F with F F' = W for a symmetric PSD W (through its eigendecomposition: W may be singular)."""
    vals, vecs = np.linalg.eigh(W)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


class CvxpyRoute:
    """A cvxpy Problem with Parameters, solved by ``solver`` (any cvxpy QP solver)."""

    form = "sparse"

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset(), *, solver: str) -> None:
        import cvxpy  # imported here, outside the timed setup

        self._cp = cvxpy
        self.solver = solver.upper()
        self.settings = dict(settings)
        self.warm_start = "shifted"
        # cvxpy's own status constants -> the step-status vocabulary; anything else is FAILED.
        self.status_map = {
            cvxpy.OPTIMAL: StepStatus.SOLVED,
            cvxpy.OPTIMAL_INACCURATE: StepStatus.ACCEPTABLE,
            cvxpy.USER_LIMIT: StepStatus.MAX_ITER,
            cvxpy.INFEASIBLE: StepStatus.INFEASIBLE,
            cvxpy.INFEASIBLE_INACCURATE: StepStatus.INFEASIBLE,
        }

    def setup(self, layout: Layout) -> None:
        """Build and compile (DPP) the parametric problem."""
        cp = self._cp

        N, nx, nu, M = layout.N, layout.nx, layout.nu, layout.n_obs
        self.layout = layout
        X, U = cp.Variable((N + 1, nx)), cp.Variable((N, nu))
        self._x0, self._goal = cp.Parameter(nx), cp.Parameter((N + 1, nx))  # the reference of nodes 0..N
        self._A = [cp.Parameter((nx, nx)) for _ in range(N)]
        self._B = [cp.Parameter((nx, nu)) for _ in range(N)]
        self._c = cp.Parameter((N, nx))
        cons = [X[0] == self._x0]
        self._dyn = [X[k + 1] == self._A[k] @ X[k] + self._B[k] @ U[k] + self._c[k] for k in range(N)]
        cons += self._dyn
        # x' W x = ||x' F||^2 with W = F F' (a PSD factor), so full matrices stay DPP sums of squares
        cost = cp.sum_squares((X[:-1] - self._goal[:-1]) @ factor(layout.q))
        cost += cp.sum_squares((U - np.tile(layout.u_ref, (N, 1))) @ factor(layout.r))
        if np.any(layout.p):
            cost += cp.sum_squares(factor(layout.p).T @ (X[N] - self._goal[N]))
        cons += [U >= np.tile(layout.u_lo, (N, 1)), U <= np.tile(layout.u_hi, (N, 1))]
        node_bounds = ((slice(1, N), layout.x_lo, layout.x_hi), (slice(N, N + 1), layout.xN_lo, layout.xN_hi))
        for rows, lo, hi in node_bounds:
            for i in range(nx if rows.stop > rows.start else 0):
                if np.isfinite(lo[i]):
                    cons.append(X[rows, i] >= lo[i])
                if np.isfinite(hi[i]):
                    cons.append(X[rows, i] <= hi[i])
        self._obs: list[Any] = []
        if M:
            self._n = [cp.Parameter((M, 2)) for _ in range(N)]
            self._d = cp.Parameter((N, M))
            pos = list(layout.pos)
            self._obs = [self._n[k] @ X[k + 1, pos] >= self._d[k] for k in range(N)]
        if layout.n_sub:  # interval k's substep rows a . [x_k; u_k] >= b
            self._sa = [cp.Parameter((layout.n_sub, nx + nu)) for _ in range(N)]
            self._sb = cp.Parameter((N, layout.n_sub))
            self._obs += [self._sa[k] @ cp.hstack([X[k], U[k]]) >= self._sb[k] for k in range(N)]
        cons += self._obs
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dpp()
        self._X, self._U = X, U

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Assign the parameters of this linearization and solve."""
        self._x0.value, self._goal.value = stage.x0, stage.goal
        for k in range(self.layout.N):
            self._A[k].value, self._B[k].value = stage.A[k], stage.B[k]
        self._c.value = stage.c
        if self._obs:
            for k in range(self.layout.N):
                self._n[k].value = stage.obs_n[k]
            self._d.value = stage.obs_d
        if self.layout.n_sub:
            for k in range(self.layout.N):
                self._sa[k].value = stage.sub_a[k]
            self._sb.value = stage.sub_b
        self._X.value, self._U.value = guess
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=self.solver, warm_start=self.warm_start != "cold", **self.settings)
        except Exception as exc:  # cvxpy raises SolverError for a solver failure: a status, not a crash
            return failed(f"error: {exc}", guess, -1, time.perf_counter() - t0)
        wall = time.perf_counter() - t0
        stats = self.problem.solver_stats
        status = self.status_map.get(str(self.problem.status), StepStatus.FAILED)
        if self._U.value is None or self._X.value is None:
            status = StepStatus.FAILED
        else:
            status = checked(status, np.asarray(self._U.value))
        if not status.success:
            return failed(str(self.problem.status), guess, -1, wall, status)
        duals = [c.dual_value for c in self._dyn + self._obs]
        mult = max((float(np.max(np.abs(d))) for d in duals if d is not None), default=0.0)
        iters = int(stats.num_iters) if stats.num_iters is not None else -1
        own = float(stats.solve_time) if stats.solve_time is not None else float("nan")
        return QpSolution(status, str(self.problem.status), np.array(self._X.value), np.array(self._U.value),
                          mult, iters, wall, own)

