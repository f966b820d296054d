"""One episode as a unit of work: what to run, how it runs, and the row it becomes.

The one place where a backend's exception becomes a result row (``run_one``). The pool and
the runner both build on this module; it imports neither.
"""

from __future__ import annotations

import time
import traceback
from array import array
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any, Protocol, overload

import numpy as np

from mpcbench.bench.define.scenarios import Scenario, episode_id
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.judge.attribution import REFERENCE_PROFILE, REFERENCE_SOLVER, attribute, outcome
from mpcbench.bench.record.ids import CHUNK, Ids, id_strings, id_values
from mpcbench.bench.record.meta import version
from mpcbench.bench.record.schema import EPISODE, STEP, unstorable
from mpcbench.bench.record.status import Status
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
    def id(self) -> str:
        """Stable episode id (hash of the configuration and mpcbench version), computed once."""
        return self._id if self._id is not None else self.id_of(self.scenario)

    def id_of(self, sc: Scenario) -> str:
        """The id, worked out from ``sc`` (this spec's scenario, made) when not known: not made again."""
        if self._id is None:
            self._id = episode_id(sc, self.solver, version())
        return self._id

    def __repr__(self) -> str:
        return f"EpisodeSpec({self.label!r}, {self.solver!r}, {self.quality!r})"


