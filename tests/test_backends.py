"""Every backend against ipopt-ms on the paper's scenarios; unavailable ones are skipped with why."""

import warnings

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.solvers import registry
from mpcbench.solvers.base import SolverNotFound

warnings.filterwarnings("ignore", message=".*warm-start values.*")

# Backends that need a process of their own (acados: a second libhpipm.so) are tested apart,
# in their own processes (tests/test_acados.py).
ALL = [n for n in registry.REGISTRY if "own_process" not in registry.REGISTRY[n].quirks]
LINEARIZED = [n for n in ALL if n.startswith(("sqp-", "rti-", "cvxpy-"))]
SQP = [n for n in ALL if n.startswith("sqp-")]
_reference: dict[str, dict] = {}


def _require(name: str) -> None:
    missing = registry.missing_modules(name)
    if missing:
        pytest.skip(f"{name}: not installed (missing {', '.join(missing)})")


def _ipopt(scenario: str) -> dict:
    if scenario not in _reference:
        ep = run_episode(builtin(scenario)[0], "ipopt-ms")
        _reference[scenario] = {"summary": ep.summary, "first": ep.steps[0]}
    return _reference[scenario]


@pytest.mark.parametrize("scenario", ["fig6", "fig7"])
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n.endswith("-jit") else n
                                  for n in ALL])  # compiling takes 8 s an episode
def test_same_closed_loop_outcome_as_ipopt(name, scenario):
    _require(name)
    ref = _ipopt(scenario)["summary"]
    s = run_episode(builtin(scenario)[0], name).summary
    assert s["status"] == "converged", (name, s["status"])
    assert abs(s["steps"] - ref["steps"]) <= 3, (name, s["steps"], ref["steps"])
    assert s["final_error"] <= 1e-2


@pytest.mark.parametrize("scenario", ["fig7", "fig8-9"])
@pytest.mark.parametrize("name", SQP)
def test_sqp_first_plan_matches_ipopt(name, scenario):
    _require(name)
    sc = builtin(scenario)[0]
    ref = registry.create("ipopt-ms")
    ref.setup(sc.problem)
    want = ref.solve(np.array(sc.start), np.array(sc.problem.goal))
    backend = registry.create(name)
    backend.setup(sc.problem)
    got = backend.solve(np.array(sc.start), np.array(sc.problem.goal))
    assert got.status == "solved", got.native_status
    np.testing.assert_allclose(got.u_plan, want.u_plan, atol=1e-4)
    assert got.cost == pytest.approx(want.cost, rel=1e-6)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n.endswith("-highs") else n
                                  for n in LINEARIZED])  # HiGHS takes 7 s here: `make test-slow`
def test_linearized_obstacle_keeps_the_robot_out(name):
    _require(name)
    sc = builtin("fig8-9")[0]
    ref = _ipopt("fig8-9")["summary"]
    ep = run_episode(sc, name)
    at_samples = [sc.problem.clearance(r["x"], r["y"]) for r in ep.steps]
    assert min(at_samples) >= -1e-4  # the half-planes are inner approximations: safe at nodes
    # Between samples the arcs cut the corner like the exact NLP's do, no deeper.
    assert ep.summary["min_clearance"] >= ref["min_clearance"] - 2e-3


def test_missing_package_names_the_extra(capsys):
    route = registry.QpRoute("qpsolvers-nothere", "mpcbench.solvers.qp.qpsolvers_:QpsolversRoute", "sparse",
                             (registry.Package("qpsolvers"), registry.Package("nothere_solver_pkg")), "qpsolvers",
                             args={"solver": "nothere"})
    registry.register("rti-qpsolvers-nothere", registry.BackendSpec(
        "mpcbench.solvers.sqp:SqpBackend", {"mode": "rti"}, requires=(registry.CASADI, *route.requires),
        extra="qpsolvers", qp=route))
    try:
        with pytest.raises(SolverNotFound) as err:
            registry.check_name("rti-qpsolvers-nothere")
        assert "missing nothere_solver_pkg" in str(err.value)
        assert "pip install 'mpcbench[qpsolvers]'" in str(err.value)
        assert "rti-qpsolvers-nothere" not in registry.available()
        assert "rti-qpsolvers-nothere" not in registry.resolve(["all"])
        from mpcbench.bench.cli import main

        assert main(["solvers"]) == 0
        line = next(x for x in capsys.readouterr().out.splitlines() if "nothere" in x)
        assert "missing nothere_solver_pkg" in line and "mpcbench[qpsolvers]" in line
    finally:
        registry.unregister("rti-qpsolvers-nothere")


def test_every_rti_backend_says_what_keeps_it_from_the_judge():
    """One QP per step is the limit of RTI, not its QP's settings (measured: every RTI route alike)."""
    from mpcbench.reports.report import settings_table

    for name, spec in registry.REGISTRY.items():
        rti = spec.options.get("mode") == "rti" or name.startswith("cvxpy-")
        assert bool(spec.limit) == rti, name
    table = settings_table({"backends": registry.describe(["rti-osqp", "sqp-osqp"])})
    limits = table.set_index("backend")["limit"]
    assert "one QP per step" in limits["rti-osqp"] and limits["sqp-osqp"] == ""
