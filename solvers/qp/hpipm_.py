"""The sparse QP through CasADi's ``conic`` interface to HPIPM (Riccati-based interior point).

HPIPM needs the OCP structure spelled out: variables stage by stage ``[x_k, u_k]``, and the
rows interleaved per stage: the dynamics of stage k (``[-A_k -B_k I]``) followed by that
stage's general constraints (the initial condition at stage 0, the obstacle rows of node k
afterwards, then the substep rows of interval k, which involve x_k and u_k); ``N``, ``nx``,
``nu``, ``ng`` per stage are passed as options. Infinite bounds are capped at ``BOUND_CAP``
(HPIPM's relative stopping tests never pass with 1e8-sized bounds).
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
from mpcbench.solvers.quiet import quiet

BOUND_CAP = 1e3  # what HPIPM is told infinity is
# HPIPM's own return codes (hpipm_common.h: SUCCESS, MAX_ITER, MIN_STEP, NAN_SOL, INCONS_EQ)
# -> the step-status vocabulary.
STATUS_MAP = {0: StepStatus.SOLVED, 1: StepStatus.MAX_ITER, 2: StepStatus.FAILED, 3: StepStatus.FAILED,
              4: StepStatus.INFEASIBLE}
NATIVE = {0: "SUCCESS", 1: "MAX_ITER", 2: "MIN_STEP", 3: "NAN_SOL", 4: "INCONS_EQ"}


class HpipmRoute:
    """HPIPM through ``casadi.conic`` on the stage-structured sparse QP."""

    form = "sparse"

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset()) -> None:
        import casadi  # imported here, outside the timed setup

        self._ca = casadi
        self.settings = dict(settings)
        self.warm_start = "shifted"

    def setup(self, layout: Layout) -> None:
        """Order rows as HPIPM expects and build the conic solver for this pattern."""
        ca = self._ca
        N, nx, M, S = layout.N, layout.nx, layout.n_obs, layout.n_sub
        self.layout = layout
        self.pattern = SparsePattern(layout, with_bounds=False)
        n_eq, sub0 = self.pattern.n_eq, self.pattern.n_eq + self.pattern.n_node_rows
        order: list[int] = []
        for k in range(N):
            order += range(nx + k * nx, nx + (k + 1) * nx)  # dynamics of stage k
            order += range(nx) if k == 0 else range(n_eq + (k - 1) * M, n_eq + k * M)  # x0 / node k
            order += range(sub0 + k * S, sub0 + (k + 1) * S)  # interval k's substep rows
        order += range(n_eq + (N - 1) * M, n_eq + N * M)  # obstacles of node N
        self.order = np.array(order, dtype=int)
        ids = sp.csc_matrix((np.arange(1, len(self.pattern.perm) + 1, dtype=float), self.pattern.indices,
                             self.pattern.indptr), shape=self.pattern.shape)[self.order].tocsc()
        ids.sort_indices()
        self._slot = ids.data.astype(np.int64) - 1  # CSC slot of the reordered A -> slot of A
        self._A_sp = ca.Sparsity(ids.shape[0], ids.shape[1], ids.indptr.tolist(), ids.indices.tolist())
        H = hessian(layout)
        self._H = ca.DM(H)
        self._lbx, self._ubx = variable_bounds(layout)
        ng = [nx + S] + [M + S] * (N - 1) + [M]
        opts = {"N": N, "nx": [nx] * (N + 1), "nu": [layout.nu] * N + [0], "ng": ng,
                "inf": BOUND_CAP, "error_on_fail": False, "print_problem": False, "hpipm": dict(self.settings)}
        with quiet(1):  # CasADi's HPIPM interface prints its dimensions at construction and first call
            self.solver = ca.conic("hpipm", "hpipm", {"h": self._H.sparsity(), "a": self._A_sp}, opts)
            self.solver(h=self._H, a=ca.DM(self._A_sp, 0.0))
        self._goal = b""  # the bytes of the reference the linear cost was made for
        self._g = np.zeros(layout.nz)

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Solve the QP of this linearization with HPIPM."""
        ca = self._ca
        if stage.goal.tobytes() != self._goal:
            self._g = linear_cost(self.layout, stage.goal)
            self._goal = stage.goal.tobytes()
        A = ca.DM(self._A_sp, self.pattern.data(stage)[self._slot])
        lo, hi = self.pattern.bounds(stage)
        t0 = time.perf_counter()
        res = self.solver(h=self._H, g=self._g, a=A, lba=lo[self.order], uba=hi[self.order],
                          lbx=self._lbx, ubx=self._ubx, x0=self.layout.stack(*guess))  # the SQP's start
        t1 = time.perf_counter()
        stats = self.solver.stats()
        z = np.asarray(res["x"]).ravel()
        code = stats.get("return_status", -1)
        status = checked(STATUS_MAP.get(code, StepStatus.FAILED), z)
        native, iters = NATIVE.get(code, str(code)), int(stats.get("iter_count", -1))
        if not status.success:
            return failed(native, guess, iters, t1 - t0, status)
        xs, us = self.layout.unstack(z)
        mult = float(np.max(np.abs(np.asarray(res["lam_a"])), initial=0.0))
        return QpSolution(status, native, xs, us, mult, iters, t1 - t0, float(stats.get("t_wall_solver", "nan")))

