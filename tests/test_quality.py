"""Plan quality on the exact NLP, clipping, tolerance profiles and warm-start policies."""

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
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
    assert best.ok and best.status == "solved" and abs(judge.suboptimality(m.objective, best.objective)) < 1e-8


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
    assert m.violation < 1e-9 and judge.suboptimality(m.objective, best.objective) > 1e-3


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


# The -jit twins run their twin's code path, compiled: 9 more compilations would add half a minute;
# the -native twins their twin's settings on libraries built here (tests/test_hpipm_c.py runs one in a
# fresh interpreter: a fork of this process may hold CasADi's BLASFEO, which they refuse to run on).
# acados' are in make test-slow (about 20 s each: a build per profile).
@pytest.mark.parametrize("name", [pytest.param(n, marks=[pytest.mark.slow] if n.startswith("acados") else [])
                                  for n in registry.REGISTRY
                                  if registry.is_available(n) and not n.endswith(("-jit", "-native"))])
def test_every_backend_takes_every_profile_and_warm_start(name):
    from mpcbench.bench.execute.pool import in_child, own_process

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


def test_quality_sampling_is_seeded_by_the_episode_not_by_timing():
    from mpcbench.bench.judge import quality

    sc = builtin("fig7")[0]
    full = run_episode(sc, "rti-osqp", quality="all").summary
    assert full["quality_steps"] == full["steps"] == 32
    picked = quality.sampled_steps(32, "sample", "some episode")
    assert picked[0] == 0 and picked == quality.sampled_steps(32, "sample", "some episode")
    assert [k for k in picked if k < 5] == quality.sampled_steps(5, "sample", "some episode")  # by step alone
    assert picked != quality.sampled_steps(32, "sample", "another episode")
    a = run_episode(sc, "rti-osqp", quality="sample")
    b = run_episode(sc, "rti-osqp", quality="sample")
    assert 1 <= a.summary["quality_steps"] < 32
    for name in ("success_rate", "suboptimality_max", "u0_deviation", "quality_steps"):
        assert a.summary[name] == b.summary[name] or (np.isnan(a.summary[name]) and np.isnan(b.summary[name]))
    assert [r["quality_sampled"] for r in a.steps] == [r["quality_sampled"] for r in b.steps]
    off = run_episode(sc, "rti-osqp", quality="off").summary
    assert "success_rate" not in off


def test_the_reference_solves_where_the_state_grazes_the_obstacle():
    """fig8-9: after step 8 the exact backends' state lies 9e-9 m inside the grown obstacle; a row on
    node 0 (a constant) made the reference NLP infeasible, and u0 deviations were taken against it."""
    sc = builtin("fig8-9")[0]
    for solver in ("ipopt-ms", "fatrop-ms"):
        ep = run_episode(sc, solver, quality="all")
        assert ep.summary["ref_failures"] == 0
        assert ep.summary["u0_deviation"] < 1e-5
        statuses = {r["ref_status"] for r in ep.steps}
        assert statuses <= {"solved", "solved-cold"} and "solved" in statuses
        grazing = min(ep.steps[:12], key=lambda r: abs(r["clearance"]))
        assert grazing["ref_status"] == "solved" and abs(grazing["suboptimality"]) < 1e-6


def test_a_failed_reference_is_recorded_and_nothing_is_measured_against_it(monkeypatch):
    from mpcbench.bench.judge import quality
    from mpcbench.solvers import quality as judge_lib

    sc = builtin("fig7")[0]
    judge = quality.judge(sc.problem)
    ref = judge.build_reference()
    real = ref.solve

    def failing(state, goal, plan=None):
        res = real(state, goal, plan)
        res.status, res.native_status = StepStatus.INFEASIBLE, "Infeasible_Problem_Detected"
        return res

    monkeypatch.setattr(ref, "solve", failing)
    ep = run_episode(sc, "rti-osqp", quality="all")
    assert ep.summary["ref_failures"] == ep.summary["steps"]
    assert all(r["ref_status"] == judge_lib.FAILED and np.isnan(r["suboptimality"]) and np.isnan(r["u0_deviation"])
               for r in ep.steps)
    assert np.isnan(ep.summary["u0_deviation"]) and np.isnan(ep.summary["suboptimality_max"])


