"""Backend protocol, per-step result, the step-status vocabulary and the lookup error."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np

if TYPE_CHECKING:
    from mpcbench.solvers.problem import OcpProblem


class StepStatus(StrEnum):
    """Outcome of one solver call; every route maps its native codes to these (a STATUS_MAP)."""

    SOLVED = "solved"
    ACCEPTABLE = "acceptable"  # converged to a looser tolerance
    MAX_ITER = "max_iter"  # an iteration or time limit
    INFEASIBLE = "infeasible"
    FAILED = "failed"

    @property
    def success(self) -> bool:
        """Whether the solver reported a (possibly loosely) converged solution."""
        return self in SUCCESS


SUCCESS = frozenset({StepStatus.SOLVED, StepStatus.ACCEPTABLE})


class SolverNotFound(LookupError):
    """Unknown backend name, or a backend whose package is not installed."""


class _Priced:
    """A field that may be given as a function of no arguments, called when the field is first read."""

    def __set_name__(self, owner: type, name: str) -> None:
        self._name = f"_{name}"

    def __get__(self, obj: Any, owner: type | None = None) -> float:
        if obj is None:  # the dataclass asks for the field's default
            return math.nan
        value = obj.__dict__[self._name]
        if callable(value):
            value = obj.__dict__[self._name] = float(value())
        return cast(float, value)

    def __set__(self, obj: Any, value: float | Callable[[], float]) -> None:
        obj.__dict__[self._name] = value


@dataclass
class StepResult:
    """What one ``Backend.solve`` call returns.

    Attributes
    ----------
    u : first control of the plan, applied to the plant, shape (nu,)
    u_plan : planned controls, shape (N, nu)
    x_plan : predicted states, shape (N + 1, nx), node 0 is the current state
    status : the step status, mapped from the solver's own
    native_status : the solver's own status, as it reported it
    iterations : NLP iterations (or QP iterations summed over SQP iterations); -1 if unknown
    cost : objective value of the returned plan; given as a function, it is called when first read
        (the harness reads it after the step's time is taken: pricing a plan for the record is
        not the solver's work)
    prepare_time : seconds spent building the solver's inputs (linearization, updates)
    inner_time : seconds spent inside the solver library itself
    extra : further per-step figures, each a step column declared in the result schema
    timed_out : the solver's own time limit (a step's compute budget) stopped it: the plan is
        its last iterate

    """

    u: np.ndarray
    u_plan: np.ndarray
    x_plan: np.ndarray
    status: StepStatus
    native_status: str
    iterations: int
    cost: _Priced = _Priced()  # a number when read (given as a function: called then, once)
    prepare_time: float = 0.0
    inner_time: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)
    timed_out: bool = False

    @property
    def success(self) -> bool:
        """Whether the solver reported a (possibly loosely) converged solution."""
        return self.status in SUCCESS

    def __getstate__(self) -> dict[str, Any]:
        """What pickling keeps: the cost as a number (a function of the backend's need not pickle)."""
        return self.__dict__ | {"_cost": self.cost}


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
        """Solve the OCP from ``state`` towards ``goal``.

        ``goal`` is the goal state (nx,), or on a track the state reference of nodes 0..N,
        shape (N + 1, nx) (``problem.horizon_reference`` turns either into the latter). A
        backend that takes only the former declares ``lacks = {"track": ...}`` in its record.
        """
        ...


__all__ = ["SUCCESS", "Backend", "SolverNotFound", "StepResult", "StepStatus"]
