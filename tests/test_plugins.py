"""Plugins: the example plugin under examples/plugin/, installed, found and run; broken ones reported."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
MPCBENCH = [sys.executable, "-m", "mpcbench.bench.cli"]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """examples/plugin installed into a folder of its own (found through PYTHONPATH, like site-packages)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(ROOT / "examples" / "plugin")], check=True,
                   capture_output=True, text=True, timeout=300)
    return target


def _cli(site: Path, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = os.environ | {"PYTHONPATH": str(site)}
    return subprocess.run([*MPCBENCH, *args], env=env, capture_output=True, text=True, timeout=600,
                          cwd=cwd or ROOT)


@pytest.mark.slow  # installs the example plugin: 8 s
def test_the_example_plugin_appears_and_runs(site, tmp_path):
    solvers = _cli(site, "solvers")
    assert solvers.returncode == 0 and solvers.stderr == ""
    line = next(ln for ln in solvers.stdout.splitlines() if ln.startswith("ipopt-ms-lbfgs "))
    assert "available" in line and "(plugin mpcbench_example_plugin:ipopt_ms_lbfgs)" in line
    assert any(ln.split()[:1] == ["omni"] for ln in _cli(site, "scenarios").stdout.splitlines())
    out = tmp_path / "omni"
    run = _cli(site, "run", str(ROOT / "examples" / "plugin" / "omni.toml"), "--out", str(out), "--no-history",
               "--quiet", "--jobs", "1")
    assert run.returncode == 0, run.stderr
    res = pd.read_parquet(out / "results.parquet").set_index("solver")
    assert set(res.index) == {"ipopt-ms-lbfgs", "ipopt-ms", "rti-osqp"} and (res.status == "converged").all()
    assert (res.plant == "cvodes").all()  # the plugin's model has no closed form
    # the same problem: the L-BFGS Hessian changes the iterations, not where the robot ends
    assert abs(res.final_y["ipopt-ms-lbfgs"] - res.final_y["ipopt-ms"]) < 0.01
    assert res.solver_iterations_mean["ipopt-ms-lbfgs"] != res.solver_iterations_mean["ipopt-ms"]


def _distribution(folder: Path, name: str, entry_points: str) -> Path:
    """An installed distribution's metadata in ``folder`` (on the path beside the example plugin)."""
    dist = folder / f"mpcbench_{name}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: mpcbench-{name}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(entry_points)
    return dist


def test_a_broken_plugin_is_one_line_and_breaks_nothing(site, tmp_path):
    _distribution(
        tmp_path, "broken",
        "[mpcbench.backends]\nghost = no_such_module:spec\nipopt-ms = mpcbench_example_plugin:ipopt_ms_lbfgs\n"
        "[mpcbench.models]\nunicycle = mpcbench_example_plugin:omni\n")
    both = Path(f"{tmp_path}{os.pathsep}{site}")
    res = _cli(both, "solvers")
    assert res.returncode == 0
    warnings = res.stderr.strip().splitlines()
    assert len(warnings) == 3 and all(w.startswith("mpcbench: warning: plugin ") for w in warnings)
    assert any("'ghost' (no_such_module:spec" in w and "ModuleNotFoundError" in w for w in warnings)
    assert any("'ipopt-ms'" in w and "is taken" in w for w in warnings)
    assert any("'unicycle'" in w and "is taken" in w for w in warnings)
    assert "ipopt-ms-lbfgs" in res.stdout  # the good plugin still works


def test_a_hostile_plugin_is_one_line_and_breaks_nothing(site, tmp_path):
    """One that exits at import, one named like the null instrument, a model whose position is not a state."""
    _distribution(
        tmp_path, "hostile",
        "[mpcbench.backends]\nexiter = mpcbench_hostile_exit:spec\nnull = mpcbench_example_plugin:ipopt_ms_lbfgs\n"
        "[mpcbench.models]\nfarpos = mpcbench_hostile_model:model\n")
    (tmp_path / "mpcbench_hostile_exit.py").write_text("import sys\nsys.exit(3)\n")
    (tmp_path / "mpcbench_hostile_model.py").write_text(
        "from mpcbench.solvers.models import Model\n\n\ndef model():\n"
        "    return Model('farpos', ('x', 'y'), ('v', 'w'), lambda x, u: u, position=(0, 7), heading=-1)\n")
    both = Path(f"{tmp_path}{os.pathsep}{site}")
    for command in ("solvers", "scenarios"):
        res = _cli(both, command)
        assert res.returncode == 0, res.stderr
        warnings = res.stderr.strip().splitlines()
        assert len(warnings) == 3 and all(w.startswith("mpcbench: warning: plugin ") for w in warnings), warnings
        assert any("'exiter'" in w and "SystemExit: 3" in w for w in warnings)
        assert any("'null'" in w and "is taken" in w for w in warnings)
        assert any("'farpos'" in w and "position = (0, 7): expected two distinct state indices in 0..1" in w
                   for w in warnings)
    assert "instrument, not a solver" in _cli(both, "solvers").stdout  # null is still the instrument
