"""The compiled QP data (generated C) against the numpy forms it replaces, and its cache."""

import dataclasses

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.solvers import registry
from mpcbench.solvers.compiled import QpData, build_root
from mpcbench.solvers.qp.forms import Layout, SparsePattern


def _problems():
    fig89 = builtin("fig8-9")[0].problem
    yield "fig8-9 substeps, margin", dataclasses.replace(fig89, obstacle_substeps=2, obstacle_margin=0.01)
    fig7 = builtin("fig7")[0].problem
    yield "fig7 state bounds, terminal box, full Q", dataclasses.replace(
        fig7, state_min=(-1.0, -1.0, -9.0), state_max=(3.0, 3.0, 9.0), terminal_min=(1.5, 1.0, -0.2),
        terminal_max=(2.0, 1.4, 0.2), Q=((1.0, 0.2, 0.0), (0.2, 5.0, 0.0), (0.0, 0.0, 0.1)))
    yield "bicycle", builtin("bicycle-park")[0].problem


def _cases():  # one problem in `make test`; the others (10 s and 5 s of C compilation) in `make test-slow`
    for label, problem in _problems():
        yield pytest.param(label, problem, id=label, marks=() if label.startswith("fig7") else pytest.mark.slow)


@pytest.mark.parametrize("with_bounds", [True, pytest.param(False, marks=pytest.mark.slow)])
@pytest.mark.parametrize("label,problem", list(_cases()))
def test_generated_data_is_the_numpy_forms(label, problem, with_bounds, tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    layout = Layout.from_problem(problem)
    pattern = SparsePattern(layout, with_bounds=with_bounds)
    data = QpData(problem, layout, pattern)
    sqp = registry.create("rti-osqp")  # its numpy linearization (_stage) is what the C code replaces
    sqp.setup(problem)
    rng = np.random.default_rng(1)
    for _ in range(3):  # random linearization points around the region
        xs = rng.uniform(-0.5, 2.5, (layout.N + 1, layout.nx))
        us = rng.uniform(-0.6, 0.6, (layout.N, layout.nu))
        state = xs[0]
        stage = sqp._stage(xs, us, state, np.array(problem.goal))
        values, head = data(layout.stack(xs, us), state)
        np.testing.assert_allclose(values, pattern.data(stage), rtol=1e-12, atol=1e-12)
        lo, hi = pattern.bounds(stage)
        glo, ghi = pattern.bounds_from(head)
        np.testing.assert_allclose(glo, lo, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ghi, hi, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("scenario", ["fig7", pytest.param("fig8-9", marks=pytest.mark.slow)])  # 5-7 s each
@pytest.mark.parametrize("name", ["rti-osqp", "sqp-osqp", "rti-piqp"])
def test_compiled_backends_drive_the_same_closed_loop(name, scenario, tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    sc = builtin(scenario)[0]
    plain = run_episode(sc, name, quality="off")
    fast = run_episode(sc, f"{name}-codegen", quality="off")
    assert fast.summary["status"] == plain.summary["status"]
    assert fast.summary["steps"] == plain.summary["steps"]
    assert fast.summary["final_error"] == pytest.approx(plain.summary["final_error"], abs=1e-7)
    for a, b in zip(fast.steps, plain.steps, strict=True):  # the same plans, step by step
        np.testing.assert_allclose(a["pred_x"], b["pred_x"], atol=1e-6)
        assert a["plan_cost"] == pytest.approx(b["plan_cost"], rel=1e-6)


@pytest.mark.slow  # compiles C: 10 s
def test_the_library_is_built_once_per_structure(tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    sc = builtin("fig8-9")[0]
    first = registry.create("rti-osqp-codegen")
    first.setup(sc.problem)
    assert not first._data.reused
    built = sorted(p.name for p in build_root().iterdir())
    assert len(built) == 1 and str(build_root()).startswith(str(tmp_path))
    # another field of the same shape: the same library, this field's obstacles
    moved = tuple(dataclasses.replace(o, x=o.x + 0.1) for o in sc.problem.obstacles)
    other = dataclasses.replace(sc.problem, obstacles=moved)
    second = registry.create("rti-osqp-codegen")
    second.setup(other)
    assert second._data.reused
    assert sorted(p.name for p in build_root().iterdir()) == built
    np.testing.assert_allclose(second._data.obstacles[0::3], [o.x for o in moved])
    # a different structure (more substeps) gets a library of its own
    third = registry.create("rti-osqp-codegen")
    third.setup(dataclasses.replace(sc.problem, obstacle_substeps=1))
    assert not third._data.reused and len(list(build_root().iterdir())) == 2


def test_shifted_duals_are_one_gather_of_the_spelled_out_shift():
    problem = dataclasses.replace(builtin("fig8-9")[0].problem, obstacle_substeps=2,
                                  state_min=(-1.0, -1.0, -9.0), state_max=(3.0, 3.0, 9.0))
    layout = Layout.from_problem(problem)
    for with_bounds in (True, False):
        pattern = SparsePattern(layout, with_bounds)
        y = np.random.default_rng(2).normal(size=pattern.n_rows)
        np.testing.assert_array_equal(pattern.shift_duals(y), pattern._shifted(y))
