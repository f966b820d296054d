"""The sparse QP through PIQP's own API: pattern fixed at setup, values updated in place.

PIQP (proximal interior point) takes ``min 1/2 z'Pz + c'z  s.t.  Az = b, h_l <= Gz <= h_u,
x_l <= z <= x_u``: the initial condition and the dynamics are ``A``, the obstacle half-planes
``G``, the control and state bounds ``x_l, x_u``. Both matrices keep the pattern of
``forms.SparsePattern``; each solve hands PIQP their new values through ``update``, which
reuses the symbolic factorization. An interior-point method has no use for a primal guess,
so there is no warm start.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.qp.forms import (
    Layout,
    QpSolution,
    SparsePattern,
    StageData,
    checked,
    failed,
    hessian,
    linear_cost,
    variable_bounds,
)


def _rows(pattern: SparsePattern, start: int, stop: int) -> tuple[sp.csc_matrix, np.ndarray]:
    """Rows start:stop of the pattern's CSC matrix, and where each slot's value sits in ``data``."""
    ids = sp.csc_matrix((np.arange(1, len(pattern.perm) + 1, dtype=float), pattern.indices, pattern.indptr),
                        shape=pattern.shape)[start:stop].tocsc()
    ids.sort_indices()
    return ids, ids.data.astype(np.int64) - 1


class PiqpRoute:
    """PIQP's sparse solver on the sparse multiple-shooting QP."""

    form = "sparse"

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset()) -> None:
        import piqp  # imported here, outside the timed setup

        self._piqp = piqp
        self.settings = dict(settings)
        self.warm_start = "shifted"  # an interior-point method: no guess is passed, whatever the policy
        # PIQP's own status constants -> the step-status vocabulary; anything else is FAILED.
        self.status_map = {
            piqp.PIQP_SOLVED: StepStatus.SOLVED,
            piqp.PIQP_MAX_ITER_REACHED: StepStatus.MAX_ITER,
            piqp.PIQP_PRIMAL_INFEASIBLE: StepStatus.INFEASIBLE,
        }

    def setup(self, layout: Layout) -> None:
        """Build PIQP's workspace for ``layout``'s pattern."""
        self.layout = layout
        self.pattern = p = SparsePattern(layout, with_bounds=False)
        n_obs = p.n_obs_rows
        self._A_ids, self._A_slot = _rows(p, 0, p.n_eq)
        self._G_ids, self._G_slot = _rows(p, p.n_eq, p.n_eq + n_obs)
        lo, hi = variable_bounds(layout)
        self._xl, self._xu = lo, hi
        self._hu = np.full(n_obs, np.inf)
        zero = StageData.zero(layout)
        A, G, b, hl = self._matrices(zero)
        self.solver = self._piqp.SparseSolver()
        for key, value in self.settings.items():
            setattr(self.solver.settings, key, value)
        self.solver.setup(hessian(layout), np.zeros(layout.nz), A, b,
                          G if n_obs else None, hl if n_obs else None, self._hu if n_obs else None,
                          self._xl, self._xu)
        self._goal = b""  # the bytes of the reference the linear cost was made for

    def _matrices(self, stage: StageData) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray, np.ndarray]:
        lo, _ = self.pattern.bounds(stage)
        return self._split(self.pattern.data(stage), lo)

    def _split(self, data: np.ndarray, lo: np.ndarray
               ) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray, np.ndarray]:
        """The pattern's values and lower row bounds -> A, G, b, h_l."""
        A = sp.csc_matrix((data[self._A_slot], self._A_ids.indices, self._A_ids.indptr), shape=self._A_ids.shape)
        G = sp.csc_matrix((data[self._G_slot], self._G_ids.indices, self._G_ids.indptr), shape=self._G_ids.shape)
        n_eq = self.pattern.n_eq
        return A, G, lo[:n_eq], lo[n_eq:n_eq + self.pattern.n_obs_rows]

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Update PIQP's matrices and vectors with this linearization and solve."""
        lo, hi = self.pattern.bounds(stage)
        return self.solve_data(self.pattern.data(stage), lo, hi, stage.goal, guess, new_step)

    def solve_data(self, values: np.ndarray, lo: np.ndarray, hi: np.ndarray, goal: np.ndarray,
                   guess: tuple[np.ndarray, np.ndarray], new_step: bool,
                   z: np.ndarray | None = None) -> QpSolution:
        """Solve with A's values (the pattern's CSC order) and the row bounds as they are (no guess, z unused)."""
        A, G, b, hl = self._split(values, lo)
        update: dict[str, Any] = {"A": A, "b": b}
        if self.pattern.n_obs_rows:
            update |= {"G": G, "h_l": hl}
        key = goal.tobytes()  # bytes: six times quicker than np.array_equal here
        if key != self._goal:
            update["c"] = linear_cost(self.layout, goal)
            self._goal = key
        self.solver.update(**update)
        t0 = time.perf_counter()
        code = self.solver.solve()
        t1 = time.perf_counter()
        res = self.solver.result
        x = np.asarray(res.x)
        status = checked(self.status_map.get(code, StepStatus.FAILED), x)
        iters = int(res.info.iter)
        if not status.success:
            return failed(str(code), guess, iters, t1 - t0, status)
        xs, us = self.layout.unstack(x)
        mult = max(float(np.max(np.abs(res.y), initial=0.0)), float(np.max(np.abs(res.z_l), initial=0.0)))
        return QpSolution(status, str(code), xs, us, mult, iters, t1 - t0, float(res.info.run_time))
