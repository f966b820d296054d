"""Scenario grids from TOML files: strict keys, every error names the file, field and value.

Schema::

    solvers = ["ipopt-ms"]          # optional: default backends for every scenario
    scenarios = ["fig7", "mehrez"]  # optional: built-in scenarios or sets by name

    [[scenario]]                    # any number of own scenarios
    name = "my-case"
    base = "fig7"                   # optional: start from a built-in or an earlier scenario
    replace = false                 # true: a built-in of the same name is replaced by this one
    goal = [1.0, 1.0, 0.0]          # any OcpProblem field (horizon, dt, integrator, Q, R,
    horizon = 20                    # terminal_weight, u_min, u_max, state_min, state_max,
    obstacles = [{x = 0.5, y = 0.5, radius = 0.1}]   # robot_radius, goal, u_ref, model)
    start = [0.0, 0.0, 0.0]         # and any Scenario field (start, plant, max_steps, tol,
                                    # stuck_window, stuck_tol, solvers, description, studies)
    [scenario.grid]                 # optional axes: one variant per combination
    horizon = [10, 20]
    integrator = ["euler", "rk4"]

    [[generator]]                   # seeded scenarios: random-poses, obstacle-field, trap,
    kind = "obstacle-field"         # narrow-gap (``mpcbench scenarios`` lists the parameters)
    name = "field"
    count = 100
    seed = 7

    [grid]                          # axes over every scenario above (cartesian product)
    horizon = [15, 30]
    repeats = 2                     # each combination this many times (variant ``rep=k``)
"""

from __future__ import annotations

import bisect
import itertools
import stat
import tomllib
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar, overload

from mpcbench.bench.define import tracks
from mpcbench.bench.define.generators import GeneratorError, Plan, plan
from mpcbench.bench.define.scenarios import BUDGET_KEYS, Scenario, builtin, builtin_names, check_studies
from mpcbench.solvers.problem import OcpProblem, ProblemError, shown

PROBLEM_KEYS = {f.name for f in fields(OcpProblem)}
SCENARIO_KEYS = {f.name for f in fields(Scenario)} - {"problem", "name", "variant", "assumptions",
                                                      "figure", "knob", "knob_value", "reference"}
ENTRY_KEYS = PROBLEM_KEYS | SCENARIO_KEYS | {"name", "base", "grid", "assumptions", "replace"}
TOP_KEYS = {"solvers", "scenarios", "scenario", "generator", "grid"}


MAX_EPISODES = 100_000  # the default limit on a grid's size (--max-episodes)


class GridError(ValueError):
    """A grid file that cannot be used; the message names the file, field and value."""


@dataclass
class Grid:
    """Scenarios to run and, optionally, the backends for all of them.

    ``pending``: generators whose scenarios need the reference first (``certify`` or
    ``reference``; ``bench/execute/certify.py`` resolves them in the worker pool), each scenario then
    repeated ``repeats`` times.
    """

    scenarios: Sources
    solvers: list[str] | None = None
    pending: list[Plan] = field(default_factory=list)
    repeats: int = 1
    budgets: list[dict[str, Any]] = field(default_factory=lambda: [{}])  # the budget axes of ``[grid]``

    def with_certified(self, scenarios: list[Scenario]) -> Sources:
        """Every scenario: those read from the file and the resolved ``pending`` ones, at each budget, repeated."""
        combos = [b | {"_rep": r} for b in self.budgets for r in range(1, self.repeats + 1)] if self.repeats > 1 \
            else self.budgets
        return self.scenarios + [v for sc in scenarios for v in _vary("grid", sc, combos)]


def _names(where: str, key: str, value: Any) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise GridError(f"{where}: {key} = {value!r}: expected a list of names")
    return value


def _unknown(where: str, keys: set[str], known: set[str]) -> None:
    extra = sorted(keys - known)
    if extra:
        raise GridError(f"{where}: unknown key {extra[0]!r}; known: {', '.join(sorted(known))}")


def _size(where: str, axes: Any, known: set[str]) -> int:
    """How many combinations the axes make, checked but not expanded."""
    if not isinstance(axes, dict):
        raise GridError(f"{where}: grid = {shown(axes)}: expected a table of lists")
    _unknown(f"{where} grid", set(axes), known)
    size = 1
    for key, values in axes.items():
        if not isinstance(values, list) or not values:
            raise GridError(f"{where}: grid.{key} = {shown(values)}: expected a non-empty list")
        size *= len(values)
    return size


