"""acados on the same OcpProblem: same first plan as IPOPT, its code inside the run folder."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.pool import in_child
from mpcbench.solvers import registry

ROOT = Path(__file__).resolve().parent.parent
needs_acados = pytest.mark.skipif(not registry.is_available("acados-rti"),
                                  reason="acados not built here (make acados)")


@needs_acados
@pytest.mark.parametrize("scenario", ["fig7", pytest.param("fig8-9", marks=pytest.mark.slow)])  # 5-9 s each
@pytest.mark.parametrize("name", ["acados-rti", "acados-sqp"])
def test_the_first_plan_is_ipopts(name, scenario, tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    assert in_child(_first_plan, name, scenario, tmp_path, timeout=600)  # acados in a process of its own


def _first_plan(name, scenario, tmp_path):
    sc = builtin(scenario)[0]
    x0, goal = np.array(sc.start), np.array(sc.problem.goal)
    ref = registry.create("ipopt-ms", "high-accuracy")
    ref.setup(sc.problem)
    want = ref.solve(x0, goal)
    backend = registry.create(name, "high-accuracy")
    backend.setup(sc.problem)
    got = backend.solve(x0, goal)
    assert got.success, got.native_status
    np.testing.assert_allclose(got.u_plan, want.u_plan, atol=1e-5)
    assert got.cost == pytest.approx(want.cost, rel=1e-8)  # LINEAR_LS, scaled by dt and reported / dt: ours
    assert any(tmp_path.glob("acados/*/c_generated_code/*.so"))
    return True


@needs_acados
@pytest.mark.parametrize("name", ["acados-rti", *(pytest.param(n, marks=pytest.mark.slow)  # 2-4 s each
                                                   for n in ("acados-sqp", "acados-rti-tuned"))])
def test_the_first_step_converges_and_the_direct_reads_are_acados_own(name, tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    assert in_child(_first_step, name, timeout=600)


def _first_step(name):
    sc = builtin("fig7")[0]
    x0, goal, dt = np.array(sc.start), np.array(sc.problem.goal), sc.problem.dt
    backend = registry.create(name)  # the default profile: acados' iteration limit of 100
    backend.setup(sc.problem)
    got = backend.solve(x0, goal)
    assert got.native_status == "ACADOS_SUCCESS"  # with cost scaling 1 it stopped at ACADOS_MAXITER
    first = backend.first
    # what the C entry points read is what acados_template's checked getters read
    np.testing.assert_array_equal(got.x_plan.ravel(), first.get_flat("x"))
    np.testing.assert_array_equal(got.u_plan.ravel(), first.get_flat("u"))
    assert got.iterations == int(np.sum(first.get_stats("qp_iter")))
    assert got.extra["reported_time_s"] == first.get_stats("time_tot")
    assert got.cost == pytest.approx(first.get_cost() / dt, rel=1e-12)  # acados' objective is ours x dt
    ref = registry.create("ipopt-ms", "high-accuracy")
    ref.setup(sc.problem)
    assert got.cost == pytest.approx(ref.solve(x0, goal).cost, rel=1e-6)
    nxt = backend.solve(got.x_plan[1], goal)  # a warm step (RTI: one QP)
    assert nxt.success and nxt.iterations == int(np.sum(backend.solver.get_stats("qp_iter")))
    return True


@needs_acados
def test_one_build_per_structure_with_this_problems_values(tmp_path, monkeypatch):
    monkeypatch.setenv("MPCBENCH_BUILD_DIR", str(tmp_path))
    assert in_child(_same_structure, tmp_path, timeout=600)


def _same_structure(tmp_path):
    import dataclasses

    from mpcbench.solvers.problem import Obstacle

    sc = builtin("fig8-9")[0]
    first = registry.create("acados-sqp", "high-accuracy")
    first.setup(sc.problem)
    built = sorted(p.name for p in (tmp_path / "acados").iterdir())
    # another field of the same shape: obstacles moved and grown, weights, bounds and margin changed
    moved = tuple(Obstacle(o.x + 0.07, o.y - 0.05, o.radius * 1.2) for o in sc.problem.obstacles)
    other = dataclasses.replace(
        sc.problem, obstacles=moved, Q=(1.2, 5.0, 0.1), R=(0.6, 0.05), u_max=(0.55, 0.75), obstacle_margin=0.01)
    assert first.structure(other) == first.structure(sc.problem)
    ref = registry.create("ipopt-ms", "high-accuracy")
    ref.setup(other)
    x0, goal = np.array(sc.start), np.array(other.goal)
    want = ref.solve(x0, goal)
    backend = registry.create("acados-sqp", "high-accuracy")
    backend.setup(other)
    assert backend.reused  # the cache hit: the code of the first problem, this problem's values
    assert sorted(p.name for p in (tmp_path / "acados").iterdir()) == built
    got = backend.solve(x0, goal)
    assert got.success, got.native_status
    np.testing.assert_allclose(got.u_plan, want.u_plan, atol=1e-5)
    assert got.cost == pytest.approx(want.cost, rel=1e-7)
    return True


@needs_acados
@pytest.mark.slow
def test_a_run_keeps_the_generated_code_in_its_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MPCBENCH_BUILD_DIR", raising=False)
    assert main(["run", "--scenarios", "fig6,fig7", "--solvers", "acados-rti,acados-sqp,rti-osqp,rti-hpipm",
                 "--out", "run", "--quiet", "--no-history", "--jobs", "1"]) == 0
    r = pd.read_parquet(tmp_path / "run" / "results.parquet").set_index(["scenario", "solver"])
    for scenario in ("fig6", "fig7"):
        for name in ("acados-rti", "acados-sqp", "rti-hpipm"):  # rti-hpipm in a worker acados ran in before
            assert r.loc[(scenario, name), "status"] == "converged", (scenario, name)
            assert abs(int(r.loc[(scenario, name), "steps"]) - int(r.loc[(scenario, "rti-osqp"), "steps"])) <= 1
    assert any((tmp_path / "run" / ".build" / "acados").iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing where the user stands
    assert main(["run", "--scenarios", "fig6", "--solvers", "acados-rti", "--out", "run", "--overwrite",
                 "--quiet", "--no-history"]) == 0  # its build folder is mpcbench's own


def test_the_t_renderer_stand_in_renders_like_tera(tmp_path):
    pytest.importorskip("pytera")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "x.in.c").write_text("int n = {{ dims.N }};\n{% for v in xs %}{{ v }},{% endfor %}\n")
    (tmp_path / "ctx.json").write_text('{"dims": {"N": 30}, "xs": [1, 2]}')
    tool = ROOT / "tools" / "t_renderer.py"
    exe = tmp_path / "bin" / "t_renderer"
    subprocess.run([sys.executable, str(tool), "--install", str(exe)], check=True)
    assert subprocess.run([str(exe), "--version"], capture_output=True, text=True).stdout.split()[-1] == "0.2.1"
    res = subprocess.run([str(exe), str(tmp_path / "t" / "**" / "*"), "x.in.c", str(tmp_path / "ctx.json"),
                          str(tmp_path / "x.c")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "x.c").read_text() == "int n = 30;\n1,2,\n"
    bad = subprocess.run([str(exe), str(tmp_path / "t" / "*"), "missing.c", str(tmp_path / "ctx.json"),
                          str(tmp_path / "y.c")], capture_output=True, text=True)
    assert bad.returncode == 1 and "t_renderer:" in bad.stderr


@needs_acados
@pytest.mark.slow
def test_generated_code_never_outlives_a_call_or_leaves_its_folder(tmp_path, monkeypatch):
    import os

    import mpcbench

    monkeypatch.delenv("MPCBENCH_BUILD_DIR", raising=False)
    monkeypatch.chdir(tmp_path)
    res = mpcbench.run(builtin("fig6")[0].with_(max_steps=5), ["acados-rti"])  # no folder: a temporary one
    assert list(res.results.status) == ["max_steps"] and "MPCBENCH_BUILD_DIR" not in os.environ
    assert main(["agree", "--scenarios", "fig7", "--solvers", "acados-rti", "--states", "1",
                 "--out", "agree"]) == 0
    assert any((tmp_path / "agree" / ".build" / "acados").iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agree"]
