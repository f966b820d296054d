"""Seeded scenario generators: random poses, random obstacle fields, trap layouts, narrow gaps.

Every generator is deterministic for its seed: scenario ``i`` draws from
``numpy.random.default_rng([seed, i])``, so adding scenarios never changes earlier ones.

By default a generated scenario is **well-posed** (``formulation = "well-posed"``), so that
its outcome depends on the solver rather than on artifacts every solver shares:

- a terminal cost ``P = TERMINAL_FACTOR * Q`` (without one a unicycle stalls a few cm from
  its goal, sideways: the quadratic cost's local minimum of a non-holonomic robot);
- obstacle constraints that keep the continuous path clear: ``SUBSTEPS`` points inside each
  interval, and a margin of ``MARGIN_SAFETY`` times the deepest cut a straight chord between
  two constrained points can make into the smallest grown obstacle at the top speed;
- a horizon long enough to cross the region's diagonal at the top speed.

``formulation = "paper"`` keeps the base scenario's own formulation. ``sweep`` draws ``count``
scenarios for each value of one parameter (a difficulty knob: obstacles, gap, depth, ...).
Certification (``certify = true``) is done by ``bench/execute/certify.py``: it draws past ``count``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from mpcbench.bench.define.scenarios import Scenario, builtin, check_name
from mpcbench.solvers.problem import MAX_OBSTACLES, Obstacle, ProblemError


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
    "formulation": Param("well-posed", "well-posed: a terminal cost P = 200 Q, 2 obstacle substeps and a "
                                       "margin, a horizon that crosses the region; paper: the base's own"),
    "sweep": Param({}, "one parameter of this generator and its values, e.g. {gap = [0.5, 0.4, 0.3]}: "
                       "count scenarios per value (a difficulty sweep)"),
    "certify": Param(False, "keep drawing until count scenarios are each solved by the reference "
                            "(ipopt-ms, high accuracy, collision-free to tol within max_steps)"),
    "reference": Param(False, "run the reference on each scenario too, without rejecting any (so that "
                              "failures are attributed; implied by certify)"),
    "max_draws": Param(0, "certify: give up after this many draws per value (0: 10 x count + 20)"),
}
FORMULATIONS = ("well-posed", "paper")
MAX_DRAWS = 1_000_000  # attempts and max_draws: past this a generator would search for days
TERMINAL_FACTOR = 200.0  # P = 200 Q: 30 of 40 fields and traps reach tol, against 13 at 10 Q (measured)
SUBSTEPS = 2
MARGIN_SAFETY = 2.0
HORIZON_ROUND = 5  # the well-posed horizon is rounded up to a multiple of this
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
    if n > MAX_OBSTACLES:  # counted before a single circle is made
        raise GeneratorError(f"a wall {float(np.linalg.norm(b - a)):.3g} m long of circles of radius {radius:g} m "
                             f"takes {n} obstacles, more than the {MAX_OBSTACLES} a problem may have")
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


_SPEEDS: dict[tuple[Any, ...], float] = {}


def max_speed(problem: Any) -> float:
    """The largest planar speed the model reaches within the control and state bounds.

    Evaluated at every corner of the control box and of the bounded states other than the
    position and heading (unbounded ones at 0), for headings every 45 degrees. It depends on
    the model and the bounds only, so it is computed once for all the draws of a generator.
    """
    key = (problem.model, problem.model_params, problem.u_min, problem.u_max, problem.state_min,
           problem.state_max)
    if key not in _SPEEDS:
        _SPEEDS[key] = _max_speed(problem)
    return _SPEEDS[key]


def _max_speed(problem: Any) -> float:
    import casadi as ca

    model = problem.dynamics
    lo, hi = problem.state_bounds()
    others = [i for i in range(model.nx) if i not in (*model.position, model.heading)]
    state_sets = [[lo[i], hi[i]] if np.isfinite(lo[i]) and np.isfinite(hi[i]) else [0.0] for i in others]
    best = 0.0
    for u in itertools.product(*zip(problem.u_min, problem.u_max, strict=True)):
        for vals in itertools.product(*state_sets):
            for heading in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
                x = np.zeros(model.nx)
                x[others] = vals
                if model.heading >= 0:
                    x[model.heading] = heading
                rate = np.array(ca.DM(model.rhs(ca.DM(x), ca.DM(np.array(u))))).ravel()
                best = max(best, float(np.hypot(*rate[list(model.position)])))
    return best


def _well_posed(p: Any, obstacles: tuple[Obstacle, ...], assumptions: tuple[str, ...],
                region: list[float]) -> dict[str, Any]:
    """The changes that make problem ``p`` (with ``obstacles``) well-posed, and the assumptions saying so.

    The formulation is the module docstring's; the caller builds the scenario once with these.
    """
    speed = max_speed(p)
    diagonal = math.hypot(region[1] - region[0], region[3] - region[2])
    crossing = math.ceil(diagonal / max(speed * p.dt, 1e-9) / HORIZON_ROUND) * HORIZON_ROUND
    horizon = max(p.horizon, crossing)
    terminal = TERMINAL_FACTOR * p.weight("Q")
    weight = (tuple(map(float, np.diag(terminal))) if p.diagonal_weights
              else tuple(tuple(map(float, row)) for row in terminal))
    changes: dict[str, Any] = {"terminal_weight": _shared(weight), "horizon": horizon}
    notes = [f"Well-posed formulation: terminal weight P = {TERMINAL_FACTOR:g} Q; horizon N = {horizon} "
             f"(crosses the region's {diagonal:.2f} m diagonal at {speed:.2f} m/s, dt = {p.dt:g} s)."]
    if obstacles:
        chord = speed * p.dt / (SUBSTEPS + 1)
        smallest = min(o.radius for o in obstacles) + p.robot_radius
        margin = MARGIN_SAFETY * (smallest - math.sqrt(max(smallest**2 - (chord / 2) ** 2, 0.0)))
        changes |= {"obstacle_substeps": SUBSTEPS, "obstacle_margin": round(margin, 6)}
        notes.append(f"Obstacles kept out at the nodes and {SUBSTEPS} points inside each interval, with a margin "
                     f"(obstacle_margin) of {MARGIN_SAFETY:g} x the cut of a {chord * 1e3:.0f} mm chord into the "
                     "scenario's smallest grown obstacle.")
    return changes | {"assumptions": _shared((*assumptions, *notes))}


_SHARED: dict[Any, Any] = {}


def _shared(value: Any) -> Any:
    """One object for equal values (the many scenarios of a generator share their notes and weights)."""
    return _SHARED.setdefault(value, value) if len(_SHARED) < 4096 else _SHARED.get(value, value)


@dataclass(frozen=True)
class Plan:
    """A validated generator: draws scenario ``i`` (for a sweep value) on demand."""

    kind: str
    name: str
    params: dict[str, Any]
    base: Scenario

    @property
    def count(self) -> int:
        """Scenarios per sweep value."""
        return int(self.params["count"])

    @property
    def sweep(self) -> tuple[str, list[Any]]:
        """The swept parameter and its values (``("", [None])`` without a sweep)."""
        sweep = self.params["sweep"]
        return next(iter(sweep.items())) if sweep else ("", [None])

    @property
    def certify(self) -> bool:
        """Whether the scenarios must be certified by the reference first."""
        return bool(self.params["certify"])

    @property
    def referenced(self) -> bool:
        """Whether each scenario carries the reference's outcome (certified, or referenced only)."""
        return bool(self.params["certify"] or self.params["reference"])

    @property
    def max_draws(self) -> int:
        """Draws per sweep value before certification gives up."""
        return int(self.params["max_draws"]) or 10 * self.count + 20

    def variant(self, i: int, value: Any = None) -> str:
        """The variant of scenario ``i`` (at sweep value ``value``), known without drawing it."""
        knob, _ = self.sweep
        return f"{knob}={value},{i:04d}" if knob else f"{i:04d}"

    def draw(self, i: int, value: Any = None) -> Scenario:
        """Scenario ``i`` (at sweep value ``value``)."""
        knob, _ = self.sweep
        p = self.params | ({knob: value} if knob else {})
        rng = np.random.default_rng([p["seed"], i])
        fields = BUILDERS[self.kind](rng, p, self.base)
        nx = self.base.problem.dynamics.nx
        for key in ("start", "goal"):  # poses are (x, y, theta); further states start at rest
            fields[key] = tuple(fields[key]) + (0.0,) * (nx - len(fields[key]))
        variant = self.variant(i, value)
        tag = f", {knob} = {value}" if knob else ""
        if p["formulation"] == "well-posed":  # made here, so that the scenario is built (and checked) once
            base = self.base.problem  # a builder changes only the poses and the obstacles
            obstacles = fields.get("obstacles", base.obstacles)
            fields |= _well_posed(base, obstacles, self.base.assumptions, p["region"])
        try:
            return self.base.with_(name=self.name, variant=variant, seed=int(p["seed"]), figure="",
                                   description=f"{self.kind} #{i} (seed {p['seed']}{tag})",
                                   knob=knob, knob_value=float(value) if knob else 0.0, **fields)
        except ProblemError as exc:
            raise GeneratorError(f"{self.kind} #{i}: {exc}") from None

    def scenarios(self) -> list[Scenario]:
        """The first ``count`` draws at every sweep value (no certification)."""
        _, values = self.sweep
        return [self.draw(i, v) for v in values for i in range(self.count)]


