"""More robots: each model's plant against its prediction, every backend on every model, substeps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.define.generators import generate
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.execute.jobs import expand
from mpcbench.bench.execute.pool import in_child
from mpcbench.solvers import registry
from mpcbench.solvers.integrators import Plant, discretize
from mpcbench.solvers.models import MODELS, chain, chain_rest
from mpcbench.solvers.problem import OcpProblem, ProblemError

CONTROLS = {"unicycle": [0.5, 0.6], "bicycle": [0.5, 0.4], "unicycle-dyn": [0.8, -1.5], "chain": [0.3, -0.2, 0.1]}
STARTS = {"unicycle": [0.1, -0.2, 0.3], "bicycle": [0.1, -0.2, 0.3], "unicycle-dyn": [0.1, -0.2, 0.3, 0.4, 0.5],
          "chain": list(chain_rest(3, (0.8, 0.2, 0.1)) + 0.01)}


@pytest.mark.parametrize("name", list(MODELS))
def test_the_prediction_converges_to_the_plant_at_its_order(name):
    """One step of Euler (local error ~ dt^2) and RK4 (~ dt^5) against the plant (exact or CVODES)."""
    model = MODELS[name]
    x, u = np.array(STARTS[name]), np.array(CONTROLS[name])
    plant = Plant(model, "exact" if model.exact_flow else "cvodes", 0.2)
    for integrator, order in (("euler", 2), ("rk4", 5)):
        F = discretize(model, integrator)
        errs = [np.linalg.norm(np.asarray(F(x, u, h)).ravel() - plant.flow(x, u, h)) for h in (0.2, 0.1)]
        assert np.log2(errs[0] / errs[1]) == pytest.approx(order, abs=0.35), (integrator, errs)


def test_the_cvodes_plant_matches_the_closed_form():
    model = MODELS["bicycle"]
    x, u = np.array(STARTS["bicycle"]), np.array(CONTROLS["bicycle"])
    exact, cvodes = Plant(model, "exact", 0.2), Plant(model, "cvodes", 0.2)
    np.testing.assert_allclose(cvodes.step(x, u), exact.step(x, u), atol=1e-9)
    xs, us = np.array([x, x + 0.1]), np.array([u, u * 0.5])
    np.testing.assert_allclose(cvodes.paths(xs, us, 4), exact.paths(xs, us, 4), atol=1e-9)


def test_the_bicycle_is_the_unicycle_with_omega_from_the_steering_angle():
    bike = MODELS["bicycle"].bind({"wheelbase": 0.5})
    x, (v, delta) = np.array(STARTS["bicycle"]), CONTROLS["bicycle"]
    np.testing.assert_allclose(bike.exact_flow(x, np.array([v, delta]), 0.3),
                               MODELS["unicycle"].exact_flow(x, np.array([v, v * np.tan(delta) / 0.5]), 0.3))


def test_model_inputs_are_checked_in_one_line():
    with pytest.raises(ProblemError, match=r"model_params = \{'wheel': 0.5\}: 'wheel' is not a parameter of "
                                           r"bicycle \(its parameters: wheelbase\)"):
        OcpProblem(model="bicycle", model_params={"wheel": 0.5})
    with pytest.raises(ProblemError, match=r"^Q = \(1.0, 5.0, 0.1\): expected 5 numbers, got 3$"):
        OcpProblem(model="unicycle-dyn")
    with pytest.raises(ProblemError, match="obstacle_substeps = -1"):
        OcpProblem(obstacle_substeps=-1)
    assert OcpProblem(model="bicycle", model_params={"wheelbase": 0.5}).dynamics.params == (("wheelbase", 0.5),)


def test_a_model_without_a_closed_form_gets_the_cvodes_plant_and_says_so():
    sc = builtin("dyn-fig6")[0]
    assert sc.plant == "cvodes" and sc.config()["plant"] == "cvodes"


# Every backend on a car that parks between two obstacles and on the acceleration-driven
# unicycle: the same outcome as IPOPT. The whole registry runs under `make test-slow`.
CORE = {"ipopt-ms", "ipopt-ss", "fatrop-ms", "rti-osqp", "sqp-osqp", "rti-hpipm", "rti-piqp", "acados-rti"}
EXPECTED = {"bicycle-park": (14, 0.0068), "dyn-fig6": (76, 0.0100)}


SLOW_PAIRS = {("acados-rti", "dyn-fig6"), ("acados-rti", "bicycle-park")}  # acados' build: 7-8 s each


@pytest.mark.parametrize("name,scenario", [
    pytest.param(n, s, marks=[] if n in CORE and (n, s) not in SLOW_PAIRS else [pytest.mark.slow])
    # a tuned acados variant is acados-rti's or acados-sqp's route with other settings (tests/test_acados.py);
    # a native one the same route on libraries built here, in a fresh interpreter (tests/test_hpipm_c.py)
    for n in registry.REGISTRY if not n.endswith(("-tuned", "-native")) for s in EXPECTED])
def test_every_backend_closes_the_loop_on_every_model(name, scenario, tmp_path, monkeypatch):
    if not registry.is_available(name):
        pytest.skip(f"{name}: {registry.install_hint(name)}")
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))  # generated code (acados) goes here
    sc = builtin(scenario)[0]
    if "own_process" in registry.REGISTRY[name].quirks:  # acados' HPIPM would shadow CasADi's here
        summary = in_child(_summary, sc, name, timeout=600)
    else:
        summary = _summary(sc, name)
    steps, error = EXPECTED[scenario]
    # the goal is reached by every backend; between samples the car may graze a slot's corner
    # (ipopt-ms by 0.3 mm: constraints hold at the nodes), never more than 1 mm
    assert summary["termination"] == "converged", (name, summary["status"], summary["termination"])
    assert summary["min_clearance"] > -1e-3, summary["min_clearance"]
    assert abs(summary["steps"] - steps) <= 2 and summary["final_error"] == pytest.approx(error, abs=2e-3)


def _summary(sc, name):
    return run_episode(sc, name, quality="off").summary


# NLP backends take the exact distance at the substeps, the linearized routes its half-planes
# there (sparse OSQP, HPIPM's stage rows, PIQP, the condensed form through DAQP, cvxpy).
SUBSTEP_BACKENDS = ["ipopt-ms", "fatrop-ms", "rti-osqp", "rti-hpipm", "rti-qpsolvers-daqp"]
SUBSTEP_SLOW = ["ipopt-ss", "sqp-osqp", "rti-piqp", "cvxpy-osqp"]


def _slow(names):
    return [pytest.param(n, marks=pytest.mark.slow) for n in names]


@pytest.mark.parametrize("name", SUBSTEP_BACKENDS + _slow(SUBSTEP_SLOW))
def test_substeps_shrink_the_cut_between_samples_to_micrometres(name):
    if not registry.is_available(name):
        pytest.skip(f"{name}: {registry.install_hint(name)}")
    sc = builtin("fig8-9")[0]
    cut = run_episode(sc, name, quality="off").summary
    clear = run_episode(sc.with_(obstacle_substeps=2), name, quality="off").summary
    assert cut["collided"] and cut["collision_at"] == "between samples" and cut["collision_depth"] > 5e-3
    # two substeps shrink the cut 700-fold, but the path between the constrained points still cuts
    # 9.5 um into the grown obstacle (the exact check; 16 samples a period did not see it)
    assert clear["collided"] and clear["collision_at"] == "between samples"
    assert 9e-6 < clear["collision_depth"] < 1e-5, clear["collision_depth"]
    assert clear["final_error"] == pytest.approx(0.0376, abs=1e-3)  # where ipopt-ms stops with k = 2


@pytest.mark.slow  # two acados builds and four closed loops: 30 s
@pytest.mark.parametrize("name", ["acados-sqp", "acados-rti"])
def test_substeps_shrink_the_cut_in_acados(name, tmp_path, monkeypatch):
    if not registry.is_available(name):
        pytest.skip(f"{name}: {registry.install_hint(name)}")
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    sc = builtin("fig8-9")[0]
    cut = in_child(_summary, sc, name, timeout=600)
    clear = in_child(_summary, sc.with_(obstacle_substeps=2), name, timeout=600)
    assert cut["collided"] and cut["collision_depth"] > 5e-3
    # h(x, u) at the substeps, as ipopt-ms: the cut shrinks from millimetres to micrometres
    assert clear["collision_depth"] < 2e-5 and clear["solver_failures"] == 0


def test_a_terminal_cost_reaches_every_nlp_backend():
    sc = builtin("fig8-9")[0].with_(terminal_weight=(50.0, 50.0, 5.0))
    errors = {name: run_episode(sc, name, quality="off").summary["final_error"]
              for name in ("ipopt-ss", "ipopt-ms", "fatrop-ms")}
    assert all(err < 0.025 for err in errors.values()), errors  # without it all stall at 0.039 m


def test_a_backend_that_lacks_a_feature_refuses_it_in_one_line(tmp_path, capsys, monkeypatch):
    # BackendSpec.lacks: a plugin backend (or a future built-in one) names what it does not implement
    spec = dataclasses.replace(registry.REGISTRY["rti-osqp"], lacks={"obstacle_substeps": "not implemented here"})
    monkeypatch.setitem(registry.REGISTRY, "rti-lacking", spec)
    sc = builtin("fig8-9")[0].with_(obstacle_substeps=2)
    with pytest.raises(ProblemError, match=r"^solver = 'rti-lacking': cannot run scenario fig8-9: "
                                           r"obstacle_substeps = 2: not implemented here"):
        expand([sc], ["rti-lacking"])
    assert len(expand([builtin("fig8-9")[0]], ["rti-lacking"])) == 1  # without substeps it runs
    grid = tmp_path / "grid.toml"
    grid.write_text('solvers = ["ipopt-ms", "rti-lacking"]\n[[scenario]]\nname = "sub"\nbase = "fig8-9"\n'
                    "obstacle_substeps = 2\n")
    assert main(["run", str(grid), "--out", str(tmp_path / "out"), "--no-history"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rti-lacking" in err[0] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("model", ["bicycle", "unicycle-dyn"])
def test_generators_take_a_model(model):
    for kind in ("random-poses", "obstacle-field", "narrow-gap"):
        scenarios = generate(kind, f"g-{model}", count=2, seed=1, model=model)
        assert [s.problem.model for s in scenarios] == [model, model]
        nx = MODELS[model].nx
        assert all(len(s.start) == nx and len(s.problem.goal) == nx for s in scenarios)
    assert generate("random-poses", "g", count=1, model=model)[0].problem.obstacles == ()


def test_new_problem_fields_at_their_defaults_keep_earlier_episode_ids():
    fig7 = builtin("fig7")[0]
    assert {"model_params", "obstacle_substeps"}.isdisjoint(fig7.config()["problem"])
    assert fig7.with_(obstacle_substeps=2).config()["problem"]["obstacle_substeps"] == 2
    assert builtin("bicycle-park")[0].config()["problem"]["model_params"] == {"wheelbase": 0.3}


# -- costs and constraints: full weight matrices, a terminal box -------------------------------
FULL_Q = [[1.0, 0.5, 0.0], [0.5, 5.0, 0.0], [0.0, 0.0, 0.1]]
FULL_P = [[10.0, 2.0, 0.0], [2.0, 10.0, 0.0], [0.0, 0.0, 1.0]]


def _first_plan(sc, name, profile="default"):
    backend = registry.create(name, profile)
    backend.setup(sc.problem)
    return backend.solve(np.array(sc.start), np.array(sc.problem.goal))


@pytest.mark.parametrize("name", ["ipopt-ss", "fatrop-ms", "acados-sqp", "sqp-osqp", "sqp-qpsolvers-daqp",
                                  *_slow(["sqp-hpipm", "sqp-piqp", "cvxpy-osqp"])])
def test_full_weight_matrices_give_every_backend_ipopts_plan(name, tmp_path, monkeypatch):
    if not registry.is_available(name):
        pytest.skip(f"{name}: {registry.install_hint(name)}")
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    sc = builtin("fig7")[0].with_(Q=FULL_Q, terminal_weight=FULL_P)
    want = _first_plan(sc, "ipopt-ms")
    if "own_process" in registry.REGISTRY[name].quirks:
        got = in_child(_first_plan, sc, name, "high-accuracy", timeout=600)
    else:
        got = _first_plan(sc, name, "high-accuracy")  # PIQP's default 1e-6 leaves 3.5e-4 at a bound
    np.testing.assert_allclose(got.u_plan, want.u_plan, atol=2e-4)
    # and the coupling matters: the diagonal alone plans differently
    diag = _first_plan(builtin("fig7")[0].with_(terminal_weight=(10.0, 10.0, 1.0)), "ipopt-ms")
    assert np.max(np.abs(np.asarray(diag.u_plan) - np.asarray(want.u_plan))) > 1e-2


def test_weights_are_checked_in_one_line():
    with pytest.raises(ProblemError, match=r"^Q = .*: the matrix must be symmetric$"):
        OcpProblem(Q=[[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ProblemError, match=r"^R = .*: the matrix must be positive semi-definite$"):
        OcpProblem(R=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ProblemError, match=r"^Q\[1\] = .*: expected 3 numbers, got 2$"):
        OcpProblem(Q=[[1.0, 0.0, 0.0], [0.0, 1.0], [0.0, 0.0, 1.0]])
    assert OcpProblem(Q=FULL_Q).weight("Q").tolist() == FULL_Q and not OcpProblem(Q=FULL_Q).diagonal_weights
    assert OcpProblem().diagonal_weights and OcpProblem().to_dict()["Q"] == [1.0, 5.0, 0.1]


# Headed at the goal: a linearized route's first QP is linearized at rest, where the unicycle
# cannot move sideways, so only a box on that heading's line is reachable by it.
BOX_START = (0.0, 0.0, float(np.arctan2(1.2, 1.8)))


@pytest.mark.parametrize("name", ["ipopt-ms", "fatrop-ms", "sqp-osqp", "sqp-qpsolvers-daqp",
                                  *_slow(["ipopt-ss", "sqp-hpipm", "sqp-piqp", "cvxpy-osqp"])])
def test_the_terminal_box_holds_the_last_predicted_state(name):
    if not registry.is_available(name):
        pytest.skip(f"{name}: {registry.install_hint(name)}")
    lo, hi = (1.79, 1.19, -0.05), (1.81, 1.21, 0.05)
    free_sc = builtin("fig7")[0].with_(horizon=20, start=BOX_START)
    sc = free_sc.with_(terminal_min=lo, terminal_max=hi)
    plan = _first_plan(sc, name)
    x_n = np.asarray(plan.x_plan)[-1]
    assert plan.status.success, plan.status
    assert np.all(x_n >= np.array(lo) - 1e-6) and np.all(x_n <= np.array(hi) + 1e-6), x_n
    np.testing.assert_allclose(plan.u_plan, _first_plan(sc, "ipopt-ms").u_plan, atol=1e-4)
    free = np.asarray(_first_plan(free_sc, name).x_plan)[-1]
    assert not (np.all(free >= lo) and np.all(free <= hi))  # without the box it ends elsewhere


def test_a_box_the_linearization_cannot_reach_is_an_infeasible_qp_not_a_crash():
    sc = builtin("fig7")[0].with_(horizon=20, terminal_min=(1.79, 1.19, -0.05), terminal_max=(1.81, 1.21, 0.05))
    plan = _first_plan(sc, "sqp-osqp")  # at rest, heading 0: y cannot move in the first QP
    assert plan.status.value == "infeasible" and np.all(np.isfinite(plan.u_plan))
    assert _first_plan(sc, "ipopt-ms").status.success  # the NLP itself is feasible


@pytest.mark.parametrize("masses", [2, 5, 8])
def test_the_chain_rests_where_every_free_mass_is_balanced(masses):
    import casadi as ca

    model = chain(masses)
    assert model.nx == 6 * masses - 3 and model.nu == 3 and model.heading == -1
    rest = chain_rest(masses, (1.0, 0.0, 0.0))
    xdot = np.asarray(model.rhs(ca.DM(rest), ca.DM.zeros(3))).ravel()
    assert np.max(np.abs(xdot)) < 1e-9  # at rest: no velocity, no acceleration
    free = rest[3: 3 * masses].reshape(-1, 3)
    assert np.all(free[:, 2] < 0) and np.allclose(free[:, 1], 0.0)  # it hangs below the line, in its plane
    u = np.array([0.3, -0.2, 0.1])  # the end moves as it is told, the rest stays balanced for now
    xdot = np.asarray(model.rhs(ca.DM(rest), ca.DM(u))).ravel()
    assert np.allclose(xdot[:3], u) and np.max(np.abs(xdot[3:])) < 1e-9
    with pytest.raises(ValueError, match=r"masses = 1\.5: expected a whole number from 2 to 12"):
        chain(1.5)


def test_the_chain_set_grows_the_state_and_closes_the_loop():
    chains = builtin("chain")
    assert [s.problem.dynamics.nx for s in chains] == [9, 15, 21, 27, 33, 39, 45]
    assert {s.problem.dynamics.nu for s in chains} == {3}
    small = chains[0]
    for name in ("ipopt-ms", "rti-osqp"):
        summary = run_episode(small, name, quality="off").summary
        assert summary["status"] == "converged" and summary["steps"] <= 10, (name, summary["status"])
