"""Side studies a run can carry beside its episodes, each written as a table of its own.

Scenarios declare the studies they need (``Scenario.studies``); ``--scaling`` asks for the
scaling study. A study runs after the episodes, in the parent process, off the episodes' clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from mpcbench.bench import paper, speed

Say = Callable[[str], None] | None


@dataclass(frozen=True)
class Study:
    """A named side study: the table it writes and how to make it for a run's backends."""

    table: str
    make: Callable[[list[str], Say], pd.DataFrame]
    description: str


STUDIES: dict[str, Study] = {
    "prediction_error": Study(
        paper.PREDICTION_TABLE, lambda _solvers, _say: paper.prediction_error_study(),
        "open-loop prediction error of Euler and RK4 against the exact unicycle, for growing N"),
    "scaling": Study(
        speed.SCALING_TABLE, lambda solvers, say: speed.scaling_study(solvers, progress=say),
        "per-step solve time against N = 10..200 for every backend of the run"),
}


def check(names: tuple[str, ...] | list[str], where: str = "studies") -> None:
    """Raise ``ValueError`` naming the first unknown study."""
    for name in names:
        if name not in STUDIES:
            raise ValueError(f"{where} = {name!r}: unknown study; known: {', '.join(STUDIES)}")


def run(names: list[str], solvers: list[str], say: Say = None) -> dict[str, pd.DataFrame]:
    """The tables of the studies ``names`` (in order, each once)."""
    check(names)
    return {STUDIES[n].table: STUDIES[n].make(solvers, say) for n in dict.fromkeys(names)}
