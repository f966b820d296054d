"""Side studies a run can carry beside its episodes, each written as a table of its own.

The paper's claims and its prediction-error study (``paper``), the speed study (``speed``)
and the agreement of backends on sampled states (``agree``). May import every other
subpackage of ``mpcbench.bench``; only the API and the CLI import it. Scenarios declare the
studies they need (``Scenario.studies``); ``--scaling`` asks for the scaling study. A study
runs after the episodes, in the parent process, off the episodes' clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from mpcbench.bench.define.scenarios import STUDY_NAMES, check_studies
from mpcbench.bench.studies import paper, speed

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


if tuple(STUDIES) != STUDY_NAMES:
    raise ImportError("every study's name is declared in bench/define/scenarios.py (STUDY_NAMES) too")
check = check_studies


def run(names: list[str], solvers: list[str], say: Say = None) -> dict[str, pd.DataFrame]:
    """The tables of the studies ``names`` (in order, each once)."""
    check(names)
    return {STUDIES[n].table: STUDIES[n].make(solvers, say) for n in dict.fromkeys(names)}