def _check_value(key: str, value: Any, default: Any) -> None:
    """A generator-specific parameter: [low, high] for a range, else a positive number of its default's type."""
    if isinstance(default, list):
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                      for v in value) and 0 < value[0] <= value[1])
        if not ok:
            raise GeneratorError(f"{key} = {value!r}: expected [low, high] with 0 < low <= high")
    elif isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf or (
            isinstance(default, int) and not isinstance(value, int)):
        raise GeneratorError(f"{key} = {value!r}: expected a positive {type(default).__name__}")
    elif key.endswith("obstacles") and value > MAX_OBSTACLES:
        raise GeneratorError(f"{key} = {value!r}: expected at most {MAX_OBSTACLES} obstacles")


def plan(kind: str, name: str, max_count: int | None = None, **given: Any) -> Plan:
    """Validate generator ``kind``'s parameters; every error is one line naming the field and value.

    ``max_count`` refuses a larger grid (count x sweep values) before anything is generated.
    """
    if kind not in BUILDERS:
        raise GeneratorError(f"kind = {kind!r}: unknown generator; known: {', '.join(BUILDERS)}")
    known = parameters(kind)
    extra = sorted(set(given) - set(known))
    if extra:
        raise GeneratorError(f"{extra[0]} = {given[extra[0]]!r}: not a parameter of {kind!r}; "
                             f"known: {', '.join(known)}")
    p = {k: v.default for k, v in known.items()} | given
    for key in ("count", "seed", "attempts", "max_draws"):
        low = 0 if key in ("seed", "max_draws") else 1
        high = MAX_DRAWS if key in ("attempts", "max_draws") else 2**63 - 1
        if isinstance(p[key], bool) or not isinstance(p[key], int) or not low <= p[key] <= high:
            kind_of = "non-negative" if low == 0 else "positive"
            raise GeneratorError(f"{key} = {p[key]!r}: expected a {kind_of} integer up to {high}")
    if p["formulation"] not in FORMULATIONS:
        raise GeneratorError(f"formulation = {p['formulation']!r}: expected one of {', '.join(FORMULATIONS)}")
    for key in ("certify", "reference"):
        if not isinstance(p[key], bool):
            raise GeneratorError(f"{key} = {p[key]!r}: expected true or false")
    sweep = p["sweep"]
    _check_sweep(kind, known, sweep)
    n_values = len(next(iter(sweep.values()))) if sweep else 1
    if max_count is not None and p["count"] * n_values > max_count:
        raise GeneratorError(f"count = {p['count']}: {p['count'] * n_values} scenarios, more than the "
                             f"{max_count} episodes allowed (raise --max-episodes to run it)")
    try:
        check_name(name)
    except ProblemError as exc:
        raise GeneratorError(str(exc)) from None
    _number("min_distance", p["min_distance"], positive=True)
    for key in SPECIFIC[kind]:
        _check_value(key, p[key], known[key].default)
    region = p["region"]
    numbers = isinstance(region, list) and len(region) == 4 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in region)
    if not (numbers and region[0] < region[1] and region[2] < region[3]):
        raise GeneratorError(f"region = {region!r}: expected [xmin, xmax, ymin, ymax], finite numbers, min < max")
    base = _base(p, given)
    return Plan(kind, name, p, base)


