import pytest

from mpcbench.bench import paper
from mpcbench.bench.store import results_frame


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
