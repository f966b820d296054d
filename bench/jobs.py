"""One episode as a unit of work: what to run, how it runs, and the row it becomes.

The one place where a backend's exception becomes a result row (``run_one``). The pool and
the runner both build on this module; it imports neither.
"""

from __future__ import annotations

import time
import traceback
from array import array
from collections.abc import Iterator, Sequence
from typing import Any, Protocol, overload

import numpy as np

from mpcbench.bench.attribution import attribute
from mpcbench.bench.episode import run_episode
from mpcbench.bench.ids import CHUNK, Ids, id_values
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


class Specs(Sequence[EpisodeSpec]):
    """A grid's episodes, held compactly: its sources once, and per episode three array entries.

    Episode ``k`` is source ``at[k]`` run by ``pairs[pair[k]]`` (a backend and a quality), with
    id ``ids[k]``: 28 bytes an episode, against about 220 for an ``EpisodeSpec`` and its
    recipe, so that the parent of a grid of a million holds 28 MB for it. An ``EpisodeSpec`` is
    made when one is asked for (indexing, iterating), and dropped when its user drops it.
    ``sources`` may itself be lazy (``grid.Sources``: a generator's draws are made on demand).
    """

    __slots__ = ("_at", "_pair", "ids", "pairs", "sources")

    def __init__(self, sources: Sequence[Scenario | Recipe], at: np.ndarray, pair: np.ndarray,
                 pairs: tuple[tuple[str, str], ...], ids: Ids) -> None:
        self.sources, self._at, self._pair, self.pairs, self.ids = sources, at, pair, pairs, ids

    @classmethod
    def of(cls, specs: Sequence[EpisodeSpec]) -> Specs:
        """Any sequence of specs as ``Specs`` (itself when it is one)."""
        if isinstance(specs, Specs):
            return specs
        pairs: dict[tuple[str, str], int] = {}
        pair = [pairs.setdefault((s.solver, s.quality), len(pairs)) for s in specs]
        return cls([s.source for s in specs], np.arange(len(specs), dtype=np.int64),
                   np.array(pair, dtype=np.int32), tuple(pairs), id_values([s.id for s in specs]))

    def __len__(self) -> int:
        return len(self.ids)

    @overload
    def __getitem__(self, k: int) -> EpisodeSpec: ...
    @overload
    def __getitem__(self, k: slice) -> Specs: ...
    def __getitem__(self, k: int | slice) -> EpisodeSpec | Specs:
        if isinstance(k, slice):
            return Specs(self.sources, self._at[k], self._pair[k], self.pairs, self.ids[k])
        solver, quality = self.pairs[int(self._pair[k])]
        return EpisodeSpec(self.sources[int(self._at[k])], solver, quality, self.ids[k].decode())

    def __iter__(self) -> Iterator[EpisodeSpec]:
        for start in range(0, len(self), CHUNK):  # a chunk of plain values at a time: fast, and small
            stop = start + CHUNK
            for at, pair, eid in zip(self._at[start:stop].tolist(), self._pair[start:stop].tolist(),
                                     self.ids[start:stop].tolist(), strict=True):
                solver, quality = self.pairs[pair]
                yield EpisodeSpec(self.sources[at], solver, quality, eid.decode())

    def __add__(self, other: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
        return [*self, *other]

    def __radd__(self, other: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
        return [*other, *self]

    def __repr__(self) -> str:
        return f"Specs({len(self)} episodes)"

    def where(self, keep: np.ndarray) -> Specs:
        """The episodes ``keep`` (a boolean mask) selects, in order."""
        return Specs(self.sources, self._at[keep], self._pair[keep], self.pairs, self.ids[keep])

    def representatives(self) -> Iterator[Scenario | Recipe]:
        """One source of each kind (``grid.Sources.representatives``: a generator's first draws), or all."""
        some = getattr(self.sources, "representatives", None)
        return some() if callable(some) else iter(self.sources)

    @property
    def studies(self) -> list[str]:
        """The side studies the sources carry, in the order they first appear."""
        return list(dict.fromkeys(name for source in self.representatives() for name in source.studies))

    @property
    def solvers(self) -> list[str]:
        """The backends the episodes use, in the order they first appear."""
        used, first = np.unique(self._pair, return_index=True)
        return list(dict.fromkeys(self.pairs[int(i)][0] for i in used[np.argsort(first)]))


def expand(scenarios: Sequence[Scenario | Recipe], solvers: list[str] | None,
           quality: str = "sample") -> Specs:
    """Cartesian product of scenarios and backends (each scenario's own list when ``None``).

    A pair whose backend lacks a feature the scenario uses is refused here, in one line,
    before anything runs. A ``Recipe`` (a generated scenario) is made once here, to check it
    and to give each of its episodes its id; the specs keep only the sources (``Specs``).
    """
    sources = scenarios if isinstance(scenarios, Sequence) else list(scenarios)
    pairs: dict[tuple[str, str], int] = {}
    at, pair = array("q"), array("i")
    ids: list[Ids] = []
    chunk: list[str] = []
    for k, source in enumerate(sources):
        sc = made(source)
        for solver in solvers if solvers is not None else list(sc.solvers):
            if registry.spec_of(solver) is None:
                registry.check_name(solver)  # loads plugins; an unknown name is refused in one line
            spec = registry.spec_of(solver)
            why = spec.rejects(sc.problem) if spec is not None else None
            if why:
                raise ProblemError("solver", solver, f"cannot run scenario {sc.label}: {why}")
            at.append(k)
            pair.append(pairs.setdefault((solver, quality), len(pairs)))
            chunk.append(episode_id(sc, solver, version()))
            if len(chunk) >= CHUNK:
                ids.append(id_values(chunk))
                chunk = []
    ids.append(id_values(chunk))
    return Specs(sources, np.frombuffer(at, dtype=np.int64) if at else np.zeros(0, np.int64),
                 np.frombuffer(pair, dtype=np.int32) if pair else np.zeros(0, np.int32), tuple(pairs),
                 np.concatenate(ids) if len(ids) > 1 else ids[0])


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
