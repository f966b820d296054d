"""One episode as a unit of work: what to run, how it runs, and the row it becomes.

The one place where a backend's exception becomes a result row (``run_one``). The pool and
the runner both build on this module; it imports neither.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Sequence
from typing import Any, Protocol

from mpcbench.bench.attribution import attribute
from mpcbench.bench.episode import run_episode
from mpcbench.bench.meta import version
from mpcbench.bench.scenarios import Scenario, episode_id
from mpcbench.bench.status import Status
from mpcbench.solvers import registry
from mpcbench.solvers.problem import ProblemError


class Recipe(Protocol):
    """A scenario not yet made (``grid.Draw``): what is known of it without making it, and how to make it."""

    @property
    def label(self) -> str:
        """The scenario's label."""

    @property
    def studies(self) -> tuple[str, ...]:
        """The side studies it carries."""

    def make(self) -> Scenario:
        """The scenario, the same every time."""


def made(source: Scenario | Recipe) -> Scenario:
    """The scenario itself (a ``Recipe`` is made)."""
    return source if isinstance(source, Scenario) else source.make()


class EpisodeSpec:
    """One (scenario, backend) pair to run, and how much of its plans' quality to measure.

    ``quality`` (``off`` | ``sample`` | ``all``) changes no outcome, so it is not part of the id.
    ``scenario`` may be given as a ``Recipe`` (``grid.Draw``: a generated scenario): the spec then
    holds only the recipe (and its id, once known), and the scenario is made where it is used,
    in the worker that runs it, so a grid of a million costs the parent their recipes only.
    """

    __slots__ = ("_id", "quality", "solver", "source")

    def __init__(self, scenario: Scenario | Recipe, solver: str, quality: str = "sample", id: str | None = None):
        self.source, self.solver, self.quality, self._id = scenario, solver, quality, id

    @property
    def scenario(self) -> Scenario:
        """The scenario (made from its recipe each time it is asked for: hold it rather than ask twice)."""
        return made(self.source)

    @property
    def label(self) -> str:
        """The scenario's label, known without making it."""
        return self.source.label

    @property
    def studies(self) -> tuple[str, ...]:
        """The side studies the scenario carries, known without making it."""
        return tuple(self.source.studies)

    @property
    def id(self) -> str:
        """Stable episode id (hash of the configuration and mpcbench version), computed once."""
        if self._id is None:
            self._id = episode_id(self.scenario, self.solver, version())
        return self._id

    def _key(self) -> tuple[Any, ...]:
        return self.source, self.solver, self.quality

    def __eq__(self, other: object) -> bool:
        return isinstance(other, EpisodeSpec) and self._key() == other._key()

    def __hash__(self) -> int:  # equal specs have equal ids; a recipe's combinations (dicts) have no hash
        return hash((self.id, self.quality))

    def __repr__(self) -> str:
        return f"EpisodeSpec({self.label!r}, {self.solver!r}, {self.quality!r})"


def expand(scenarios: Sequence[Scenario | Recipe], solvers: list[str] | None,
           quality: str = "sample") -> list[EpisodeSpec]:
    """Cartesian product of scenarios and backends (each scenario's own list when ``None``).

    A pair whose backend lacks a feature the scenario uses is refused here, in one line,
    before anything runs. A ``Recipe`` (a generated scenario) is made once here, to check it
    and to give each of its episodes its id; its specs keep only the recipe.
    """
    specs: list[EpisodeSpec] = []
    for source in scenarios:
        sc = made(source)
        for solver in solvers if solvers is not None else list(sc.solvers):
            if registry.spec_of(solver) is None:
                registry.check_name(solver)  # loads plugins; an unknown name is refused in one line
            spec = registry.spec_of(solver)
            why = spec.rejects(sc.problem) if spec is not None else None
            if why:
                raise ProblemError("solver", solver, f"cannot run scenario {sc.label}: {why}")
            specs.append(EpisodeSpec(source, solver, quality, episode_id(sc, solver, version())))
    return specs


def _identity(spec: EpisodeSpec, sc: Scenario) -> dict[str, Any]:
    p = sc.problem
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


def failed_row(spec: EpisodeSpec, status: Status, message: str, sc: Scenario | None = None) -> Result:
    """The result of an episode that produced none: ``crashed`` or ``timeout``, with why."""
    sc = sc if sc is not None else spec.scenario
    row = _identity(spec, sc) | {"status": str(status), "failed": status.failed, "termination": str(status),
                                 "message": message}
    return row | attribute(sc.reference_outcome, row), []


def run_one(spec: EpisodeSpec) -> Result:
    """Run one episode; any exception becomes a ``crashed`` row with its message."""
    sc = spec.scenario  # made once (a generated scenario is made here, in the worker)
    ident = _identity(spec, sc)
    t0 = time.perf_counter()
    try:
        backend = registry.create(spec.solver, sc.profile, sc.warm_start)
        episode = run_episode(sc, spec.solver, backend, spec.quality)
    except Exception as exc:  # a crashing backend is a result, not the end of the run
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" at {last[0].filename}:{last[0].lineno}" if last else ""
        return failed_row(spec, Status.CRASHED, f"{type(exc).__name__}: {exc}{where}", sc)
    steps = [ident_step | row for row in episode.steps
             for ident_step in [{k: ident[k] for k in ("episode_id", "scenario", "variant", "solver")}]]
    wall = {"wall_time_s": time.perf_counter() - t0}
    row = ident | episode.summary | wall | {"message": ""}
    return row | attribute(sc.reference_outcome, row), steps
