"""The ``null`` backend: an instrument for the harness's own cost, not a solver.

It returns at once a plan the harness can consume: the previous plan shifted by one stage
(zero controls, clipped into the bounds, at the first step), with the predicted states
held at the measured state. It solves nothing, so a closed loop with it measures what the
harness spends per step and per episode around a backend (setup, the loop, summaries, rows,
transfer, writing). ``mpcbench solvers`` lists it as an instrument; ``--solvers all`` and
the registry's solver lists leave it out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.problem import OcpProblem


class NullBackend:
    """Answers every step with the shifted previous plan, without solving anything."""

    def __init__(self, name: str, settings: dict[str, Any] | None = None, warm_start: str = "shifted") -> None:
        self.name, self.warm_start, self.settings = name, warm_start, dict(settings or {})

    def setup(self, problem: OcpProblem) -> None:
        """Zero controls inside the bounds, one row per stage."""
        N, nu = problem.horizon, problem.dynamics.nu
        self._u = np.tile(np.clip(np.zeros(nu), problem.u_min, problem.u_max), (N, 1))
        self._n = N + 1

    def solve(self, state: np.ndarray, goal: np.ndarray) -> StepResult:
        """The previous plan shifted by one stage; states held at ``state``."""
        if self.warm_start == "shifted":
            self._u = np.concatenate([self._u[1:], self._u[-1:]])
        return StepResult(u=self._u[0].copy(), u_plan=self._u, x_plan=np.tile(state, (self._n, 1)),
                          status=StepStatus.SOLVED, native_status="null", iterations=0, cost=float("nan"))
