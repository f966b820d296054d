import pandas as pd
import pytest

from mpcbench.bench.record.store import results_frame
from mpcbench.bench.studies import paper


def _row(scenario, solver, steps, error, converged=True, variant="", **kw):
    status = "converged" if converged else "stuck"
    return {"scenario": scenario, "solver": solver, "variant": variant, "steps": steps,
            "final_error": error, "converged": converged, "status": status, "termination": status,
            "collided": False, "min_clearance": float("inf"), "episode_id": f"{scenario}{solver}",
            "final_x": 1.0, "final_y": 1.0, **kw}


def _claims(rows, prediction=None):
    table = paper.claims_table(results_frame(rows), None, prediction)
    return table.set_index("claim")


def test_step_claims_verdicts():
    t = _claims([_row("fig3", "ipopt-ss", 37, 0.009), _row("fig3", "ipopt-ms", 40, 0.009),
                 _row("fig6", "ipopt-ms", 30, 0.012, converged=False)])
    assert t.loc["single shooting steps to the goal", "verdict"] == paper.REPRODUCED
    assert t.loc["multiple shooting steps to the goal", "verdict"] == paper.DIFFERS
    assert "+8 steps" in t.loc["multiple shooting steps to the goal", "reason"]
    assert t.loc["multiple shooting converges faster than single shooting", "verdict"] == (
        paper.NOT_REPRODUCED)
    assert t.loc["|v| <= 0.6: steps to the goal", "verdict"] == paper.NOT_REPRODUCED
    assert t.loc["|v| <= 1.6: steps to the goal", "verdict"] == paper.NOT_RUN


def test_shared_stall_is_not_a_single_shooting_minimum():
    rows = [_row("fig8-9", "ipopt-ss", 62, 0.04, converged=False),
            _row("fig8-9", "ipopt-ms", 62, 0.04, converged=False)]
    t = _claims(rows)
    assert t.loc["single shooting with the obstacle is stuck in a local minimum", "verdict"] == (
        paper.DIFFERS)
    assert t.loc["multiple shooting with the obstacle converges", "verdict"] == paper.NOT_REPRODUCED
    rows[1] = _row("fig8-9", "ipopt-ms", 40, 0.009)
    t = _claims(rows)
    assert t.loc["single shooting with the obstacle is stuck in a local minimum", "verdict"] == (
        paper.REPRODUCED)
    assert t.loc["multiple shooting with the obstacle converges", "verdict"] == paper.REPRODUCED


def test_prediction_study_measures_euler_against_rk4():
    table = paper.prediction_error_study(horizons=(5, 20))
    assert set(table.integrator) == {"euler", "rk4"}
    pivot = table.pivot_table(index=["maneuver", "horizon"], columns="integrator",
                              values="max_position_error")
    assert (pivot.euler > 1e3 * pivot.rk4).all()
    turn = table[(table.integrator == "euler") & (table.maneuver.str.startswith("constant"))]
    assert turn.max_position_error.is_monotonic_increasing  # over 4 s of a slow turn
    verdict = _claims([], table).loc["Euler prediction deteriorates as N grows, RK4 does not"]
    assert verdict.verdict in (paper.REPRODUCED, paper.DIFFERS)
    assert "RK4" in verdict.mpcbench


@pytest.mark.parametrize(("paper_steps", "tol"), [(30, 3), (37, 4), (10, 2)])
def test_step_tolerance(paper_steps, tol):
    assert paper.step_tolerance(paper_steps) == tol


def _ep(scenario, solver, variant="", **kw):
    base = {"scenario": scenario, "variant": variant, "solver": solver, "termination": "stuck", "status": "stuck",
            "converged": False, "steps": 62, "final_error": 0.0387, "final_x": 1.761, "final_y": 1.2,
            "collided": False, "collision_depth": 0.0, "collision_at": "", "min_clearance": 0.01,
            "solve_time_median_s": 2e-3}
    return base | kw


def test_the_placement_map_counts_where_the_obstacle_holds_single_shooting_back():
    from mpcbench.bench.define.scenarios import PLACEMENT_ACROSS, PLACEMENT_ALONG, placement_variant

    rows = []
    for t in PLACEMENT_ALONG:
        for d in PLACEMENT_ACROSS:
            v = placement_variant(t, d)
            held = t == 0.5 and d == 0.05  # only here does SS stop in front of the obstacle
            rows += [_ep("fig8-9-placement", "ipopt-ss", v, final_error=0.9 if held else 0.04),
                     _ep("fig8-9-placement", "ipopt-ms", v, final_error=0.04)]
    table = paper.placement_table(pd.DataFrame(rows))
    assert len(table) == len(PLACEMENT_ALONG) * len(PLACEMENT_ACROSS)
    assert table.outcome.value_counts().to_dict() == {paper.BOTH_PASS_STALL: 19, paper.SS_STUCK_MS_CONVERGES: 1}
    ours, verdict, reason = paper._placement(pd.DataFrame(rows))
    assert verdict == paper.REPRODUCED and reason.startswith("1 position;") and ours.endswith("(of 20 positions)")
    assert "(0.5, +0.05 m)" in paper.placement_answer(table)


def test_the_substep_and_terminal_answers_come_from_the_runs():
    rows = [_ep("fig8-9", "ipopt-ms", collided=True, collision_depth=6.7e-3, collision_at="between samples"),
            _ep("fig8-9-substeps", "ipopt-ms", "k=1", collided=True, collision_depth=1.5e-3,
                solve_time_median_s=3e-3),
            _ep("fig8-9-substeps", "ipopt-ms", "k=2", solve_time_median_s=4e-3),
            _ep("fig8-9", "ipopt-ss"), _ep("fig8-9-terminal", "ipopt-ss", final_error=0.019, final_x=1.781),
            _ep("fig8-9-terminal", "ipopt-ms", final_error=0.021, final_x=1.779)]
    results = pd.DataFrame(rows)
    sub = paper.substeps_table(results)
    assert list(sub.k) == [0, 1, 2] and list(sub.collision) == [True, True, False]
    assert paper.substeps_answer(sub).startswith("The smallest k with no collision is 2: its median step takes "
                                                 "4.00 ms, 2.0 times the paper's formulation")
    cut = results.copy()
    cut.loc[cut.variant == "k=2", ["collided", "collision_depth"]] = [True, 9.5e-6]
    assert paper.substeps_answer(paper.substeps_table(cut)) == (
        "No k up to 2 keeps the path clear between samples (the exact continuous check: k = 0 by 6.7 mm, "
        "k = 1 by 1.5 mm, k = 2 by 0.0095 mm).")
    answer = paper.terminal_answer(paper.terminal_table(results))
    assert answer.startswith("With the terminal cost the stall remains: final error 0.0387 m without it, "
                             "0.0210 m with it; single and multiple shooting then end at different points")
