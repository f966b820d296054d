"""Dynamics written once as CasADi expressions; more models plug into ``MODELS``.

Each model is a continuous-time ``xdot = rhs(x, u)`` with named states and controls, the
indices of its planar position, optional parameters (the bicycle's wheelbase) and, where one
exists, its closed-form flow for a control held constant (the plant then integrates it
exactly; otherwise the plant is CasADi's CVODES at tight tolerance, see ``integrators``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from mpcbench.solvers import plugins


@dataclass(frozen=True)
class Model:
    """A continuous-time model ``xdot = rhs(x, u)``.

    Attributes
    ----------
    name : registry key
    states, controls : component names, in order
    rhs : builds the right-hand side from CasADi (SX, MX or DM) state and control vectors
    exact_flow : closed-form solution ``x(t + tau)`` for a constant control, if known;
        it broadcasts over leading dimensions
    position : indices of the planar position (x, y) within the state
    heading : index of the heading angle (for drawing), or -1
    params : parameter names and their defaults; ``bind`` gives the model with other values
    units : unit of each state then each control, for labels
    description : one line

    """

    name: str
    states: tuple[str, ...]
    controls: tuple[str, ...]
    rhs: Callable[[Any, Any], Any]
    exact_flow: Callable[[np.ndarray, np.ndarray, Any], np.ndarray] | None = None
    position: tuple[int, int] = (0, 1)
    heading: int = 2
    params: tuple[tuple[str, float], ...] = ()
    units: tuple[str, ...] = ()
    description: str = ""
    family: Callable[..., Model] | None = None  # builds the model for other parameter values
    # (speed, turn rate) of the planar position under a held control, where it moves on a circular
    # arc or a line at heading ``x[heading]``: the collision check is then closed form
    arc: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def __post_init__(self) -> None:
        """Refuse a model whose fields contradict each other (a plugin's, say), naming the field."""
        for field_, names in (("states", self.states), ("controls", self.controls)):
            if not names or len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
                raise ValueError(f"model {self.name!r}: {field_} = {names!r}: expected distinct non-empty names")
        nx = len(self.states)
        if (len(self.position) != 2 or self.position[0] == self.position[1]
                or not all(isinstance(i, int) and 0 <= i < nx for i in self.position)):
            raise ValueError(f"model {self.name!r}: position = {self.position!r}: expected two distinct state "
                             f"indices in 0..{nx - 1}")
        if not isinstance(self.heading, int) or not -1 <= self.heading < nx:
            raise ValueError(f"model {self.name!r}: heading = {self.heading!r}: expected a state index or -1")
        if self.units and len(self.units) != nx + len(self.controls):
            raise ValueError(f"model {self.name!r}: units: {len(self.units)} given for {nx} states and "
                             f"{len(self.controls)} controls")
        if not callable(self.rhs):
            raise ValueError(f"model {self.name!r}: rhs is not callable")

    def bind(self, values: dict[str, float]) -> Model:
        """The model with its parameters set to ``values`` (unknown names raise ``KeyError``)."""
        known = dict(self.params)
        unknown = set(values) - set(known)
        if unknown:
            raise KeyError(sorted(unknown)[0])
        if not values or all(known[k] == v for k, v in values.items()):
            return self
        assert self.family is not None
        return self.family(**(known | values))

    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.states)

    @property
    def nu(self) -> int:
        """Number of controls."""
        return len(self.controls)


def _unicycle_rhs(x: Any, u: Any) -> Any:
    return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])


def _unicycle_exact(x: np.ndarray, u: np.ndarray, tau: float | np.ndarray) -> np.ndarray:
    """Exact unicycle flow for constant (v, omega) over ``tau`` seconds.

    The robot moves on a circular arc; written with ``sinc`` so that omega -> 0 (a straight
    line) needs no special case. Broadcasts: ``x (..., 3)``, ``u (..., 2)``, ``tau (...)``.
    """
    if np.ndim(x) == 1 and np.ndim(tau) == 0:  # one state: scalar math is 10x faster
        return _unicycle_exact_one(float(x[0]), float(x[1]), float(x[2]), float(u[0]), float(u[1]),
                                   float(tau))
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    v, omega = u[..., 0], u[..., 1]
    half = 0.5 * omega * tau
    chord = v * tau * np.sinc(half / np.pi)  # np.sinc(z) = sin(pi z) / (pi z)
    heading = x[..., 2] + half
    return np.stack([x[..., 0] + chord * np.cos(heading), x[..., 1] + chord * np.sin(heading),
                     x[..., 2] + omega * tau], axis=-1)


def _unicycle_exact_one(x: float, y: float, theta: float, v: float, omega: float, tau: float
                        ) -> np.ndarray:
    half = 0.5 * omega * tau
    sinc = math.sin(half) / half if abs(half) > 1e-8 else 1.0 - half * half / 6.0
    chord = v * tau * sinc
    heading = theta + half
    return np.array([x + chord * math.cos(heading), y + chord * math.sin(heading), theta + omega * tau])


UNICYCLE = Model(
    name="unicycle",
    states=("x", "y", "theta"),
    controls=("v", "omega"),
    rhs=_unicycle_rhs,
    exact_flow=_unicycle_exact,
    arc=lambda x, u: (np.asarray(u)[..., 0], np.asarray(u)[..., 1]),
    units=("m", "m", "rad", "m/s", "rad/s"),
    description="differential drive (the paper's): controls v and omega",
)


