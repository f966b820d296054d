"""An example mpcbench plugin.

- ``omni``: an omnidirectional robot (body-frame velocities vx, vy and the turn rate omega),
  written once as CasADi expressions like mpcbench's own models. It has no closed-form flow
  here, so mpcbench's plant integrates it with CVODES.
- ``ipopt-ms-lbfgs``: IPOPT on the multiple-shooting NLP with a limited-memory (L-BFGS)
  Hessian instead of the exact one: mpcbench's own ``ipopt-ms`` record with other settings.
  A backend of one's own would instead point ``route`` at a ``module:Class`` that implements
  ``mpcbench.solvers.base.Backend`` (``setup(problem)``, ``solve(state, goal)``).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import casadi as ca

from mpcbench.solvers.models import Model
from mpcbench.solvers.registry import REGISTRY, BackendSpec


def _omni_rhs(x: Any, u: Any) -> Any:
    c, s = ca.cos(x[2]), ca.sin(x[2])
    return ca.vertcat(c * u[0] - s * u[1], s * u[0] + c * u[1], u[2])


def omni() -> Model:
    """The omnidirectional robot."""
    return Model(name="omni", states=("x", "y", "theta"), controls=("vx", "vy", "omega"), rhs=_omni_rhs,
                 units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
                 description="omnidirectional robot (example plugin): body-frame vx, vy and omega")


def ipopt_ms_lbfgs() -> BackendSpec:
    """ipopt-ms with IPOPT's limited-memory Hessian approximation."""
    base = REGISTRY["ipopt-ms"]
    settings = {profile: dict(s) | {"ipopt.hessian_approximation": "limited-memory"}
                for profile, s in base.settings.items()}
    return replace(base, settings=settings, reference="ipopt-ms",
                   description="IPOPT, multiple shooting, L-BFGS Hessian (example plugin)")
