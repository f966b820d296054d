"""Closed loops as a robot lives them: compute budgets, a slower computer, noise, mismatch, delay."""

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import plant_model, run_episode
from mpcbench.bench.execute.jobs import EpisodeSpec, run_one
from mpcbench.solvers import registry
from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.integrators import Plant
from mpcbench.solvers.problem import ProblemError

NEVER_LATE = 1e5  # [ms]: no step of these tests takes 100 s
ALWAYS_LATE = dict(budget_ms=1e-3, cpu_factor=1000.0)  # a call of >= 1 us counts >= 1 ms: every answer is late


class Scripted:
    """Plans whose controls say the step and the stage they were made for: v = 0.1 + 0.01 k + 0.001 j.

    ``timed_out``: the steps at which its own limit 'stopped' it (its plan is then its iterate).
    """

    name = "scripted"

    def __init__(self, timed_out=()):
        self.timed_out, self.k = set(timed_out), 0

    def setup(self, problem):
        self.N = problem.horizon

    def solve(self, state, goal):
        k, self.k = self.k, self.k + 1
        us = np.array([[0.1 + 0.01 * k + 0.001 * j, 0.0] for j in range(self.N)])
        return StepResult(u=us[0].copy(), u_plan=us, x_plan=np.tile(state, (self.N + 1, 1)),
                          status=StepStatus.MAX_ITER if k in self.timed_out else StepStatus.SOLVED,
                          native_status="scripted", iterations=1, cost=0.0, timed_out=k in self.timed_out)


def commands(k: int, j: int = 0) -> float:
    return 0.1 + 0.01 * k + 0.001 * j


def fig7(**changes):
    return builtin("fig7")[0].with_(max_steps=8, stuck_window=0, **changes)


def applied_v(sc, backend):
    ep = run_episode(sc, "scripted", backend, quality="off")
    return ep, np.array([row["v"] for row in ep.steps])


@pytest.mark.parametrize("policy, expected", [
    # steps 2 and 3 stopped by the solver's own limit: the previous plan (from step 1) goes on,
    ("previous-plan", [commands(0), commands(1), commands(1, 1), commands(1, 2), commands(4)]),
    # the last applied control is held,
    ("hold", [commands(0), commands(1), commands(1), commands(1), commands(4)]),
    # or the iterate the limit stopped it at is applied (it arrived in time)
    ("iterate", [commands(0), commands(1), commands(2), commands(3), commands(4)]),
])
def test_a_step_that_misses_its_budget_applies_what_the_overrun_policy_says(policy, expected):
    sc = fig7(budget_ms=NEVER_LATE, on_overrun=policy)
    ep, v = applied_v(sc, Scripted(timed_out={2, 3}))
    assert v[:5] == pytest.approx(expected)
    misses = [row["budget_miss"] for row in ep.steps[:5]]
    assert misses == ([False] * 5 if policy == "iterate" else [False, False, True, True, False])
    assert ep.summary["budget_misses"] == (0 if policy == "iterate" else 2)
    assert ep.summary["longest_miss_streak"] == (0 if policy == "iterate" else 2)


def test_an_answer_later_than_its_budget_is_never_applied_and_a_horizon_of_misses_ends_the_loop():
    sc = fig7(**ALWAYS_LATE).with_(max_steps=100, horizon=10)
    ep, v = applied_v(sc, Scripted())
    assert ep.summary["status"] == "overrun" and ep.summary["failed"]
    assert ep.summary["steps"] == 10  # the tenth miss in a row ends it: the previous plan has run out
    assert ep.summary["budget_misses"] == 10 and ep.summary["longest_miss_streak"] == 10
    assert np.all(v[:-1] == 0.0)  # no answer was ever applied: the robot stayed at rest
    assert [row["applied"] for row in ep.steps] == ["previous-plan"] * 9 + ["none"]
    assert all(row["budget_miss"] for row in ep.steps)
    assert ep.summary["final_error"] == pytest.approx(np.linalg.norm(np.array(sc.problem.goal)))