class Violating(Overshooting):
    """Reports solved a plan whose controls are 1 % beyond their bounds: the study must flag it."""

    def solve(self, state, goal):
        r = self._inner.solve(state, goal)
        us = r.u_plan * 1.01
        return StepResult(us[0], us, r.x_plan, StepStatus.SOLVED, "", r.iterations, r.cost)


def test_the_agreement_study_flags_solved_but_violating(tmp_path, capsys):
    from mpcbench.bench.cli import main

    out = tmp_path / "agree"
    registry.register("test-violating", registry.BackendSpec("tests.test_quality:Violating"))
    try:
        assert main(["agree", "--scenarios", "fig7", "--solvers", "ipopt-ms,rti-osqp,test-violating", "--states",
                     "3", "--out", str(out)]) == 0
    finally:
        registry.unregister("test-violating")
    import pandas as pd

    table = pd.read_parquet(out / "agreement.parquet")
    assert set(table.start) == {"cold", "warm"} and len(table) == 3 * (1 + 2 * 2)
    ipopt = table[table.solver == "ipopt-ms"]
    assert ipopt.agrees.all() and (ipopt.suboptimality.abs() < 1e-6).all()
    rti = table[table.solver == "rti-osqp"]
    assert (rti.flagged == (rti.status.isin(["solved", "acceptable"]) & (rti.violation > 1e-6))).all()
    bad = table[table.solver == "test-violating"]
    assert bad.flagged.all() and not bad.agrees.any() and (bad.violation > 1e-6).all()
    html = (out / "agreement.html").read_text()
    assert "Agreement per backend and start" in html and "data:image/png;base64," in html


@pytest.mark.slow  # two runs of a 12-episode grid, one killed and resumed: about 40 s
def test_a_killed_and_resumed_sampled_grid_equals_an_uninterrupted_one(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    import pandas as pd

    from mpcbench.bench.cli import main
    from mpcbench.bench.record import schema

    grid = tmp_path / "grid.toml"
    grid.write_text('solvers = ["rti-osqp", "ipopt-ms"]\n[[generator]]\nkind = "random-poses"\nname = "poses"\n'
                    'count = 6\nseed = 5\nbase = "mehrez-free"\n')
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main(["run", str(grid), "--out", str(whole), "--quality", "sample", "--quiet", "--no-history"]) == 0
    cmd = [sys.executable, "-m", "mpcbench.bench.cli", "run", str(grid), "--out", str(killed), "--jobs", "2",
           "--quality", "sample", "--quiet", "--no-history"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=os.environ | {"MPCBENCH_BATCH": "1"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((killed / "parts").glob("*.results.parquet"))) < 4:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "results.parquet").exists()
    assert main(["run", str(grid), "--out", str(killed), "--quality", "sample", "--resume", "--quiet",
                 "--no-history"]) == 0
    timing = {c.name for c in schema.COLUMNS if c.unit == "s"} | {"deadline_misses"}
    for table, key in (("results", ["episode_id"]), ("steps", ["episode_id", "step"])):
        a = pd.read_parquet(whole / f"{table}.parquet").sort_values(key).reset_index(drop=True)
        b = pd.read_parquet(killed / f"{table}.parquet").sort_values(key).reset_index(drop=True)
        keep = [c for c in a.columns if c not in timing and not c.endswith("_time_s")]
        assert len(a) == len(b) == (12 if table == "results" else len(a))
        pd.testing.assert_frame_equal(a[keep], b[keep], check_exact=True)
    r = pd.read_parquet(whole / "results.parquet")
    assert (r.quality_steps >= 1).all() and (r.quality_steps < r.steps).any()
