"""Scenario grids from TOML files: strict keys, every error names the file, field and value.

Schema::

    solvers = ["ipopt-ms"]          # optional: default backends for every scenario
    scenarios = ["fig7", "mehrez"]  # optional: built-in scenarios or sets by name

    [[scenario]]                    # any number of own scenarios
    name = "my-case"
    base = "fig7"                   # optional: start from a built-in scenario
    goal = [1.0, 1.0, 0.0]          # any OcpProblem field (horizon, dt, integrator, Q, R,
    horizon = 20                    # terminal_weight, u_min, u_max, state_min, state_max,
    obstacles = [{x = 0.5, y = 0.5, radius = 0.1}]   # robot_radius, goal, u_ref, model)
    start = [0.0, 0.0, 0.0]         # and any Scenario field (start, plant, max_steps, tol,
                                    # stuck_window, stuck_tol, solvers, description)
    [scenario.grid]                 # optional axes: one variant per combination
    horizon = [10, 20]
    integrator = ["euler", "rk4"]
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from bench.scenarios import Scenario, builtin
from solvers.base import ProblemError
from solvers.problem import OcpProblem

PROBLEM_KEYS = {f.name for f in fields(OcpProblem)}
SCENARIO_KEYS = {f.name for f in fields(Scenario)} - {"problem", "name", "variant", "assumptions",
                                                      "figure"}
ENTRY_KEYS = PROBLEM_KEYS | SCENARIO_KEYS | {"name", "base", "grid", "assumptions"}
TOP_KEYS = {"solvers", "scenarios", "scenario"}


class GridError(ValueError):
    """A grid file that cannot be used; the message names the file, field and value."""


@dataclass
class Grid:
    """Scenarios to run and, optionally, the backends for all of them."""

    scenarios: list[Scenario]
    solvers: list[str] | None = None


def _names(where: str, key: str, value: Any) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise GridError(f"{where}: {key} = {value!r}: expected a list of names")
    return value


def _unknown(where: str, keys: set[str], known: set[str]) -> None:
    extra = sorted(keys - known)
    if extra:
        raise GridError(f"{where}: unknown key {extra[0]!r}; known: {', '.join(sorted(known))}")


def _scenario(where: str, entry: dict[str, Any]) -> list[Scenario]:
    _unknown(where, set(entry), ENTRY_KEYS)
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise GridError(f"{where}: name = {name!r}: every scenario needs a name")
    where = f"{where} {name!r}"
    settings = {k: v for k, v in entry.items() if k not in ("name", "base", "grid")}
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
    for key in ("description", "plant", "integrator", "model"):
        if key in settings and not isinstance(settings[key], str):
            raise GridError(f"{where}: {key} = {settings[key]!r}: expected a string")
    try:
        if "base" in entry:
            bases = builtin(str(entry["base"]))
            scenario = bases[0].with_(name=name, variant="", figure="", **settings)
        else:
            problem = OcpProblem(**{k: v for k, v in settings.items() if k in PROBLEM_KEYS})
            scenario = Scenario(name=name, problem=problem,
                                **{k: v for k, v in settings.items() if k not in PROBLEM_KEYS})
        axes = entry.get("grid", {})
        if not isinstance(axes, dict):
            raise GridError(f"{where}: grid = {axes!r}: expected a table of lists")
        _unknown(f"{where} grid", set(axes), PROBLEM_KEYS | SCENARIO_KEYS)
        for key, values in axes.items():
            if not isinstance(values, list) or not values:
                raise GridError(f"{where}: grid.{key} = {values!r}: expected a non-empty list")
        if not axes:
            return [scenario]
        keys = list(axes)
        return [
            scenario.with_(variant=",".join(f"{k}={v}" for k, v in zip(keys, combo, strict=True)),
                           **dict(zip(keys, combo, strict=True)))
            for combo in itertools.product(*(axes[k] for k in keys))
        ]
    except (ProblemError, TypeError) as exc:
        raise GridError(f"{where}: {exc}") from None


def load(path: Path) -> Grid:
    """Read and validate a grid file."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise GridError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path}: malformed TOML ({exc})") from None
    _unknown(str(path), set(data), TOP_KEYS)
    solvers = _names(str(path), "solvers", data["solvers"]) if "solvers" in data else None
    scenarios: list[Scenario] = []
    for name in _names(str(path), "scenarios", data.get("scenarios", [])):
        try:
            scenarios += builtin(name)
        except ProblemError as exc:
            raise GridError(f"{path}: scenarios: {exc}") from None
    entries = data.get("scenario", [])
    if not isinstance(entries, list):
        raise GridError(f"{path}: scenario = {entries!r}: expected [[scenario]] tables")
    for i, entry in enumerate(entries):
        scenarios += _scenario(f"{path}: scenario[{i}]", entry)
    if not scenarios:
        raise GridError(f"{path}: no scenarios (add scenarios = [...] or [[scenario]] tables)")
    labels = [s.label for s in scenarios]
    dupes = sorted({x for x in labels if labels.count(x) > 1})
    if dupes:
        raise GridError(f"{path}: scenario {dupes[0]!r} is defined twice")
    return Grid(scenarios=scenarios, solvers=solvers)
