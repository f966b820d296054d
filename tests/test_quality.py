"""Plan quality on the exact NLP, clipping, tolerance profiles and warm-start policies."""

import numpy as np
import pytest

from mpcbench.bench.episode import run_episode
from mpcbench.bench.scenarios import builtin
from mpcbench.solvers import registry
from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.integrators import Plant
from mpcbench.solvers.problem import ProblemError
from mpcbench.solvers.quality import Judge


@pytest.fixture(scope="module")
def optimum():
    sc = builtin("fig8-9")[0]
    judge = Judge(sc.problem)
    x0, goal = np.array(sc.start), np.array(sc.problem.goal)
    ref = registry.create("ipopt-ms", "high-accuracy")
    ref.setup(sc.problem)
    plan = ref.solve(x0, goal)
    return sc, judge, x0, goal, plan


def test_a_converged_plan_is_feasible_and_optimal(optimum):
    _, judge, x0, goal, plan = optimum
    m = judge.measure(x0, goal, plan.x_plan, plan.u_plan)
    assert m.violation < 1e-9
    assert m.objective == pytest.approx(plan.cost, rel=1e-9)
    best = judge.reference(x0, goal, [(plan.x_plan, plan.u_plan)])
    assert best is not None and abs(judge.suboptimality(m.objective, best[0])) < 1e-8


def test_an_infeasible_plan_is_measured_as_such(optimum):
    sc, judge, x0, goal, plan = optimum
    xs, us = plan.x_plan.copy(), plan.u_plan.copy()
    xs[7, 0] += 0.1  # a dynamics gap of 0.1 into and out of node 7
    us[3, 1] = sc.problem.u_max[1] + 0.2  # omega 0.2 beyond its bound
    m = judge.measure(x0, goal, xs, us)
    assert m.dyn_gap == pytest.approx(0.1, rel=0.05) and m.u_violation == pytest.approx(0.2, rel=1e-9)
    inside = plan.x_plan.copy()
    o = sc.problem.obstacles[0]
    inside[10, :2] = (o.x, o.y + o.radius + sc.problem.robot_radius - 0.03)  # 3 cm into the grown obstacle
    assert judge.measure(x0, goal, inside, plan.u_plan).obs_violation == pytest.approx(0.03, abs=1e-9)
    worse = plan.u_plan * 0.5
    predict = Plant(sc.problem.dynamics, sc.problem.integrator, sc.problem.dt)  # the controller's own model
    xs = [x0]
    for u in worse:
        xs.append(predict.step(xs[-1], u))
    m = judge.measure(x0, goal, np.array(xs), worse)  # feasible, not optimal
    best = judge.reference(x0, goal, [(plan.x_plan, plan.u_plan)])
    assert m.violation < 1e-9 and judge.suboptimality(m.objective, best[0]) > 1e-3


class Overshooting:
    """Returns ipopt-ms's plan with v doubled: beyond its bound whenever ipopt-ms's v is at it."""

    def __init__(self, name, settings=None, warm_start="shifted"):
        self.name = name
        self._inner = registry.create("ipopt-ms")

    def setup(self, problem):
        self._inner.setup(problem)

    def solve(self, state, goal):
        r = self._inner.solve(state, goal)
        u = r.u * np.array([2.0, 1.0])
        return StepResult(u, r.u_plan, r.x_plan, StepStatus.SOLVED, "", r.iterations, r.cost)


def test_the_plant_gets_the_control_clipped_to_its_bounds():
    sc = builtin("fig6")[0].with_(max_steps=5)
    registry.register("test-overshoot", registry.BackendSpec("tests.test_quality:Overshooting"))
    try:
        ep = run_episode(sc, "test-overshoot", quality="off")
    finally:
        registry.unregister("test-overshoot")
    plant = Plant(sc.problem.dynamics, sc.plant, sc.problem.dt)
    x = np.array(sc.start)
    for row, nxt in zip(ep.steps[:-1], ep.steps[1:], strict=False):
        assert abs(row["v"]) <= sc.problem.u_max[0] + 1e-12  # recorded as applied
        x = plant.step(x, np.array([row["v"], row["omega"]]))
        np.testing.assert_allclose(x, [nxt["x"], nxt["y"], nxt["theta"]], atol=1e-12)
    assert max(r["u0_violation"] for r in ep.steps) == pytest.approx(0.6, rel=1e-6)  # 2 * 0.6 - 0.6


