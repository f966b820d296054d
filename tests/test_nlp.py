import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.solvers import registry
from mpcbench.solvers.base import SUCCESS as SUCCESS_STATUSES


def _first_step(name, scenario):
    backend = registry.create(name)
    backend.setup(scenario.problem)
    return backend, backend.solve(np.array(scenario.start), np.array(scenario.problem.goal))


def test_single_and_multiple_shooting_reach_the_same_optimum(fig7):
    _, ss = _first_step("ipopt-ss", fig7)
    _, ms = _first_step("ipopt-ms", fig7)
    assert ss.success and ms.success
    assert ss.cost == pytest.approx(ms.cost, rel=1e-6)
    np.testing.assert_allclose(ss.u_plan, ms.u_plan, atol=1e-4)
    np.testing.assert_allclose(ss.x_plan, ms.x_plan, atol=1e-4)


def test_plan_respects_bounds_and_dynamics(fig7):
    _, res = _first_step("ipopt-ms", fig7)
    p = fig7.problem
    assert res.x_plan.shape == (p.horizon + 1, 3) and res.u_plan.shape == (p.horizon, 2)
    assert np.all(res.u_plan >= np.array(p.u_min) - 1e-7)
    assert np.all(res.u_plan <= np.array(p.u_max) + 1e-7)
    np.testing.assert_allclose(res.x_plan[0], fig7.start, atol=1e-9)
    # The wide velocity bound is active at the start: full speed, full turn rate.
    np.testing.assert_allclose(res.u, [1.6, np.pi / 4], atol=1e-5)


@pytest.mark.parametrize("name", ["ipopt-ss", "ipopt-ms"])
def test_obstacle_constraint_holds_at_every_node(name):
    sc = builtin("fig8-9")[0]
    _, res = _first_step(name, sc)
    assert res.status in SUCCESS_STATUSES
    clear = [sc.problem.clearance(x, y) for x, y, _ in res.x_plan]
    assert min(clear) >= -1e-6
    assert min(clear) < 0.05  # the constraint is active: the plan goes round the obstacle


def test_warm_start_cuts_iterations(fig7):
    backend, first = _first_step("ipopt-ms", fig7)
    x1 = first.x_plan[1]
    second = backend.solve(x1, np.array(fig7.problem.goal))
    assert second.success
    assert second.iterations < first.iterations


def test_infeasible_problem_is_a_status_not_an_exception(fig7):
    # The start lies outside the state bounds: no feasible plan exists.
    sc = fig7.with_(state_min=(1.0, 1.0, -np.inf), state_max=(2.0, 2.0, np.inf))
    _, res = _first_step("ipopt-ms", sc)
    assert not res.success
    assert res.status in {"infeasible", "failed", "max_iter"}
    assert res.native_status != "Solve_Succeeded"
