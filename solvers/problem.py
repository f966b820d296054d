"""The one problem definition every backend solves."""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from mpcbench.solvers.integrators import INTEGRATORS
from mpcbench.solvers.models import MODELS, Model

INF = math.inf
# what an NLP can be built of here: past these a build runs for hours or out of memory
MAX_HORIZON = 1000
MAX_OBSTACLES = 500


def shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error message stays one line, whatever was given."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class ProblemError(ValueError):
    """Invalid problem or scenario input; the message names the field and the value."""

    def __init__(self, field: str, value: Any, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field} = {shown(value)}: {reason}")


def _floats(name: str, value: Any, length: int | None, *, allow_inf: bool = False) -> tuple[float, ...]:
    """Coerce ``value`` to a tuple of floats of ``length``, or raise ``ProblemError``."""
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        raise ProblemError(name, value, "expected a list of numbers")
    if type(value) is tuple and all(type(v) is float for v in value):
        out = value  # already in this form: kept, so that a problem's copies share it (a grid holds many)
    else:
        items = list(value)
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in items):
            raise ProblemError(name, value, "expected a list of numbers")  # text ("0.2") too, as for a scalar
        out = tuple(float(v) for v in items)
    if length is not None and len(out) != length:
        raise ProblemError(name, value, f"expected {length} numbers, got {len(out)}")
    if any(math.isnan(v) or (not allow_inf and math.isinf(v)) for v in out):
        raise ProblemError(name, value, "numbers must be finite")
    return out


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ProblemError(name, value, "expected a finite number")
    return float(value)


NEUTRAL: dict[str, Any] = {"model_params": (), "obstacle_substeps": 0, "terminal_min": None,
                           "terminal_max": None, "obstacle_margin": 0.0}


def _weights(name: str, value: Any, n: int) -> tuple[Any, ...]:
    """A weight: ``n`` non-negative numbers (a diagonal), or an ``n`` x ``n`` matrix.

    A matrix (rows of numbers) must be symmetric positive semi-definite. The value is kept as
    given, so a diagonal keeps its old form (and its episodes their ids).
    """
    rows = list(value) if hasattr(value, "__iter__") and not isinstance(value, str | bytes) else None
    if rows and all(hasattr(r, "__iter__") and not isinstance(r, str | bytes) for r in rows):
        matrix = tuple(_floats(f"{name}[{i}]", r, n) for i, r in enumerate(rows))
        if type(value) is tuple and all(a is b for a, b in zip(matrix, value, strict=False)):
            matrix = value  # kept, as in _floats
        if len(matrix) != n:
            raise ProblemError(name, value, f"expected {n} rows of {n} numbers, got {len(matrix)} rows")
        m = np.array(matrix)
        if not np.allclose(m, m.T, rtol=0, atol=1e-12):
            raise ProblemError(name, value, "the matrix must be symmetric")
        if np.min(np.linalg.eigvalsh(m)) < -1e-12:
            raise ProblemError(name, value, "the matrix must be positive semi-definite")
        return matrix
    weights = _floats(name, value, n)
    if min(weights) < 0:
        raise ProblemError(name, list(weights), "weights must be non-negative")
    return weights