def _every_profile_and_warm_start(name):
    sc = builtin("fig7")[0].with_(horizon=10)
    x0, goal = np.array(sc.start), np.array(sc.problem.goal)
    for profile in registry.PROFILES:
        for policy in registry.WARM_STARTS:
            backend = registry.create(name, profile, policy)
            backend.setup(sc.problem)
            first = backend.solve(x0, goal)
            second = backend.solve(first.x_plan[1], goal)
            assert np.all(np.isfinite(second.u)), (name, profile, policy)
            assert registry.REGISTRY[name].settings_for(profile, policy) is not None
    return True


# The -jit twins run their twin's code path, compiled: 9 more compilations would add half a minute.
@pytest.mark.parametrize("name", [n for n in registry.REGISTRY
                                  if registry.is_available(n) and not n.endswith("-jit")])
def test_every_backend_takes_every_profile_and_warm_start(name):
    from mpcbench.bench.pool import in_child, own_process

    if own_process(name):  # in a process of its own, as the harness runs it
        assert in_child(_every_profile_and_warm_start, name, timeout=600)
    else:
        _every_profile_and_warm_start(name)


def test_unknown_profiles_and_policies_are_one_line():
    with pytest.raises(ProblemError, match="profile = 'tight': expected one of default"):
        builtin("fig7")[0].with_(profile="tight")
    with pytest.raises(ProblemError, match="warm_start = 'hot'"):
        builtin("fig7")[0].with_(warm_start="hot")
    with pytest.raises(registry.SolverNotFound, match="profile = 'x'"):
        registry.create("rti-osqp", "x")


def test_profiles_change_what_the_solver_is_told():
    spec = registry.REGISTRY["rti-osqp"]
    assert spec.settings_for("high-accuracy")["eps_abs"] == 1e-9 < spec.settings_for()["eps_abs"]
    assert spec.settings_for("low-accuracy")["eps_abs"] == 1e-3
    ipopt = registry.REGISTRY["ipopt-ms"]
    assert "ipopt.warm_start_init_point" not in ipopt.settings_for("default", "cold")
    assert ipopt.settings_for("high-accuracy")["ipopt.tol"] == 1e-10


def test_quality_sampling_follows_the_price_of_a_reference_solve():
    from mpcbench.bench import quality

    sc = builtin("fig7")[0]
    full = run_episode(sc, "rti-osqp", quality="all").summary
    assert full["quality_steps"] == full["steps"] == 32
    judge = quality.judge(sc.problem)
    judge.ref_seconds = [10.0]  # priced far above any episode's own time: no reference solve
    assert run_episode(sc, "rti-osqp", quality="sample").summary["quality_steps"] == 0
    judge.ref_seconds = [1e-12]  # priced at nothing: every step
    cheap = run_episode(sc, "rti-osqp", quality="sample").summary
    assert cheap["quality_steps"] == 32 and cheap["success_rate"] == full["success_rate"]
    off = run_episode(sc, "rti-osqp", quality="off").summary
    assert "success_rate" not in off


def test_the_agreement_study_flags_solved_but_violating(tmp_path, capsys):
    from mpcbench.bench.cli import main

    out = tmp_path / "agree"
    assert main(["agree", "--scenarios", "fig7", "--solvers", "ipopt-ms,rti-osqp", "--states", "3",
                 "--out", str(out)]) == 0
    import pandas as pd

    table = pd.read_parquet(out / "agreement.parquet")
    assert set(table.start) == {"cold", "warm"} and len(table) == 2 * (1 + 2 * 2)
    ipopt = table[table.solver == "ipopt-ms"]
    assert ipopt.agrees.all() and (ipopt.suboptimality.abs() < 1e-6).all()
    rti = table[table.solver == "rti-osqp"]
    assert (rti.flagged == (rti.status.isin(["solved", "acceptable"]) & (rti.violation > 1e-6))).all()
    assert rti.violation.max() > 1e-6  # OSQP at eps 1e-5 overshoots the bounds: the study says so
    html = (out / "agreement.html").read_text()
    assert "Agreement per backend and start" in html and "data:image/png;base64," in html
