"""Generated grids that tell solvers apart: well-posed defaults, certification, attribution, sweeps."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench import api
from mpcbench.bench.cli import main
from mpcbench.bench.define.generators import GeneratorError, generate, max_speed, plan
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute import certify
from mpcbench.bench.execute.jobs import run_one
from mpcbench.bench.judge import compare as comparelib
from mpcbench.bench.judge.attribution import attribute, summary
from mpcbench.bench.record import store
from mpcbench.solvers import registry


def _in_process(specs, on_result):
    for spec in specs:
        on_result(run_one(spec))


# -- well-posed defaults ---------------------------------------------------------------------
def test_generators_default_to_the_well_posed_formulation_and_say_so():
    sc = generate("obstacle-field", "f", count=1, seed=7, obstacles=5)[0]
    p = sc.problem
    assert p.terminal_weight == (200.0, 1000.0, 20.0)  # 200 Q of mehrez-free's Q = (1, 5, 0.1)
    assert p.horizon == 40  # ceil(4.24 m / (0.6 m/s * 0.2 s)) = 36, rounded up to a multiple of 5
    assert p.obstacle_substeps == 2 and 1e-3 < p.obstacle_margin < 2e-3
    assert any("Well-posed formulation" in a for a in sc.assumptions)
    paper = generate("obstacle-field", "f", count=1, seed=7, obstacles=5, formulation="paper")[0]
    assert paper.problem.terminal_weight is None and paper.problem.horizon == 20
    assert paper.problem.obstacle_substeps == 0 and paper.problem.obstacle_margin == 0.0
    assert paper.start == sc.start and paper.problem.obstacles == p.obstacles  # the same draw


def test_max_speed_reads_the_bounds_of_every_model():
    assert max_speed(builtin("fig7")[0].problem) == pytest.approx(1.6)
    car = builtin("bicycle-park")[0].problem
    assert max_speed(car) == pytest.approx(max(abs(car.u_min[0]), abs(car.u_max[0])))
    dyn = builtin("dyn-fig6")[0].problem
    assert max_speed(dyn) == pytest.approx(max(abs(dyn.state_min[3]), abs(dyn.state_max[3])))


@pytest.mark.slow  # certifies and runs a generated grid: 11 s
def test_the_margin_is_kept_by_the_constraints_but_not_by_the_clearance():
    sc = builtin("fig8-9")[0].with_(obstacle_substeps=3)
    cut = api.run(sc, ["ipopt-ms", "rti-osqp"]).results
    kept = api.run(sc.with_(obstacle_margin=0.002), ["ipopt-ms", "rti-osqp"]).results
    assert cut.collided.all() and (cut.min_clearance > -1e-3).all()  # k = 3 still cuts 0.4 mm
    assert not kept.collided.any() and (kept.min_clearance > 1e-3).all()  # measured without the margin


@pytest.mark.parametrize("bad, match", [
    ({"formulation": "exact"}, r"^formulation = 'exact': expected one of well-posed, paper$"),
    ({"certify": "yes"}, r"^certify = 'yes': expected true or false$"),
    ({"sweep": {"gap": [0.4, 0.4]}}, r"^sweep.gap = \[0.4, 0.4\]: expected distinct values$"),
    ({"sweep": {"length": [1.0], "gap": [0.3]}}, r"^sweep = .*: expected one parameter"),
    ({"sweep": {"seed": [1, 2]}}, r"^sweep = .*: 'seed' is not a number parameter of 'narrow-gap'"),
    ({"sweep": {"gap": [0.3, -1.0]}}, r"^sweep.gap = -1.0: expected a positive float$"),
])
def test_bad_generator_settings_are_one_line(bad, match):
    with pytest.raises(GeneratorError, match=match):
        plan("narrow-gap", "g", **bad)


def test_a_sweep_draws_count_scenarios_per_value_and_labels_them():
    scs = generate("narrow-gap", "gap", count=2, seed=1, sweep={"gap": [0.5, 0.3]})
    assert [s.label for s in scs] == ["gap[gap=0.5,0000]", "gap[gap=0.5,0001]", "gap[gap=0.3,0000]",
                                      "gap[gap=0.3,0001]"]
    assert [s.knob_value for s in scs] == [0.5, 0.5, 0.3, 0.3] and {s.knob for s in scs} == {"gap"}
    ys = [sorted(o.y for o in s.problem.obstacles) for s in scs]
    assert ys[0] != ys[2]  # the wall's gap narrowed
    assert "knob" not in scs[0].config()  # implied by the problem: episode ids do not see it


# -- certification ---------------------------------------------------------------------------
def _fake_batch(solved):
    """A stand-in pool: the reference 'solves' draw i when solved(i), and counts its calls."""
    calls = []

    def run_batch(specs, on_result):
        calls.append(len(specs))
        for spec in specs:
            i = int(spec.scenario.variant[-4:])
            status = "converged" if solved(i) else "stuck"
            on_result(({"scenario": spec.scenario.name, "variant": spec.scenario.variant, "status": status,
                        "termination": status, "steps": 30 + i, "final_error": 0.009, "min_clearance": 0.1,
                        "closed_loop_cost": 1.0}, []))
    return run_batch, calls


def test_certification_is_deterministic_whatever_the_number_of_workers_and_rejects_unsolved_draws():
    p = plan("random-poses", "r", count=5, seed=2, certify=True)
    picks = []
    for jobs in (1, 2, 7):
        run_batch, _ = _fake_batch(lambda i: i % 3 != 1)  # draws 1, 4, 7, ... unsolved
        kept, record = certify.certify(p, run_batch, jobs)
        picks.append(([s.label for s in kept], record.values[0]["kept"], record.rejected, record.drawn))
    assert picks[0] == picks[1] == picks[2]
    labels, indices, rejected, drawn = picks[0]
    assert indices == [0, 2, 3, 5, 6] and rejected == 2 and drawn == 7
    assert labels == [f"r[{i:04d}]" for i in indices]
    first = generate("random-poses", "r", count=7, seed=2)
    assert [s.config() for s in kept] == [first[i].config() for i in indices]  # the draws themselves
    assert all(s.reference_outcome["status"] == "converged" and s.reference_outcome["steps"] == 30 + int(
        s.variant) for s in kept)


def test_certification_gives_up_in_one_line_after_max_draws():
    run_batch, calls = _fake_batch(lambda i: i == 0)
    with pytest.raises(GeneratorError, match=r"^certify: r: only 1 of 3 scenarios solved by the reference in "
                                             r"12 draws; raise max_draws"):
        certify.certify(plan("random-poses", "r", count=3, certify=True, max_draws=12), run_batch)
    assert sum(calls) == 12


@pytest.mark.slow  # certifies with the real reference: 7 s
def test_the_real_reference_rejects_a_draw_it_cannot_solve():
    p = plan("obstacle-field", "cf", count=4, seed=7, obstacles=5, certify=True)
    kept, record = certify.certify(p, _in_process, jobs=1)
    assert record.values[0]["kept"] == [0, 1, 2, 4] and record.rejected == 1  # draw 3: the reference is stuck
    refs = [s.reference_outcome for s in kept]
    assert all(r["status"] == "converged" and r["min_clearance"] > 0 and r["final_error"] <= 0.01 for r in refs)


@pytest.mark.slow  # certifies with the real reference: 7 s
def test_a_certified_grid_runs_resumes_without_certifying_again_and_reports_it(tmp_path, capsys):
    grid = tmp_path / "grid.toml"
    grid.write_text('solvers = ["ipopt-ms", "rti-osqp"]\n[[generator]]\nkind = "random-poses"\nname = "cp"\n'
                    "count = 2\nseed = 1\ncertify = true\n")
    out = tmp_path / "out"
    assert main(["run", str(grid), "--out", str(out), "--no-history", "--jobs", "2"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"certifying cp \(2 wanted\): (\d+) of \1 drawn solved by the reference", err), err
    held = json.loads((out / certify.FILE).read_text())
    (entry,) = held.values()
    assert entry["values"][0]["kept"] == [0, 1] and entry["certify"]
    results = pd.read_parquet(out / "results.parquet")
    assert set(results.vs_reference) <= {"same", "better", "worse"}
    assert (results.reference_status == "converged").all()
    meta = json.loads((out / "run.json").read_text())
    assert meta["certification"][0]["kept"] == 2 and "reference" in meta["scenarios"]["cp[0000]"]
    report = (out / "report.md").read_text()
    assert "## Against the reference" in report and "**Certification**" in report
    assert "solver failures [%]" in report
    base = api.load(out)
    worse = base.results.copy()
    n = int((worse.failure_kind == "solver").sum())  # rti-osqp may lack accuracy already
    ok = int(np.flatnonzero(worse.succeeded.to_numpy())[0])
    worse.loc[ok, ["status", "converged", "vs_reference", "failure_kind", "succeeded"]] = [
        "stuck", False, "worse", "solver", False]
    c = comparelib.compare(base, store.Run(worse, base.steps, base.meta))
    assert "worse than the reference" in set(c.regressions.kind)
    lines = comparelib.verdict_lines(c)
    assert f"solver-attributable failures: {n} in base, {n + 1} in new (formulation failures: 0, 0)" in lines
    for batch in (out / "parts").glob("*.results.parquet"):  # the stored episodes lost: resume runs them
        batch.unlink()
    assert main(["run", str(grid), "--out", str(out), "--no-history", "--resume"]) == 0
    assert "certifying" not in capsys.readouterr().err  # read back from certified.json


def test_a_grid_axis_with_a_certified_generator_is_refused_in_one_line(tmp_path, capsys):
    grid = tmp_path / "grid.toml"
    grid.write_text('[[generator]]\nkind = "random-poses"\nname = "cp"\ncertify = true\n'
                    "[grid]\nhorizon = [10, 20]\n")
    assert main(["run", str(grid), "--out", str(tmp_path / "out"), "--no-history"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "grid.horizon" in err[0] and "certifies" in err[0]
    assert not (tmp_path / "out").exists()


# -- attribution -----------------------------------------------------------------------------
def test_attribution_rules():
    ref = {"status": "converged", "steps": 40}
    assert attribute(ref, {"status": "converged", "steps": 44})["vs_reference"] == "same"  # within max(2, 10 %)
    assert attribute(ref, {"status": "converged", "steps": 45}) == {
        "vs_reference": "worse", "reference_status": "converged", "reference_solved": True,
        "steps_vs_reference": 5.0, "cost_vs_reference": pytest.approx(np.nan, nan_ok=True), "failure_kind": "",
        "succeeded": True, "lacks": ""}  # no costs given: nothing to compare them by
    assert attribute(ref, {"status": "converged", "steps": 35})["vs_reference"] == "better"
    assert attribute(ref, {"status": "collision", "steps": 40})["failure_kind"] == "solver"
    stuck = {"status": "stuck", "steps": 100}
    assert attribute(stuck, {"status": "stuck", "steps": 100}) == {
        "vs_reference": "same", "reference_status": "stuck", "reference_solved": False,
        "steps_vs_reference": pytest.approx(np.nan, nan_ok=True),
        "cost_vs_reference": pytest.approx(np.nan, nan_ok=True), "failure_kind": "formulation",
        "succeeded": False, "lacks": "stuck"}
    assert attribute(stuck, {"status": "converged", "steps": 60})["vs_reference"] == "better"
    # a clean goal the reference missed, but inaccurate: the backend's own shortfall, not the formulation's
    sloppy = attribute(stuck, {"status": "converged", "steps": 60, "success_rate": 0.5})
    assert sloppy["failure_kind"] == "solver" and sloppy["lacks"] == "50 % of its steps are accurate"
    assert attribute({}, {"status": "converged", "steps": 60})["vs_reference"] == ""


def test_a_crippled_backend_comes_out_worse_and_the_others_the_same(monkeypatch):
    spec = registry.REGISTRY["ipopt-ms"]
    capped = dataclasses.replace(spec, settings={p: dict(v) | {"ipopt.max_iter": 3}
                                                 for p, v in spec.settings.items()})
    monkeypatch.setitem(registry.REGISTRY, "ipopt-ms-capped", capped)  # IPOPT stopped after 3 iterations
    p = plan("random-poses", "r", count=2, seed=1, reference=True)
    scenarios, record = certify.certify(p, _in_process)
    assert record.rejected == 0 and not record.certify
    results = api.run(scenarios, ["ipopt-ms", "rti-osqp", "ipopt-ms-capped"]).results
    verdicts = results.groupby("solver").vs_reference.apply(set).to_dict()
    assert verdicts == {"ipopt-ms": {"same"}, "rti-osqp": {"same"}, "ipopt-ms-capped": {"worse"}}
    capped_rows = results[results.solver == "ipopt-ms-capped"]
    assert (capped_rows.steps_vs_reference > 2).all()  # by how much: more steps
    board = summary(results).set_index("backend")
    assert board.loc["ipopt-ms-capped", "worse"] == 2 and board.loc["ipopt-ms", "same [%]"] == 100
