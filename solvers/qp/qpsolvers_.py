"""The QP through qpsolvers, for any solver it finds: sparse form or condensed form.

Which form each solver gets, its settings and its quirks (``finite_bounds``, ``sparse_only``,
``no_warm_start``) are data in its row of ``registry.QP_ROUTES``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.qp import forms
from mpcbench.solvers.qp.forms import Layout, QpSolution, SparsePattern, StageData, checked, failed

# qpsolvers reports only whether a solution was found (``Solution.found``).
STATUS_MAP = {True: StepStatus.SOLVED, False: StepStatus.FAILED}
# Infinity as HiGHS takes it (quirk "finite_bounds").
HIGHS_INF = 1e30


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

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset(), *, solver: str,
                 form: str = "sparse") -> None:
        import qpsolvers  # imported here, outside the timed setup

        self._qp = qpsolvers
        self.solver, self.form, self.quirks = solver, form, quirks
        self.settings = dict(settings)
        self.warm_start = "shifted"

    def setup(self, layout: Layout) -> None:
        """Fix the QP's pattern and the parts that do not change within an episode."""
        self.layout = layout
        self.pattern = SparsePattern(layout, with_bounds=False)
        self._P = forms.hessian(layout)
        self._lb, self._ub = forms.variable_bounds(layout)
        if "finite_bounds" in self.quirks:
            self._lb, self._ub = np.maximum(self._lb, -HIGHS_INF), np.minimum(self._ub, HIGHS_INF)

    def problem(self, stage: StageData) -> tuple[Any, Any]:
        """The qpsolvers Problem for this linearization (and the condensed data, if used)."""
        if self.form == "condensed":
            cq = forms.condense(self.layout, stage)
            H, G = (sp.csc_matrix(cq.H), sp.csc_matrix(cq.G)) if "sparse_only" in self.quirks else (cq.H, cq.G)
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
        if "no_warm_start" in self.quirks or self.warm_start == "cold":
            init = None
        t0 = time.perf_counter()
        sol = self._qp.solve_problem(problem, solver=self.solver, initvals=init, **self.settings)
        t1 = time.perf_counter()
        found = bool(sol.found) and sol.x is not None
        status = checked(STATUS_MAP[found], np.asarray(sol.x) if found else np.zeros(0))
        if not status.success:
            return failed("found" if found else "not found", guess, _iterations(sol), t1 - t0, status)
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
        return QpSolution(status, "found", xs, us, mult, _iterations(sol), t1 - t0, own or float("nan"))

