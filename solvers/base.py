"""Backend protocol, per-step result, status vocabulary and exceptions."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from solvers.problem import OcpProblem

# Outcome of one solver call, mapped from each solver's native codes.
SOLVED = "solved"
ACCEPTABLE = "acceptable"  # converged to a looser tolerance
MAX_ITER = "max_iter"
INFEASIBLE = "infeasible"
FAILED = "failed"
STEP_STATUSES = (SOLVED, ACCEPTABLE, MAX_ITER, INFEASIBLE, FAILED)
SUCCESS_STATUSES = frozenset({SOLVED, ACCEPTABLE})

# Outcome of a closed-loop episode (DESIGN.md vocabulary).
EPISODE_STATUSES = (
    "converged",
    "max_steps",
    "stuck",
    "collision",
    "solver_failed",
    "timeout",
    "crashed",
)


class ProblemError(ValueError):
    """Invalid problem or scenario input; the message names the field and the value."""

    def __init__(self, field: str, value: Any, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field} = {value!r}: {reason}")


class SolverNotFound(LookupError):
    """Unknown backend name, or a backend whose package is not installed."""


@dataclass
class StepResult:
    """What one ``Backend.solve`` call returns.

    Attributes
    ----------
    u : first control of the plan, applied to the plant, shape (nu,)
    u_plan : planned controls, shape (N, nu)
    x_plan : predicted states, shape (N + 1, nx), node 0 is the current state
    status : one of ``STEP_STATUSES``
    native_status : the solver's own status string
    iterations : NLP iterations (or QP iterations summed over SQP iterations)
    cost : objective value of the returned plan
    time_prepare : seconds spent building the solver's inputs (linearization, updates)
    time_solve : seconds spent inside the solver itself

    """

    u: np.ndarray
    u_plan: np.ndarray
    x_plan: np.ndarray
    status: str
    native_status: str
    iterations: int
    cost: float
    time_prepare: float = 0.0
    time_solve: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """Whether the solver reported a (possibly loosely) converged solution."""
        return self.status in SUCCESS_STATUSES


class Backend(Protocol):
    """A solver route for an ``OcpProblem``.

    ``setup`` builds everything once per episode (it is timed as build time);
    ``solve`` is called once per closed-loop step and warm-starts itself from
    its previous solution, shifted by one stage.
    """

    name: str

    def setup(self, problem: OcpProblem) -> None:
        """Build the solver for ``problem``."""
        ...

    def solve(self, state: np.ndarray, goal: np.ndarray) -> StepResult:
        """Solve the OCP from ``state`` towards ``goal``."""
        ...
