"""HPIPM through its C API: the same QP as the OSQP route, with and without partial condensing."""

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.solvers import registry
from mpcbench.solvers.qp.forms import Layout, horizon_reference
from mpcbench.solvers.qp.hpipm_c import HpipmCRoute
from mpcbench.solvers.sqp import SqpBackend

TIGHT = {"mode": "balance", "tol_stat": 1e-10, "tol_eq": 1e-10, "tol_ineq": 1e-10, "tol_comp": 1e-10,
         "iter_max": 200}


def _point(scenario):
    """A linearization point on the way: the plan of the first (SQP) step, then a state moved along it."""
    sc = builtin(scenario)[0]
    ref = registry.create("sqp-osqp")
    ref.setup(sc.problem)
    first = ref.solve(np.array(sc.start), np.array(sc.problem.goal))
    xs, us = first.x_plan, first.u_plan
    return sc, ref, xs, us, xs[1] + 0.01  # the state after one step, a little off the plan


@pytest.mark.parametrize("scenario", ["fig7", "fig8-9"])
@pytest.mark.parametrize("settings", [TIGHT, TIGHT | {"cond_N": 5}], ids=["full", "condensed"])
def test_one_qp_is_the_osqp_routes_qp(scenario, settings):
    sc, ref, xs, us, x0 = _point(scenario)
    goal = horizon_reference(np.array(sc.problem.goal), sc.problem.horizon, len(x0))
    xs = xs.copy()
    xs[0] = x0
    want = ref.route.solve(ref._stage(xs, us, x0, goal), (xs, us), new_step=True)
    hp = SqpBackend("rti-hpipm-c", HpipmCRoute(settings), mode="rti")
    hp.setup(sc.problem)
    got = hp._at.solve_at(x0, goal, (xs, us))
    assert got.status == "solved" and want.status == "solved"
    np.testing.assert_allclose(got.us, want.us, atol=2e-5)
    np.testing.assert_allclose(got.xs, want.xs, atol=2e-5)
    assert got.xs[0] == pytest.approx(x0)  # x_0 fixed by its bounds
    if scenario == "fig8-9":  # the obstacle's half-planes hold (one-sided: the upper side masked)
        centre = np.array([sc.problem.obstacles[0].x, sc.problem.obstacles[0].y])
        keep = sc.problem.keep_out()[0]
        normals = xs[1:, :2] - centre
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        assert np.min(np.sum(normals * (got.xs[1:, :2] - centre), axis=1) - keep) > -1e-6
    if "cond_N" in settings:  # condensing takes constants out: no objective, the SQP prices the plan itself
        assert np.isnan(got.objective)
        return
    # the objective HPIPM reports is the QP's: with the offset, the problem's cost of the plan
    assert got.objective + hp.layout.cost_offset(goal) == pytest.approx(
        hp.layout.cost(got.xs, got.us, goal), rel=1e-6)


def test_the_chain_with_its_one_sided_wall_runs_as_with_osqp():
    sc = builtin("chain")[0]  # two moving masses; a wall below the first (y >= -0.05, no upper side: masked)
    s = run_episode(sc, "rti-hpipm-c", quality="off")
    want = run_episode(sc, "rti-osqp", quality="off")
    assert s.summary["status"] == want.summary["status"] == "converged"
    assert s.summary["steps"] == want.summary["steps"]
    wall = sc.problem.state_bounds()[0]
    assert np.flatnonzero(np.isfinite(wall)).tolist() == [4]  # p1y, the first mass's height
    lowest, lowest_osqp = (min(row["p1y"] for row in ep.steps) for ep in (s, want))
    assert lowest >= wall[4] - 1e-3 and lowest == pytest.approx(lowest_osqp, abs=1e-4)


def test_unknown_settings_are_named():
    with pytest.raises(ValueError, match="tol_stationarity"):
        HpipmCRoute({"tol_stationarity": 1e-8})
    with pytest.raises(ValueError, match="mode = 'fast'"):
        HpipmCRoute({"mode": "fast"})


NATIVE = """
import json, sys
import numpy as np
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
ep = run_episode(builtin("fig7")[0], "rti-hpipm-c-native", quality="off")
maps = open("/proc/self/maps").read()
blasfeo = sorted({line.split()[-1] for line in maps.splitlines() if "libblasfeo" in line})
print(json.dumps({"status": ep.summary["status"], "steps": ep.summary["steps"], "blasfeo": blasfeo,
                  "v": [s["v"] for s in ep.steps], "omega": [s["omega"] for s in ep.steps]}))
"""


@pytest.mark.skipif(not registry.is_available("rti-hpipm-c-native"), reason="HPIPM not built here (make acados)")
def test_the_native_build_runs_the_same_closed_loop_on_its_own_blasfeo():
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", NATIVE], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    want = run_episode(builtin("fig7")[0], "rti-hpipm-c", quality="off")
    assert got["status"] == want.summary["status"] == "converged" and got["steps"] == want.summary["steps"]
    # the same QPs on other kernels (summed in another order): the same controls to round-off's growth
    np.testing.assert_allclose(got["v"], [s["v"] for s in want.steps], atol=1e-6)
    np.testing.assert_allclose(got["omega"], [s["omega"] for s in want.steps], atol=1e-6)
    assert len(got["blasfeo"]) == 1 and "casadi" not in got["blasfeo"][0], got["blasfeo"]  # acados' build alone


@pytest.mark.skipif(not registry.is_available("rti-hpipm-c-native"), reason="HPIPM not built here (make acados)")
def test_the_native_build_refuses_a_process_that_holds_casadis_blasfeo():
    HpipmCRoute(TIGHT)  # CasADi's HPIPM, and with it its BLASFEO, in this process
    route = HpipmCRoute(TIGHT, native=True)  # made anywhere: it loads its libraries at setup
    with pytest.raises(RuntimeError, match=r"casadi.*libblasfeo.* is loaded in this process: the HPIPM built"):
        route.setup(Layout.from_problem(builtin("fig7")[0].problem))
