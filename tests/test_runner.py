"""Running a grid into a folder: a kill and a resume, complete grids, what the folder holds of the grid."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.define.grid import load
from mpcbench.bench.execute.runner import grid_ids
from mpcbench.bench.record.ids import id_strings
from tests.helpers import poses_grid as _grid


def _held(out: Path) -> set[str]:
    from mpcbench.bench.record import store

    if not (out / "grid.json").is_file():
        return set()
    return set(id_strings(store.done_ids(store.batches(out)[0])))


def test_sigkill_half_way_then_resume_gives_every_episode_once(tmp_path):
    grid = _grid(tmp_path, 30)
    out = tmp_path / "run"
    # the harness under test, not the plans: no quality checks (a sampled grid's resume: test_quality)
    cmd = [sys.executable, "-m", "mpcbench.bench.cli", "run", str(grid), "--out", str(out), "--jobs", "2",
           "--quiet", "--no-history", "--quality", "off"]
    # batches of 2 episodes: the run is killed with several batches written and more to come
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=os.environ | {"MPCBENCH_BATCH": "2"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(_held(out)) < 8:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = _held(out)
    assert 8 <= len(done_before) < 30 and not (out / "results.parquet").exists()
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history", "--quality", "off"]) == 2
    resume = ["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history", "--quality", "off"]
    assert main(resume) == 0
    r = pd.read_parquet(out / "results.parquet")
    assert len(r) == 30 and r.episode_id.is_unique
    ids = set(id_strings(grid_ids(out)))
    assert set(r.episode_id) == ids and done_before <= ids
    steps = pd.read_parquet(out / "steps.parquet", columns=["episode_id", "step"])
    assert not steps.duplicated().any() and set(steps.episode_id) <= ids


def test_resuming_a_complete_grid_does_nothing_and_says_so(tmp_path, capsys):
    grid = _grid(tmp_path, 2)
    out = tmp_path / "run"
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history"]) == 0
    before = (out / "results.parquet").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 0
    assert "nothing to do: all 2 episodes" in capsys.readouterr().err
    assert (out / "results.parquet").stat().st_mtime_ns == before


def test_resuming_a_complete_grid_from_the_same_file_generates_nothing(tmp_path, capsys, monkeypatch):
    """The fingerprint in grid.json stands for the grid; any change to what made it takes the full path."""
    from mpcbench.bench.define import grid as gridlib

    grid = _grid(tmp_path, 2)
    out = tmp_path / "run"
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history"]) == 0
    capsys.readouterr()
    real = gridlib.load

    def no_load(*args, **kwargs):
        raise AssertionError("the grid was generated again")

    monkeypatch.setattr(gridlib, "load", no_load)
    assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 0
    assert "nothing to do: all 2 episodes" in capsys.readouterr().err
    # grid.json names the ids' file, which holds them sorted as 64-bit numbers (no string of them) ...
    held = json.loads((out / "grid.json").read_text())
    ids = set(pd.read_parquet(out / "results.parquet").episode_id)
    values = np.load(out / "grid-ids.npy", allow_pickle=False)
    assert held["ids_file"] == "grid-ids.npy" and "ids" not in held and held["episodes"] == 2
    assert values.dtype == np.uint64 and id_strings(values) == sorted(ids)
    # ... a folder whose grid.json holds them, as older versions wrote them (one string of
    # fixed-width ids, or a list), is still complete ...
    for older in ({"ids": "".join(sorted(ids)), "id_width": 16}, {"ids": sorted(ids), "id_width": None}):
        (out / "grid.json").write_text(json.dumps({k: v for k, v in held.items() if k != "ids_file"} | older))
        assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 0
        assert "nothing to do: all 2 episodes" in capsys.readouterr().err
    # ... and one whose ids' file is damaged or lost is found complete the long way (and left as it is)
    (out / "grid.json").write_text(json.dumps(held))
    monkeypatch.setattr(gridlib, "load", real)
    for damage in (lambda p: p.write_bytes(b"not an array"), lambda p: p.write_bytes(b""), Path.unlink):
        damage(out / "grid-ids.npy")
        assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 0
        assert "nothing to do: all 2 episodes" in capsys.readouterr().err
    monkeypatch.setattr(gridlib, "load", real)
    grid.write_text(grid.read_text() + "# the same grid, another file\n")
    assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 0
    assert "nothing to do: all 2 episodes" in capsys.readouterr().err  # found the long way
    grid.write_text(grid.read_text().replace("count = 2", "count = 3"))
    assert main(["run", str(grid), "--out", str(out), "--resume", "--quiet", "--no-history"]) == 2
    assert "holds the results of a different grid" in capsys.readouterr().err
    assert main(["run", str(grid.with_name("grid.toml")), "--solvers", "null", "--out", str(out), "--resume",
                 "--quiet", "--no-history"]) == 2  # other options: the long way, and refused


def test_a_grid_read_from_a_pipe_is_read_once(tmp_path):
    """``mpcbench run <(...)``: the fingerprint does not consume the pipe the grid loader reads."""
    import threading

    text = _grid(tmp_path, 2).read_text()
    fifo = tmp_path / "grid.fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_text(text))
    writer.start()
    try:
        assert main(["run", str(fifo), "--solvers", "null", "--out", str(tmp_path / "run"), "--quiet",
                     "--no-history"]) == 0
    finally:
        writer.join(5)
    assert len(pd.read_parquet(tmp_path / "run" / "results.parquet")) == 2


def test_an_episode_listed_twice_is_refused_before_anything_is_written(tmp_path):
    """The grid's hash is worked out once, and the walk that works it out finds an episode listed twice."""
    from mpcbench.bench import api
    from mpcbench.bench.execute import runner
    from mpcbench.bench.execute.jobs import expand

    specs = list(expand(load(_grid(tmp_path, 3, '"null"')).scenarios, ["null"]))
    with pytest.raises(runner.RunFolderError, match="the same episode appears twice"):
        api.execute([*specs, specs[1]], tmp_path / "run", opts=runner.RunOptions(jobs=1), quiet=True)
    assert not (tmp_path / "run").exists()
    assert runner.grid_id(specs) == runner.grid_id(specs[::-1])  # the sorted ids: not their order


