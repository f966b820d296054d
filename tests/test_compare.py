import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.judge import compare as cmp
from mpcbench.bench.record import history
from mpcbench.bench.record.store import META, RESULTS, STEPS, Run, load_run, write_json, write_table


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "base"
    assert main(["run", "--scenarios", "fig7", "--solvers", "ipopt-ms,rti-osqp", "--out", str(out),
                 "--quiet", "--no-history"]) == 0
    return out


def _copy(src, dst, edit=None):
    run = load_run(src)
    if edit:
        edit(run)
    dst.mkdir(parents=True)
    write_table(dst / RESULTS, run.results)
    write_table(dst / STEPS, run.steps)
    write_json(dst / META, run.meta)
    return dst


def test_compare_with_itself_passes(base_run, tmp_path, capsys):
    assert main(["compare", str(base_run), str(base_run), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "compared 2 episodes" in out and "verdict: no regression" in out
    md = (tmp_path / "c" / "compare.md").read_text()
    # nothing regressed: the section says so in words, and no empty tables are shown
    assert "## Regressions" in md and "None in 2 paired episodes." in md and "**Speed ratios**" in md
    assert "**Improvements**" not in md and "Only in base" not in md
    assert "data:image/png;base64," in (tmp_path / "c" / "compare.html").read_text()


def test_a_worse_episode_fails_and_is_named(base_run, tmp_path, capsys):
    def worsen(run: Run) -> None:
        i = run.results.index[run.results.solver == "rti-osqp"][0]
        run.results.loc[i, ["status", "termination"]] = "stuck"
        run.results.loc[i, "converged"] = False
        run.results.loc[i, "final_error"] = 0.2
    new = _copy(base_run, tmp_path / "worse", worsen)
    assert main(["compare", str(base_run), str(new)]) == 1
    out = capsys.readouterr().out
    # one line for one change: the worse status and the lost convergence are the same regression
    assert "REGRESSION fig7 rti-osqp: status worse, no longer converges (converged -> stuck)" in out
    assert out.count("converged -> stuck") == 1
    assert "REGRESSION fig7 rti-osqp: larger final error" in out
    assert not any("ipopt-ms" in line for line in out.splitlines() if line.startswith("REGRESSION"))
    assert "verdict: REGRESSED" in out


def test_more_steps_and_a_new_collision_are_regressions(base_run):
    base = load_run(base_run)
    new = load_run(base_run)
    i = new.results.index[new.results.solver == "ipopt-ms"][0]
    new.results.loc[i, "steps"] += 5
    new.results.loc[i, "collided"] = True
    new.results.loc[i, "status"] = "collision"
    kinds = set(cmp.compare(base, new).regressions.kind)
    assert {"more steps (> +3)", "new collision", "status worse"} <= kinds


def _synthetic(times_by_solver: dict[str, np.ndarray]) -> Run:
    results, steps = [], []
    for solver, times in times_by_solver.items():
        eid = f"e-{solver}"
        results.append({"episode_id": eid, "config_key": f"k-{solver}", "scenario": "s", "variant": "",
                        "solver": solver, "status": "converged", "converged": True, "collided": False,
                        "steps": len(times), "final_error": 0.009, "min_clearance": np.inf, "dt": 0.2})
        steps += [{"episode_id": eid, "scenario": "s", "variant": "", "solver": solver, "step": k,
                   "solve_time_s": t} for k, t in enumerate(times)]
    return Run(pd.DataFrame(results), pd.DataFrame(steps), {"machine": {"cpu": "x", "cores": 2}})


def test_a_threefold_slowdown_is_flagged_and_noise_is_not():
    rng = np.random.default_rng(1)
    base_t = 1e-3 * rng.lognormal(0.0, 0.3, 40)
    noisy = 1e-3 * rng.lognormal(0.02, 0.3, 40)  # same distribution, new draw
    base = _synthetic({"slow": base_t, "noisy": base_t})
    new = _synthetic({"slow": 3 * 1e-3 * rng.lognormal(0.0, 0.3, 40), "noisy": noisy})
    c = cmp.compare(base, new)
    verdicts = c.speed.set_index("solver").verdict
    assert verdicts["slow"] == "slower" and verdicts["noisy"] == "same"
    assert c.failed and list(c.speed_regressions.solver) == ["slow"]
    assert not cmp.compare(base, new, fail_on_speed=False).failed  # quality-only mode
    row = c.speed.set_index("solver").loc["slow"]
    assert row.ci_low > 1.1 and row.ci_low < row.ratio < row.ci_high


def test_environment_differences_are_warned(base_run):
    base, new = load_run(base_run), load_run(base_run)
    new.meta["machine"]["cpu"] = "Other CPU"
    new.meta["packages"]["osqp"] = "0.0.1"
    warnings = cmp.compare(base, new).warnings
    assert any("different machines" in w for w in warnings)
    assert any("osqp" in w and "0.0.1" in w for w in warnings)


def test_bad_compare_inputs_exit_2(base_run, tmp_path, capsys):
    assert main(["compare", str(base_run), str(tmp_path / "nothing")]) == 2
    assert "not an mpcbench run" in capsys.readouterr().err
    other = tmp_path / "other"
    assert main(["run", "--scenarios", "fig6", "--solvers", "fatrop-ms", "--out", str(other), "--quiet",
                 "--no-history"]) == 0
    capsys.readouterr()
    assert main(["compare", str(base_run), str(other)]) == 2
    assert "no episode in common" in capsys.readouterr().err
    assert main(["compare", str(base_run), str(base_run), "--time-tolerance", "lots"]) == 2


def test_label_pairing_lists_configuration_changes(base_run, tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text('solvers = ["rti-osqp"]\n[[scenario]]\nname = "fig7"\nreplace = true\nbase = "fig7"\n'
                    'horizon = 20\n')
    new = tmp_path / "n20"
    assert main(["run", str(grid), "--out", str(new), "--quiet", "--no-history"]) == 0
    c = cmp.compare(load_run(base_run), load_run(new))
    assert len(c.pairs) == 1 and c.pairs.matched_by.iloc[0] == "label"
    changes = c.config_changes.set_index("field")
    assert changes.loc["problem.horizon", "base"] == "30" and changes.loc["problem.horizon", "new"] == "20"
    assert list(c.only_base.solver) == ["ipopt-ms"]


# -- history -------------------------------------------------------------------------------
def test_history_records_and_prints_a_trend(base_run, tmp_path, capsys):
    db = tmp_path / "h.sqlite"
    run = load_run(base_run)
    for _ in range(3):
        history.record(db, run.results, run.meta)
    df = history.trend(db, solver="rti-osqp")
    assert len(df) == 3 and df.run_id.nunique() == 3 and set(df.steps) == {32}
    assert main(["history", "--db", str(db), "--scenario", "fig7"]) == 0
    assert capsys.readouterr().out.count("fig7") == 6
    assert main(["history", "--db", str(tmp_path / "missing.sqlite")]) == 2


def _writer_script(db, mode):
    return textwrap.dedent(f"""
        import os, signal
        import pandas as pd
        from mpcbench.bench.record import history
        results = pd.DataFrame([{{"scenario": "s", "variant": "", "solver": "b", "status": "converged",
                                  "converged": True, "steps": 3, "final_error": 0.01}}])
        meta = {{"date": "2026-01-01", "git": {{}}, "machine": {{}}, "packages": {{}}}}
        if {mode!r} == "kill":
            conn = history.connect(__import__("pathlib").Path({str(db)!r}))
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("INSERT INTO runs (run_id) VALUES ('killed')")
            conn.execute("INSERT INTO summaries (run_id, scenario, variant, solver) "
                         "VALUES ('killed', 's', '', 'b')")
            os.kill(os.getpid(), signal.SIGKILL)
        for _ in range(10):
            history.record(__import__("pathlib").Path({str(db)!r}), results, meta)
    """)


def test_history_survives_a_writer_killed_mid_transaction(base_run, tmp_path):
    db = tmp_path / "h.sqlite"
    run = load_run(base_run)
    history.record(db, run.results, run.meta)
    proc = subprocess.run([sys.executable, "-c", _writer_script(db, "kill")], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert conn.execute("SELECT COUNT(*) FROM runs WHERE run_id = 'killed'").fetchone()[0] == 0
    conn.close()
    history.record(db, run.results, run.meta)  # still writable
    assert history.trend(db).run_id.nunique() == 2


def test_concurrent_writers_all_land(tmp_path):
    db = tmp_path / "h.sqlite"
    history.connect(db).close()
    procs = [subprocess.Popen([sys.executable, "-c", _writer_script(db, "write")]) for _ in range(3)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0]
    df = history.trend(db)
    assert df.run_id.nunique() == 30 and len(df) == 30
    shutil.rmtree(tmp_path, ignore_errors=True)
