"""The QP through qpsolvers, for any solver it finds: sparse form or condensed form.

Solvers that are good at dense problems get the condensed (controls-only) QP; the others get
the sparse multiple-shooting QP with its equality-constrained dynamics.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from solvers.qp import form_of, forms
from solvers.qp.forms import Layout, QpSolution, SparsePattern, StageData

PACKAGES = {"proxqp": "proxsuite", "highs": "highspy", "clarabel": "clarabel", "daqp": "daqp",
            "quadprog": "quadprog", "piqp": "piqp", "osqp": "osqp", "scs": "scs"}
# Options that keep each solver quiet and as accurate as the OSQP route.
OPTIONS: dict[str, dict[str, Any]] = {
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    # HiGHS's QP solver was seen to cycle without end on one fig6 QP: bound it, so that a
    # hang becomes a failed step rather than a stuck run.
    "highs": {"output_flag": False, "time_limit": 1.0, "qp_iteration_limit": 20000},
    "osqp": {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True},
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "scs": {"eps_abs": 1e-7, "eps_rel": 1e-7},
}
# HiGHS (through qpsolvers) reports no solution when a bound is infinite (1e30 is its
# infinity), takes only sparse matrices and has no warm start.
FINITE_BOUNDS = frozenset({"highs"})
SPARSE_ONLY = frozenset({"highs"})
NO_WARM_START = frozenset({"highs"})


def _iterations(solution: Any) -> int:
    """The QP iteration count where the solver reports one, else -1."""
    extras = getattr(solution, "extras", {}) or {}
    info = extras.get("info")
    for source, key in ((info, "iter"), (extras, "iter"), (extras, "iterations")):
        value = getattr(source, key, None) if source is not None and not isinstance(source, dict) else (
            source.get(key) if isinstance(source, dict) else None)
        if value is not None:
            return int(np.ravel(value)[0])
    return -1


class QpsolversRoute:
    """One qpsolvers solver on the linearized QP.

    Each call is a fresh solve, warm-started by ``initvals`` with the shifted previous solution.
    """

    def __init__(self, solver: str, options: dict[str, Any] | None = None) -> None:
        import qpsolvers  # imported here, outside the timed setup

        self._qp = qpsolvers
        self.solver = solver
        self.form = form_of(solver)
        self.options = OPTIONS.get(solver, {}) | (options or {})

    def setup(self, layout: Layout) -> None:
        """Fix the QP's pattern and the parts that do not change within an episode."""
        self.layout = layout
        self.pattern = SparsePattern(layout, with_bounds=False)
        self._P = sp.diags(forms.weights(layout), format="csc")
        self._lb, self._ub = forms.variable_bounds(layout)
        if self.solver in FINITE_BOUNDS:
            self._lb, self._ub = np.maximum(self._lb, -1e30), np.minimum(self._ub, 1e30)

    def problem(self, stage: StageData) -> tuple[Any, Any]:
        """The qpsolvers Problem for this linearization (and the condensed data, if used)."""
        if self.form == "condensed":
            cq = forms.condense(self.layout, stage)
            H, G = (sp.csc_matrix(cq.H), sp.csc_matrix(cq.G)) if self.solver in SPARSE_ONLY else (cq.H, cq.G)
            if not len(cq.h):
                G = None
            return self._qp.Problem(H, cq.f, G, cq.h if len(cq.h) else None, None, None, cq.lb, cq.ub), cq
        A = self.pattern.matrix(stage)
        lo, _ = self.pattern.bounds(stage)
        n_eq, n_obs = self.pattern.n_eq, self.pattern.n_obs_rows
        G = -A[n_eq:n_eq + n_obs] if n_obs else None
        h = -lo[n_eq:n_eq + n_obs] if n_obs else None
        q = forms.linear_cost(self.layout, stage.goal)
        return self._qp.Problem(self._P, q, G, h, A[:n_eq], lo[:n_eq], self._lb, self._ub), None

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Build the problem for this linearization and solve it with qpsolvers."""
        problem, cq = self.problem(stage)
        init: np.ndarray | None = guess[1].ravel() if cq is not None else self.layout.stack(*guess)
        if self.solver in NO_WARM_START:
            init = None
        t0 = time.perf_counter()
        sol = self._qp.solve_problem(problem, solver=self.solver, initvals=init, **self.options)
        t1 = time.perf_counter()
        ok = bool(sol.found) and sol.x is not None and bool(np.all(np.isfinite(sol.x)))
        if not ok:
            return QpSolution(False, *guess, 0.0, _iterations(sol), t1 - t0, "not found")
        own = float(getattr(sol, "build_time", 0.0) or 0.0) + float(getattr(sol, "solve_time", 0.0) or 0.0)
        z = np.asarray(sol.z) if sol.z is not None else np.zeros(0)
        if cq is not None:
            xs, us = forms.expand(self.layout, stage, cq, np.asarray(sol.x))
            lam = forms.dynamics_multipliers(self.layout, stage, cq, xs, z)
            mult = max(float(np.max(np.abs(lam), initial=0.0)), float(np.max(np.abs(z), initial=0.0)))
        else:
            xs, us = self.layout.unstack(np.asarray(sol.x))
            y = np.asarray(sol.y) if sol.y is not None else np.zeros(0)
            mult = max(float(np.max(np.abs(y), initial=0.0)), float(np.max(np.abs(z), initial=0.0)))
        return QpSolution(True, xs, us, mult, _iterations(sol), t1 - t0, "found", own or float("nan"))