def _axes(where: str, axes: Any, known: set[str]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, as dicts (one empty dict without axes)."""
    _size(where, axes, known)
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(axes[k] for k in keys))]


def _combo_variant(variant: str, combo: dict[str, Any]) -> str:
    """The variant of a scenario varied by ``combo``: ``variant,key=value,...`` (``_rep`` reads ``rep``)."""
    label = ",".join(f"{k.lstrip('_')}={v}" for k, v in combo.items())
    return f"{variant},{label}" if variant else label


def _vary_one(where: str, scenario: Scenario, combo: dict[str, Any]) -> Scenario:
    changes = {k: v for k, v in combo.items() if not k.startswith("_")}
    try:
        return scenario.with_(variant=_combo_variant(scenario.variant, combo), **changes)
    except (ProblemError, TypeError) as exc:
        raise GridError(f"{where} {scenario.label!r}: {exc}") from None


@dataclass(frozen=True, slots=True)
class Draw:
    """A generated scenario made only when it is needed: draw ``i`` of ``plan`` at ``value``, then ``combos``.

    A grid of a million generated scenarios holds these (about 150 bytes each, the plan
    shared) instead of the scenarios (about 1 KB each); ``make`` builds the scenario, the
    same every time, and its name, label, backends and studies are known without it.
    ``where`` names the generator in an error; each of ``combos`` is ``(where, combo)`` as
    ``[grid]`` or the command line varies it.
    """

    plan: Plan
    i: int
    value: Any
    where: str
    combos: tuple[tuple[str, dict[str, Any]], ...] = ()

    @property
    def name(self) -> str:
        """The generator's name, as the scenario's."""
        return self.plan.name

    @property
    def label(self) -> str:
        """The scenario's label (``name[variant]``)."""
        variant = self.plan.variant(self.i, self.value)
        for _, combo in self.combos:
            variant = _combo_variant(variant, combo)
        return f"{self.name}[{variant}]"

    def _names(self, key: str) -> tuple[str, ...]:
        """A list field the combos may set, else the base's (a generator keeps the base's)."""
        found = getattr(self.plan.base, key)
        for _, combo in self.combos:
            found = combo.get(key, found)
        return tuple(found)

    @property
    def solvers(self) -> tuple[str, ...]:
        """The scenario's own backends."""
        return self._names("solvers")

    @property
    def studies(self) -> tuple[str, ...]:
        """The side studies the scenario carries."""
        return self._names("studies")

    def vary(self, where: str, combo: dict[str, Any], shared: dict[tuple[int, int], Any] | None = None) -> Draw:
        """The same draw, then varied by ``combo`` (checked when it is made).

        ``shared``: the combinations already made in this pass, so that the many draws varied
        alike share one tuple of them.
        """
        combos = (*self.combos, (where, combo))
        if shared is not None:
            combos = shared.setdefault((id(self.combos), id(combo)), combos)
        return Draw(self.plan, self.i, self.value, self.where, combos)

    def make(self) -> Scenario:
        """The scenario: drawn, then varied; a draw or a combination that fails names the file and field."""
        try:
            scenario = self.plan.draw(self.i, self.value)
        except GeneratorError as exc:
            raise GridError(f"{self.where}: {exc}") from None
        for where, combo in self.combos:
            scenario = _vary_one(where, scenario, combo)
        return scenario


Source = Scenario | Draw  # what a grid lists: a scenario, or a generated one to be made when needed
Combos = tuple[tuple[str, dict[str, Any]], ...]  # a draw's combinations, each (where, combo)
T = TypeVar("T")


class _Made(Sequence[T]):
    """A sequence whose items are made when asked for (``_item(k)``, ``0 <= k < len``), like a list's."""

    __slots__ = ()

    def _item(self, k: int) -> T:
        raise NotImplementedError

    @overload
    def __getitem__(self, k: int) -> T: ...
    @overload
    def __getitem__(self, k: slice) -> list[T]: ...
    def __getitem__(self, k: int | slice) -> T | list[T]:
        if isinstance(k, slice):
            return [self._item(j) for j in range(*k.indices(len(self)))]
        if not -len(self) <= k < len(self):
            raise IndexError(k)
        return self._item(k % len(self))


@dataclass(frozen=True)
class Draws(_Made[Draw]):
    """Every draw of a generator: ``count`` per sweep value, each under every one of ``combos``.

    Held as its plan and combinations, not as its draws: a million of them cost nothing until
    one is asked for (``draws[k]`` makes a ``Draw``, which makes no scenario). Draw ``k`` is
    the order in which the grid lists them: sweep value, then index, then combination.
    """

    plan: Plan
    where: str
    combos: tuple[Combos, ...] = ((),)

    def __len__(self) -> int:
        return len(self.plan.sweep[1]) * self.plan.count * len(self.combos)

    def _item(self, k: int) -> Draw:
        per_value = self.plan.count * len(self.combos)
        v, rest = divmod(k, per_value)
        i, c = divmod(rest, len(self.combos))
        return Draw(self.plan, i, self.plan.sweep[1][v], self.where, self.combos[c])

    def __iter__(self) -> Iterator[Draw]:
        for value in self.plan.sweep[1]:
            for i in range(self.plan.count):
                for combos in self.combos:
                    yield Draw(self.plan, i, value, self.where, combos)

    def vary(self, where: str, combos: list[dict[str, Any]]) -> Draws:
        """Every draw at every one of ``combos`` (checked when each is made)."""
        return Draws(self.plan, self.where, tuple((*c, (where, combo)) for c in self.combos for combo in combos))

    def firsts(self) -> list[Draw]:
        """Draw 0 at each sweep value and combination: one of each kind (backends, studies, variant's form)."""
        return [Draw(self.plan, 0, value, self.where, combos)
                for value in self.plan.sweep[1] for combos in self.combos]


class Sources(_Made[Source]):
    """What a grid lists, in order: runs of scenarios (lists) and of generated draws (``Draws``).

    A sequence like a list (``len``, index, iterate, ``+``), whose draws are made into ``Draw``
    recipes only when asked for, so that a grid of a million generated scenarios is held in a
    few objects.
    """

    __slots__ = ("_ends", "segments")

    def __init__(self, segments: Sequence[Sequence[Source]] = ()) -> None:
        self.segments: tuple[Sequence[Source], ...] = tuple(
            seg if isinstance(seg, Draws) else list(seg) for seg in segments if len(seg))
        self._ends = list(itertools.accumulate(len(seg) for seg in self.segments))

    @classmethod
    def of(cls, sources: Sequence[Source]) -> Sources:
        """``sources`` as ``Sources`` (itself when it is one)."""
        return sources if isinstance(sources, Sources) else cls([sources])

    def __len__(self) -> int:
        return self._ends[-1] if self._ends else 0

    def _item(self, k: int) -> Source:
        at = bisect.bisect_right(self._ends, k)
        return self.segments[at][k - (self._ends[at - 1] if at else 0)]

    def __iter__(self) -> Iterator[Source]:
        for seg in self.segments:
            yield from seg

    def __add__(self, other: Sequence[Source]) -> Sources:
        return Sources([*self.segments, *Sources.of(other).segments])

    def __radd__(self, other: Sequence[Source]) -> Sources:
        return Sources([*Sources.of(other).segments, *self.segments])

    def __repr__(self) -> str:
        return f"Sources({len(self)} scenarios in {len(self.segments)} runs)"

    def representatives(self) -> Iterator[Source]:
        """One source of each kind: every listed scenario, and each generator's first draws.

        What a source's backends, studies and name depend on is the same for every draw of a
        generator at one sweep value and combination, so these say them for all.
        """
        for seg in self.segments:
            yield from (seg.firsts() if isinstance(seg, Draws) else seg)


def _vary(where: str, scenario: Source, combos: list[dict[str, Any]],
          shared: dict[tuple[int, int], Any] | None = None) -> list[Source]:
    if combos == [{}]:
        return [scenario]
    if isinstance(scenario, Draw):
        return [scenario.vary(where, combo, shared) for combo in combos]
    return [_vary_one(where, scenario, combo) for combo in combos]


def _vary_all(where: str, scenarios: Sequence[Source], combos: list[dict[str, Any]]) -> Sources:
    """Every scenario at every combination; a generator's first draws are made (``_first_made``)."""
    shared: dict[tuple[int, int], Any] = {}
    segments: list[Sequence[Source]] = []
    for seg in Sources.of(scenarios).segments:
        if combos == [{}]:
            segments.append(seg)
        elif isinstance(seg, Draws):
            segments.append(seg.vary(where, combos))
        else:
            segments.append([v for sc in seg for v in _vary(where, sc, combos, shared)])
    return _first_made(Sources(segments))


def vary(scenarios: Sequence[Source], axes: dict[str, list[Any]], where: str = "command line") -> Sources:
    """Every scenario at every combination of ``axes`` (scenario or problem fields), as variants.

    An axis the scenarios are varied along already (a grid's ``[scenario.grid] profile``) is
    refused: its label would name one value while the episode ran another.
    """
    for source in Sources.of(scenarios).representatives():
        variant = source.label.partition("[")[2].rstrip("]")
        taken = {part.split("=", 1)[0] for part in variant.split(",") if "=" in part}
        for key in axes:
            if key in taken:
                raise GridError(f"{where}: {key} = {axes[key]!r}: {source.label!r} is varied along {key} "
                                "already; give it in the grid or on the command line, not both")
    return _vary_all(where, scenarios, _axes(where, axes, PROBLEM_KEYS | SCENARIO_KEYS))


def _first_made(sources: Sources) -> Sources:
    """``sources``, once every generator's first draw is made at each sweep value and combination.

    So that a wrong parameter or axis value is named when the grid is read, not when its
    episodes are expanded (the other draws are made then).
    """
    for source in sources.representatives():
        if isinstance(source, Draw) and source.i == 0:
            source.make()
    return sources


def _twice(sources: Sources) -> str | None:
    """A label two of ``sources`` share, or ``None``.

    Linear in the listed scenarios, not in the draws: a generator's draws differ by index
    (``0000``, ``0001``, ...), so its labels repeat only when its first draws' do, or when
    another source has its name; only then are all its labels counted.
    """
    listed = [s for seg in sources.segments if not isinstance(seg, Draws) for s in seg]
    gens = [seg for seg in sources.segments if isinstance(seg, Draws)]
    names = Counter([s.name for s in listed] + [g.plan.name for g in gens])
    labels = Counter(s.label for s in listed)
    for g in gens:
        labels.update(d.label for d in (g if names[g.plan.name] > 1 else g.firsts()))
    dupes = sorted(x for x, n in labels.items() if n > 1)
    return dupes[0] if dupes else None


def _generator(where: str, entry: Any, max_count: int | None = None) -> Plan:
    if not isinstance(entry, dict):
        raise GridError(f"{where}: expected a [[generator]] table")
    kind, name = entry.get("kind"), entry.get("name", entry.get("kind"))
    if not isinstance(kind, str) or not isinstance(name, str):
        raise GridError(f"{where}: kind = {kind!r}: every generator needs a kind (and a name)")
    params = {k: v for k, v in entry.items() if k not in ("kind", "name")}
    try:
        return plan(kind, name, max_count=max_count, **params)
    except GeneratorError as exc:
        raise GridError(f"{where} {shown(name)}: {exc}") from None


def _base(where: str, base: Any, earlier: dict[str, Scenario]) -> Scenario:
    """The scenario ``base`` names: one defined earlier in the file, else a built-in."""
    if not isinstance(base, str):
        raise GridError(f"{where}: base = {shown(base)}: expected a scenario name")
    if base in earlier:
        return earlier[base]
    try:
        return builtin(base)[0]
    except ProblemError:
        known = [*earlier, *builtin_names()]
        raise GridError(f"{where}: base = {base!r}: no scenario of that name earlier in the file or built in; "
                        f"known: {', '.join(known)}") from None


def _scenario(where: str, entry: dict[str, Any], earlier: dict[str, Scenario],
              folder: Path | None = None) -> list[Source]:
    _unknown(where, set(entry), ENTRY_KEYS)
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise GridError(f"{where}: name = {name!r}: every scenario needs a name")
    where = f"{where} {shown(name)}"
    replace = entry.get("replace", False)
    if not isinstance(replace, bool):
        raise GridError(f"{where}: replace = {shown(replace)}: expected true or false")
    if name in builtin_names() and not replace:
        raise GridError(f"{where}: name = {name!r}: a built-in scenario has this name; choose another, or set "
                        "replace = true to run this one in its place")
    if name in earlier:
        raise GridError(f"{where}: name = {name!r}: defined twice in this file")
    settings = {k: v for k, v in entry.items() if k not in ("name", "base", "grid", "replace")}
    if "obstacles" in settings:
        obstacles = settings["obstacles"]
        if not isinstance(obstacles, list) or not all(isinstance(o, dict) for o in obstacles):
            raise GridError(f"{where}: obstacles = {obstacles!r}: expected a list of {{x, y, radius}}")
        for o in obstacles:
            _unknown(f"{where} obstacle", set(o), {"x", "y", "radius"})
            if set(o) != {"x", "y", "radius"}:
                raise GridError(f"{where}: obstacle {o!r}: needs x, y and radius")
    if "solvers" in settings:
        _names(where, "solvers", settings["solvers"])
    if "studies" in settings:
        try:
            check_studies(_names(where, "studies", settings["studies"]))
        except ValueError as exc:
            raise GridError(f"{where}: {exc}") from None
    for key in ("description", "plant", "integrator", "model"):
        if key in settings and not isinstance(settings[key], str):
            raise GridError(f"{where}: {key} = {settings[key]!r}: expected a string")
    base = _base(where, entry["base"], earlier) if "base" in entry else None
    try:
        if "track" in settings:  # a CSV track's file is read from the grid file's folder
            settings["track"] = tracks.parse(settings["track"], folder)
            settings.setdefault("start", None)  # a new track starts the robot on it
        if base is not None:
            scenario = base.with_(name=name, variant="", figure="", **settings)
        else:
            problem = OcpProblem(**{k: v for k, v in settings.items() if k in PROBLEM_KEYS})
            scenario = Scenario(name=name, problem=problem,
                                **{k: v for k, v in settings.items() if k not in PROBLEM_KEYS})
        earlier[name] = scenario
        return _vary(where, scenario, _axes(where, entry.get("grid", {}), PROBLEM_KEYS | SCENARIO_KEYS))
    except (ProblemError, TypeError) as exc:
        raise GridError(f"{where}: {exc}") from None


MAX_GRID_BYTES = 16 << 20  # a grid file is TOML a person wrote or a script made: 16 MiB is plenty


def _read(path: Path) -> dict[str, Any]:
    """The TOML of a regular file or a pipe of at most ``MAX_GRID_BYTES`` (a device, /dev/zero say: refused)."""
    try:
        mode = path.stat().st_mode
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
            raise GridError(f"{path}: not a file (a grid is a TOML file or a pipe)")
        with path.open("rb") as f:
            data = f.read(MAX_GRID_BYTES + 1)
        if len(data) > MAX_GRID_BYTES:
            raise GridError(f"{path}: larger than {MAX_GRID_BYTES >> 20} MiB; a grid file is TOML text")
        text = data.decode("utf-8")
    except OSError as exc:
        raise GridError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise GridError(f"{path}: not UTF-8 text (byte {exc.start}); a grid file is TOML") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path}: malformed TOML ({exc})") from None
    except RecursionError:
        raise GridError(f"{path}: malformed TOML (nested too deeply)") from None


