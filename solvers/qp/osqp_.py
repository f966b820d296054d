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
        self.solver = osqp.OSQP()
        # OSQP's infinity, so that the bounds go to its C solver as they are (the Python
        # wrapper's update would clip them at every call)
        self.pattern = SparsePattern(layout, with_bounds=True, infinity=float(self.solver.constant("OSQP_INFTY")))
        P = hessian(layout)
        zero = StageData.zero(layout)
        lo, hi = self.pattern.bounds(zero)
        self.solver.setup(P=P, q=np.zeros(layout.nz), A=self.pattern.matrix(zero), l=lo, u=hi,
                          **self.settings)
        # The solver object of OSQP's own binding (osqp >= 1.0): updates, warm starts and solves
        # go to it directly; the Python wrapper adds a bounds clip, a derivative cache and an
        # info namespace per call (about 30 us of a 170 us RTI step on fig7)
        self._ext = self.solver._solver
        self._no_duals = np.zeros(self.pattern.n_rows)
        self._y: np.ndarray | None = None
        self._goal = b""  # the bytes of the reference the linear cost was made for

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Update the workspace with this linearization and solve."""
        lo, hi = self.pattern.bounds(stage)
        return self.solve_data(self.pattern.data(stage), lo, hi, stage.goal, guess, new_step)

    def solve_data(self, values: np.ndarray, lo: np.ndarray, hi: np.ndarray, goal: np.ndarray,
                   guess: tuple[np.ndarray, np.ndarray], new_step: bool,
                   z: np.ndarray | None = None) -> QpSolution:
        """Solve with A's values (the pattern's CSC order) and the row bounds given as they are.

        ``z``: the guess already stacked as the QP's variables (the primal warm start).
        """
        ext = self._ext
        q = None
        key = goal.tobytes()  # bytes: six times quicker than np.array_equal here
        if key != self._goal:
            q = linear_cost(self.layout, goal)
            self._goal = key
        t0 = time.perf_counter()  # inside OSQP from here: the updates (a new A refactorizes) and the solve
        ext.update_data_vec(q=q, l=lo, u=hi)
        ext.update_data_mat(P_x=None, P_i=None, A_x=values, A_i=None)
        if new_step:  # the primal guess is the SQP's start (its warm-start policy); the duals follow it
            z = self.layout.stack(*guess) if z is None else z
            if self._y is None or self.warm_start == "cold":
                ext.warm_start(z, self._no_duals)
            elif self.warm_start == "previous":
                ext.warm_start(z, self._y)
            else:
                ext.warm_start(z, self.pattern.shift_duals(self._y))
        ext.solve()
        t1 = time.perf_counter()
        info, sol = ext.info, ext.solution
        x = np.asarray(sol.x)
        status = checked(self.status_map.get(int(info.status_val), StepStatus.FAILED), x)
        xs, us = self.layout.unstack(x) if status.success else guess
        mult = 0.0
        if status.success:
            self._y = np.array(sol.y)
            mult = float(np.max(np.abs(self._y[: self.pattern.n_eq + self.pattern.n_obs_rows]), initial=0.0))
        # OSQP's own time of this QP: the update (a new A refactorizes the KKT matrix), solve and polish
        own = float(info.update_time or 0.0) + float(info.solve_time) + float(info.polish_time or 0.0)
        return QpSolution(status, str(info.status), xs, us, mult, int(info.iter), t1 - t0, own,
                          float(info.obj_val))
