"""One episode as a unit of work: what to run, how it runs, and the row it becomes.

The one place where a backend's exception becomes a result row (``run_one``). The pool and
the runner both build on this module; it imports neither.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from mpcbench.bench.attribution import attribute
from mpcbench.bench.episode import run_episode
from mpcbench.bench.meta import version
from mpcbench.bench.scenarios import Scenario, episode_id
from mpcbench.bench.status import Status
from mpcbench.solvers import registry
from mpcbench.solvers.problem import ProblemError


@dataclass(frozen=True)
class EpisodeSpec:
    """One (scenario, backend) pair to run, and how much of its plans' quality to measure.

    ``quality`` (``off`` | ``sample`` | ``all``) changes no outcome, so it is not part of the id.
    """

    scenario: Scenario
    solver: str
    quality: str = "sample"

    @cached_property
    def id(self) -> str:
        """Stable episode id (hash of the configuration and mpcbench version), computed once."""
        return episode_id(self.scenario, self.solver, version())


def expand(scenarios: list[Scenario], solvers: list[str] | None, quality: str = "sample") -> list[EpisodeSpec]:
    """Cartesian product of scenarios and backends (each scenario's own list when ``None``).

    A pair whose backend lacks a feature the scenario uses is refused here, in one line,
    before anything runs.
    """
    specs: list[EpisodeSpec] = []
    for sc in scenarios:
        for solver in solvers if solvers is not None else list(sc.solvers):
            if registry.spec_of(solver) is None:
                registry.check_name(solver)  # loads plugins; an unknown name is refused in one line
            spec = registry.spec_of(solver)
            why = spec.rejects(sc.problem) if spec is not None else None
            if why:
                raise ProblemError("solver", solver, f"cannot run scenario {sc.label}: {why}")
            specs.append(EpisodeSpec(sc, solver, quality))
    return specs


def _identity(spec: EpisodeSpec) -> dict[str, Any]:
    sc, p = spec.scenario, spec.scenario.problem
    return {
        "episode_id": spec.id,
        "config_key": episode_id(sc, spec.solver, None),
        "scenario": sc.name,
        "variant": sc.variant,
        "solver": spec.solver,
        "figure": sc.figure,
        "horizon": p.horizon,
        "integrator": p.integrator,
        "dt": p.dt,
        "plant": sc.plant,
        "seed": sc.seed,
        "profile": sc.profile,
        "warm_start": sc.warm_start,
        "knob": sc.knob,
        "knob_value": sc.knob_value if sc.knob else float("nan"),
    }


Result = tuple[dict[str, Any], list[dict[str, Any]]]  # summary row, step rows


def failed_row(spec: EpisodeSpec, status: Status, message: str) -> Result:
    """The result of an episode that produced none: ``crashed`` or ``timeout``, with why."""
    row = _identity(spec) | {"status": str(status), "failed": status.failed, "termination": str(status),
                             "message": message}
    return row | attribute(spec.scenario.reference_outcome, row), []


def run_one(spec: EpisodeSpec) -> Result:
    """Run one episode; any exception becomes a ``crashed`` row with its message."""
    ident = _identity(spec)
    t0 = time.perf_counter()
    try:
        backend = registry.create(spec.solver, spec.scenario.profile, spec.scenario.warm_start)
        episode = run_episode(spec.scenario, spec.solver, backend, spec.quality)
    except Exception as exc:  # a crashing backend is a result, not the end of the run
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" at {last[0].filename}:{last[0].lineno}" if last else ""
        return failed_row(spec, Status.CRASHED, f"{type(exc).__name__}: {exc}{where}")
    steps = [ident_step | row for row in episode.steps
             for ident_step in [{k: ident[k] for k in ("episode_id", "scenario", "variant", "solver")}]]
    wall = {"wall_time_s": time.perf_counter() - t0}
    row = ident | episode.summary | wall | {"message": ""}
    return row | attribute(spec.scenario.reference_outcome, row), steps