def test_without_a_budget_nothing_changes_and_no_budget_column_is_written():
    sc = fig7()
    ep, v = applied_v(sc, Scripted(timed_out={2}))
    assert v[:4] == pytest.approx([commands(k) for k in range(4)])
    assert "applied" not in ep.steps[0] and "budget_misses" not in ep.summary


def test_a_delayed_plant_receives_each_command_that_many_periods_late():
    _ep, v = applied_v(fig7(delay_steps=2), Scripted())
    assert v[:5] == pytest.approx([0.0, 0.0, commands(0), commands(1), commands(2)])


def test_actuator_gain_scales_what_the_plant_receives():
    _ep, v = applied_v(fig7(actuator_gain=[0.5, 1.0]), Scripted())
    assert v[:3] == pytest.approx([0.5 * commands(k) for k in range(3)])


def test_the_plant_integrates_its_own_parameters_when_they_differ_from_the_model():
    sc = builtin("bicycle-gap")[0].with_(plant_params={"wheelbase": 0.33}, max_steps=5, stuck_window=0)
    ep = run_episode(sc, "rti-osqp", quality="off")
    steps = pd.DataFrame(ep.steps)
    mismatched = Plant(plant_model(sc), sc.plant, sc.problem.dt)
    nominal = Plant(sc.problem.dynamics, sc.plant, sc.problem.dt)
    x0, u0 = steps[["x", "y", "theta"]].to_numpy()[0], steps[["v", "delta"]].to_numpy()[0]
    x1 = steps[["x", "y", "theta"]].to_numpy()[1]
    assert x1 == pytest.approx(mismatched.step(x0, u0), abs=1e-12)
    assert np.max(np.abs(x1 - nominal.step(x0, u0))) > 1e-6


def _noise(sc, solver):
    """The process noise each step met (next state minus the noiseless plant step) and the measurement noise."""
    steps = pd.DataFrame(run_episode(sc, solver, quality="off").steps)
    plant = Plant(plant_model(sc), sc.plant, sc.problem.dt)
    xs, us = steps[["x", "y", "theta"]].to_numpy(), steps[["v", "omega"]].to_numpy()
    w = np.array([xs[k + 1] - plant.step(xs[k], us[k]) for k in range(len(xs) - 1)])
    v = np.array([[p[0] for p in (row.pred_x, row.pred_y, row.pred_theta)] for row in steps.itertuples()]) - xs
    return w, v


def test_every_backend_of_a_scenario_meets_the_same_noise_sequence():
    sc = fig7(process_noise=[0.01, 0.01, 0.02], measurement_noise=[0.005, 0.005, 0.01], noise_seed=5)
    w_a, v_a = _noise(sc, "ipopt-ms")
    w_b, v_b = _noise(sc, "rti-osqp")
    n = min(len(w_a), len(w_b))
    assert n >= 5
    assert w_a[:n] == pytest.approx(w_b[:n], abs=1e-9)  # the same process noise, though the paths differ
    assert v_a[:n] == pytest.approx(v_b[:n], abs=1e-9)  # and the same measurement noise
    assert np.std(w_a[:, 0]) > 0.003 and np.std(v_a[:, 2]) > 0.003
    w_c, _ = _noise(sc.with_(noise_seed=6), "ipopt-ms")
    assert np.max(np.abs(w_c[:n] - w_a[:n])) > 1e-3  # another seed, another sequence


def test_the_reference_runs_without_the_budget_under_the_same_noise():
    sc = builtin("fig7")[0].with_(**ALWAYS_LATE)
    row, _ = run_one(EpisodeSpec(sc, "rti-osqp", "sample"))
    assert row["status"] == "overrun" and row["reference_status"] == "converged"
    assert row["failure_kind"] == "solver" and not row["succeeded"]
    assert row["budget_ms"] == pytest.approx(1e-3) and row["on_overrun"] == "previous-plan"