def bicycle(wheelbase: float = 0.3) -> Model:
    """Kinematic car, rear-axle reference: (x, y, theta), controls v and the steering angle delta.

    ``theta' = v tan(delta) / L``: for a constant (v, delta) it is the unicycle with
    ``omega = v tan(delta) / L``, so the plant integrates it exactly.
    """
    length = float(wheelbase)

    def rhs(x: Any, u: Any) -> Any:
        return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[0] * ca.tan(u[1]) / length)

    def exact(x: np.ndarray, u: np.ndarray, tau: Any) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        omega = u[..., 0] * np.tan(u[..., 1]) / length
        return _unicycle_exact(x, np.stack([u[..., 0], omega], axis=-1), tau)

    def arc(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, dtype=float)
        return u[..., 0], u[..., 0] * np.tan(u[..., 1]) / length

    return Model(name="bicycle", states=("x", "y", "theta"), controls=("v", "delta"), rhs=rhs,
                 exact_flow=exact, arc=arc, params=(("wheelbase", length),), units=("m", "m", "rad", "m/s", "rad"),
                 description="kinematic car, rear-axle reference: controls v and the steering angle delta",
                 family=bicycle)


def _unicycle_dyn_rhs(x: Any, u: Any) -> Any:
    return ca.vertcat(x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), x[4], u[0], u[1])


UNICYCLE_DYN = Model(
    name="unicycle-dyn",
    states=("x", "y", "theta", "v", "omega"),
    controls=("a", "alpha"),
    rhs=_unicycle_dyn_rhs,
    units=("m", "m", "rad", "m/s", "rad/s", "m/s^2", "rad/s^2"),
    description="unicycle driven by accelerations: v and omega are states (bounded as states)",
)

# The hanging chain of acados' benchmark (Verschueren et al., acados paper, embench): point masses
# m joined by springs of constant D and rest length L, one end fixed at the origin, the other moved
# in velocity (the control), gravity along -z.
CHAIN_MASS, CHAIN_SPRING, CHAIN_REST, GRAVITY = 0.033, 1.0, 0.033, 9.81
MAX_MASSES = 12


def chain(masses: float = 3) -> Model:
    """The chain of ``masses`` moving masses: M - 1 free ones (position, velocity) and the end (position).

    nx = 6 M - 3, nu = 3. The states are the end's position (x, y, z: the planar position the
    report draws is its x, y), then each free mass's position ``p<i>x, p<i>y, p<i>z`` and
    velocity ``v<i>x, ...``, counted from the fixed end. No heading, no closed-form flow (the
    plant is CVODES).
    """
    if not float(masses).is_integer() or not 2 <= masses <= MAX_MASSES:
        raise ValueError(f"masses = {masses!r}: expected a whole number from 2 to {MAX_MASSES}")
    m = int(masses)
    free = m - 1

    def rhs(x: Any, u: Any) -> Any:
        points = [ca.DM.zeros(3)] + [x[3 + 3 * i: 6 + 3 * i] for i in range(free)] + [x[0:3]]
        velocities = [x[3 + 3 * free + 3 * i: 6 + 3 * free + 3 * i] for i in range(free)]
        forces = []
        for a, b in itertools.pairwise(points):  # link j pulls its two ends together
            d = b - a
            forces.append(CHAIN_SPRING * (1 - CHAIN_REST / ca.sqrt(ca.dot(d, d))) * d)
        gravity = ca.DM([0.0, 0.0, -GRAVITY])
        accelerations = [(forces[i + 1] - forces[i]) / CHAIN_MASS + gravity for i in range(free)]
        return ca.vertcat(u, *velocities, *accelerations)

    states = ("x", "y", "z", *(f"p{i}{c}" for i in range(1, free + 1) for c in "xyz"),
              *(f"v{i}{c}" for i in range(1, free + 1) for c in "xyz"))
    return Model(name="chain", states=states, controls=("ux", "uy", "uz"), rhs=rhs, heading=-1,
                 params=(("masses", float(m)),),
                 units=("m",) * (3 + 3 * free) + ("m/s",) * (3 * free) + ("m/s",) * 3,
                 description="hanging chain of masses and springs (acados' benchmark): the end moved in velocity",
                 family=chain)


def chain_rest(masses: int, end: tuple[float, float, float]) -> np.ndarray:
    """The chain at rest with its end at ``end``: the state (velocities zero) where every free mass is balanced.

    Newton's method on the free masses' accelerations, with CasADi's exact Jacobian, from the
    straight line to the end sagging a little (a few milliseconds: the built-in set makes seven).
    """
    free = int(masses) - 1
    model = chain(masses)
    p = ca.SX.sym("p", 3 * free)
    end_ = ca.DM(list(end))
    acc = model.rhs(ca.vertcat(end_, p, ca.DM.zeros(3 * free)), ca.DM.zeros(3))[3 + 3 * free:]
    newton = ca.Function("newton", [p], [acc, ca.jacobian(acc, p)])
    x = np.concatenate([np.asarray(end, dtype=float) * (i + 1) / (free + 1) - np.array([0.0, 0.0, 0.05])
                        for i in range(free)])
    for _ in range(100):
        r, J = (np.asarray(v) for v in newton(x))
        if np.max(np.abs(r)) < 1e-10:
            return np.concatenate([np.asarray(end, dtype=float), x, np.zeros(3 * free)])
        step = np.linalg.solve(J, -r.ravel())
        x = x + step * min(1.0, 0.2 / max(float(np.max(np.abs(step))), 1e-12))  # at most 20 cm a step
    raise ValueError(f"chain_rest: no rest state found for masses = {masses}, end = {list(end)}")


MODELS: dict[str, Model] = {m.name: m for m in (UNICYCLE, bicycle(), UNICYCLE_DYN, chain())}


def _named(model: Model, name: str) -> Model:
    return model if model.name == name else replace(model, name=name)


plugins.target(plugins.MODEL_GROUP, MODELS, Model, _named)  # a plugin's models join MODELS
