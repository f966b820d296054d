"""The wheel, installed for real into a fresh venv, works from a folder that has nothing to do with us."""

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(ROOT), "-w", str(dist)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    (found,) = dist.glob("mpcbench-*.whl")
    return found


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    env = tmp_path_factory.mktemp("venv") / "v"
    subprocess.run([sys.executable, "-m", "venv", str(env)], check=True, timeout=300)
    py = env / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   timeout=300)
    # Dependencies come from the project's venv: a path line in a .pth file adds its
    # site-packages without running its .pth files (so not its editable mpcbench).
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    (Path(purelib) / "project-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env


@pytest.mark.slow
def test_the_wheel_holds_one_package_and_everything_in_it(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"mpcbench", f"{wheel.name.split('-py3')[0]}.dist-info"}
    for needed in ("mpcbench/__init__.py", "mpcbench/py.typed", "mpcbench/solvers/py.typed",
                   "mpcbench/bench/py.typed", "mpcbench/reports/py.typed",
                   "mpcbench/reports/templates/report.html.j2", "mpcbench/solvers/qp/osqp_.py"):
        assert needed in names, needed
    sources = {p.relative_to(ROOT).as_posix() for pkg in ("solvers", "bench", "reports")
               for p in (ROOT / pkg).rglob("*.py")}
    assert {f"mpcbench/{s}" for s in sources} <= set(names)


@pytest.mark.slow
def test_the_installed_wheel_runs_from_an_unrelated_folder(venv, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    exe = venv / "bin" / "mpcbench"

    env = {k: v for k, v in os.environ.items() if k != "MPCBENCH_HISTORY"}  # the default location is tested

    def call(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(exe), *args], cwd=elsewhere, capture_output=True, text=True, timeout=600,
                              env=env)

    version = call("--version")
    assert version.returncode == 0 and version.stdout.startswith("mpcbench 0."), version
    solvers = call("solvers")
    assert solvers.returncode == 0 and "ipopt-ms" in solvers.stdout and "rti-osqp" in solvers.stdout
    out = tmp_path / "runs" / "fig7"
    run = call("run", "--scenarios", "fig7", "--solvers", "ipopt-ms,rti-osqp", "--out", str(out))
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Traceback" not in run.stderr and "\r" not in run.stderr  # no bar in a log
    results = pd.read_parquet(out / "results.parquet")
    assert list(results.status) == ["converged", "converged"] and list(results.steps) == [32, 32]
    assert (out / "report.html").is_file()
    assert list(elsewhere.iterdir()) == []  # nothing where the user stands
    assert (tmp_path / "runs" / "history.sqlite").is_file(), run.stderr  # the history sits beside the runs
    meta = json.loads((out / "run.json").read_text())
    assert meta["git"]["commit"] is None and meta["git"]["install"].startswith("archive")
    py = venv / "bin" / "python"
    where = subprocess.run([str(py), "-c", "import mpcbench.bench.cli as c; print(c.__file__)"], cwd=elsewhere,
                           capture_output=True, text=True)
    assert str(venv) in where.stdout
    bare = subprocess.run([str(py), "-c", "import solvers"], cwd=elsewhere, capture_output=True, text=True)
    assert bare.returncode != 0 and "No module named 'solvers'" in bare.stderr


@pytest.mark.slow
def test_a_venv_inside_another_repository_records_no_foreign_commit(venv, tmp_path):
    other = tmp_path / "other-repo"
    other.mkdir()
    subprocess.run(["git", "init", "-q", str(other)], check=True)
    code = "import json; from mpcbench.bench.record import meta; print(json.dumps(meta.git_state()))"
    res = subprocess.run([str(venv / "bin" / "python"), "-c", code],
                         cwd=other, capture_output=True, text=True, check=True)
    assert json.loads(res.stdout)["commit"] is None
