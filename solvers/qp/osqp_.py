"""The sparse QP through the OSQP API directly: set up once, updated in place, warm-started."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.qp.forms import Layout, QpSolution, SparsePattern, StageData, checked, hessian, linear_cost


class OsqpRoute:
    """OSQP on the sparse multiple-shooting QP.

    The sparsity pattern is fixed at setup; each solve updates ``q``, ``Ax``, ``l`` and ``u``
    in place. The first QP of a control step is warm-started with the previous solution
    shifted by one stage (primal and dual); later QPs of the same step start from the last.
    """

    form = "sparse"

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset()) -> None:
        import osqp  # imported here, outside the timed setup

        self._osqp = osqp
        self.settings = dict(settings)
        self.warm_start = "shifted"
        S = osqp.SolverStatus
        # OSQP's own status constants -> the step-status vocabulary; anything else is FAILED.
        self.status_map = {
            int(S.OSQP_SOLVED): StepStatus.SOLVED,
            int(S.OSQP_SOLVED_INACCURATE): StepStatus.ACCEPTABLE,
            int(S.OSQP_MAX_ITER_REACHED): StepStatus.MAX_ITER,
            int(S.OSQP_TIME_LIMIT_REACHED): StepStatus.MAX_ITER,
            int(S.OSQP_PRIMAL_INFEASIBLE): StepStatus.INFEASIBLE,
            int(S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): StepStatus.INFEASIBLE,
        }

    def setup(self, layout: Layout) -> None:
        """Build the OSQP workspace for ``layout``'s pattern."""
        osqp = self._osqp

        self.layout = layout
        self.pattern = SparsePattern(layout, with_bounds=True)
        P = hessian(layout)
        zero = StageData.zero(layout)
        lo, hi = self.pattern.bounds(zero)
        self.solver = osqp.OSQP()
        self.solver.setup(P=P, q=np.zeros(layout.nz), A=self.pattern.matrix(zero), l=lo, u=hi,
                          **self.settings)
        self._y: np.ndarray | None = None
        self._goal: np.ndarray | None = None

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Update the workspace with this linearization and solve."""
        lo, hi = self.pattern.bounds(stage)
        update: dict[str, Any] = {"Ax": self.pattern.data(stage), "l": lo, "u": hi}
        if self._goal is None or not np.array_equal(self._goal, stage.goal):
            update["q"] = linear_cost(self.layout, stage.goal)
            self._goal = stage.goal.copy()
        self.solver.update(**update)
        if new_step:  # the primal guess is the SQP's start (its warm-start policy); the duals follow it
            z = self.layout.stack(*guess)
            if self._y is None or self.warm_start == "cold":
                self.solver.warm_start(x=z, y=np.zeros(self.pattern.n_rows))
            elif self.warm_start == "previous":
                self.solver.warm_start(x=z, y=self._y)
            else:
                self.solver.warm_start(x=z, y=self.pattern.shift_duals(self._y))
        t0 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        t1 = time.perf_counter()
        x = np.asarray(res.x)
        status = checked(self.status_map.get(int(res.info.status_val), StepStatus.FAILED), x)
        xs, us = self.layout.unstack(x) if status.success else guess
        mult = 0.0
        if status.success:
            self._y = np.asarray(res.y).copy()
            mult = float(np.max(np.abs(self._y[: self.pattern.n_eq + self.pattern.n_obs_rows]), initial=0.0))
        own = float(res.info.solve_time) + float(getattr(res.info, "polish_time", 0.0) or 0.0)
        return QpSolution(status, str(res.info.status), xs, us, mult, int(res.info.iter), t1 - t0, own)

