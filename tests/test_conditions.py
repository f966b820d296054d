"""What else the machine was doing as a run began: recorded, reported, and warned of."""

import json
import subprocess
import sys
import time

from mpcbench.bench.record import meta


def test_doubts_name_what_makes_timings_doubtful():
    calm = {"load_1min": 0.3, "busy_processes": 0, "governor": "performance"}
    assert meta.doubts(calm, 2) == []
    assert meta.doubts(calm | {"governor": "unknown"}, 2) == []  # nothing to say where it cannot be read
    assert meta.doubts(calm | {"load_1min": 1.7}, 2) == []  # a minute's mean that lags a finished run
    busy = {"load_1min": 2.5, "busy_processes": 2, "governor": "powersave"}
    assert meta.doubts(busy, 2) == ["load average 2.5 on 2 cores", "2 other busy process(es)",
                                    "CPU frequency governor powersave (not performance)"]


def test_a_process_spinning_beside_a_run_is_seen_recorded_and_warned_of(tmp_path, capsys):
    from mpcbench.bench.cli import main

    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)  # let it be scheduled
        seen = max(meta.conditions()["busy_processes"] for _ in range(5))
        assert seen >= 1
        out = tmp_path / "run"
        assert main(["run", "--scenarios", "fig7", "--solvers", "rti-osqp", "--quality", "off", "--out", str(out),
                     "--no-history"]) == 0
    finally:
        spin.kill()
        spin.wait()
    cond = json.loads((out / "run.json").read_text())["conditions"]
    assert set(cond) == {"load_1min", "load_5min", "governor", "busy_processes", "doubts"}
    assert cond["busy_processes"] >= 1 and any("other busy process" in d for d in cond["doubts"])
    assert "mpcbench: warning: timings may be doubtful:" in capsys.readouterr().err
    report = (out / "report.md").read_text()
    assert "at the start" in report and "timings may be doubtful" in report


def test_a_run_from_the_source_checkout_records_its_commit():
    import shutil
    from pathlib import Path

    import pytest

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("git cannot read this checkout")
    state = meta.git_state()
    assert state["commit"] == head.stdout.strip() and isinstance(state["dirty"], bool)