def _count(path: Path, data: dict[str, Any], max_episodes: int) -> None:
    """Refuse a grid of more than ``max_episodes`` scenarios before expanding it."""
    where = str(path)
    total = 0
    for name in data.get("scenarios", []) if isinstance(data.get("scenarios", []), list) else []:
        try:
            total += len(builtin(str(name)))
        except ProblemError:
            total += 1  # reported when the list is read
    for entry in data.get("scenario", []) if isinstance(data.get("scenario", []), list) else []:
        if isinstance(entry, dict):
            total += _size(f"{where}: scenario {entry.get('name')!r}", entry.get("grid", {}),
                           PROBLEM_KEYS | SCENARIO_KEYS)
    for entry in data.get("generator", []) if isinstance(data.get("generator", []), list) else []:
        count = entry.get("count", 10) if isinstance(entry, dict) else 1
        sweep = entry.get("sweep", {}) if isinstance(entry, dict) else {}
        values = next(iter(sweep.values()), [None]) if isinstance(sweep, dict) and sweep else [None]
        per = count if isinstance(count, int) and not isinstance(count, bool) and count > 0 else 1
        total += per * (len(values) if isinstance(values, list) else 1)
    axes = dict(data.get("grid", {})) if isinstance(data.get("grid", {}), dict) else data["grid"]
    repeats = axes.pop("repeats", 1) if isinstance(axes, dict) else 1
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise GridError(f"{path}: grid.repeats = {repeats!r}: expected a positive integer")
    total *= _size(where, axes, PROBLEM_KEYS | SCENARIO_KEYS) * repeats
    if total > max_episodes:
        raise GridError(f"{path}: {total} scenarios, more than the {max_episodes} allowed "
                        "(raise --max-episodes to run it)")


