"""What a returned plan is worth on the true problem: the exact NLP of an ``OcpProblem``.

A plan is measured against the problem itself, not against the approximation a backend
solved (its linearization, its half-planes): the largest dynamics gap under the problem's own
integrator, the largest control-bound, state-bound and obstacle violations (the exact
distance, at nodes 1..N), and the objective. Its **suboptimality** is the relative gap to a
reference solve of the same NLP from the same state: IPOPT on the multiple-shooting NLP at
``tol = 1e-10`` (no constraint on node 0, the measured state), started from the plan itself
and from any further guesses given (the previous reference solution, shifted), of which the
lowest feasible objective of a converged solve counts; when none converged, from a cold start;
when that fails too, the reference is ``failed`` and nothing is measured against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.nlp import NlpBackend
from mpcbench.solvers.problem import OcpProblem

REFERENCE_SETTINGS: dict[str, Any] = {
    "print_time": False, "error_on_fail": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
    "ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-10, "ipopt.constr_viol_tol": 1e-10, "ipopt.max_iter": 1000,
    "ipopt.bound_relax_factor": 1e-12,
}
FEASIBLE = 1e-7  # a reference solution counts only with violations below this
SCALE_FLOOR = 1e-2  # suboptimality = (J - J_ref) / max(|J_ref|, SCALE_FLOOR)


SOLVED, SOLVED_COLD, FAILED = "solved", "solved-cold", "failed"  # reference_status of a step
REFERENCE_STATUSES = ("", SOLVED, SOLVED_COLD, FAILED)  # "": no reference solve at that step


@dataclass
class Reference:
    """One reference solve: its status (``solved``, ``solved-cold``: only from the cold start, ``failed``)."""

    status: str
    objective: float
    xs: np.ndarray | None
    us: np.ndarray | None
    native_status: str

    @property
    def ok(self) -> bool:
        """Whether the reference solved: only then is anything measured against it."""
        return self.status != FAILED


@dataclass
class Measure:
    """A plan's quality on the exact NLP."""

    dyn_gap: float
    u_violation: float
    x_violation: float
    obs_violation: float
    objective: float

    @property
    def violation(self) -> float:
        """The largest of the four violations."""
        return max(self.dyn_gap, self.u_violation, self.x_violation, self.obs_violation)


class Judge:
    """Measures plans on ``problem``'s exact NLP and solves its reference (built on first use)."""

    def __init__(self, problem: OcpProblem) -> None:
        self.problem = problem
        self._F = discretize(problem.dynamics, problem.integrator, problem.dt).map(problem.horizon)
        self._q, self._r = problem.weight("Q"), problem.weight("R")
        self._p = problem.weight("terminal_weight")
        self._u_ref = np.array(problem.u_ref)
        self._ulo, self._uhi = np.array(problem.u_min), np.array(problem.u_max)
        self._xlo, self._xhi = problem.state_bounds()
        self._centers = np.array([[o.x, o.y] for o in problem.obstacles]).reshape(-1, 2)
        self._radii = problem.keep_out()
        self._reference: NlpBackend | None = None

    def objective(self, xs: np.ndarray, us: np.ndarray, goal: np.ndarray) -> float:
        """The problem's objective of a plan."""
        dx, du = xs - goal, us - self._u_ref
        return float(np.einsum("ki,ij,kj->", dx[:-1], self._q, dx[:-1]) + np.einsum("ki,ij,kj->", du, self._r, du)
                     + dx[-1] @ self._p @ dx[-1])

    def measure(self, x0: np.ndarray, goal: np.ndarray, xs: np.ndarray, us: np.ndarray) -> Measure:
        """The plan's gaps, violations and objective."""
        xs, us = np.asarray(xs, dtype=float), np.asarray(us, dtype=float)
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            return Measure(np.inf, np.inf, np.inf, np.inf, np.nan)
        nxt = np.asarray(self._F(xs[:-1].T, us.T)).T
        gap = max(float(np.max(np.abs(xs[1:] - nxt), initial=0.0)), float(np.max(np.abs(xs[0] - x0))))
        u_viol = float(np.max(np.maximum(us - self._uhi, self._ulo - us), initial=0.0))
        x_viol = float(np.max(np.maximum(xs[1:] - self._xhi, self._xlo - xs[1:]), initial=0.0))
        obs = 0.0
        if len(self._radii):
            ix, iy = self.problem.dynamics.position
            dist = np.linalg.norm(xs[1:, [ix, iy]][:, None, :] - self._centers[None], axis=2)
            obs = float(np.max(self._radii[None] - dist, initial=0.0))
        return Measure(gap, max(u_viol, 0.0), max(x_viol, 0.0), max(obs, 0.0), self.objective(xs, us, goal))

    def reference(self, x0: np.ndarray, goal: np.ndarray,
                  starts: list[tuple[np.ndarray, np.ndarray]]) -> Reference:
        """The reference solve from ``x0``: a ladder of starts, then ``failed``.

        ``starts`` (the plan judged, the previous reference shifted) are tried first; only a
        solve IPOPT reports converged (``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``)
        whose plan is feasible on the exact NLP counts, the lowest objective of them. When
        none counts, a cold start (the state repeated, zero controls) is tried last.
        """
        ref = self.build_reference()
        best: Reference | None = None
        natives: list[str] = []
        cold = (np.tile(x0, (self.problem.horizon + 1, 1)), np.zeros((self.problem.horizon, len(self._ulo))))
        for rung, group in enumerate(([*starts], [cold])):
            for xs, us in group:
                if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
                    continue
                res = ref.solve(x0, goal, plan=(np.clip(xs, -1e3, 1e3), np.clip(us, self._ulo, self._uhi)))
                natives.append(res.native_status)
                if not res.success:
                    continue
                m = self.measure(x0, goal, res.x_plan, res.u_plan)
                if m.violation <= FEASIBLE and (best is None or m.objective < best.objective):
                    best = Reference(SOLVED if rung == 0 else SOLVED_COLD, m.objective, res.x_plan, res.u_plan,
                                     res.native_status)
            if best is not None:
                break
        if best is None:
            return Reference(FAILED, math.nan, None, None, ", ".join(dict.fromkeys(natives)) or "no finite start")
        return best

    def build_reference(self) -> NlpBackend:
        """The reference solver (built once per judge)."""
        if self._reference is None:
            self._reference = NlpBackend("reference", "multiple", "ipopt", settings=REFERENCE_SETTINGS,
                                         warm_start="cold")
            self._reference.setup(self.problem)
        return self._reference

    @staticmethod
    def suboptimality(objective: float, reference: float) -> float:
        """(J - J_ref) / max(|J_ref|, SCALE_FLOOR)."""
        return (objective - reference) / max(abs(reference), SCALE_FLOOR)