@functools.lru_cache(maxsize=64)
def bound_model(name: str, params: tuple[tuple[str, float], ...]) -> Model:
    """``MODELS[name]`` with ``params`` (a problem holds names and numbers, so it pickles)."""
    if name not in MODELS:  # a plugin's model, in a process that has not looked for plugins yet
        from mpcbench.solvers import plugins

        plugins.load()
    return MODELS[name].bind(dict(params))


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle centred at (x, y)."""

    x: float
    y: float
    radius: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "radius"):
            object.__setattr__(self, name, _number(f"obstacle.{name}", getattr(self, name)))
        if self.radius <= 0:
            raise ProblemError("obstacle.radius", self.radius, "must be positive")


@dataclass(frozen=True, slots=True)
class OcpProblem:
    """A point-stabilization optimal control problem, validated on construction.

    The stage cost is ``(x - goal)' Q (x - goal) + (u - u_ref)' R (u - u_ref)`` summed over
    nodes 0..N-1, plus ``(x_N - goal)' P (x_N - goal)`` when ``terminal_weight`` is given.
    The angle error is not wrapped (as in the paper's reference code).
    Obstacles are kept at a distance ``robot_radius + radius`` at all N + 1 nodes.

    Attributes
    ----------
    horizon : N, number of control intervals
    dt : sampling time [s]
    integrator : ``"euler"`` or ``"rk4"``, the controller's prediction model
    Q, R, terminal_weight : weights: a diagonal (n numbers) or a symmetric PSD matrix (n rows)
    u_min, u_max : control bounds (v, omega)
    state_min, state_max : optional state bounds (use +-inf for free components)
    obstacles : circular obstacles
    robot_radius : radius of the robot's bounding circle [m]
    goal : target state
    u_ref : reference control
    model : the robot model (``solvers.models.MODELS``); ``model_params`` its parameters
    terminal_min, terminal_max : optional box on the terminal state x_N (+-inf for free components)
    obstacle_substeps : k > 0 keeps obstacles out at k points inside each interval too (the
        NLP backends at the integrator's intermediate states, exactly; the linearized ones by
        half-planes at the linearized intermediate states), so the path between samples stays clear
    obstacle_margin : extra distance [m] the constraints keep from every grown obstacle (what
        the path may cut between the constrained points); clearance is still measured without it

    """

    horizon: int = 30
    dt: float = 0.2
    model: str = "unicycle"
    integrator: str = "rk4"
    Q: tuple[float, ...] = (1.0, 5.0, 0.1)
    R: tuple[float, ...] = (0.5, 0.05)
    terminal_weight: tuple[float, ...] | None = None
    u_min: tuple[float, ...] = (-0.6, -math.pi / 4)
    u_max: tuple[float, ...] = (0.6, math.pi / 4)
    state_min: tuple[float, ...] | None = None
    state_max: tuple[float, ...] | None = None
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    robot_radius: float = 0.15
    goal: tuple[float, ...] = (1.5, 1.5, 0.0)
    u_ref: tuple[float, ...] = (0.0, 0.0)
    model_params: tuple[tuple[str, float], ...] = ()
    obstacle_substeps: int = 0
    terminal_min: tuple[float, ...] | None = None
    terminal_max: tuple[float, ...] | None = None
    obstacle_margin: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.model not in MODELS:
            from mpcbench.solvers import plugins

            plugins.load()  # a plugin's model (entry point group mpcbench.models)
        if self.model not in MODELS:
            raise ProblemError("model", self.model, f"expected one of {', '.join(MODELS)}")
        params = self.model_params
        if isinstance(params, dict):
            params = tuple(sorted(params.items()))
        try:
            values = {str(k): _number(f"model_params.{k}", v) for k, v in params}
            model = bound_model(self.model, tuple(sorted(values.items())))
        except KeyError as exc:
            known = ", ".join(k for k, _ in MODELS[self.model].params) or "none"
            raise ProblemError("model_params", dict(params), f"{exc.args[0]!r} is not a parameter of "
                               f"{self.model} (its parameters: {known})") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ProblemError):
                raise
            raise ProblemError("model_params", self.model_params, "expected a table of numbers") from None
        if any(v <= 0 for v in values.values()):
            raise ProblemError("model_params", values, "parameters must be positive")
        set_(self, "model_params", tuple(sorted(values.items())))
        if (isinstance(self.obstacle_substeps, bool) or not isinstance(self.obstacle_substeps, int)
                or not 0 <= self.obstacle_substeps <= 50):
            raise ProblemError("obstacle_substeps", self.obstacle_substeps, "expected an integer from 0 to 50")
        nx, nu = model.nx, model.nu
        if (isinstance(self.horizon, bool) or not isinstance(self.horizon, int)
                or not 0 < self.horizon <= MAX_HORIZON):
            raise ProblemError("horizon", self.horizon, f"must be a positive integer up to {MAX_HORIZON}")
        if _number("dt", self.dt) <= 0:
            raise ProblemError("dt", self.dt, "must be positive")
        set_(self, "dt", float(self.dt))
        if self.integrator not in INTEGRATORS:
            raise ProblemError("integrator", self.integrator, f"expected one of {', '.join(INTEGRATORS)}")
        for name, n in (("Q", nx), ("R", nu), ("terminal_weight", nx)):
            value = getattr(self, name)
            if value is not None:
                set_(self, name, _weights(name, value, n))
        self._check_bounds("u_min", "u_max", nu, required=True)
        self._check_bounds("state_min", "state_max", nx, required=False)
        self._check_bounds("terminal_min", "terminal_max", nx, required=False)
        set_(self, "goal", _floats("goal", self.goal, nx))
        set_(self, "u_ref", _floats("u_ref", self.u_ref, nu))
        if _number("robot_radius", self.robot_radius) < 0:
            raise ProblemError("robot_radius", self.robot_radius, "must be non-negative")
        if not 0 <= _number("obstacle_margin", self.obstacle_margin) <= 1.0:
            raise ProblemError("obstacle_margin", self.obstacle_margin, "expected a number from 0 to 1 [m]")
        set_(self, "obstacle_margin", float(self.obstacle_margin))
        if len(self.obstacles) > MAX_OBSTACLES:
            raise ProblemError("obstacles", f"{len(self.obstacles)} obstacles",
                               f"expected at most {MAX_OBSTACLES}")
        obstacles = tuple(o if isinstance(o, Obstacle) else Obstacle(**o) for o in self.obstacles)
        set_(self, "obstacles", obstacles)
        self.check_free("goal", self.goal)

    def _check_bounds(self, lo_name: str, hi_name: str, n: int, *, required: bool) -> None:
        lo_raw, hi_raw = getattr(self, lo_name), getattr(self, hi_name)
        if not required and lo_raw is None and hi_raw is None:
            return
        lo = _floats(lo_name, [-INF] * n if lo_raw is None else lo_raw, n, allow_inf=True)
        hi = _floats(hi_name, [INF] * n if hi_raw is None else hi_raw, n, allow_inf=True)
        for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
            if a > b:
                raise ProblemError(f"{lo_name}[{i}]", a, f"lower bound above {hi_name}[{i}] = {b}")
        object.__setattr__(self, lo_name, lo)
        object.__setattr__(self, hi_name, hi)

    def keep_out(self) -> np.ndarray:
        """The distance the constraints keep between the robot's centre and each obstacle's."""
        return np.array([o.radius + self.robot_radius + self.obstacle_margin for o in self.obstacles])

    def weight(self, name: str) -> np.ndarray:
        """``Q``, ``R`` or ``terminal_weight`` as a matrix (zeros for a missing terminal weight)."""
        value = getattr(self, name)
        if value is None:
            return np.zeros((self.dynamics.nx, self.dynamics.nx))
        return np.array(value, dtype=float) if np.ndim(value) == 2 else np.diag(np.array(value, dtype=float))

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``state_min``, ``state_max`` as arrays, -inf / +inf where free (or without bounds)."""
        nx = self.dynamics.nx
        lo = np.array(self.state_min, dtype=float) if self.state_min else np.full(nx, -np.inf)
        hi = np.array(self.state_max, dtype=float) if self.state_max else np.full(nx, np.inf)
        return lo, hi

    def terminal_bounds(self, lo: Any, hi: Any) -> tuple[Any, Any]:
        """Bounds of x_N: the state bounds ``lo``, ``hi`` (``None``: free) within the terminal box."""
        if self.terminal_min is None or self.terminal_max is None:
            return lo, hi
        nx = self.dynamics.nx
        lo = np.full(nx, -np.inf) if lo is None else np.asarray(lo, dtype=float)
        hi = np.full(nx, np.inf) if hi is None else np.asarray(hi, dtype=float)
        return np.maximum(lo, self.terminal_min), np.minimum(hi, self.terminal_max)

    @property
    def diagonal_weights(self) -> bool:
        """Whether Q, R and the terminal weight are all diagonal (the ``lacks`` feature ``full_weights``)."""
        return all(np.count_nonzero(w - np.diag(np.diag(w))) == 0
                   for w in (self.weight("Q"), self.weight("R"), self.weight("terminal_weight")))

    @property
    def dynamics(self) -> Model:
        """The model named by ``model``, with ``model_params``."""
        return bound_model(self.model, self.model_params)

    def clearance(self, x: Any, y: Any) -> Any:
        """Smallest distance between robot and obstacle boundaries (inf without obstacles).

        Takes scalars (returns a float) or arrays of positions (returns an array).
        """
        if np.ndim(x) == 0:
            return min((math.hypot(x - o.x, y - o.y) - o.radius - self.robot_radius for o in self.obstacles),
                       default=INF)
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        out = np.full(x.shape, INF)
        for o in self.obstacles:
            out = np.minimum(out, np.hypot(x - o.x, y - o.y) - o.radius - self.robot_radius)
        return out

    def check_free(self, name: str, state: tuple[float, ...]) -> None:
        """Raise ``ProblemError`` if the robot at ``state`` overlaps an obstacle."""
        ix, iy = self.dynamics.position
        if self.clearance(state[ix], state[iy]) < -1e-9:  # touching is allowed
            raise ProblemError(name, list(state), "the robot there overlaps an obstacle")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON/TOML friendly).

        Fields added after 0.1.0 whose default switches nothing on (``NEUTRAL``) are left out
        while at that default, so that episode ids made before they existed stay the same.
        """
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in NEUTRAL and value == NEUTRAL[f.name]:
                continue
            if f.name == "obstacles":
                value = [{"x": o.x, "y": o.y, "radius": o.radius} for o in value]
            elif f.name == "model_params":
                value = dict(value)
            elif isinstance(value, tuple):
                value = [list(v) if isinstance(v, tuple) else v for v in value]
            out[f.name] = value
        return out


def horizon_reference(goal: Any, horizon: int, nx: int) -> np.ndarray:
    """The state reference of nodes 0..N, shape (N + 1, nx): a goal (nx,) repeated, or a track's rows.

    Every backend takes either: a fixed goal (point stabilization) or the reference a tracking
    scenario gives along the horizon. Any other shape is a ``ValueError`` naming it.
    """
    ref = np.asarray(goal, dtype=float)
    if ref.shape == (nx,):
        return np.broadcast_to(ref, (horizon + 1, nx))
    if ref.shape != (horizon + 1, nx):
        raise ValueError(f"goal of shape {ref.shape}: expected ({nx},) or a reference of shape "
                         f"({horizon + 1}, {nx})")
    return ref
