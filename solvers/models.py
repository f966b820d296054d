"""Dynamics written once as CasADi expressions; more models plug into ``MODELS``."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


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

    """

    name: str
    states: tuple[str, ...]
    controls: tuple[str, ...]
    rhs: Callable[[Any, Any], Any]
    exact_flow: Callable[[np.ndarray, np.ndarray, Any], np.ndarray] | None = None
    position: tuple[int, int] = (0, 1)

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
)

MODELS: dict[str, Model] = {UNICYCLE.name: UNICYCLE}
