"""Seeded scenario generators: random poses, random obstacle fields, trap layouts.

Every generator is deterministic for its seed: scenario ``i`` draws from
``numpy.random.default_rng([seed, i])``, so adding scenarios never changes earlier ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from mpcbench.bench.scenarios import Scenario, builtin, check_name
from mpcbench.solvers.problem import Obstacle, ProblemError


class GeneratorError(ValueError):
    """A generator that cannot make what it was asked for."""


@dataclass(frozen=True)
class Param:
    """One generator parameter: its default and what it means."""

    default: Any
    help: str


COMMON = {
    "count": Param(10, "number of scenarios"),
    "seed": Param(0, "random seed (part of every scenario and row)"),
    "base": Param("mehrez-free", "built-in scenario giving the problem's weights, bounds and horizon"),
    "region": Param([-1.5, 1.5, -1.5, 1.5], "xmin, xmax, ymin, ymax of starts, goals and obstacles"),
    "min_distance": Param(1.0, "smallest start-goal distance [m]"),
    "attempts": Param(200, "draws per scenario before giving up"),
    "model": Param("", "robot model: unicycle, bicycle or unicycle-dyn (its base scenario unless base is "
                       "given: mehrez-free, bicycle-gap without its obstacles, dyn-fig6)"),
}
MODEL_BASES = {"unicycle": "mehrez-free", "bicycle": "bicycle-gap", "unicycle-dyn": "dyn-fig6"}
SPECIFIC = {
    "random-poses": {},
    "obstacle-field": {
        "obstacles": Param(4, "obstacles per scenario"),
        "radius": Param([0.1, 0.25], "obstacle radius range [m]"),
        "margin": Param(0.1, "free space kept around start and goal [m]"),
    },
    "trap": {
        "radius": Param(0.08, "radius of the circles the wall is made of [m]"),
        "width": Param(0.8, "width of the U [m]"),
        "depth": Param(0.5, "depth of the U [m]"),
    },
    "narrow-gap": {
        "radius": Param(0.08, "radius of the circles the wall is made of [m]"),
        "gap": Param(0.5, "free width of the gap between circle boundaries [m]"),
        "length": Param(2.0, "wall length [m]"),
    },
}


def parameters(kind: str) -> dict[str, Param]:
    """Every parameter of generator ``kind``."""
    return COMMON | SPECIFIC[kind]


def _pose(rng: np.random.Generator, region: list[float]) -> tuple[float, float, float]:
    x0, x1, y0, y1 = region
    return (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)), float(rng.uniform(-math.pi, math.pi)))


def _poses(rng: np.random.Generator, p: dict[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    for _ in range(p["attempts"]):
        start, goal = _pose(rng, p["region"]), _pose(rng, p["region"])
        if math.dist(start[:2], goal[:2]) >= p["min_distance"]:
            return start, goal
    raise GeneratorError(f"min_distance = {p['min_distance']}: no start/goal pair that far apart in "
                         f"region {p['region']} after {p['attempts']} attempts")


def reachable(start: tuple[float, ...], goal: tuple[float, ...], obstacles: tuple[Obstacle, ...],
              robot_radius: float, region: list[float], resolution: float = 0.02) -> bool:
    """Whether start and goal lie in one free component of the region (obstacles grown by the robot)."""
    x0, x1, y0, y1 = region
    pad = 0.5
    xs = np.arange(x0 - pad, x1 + pad, resolution)
    ys = np.arange(y0 - pad, y1 + pad, resolution)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = np.ones(gx.shape, dtype=bool)
    for o in obstacles:
        free &= np.hypot(gx - o.x, gy - o.y) > o.radius + robot_radius
    labels, _ = ndimage.label(free)

    def cell(p: tuple[float, ...]) -> int:
        return int(labels[round((p[0] - xs[0]) / resolution), round((p[1] - ys[0]) / resolution)])

    a, b = cell(start), cell(goal)
    return a != 0 and a == b


def _field(rng: np.random.Generator, p: dict[str, Any], base: Scenario) -> dict[str, Any]:
    rr = base.problem.robot_radius
    x0, x1, y0, y1 = p["region"]
    for _ in range(p["attempts"]):
        start, goal = _poses(rng, p)
        obstacles = tuple(Obstacle(float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)),
                                   float(rng.uniform(*p["radius"]))) for _ in range(p["obstacles"]))
        clear = min((math.dist(q[:2], (o.x, o.y)) - o.radius - rr for o in obstacles for q in (start, goal)),
                    default=math.inf)
        if clear >= p["margin"] and reachable(start, goal, obstacles, rr, p["region"]):
            return {"start": start, "goal": goal, "obstacles": obstacles}
    raise GeneratorError(f"attempts = {p['attempts']}: could not place a free, reachable start and goal "
                         f"among {p['obstacles']} obstacles in region {p['region']}")


def _wall(a: np.ndarray, b: np.ndarray, radius: float) -> list[Obstacle]:
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / (1.6 * radius)) + 1)
    return [Obstacle(float(x), float(y), radius) for x, y in np.linspace(a, b, n)]


def _frame(rng: np.random.Generator, p: dict[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...],
                                                                  np.ndarray, np.ndarray, np.ndarray]:
    start, goal = _poses(rng, p)
    s, g = np.array(start[:2]), np.array(goal[:2])
    axis = (g - s) / np.linalg.norm(g - s)
    normal = np.array([-axis[1], axis[0]])
    return start, goal, s + 0.5 * (g - s), axis, normal


def _trap(rng: np.random.Generator, p: dict[str, Any], base: Scenario) -> dict[str, Any]:
    """A U of circles between start and goal, open towards the start: the robot must go round."""
    start, goal, mid, axis, normal = _frame(rng, p)
    w, d, r = p["width"] / 2, p["depth"], p["radius"]
    bottom_l, bottom_r = mid + axis * d / 2 + normal * w, mid + axis * d / 2 - normal * w
    top_l, top_r = bottom_l - axis * d, bottom_r - axis * d
    wall = _wall(top_l, bottom_l, r) + _wall(bottom_l, bottom_r, r) + _wall(bottom_r, top_r, r)
    return {"start": start, "goal": goal, "obstacles": tuple(wall)}


def _gap(rng: np.random.Generator, p: dict[str, Any], base: Scenario) -> dict[str, Any]:
    """A wall across the start-goal line with one gap, placed at random along the wall."""
    start, goal, mid, _, normal = _frame(rng, p)
    r, half = p["radius"], p["length"] / 2
    centre = float(rng.uniform(-half / 2, half / 2))
    lo = centre - p["gap"] / 2 - r
    hi = centre + p["gap"] / 2 + r
    wall = _wall(mid - normal * half, mid + normal * lo, r) + _wall(mid + normal * hi, mid + normal * half, r)
    return {"start": start, "goal": goal, "obstacles": tuple(wall)}


BUILDERS: dict[str, Callable[[np.random.Generator, dict[str, Any], Scenario], dict[str, Any]]] = {
    "random-poses": lambda rng, p, base: dict(zip(("start", "goal"), _poses(rng, p), strict=True)),
    "obstacle-field": _field,
    "trap": _trap,
    "narrow-gap": _gap,
}


def _number(key: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or (
            positive and value <= 0):
        raise GeneratorError(f"{key} = {value!r}: expected a {'positive ' if positive else ''}finite number")
    return float(value)


def generate(kind: str, name: str, max_count: int | None = None, **given: Any) -> list[Scenario]:
    """``count`` scenarios named ``name`` (variant ``0000``, ``0001``, ...) from generator ``kind``.

    ``max_count`` refuses a larger ``count`` before anything is generated.
    """
    if kind not in BUILDERS:
        raise GeneratorError(f"kind = {kind!r}: unknown generator; known: {', '.join(BUILDERS)}")
    known = parameters(kind)
    extra = sorted(set(given) - set(known))
    if extra:
        raise GeneratorError(f"{extra[0]} = {given[extra[0]]!r}: not a parameter of {kind!r}; "
                             f"known: {', '.join(known)}")
    p = {k: v.default for k, v in known.items()} | given
    for key in ("count", "seed", "attempts"):
        if isinstance(p[key], bool) or not isinstance(p[key], int) or p[key] < (0 if key == "seed" else 1):
            kind_of = "non-negative" if key == "seed" else "positive"
            raise GeneratorError(f"{key} = {p[key]!r}: expected a {kind_of} integer")
    if max_count is not None and p["count"] > max_count:
        raise GeneratorError(f"count = {p['count']}: more than the {max_count} episodes allowed "
                             "(raise --max-episodes to run it)")
    try:
        check_name(name)
    except ProblemError as exc:
        raise GeneratorError(str(exc)) from None
    _number("min_distance", p["min_distance"], positive=True)
    for key in SPECIFIC[kind]:
        value, default = p[key], known[key].default
        if isinstance(default, list):
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                          for v in value) and 0 < value[0] <= value[1])
            if not ok:
                raise GeneratorError(f"{key} = {value!r}: expected [low, high] with 0 < low <= high")
        elif isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf or (
                isinstance(default, int) and not isinstance(value, int)):
            raise GeneratorError(f"{key} = {value!r}: expected a positive {type(default).__name__}")
    region = p["region"]
    numbers = isinstance(region, list) and len(region) == 4 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in region)
    if not (numbers and region[0] < region[1] and region[2] < region[3]):
        raise GeneratorError(f"region = {region!r}: expected [xmin, xmax, ymin, ymax], finite numbers, min < max")
    model = p["model"]
    if model and model not in MODEL_BASES:
        raise GeneratorError(f"model = {model!r}: expected one of {', '.join(MODEL_BASES)}")
    try:
        base = builtin(str(p["base"] if "base" in given or not model else MODEL_BASES[model]))[0]
    except ProblemError as exc:
        raise GeneratorError(f"base: {exc}") from None
    if model and base.problem.model != model:
        raise GeneratorError(f"model = {model!r}: base {base.name!r} is a {base.problem.model} scenario")
    if model and "base" not in given:
        base = base.with_(obstacles=())  # the model's base gives weights and bounds, not its map
    nx = base.problem.dynamics.nx
    out = []
    for i in range(p["count"]):
        rng = np.random.default_rng([p["seed"], i])
        fields = BUILDERS[kind](rng, p, base)
        for key in ("start", "goal"):  # poses are (x, y, theta); further states start at rest
            fields[key] = tuple(fields[key]) + (0.0,) * (nx - len(fields[key]))
        try:
            out.append(base.with_(name=name, variant=f"{i:04d}", seed=int(p["seed"]), figure="",
                                  description=f"{kind} #{i} (seed {p['seed']})", **fields))
        except ProblemError as exc:
            raise GeneratorError(f"{kind} #{i}: {exc}") from None
    return out