class Specs(Sequence[EpisodeSpec]):
    """A grid's episodes, held compactly: its sources once, and per episode its id, source and pair.

    ``source[k]`` indexes ``sources`` and ``pair[k]`` the (backend, quality) ``pairs`` of
    episode ``k``: 8 + 4 + 2 bytes an episode (14 MB at 10^6), a subset (what a resume finds
    still to run, a slice) the same. An ``EpisodeSpec`` is made when one is asked for
    (indexing, iterating). ``sources`` may itself be lazy (``grid.Sources``: a generator's
    draws are made on demand).
    """

    __slots__ = ("ids", "pair", "pairs", "source", "sources")

    def __init__(self, sources: Sequence[Scenario | Recipe], pairs: tuple[tuple[str, str], ...], ids: Ids,
                 source: np.ndarray, pair: np.ndarray) -> None:
        if not len(ids) == len(source) == len(pair):
            raise ValueError(f"{len(ids)} ids for {len(source)} sources and {len(pair)} pairs")
        self.sources, self.pairs, self.ids = sources, pairs, ids
        self.source, self.pair = source.astype(np.int32, copy=False), pair.astype(np.int16, copy=False)

    @classmethod
    def of(cls, specs: Sequence[EpisodeSpec]) -> Specs:
        """Any sequence of specs as ``Specs`` (itself when it is one)."""
        if isinstance(specs, Specs):
            return specs
        pairs: dict[tuple[str, str], int] = {}
        pair = [pairs.setdefault((s.solver, s.quality), len(pairs)) for s in specs]
        return cls([s.source for s in specs], tuple(pairs), id_values([s.id for s in specs]),
                   np.arange(len(specs)), np.array(pair, dtype=np.int16))

    def __len__(self) -> int:
        return len(self.ids)

    @overload
    def __getitem__(self, k: int) -> EpisodeSpec: ...
    @overload
    def __getitem__(self, k: slice) -> Specs: ...
    def __getitem__(self, k: int | slice) -> EpisodeSpec | Specs:
        if isinstance(k, slice):
            return self.at(np.arange(len(self))[k])
        k = int(k) + (len(self) if int(k) < 0 else 0)
        if not 0 <= k < len(self):
            raise IndexError(f"episode {k} of {len(self)}")
        solver, quality = self.pairs[int(self.pair[k])]
        return EpisodeSpec(self.sources[int(self.source[k])], solver, quality, id_strings(self.ids[k:k + 1])[0])

    def __iter__(self) -> Iterator[EpisodeSpec]:
        for start in range(0, len(self), CHUNK):  # a chunk of plain values at a time: fast, and small
            stop = min(start + CHUNK, len(self))
            for at, p, eid in zip(self.source[start:stop].tolist(), self.pair[start:stop].tolist(),
                                  id_strings(self.ids[start:stop]), strict=True):
                solver, quality = self.pairs[p]
                yield EpisodeSpec(self.sources[at], solver, quality, eid)

    def __add__(self, other: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
        return [*self, *other]

    def __radd__(self, other: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
        return [*other, *self]

    def __repr__(self) -> str:
        return f"Specs({len(self)} episodes)"

    def at(self, keep: np.ndarray) -> Specs:
        """The episodes at positions ``keep`` of this sequence, in that order."""
        keep = np.asarray(keep, dtype=np.int64)
        return Specs(self.sources, self.pairs, self.ids[keep], self.source[keep], self.pair[keep])

    def where(self, keep: np.ndarray) -> Specs:
        """The episodes ``keep`` (a boolean mask) selects, in order."""
        return self.at(np.flatnonzero(keep))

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
        found, first = np.unique(self.pair, return_index=True)
        return list(dict.fromkeys(self.pairs[i][0] for i in found[np.argsort(first)].tolist()))


def expand(scenarios: Sequence[Scenario | Recipe], solvers: list[str] | None,
           quality: str = "sample") -> Specs:
    """Cartesian product of scenarios and backends (each scenario's own list when ``None``).

    A pair whose backend lacks a feature the scenario uses is refused here, in one line,
    before anything runs. A ``Recipe`` (a generated scenario) is made once here, to check it
    and to give each of its episodes its id; the specs keep only the sources (``Specs``).
    """
    sources = scenarios if isinstance(scenarios, Sequence) else list(scenarios)
    pairs: dict[tuple[str, str], int] = {}
    ids, source, pair = array("Q"), array("i"), array("h")  # 14 bytes an episode, as they are made
    for k, src in enumerate(sources):
        sc = made(src)
        for solver in solvers if solvers is not None else list(sc.solvers):
            if registry.spec_of(solver) is None:
                registry.check_name(solver)  # loads plugins; an unknown name is refused in one line
            spec = registry.spec_of(solver)
            why = spec.rejects(sc.problem, sc.track is not None) if spec is not None else None
            if why:
                raise ProblemError("solver", solver, f"cannot run scenario {sc.label}: {why}")
            ids.append(int(episode_id(sc, solver, version()), 16))  # the number its hex digits spell
            source.append(k)
            pair.append(pairs.setdefault((solver, quality), len(pairs)))
    return Specs(sources, tuple(pairs), np.frombuffer(ids, np.uint64).copy(), np.frombuffer(source, np.int32),
                 np.frombuffer(pair, np.int16))


def _identity(spec: EpisodeSpec, sc: Scenario) -> dict[str, Any]:
    p = sc.problem
    return {
        "episode_id": spec.id_of(sc),
        "config_key": episode_id(sc, spec.solver, None),
        "scenario": sc.name,
        "variant": sc.variant,
        "solver": spec.solver,
        "figure": sc.figure,
        "horizon": p.horizon,
        "nx": p.dynamics.nx,
        "integrator": p.integrator,
        "dt": p.dt,
        "plant": sc.plant,
        "seed": sc.seed,
        "profile": sc.profile,
        "warm_start": sc.warm_start,
        "knob": sc.knob,
        "knob_value": sc.knob_value if sc.knob else float("nan"),
        "budget_ms": sc.budget_ms if sc.budget_ms is not None else float("nan"),
        "cpu_factor": sc.cpu_factor,
        "on_overrun": sc.on_overrun if sc.budget_ms is not None else "",
        "track": sc.track.kind if sc.track is not None else "",
    }


Result = tuple[dict[str, Any], list[dict[str, Any]]]  # summary row, step rows


def failed_row(spec: EpisodeSpec, status: Status, message: str, sc: Scenario | None = None) -> Result:
    """The result of an episode that produced none: ``crashed`` or ``timeout``, with why."""
    sc = sc if sc is not None else spec.scenario
    row = _failed(_identity(spec, sc), status, message)
    return row | attribute(sc.reference_outcome, row), []


def _failed(ident: dict[str, Any], status: Status, message: str) -> dict[str, Any]:
    """The summary row of an episode that gave no usable result."""
    return ident | {"status": str(status), "failed": status.failed, "termination": str(status), "message": message}


def run_stages(spec: EpisodeSpec) -> Iterator[Any]:
    """One episode in two stages: its result, not yet judged, then its reference's outcome.

    The pool gives each stage a deadline of its own, so that the reference closed loop (run
    here, off the episode's clock) never costs the episode its result: a reference that is
    killed at its deadline, or dies, is recorded as such (``reference_lost``) and the episode
    keeps its row. ``judged`` makes the two into the episode's result. Any exception in the
    episode becomes a ``crashed`` row with its message.
    """
    sc = spec.scenario  # made once (a generated scenario is made here, in the worker)
    ident = _identity(spec, sc)
    t0 = time.perf_counter()
    try:
        backend = registry.create(spec.solver, sc.profile, sc.warm_start, sc.native_budget_s)
        instrument = spec.solver in registry.INSTRUMENTS  # it solves nothing: no plan quality to measure
        episode = run_episode(sc, spec.solver, backend, "off" if instrument else spec.quality)
    except Exception as exc:  # a crashing backend is a result, not the end of the run
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" at {last[0].filename}:{last[0].lineno}" if last else ""
        row = _failed(ident, Status.CRASHED, f"{type(exc).__name__}: {exc}{where}")
        yield row, []
        yield reference_of(spec, sc, row)
        return
    steps = [ident_step | row for row in episode.steps
             for ident_step in [{k: ident[k] for k in ("episode_id", "scenario", "variant", "solver")}]]
    wall = {"wall_time_s": time.perf_counter() - t0}
    row = ident | episode.summary | wall | {"message": ""}
    why = next((w for s in steps if (w := unstorable(s, STEP))), "") or unstorable(row, EPISODE)
    if why:  # found here, not when the parent writes the batch (which would lose the batch, and every resume)
        row, steps = _failed(ident, Status.CRASHED, f"a value no table can hold: {why}"), []
    yield row, steps
    yield reference_of(spec, sc, row)


def judged(result: Result, reference: dict[str, Any]) -> Result:
    """An episode's result (``run_stages``' first stage) judged beside its reference's outcome."""
    row, steps = result
    why = str(reference.get("message") or "")  # a reference that gave no outcome says why
    if why and not row.get("message"):
        row = row | {"message": why}
    return row | attribute(reference, row), steps


def reference_lost(status: Status, why: str) -> dict[str, Any]:
    """The outcome recorded for a reference closed loop that gave none (killed at its deadline, or dead)."""
    return {"status": str(status), "termination": str(status), "message": f"reference: {why}"}


def run_one(spec: EpisodeSpec) -> Result:
    """Run one episode and judge it, in this process (``run_stages`` without deadlines)."""
    first, reference = run_stages(spec)
    return judged(first, reference)


_REFERENCES: OrderedDict[str, dict[str, Any]] = OrderedDict()  # per worker: reference outcomes by scenario


def reference_of(spec: EpisodeSpec, sc: Scenario, row: dict[str, Any]) -> dict[str, Any]:
    """The reference closed loop's outcome on ``sc``: carried (certified), the episode itself, or run now.

    Run in the worker after the episode, off its clock, once per scenario and worker; none under
    ``--quality off`` (nothing is judged then) or for an instrument (``null``: it solves nothing).
    A reference that raises is recorded as ``crashed``.
    """
    if sc.reference:
        return sc.reference_outcome
    if spec.quality == "off" or spec.solver in registry.INSTRUMENTS:  # nothing is judged, or nothing solved
        return {}
    ref = sc.nominal().with_(profile=REFERENCE_PROFILE, warm_start="shifted")  # the same noise and plant
    if spec.solver == REFERENCE_SOLVER and ref == sc:
        return outcome(row)
    key = episode_id(ref, REFERENCE_SOLVER, None)
    if key in _REFERENCES:
        _REFERENCES.move_to_end(key)
        return _REFERENCES[key]
    try:
        backend = registry.create(REFERENCE_SOLVER, ref.profile, ref.warm_start)
        found = outcome(run_episode(ref, REFERENCE_SOLVER, backend, "off").summary)
    except Exception as exc:  # the reference failing is a result too
        found = reference_lost(Status.CRASHED, f"{type(exc).__name__}: {exc}")
    _REFERENCES[key] = found
    while len(_REFERENCES) > 256:
        _REFERENCES.popitem(last=False)
    return found
