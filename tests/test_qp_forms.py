"""The sparse and condensed QPs are one QP; the linearization is what CasADi says it is."""

import casadi as ca
import numpy as np
import osqp
import pytest
import qpsolvers

from mpcbench.bench.define.scenarios import builtin
from mpcbench.solvers import registry
from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.qp import forms
from mpcbench.solvers.sqp import Linearizer, SqpBackend

# fig8-9 as the paper has it, and with every feature the QP forms carry: substep rows (also on
# u_0), full weight matrices, a terminal box (around where the NLP's plan ends)
FEATURES = {"obstacle_substeps": 2, "Q": [[1.0, 0.5, 0.0], [0.5, 5.0, 0.0], [0.0, 0.0, 0.1]],
            "terminal_weight": [[10.0, 2.0, 0.0], [2.0, 10.0, 0.0], [0.0, 0.0, 1.0]],
            "terminal_min": (0.0, -5.0, -4.0), "terminal_max": (0.7, 5.0, 4.0)}


@pytest.fixture(params=["paper", "features"])
def stage_data(request):
    sc = builtin("fig8-9")[0]
    if request.param == "features":
        sc = sc.with_(**FEATURES)
    b = registry.create("sqp-osqp")
    assert isinstance(b, SqpBackend)
    b.setup(sc.problem)
    ref = registry.create("ipopt-ms")
    ref.setup(sc.problem)
    plan = ref.solve(np.array(sc.start), np.array(sc.problem.goal))
    rng = np.random.default_rng(3)  # linearize near, not at, the NLP optimum
    xs = plan.x_plan + 0.01 * rng.normal(size=plan.x_plan.shape)
    us = plan.u_plan + 0.05 * rng.normal(size=plan.u_plan.shape)
    return b.layout, b._stage(xs, us, np.array(sc.start), np.array(sc.problem.goal))


def test_linearizer_matches_casadi_jacobians():
    sc = builtin("fig7")[0]
    lin = Linearizer(sc.problem)
    rng = np.random.default_rng(0)
    xs, us = rng.normal(size=(31, 3)), rng.normal(size=(30, 2))
    c, A, B = lin(xs, us)
    F = discretize(sc.problem.dynamics, "rk4", 0.2)
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    J = ca.Function("J", [x, u], [F(x, u), ca.jacobian(F(x, u), x), ca.jacobian(F(x, u), u)])
    for k in (0, 13, 29):
        fk, ak, bk = (np.array(v) for v in J(xs[k], us[k]))
        np.testing.assert_allclose(A[k], ak, atol=1e-12)
        np.testing.assert_allclose(B[k], bk, atol=1e-12)
        # the affine term: F(x_k, u_k) = A_k x_k + B_k u_k + c_k at the linearization point
        np.testing.assert_allclose(c[k], fk.ravel() - ak @ xs[k] - bk @ us[k], atol=1e-12)
        np.testing.assert_allclose(lin.step(xs, us)[k], fk.ravel(), atol=1e-12)


def _sparse_solution(layout, stage):
    pat = forms.SparsePattern(layout, with_bounds=True)
    solver = osqp.OSQP()
    lo, hi = pat.bounds(stage)
    solver.setup(P=forms.hessian(layout), q=forms.linear_cost(layout, stage.goal),
                 A=pat.matrix(stage), l=lo, u=hi, verbose=False, eps_abs=1e-9, eps_rel=1e-9, polishing=True,
                 max_iter=100000)
    res = solver.solve(raise_error=False)
    assert res.info.status_val == 1
    return pat, res


def test_condensed_and_sparse_forms_agree(stage_data):
    layout, stage = stage_data
    _pat, res = _sparse_solution(layout, stage)
    xs_sparse, us_sparse = layout.unstack(res.x)
    cq = forms.condense(layout, stage)
    sol = qpsolvers.solve_qp(cq.H, cq.f, cq.G, cq.h, lb=cq.lb, ub=cq.ub, solver="daqp")
    xs, us = forms.expand(layout, stage, cq, sol)
    np.testing.assert_allclose(us, us_sparse, atol=1e-6)
    np.testing.assert_allclose(xs, xs_sparse, atol=1e-6)
    # Every sparse solution satisfies the linearized dynamics and the half-planes.
    for k in range(layout.N):
        np.testing.assert_allclose(xs_sparse[k + 1], stage.A[k] @ xs_sparse[k] + stage.B[k] @ us_sparse[k]
                                   + stage.c[k], atol=1e-6)
    p = xs_sparse[1:, :2]
    assert np.all(np.einsum("kjp,kp->kj", stage.obs_n, p) >= stage.obs_d - 1e-6)
    z = np.hstack([xs_sparse[:-1], us_sparse])
    assert np.all(np.einsum("kjc,kc->kj", stage.sub_a, z) >= stage.sub_b - 1e-6)
    assert np.all(xs_sparse[-1] >= layout.xN_lo - 1e-6) and np.all(xs_sparse[-1] <= layout.xN_hi + 1e-6)
    if layout.n_sub:  # the fixture's features are in force: some substep row and the box are active
        assert np.min(np.einsum("kjc,kc->kj", stage.sub_a, z) - stage.sub_b) < 1e-5
        assert xs_sparse[-1][0] == pytest.approx(0.7, abs=1e-6)


def test_recovered_dynamics_multipliers_match_the_sparse_duals(stage_data):
    layout, stage = stage_data
    pat, res = _sparse_solution(layout, stage)
    cq = forms.condense(layout, stage)
    problem = qpsolvers.Problem(cq.H, cq.f, cq.G, cq.h, lb=cq.lb, ub=cq.ub)
    sol = qpsolvers.solve_problem(problem, solver="daqp")
    xs, _ = forms.expand(layout, stage, cq, sol.x)
    lam = forms.dynamics_multipliers(layout, stage, cq, xs, sol.z)
    y_dyn = np.asarray(res.y)[layout.nx:pat.n_eq].reshape(layout.N, layout.nx)
    np.testing.assert_allclose(np.abs(lam), np.abs(y_dyn), atol=1e-5)


def test_shifted_duals_move_one_stage(stage_data):
    layout, _stage = stage_data
    pat = forms.SparsePattern(layout, with_bounds=True)
    y = np.arange(pat.n_rows, dtype=float)
    s = pat.shift_duals(y)
    nx = layout.nx
    np.testing.assert_array_equal(s[nx:2 * nx], y[2 * nx:3 * nx])  # dynamics k <- k+1
    np.testing.assert_array_equal(s[:nx], y[nx:2 * nx])  # initial <- old first dynamics
    np.testing.assert_array_equal(s[pat.n_eq - nx:pat.n_eq], y[pat.n_eq - nx:pat.n_eq])  # last repeated
    start, per = pat.n_eq + pat.n_node_rows, layout.n_sub  # substep rows: interval k <- k+1
    np.testing.assert_array_equal(s[start:start + per], y[start + per:start + 2 * per])
