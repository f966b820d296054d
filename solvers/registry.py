"""One record per backend: everything else about a backend is derived from it.

A ``BackendSpec`` holds how to build the backend (its route), the packages it needs and the
extra that installs them, its QP form, its solver settings per tolerance profile and its
quirks as data. Availability (``importlib.util.find_spec``, no native library imported), the
install hints, the package versions in run.json, the settings table of the report and the
speed ratios all read these records.

QP backends come from ``QP_ROUTES``: one row per QP route, expanded to ``sqp-<route>`` and
``rti-<route>`` (cvxpy routes: real-time iteration only, named ``cvxpy-<solver>``). Adding a
QP route is one module under ``solvers/qp/`` and one row here.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from mpcbench.solvers import plugins
from mpcbench.solvers.base import Backend, SolverNotFound

# Tolerance profiles (qpbenchmark's idea): every record maps each to its solver's own options.
PROFILES = ("default", "high-accuracy", "low-accuracy")
# Warm-start policies: the previous solution shifted by one stage, the previous solution as it
# was, or nothing (primal and, where the solver takes them, dual).
WARM_STARTS = ("shifted", "previous", "cold")
Settings = Mapping[str, Mapping[str, Any]]  # profile -> solver settings


@dataclass(frozen=True)
class Package:
    """A Python package a backend needs: its import name and its distribution name."""

    module: str
    dist: str = ""

    @property
    def name(self) -> str:
        """The distribution name (what pip installs, what run.json versions)."""
        return self.dist or self.module


CASADI = Package("casadi")


@dataclass(frozen=True)
class QpRoute:
    """A QP solver route for the linearized problem: one row of ``QP_ROUTES``.

    Attributes
    ----------
    name : route name, the ``<qp>`` of ``sqp-<qp>`` / ``rti-<qp>``
    factory : ``"module:Class"``, constructed as ``Class(settings, quirks, **args)``
    form : ``"sparse"`` (states and controls) or ``"condensed"`` (controls only)
    requires : packages beyond CasADi
    extra : the ``pip install 'mpcbench[extra]'`` that brings them
    settings : the solver's settings under the default profile
    rti_settings : overrides of the default profile in real-time iteration (one QP per step)
    profiles : overrides per other profile (``high-accuracy``, ``low-accuracy``); a route whose
        solver has no tolerance to set says so with the quirk ``exact``
    args : further constructor arguments (which solver a wrapper calls, ...)
    quirks : what the route must work around, as flags its module reads
    reference : the route this one's speed is reported against (``None``: IPOPT's multiple
        shooting; ``DIRECT``: the direct route of the solver a wrapper calls, else OSQP's)
    modes : ``("sqp", "rti")``, or ``("rti",)`` for routes named by themselves
    what : one line for ``mpcbench solvers``
    time_limit : the QP solver's own wall-time limit [s] (a setting), set to a step's compute
        budget; empty where the solver has none

    """

    name: str
    factory: str
    form: str
    requires: tuple[Package, ...] = ()
    extra: str = ""
    settings: Mapping[str, Any] = field(default_factory=dict)
    rti_settings: Mapping[str, Any] = field(default_factory=dict)
    profiles: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    args: Mapping[str, Any] = field(default_factory=dict)
    quirks: frozenset[str] = frozenset()
    reference: str | None = "osqp"
    modes: tuple[str, ...] = ("sqp", "rti")
    what: str = ""
    time_limit: str = ""


@dataclass(frozen=True)
class BackendSpec:
    """Everything known about one named backend.

    Attributes
    ----------
    route : ``"module:Class"`` of the backend, imported only when it is created
    options : structural keyword arguments of the backend (transcription, mode, ...)
    settings : solver settings per tolerance profile (``PROFILES``), passed as ``settings=``
    requires : packages the backend needs (CasADi included)
    extra : the ``pip install 'mpcbench[extra]'`` that brings them
    qp : the QP route, for the linearized backends
    quirks : flags the backend's module reads
    reference : the backend whose speed this one is reported against in the same run
    description : one line for ``mpcbench solvers``
    cold_drops : settings that make no sense without a warm start, left out under ``cold``
    hint : how to install it, where that is not a pip extra
    lacks : problem features (``OcpProblem`` fields, or ``track``: a reference along the
        horizon, shape (N + 1, nx), as ``solve``'s goal) it does not implement; a scenario that
        uses one is refused with one line when the grid is loaded (``rejects``)
    time_limit : the solver's own wall-time limit [s] (a setting), set to a step's compute
        budget (``budget_ms``); empty where it has none (the harness's budget still holds)

    """

    route: str
    options: Mapping[str, Any] = field(default_factory=dict)
    settings: Settings = field(default_factory=lambda: {p: {} for p in PROFILES})
    requires: tuple[Package, ...] = (CASADI,)
    extra: str = ""
    qp: QpRoute | None = None
    quirks: frozenset[str] = frozenset()
    reference: str | None = None
    description: str = ""
    cold_drops: tuple[str, ...] = ()
    hint: str = ""
    lacks: Mapping[str, str] = field(default_factory=dict)
    limit: str = ""  # what keeps its answers from a profile's judge whatever its settings (empty: nothing)
    time_limit: str = ""

    def own_limit(self) -> str:
        """How the solver itself keeps a compute budget, in words (the settings table, ``mpcbench solvers``)."""
        parts = [f"{self.time_limit} [s]"] if self.time_limit else []
        if self.qp is not None:
            if self.options.get("mode") == "sqp":
                parts.append("the SQP loop stops once the budget is spent")
            if self.qp.time_limit:
                parts.append(f"the QP's {self.qp.time_limit} [s]")
        return "; ".join(parts) or "none: the harness's budget only"

    def rejects(self, problem: Any, track: bool = False) -> str | None:
        """Why this backend cannot solve ``problem`` (a feature it lacks is in use), or ``None``."""
        uses = {"obstacle_substeps": bool(problem.obstacle_substeps and problem.obstacles),
                "full_weights": not problem.diagonal_weights,
                "terminal_box": problem.terminal_min is not None, "track": track}
        shown = {"obstacle_substeps": f"obstacle_substeps = {problem.obstacle_substeps}",
                 "full_weights": "a non-diagonal weight matrix", "terminal_box": "a terminal box",
                 "track": "a track"}
        for feature, why in self.lacks.items():
            if uses.get(feature):
                return f"{shown[feature]}: {why}"
        return None

    @property
    def qp_form(self) -> str:
        """The QP form (``sparse``/``condensed``), or ``nlp`` for the NLP backends."""
        return self.qp.form if self.qp else "nlp"

    def settings_for(self, profile: str = "default", warm_start: str = "shifted") -> dict[str, Any]:
        """The effective solver settings under ``profile`` and warm-start policy ``warm_start``."""
        check_policy(profile, warm_start)
        if profile not in self.settings:
            raise SolverNotFound(f"profile = {profile!r}: not declared for this backend; it has "
                                 f"{', '.join(self.settings)}")
        out = dict(self.settings[profile])
        if warm_start == "cold":
            out = {k: v for k, v in out.items() if k not in self.cold_drops}
        return out

    def describe(self) -> dict[str, Any]:
        """Plain data for run.json and the report's settings tables (every profile)."""
        return {"route": self.qp.factory if self.qp else self.route, "qp_form": self.qp_form,
                "packages": [p.name for p in self.requires], "extra": self.extra,
                "options": dict(self.options), "settings": self.settings_for(),
                "profiles": {p: self.settings_for(p) for p in self.settings},
                "quirks": sorted(self.quirks | (self.qp.quirks if self.qp else frozenset())),
                "reference": self.reference, "limit": self.limit, "time_limit": self.own_limit()}


def check_policy(profile: str, warm_start: str) -> None:
    """Raise ``SolverNotFound`` naming an unknown profile or warm-start policy."""
    if profile not in PROFILES:
        raise SolverNotFound(f"profile = {profile!r}: expected one of {', '.join(PROFILES)}")
    if warm_start not in WARM_STARTS:
        raise SolverNotFound(f"warm_start = {warm_start!r}: expected one of {', '.join(WARM_STARTS)}")


# -- the NLP backends ---------------------------------------------------------------------------
# The reference code's IPOPT settings (DESIGN.md): its max_iter is 100.
# record_time: CasADi's own wall time of the solve (t_wall_total), the reported_time_s column.
_IPOPT = {"print_time": False, "record_time": True, "error_on_fail": False, "ipopt.max_iter": 100,
          "ipopt.print_level": 0,
          "ipopt.sb": "yes", "ipopt.acceptable_tol": 1e-8, "ipopt.acceptable_obj_change_tol": 1e-6}
# IPOPT warm started from the shifted previous primal-dual solution: measured on fig7 and
# fig8-9 it cuts the median step time by 25-30% with the same closed-loop outcome, where JIT
# code generation saved nothing (IPOPT's own overhead dominates) and cost seconds of build.
_IPOPT_WARM = _IPOPT | {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                        "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6}
# fatrop warm started: CasADi's fatrop interface takes the primal guess but neither
# multipliers nor fatrop's warm_start_init_point, so the barrier starts small instead
# (mu_init 1e-4, IPOPT's warm-start value). Measured closed loop, median step against fatrop's
# own default (0.1): fig7 1074 -> 757 us (6 -> 3 iterations at the end), fig8-9 1318 -> 929 us,
# fig6 1045 -> 752 us, same steps and final errors; 1e-3 and 1e-5 were no better.
_FATROP: dict[str, Any] = {"print_time": False, "record_time": True, "error_on_fail": False,
                           "fatrop.print_level": 0,
                           "fatrop.mu_init": 1e-4}
# bound_relax_factor: IPOPT relaxes bounds by 1e-8 by default, so its controls overshoot them by
# as much (measured: 1.5e-8 on fig7), beyond the high-accuracy profile's tolerance.
_IPOPT_HIGH = {"ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-10, "ipopt.max_iter": 500,
               "ipopt.bound_relax_factor": 1e-12}
_IPOPT_LOW = {"ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-3, "ipopt.acceptable_obj_change_tol": 1e-4}
_IPOPT_PROFILES = {"default": _IPOPT_WARM, "high-accuracy": _IPOPT_WARM | _IPOPT_HIGH,
                   "low-accuracy": _IPOPT_WARM | _IPOPT_LOW}
_FATROP_PROFILES: dict[str, dict[str, Any]] = {
    "default": _FATROP, "high-accuracy": _FATROP | {"fatrop.tol": 1e-10, "fatrop.max_iter": 500},
    "low-accuracy": _FATROP | {"fatrop.tol": 1e-4}}
_IPOPT_COLD = ("ipopt.warm_start_init_point", "ipopt.mu_init", "ipopt.warm_start_bound_push",
               "ipopt.warm_start_mult_bound_push")

_NLP = "mpcbench.solvers.nlp:NlpBackend"
_IPOPT_TIME = "ipopt.max_wall_time"  # fatrop has no time limit (iterations only)
REGISTRY: dict[str, BackendSpec] = {
    "ipopt-ss": BackendSpec(
        _NLP, {"transcription": "single", "solver": "ipopt", "warm_start_multipliers": True},
        _IPOPT_PROFILES, reference="ipopt-ms", cold_drops=_IPOPT_COLD, time_limit=_IPOPT_TIME,
        description="IPOPT on the single-shooting NLP (controls only), primal-dual warm start"),
    "ipopt-ms": BackendSpec(
        _NLP, {"transcription": "multiple", "solver": "ipopt", "warm_start_multipliers": True},
        _IPOPT_PROFILES, cold_drops=_IPOPT_COLD, time_limit=_IPOPT_TIME,
        description="IPOPT on the multiple-shooting NLP (states and controls), primal-dual warm start"),
    "fatrop-ms": BackendSpec(
        _NLP, {"transcription": "multiple", "solver": "fatrop"}, _FATROP_PROFILES,
        reference="ipopt-ms",
        description="fatrop (structure-exploiting interior point) on the multiple-shooting NLP"),
}

# The same NLPs with CasADi's JIT: every function compiled by gcc at setup (about 1.5 s per
# episode for fig7 here), so that its cost and its gain are both measured.
_JIT = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}}
for _name in ("ipopt-ms", "ipopt-ss", "fatrop-ms"):
    _twin = REGISTRY[_name]
    REGISTRY[f"{_name}-jit"] = BackendSpec(
        _twin.route, _twin.options, {p: dict(v) | _JIT for p, v in _twin.settings.items()}, _twin.requires,
        reference=_name, cold_drops=_twin.cold_drops, time_limit=_twin.time_limit,
        description=_twin.description + "; CasADi JIT-compiled with gcc")

# acados is built from source (`make acados`); its records carry acados' own option names.
_ACADOS_TOLS = ("nlp_solver_tol_stat", "nlp_solver_tol_eq", "nlp_solver_tol_ineq", "nlp_solver_tol_comp",
                "qp_solver_tol_stat", "qp_solver_tol_eq", "qp_solver_tol_ineq", "qp_solver_tol_comp")
_ACADOS_PROFILES: dict[str, dict[str, Any]] = {
    "default": {}, "high-accuracy": dict.fromkeys(_ACADOS_TOLS, 1e-10) | {"nlp_solver_max_iter": 200},
    "low-accuracy": dict.fromkeys(_ACADOS_TOLS, 1e-4)}
for _mode, _what in (("rti", "SQP-RTI (its first step by SQP to convergence)"),
                     ("sqp", "SQP with merit backtracking")):
    REGISTRY[f"acados-{_mode}"] = BackendSpec(
        "mpcbench.solvers.acados_:AcadosBackend", {"mode": _mode}, _ACADOS_PROFILES,
        (CASADI, Package("acados_template"), Package("pytera")), "",
        reference="rti-osqp" if _mode == "rti" else "ipopt-ms",
        hint="make acados (builds acados from source and installs acados_template)",
        # acados' libhpipm.so and CasADi's share a soname: whichever loads first serves both, so
        # an acados episode runs in a worker of its own (measured: sqp-hpipm failed after one)
        quirks=frozenset({"own_process"}),
        # acados' timeout is a code-generation option (one build per budget); RTI solves one QP
        time_limit="timeout_max_time" if _mode == "sqp" else "",
        description=f"acados {_what}, PARTIAL_CONDENSING_HPIPM, ERK, Gauss-Newton; C code generated per problem")

# Why an RTI backend's steps miss the default judge at times whatever its QP's tolerance: one QP
# per step is one Newton step of the NLP. Measured with --quality all on fig7 / fig8-9, every RTI
# route alike (OSQP, PIQP, HPIPM, Clarabel, DAQP, quadprog, HiGHS, SCS, ProxQP, cvxpy, acados):
# 59-72 % / 85-87 % of the steps accurate, p95 suboptimality 5e-5 and violation 1.7e-6 at worst,
# where every SQP route reaches 94-100 %. The verdict counts it (accurate steps).
RTI_LIMIT = ("one QP per step (a single Newton step of the NLP): p95 suboptimality about 5e-5 and "
             "violation about 2e-6 on fig7, whatever the QP's tolerance; the judge counts it")
REGISTRY["acados-rti"] = replace(REGISTRY["acados-rti"], limit=RTI_LIMIT)
# acados tuned as its authors advise for speed: HPIPM's SPEED mode and partial condensing to 5
# stages (the horizon's own length where it is shorter). Measured on fig7's closed loop: acados'
# own time 0.68x the default's, the controls within 4e-7.
ACADOS_TUNED = {"qp_solver_cond_N": 5, "hpipm_mode": "SPEED"}
for _mode in ("rti", "sqp"):
    _base = REGISTRY[f"acados-{_mode}"]
    REGISTRY[f"acados-{_mode}-tuned"] = replace(
        _base, settings={p: dict(v) | ACADOS_TUNED for p, v in _base.settings.items()},
        reference=f"acados-{_mode}", description=_base.description + "; tuned: HPIPM SPEED, condensed to 5 stages")

# -- the QP routes ----------------------------------------------------------------------------------
_OSQP = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6,
         "polishing": True,  # an active-set refinement: exact solutions for the SQP's fixed point
         "warm_starting": True, "max_iter": 10000}
# RTI applies one QP per step. Polishing changes nothing measurable in closed loop (fig7/fig8-9:
# same steps, final error within 2e-4) and costs time; so does OSQP's data scaling, which it redoes
# at every matrix update (without it the median step fell 218 -> 170 us on fig7, 311 -> 230 us on
# fig8-9 with rti-osqp-codegen). Its tolerance aims at the default profile's judge (violation 1e-6,
# suboptimality 1e-5): at eps 1e-5 the accurate steps were 47 / 82 / 65 % on fig7 / fig8-9 / fig6,
# at 1e-7 72 / 85 / 90 % with the same closed loops.
_OSQP_RTI = {"polishing": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "check_termination": 5, "scaling": 0}
_OSQP_PROFILES = {"high-accuracy": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 50000},
                  "low-accuracy": {"eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": False}}


