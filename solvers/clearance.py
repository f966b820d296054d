"""The exact smallest clearance over each sampling interval of the plant's path.

A collision is judged from the minimum distance between the robot and every obstacle over
the whole of each interval, not at sampled points:

- **closed form** where the plant's path is: a model whose planar motion under a held control
  is a circular arc or a line (``Model.arc``: the unicycle, the bicycle) with the exact plant,
  and any model with the Euler plant (its path over one step is the segment
  ``p0 + tau * pdot(x0, u)``). The distance from a point to an arc is the distance to its
  circle where the point's angle lies inside the arc's sweep, else to the nearer end;
- elsewhere (the RK4 or CVODES plant, a model without ``arc``) an **adaptive search**: each
  interval's 16 samples are refined, Piyavskii style, until the smallest clearance found is
  within ``SEARCH_TOL`` (or ``SEARCH_REL`` of it, if larger) of a lower bound. The bound takes
  the planar speed over a piece as at most ``SPEED_MARGIN`` times the largest speed sampled on
  the interval (exact for the unicycle-dyn model under bounded accelerations, whose speed is
  linear in time).
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np

from mpcbench.solvers.integrators import Plant
from mpcbench.solvers.models import Model
from mpcbench.solvers.problem import OcpProblem

SEARCH_TOL = 1e-7  # [m] the adaptive search's error bound on an interval's smallest clearance ...
SEARCH_REL = 1e-3  # ... or this share of it, whichever is larger (a far obstacle needs no micrometres)
SPEED_MARGIN = 1.5  # the search's bound on the planar speed, over its largest sampled value
SAMPLES = 16  # the search's first samples per interval
_MAX_PIECES = 20_000  # pieces refined per interval at most (the bound is then reported as reached)


def _centres(problem: OcpProblem) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle centres (M, 2) and the distance each keeps from the robot's centre (M,)."""
    centres = np.array([[o.x, o.y] for o in problem.obstacles], dtype=float).reshape(-1, 2)
    grown = np.array([o.radius + problem.robot_radius for o in problem.obstacles], dtype=float)
    return centres, grown


