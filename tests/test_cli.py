import json
import re

import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.record import schema
from mpcbench.solvers import registry
from mpcbench.solvers.registry import BackendSpec

REQUIRED = [
    "scenario", "solver", "horizon", "integrator", "status", "converged", "steps", "final_error",
    "min_clearance", "path_length", "control_effort", "build_time_s", "first_solve_time_s",
    "solve_time_median_s", "solve_time_p95_s", "solve_time_max_s", "solver_iterations_mean",
    "deadline_misses",
]


def test_run_writes_every_output(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "--scenarios", "fig7", "--solvers", "ipopt-ms,ipopt-ss", "--out", str(out),
                 "--quiet"])
    assert code == 0
    for name in ("results.parquet", "run.json", "report.md", "report.html"):
        assert (out / name).is_file(), name
    assert [p.suffix for p in (out / "steps.parquet").iterdir()] == [".parquet"]  # a folder of one file here
    results = pd.read_parquet(out / "results.parquet")
    assert set(REQUIRED) <= set(results.columns)
    assert list(results.solver) == ["ipopt-ms", "ipopt-ss"]  # sorted
    assert list(results.status) == ["converged", "converged"]
    assert list(results.steps) == [32, 32]
    for col, dtype in schema.dtypes(schema.EPISODE).items():
        assert str(results[col].dtype).lower().startswith(dtype.split("[")[0][:3]), col
    steps = pd.read_parquet(out / "steps.parquet")
    assert len(steps) == 64
    assert {"x", "y", "theta", "v", "omega", "solve_time_s", "solver_iterations", "solver_status",
            "pred_x", "pred_y"} <= set(steps.columns)
    assert len(steps.pred_x.iloc[0]) == 31
    meta = json.loads((out / "run.json").read_text())
    for key in ("mpcbench_version", "git", "date", "machine", "packages", "wall_time_s"):
        assert key in meta
    assert meta["packages"]["casadi"] != "missing"
    assert {"cpu", "python"} <= set(meta["machine"])
    assert "commit" in meta["git"] and "dirty" in meta["git"]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html
    assert not re.search(r'src="(?!data:)', html)  # self-contained: nothing to fetch
    md = (out / "report.md").read_text()
    for fig in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (out / fig).is_file()
    assert "| Fig. 7" in md and "reproduced" in md  # the paper table for what was run
    assert "wrote" in capsys.readouterr().out


def test_report_rerenders_from_stored_results(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--scenarios", "fig7", "--solvers", "ipopt-ms", "--out", str(out),
                 "--quiet"]) == 0
    (out / "report.md").unlink()
    (out / "report.html").unlink()
    assert main(["report", str(out)]) == 0
    assert "fig7" in (out / "report.md").read_text()
    assert (out / "report.html").stat().st_size > 10_000


def test_run_from_toml_grid(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text('solvers = ["ipopt-ms"]\n[[scenario]]\nname = "short"\nbase = "fig7"\n'
                    'max_steps = 3\n[scenario.grid]\nhorizon = [5, 10]\n')
    out = tmp_path / "run"
    assert main(["run", str(grid), "--out", str(out), "--quiet"]) == 0
    results = pd.read_parquet(out / "results.parquet")
    assert list(results.variant) == ["horizon=10", "horizon=5"]
    assert list(results.status) == ["max_steps", "max_steps"]
    assert list(results.horizon) == [10, 5]


def test_crashing_backend_is_a_row_not_the_end(tmp_path):
    registry.register("test-crash", BackendSpec("tests.helpers:CrashingBackend"))
    try:
        out = tmp_path / "run"
        assert main(["run", "--scenarios", "fig7", "--solvers", "test-crash,ipopt-ms",
                     "--out", str(out), "--quiet"]) == 0
    finally:
        registry.unregister("test-crash")
    results = pd.read_parquet(out / "results.parquet").set_index("solver")
    assert results.loc["test-crash", "status"] == "crashed"
    assert "deliberate crash at step 2" in results.loc["test-crash", "message"]
    assert results.loc["ipopt-ms", "status"] == "converged"


def _bad(tmp_path, capsys, argv):
    out = tmp_path / "out"
    code = main([*argv, "--out", str(out)] if argv[0] == "run" else argv)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
    return err


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["run", "--scenarios", "fig77"], "scenario = 'fig77': unknown scenario; did you mean fig7"),
        (["run", "--scenarios", "fig7", "--solvers", "ipopt-mss"], "unknown backend; did you mean ipopt-ss"),
        (["run"], "scenarios: none given"),
        (["report", "/nonexistent/run"], "not an mpcbench run"),
    ],
)
def test_bad_names(tmp_path, capsys, argv, expect):
    assert expect in _bad(tmp_path, capsys, argv)


@pytest.mark.parametrize(
    ("toml", "expect"),
    [
        ("[[scenario]]\nname = 'a'\nhorizon = 0\n", "horizon = 0: must be a positive integer"),
        ("[[scenario]]\nname = 'a'\ndt = 0\n", "dt = 0"),
        ("[[scenario]]\nname = 'a'\nu_min = [2, -1]\nu_max = [1, 1]\n", "u_min[0] = 2.0"),
        ("[[scenario]]\nname = 'a'\nstart = [1, 1, 0]\nobstacles = [{x = 1, y = 1, radius = 0.2}]\n",
         "start = [1.0, 1.0, 0.0]: the robot there overlaps an obstacle"),
        ("[[scenario]]\nname = 'a'\ngoal = [1, 1, 0]\nobstacles = [{x = 1, y = 1, radius = 0.2}]\n",
         "goal = [1.0, 1.0, 0.0]: the robot there overlaps an obstacle"),
        ("[[scenario\n", "malformed TOML"),
    ],
)
def test_bad_grid_files(tmp_path, capsys, toml, expect):
    grid = tmp_path / "bad.toml"
    grid.write_text(toml)
    err = _bad(tmp_path, capsys, ["run", str(grid)])
    assert expect in err and "bad.toml" in err


def test_existing_run_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--scenarios", "fig7", "--solvers", "ipopt-ms", "--out", str(out),
                 "--quiet"]) == 0
    before = (out / "results.parquet").read_bytes()
    assert main(["run", "--scenarios", "fig6", "--out", str(out), "--quiet"]) == 2
    assert "holds the results of a different grid" in capsys.readouterr().err
    assert main(["run", "--scenarios", "fig7", "--solvers", "ipopt-ms", "--out", str(out), "--quiet"]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert (out / "results.parquet").read_bytes() == before


def test_solvers_lists_every_backend(capsys):
    assert main(["solvers"]) == 0
    out = capsys.readouterr().out
    for name in registry.REGISTRY:
        assert name in out
    assert "available" in out
