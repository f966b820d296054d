"""Discretization of a model: Euler, the textbook RK4, and the plant used in closed loop.

The paper's eq. (7) prints ``k2 = X_k + dt/2 k1 + f(...)``, which is not a Runge-Kutta
stage; we use the classical RK4 (each stage evaluates ``f`` at the intermediate state).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from mpcbench.solvers.buffered import Buffered
from mpcbench.solvers.models import Model

Rhs = Callable[[Any, Any], Any]


def euler(f: Rhs, x: Any, u: Any, dt: Any) -> Any:
    """One explicit Euler step."""
    return x + dt * f(x, u)


def rk4(f: Rhs, x: Any, u: Any, dt: Any) -> Any:
    """One classical fourth-order Runge-Kutta step."""
    k1 = f(x, u)
    k2 = f(x + dt / 2 * k1, u)
    k3 = f(x + dt / 2 * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


INTEGRATORS: dict[str, Callable[[Rhs, Any, Any, Any], Any]] = {"euler": euler, "rk4": rk4}
PLANT_METHODS = ("exact", "cvodes", "euler", "rk4")
CVODES_TOL = 1e-12  # abstol and reltol of the CVODES plant


def discretize(model: Model, integrator: str, dt: float | None = None) -> ca.Function:
    """Discrete dynamics ``F(x, u) -> x+`` as an SX function.

    With ``dt=None`` the step length is a third input: ``F(x, u, h)``.
    """
    step = INTEGRATORS[integrator]
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    if dt is None:
        h = ca.SX.sym("h")
        return ca.Function("F", [x, u, h], [step(model.rhs, x, u, h)], ["x", "u", "h"], ["xf"])
    return ca.Function("F", [x, u], [step(model.rhs, x, u, dt)], ["x", "u"], ["xf"])


class Plant:
    """The simulated robot: integrates the model independently of any controller.

    ``method="exact"`` uses the model's closed-form flow (the unicycle and the bicycle have
    one); ``"cvodes"`` integrates the model with CasADi's CVODES at ``CVODES_TOL`` (for models
    without a closed form); ``"euler"`` or ``"rk4"`` integrate one step of length ``dt`` with
    that scheme.
    """

    def __init__(self, model: Model, method: str, dt: float) -> None:
        if method not in PLANT_METHODS:
            raise ValueError(f"plant = {method!r}: expected one of {', '.join(PLANT_METHODS)}")
        if method == "exact" and model.exact_flow is None:
            raise ValueError(f"plant = 'exact': model {model.name!r} has no exact solution")
        self.model = model
        self.method = method
        self.dt = dt
        self._F = discretize(model, method) if method in INTEGRATORS else None
        self._cvodes: dict[tuple[float, ...], ca.Function] = {}
        self._cvodes_any: dict[str, ca.Function] = {}
        if self._F is not None:  # one sample period through the buffer API (no DM conversion per step)
            xu = ca.SX.sym("xu", model.nx + model.nu)
            self._step = Buffered(ca.Function("plant_step", [xu], [self._F(xu[: model.nx], xu[model.nx:], dt)]))

    def _integrator(self, taus: tuple[float, ...]) -> ca.Function:
        """CVODES from t = 0 with output at ``taus`` (cached per grid)."""
        if taus not in self._cvodes:
            x, u = ca.SX.sym("x", self.model.nx), ca.SX.sym("u", self.model.nu)
            dae = {"x": x, "p": u, "ode": self.model.rhs(x, u)}
            self._cvodes[taus] = ca.integrator("plant", "cvodes", dae, 0.0, list(taus),
                                               {"abstol": CVODES_TOL, "reltol": CVODES_TOL})
        return self._cvodes[taus]

    def _scaled(self) -> ca.Function:
        """CVODES over s in [0, 1] of ``tau * rhs``, tau a parameter: one integrator for any time."""
        if "scaled" not in self._cvodes_any:
            x, u, tau = ca.SX.sym("x", self.model.nx), ca.SX.sym("u", self.model.nu), ca.SX.sym("tau")
            dae = {"x": x, "p": ca.vertcat(u, tau), "ode": tau * self.model.rhs(x, u)}
            self._cvodes_any["scaled"] = ca.integrator("plant_tau", "cvodes", dae, 0.0, 1.0,
                                                       {"abstol": CVODES_TOL, "reltol": CVODES_TOL})
        return self._cvodes_any["scaled"]

    def flow(self, x: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
        """State after holding ``u`` for ``tau`` seconds from ``x`` (0 <= tau <= dt)."""
        if self.method == "exact":
            assert self.model.exact_flow is not None
            return self.model.exact_flow(x, u, tau)
        if self.method == "cvodes":
            if tau <= 0:
                return np.array(x, dtype=float)
            return np.asarray(self._scaled()(x0=x, p=np.concatenate([u, [tau]]))["xf"]).ravel()
        assert self._F is not None
        return np.asarray(self._F(x, u, tau)).ravel()

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State one sample period later."""
        if self._F is None:
            return self.flow(x, u, self.dt)
        return self._step(x, u).copy()

    def paths(self, xs: np.ndarray, us: np.ndarray, samples: int) -> np.ndarray:
        """States at ``samples + 1`` evenly spaced times over each of K periods, both ends included.

        Shapes: (K, nx), (K, nu) -> (K, samples + 1, nx).
        """
        taus = self.dt * np.arange(samples + 1) / samples
        if self.method == "exact":
            assert self.model.exact_flow is not None
            return self.model.exact_flow(xs[:, None, :], us[:, None, :], taus[None, :])
        if self.method == "cvodes":
            F = self._integrator(tuple(float(t) for t in taus[1:]))
            out = [np.vstack([x, np.asarray(F(x0=x, p=u)["xf"]).T]) for x, u in zip(xs, us, strict=True)]
            return np.array(out).reshape(len(xs), samples + 1, self.model.nx)
        assert self._F is not None
        # one call over every (period, time) pair: CasADi maps a function over inputs that are
        # horizontal multiples of its own (about 40x faster than a call per point)
        k, n = len(xs), samples + 1
        out = self._F(np.repeat(xs, n, axis=0).T, np.repeat(us, n, axis=0).T, np.tile(taus, k)[None, :])
        return np.asarray(out).T.reshape(k, n, self.model.nx)
