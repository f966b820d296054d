"""Execute a list of episodes; the one place where a backend's exception becomes a result row."""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bench.episode import run_episode
from bench.meta import version
from bench.scenarios import Scenario, episode_id
from solvers import registry


@dataclass(frozen=True)
class EpisodeSpec:
    """One (scenario, backend) pair to run."""

    scenario: Scenario
    solver: str

    @property
    def id(self) -> str:
        """Stable episode id (hash of the configuration and mpcbench version)."""
        return episode_id(self.scenario, self.solver, version())


def expand(scenarios: list[Scenario], solvers: list[str] | None) -> list[EpisodeSpec]:
    """Cartesian product of scenarios and backends (each scenario's own list when ``None``)."""
    specs: list[EpisodeSpec] = []
    for sc in scenarios:
        for solver in solvers if solvers is not None else list(sc.solvers):
            specs.append(EpisodeSpec(sc, solver))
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
    }


def run_one(spec: EpisodeSpec) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, str]]:
    """Run one episode; any exception becomes a ``crashed`` row with its message."""
    ident = _identity(spec)
    t0 = time.perf_counter()
    try:
        backend = registry.create(spec.solver)
        episode = run_episode(spec.scenario, spec.solver, backend)
        versions = backend.versions()
    except Exception as exc:  # a crashing backend is a result, not the end of the run
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" at {last[0].filename}:{last[0].lineno}" if last else ""
        msg = f"{type(exc).__name__}: {exc}{where}"
        return ident | {"status": "crashed", "termination": "crashed", "message": msg}, [], {}
    steps = [ident_step | row for row in episode.steps
             for ident_step in [{k: ident[k] for k in ("episode_id", "scenario", "variant", "solver")}]]
    wall = {"wall_time_s": time.perf_counter() - t0}
    return ident | episode.summary | wall | {"message": ""}, steps, versions


def run_all(
    specs: list[EpisodeSpec],
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, str]]:
    """Run every episode in turn; returns result rows, step rows and solver versions."""
    results: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    versions: dict[str, str] = {}
    for i, spec in enumerate(specs):
        row, rows, ver = run_one(spec)
        results.append(row)
        steps.extend(rows)
        versions |= ver
        if progress:
            progress(i + 1, len(specs), row)
    return results, steps, versions
