"""The sparse QP through the OSQP API directly: set up once, updated in place, warm-started."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from solvers.qp.forms import Layout, QpSolution, SparsePattern, StageData, linear_cost, weights

SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "polishing": True,  # an active-set refinement: exact solutions for the SQP's fixed point
    "warm_starting": True,
    "max_iter": 10000,
}
# RTI applies one QP per step: polishing and the last digits cost time and change nothing
# measurable in closed loop (fig7/fig8-9: same steps, final error within 2e-4).
RTI_SETTINGS: dict[str, Any] = SETTINGS | {"polishing": False, "eps_abs": 1e-5, "eps_rel": 1e-5,
                                           "check_termination": 5}


class OsqpRoute:
    """OSQP on the sparse multiple-shooting QP.

    The sparsity pattern is fixed at setup; each solve updates ``q``, ``Ax``, ``l`` and ``u``
    in place. The first QP of a control step is warm-started with the previous solution
    shifted by one stage (primal and dual); later QPs of the same step start from the last.
    """

    form = "sparse"

    def __init__(self, settings: dict[str, Any] | None = None) -> None:
        import osqp  # imported here, outside the timed setup

        self._osqp = osqp
        self.settings = SETTINGS | (settings or {})

    def setup(self, layout: Layout) -> None:
        """Build the OSQP workspace for ``layout``'s pattern."""
        osqp = self._osqp

        self.layout = layout
        self.pattern = SparsePattern(layout, with_bounds=True)
        P = sp.diags(weights(layout), format="csc")
        zero = StageData(np.zeros(layout.nx), np.zeros(layout.nx), np.zeros((layout.N, layout.nx, layout.nx)),
                         np.zeros((layout.N, layout.nx, layout.nu)), np.zeros((layout.N, layout.nx)),
                         np.zeros((layout.N, layout.n_obs, 2)), np.zeros((layout.N, layout.n_obs)))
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
        if new_step:
            z = self.layout.stack(*guess)
            if self._y is not None:
                self.solver.warm_start(x=z, y=self.pattern.shift_duals(self._y))
            else:
                self.solver.warm_start(x=z)
        t0 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        t1 = time.perf_counter()
        ok = res.info.status_val in (1, 2)  # solved, solved inaccurate
        x = np.asarray(res.x)
        ok = ok and bool(np.all(np.isfinite(x)))
        xs, us = self.layout.unstack(x) if ok else guess
        mult = 0.0
        if ok:
            self._y = np.asarray(res.y).copy()
            mult = float(np.max(np.abs(self._y[: self.pattern.n_eq + self.pattern.n_obs_rows]), initial=0.0))
        return QpSolution(ok, xs, us, mult, int(res.info.iter), t1 - t0, str(res.info.status))