def _eps(high: float, low: float, *names: str) -> dict[str, dict[str, float]]:
    """Profile overrides that set every tolerance ``names`` to ``high`` / ``low``."""
    return {"high-accuracy": dict.fromkeys(names, high), "low-accuracy": dict.fromkeys(names, low)}


# HPIPM's options as acados sets them (ocp_qp_hpipm.c overwrites the mode's defaults with these) in
# acados-rti-tuned's mode, with its partial condensing, and the interior point started at zero
HPIPM_AS_ACADOS = {"mode": "speed", "cond_N": 5, "warm_start": 0, "iter_max": 50, "tol_stat": 1e-6,
                   "tol_eq": 1e-8, "tol_ineq": 1e-8, "tol_comp": 1e-8, "alpha_min": 1e-8, "mu0": 1.0,
                   "var_init_scheme": 1}

DIRECT = "<direct>"  # a wrapper's reference: the solver's own direct route where there is one, else OSQP's


def _qpsolvers(solver: str, module: str, form: str = "sparse", settings: Mapping[str, Any] | None = None,
               quirks: frozenset[str] = frozenset(), why: str = "",
               profiles: Mapping[str, Mapping[str, Any]] | None = None, time_limit: str = "") -> QpRoute:
    """A row for one solver behind qpsolvers; its speed is reported against its direct route if any."""
    return QpRoute(f"qpsolvers-{solver}", "mpcbench.solvers.qp.qpsolvers_:QpsolversRoute", form,
                   (Package("qpsolvers"), Package(module)), "qpsolvers", settings or {},
                   profiles=profiles or {}, args={"solver": solver, "form": form}, quirks=quirks,
                   reference=DIRECT, time_limit=time_limit,
                   what=f"{form} QP through qpsolvers -> {solver}{why}")


