"""Certified scenarios: a generated scenario enters a grid only once the reference has solved it.

(``reference = true`` without ``certify`` runs the same reference on the first ``count`` draws
and keeps them all, so that a grid's failures are attributed to the solver or the formulation.)

The reference controller is ``REFERENCE_SOLVER`` under the ``high-accuracy`` profile on the
scenario's own problem (the well-posed formulation gives it a horizon that crosses the map),
run in the worker pool off the clock (no plan-quality measurement). A draw is certified when
its episode ends ``converged``: within tol of the goal, collision-free, within max_steps.

Certification draws ``i = 0, 1, 2, ...`` and keeps the first ``count`` certified draws (per
sweep value), so it is deterministic for a seed whatever the number of workers: the set of
certified indices, the number of rejected draws before the last one kept, and each reference
outcome. A run records them in its folder (``certified.json``, written once the folder is
known to take the run); ``--resume`` reads them back instead of certifying again.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpcbench.bench.define.generators import GeneratorError, Plan
from mpcbench.bench.define.scenarios import Scenario
from mpcbench.bench.execute.jobs import EpisodeSpec, Result
from mpcbench.bench.judge.attribution import OUTCOME, REFERENCE_PROFILE, REFERENCE_SOLVER, outcome
from mpcbench.bench.record.meta import version
from mpcbench.bench.record.status import Status

FILE = "certified.json"
RunBatch = Callable[[list[EpisodeSpec], Callable[[Result], None]], None]


@dataclass
class Certification:
    """What certifying one generator found (per sweep value), as ``certified.json`` keeps it."""

    key: str
    name: str
    kind: str
    count: int
    certify: bool
    values: list[dict[str, Any]] = field(default_factory=list)  # per sweep value: value, kept, rejected, ...

    @property
    def drawn(self) -> int:
        """Draws looked at, over every sweep value."""
        return sum(v["drawn"] for v in self.values)

    @property
    def kept(self) -> int:
        """Scenarios kept, over every sweep value."""
        return sum(len(v["kept"]) for v in self.values)

    @property
    def rejected(self) -> int:
        """Draws the reference did not solve, before the last one kept."""
        return sum(v["rejected"] for v in self.values)


def key(plan: Plan) -> str:
    """Identity of a certification: the generator's parameters, the reference and the mpcbench version."""
    blob = json.dumps({"kind": plan.kind, "name": plan.name, "params": plan.params, "reference": REFERENCE_SOLVER,
                       "profile": REFERENCE_PROFILE, "version": version()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def reference_spec(sc: Scenario) -> EpisodeSpec:
    """The reference episode of ``sc``: its own problem, the reference backend, high accuracy, no quality."""
    ref = sc.nominal().with_(profile=REFERENCE_PROFILE, warm_start="shifted")  # no budget; same noise, plant
    return EpisodeSpec(ref, REFERENCE_SOLVER, "off")


def attach(sc: Scenario, ref: dict[str, Any]) -> Scenario:
    """``sc`` carrying its reference outcome."""
    return sc.with_(reference=tuple(sorted(ref.items())))


def _references(batch: list[tuple[int, Scenario]], run_batch: RunBatch,
                tick: Callable[[dict[str, Any]], None] | None = None) -> dict[int, dict[str, Any]]:
    """The reference's outcome on each draw of ``batch`` (draw index, scenario); ``tick`` sees each as it comes."""
    specs = [reference_spec(sc) for _, sc in batch]
    index = {spec.scenario.label: i for (i, _), spec in zip(batch, specs, strict=True)}
    found: dict[int, dict[str, Any]] = {}

    def on_result(result: Result) -> None:
        row = result[0]
        label = f"{row['scenario']}[{row['variant']}]" if row.get("variant") else str(row["scenario"])
        found[index[label]] = outcome(row)
        if tick is not None:
            tick(found[index[label]])

    run_batch(specs, on_result)
    return found


class _Lines:
    """Progress of a certification: a line every 10 % of the draws or every 30 s."""

    def __init__(self, what: str, say: Callable[[str], None] | None) -> None:
        self.what, self.say = what, say
        self.drawn = self.solved = 0
        self.total = 1
        self._last = time.monotonic()
        self._next = 0

    def batch(self, size: int) -> None:
        self.total = self.drawn + size
        self._next = self.drawn + max(1, size // 10)

    def __call__(self, ref: dict[str, Any]) -> None:
        self.drawn += 1
        self.solved += ref["status"] == Status.CONVERGED
        now = time.monotonic()
        if self.say is not None and (self.drawn >= self._next or now - self._last >= 30.0
                                     or self.drawn == self.total):
            self.say(f"{self.what}: {self.solved} of {self.drawn} drawn solved by the reference")
            self._last, self._next = now, self.drawn + max(1, (self.total - self.drawn) // 10 or 1)


def certify(plan: Plan, run_batch: RunBatch, jobs: int = 1, say: Callable[[str], None] | None = None
            ) -> tuple[list[Scenario], Certification]:
    """The first ``count`` draws (per sweep value) the reference solves, and what certifying found.

    ``run_batch(specs, on_result)`` runs reference episodes (the worker pool); draws go to it
    in batches of what is still missing over the share solved so far, plus 10 % and a draw
    per worker (the draws past the last one kept are not counted as rejected). Raises ``GeneratorError`` when
    ``max_draws`` draws do not give ``count`` certified scenarios. Without ``certify`` (a
    generator with ``reference = true``) every draw is kept.
    """
    knob, values = plan.sweep
    record = Certification(key(plan), plan.name, plan.kind, plan.count, plan.certify)
    kept: list[Scenario] = []
    for value in values:
        at = f" at {knob} = {value}" if knob else ""
        lines = _Lines(f"{'certifying' if plan.certify else 'reference for'} {plan.name}{at} "
                       f"({plan.count} wanted)", say)
        found: dict[int, dict[str, Any]] = {}
        good: list[int] = []
        nxt = 0
        while len(good) < plan.count and nxt < plan.max_draws:
            missing = plan.count - len(good)
            rate = len(good) / len(found) if found else 1.0  # draws the reference solved so far
            wanted = math.ceil(missing / max(rate, 0.05) * 1.1) + jobs if plan.certify else missing
            size = min(plan.max_draws - nxt, wanted)
            lines.batch(size)
            found |= _references([(i, plan.draw(i, value)) for i in range(nxt, nxt + size)], run_batch, lines)
            nxt += size
            good = sorted(i for i, ref in found.items() if ref["status"] == Status.CONVERGED or not plan.certify)
        if len(good) < plan.count:
            raise GeneratorError(f"certify: {plan.name}{at}: only {len(good)} of {plan.count} scenarios solved by "
                                 f"the reference in {nxt} draws; raise max_draws or make the generator easier")
        chosen = good[: plan.count]
        last = chosen[-1]
        record.values.append({"value": value, "kept": chosen, "drawn": last + 1,
                              "rejected": last + 1 - len(chosen),
                              "references": {str(i): found[i] for i in chosen}})
        kept += [attach(plan.draw(i, value), found[i]) for i in chosen]
    return kept, record


def restore(plan: Plan, held: dict[str, Any]) -> tuple[list[Scenario], Certification] | None:
    """The certified scenarios a run folder's ``certified.json`` entry holds, or ``None`` if it does not fit.

    ``None`` too for an entry damaged in any way (the file is the run's own, but a disk or a
    hand may have changed it): the plan is then certified again.
    """
    _, values = plan.sweep
    entries = held.get("values") if isinstance(held, dict) else None
    if not isinstance(entries, list) or len(entries) != len(values):
        return None
    record = Certification(key(plan), plan.name, plan.kind, plan.count, plan.certify, entries)
    kept: list[Scenario] = []
    try:
        for value, entry in zip(values, entries, strict=True):
            if entry["value"] != value or len(entry["kept"]) != plan.count:
                return None
            for i in entry["kept"]:
                ref = entry["references"][str(i)]
                drawn = isinstance(i, int) and not isinstance(i, bool) and 0 <= i < plan.max_draws
                if not drawn or not _outcome(ref):
                    return None
                kept.append(attach(plan.draw(i, value), dict(ref)))
    except Exception:  # a damaged entry, however damaged: certified again
        return None
    return kept, record


def _outcome(ref: Any) -> bool:
    """Whether ``ref`` is a reference outcome as ``attribution.outcome`` makes them (the kinds its fields have)."""
    if not isinstance(ref, dict) or not isinstance(ref.get("status"), str) or ref["status"] not in set(Status):
        return False
    if not isinstance(ref.get("termination", ""), str):
        return False
    numbers = [ref.get(k) for k in OUTCOME if k not in ("status", "termination")]
    return all(v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in numbers)


def read(out: Path) -> dict[str, Any]:
    """The certifications a run folder holds, by key (empty when there are none or it is unreadable)."""
    try:
        held = json.loads((out / FILE).read_text())
    except (OSError, ValueError):
        return {}
    return held if isinstance(held, dict) else {}


def as_json(records: list[Certification]) -> dict[str, Any]:
    """``certified.json``'s content."""
    return {r.key: {"name": r.name, "kind": r.kind, "count": r.count, "certify": r.certify, "values": r.values}
            for r in records}


def resolve(plans: list[Plan], out: Path | None, run_batch: RunBatch, jobs: int = 1,
            quiet: bool = False) -> tuple[list[Scenario], list[Certification]]:
    """Every plan's certified scenarios: read back from ``out`` where they are held, else certified now."""
    held = read(out) if out is not None else {}
    say = None if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    scenarios: list[Scenario] = []
    records: list[Certification] = []
    for plan in plans:
        restored = restore(plan, held[key(plan)]) if key(plan) in held else None
        kept, record = restored if restored is not None else certify(plan, run_batch, jobs, say)
        scenarios += kept
        records.append(record)
    return scenarios, records