def test_a_refused_run_removes_the_run_folder_it_made(tmp_path, capsys):
    """A refusal removes what was made for the run (and only that: a folder that was there stays)."""
    grid = _grid(tmp_path, 6, '"null"')
    out = tmp_path / "a" / "b" / "run"
    assert main(["run", str(grid), "--out", str(out), "--executor", "dask", "--quiet", "--no-history"]) == 2
    assert "--executor dask needs --scheduler" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    there = tmp_path / "there"
    there.mkdir()
    assert main(["run", str(grid), "--out", str(there), "--executor", "dask", "--quiet", "--no-history"]) == 2
    assert there.is_dir() and not list(there.iterdir())
    assert main(["run", str(grid), "--out", str(out), "--jobs", "1", "--quiet", "--no-history"]) == 0
    assert len(pd.read_parquet(out / "results.parquet")) == 6
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history"]) == 2
    assert "already holds this grid (6 of 6 episodes done)" in capsys.readouterr().err


@pytest.mark.slow  # runs and reports a grid: 6 s
def test_a_grid_too_large_to_hold_is_stored_and_recorded_whole_and_reported_from_a_sample(tmp_path, monkeypatch,
                                                                                          capsys):
    """Past ``RESULT_SAMPLE`` episodes the end phase holds a fixed sample; the tables and the history keep all."""
    import sqlite3

    from mpcbench.bench import api
    from mpcbench.bench.record import store

    monkeypatch.setattr(api, "RESULT_SAMPLE", 5)
    monkeypatch.setattr(api, "STEP_SAMPLE", 2)
    monkeypatch.setenv("MPCBENCH_BATCH", "3")  # several batches, so results.parquet is written batch by batch
    out, db = tmp_path / "run", tmp_path / "history.sqlite"
    assert main(["run", str(_grid(tmp_path, 12, '"null"')), "--out", str(out), "--jobs", "1", "--history",
                 str(db)]) == 0
    printed = capsys.readouterr().err
    stored = pd.read_parquet(out / "results.parquet")
    assert len(stored) == 12 and stored.episode_id.is_unique
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT count(*) FROM summaries").fetchone()[0] == 12
    steps = pd.read_parquet(out / "steps.parquet", columns=["episode_id"])
    assert set(steps.episode_id) == set(stored.episode_id)
    # the CLI's summary counts every episode; its median comes from the sample and says so
    line = next(row for row in printed.splitlines() if row.startswith("null "))
    assert line.split()[1] == "12" and "5-episode sample" in printed
    smallest = sorted(stored.episode_id)[:5]
    for render in ("run", "report"):
        if render == "report":
            assert main(["report", str(out)]) == 0
        text = (out / "report.md").read_text()
        assert "This grid has 12 episodes" in text and "fixed sample of 5 of them" in text
        assert "the steps of 2 of the sample" in text
        every = text[text.index("**Every episode**"):].split("\n\n")[1].splitlines()
        row = [c.strip() for c in every[2].strip("|").split("|")]
        assert row[:2] == ["null", "12"]
        head = [c.strip() for c in every[0].strip("|").split("|")]
        counts = {h: int(v) for h, v in zip(head, row, strict=True) if h in {"converged", "stuck", "collision"}}
        assert sum(counts.values()) == 12 and counts == stored.status.value_counts().to_dict()
        # the episode table shows the sample: the five smallest ids' variants
        variants = set(stored.set_index("episode_id").loc[smallest, "variant"])
        shown = text[text.index("**Episode outcomes"):].split("\n\n")[1].splitlines()[2:]
        assert {r.strip("|").split("|")[1].strip() for r in shown} == variants
    # a results sample smaller than the step sample holds the steps of its own episodes only
    run = store.load_run(out, None, step_episodes=10, result_episodes=3)
    assert set(run.results.episode_id) == set(smallest[:3]) and run.episodes == 12
    assert set(run.steps.episode_id) == set(smallest[:3])
