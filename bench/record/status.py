"""The episode-status vocabulary, declared once: names, severity order, the failure set."""

from __future__ import annotations

from enum import StrEnum


class Status(StrEnum):
    """How a closed-loop episode ended, best first (the order is the severity order).

    ``converged``: the error reached ``tol``; ``max_steps``: the step limit came first;
    ``stuck``: no progress over ``stuck_window`` steps; ``collision``: the plant path entered
    an obstacle (``termination`` keeps why the loop ended); ``overrun``: the backend missed its
    compute budget (``budget_ms``) a horizon of steps in a row, or through a whole ``stuck_window``;
    ``solver_failed``: the backend returned a non-finite control; ``timeout``: the episode exceeded
    its wall-clock limit;
    ``crashed``: the backend raised or its worker died.
    """

    CONVERGED = "converged"
    MAX_STEPS = "max_steps"
    STUCK = "stuck"
    COLLISION = "collision"
    OVERRUN = "overrun"
    SOLVER_FAILED = "solver_failed"
    TIMEOUT = "timeout"
    CRASHED = "crashed"

    @property
    def severity(self) -> int:
        """Rank in the severity order: higher is worse."""
        return _ORDER.index(self)

    @property
    def failed(self) -> bool:
        """Whether the backend, not the task, ended the episode (no usable result)."""
        return self in FAILURES

    @classmethod
    def rank(cls, value: str) -> int:
        """Severity of a stored status string; unknown strings rank as the worst."""
        try:
            return cls(value).severity
        except ValueError:
            return len(_ORDER)


_ORDER = list(Status)
FAILURES = frozenset({Status.OVERRUN, Status.SOLVER_FAILED, Status.TIMEOUT, Status.CRASHED})