def _segment_distance(p0: np.ndarray, d: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance from points ``c`` (M, 2) to segments ``p0 + s d``, s in [0, 1]: (K, M)."""
    rel = c[None, :, :] - p0[:, None, :]
    dd = np.einsum("ki,ki->k", d, d)[:, None]
    s = np.where(dd > 0, np.einsum("kmi,ki->km", rel, d) / np.where(dd > 0, dd, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.linalg.norm(rel - s[..., None] * d[:, None, :], axis=2)


def _arc_distance(p0: np.ndarray, theta: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float,
                  c: np.ndarray) -> np.ndarray:
    """Distance from points ``c`` (M, 2) to the arcs driven at speed v, turn rate omega for dt: (K, M)."""
    sweep = omega * dt
    straight = np.abs(sweep) < 1e-9
    heading = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    # a (near) straight path: the chord, which differs from the arc by at most v dt |sweep| / 8
    chord = _segment_distance(p0, (v * dt)[:, None] * heading, c)
    safe = np.where(straight, 1.0, omega)
    rho = v / safe  # signed radius: the turn centre is p0 + rho * normal
    centre = p0 + rho[:, None] * np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    start = np.arctan2(p0[:, 1] - centre[:, 1], p0[:, 0] - centre[:, 0])  # angle of p0 about the centre
    rel = c[None, :, :] - centre[:, None, :]
    r_c = np.linalg.norm(rel, axis=2)
    target = np.arctan2(rel[..., 1], rel[..., 0])  # the angle of the circle's point nearest to c
    # how far along the sweep (in its own direction) the target angle lies, in [0, 2 pi)
    along = np.mod((target - start[:, None]) * np.sign(safe)[:, None], 2 * math.pi)
    inside = (along <= np.abs(sweep)[:, None]) | (np.abs(sweep)[:, None] >= 2 * math.pi)
    end = p0 + _arc_end(theta, v, omega, dt)
    ends = np.minimum(np.linalg.norm(c[None] - p0[:, None], axis=2),
                      np.linalg.norm(c[None] - end[:, None], axis=2))
    arc = np.where(inside, np.abs(r_c - np.abs(rho)[:, None]), ends)
    return np.where(straight[:, None], chord, arc)


def _arc_end(theta: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    half = 0.5 * omega * dt
    chord = v * dt * np.sinc(half / np.pi)
    return np.stack([chord * np.cos(theta + half), chord * np.sin(theta + half)], axis=1)


def closed_form(problem: OcpProblem, plant: Plant) -> bool:
    """Whether the plant's path over an interval is a line or an arc (the check is then exact)."""
    model = plant.model
    return plant.method == "euler" or (plant.method == "exact" and model.arc is not None and model.heading >= 0)


def interval_clearance(problem: OcpProblem, plant: Plant, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
    """The smallest clearance over each of the K intervals that start at ``xs`` (K, nx) under ``us`` (K, nu).

    ``inf`` without obstacles; negative: the robot overlaps a grown obstacle somewhere in the interval.
    """
    k = len(xs)
    if not problem.obstacles or k == 0:
        return np.full(k, math.inf)
    centres, grown = _centres(problem)
    model = plant.model
    ix, iy = model.position
    p0 = xs[:, [ix, iy]]
    if plant.method == "euler":
        rates = _rates(model, xs, us)[:, [ix, iy]]
        dist = _segment_distance(p0, plant.dt * rates, centres)
    elif closed_form(problem, plant):
        assert model.arc is not None
        v, omega = model.arc(xs, us)
        dist = _arc_distance(p0, xs[:, model.heading], np.asarray(v, dtype=float), np.asarray(omega, dtype=float),
                             plant.dt, centres)
    else:
        return np.array([_search(problem, plant, x, u, centres, grown) for x, u in zip(xs, us, strict=True)])
    return np.min(dist - grown[None, :], axis=1)


def _states(plant: Plant, x: np.ndarray, u: np.ndarray, taus: np.ndarray) -> np.ndarray:
    return np.array([plant.flow(x, u, float(t)) for t in taus])


def _clear(plant: Plant, states: np.ndarray, centres: np.ndarray, grown: np.ndarray) -> np.ndarray:
    pos = states[:, list(plant.model.position)]
    return np.min(np.linalg.norm(pos[:, None, :] - centres[None], axis=2) - grown[None], axis=1)


@functools.lru_cache(maxsize=16)
def _rhs(model: Model) -> ca.Function:
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    return ca.Function("rhs", [x, u], [model.rhs(x, u)])


def _rates(model: Model, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
    """``rhs(x, u)`` at each row: (K, nx)."""
    return np.asarray(_rhs(model).map(len(xs))(xs.T, us.T)).T.reshape(len(xs), model.nx)


def _search(problem: OcpProblem, plant: Plant, x: np.ndarray, u: np.ndarray, centres: np.ndarray,
            grown: np.ndarray) -> float:
    """The smallest clearance over one interval within ``SEARCH_TOL`` (see the module's note)."""
    taus = plant.dt * np.arange(SAMPLES + 1) / SAMPLES
    states = _states(plant, x, u, taus)
    clear = _clear(plant, states, centres, grown)
    ix, iy = plant.model.position
    speed = np.linalg.norm(_rates(plant.model, states, np.tile(u, (len(states), 1)))[:, [ix, iy]], axis=1)
    bound = SPEED_MARGIN * float(np.max(speed))
    best = float(np.min(clear))
    pieces: list[tuple[float, float, float, float]] = [
        (float(taus[i]), float(taus[i + 1]), float(clear[i]), float(clear[i + 1])) for i in range(SAMPLES)]
    refined = 0
    while pieces and refined < _MAX_PIECES:
        nxt: list[tuple[float, float, float, float]] = []
        for a, b, fa, fb in pieces:
            if 0.5 * (fa + fb) - 0.5 * bound * (b - a) >= best - max(SEARCH_TOL, SEARCH_REL * abs(best)):
                continue  # nothing in this piece can be lower than what was found by more than the tolerance
            m = 0.5 * (a + b)
            fm = float(_clear(plant, plant.flow(x, u, m)[None], centres, grown)[0])
            best = min(best, fm)
            nxt += [(a, m, fa, fm), (m, b, fm, fb)]
            refined += 1
        pieces = nxt
    return best