# Which QP each qpsolvers solver gets: dense active-set solvers (daqp, quadprog) and ProxQP's
# dense backend are built for small dense QPs, so they get the condensed QP; the interior-point
# and first-order solvers get the sparse one. HiGHS's active-set QP solver reports a solve error
# on the sparse form (its Hessian is only semidefinite: x_N carries no weight) and solves the
# condensed one; through qpsolvers it reports no solution when a bound is infinite, takes only
# sparse matrices and has no warm start. It was seen to cycle without end on one fig6 QP:
# bounded, so that a hang becomes a failed step rather than a stuck run.
QP_ROUTES: tuple[QpRoute, ...] = (
    QpRoute("osqp", "mpcbench.solvers.qp.osqp_:OsqpRoute", "sparse", (Package("osqp"),), "osqp", _OSQP, _OSQP_RTI,
            _OSQP_PROFILES, reference=None, what="sparse QP through the OSQP API (in-place updates, warm start)",
            time_limit="time_limit"),
    # HPIPM's stopping tests: stationarity, equalities, inequalities, complementarity. Its "robust" mode
    # at 1e-10 hit iter_max on every fig8-9 QP (the episode ended stuck); "balance" converges.
    QpRoute("hpipm", "mpcbench.solvers.qp.hpipm_:HpipmRoute", "sparse", (), "", {"mode": "speed", "iter_max": 100},
            profiles={"high-accuracy": {"mode": "balance", "iter_max": 200, "res_g_max": 1e-10,
                                        "res_b_max": 1e-10, "res_d_max": 1e-10, "res_m_max": 1e-10},
                      "low-accuracy": _eps(1e-10, 1e-4, "res_g_max", "res_b_max", "res_d_max",
                                           "res_m_max")["low-accuracy"]},
            what="stage-structured QP through CasADi's conic interface to HPIPM"),
    # HPIPM again, through its own C API (the library in CasADi's wheel, called by ctypes as acados
    # calls it in C) with the QP's data in generated C: what a structure-exploiting QP costs
    # without an interface layer. Its tolerances are HPIPM's own names. The QP is in the step from
    # the linearization point, and HPIPM is set as acados-rti-tuned sets it (SPEED mode with acados'
    # residual tolerances, mu0 and initialization, partial condensing to 5 stages, a cold start at
    # the point: zero): on fig7 4.3 interior-point iterations a steady step, where the QP in the
    # states themselves, warm-started from the last solution in BALANCE mode, took 5.3 (and HPIPM's
    # speed modes failed every QP of fig8-9 in that form).
    QpRoute("hpipm-c", "mpcbench.solvers.qp.hpipm_c:HpipmCRoute", "sparse", (), "", HPIPM_AS_ACADOS,
            profiles={"high-accuracy": {"mode": "balance", "iter_max": 200, "tol_stat": 1e-10, "tol_eq": 1e-10,
                                        "tol_ineq": 1e-10, "tol_comp": 1e-10},
                      "low-accuracy": {"tol_stat": 1e-4, "tol_eq": 1e-4, "tol_ineq": 1e-4, "tol_comp": 1e-4}},
            reference="hpipm",
            what="stage-structured QP through HPIPM's C API (ctypes on CasADi's libhpipm), linearization and "
                 "QP data in generated C (gcc)"),
    QpRoute("piqp", "mpcbench.solvers.qp.piqp_:PiqpRoute", "sparse", (Package("piqp"),), "qpsolvers",
            {"eps_abs": 1e-6, "eps_rel": 1e-6, "verbose": False, "compute_timings": True},
            profiles=_eps(1e-9, 1e-3, "eps_abs", "eps_rel"), quirks=frozenset({"no_warm_start"}),
            what="sparse QP through the PIQP API (pattern fixed at setup, values updated in place)"),
    _qpsolvers("clarabel", "clarabel", settings={"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
               profiles=_eps(1e-12, 1e-4, "tol_gap_abs", "tol_gap_rel", "tol_feas"), time_limit="time_limit"),
    _qpsolvers("daqp", "daqp", "condensed", profiles=_eps(1e-10, 1e-4, "primal_tol", "dual_tol")),
    _qpsolvers("highs", "highspy", "condensed",
               {"output_flag": False, "time_limit": 1.0, "qp_iteration_limit": 20000},
               frozenset({"finite_bounds", "sparse_only", "no_warm_start"}),
               profiles=_eps(1e-10, 1e-4, "primal_feasibility_tolerance", "dual_feasibility_tolerance"),
               time_limit="time_limit"),
    _qpsolvers("osqp", "osqp", settings={"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True},
               profiles=_OSQP_PROFILES, time_limit="time_limit"),
    _qpsolvers("piqp", "piqp", profiles=_eps(1e-9, 1e-3, "eps_abs", "eps_rel")),
    _qpsolvers("proxqp", "proxsuite", "condensed", {"eps_abs": 1e-9, "eps_rel": 0.0},
               profiles=_eps(1e-12, 1e-4, "eps_abs")),
    # quadprog (Goldfarb-Idnani, dense active set) has no tolerance: every profile is the same.
    _qpsolvers("quadprog", "quadprog", "condensed", quirks=frozenset({"exact"})),
    _qpsolvers("scs", "scs", settings={"eps_abs": 1e-7, "eps_rel": 1e-7},
               profiles=_eps(1e-9, 1e-4, "eps_abs", "eps_rel"), time_limit="time_limit_secs"),
    *(QpRoute(f"cvxpy-{solver}", "mpcbench.solvers.qp.cvxpy_:CvxpyRoute", "sparse",
              (Package("cvxpy"), Package(solver)), "cvxpy", settings, profiles=profiles, args={"solver": solver},
              modes=("rti",), time_limit="time_limit",
              what=f"the QP built once in cvxpy with Parameters (DPP) -> {solver}")
      for solver, settings, profiles in (
          ("osqp", {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True}, _OSQP_PROFILES),
          ("clarabel", {}, _eps(1e-10, 1e-4, "tol_gap_abs", "tol_gap_rel", "tol_feas")))),
)
_MODES = {"sqp": "SQP to convergence", "rti": "real-time iteration"}


def _reference(route: QpRoute, mode: str) -> str:
    if route.reference is None:
        return "ipopt-ms"
    if route.reference == DIRECT:
        solver = route.args.get("solver")
        direct = any(r.name == solver and r.reference != DIRECT for r in QP_ROUTES)
        return f"{mode}-{solver if direct else 'osqp'}"
    return f"{mode}-{route.reference}"


def _qp_backends(route: QpRoute) -> dict[str, BackendSpec]:
    out = {}
    for mode in route.modes:
        name = route.name if route.modes == ("rti",) else f"{mode}-{route.name}"
        reference = _reference(route, mode)
        default = dict(route.settings) | (dict(route.rti_settings) if mode == "rti" else {})
        settings = {p: dict(route.settings) | dict(route.profiles.get(p, {})) if p != "default" else default
                    for p in PROFILES}
        out[name] = BackendSpec("mpcbench.solvers.sqp:SqpBackend", {"mode": mode}, settings,
                                (CASADI, *route.requires), route.extra, route, reference=reference,
                                description=f"{_MODES[mode]}, {route.what}",
                                limit=RTI_LIMIT if mode == "rti" else "")
    return out


for _route in QP_ROUTES:
    REGISTRY.update(_qp_backends(_route))

# The direct sparse routes again, with the linearization and the QP's values in CasADi-generated
# C (solvers/compiled.py, gcc, cached in the build folder per structure); the uncompiled twins
# stay, so that the report shows what compilation buys.
for _name in ("sqp-osqp", "rti-osqp", "sqp-piqp", "rti-piqp"):
    _twin = REGISTRY[_name]
    REGISTRY[f"{_name}-codegen"] = replace(
        _twin, options=dict(_twin.options) | {"compiled": True}, reference=_name,
        description=_twin.description + "; linearization and QP data in generated C (gcc)")


# HPIPM's C route again on the HPIPM and BLASFEO that ``make acados`` builds from acados' source
# tree, BLASFEO's kernels chosen for this machine (CasADi's wheel ships generic ones): what the
# build buys. Their sonames are CasADi's, so each episode runs in a process of its own.
for _mode in ("rti", "sqp"):
    _twin = REGISTRY[f"{_mode}-hpipm-c"]
    assert _twin.qp is not None
    REGISTRY[f"{_mode}-hpipm-c-native"] = replace(
        _twin, qp=replace(_twin.qp, args={"native": True}), requires=(*_twin.requires, Package("acados_template")),
        quirks=_twin.quirks | {"own_process"}, reference=f"{_mode}-hpipm-c",
        hint="make acados (builds HPIPM and BLASFEO for this machine with acados)",
        description=_twin.description.replace("CasADi's libhpipm", "HPIPM and BLASFEO built for this machine"))


# Instruments: backends that measure the harness rather than solve (bench/ uses them like any
# backend). Kept out of REGISTRY, so that "all", the solver lists and the tests over every
# solver never include them; every lookup below finds them.
INSTRUMENTS: dict[str, BackendSpec] = {
    "null": BackendSpec("mpcbench.solvers.null:NullBackend", requires=(),
                        description="instrument, not a solver: the shifted previous plan at once"),
}


def spec_of(name: str) -> BackendSpec | None:
    """The record of a backend or instrument, or ``None``."""
    return REGISTRY.get(name) or INSTRUMENTS.get(name)


def register(name: str, spec: BackendSpec) -> None:
    """Add (or replace) a backend; used by plug-ins and by tests."""
    REGISTRY[name] = spec


# a plugin's backends join REGISTRY; the instruments' names are taken too
plugins.target(plugins.BACKEND_GROUP, REGISTRY, BackendSpec, reserved=INSTRUMENTS)


def unregister(name: str) -> None:
    """Remove a backend added with ``register``."""
    REGISTRY.pop(name, None)


def packages() -> list[str]:
    """Distribution names of every package any backend may use (run.json records their versions)."""
    return sorted({p.name for spec in REGISTRY.values() for p in spec.requires})


def missing_modules(name: str) -> list[str]:
    """Modules the backend needs that cannot be found (empty when available)."""
    spec = spec_of(name)
    assert spec is not None, name
    return [p.module for p in spec.requires if importlib.util.find_spec(p.module) is None]


def is_available(name: str) -> bool:
    """Whether every package ``name`` needs is installed."""
    return not missing_modules(name)


def available() -> list[str]:
    """Names of the installed backends, in registry order."""
    return [n for n in REGISTRY if is_available(n)]


def install_hint(name: str) -> str:
    """How to install what ``name`` is missing."""
    spec, missing = spec_of(name), missing_modules(name)
    assert spec is not None, name
    if spec.hint:
        return spec.hint
    return f"pip install 'mpcbench[{spec.extra}]'" if spec.extra else f"pip install {' '.join(missing)}"


def check_name(name: str) -> None:
    """Raise ``SolverNotFound`` for an unknown or uninstalled backend, with close matches or install hint."""
    if name in INSTRUMENTS:
        return
    if name not in REGISTRY:
        plugins.load()  # a plugin's backend (entry point group mpcbench.backends)
    if name not in REGISTRY:
        close = difflib.get_close_matches(name, list(REGISTRY), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(REGISTRY)}"
        raise SolverNotFound(f"solver = {name!r}: unknown backend{hint}")
    missing = missing_modules(name)
    if missing:
        raise SolverNotFound(
            f"solver = {name!r}: not installed (missing {', '.join(missing)}); "
            f"install with {install_hint(name)}; installed: {', '.join(available())}"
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


def _load(factory: str) -> Any:
    module_name, cls_name = factory.split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def create(name: str, profile: str = "default", warm_start: str = "shifted",
           budget_s: float | None = None) -> Backend:
    """Instantiate the backend ``name`` with its settings for ``profile`` and the policy ``warm_start``.

    ``budget_s``: a step's compute budget on this machine, given to the solver's own time
    limits (``BackendSpec.time_limit``, ``QpRoute.time_limit``, the SQP loop).
    """
    check_name(name)
    spec = spec_of(name)
    assert spec is not None, name
    settings = spec.settings_for(profile, warm_start)
    cls = _load(spec.route)
    if spec.qp is not None:
        if budget_s is not None and spec.qp.time_limit:
            settings[spec.qp.time_limit] = min(budget_s, settings.get(spec.qp.time_limit, budget_s))
        route = _load(spec.qp.factory)(settings, spec.qp.quirks, **spec.qp.args)
        route.warm_start = warm_start
        budget = {"budget_s": budget_s} if budget_s is not None else {}
        backend: Backend = cls(name=name, route=route, warm_start=warm_start, **spec.options, **budget)
    else:
        if budget_s is not None and spec.time_limit:
            settings[spec.time_limit] = budget_s
        backend = cls(name=name, settings=settings, warm_start=warm_start, **spec.options)
    return backend


def describe(names: list[str]) -> dict[str, dict[str, Any]]:
    """The records of ``names`` as plain data (run.json's ``backends``)."""
    return {n: spec.describe() for n in names if (spec := spec_of(n)) is not None}