def load(path: Path, max_episodes: int = MAX_EPISODES) -> Grid:
    """Read and validate a grid file of at most ``max_episodes`` scenarios."""
    data = _read(path)
    _unknown(str(path), set(data), TOP_KEYS)
    _count(path, data, max_episodes)
    solvers = _names(str(path), "solvers", data["solvers"]) if "solvers" in data else None
    scenarios: list[Sequence[Source]] = []  # runs of them
    for name in _names(str(path), "scenarios", data.get("scenarios", [])):
        try:
            scenarios.append(builtin(name))
        except ProblemError as exc:
            raise GridError(f"{path}: scenarios: {exc}") from None
    entries = data.get("scenario", [])
    if not isinstance(entries, list):
        raise GridError(f"{path}: scenario = {entries!r}: expected [[scenario]] tables")
    earlier: dict[str, Scenario] = {}
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise GridError(f"{path}: scenario[{i}]: expected a [[scenario]] table")
        scenarios.append(_scenario(f"{path}: scenario[{i}]", entry, earlier, path.parent))
    gens = data.get("generator", [])
    if not isinstance(gens, list):
        raise GridError(f"{path}: generator = {gens!r}: expected [[generator]] tables")
    pending: list[Plan] = []
    for i, entry in enumerate(gens):
        gen = _generator(f"{path}: generator[{i}]", entry, max_episodes)
        if gen.referenced:
            pending.append(gen)
            continue
        where = f"{path}: generator[{i}] {shown(gen.name)}"
        scenarios.append(Draws(gen, where))
    axes = dict(data.get("grid", {})) if isinstance(data.get("grid", {}), dict) else data["grid"]
    repeats = axes.pop("repeats", 1) if isinstance(axes, dict) else 1
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise GridError(f"{path}: grid.repeats = {repeats!r}: expected a positive integer")
    changing = [k for k in axes if k not in BUDGET_KEYS] if isinstance(axes, dict) else []
    if pending and changing:
        raise GridError(f"{path}: grid.{changing[0]}: a [grid] axis would change the problems that "
                        f"{pending[0].name!r} certifies against its reference; only grid.repeats and the budget "
                        f"axes ({', '.join(BUDGET_KEYS)}) go with certify or reference (vary the generator's own "
                        "parameters, or sweep one)")
    combos = _axes(str(path), axes, PROBLEM_KEYS | SCENARIO_KEYS)
    budgets = _axes(str(path), {k: v for k, v in axes.items() if k in BUDGET_KEYS}, PROBLEM_KEYS | SCENARIO_KEYS) \
        if pending else [{}]
    if repeats > 1:
        combos = [c | {"_rep": r} for c in combos for r in range(1, repeats + 1)]
    sources = _vary_all(str(path), Sources(scenarios), combos)
    if not sources and not pending:
        raise GridError(f"{path}: no scenarios (add scenarios = [...] or [[scenario]] tables)")
    again = _twice(sources)
    if again is not None:
        raise GridError(f"{path}: scenario {again!r} is defined twice")
    names = Counter([s.name for s in sources.representatives()] + [g.name for g in pending])
    twice = sorted({g.name for g in pending if names[g.name] > 1})
    if twice:
        raise GridError(f"{path}: scenario {twice[0]!r} is defined twice (a certified generator needs a name "
                        "of its own)")
    return Grid(scenarios=sources, solvers=solvers, pending=pending, repeats=repeats, budgets=budgets)
