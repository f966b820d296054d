"""Backend names -> factories, availability without importing native libraries."""

from __future__ import annotations

import difflib
import importlib
import importlib.util
from dataclasses import dataclass, field
from typing import Any

from solvers.base import Backend, SolverNotFound
from solvers.qp import form_of


@dataclass(frozen=True)
class BackendSpec:
    """How to build one named backend.

    Attributes
    ----------
    factory : ``"module:Class"``, imported only when the backend is created
    options : keyword arguments for the factory (variants are rows, not copied modules)
    requires : importable module names the backend needs
    extra : the ``pip install 'mpcbench[extra]'`` that brings them
    description : one line for ``mpcbench solvers``

    """

    factory: str
    options: dict[str, Any] = field(default_factory=dict)
    requires: tuple[str, ...] = ()
    extra: str = ""
    description: str = ""


REGISTRY: dict[str, BackendSpec] = {
    "ipopt-ss": BackendSpec(
        "solvers.nlp:NlpBackend",
        {"transcription": "single", "solver": "ipopt", "warm_start_multipliers": True},
        ("casadi",),
        description="IPOPT on the single-shooting NLP (controls only), primal-dual warm start",
    ),
    "ipopt-ms": BackendSpec(
        "solvers.nlp:NlpBackend",
        {"transcription": "multiple", "solver": "ipopt", "warm_start_multipliers": True},
        ("casadi",),
        description="IPOPT on the multiple-shooting NLP (states and controls), primal-dual warm start",
    ),
    "fatrop-ms": BackendSpec(
        "solvers.nlp:NlpBackend",
        {"transcription": "multiple", "solver": "fatrop"},
        ("casadi",),
        description="fatrop (structure-exploiting interior point) on the multiple-shooting NLP",
    ),
}


# qpsolvers solver name -> the module that brings it.
QPSOLVERS_MODULES = {
    "clarabel": "clarabel",
    "daqp": "daqp",
    "highs": "highspy",
    "osqp": "osqp",
    "piqp": "piqp",
    "proxqp": "proxsuite",
    "quadprog": "quadprog",
    "scs": "scs",
}
CVXPY_SOLVERS = ("osqp", "clarabel")


def _qp_backends() -> dict[str, BackendSpec]:
    out: dict[str, BackendSpec] = {}
    for mode, what in (("sqp", "SQP to convergence"), ("rti", "real-time iteration")):
        out[f"{mode}-osqp"] = BackendSpec(
            "solvers.sqp:SqpBackend", {"qp": "osqp", "mode": mode}, ("casadi", "osqp"), "osqp",
            f"{what}, sparse QP through the OSQP API (in-place updates, warm start)")
        out[f"{mode}-hpipm"] = BackendSpec(
            "solvers.sqp:SqpBackend", {"qp": "hpipm", "mode": mode}, ("casadi",), "",
            f"{what}, stage-structured QP through CasADi's conic interface to HPIPM")
        for solver, module in QPSOLVERS_MODULES.items():
            out[f"{mode}-qpsolvers-{solver}"] = BackendSpec(
                "solvers.sqp:SqpBackend", {"qp": f"qpsolvers-{solver}", "mode": mode},
                ("casadi", "qpsolvers", module), "qpsolvers",
                f"{what}, {form_of(solver)} QP through qpsolvers -> {solver}")
    for solver in CVXPY_SOLVERS:
        out[f"cvxpy-{solver}"] = BackendSpec(
            "solvers.sqp:SqpBackend", {"qp": f"cvxpy-{solver}", "mode": "rti"},
            ("casadi", "cvxpy", solver), "cvxpy",
            f"real-time iteration, the QP built once in cvxpy with Parameters (DPP) -> {solver}")
    return out


REGISTRY.update(_qp_backends())


def register(name: str, spec: BackendSpec) -> None:
    """Add (or replace) a backend; used by plug-ins and by tests."""
    REGISTRY[name] = spec


def unregister(name: str) -> None:
    """Remove a backend added with ``register``."""
    REGISTRY.pop(name, None)


def missing_modules(name: str) -> list[str]:
    """Modules the backend needs that cannot be found (empty when available)."""
    return [m for m in REGISTRY[name].requires if importlib.util.find_spec(m) is None]


def is_available(name: str) -> bool:
    """Whether every package ``name`` needs is installed."""
    return not missing_modules(name)


def available() -> list[str]:
    """Names of the installed backends, in registry order."""
    return [n for n in REGISTRY if is_available(n)]


def check_name(name: str) -> None:
    """Raise ``SolverNotFound`` for an unknown or uninstalled backend, with close matches or install hint."""
    if name not in REGISTRY:
        close = difflib.get_close_matches(name, list(REGISTRY), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(REGISTRY)}"
        raise SolverNotFound(f"solver = {name!r}: unknown backend{hint}")
    missing = missing_modules(name)
    if missing:
        extra = REGISTRY[name].extra
        how = f"pip install 'mpcbench[{extra}]'" if extra else f"pip install {' '.join(missing)}"
        raise SolverNotFound(
            f"solver = {name!r}: not installed (missing {', '.join(missing)}); "
            f"install with {how}; installed: {', '.join(available())}"
        )


def resolve(names: list[str]) -> list[str]:
    """Expand ``"all"`` to every available backend and check each name."""
    out: list[str] = []
    for name in names:
        for item in available() if name == "all" else [name]:
            check_name(item)
            if item not in out:
                out.append(item)
    return out


def create(name: str) -> Backend:
    """Instantiate the backend registered under ``name``."""
    check_name(name)
    spec = REGISTRY[name]
    module_name, cls_name = spec.factory.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    backend: Backend = cls(name=name, **spec.options)
    return backend
