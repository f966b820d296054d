import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.judge.metrics import is_stuck

# Golden closed loop of fig7 with ipopt-ms (IPOPT 3.14 in CasADi 3.8): the paper reports 32
# iterations and error 0.01.
FIG7_STEPS = 32
FIG7_FINAL = [1.7985313, 1.1904918, -0.0023395]


def test_fig7_golden_closed_loop(fig7):
    ep = run_episode(fig7, "ipopt-ms")
    s = ep.summary
    assert s["status"] == "converged" and s["converged"]
    assert s["steps"] == FIG7_STEPS == len(ep.steps)
    np.testing.assert_allclose([s["final_x"], s["final_y"], s["final_theta"]], FIG7_FINAL, atol=1e-5)
    assert s["final_error"] <= fig7.tol
    assert s["min_clearance"] == np.inf  # no obstacles
    assert s["solver_failures"] == 0
    # The trace starts at the start and every step applies a control within bounds.
    assert [ep.steps[0][k] for k in ("x", "y", "theta")] == list(fig7.start)
    v = np.array([r["v"] for r in ep.steps])
    assert np.all(np.abs(v) <= 1.6 + 1e-6)
    # Path length: the exact plant moves |v| dt per step; the polyline through 16 samples per
    # period is shorter than the arcs by a few parts per million.
    arcs = np.sum(np.abs(v)) * fig7.problem.dt
    assert arcs * (1 - 1e-4) < s["path_length"] <= arcs
    times = np.array([r["solve_time_s"] for r in ep.steps])
    assert s["first_solve_time_s"] == times[0]
    assert s["solve_time_median_s"] == pytest.approx(np.median(times[1:]))


def test_single_shooting_follows_the_same_closed_loop(fig7):
    ss = run_episode(fig7, "ipopt-ss").summary
    assert ss["steps"] == FIG7_STEPS
    np.testing.assert_allclose([ss["final_x"], ss["final_y"]], FIG7_FINAL[:2], atol=1e-5)


def test_predictions_are_recorded(fig7):
    ep = run_episode(fig7.with_(max_steps=3), "ipopt-ms")
    assert ep.summary["status"] == "max_steps" and ep.summary["steps"] == 3
    row = ep.steps[1]
    assert len(row["pred_x"]) == fig7.problem.horizon + 1
    assert row["pred_x"][0] == pytest.approx(row["x"], abs=1e-9)


def test_corner_cutting_between_samples_is_a_collision():
    # The reference scenario keeps the obstacle constraint at the nodes only; between two
    # nodes the arc cuts into the obstacle by millimetres. That must be seen and flagged.
    sc = builtin("mehrez-obstacle")[0]
    ep = run_episode(sc, "ipopt-ms")
    s = ep.summary
    assert s["converged"] and s["termination"] == "converged"
    assert s["collided"] and s["status"] == "collision"
    assert -0.02 < s["min_clearance"] < 0
    node_clear = [sc.problem.clearance(r["x"], r["y"]) for r in ep.steps]
    assert min(node_clear) > -1e-6  # at the sampling instants the robot is clear


def test_stuck_detection():
    assert not is_stuck([1.0, 0.9, 0.8, 0.7], window=2, tol=1e-3)
    assert is_stuck([1.0, 0.5, 0.5, 0.5], window=2, tol=1e-3)
    assert not is_stuck([1.0, 0.5, 0.5], window=0, tol=1e-3)
    assert not is_stuck([1.0, 0.5], window=2, tol=1e-3)


def test_lateral_offset_stall_ends_as_stuck():
    ep = run_episode(builtin("eq8-unweighted")[0], "ipopt-ms")
    assert ep.summary["status"] == "stuck" and not ep.summary["converged"]
    assert ep.summary["steps"] < 100