def _check_sweep(kind: str, known: dict[str, Any], sweep: Any) -> None:
    """A sweep is one number parameter of ``kind`` and a list of its distinct values."""
    if not isinstance(sweep, dict) or len(sweep) > 1 or (
            sweep and not isinstance(next(iter(sweep.values())), list)):
        raise GeneratorError(f"sweep = {sweep!r}: expected one parameter and a list of its values, "
                             "e.g. {gap = [0.5, 0.4]}")
    if sweep:
        knob, values = next(iter(sweep.items()))
        if knob not in SPECIFIC[kind] or isinstance(known[knob].default, list):
            numeric = [k for k, v in SPECIFIC[kind].items() if not isinstance(v.default, list)]
            raise GeneratorError(f"sweep = {sweep!r}: {knob!r} is not a number parameter of {kind!r}; "
                                 f"sweep one of: {', '.join(numeric) or 'none'}")
        if not values or len(set(map(repr, values))) != len(values):
            raise GeneratorError(f"sweep.{knob} = {values!r}: expected distinct values")
        for v in values:
            _check_value(f"sweep.{knob}", v, known[knob].default)


def _base(p: dict[str, Any], given: dict[str, Any]) -> Scenario:
    """The scenario a generator draws from: ``base``, or the model's own base (without its map)."""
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
    return base


def generate(kind: str, name: str, max_count: int | None = None, **given: Any) -> list[Scenario]:
    """``count`` scenarios named ``name`` (variant ``0000``, ``0001``, ...) from generator ``kind``.

    ``max_count`` refuses a larger ``count`` before anything is generated. Certification is
    not done here (``bench/execute/certify.py`` draws past ``count``): these are the first draws.
    """
    return plan(kind, name, max_count, **given).scenarios()