def test_each_solver_gets_its_own_time_limit_where_it_has_one():
    ipopt = registry.create("ipopt-ms", budget_s=0.004)
    assert ipopt.settings["ipopt.max_wall_time"] == pytest.approx(0.004)
    sqp = registry.create("sqp-osqp", budget_s=0.004)
    assert sqp.budget_s == pytest.approx(0.004) and sqp.route.settings["time_limit"] == pytest.approx(0.004)
    assert "none" in registry.spec_of("fatrop-ms").own_limit()
    assert "ipopt.max_wall_time" in registry.spec_of("ipopt-ms").describe()["time_limit"]


def test_ipopt_stopped_by_its_wall_time_limit_reports_a_timed_out_step():
    sc = fig7(budget_ms=0.01)  # 10 us: IPOPT stops at its first check
    ep = run_episode(sc, "ipopt-ms", quality="off")
    first = ep.steps[0]
    assert first["native_status"] == "Maximum_WallTime_Exceeded" and first["budget_miss"]


@pytest.mark.parametrize("changes, field", [
    ({"budget_ms": 0}, "budget_ms"), ({"budget_ms": "1"}, "budget_ms"), ({"on_overrun": "skip"}, "on_overrun"),
    ({"cpu_factor": -2}, "cpu_factor"), ({"process_noise": [0.1, 0.1]}, "process_noise"),
    ({"measurement_noise": [-1, 0, 0]}, "measurement_noise"), ({"noise_seed": -1}, "noise_seed"),
    ({"plant_params": {"wheelbase": 0.3}}, "plant_params"), ({"actuator_gain": "x"}, "actuator_gain"),
    ({"delay_steps": 99}, "delay_steps")])
def test_each_closed_loop_setting_is_checked_in_one_line_naming_it(changes, field):
    with pytest.raises(ProblemError) as err:
        builtin("fig7")[0].with_(**changes)
    assert str(err.value).startswith(f"{field} = ") and "\n" not in str(err.value)


def test_the_settings_leave_nominal_ids_as_they_were():
    sc = builtin("fig7")[0]
    assert sc.with_(on_overrun="hold", noise_seed=3, actuator_gain=[1, 1]).config() == sc.config()
    assert sc.with_(budget_ms=2).config()["budget_ms"] == 2.0


def test_a_budget_sweep_run_reports_where_each_backend_holds(tmp_path):
    from mpcbench.bench.cli import main

    out = tmp_path / "rt"
    assert main(["run", "--scenarios", "fig7", "--solvers", "rti-osqp", "--budget-ms", "0.001,10000",
                 "--cpu-factor", "1000", "--quality", "off", "--out", str(out), "--no-history", "--quiet"]) == 0
    results = pd.read_parquet(out / "results.parquet")
    assert sorted(results.status) == ["converged", "overrun"]
    text = (out / "report.md").read_text()
    assert "## Real time" in text and "Where each backend holds its budget" in text
    assert "a model of a computer" in text  # cpu_factor is said to be a model
    assert main(["run", "--scenarios", "fig7", "--budget-ms", "fast", "--out", str(tmp_path / "x")]) == 2


def test_budget_axes_go_with_a_certified_generator_and_noise_axes_do_not(tmp_path):
    from mpcbench.bench.define import grid as gridlib

    head = '[[generator]]\nkind = "obstacle-field"\nname = "f"\ncount = 2\nseed = 7\ncertify = true\n[grid]\n'
    ok = tmp_path / "ok.toml"
    ok.write_text(head + "budget_ms = [1, 5]\ncpu_factor = [1, 4]\n")
    g = gridlib.load(ok)
    assert g.budgets == [{"budget_ms": 1, "cpu_factor": 1}, {"budget_ms": 1, "cpu_factor": 4},
                         {"budget_ms": 5, "cpu_factor": 1}, {"budget_ms": 5, "cpu_factor": 4}]
    certified = g.pending[0].scenarios()[:1]
    varied = list(g.with_certified(certified))
    assert [(s.budget_ms, s.cpu_factor) for s in varied] == [(1.0, 1.0), (1.0, 4.0), (5.0, 1.0), (5.0, 4.0)]
    bad = tmp_path / "bad.toml"
    bad.write_text(head + "process_noise = [[0.01, 0.01, 0.0]]\n")
    with pytest.raises(gridlib.GridError, match=r"grid\.process_noise"):
        gridlib.load(bad)
