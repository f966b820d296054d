"""Grids at scale: isolation, timeouts, crashes, SIGKILL and resume, Dask, generators."""

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.generators import GeneratorError, generate, reachable
from mpcbench.bench.grid import GridError, load
from mpcbench.bench.ids import id_strings
from mpcbench.bench.runner import grid_ids
from mpcbench.bench.scenarios import builtin
from mpcbench.solvers import registry
from mpcbench.solvers.registry import BackendSpec

TIMING = {"build_time_s", "first_solve_time_s", "solve_time_median_s", "solve_time_p95_s", "solve_time_max_s",
          "solve_time_total_s", "wall_time_s", "loop_time_s", "overhead_per_step_s", "deadline_misses",
          "episode_id"}


def _grid(tmp_path: Path, count: int, solvers: str = '"rti-osqp"', extra: str = "") -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(f'solvers = [{solvers}]\n{extra}\n[[generator]]\nkind = "random-poses"\nname = "poses"\n'
                    f'count = {count}\nseed = 11\nbase = "mehrez-free"\n')
    return path


@pytest.mark.slow  # waits out a 4 s timeout: 7 s
def test_hanging_and_segfaulting_backends_end_as_timeout_and_crashed(tmp_path):
    registry.register("test-hang", BackendSpec("tests.helpers:HangingBackend"))
    registry.register("test-segv", BackendSpec("tests.helpers:SegfaultBackend"))
    try:
        out = tmp_path / "run"
        t0 = time.monotonic()
        assert main(["run", "--scenarios", "fig7", "--solvers", "test-hang,test-segv,rti-osqp,ipopt-ms",
                     "--out", str(out), "--episode-timeout", "4", "--jobs", "2", "--quiet", "--no-history"]) == 0
        assert time.monotonic() - t0 < 60
    finally:
        registry.unregister("test-hang")
        registry.unregister("test-segv")
    r = pd.read_parquet(out / "results.parquet").set_index("solver")
    assert r.loc["test-hang", "status"] == "timeout" and "within 4 s" in r.loc["test-hang", "message"]
    assert r.loc["test-segv", "status"] == "crashed" and "SIGSEGV" in r.loc["test-segv", "message"]
    assert r.loc["rti-osqp", "status"] == "converged" and r.loc["ipopt-ms", "status"] == "converged"


def _held(out: Path) -> set[str]:
    from mpcbench.bench import store

    if not (out / "grid.json").is_file():
        return set()
    return set(id_strings(store.done_ids(store.scan_parts(out, grid_ids(out).read())[0])))


@pytest.mark.parametrize("spill", [None, "4"], ids=["ids held", "ids spilled"])
def test_sigkill_half_way_then_resume_gives_every_episode_once(tmp_path, monkeypatch, spill):
    """Also with the grid's ids in a scratch file (``MPCBENCH_SPILL``): the resume finds what is left
    by looking the ids up in grid-ids.npy a chunk at a time."""
    if spill is not None:
        monkeypatch.setenv("MPCBENCH_SPILL", spill)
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
    ids = set(id_strings(grid_ids(out).read()))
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
    from mpcbench.bench import grid as gridlib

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


@pytest.mark.slow  # a grid large enough to spill its ids: 9 s
def test_the_parent_lets_the_ids_go_while_the_episodes_run_and_finds_them_again_at_the_end(tmp_path,
                                                                                          monkeypatch):
    """The local pool's episodes work their ids out where they run; the end reads grid-ids.npy, checked
    against the grid's digest, or works them out again; a resume rewrites an ids file that is not the grid's."""
    from mpcbench.bench import api, runner, store
    from mpcbench.bench.jobs import expand

    specs = expand(load(_grid(tmp_path, 6, '"null"')).scenarios, ["null"])
    want = sorted(id_strings(specs.ids))
    handed = []
    real = runner.LocalPool.run

    def watched(self, todo, *args, **kwargs):
        handed.append((specs.held_ids(), [s._id for s in todo]))
        return real(self, todo, *args, **kwargs)

    monkeypatch.setattr(runner.LocalPool, "run", watched)
    out = tmp_path / "run"
    api.execute(specs, out, opts=runner.RunOptions(jobs=1), quiet=True)
    assert handed == [(None, [None] * 6)] and specs.held_ids() is None
    assert sorted(pd.read_parquet(out / "results.parquet").episode_id) == want
    grid = runner.grid_id(specs)  # worked out again
    assert id_strings(runner.grid_set(out, grid).read()) == want
    # written a piece at a time under a header that says how many; a wrong count writes nothing
    store.write_ids(tmp_path / "pieces.npy", iter([np.array([1, 2], np.uint64), np.array([5], np.uint64)]), 3)
    assert np.load(tmp_path / "pieces.npy").tolist() == [1, 2, 5]
    with pytest.raises(ValueError, match="2 ids where 3"):
        store.write_ids(tmp_path / "short.npy", iter([np.array([1, 2], np.uint64)]), 3)
    assert not list(tmp_path.glob("*short*"))
    # an ids file of the right length that is not this grid's is no grid set, and the run writes it again
    store.write_ids(out / "grid-ids.npy", np.arange(6, dtype=np.uint64))
    assert runner.grid_ids(out) is not None and runner.grid_set(out, grid) is None
    runner._write_grid(out, specs, grid, None)
    assert id_strings(runner.grid_set(out, grid).read()) == want
    # grid-ids.npy unreadable at the end: the ids are worked out again, and every episode counts
    again = expand(load(_grid(tmp_path, 6, '"null"')).scenarios, ["null"])
    monkeypatch.setattr(runner, "grid_set", lambda out, grid: None)
    api.execute(again, tmp_path / "again", opts=runner.RunOptions(jobs=1), quiet=True)
    assert sorted(pd.read_parquet(tmp_path / "again" / "results.parquet").episode_id) == want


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


@pytest.mark.slow  # starts a local Dask cluster: 14 s
def test_dask_executor_gives_the_same_results_as_the_local_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    grid = _grid(tmp_path, 3, '"rti-osqp", "fatrop-ms"')
    local, remote, shared = tmp_path / "local", tmp_path / "dask", tmp_path / "shared"
    # --quality off: sampled quality depends on timing (the sample is priced by the clock)
    assert main(["run", str(grid), "--out", str(local), "--jobs", "2", "--quiet", "--no-history",
                 "--quality", "off"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        dask = ["--executor", "dask", "--scheduler", c.scheduler_address, "--quiet", "--no-history", "--quality",
                "off"]
        assert main(["run", str(grid), "--out", str(remote), *dask]) == 0
        # the workers store the episodes themselves (here they see the folder at the same path)
        assert main(["run", str(grid), "--out", str(shared), "--shared-dir", str(shared), *dask]) == 0
    from mpcbench.bench import store

    # results.parquet keeps the order the batches were written in; compare them sorted, as readers do
    a, b, c_ = (store.results_frame(pd.read_parquet(d / "results.parquet")) for d in (local, remote, shared))
    cols = [c for c in a.columns if c not in TIMING]
    pd.testing.assert_frame_equal(a[cols], b[cols])
    pd.testing.assert_frame_equal(a[cols], c_[cols])
    cols = ["episode_id", "step", "x", "y", "v", "omega"]
    # steps.parquet keeps the order episodes finished in; compare them episode by episode
    sa, sb, sc = (pd.read_parquet(d / "steps.parquet", columns=cols).sort_values(["episode_id", "step"])
                  .reset_index(drop=True) for d in (local, remote, shared))
    pd.testing.assert_frame_equal(sa, sb)
    pd.testing.assert_frame_equal(sa, sc)
    assert all("-" in name[2:] for name in store.batch_names(shared))  # every batch a worker's (tagged)


def test_dask_submits_a_bounded_window_of_tasks_ahead_of_the_results(tmp_path, monkeypatch):
    """The client holds a few tasks per worker, not the grid: one more is submitted as each finishes."""
    distributed = pytest.importorskip("distributed")
    from mpcbench.bench import pool
    from mpcbench.bench.jobs import expand

    monkeypatch.setattr(pool, "DASK_AHEAD", 2)
    specs = expand(load(_grid(tmp_path, 12, '"null"')).scenarios, ["null"])
    got, ahead = [], []

    class Counting:
        """The client, counting the tasks submitted and not yet stored."""

        def __init__(self, client):
            self.client = client

        def __getattr__(self, name):
            return getattr(self.client, name)

        def submit(self, *args, **kwargs):
            ahead.append(len(ahead) + 1 - len(got))
            return self.client.submit(*args, **kwargs)

    with (distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as c,
          distributed.Client(c) as client):
        pool.run_dask(specs, Counting(client), 60.0, got.append, size=1)
    assert sorted(r["episode_id"] for r, _ in got) == sorted(s.id for s in specs)  # each once
    assert all(r["status"] == "stuck" for r, _ in got) and len(ahead) == 12
    assert max(ahead) <= 2 + 1, ahead  # the window, and the one submitted before a result is stored


def test_shared_dir_the_workers_do_not_see_is_refused_in_one_line(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "run"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        assert main(["run", "--scenarios", "fig7", "--solvers", "null", "--out", str(out), "--executor", "dask",
                     "--scheduler", c.scheduler_address, "--shared-dir", str(tmp_path / "elsewhere"),
                     "--quiet", "--no-history"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shared-dir = " in err[0] and "do not see the run folder" in err[0], err
    assert not (out / "parts").exists() and not (out / "results.parquet").exists()
    assert main(["run", "--scenarios", "fig7", "--solvers", "null", "--out", str(out), "--shared-dir", str(out),
                 "--quiet", "--no-history"]) == 2  # without --executor dask
    assert "with --executor dask" in capsys.readouterr().err


@pytest.mark.slow
def test_a_lost_dask_worker_reruns_only_the_episodes_it_had_not_stored(tmp_path, monkeypatch):
    """Tasks of five episodes; the third kills its worker, which is restarted and runs that task again."""
    distributed = pytest.importorskip("distributed")
    from mpcbench.bench import store
    from mpcbench.bench.jobs import expand
    from mpcbench.bench.pool import run_dask, task_tag
    from tests.helpers import register_on_workers

    registry.register("test-kill-worker", BackendSpec("tests.helpers:WorkerKillingBackend"))
    try:
        scenarios = load(_grid(tmp_path, 20)).scenarios  # four tasks of five for the one worker
        specs = expand(scenarios[:2], ["null"]) + expand(scenarios[2:3], ["test-kill-worker"]) \
            + expand(scenarios[3:], ["null"])
    finally:
        registry.unregister("test-kill-worker")
    out = tmp_path / "run"
    (out / "parts").mkdir(parents=True)
    monkeypatch.setenv("MPCBENCH_TEST_KILL_ONCE", str(tmp_path / "killed"))
    monkeypatch.setenv("MPCBENCH_BATCH", "1")  # the workers store each episode as it finishes
    stored, lost = [], []
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster, distributed.Client(cluster) as client:
        client.register_plugin(register_on_workers())
        run_dask(specs, client, 60.0, lost.append, (out, str(out)), stored.append, size=5)
    assert (tmp_path / "killed").is_file()  # the worker was lost once
    assert lost == [] and sorted(r["episode_id"] for r in stored) == sorted(s.id for s in specs)
    batches, broken = store.scan_parts(out, None)
    ids = [e for b in batches.values() for e in id_strings(b.ids)]
    assert broken == [] and sorted(ids) == sorted(s.id for s in specs)  # each stored once: none ran twice
    tag = task_tag(specs[:5])  # the task that lost its worker
    order = [id_strings(b.ids)[0] for name, b in sorted(batches.items()) if name.endswith(tag)]
    assert order[:2] == [specs[0].id, specs[1].id]  # stored before the loss, and not run again after it


@pytest.mark.parametrize("kind", ["random-poses", "obstacle-field", "trap", "narrow-gap"])
def test_generators_are_deterministic_for_a_seed(kind):
    a = [s.config() for s in generate(kind, "g", count=4, seed=3)]
    b = [s.config() for s in generate(kind, "g", count=4, seed=3)]
    c = [s.config() for s in generate(kind, "g", count=4, seed=4)]
    assert a == b and a != c
    assert all(s["seed"] == 3 for s in a)
    assert [s["variant"] for s in a] == ["0000", "0001", "0002", "0003"]


def test_obstacle_fields_have_free_reachable_starts_and_goals():
    for s in generate("obstacle-field", "f", count=10, seed=1, obstacles=6):
        p = s.problem
        assert p.clearance(*s.start[:2]) >= 0.1 and p.clearance(*p.goal[:2]) >= 0.1
        assert reachable(s.start, p.goal, p.obstacles, p.robot_radius, [-1.5, 1.5, -1.5, 1.5])


def test_reachability_sees_a_closed_ring():
    from mpcbench.solvers.problem import Obstacle

    ring = tuple(Obstacle(0.6 * __import__("math").cos(a), 0.6 * __import__("math").sin(a), 0.12)
                 for a in [i * 2 * 3.14159 / 24 for i in range(24)])
    assert not reachable((0.0, 0.0, 0.0), (1.2, 1.2, 0.0), ring, 0.05, [-1.5, 1.5, -1.5, 1.5])
    assert reachable((1.0, 1.2, 0.0), (1.2, 1.2, 0.0), ring, 0.05, [-1.5, 1.5, -1.5, 1.5])


@pytest.mark.parametrize(("table", "expect"), [
    ('kind = "obstacle-field"\nobstacles = 60\nradius = [0.4, 0.5]\nattempts = 3',
     "could not place a free, reachable start and goal"),
    ('kind = "random-poses"\nmin_distance = 9.0\nattempts = 5', "min_distance = 9.0"),
    ('kind = "spiral"', "unknown generator"),
    ('kind = "trap"\ncolour = 1', "colour = 1: not a parameter of 'trap'"),
    ('kind = "random-poses"\ncount = 0', "count = 0"),
])
def test_bad_generators_name_file_field_and_value(tmp_path, table, expect):
    path = tmp_path / "g.toml"
    path.write_text(f"[[generator]]\n{table}\n")
    with pytest.raises(GridError) as err:
        load(path)
    assert str(path) in str(err.value) and expect in str(err.value)


def test_generator_failures_and_missing_scheduler_exit_2(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('[[generator]]\nkind = "random-poses"\nmin_distance = 9.0\nattempts = 2\n')
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert main(["run", "--scenarios", "fig7", "--executor", "dask", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "min_distance = 9.0" in err and "needs --scheduler" in err
    assert not (tmp_path / "o").exists()
    with pytest.raises(GeneratorError):
        generate("trap", "t", count=1, width=-1.0, seed=0, min_distance=0.0)


def test_a_finished_episode_is_written_within_the_batch_time_even_if_no_other_finishes(tmp_path):
    from mpcbench.bench import store

    row = {"episode_id": "0" * 16, "scenario": "s", "variant": "", "solver": "null", "status": "converged",
           "steps": 1}
    writer = store.PartWriter(tmp_path, episodes=100, seconds=0.2)
    writer.add(row, [{"episode_id": "0" * 16, "scenario": "s", "variant": "", "solver": "null", "step": 0}])
    writer.tick()
    assert store.batch_names(tmp_path) == []  # not yet due
    time.sleep(0.25)
    writer.tick()  # what the pool calls at least once a second while episodes run
    [name] = store.batch_names(tmp_path)
    batch = store.read_batch(tmp_path / "parts", name)
    assert id_strings(batch.ids) == ["0" * 16] and batch.steps == 1


def _episode(i: int, steps: int) -> tuple[dict, list[dict]]:
    eid = f"{i:016x}"
    row = {"episode_id": eid, "scenario": "s", "variant": f"{i}", "solver": "null", "status": "converged",
           "steps": steps}
    return row, [{"episode_id": eid, "scenario": "s", "variant": f"{i}", "solver": "null", "step": k,
                  "x": float(i + k)} for k in range(steps)]


def _steps_files(out: Path, split: bool) -> pd.DataFrame:
    """Every consolidated step, from each file that holds them; no file left that none names."""
    from mpcbench.bench import store

    files = store.step_files(out)
    assert (len(files) > 1) == split and files[-1] == out / "steps.parquet"
    assert store.stray_steps(out) == []
    return store.steps_frame(pd.concat([pd.read_parquet(f) for f in files], ignore_index=True))


@pytest.fixture(params=["one file", "split"])
def split(request, monkeypatch) -> bool:
    """Consolidated steps in one file, or (small row groups, one per file) spread over several."""
    from mpcbench.bench import store

    if request.param == "split":
        monkeypatch.setattr(store, "ROW_GROUP", 4)
        monkeypatch.setattr(store, "STEP_FILE_GROUPS", 1)
    return request.param == "split"


def test_consolidated_steps_are_on_disk_once_and_every_round_keeps_every_episode_once(tmp_path, split):
    """Batches -> steps.parquet, more batches -> steps.parquet again; a kill that left a copy behind."""
    import shutil

    from mpcbench.bench import store

    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=2, seconds=60)
    episodes = [_episode(i, 3 + i % 4) for i in range(9)]
    ids = [row["episode_id"] for row, _ in episodes]
    for row, steps in episodes[:4]:
        writer.add(row, steps)
    store.consolidate(out, ids, {}, {})
    assert list((out / "parts").glob("*.steps.parquet")) == []  # steps.parquet holds them now
    assert set(store.merged_batches(out)) == set(store.batch_names(out))
    before = store.step_files(out)
    for row, steps in episodes[4:6]:
        writer.add(row, steps)
    last = store.batch_names(out)[-1]
    kept = tmp_path / "copy"
    shutil.copy(out / "parts" / f"{last}.steps.parquet", kept)
    store.consolidate(out, ids, {}, {})
    assert not any(f.exists() for f in before[:-1])  # the first round's further files are replaced
    shutil.copy(kept, out / "parts" / f"{last}.steps.parquet")  # as if killed before the removal
    if split:  # as if a kill cut a consolidation short after it moved a further file into place
        shutil.copy(store.step_files(out)[0], out / "steps-0123abcd-0000.parquet")
    for row, steps in episodes[6:]:
        writer.add(row, steps)
    writer.close()
    run = store.consolidate(out, ids, {}, {})
    want = store.steps_frame([s for _, steps in episodes for s in steps])
    got = _steps_files(out, split)
    pd.testing.assert_frame_equal(got[want.columns], want, check_dtype=False)
    pd.testing.assert_frame_equal(store.load_run(out).steps[want.columns], want, check_dtype=False)
    assert len(run.results) == 9 and run.results.episode_id.is_unique
    assert list((out / "parts").glob("*.steps.parquet")) == []
    # every batch is whole, the steps of each counted in steps.parquet's footer
    batches, broken = store.scan_parts(out, set(ids))
    assert broken == [] and len(store.done_ids(batches)) == 9


def test_a_consolidated_batch_dropped_and_run_again_keeps_its_steps_once(tmp_path, split):
    """steps.parquet holds a batch whose summaries were then lost: its episodes ran again in a new
    batch, and the old copy of their steps does not count (it was kept beside the new one)."""
    from mpcbench.bench import store

    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=3, seconds=60)
    episodes = [_episode(i, 2 + i % 3) for i in range(6)]
    ids = [row["episode_id"] for row, _ in episodes]
    for row, steps in episodes:
        writer.add(row, steps)
    store.consolidate(out, ids, {}, {})
    first = store.batch_names(out)[0]
    (out / "parts" / f"{first}.results.parquet").write_bytes(b"garbage")  # lost: its 3 episodes run again
    _, broken = store.scan_parts(out, ids, drop=True)
    assert len(broken) == 1 and len(store.done_ids(store.scan_parts(out, ids)[0])) == 3
    for row, steps in episodes[:3]:
        writer.add(row, steps)
    writer.close()
    run = store.consolidate(out, ids, {}, {}, sample=100)
    want = store.steps_frame([s for _, steps in episodes for s in steps])
    got = _steps_files(out, split)
    pd.testing.assert_frame_equal(got[want.columns], want, check_dtype=False)  # each step once
    assert len(run.results) == 6 and len(run.steps) == len(want)


def test_batches_of_different_columns_are_consolidated_into_the_union_of_their_columns(tmp_path):
    """A plugin's column in some batches only: the tables hold it, empty where a batch lacks it."""
    from mpcbench.bench import store

    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=1, seconds=60)
    episodes = [_episode(i, 2) for i in range(4)]
    episodes[1][0]["plugin_score"] = 1.5  # in the second batch's summaries only ...
    for s in episodes[2][1]:
        s["plugin_residual"] = 0.25  # ... and in the third batch's steps only
    for row, steps in episodes:
        writer.add(row, steps)
    writer.close()
    assert len(store.batch_names(out)) == 4
    run = store.consolidate(out, [row["episode_id"] for row, _ in episodes], {}, {})
    results = pd.read_parquet(out / "results.parquet").set_index("variant")
    assert results.loc["1", "plugin_score"] == 1.5 and results.drop(index="1").plugin_score.isna().all()
    steps = pd.read_parquet(out / "steps.parquet")
    assert len(steps) == 8 and (steps.variant == "2").sum() == 2
    assert (steps[steps.variant == "2"].plugin_residual == 0.25).all()
    assert steps[steps.variant != "2"].plugin_residual.isna().all()
    assert "plugin_score" in run.results.columns and "plugin_residual" in run.steps.columns


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _pid() -> list[int]:
    return [os.getpid()]


def _then_hang() -> Iterator[int]:
    yield os.getpid()
    time.sleep(30)


def test_one_child_runs_a_batch_and_a_failure_costs_only_its_own_call():
    """A Dask task forks once for its batch; a call past its limit or whose child dies is replaced.

    Each stage of a call has a deadline of its own, and a call that fails keeps the stages it had finished.
    """
    from mpcbench.bench.pool import ChildFailed, _children

    t0 = time.monotonic()
    out = list(_children([_pid, _pid, lambda: [_die()], _pid, lambda: [time.sleep(30)], _then_hang, _pid], 1.0))
    assert time.monotonic() - t0 < 30
    [first], [second], died, [third], hung, staged, [fourth] = out
    assert first == second != os.getpid()  # the first two calls shared one child
    assert isinstance(died, ChildFailed) and died.status == "crashed" and "SIGKILL" in str(died) and not died.done
    assert third not in (first, os.getpid())  # a new child took the calls after the dead one
    assert isinstance(hung, ChildFailed) and hung.status == "timeout" and "within 1 s" in str(hung)
    assert isinstance(staged, ChildFailed) and staged.status == "timeout" and len(staged.done) == 1
    assert fourth not in (first, third, staged.done[0])


def _hung_reference(*args: Any) -> dict[str, Any]:
    time.sleep(30)
    return {}


@pytest.mark.parametrize("where", ["local", "forked"])
def test_a_reference_past_its_deadline_costs_the_episode_nothing(monkeypatch, where):
    """The reference closed loop has a deadline of its own: lost, it is recorded so; the episode keeps its row."""
    from mpcbench.bench import jobs
    from mpcbench.bench.pool import LocalPool, forked_results

    monkeypatch.setattr(jobs, "reference_of", _hung_reference)  # the workers are forked: they see it
    spec = jobs.EpisodeSpec(builtin("fig7")[0].with_(max_steps=3), "ipopt-ms", "sample")
    got: list[Any] = []
    if where == "local":
        LocalPool(1, 2.0).run([spec], got.append)
    else:
        got = list(forked_results([spec], 2.0))
    [(row, steps)] = got
    assert row["status"] == "max_steps" and row["steps"] == 3 and len(steps) == 3  # the episode's own result
    assert row["reference_status"] == "timeout" and not row["reference_solved"] and not row["succeeded"]
    assert row["failure_kind"] == "" and "reference: no result within 2 s" in row["message"]


@pytest.mark.slow  # runs and reports a grid: 6 s
def test_a_grid_too_large_to_hold_is_stored_and_recorded_whole_and_reported_from_a_sample(tmp_path, monkeypatch,
                                                                                          capsys):
    """Past ``RESULT_SAMPLE`` episodes the end phase holds a fixed sample; the tables and the history keep all."""
    import sqlite3

    import pyarrow.parquet as pq

    from mpcbench.bench import api, store

    # results.parquet in at most RESULT_GROUPS row groups, of RESULT_ROWS to RESULT_ROWS_MAX summaries
    assert [store.result_rows(n) for n in (1, 10**7, 10**8, 10**9)] == [16_384, 16_384, 97_657, 131_072]
    monkeypatch.setattr(store, "RESULT_ROWS", 2)
    monkeypatch.setattr(store, "RESULT_GROUPS", 3)
    monkeypatch.setattr(api, "RESULT_SAMPLE", 5)
    monkeypatch.setattr(api, "STEP_SAMPLE", 2)
    monkeypatch.setenv("MPCBENCH_BATCH", "3")  # several batches, so results.parquet is written batch by batch
    out, db = tmp_path / "run", tmp_path / "history.sqlite"
    assert main(["run", str(_grid(tmp_path, 12, '"null"')), "--out", str(out), "--jobs", "1", "--history",
                 str(db)]) == 0
    printed = capsys.readouterr().err
    stored = pd.read_parquet(out / "results.parquet")
    assert len(stored) == 12 and stored.episode_id.is_unique
    assert pq.ParquetFile(out / "results.parquet").metadata.num_row_groups == 3  # of 4 = 12 / 3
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


def test_a_generated_grid_holds_recipes_that_make_the_same_scenarios_and_ids(tmp_path):
    """Generated scenarios are held as recipes (``grid.Draw``) in compact specs (``jobs.Specs``):
    the same scenarios and ids, in the same order, in a few dozen bytes an episode."""
    import gc
    import pickle
    import tracemalloc

    from mpcbench.bench.grid import Draw
    from mpcbench.bench.jobs import expand
    from mpcbench.bench.meta import version
    from mpcbench.bench.scenarios import episode_id

    path = _grid(tmp_path, 300, '"null"', extra="[grid]\nhorizon = [15, 25]\n")

    def made():  # the same scenarios, made and held
        drawn = generate("random-poses", "poses", seed=11, count=300, base="mehrez-free")
        return [s.with_(variant=f"{s.variant},horizon={n}", horizon=n) for s in drawn for n in (15, 25)]

    def held(make):  # bytes per spec that stay allocated once the specs are made
        gc.collect()
        tracemalloc.start()
        specs = make()
        gc.collect()
        size = tracemalloc.get_traced_memory()[0]
        tracemalloc.stop()
        return specs, size / len(specs)

    expand(load(path).scenarios[:2], ["null"]), made()  # fill the caches outside the measurement
    specs, lazy = held(lambda: expand(load(path).scenarios, ["null"]))
    _, full = held(lambda: expand(made(), ["null"]))
    eager = made()
    assert len(specs) == len(eager) == 600 and all(isinstance(s.source, Draw) for s in specs)
    for spec, sc in zip(specs, eager, strict=True):
        assert spec.label == sc.label and spec.scenario.config() == sc.config()
        assert spec.id == episode_id(sc, "null", version())
    assert len(set(specs)) == len(specs)  # hashable, though a recipe's [grid] combinations are dicts
    worker = pickle.loads(pickle.dumps(specs[-1]))  # what a worker gets: the recipe, made there
    assert worker.scenario.config() == eager[-1].config() and worker.id == specs[-1].id
    # measured here: about 23 (16 of them the id) against 680 bytes per episode (EpisodeSpecs with
    # recipes held 220; Specs with a source and a pair index per episode, 30)
    assert lazy < 28 and lazy < full / 10, (lazy, full)
    assert [s.id for s in specs[10:20]] == [s.id for s in list(specs)[10:20]]  # a slice is a view
    keep = np.arange(len(specs)) % 3 == 0
    assert [s.id for s in specs.where(keep)] == [s.id for s, k in zip(specs, keep, strict=True) if k]
    # the ids let go: the episodes handed out carry none and each works its own out; asked for, the
    # ids are worked out again, the same in the same order
    want = specs.ids.copy()
    specs.drop_ids()
    assert specs.held_ids() is None and len(specs) == 600 and specs[5]._id is None
    assert [s.id for s in specs] == id_strings(want)
    assert np.array_equal(specs.ids, want) and specs.held_ids() is not None
    sub = specs.where(keep)
    sub.drop_ids()
    assert id_strings(sub.ids) == id_strings(want[keep])


def test_a_generated_grid_is_held_as_its_plans_not_its_draws(tmp_path):
    """A million generated scenarios are a few objects until one is asked for, in the grid's order."""
    import tracemalloc

    from mpcbench.bench.grid import Draw, Draws

    path = tmp_path / "big.toml"
    path.write_text('solvers = ["null"]\n[[scenario]]\nname = "own"\nbase = "mehrez-free"\n'
                    '[[generator]]\nkind = "narrow-gap"\nname = "gaps"\ncount = 250000\nseed = 3\n'
                    'sweep = {gap = [0.4, 0.5]}\n[grid]\nhorizon = [15, 25]\n')
    load(path, 10**7)  # fill the caches outside the measurement
    tracemalloc.start()
    g = load(path, 10**7)
    size = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert len(g.scenarios) == 2 + 2 * 250_000 * 2 and size < 200_000, size  # not 150 bytes a draw
    [own, draws] = g.scenarios.segments
    assert isinstance(draws, Draws) and len(own) == 2
    # the order a list of the draws had: sweep value, then index, then combination
    for k in (0, 1, 2, 3, 499_999, 500_000, 999_999):
        d = g.scenarios[2 + k]
        value, rest = divmod(k, 500_000)
        i, combo = divmod(rest, 2)
        assert isinstance(d, Draw) and (d.i, d.value) == (i, (0.4, 0.5)[value])
        assert d.label == f"gaps[gap={(0.4, 0.5)[value]},{i:04d},horizon={(15, 25)[combo]}]"
    assert [d.label for d in g.scenarios[:6]] == [d.label for _, d in zip(range(6), g.scenarios, strict=False)]
    assert g.scenarios[-1].make().problem.horizon == 25


def test_a_wrong_grid_axis_on_a_generator_is_named_when_the_grid_is_read(tmp_path):
    path = _grid(tmp_path, 3, '"null"', extra="[grid]\nhorizon = [0]\n")
    with pytest.raises(GridError) as err:
        load(path)
    msg = str(err.value)
    assert str(path) in msg and "horizon = 0" in msg and "poses[0000]" in msg and "\n" not in msg


def test_specs_held_as_runs_give_the_episodes_expand_lists_in_its_order():
    """Scenarios with backends of their own (the paper's): runs of sources, a subset of a subset,
    negative indices and the backends used, against the specs listed one by one."""
    from mpcbench.bench.api import paper_specs
    from mpcbench.bench.jobs import EpisodeSpec, Specs
    from mpcbench.bench.scenarios import BUILTIN_SETS

    specs = paper_specs()
    listed = [EpisodeSpec(sc, solver, "sample") for sc in BUILTIN_SETS["paper"] + BUILTIN_SETS["mehrez"]
              for solver in sc.solvers]

    def key(s: EpisodeSpec) -> tuple[str, str, str, str]:
        return s.label, s.solver, s.quality, s.id

    want = [key(s) for s in listed]
    assert len(specs) == len(want) and len({s for _, s, _, _ in want}) > 1
    assert len(specs._runs) < len(specs)  # sources with the same backends share a run
    assert [key(s) for s in specs] == want and [key(specs[k]) for k in range(len(specs))] == want
    assert key(specs[-1]) == want[-1] and key(specs[-len(specs)]) == want[0]
    assert [key(s) for s in specs[::-3]] == want[::-3] and [key(s) for s in specs[-5:]] == want[-5:]
    with pytest.raises(IndexError):
        specs[len(specs)]
    keep = np.arange(len(specs)) % 3 != 1
    sub = specs.where(keep)[1::2]
    picked = [w for w, k in zip(want, keep, strict=True) if k][1::2]
    assert [key(s) for s in sub] == picked and key(sub[-1]) == picked[-1]
    assert sub.solvers == list(dict.fromkeys(s for _, s, _, _ in picked))
    assert specs.solvers == list(dict.fromkeys(s for _, s, _, _ in want))
    again = Specs.of(listed)
    assert [key(s) for s in again] == want and again.solvers == specs.solvers
    named = Specs.of([EpisodeSpec(s.source, s.solver, s.quality, f"{k:016x}") for k, s in enumerate(listed)])
    named.drop_ids()  # ids given, not worked out from the scenarios: kept
    assert named.held_ids() is not None and named[3].id == f"{3:016x}"


def test_ids_are_held_as_numbers_and_keep_the_digest_and_order_of_their_strings(monkeypatch):
    """Hex ids as 64-bit numbers (8 bytes, not 16), the grid digest as the sorted strings'; other ids as bytes."""
    import hashlib

    from mpcbench.bench import ids

    strings = [hashlib.sha256(str(i).encode()).hexdigest()[:16] for i in range(1000)]
    held = ids.id_values(strings)
    assert held.dtype == np.uint64 and held.nbytes == 8 * len(strings)
    assert ids.id_strings(held) == strings  # in their order
    assert ids.id_strings(ids.id_set(held)) == sorted(strings)  # numbers sort as the strings do
    want = hashlib.sha256("\n".join(sorted(strings)).encode()).hexdigest()[:16]
    assert ids.digest(ids.id_set(strings)) == want  # the grid id older folders hold
    assert ids.same(ids.unpack({"ids": "".join(sorted(strings)), "id_width": 16}), ids.id_set(strings))
    assert ids.same(ids.unpack({"ids": strings}), ids.id_set(strings))  # a list, as the first versions wrote
    assert ids.id_values(np.array(strings, dtype="S16")).dtype == np.uint64
    other = ["a", "0123456789ABCDEF", "xyz"]  # not 16 lowercase hex digits: bytes
    assert ids.id_values(other).dtype.kind == "S" and ids.id_strings(ids.id_values(other)) == other
    mixed = ids.joined([held[:3], ids.id_values(other)])
    assert ids.id_strings(mixed) == strings[:3] + other
    assert ids.contains(ids.id_set(mixed), held[:5]).tolist() == [True] * 3 + [False] * 2
    assert ids.contains(held[:2], ids.id_values(other)).tolist() == [False] * 3
    assert ids.same(ids.id_set(strings[:3]), ids.id_set(np.array(strings[:3], dtype="S16")))
    assert not ids.same(ids.id_set(strings[:3]), ids.id_set(strings[:2]))
    # an id set holds each id once, sorted (one that is so already is not copied); positions finds them
    # (-1: not there)
    ordered = ids.id_set(held)
    assert ids.id_set(ordered) is ordered and ids.id_set(held) is not held
    assert ids.id_set(ordered[::-1]) is not ordered and ids.same(ids.id_set(ordered[::-1]), ordered)
    # ... and a piece at a time (by the ids' top bits): the same set, the same digest, no copy of it all
    rng = np.random.default_rng(5)
    many = rng.integers(0, 2**64, size=ids.PIECES * ids.CHUNK + 1000, dtype=np.uint64)
    many[-10:] = many[:10]  # repeats
    whole = ids.id_set(many)
    pieces = list(ids.set_pieces(many))
    assert len(pieces) == ids.PIECES and max(len(p) for p in pieces) < len(many) / 8
    assert np.array_equal(np.concatenate(pieces), whole) and sum(map(len, pieces)) == len(whole) == len(many) - 10
    assert ids.digest(ids.set_pieces(many)) == ids.digest(whole)
    assert [len(p) for p in ids.set_pieces(held)] == [len(held)]  # a small set: one piece
    twice = ids.id_set(strings[:4] + strings[:2])
    assert ids.id_strings(twice) == sorted(strings[:4])
    assert ids.positions(twice, ids.id_values(strings[:5])).tolist() == [
        sorted(strings[:4]).index(s) for s in strings[:4]] + [-1]
    # chunks gathered into one array (their number known), or joined (not known, or not numbers)
    chunks = [held[:400], held[400:1000]]
    for size in (1000, None, 999, 2000):
        gathered = ids.Gathered(size)
        for c in chunks:
            gathered.add(c)
        assert ids.id_strings(gathered.ids()) == strings
    gathered = ids.Gathered(1003)
    for c in (held[:500], ids.id_values(other), held[500:]):
        gathered.add(c)
    assert ids.id_strings(gathered.ids()) == strings[:500] + other + strings[500:]
    monkeypatch.setattr(ids, "CHUNK", 64)
    for size in (1000, None):  # an id at a time, converted a chunk (of 64 here) at a time
        gathered = ids.Gathered(size)
        for s in strings:
            gathered.append(s)
        assert ids.id_strings(gathered.ids()) == strings


def test_a_grids_ids_are_searched_in_their_file_and_counted_a_bit_each(tmp_path):
    """grid-ids.npy searched in its file, a block at a time (the same positions as the array; a damaged file
    is none); marks of a bit an id, a repeat marked once; and a complete run's results.parquet holds the grid
    only if each id is there once."""
    from mpcbench.bench import ids, store

    rng = np.random.default_rng(3)
    grid = ids.id_set(rng.integers(0, 2**64, size=3 * ids.CHUNK + 5, dtype=np.uint64))
    store.write_ids(tmp_path / "whole.npy", grid)
    store.write_ids(tmp_path / "pieces.npy", ids.set_pieces(grid), len(grid))
    queries = np.r_[grid[rng.integers(0, len(grid), 5000)], grid[:1], grid[-1:],  # some there, some not
                    rng.integers(0, 2**64, 3000, dtype=np.uint64), np.array([0, 2**64 - 1], dtype=np.uint64)]
    for name in ("whole.npy", "pieces.npy"):
        held = store.file_ids(tmp_path / name)
        assert isinstance(held, store.FileIds) and len(held) == len(grid)
        assert np.array_equal(held.read(), grid) and ids.digest(held.chunks()) == ids.digest(grid)
        assert np.array_equal(held.positions(queries), ids.positions(grid, queries))  # sorted, in groups
        assert np.array_equal(held.positions(queries[:100]), ids.positions(grid, queries[:100]))  # one group
        assert np.array_equal(held.positions(grid[::-1]), np.arange(len(grid))[::-1])  # every block, read in runs
        assert held.positions(queries[:0]).tolist() == []
    few = ids.id_set(grid[:3])
    store.write_ids(tmp_path / "few.npy", few)
    assert store.file_ids(tmp_path / "few.npy").positions(np.r_[grid[:4]]).tolist() == [0, 1, 2, -1]
    whole = (tmp_path / "whole.npy").read_bytes()
    (tmp_path / "short.npy").write_bytes(whole[:-8])  # one id short of what its header says
    (tmp_path / "long.npy").write_bytes(whole + b"\0" * 8)
    np.save(tmp_path / "floats.npy", np.zeros(3))
    np.save(tmp_path / "square.npy", np.zeros((2, 2), dtype=np.uint64))
    (tmp_path / "empty.npy").write_bytes(b"")
    for name in ("short.npy", "long.npy", "floats.npy", "square.npy", "empty.npy", "missing.npy"):
        assert store.file_ids(tmp_path / name) is None, name
    np.save(tmp_path / "none.npy", np.zeros(0, dtype=np.uint64))
    assert len(store.file_ids(tmp_path / "none.npy")) == 0
    assert store.file_ids(tmp_path / "none.npy").positions(grid[:2]).tolist() == [-1, -1]
    np.save(tmp_path / "bytes.npy", ids.id_set(np.array([b"a", b"b"])))
    assert store.file_ids(tmp_path / "bytes.npy").positions(np.array([b"b", b"c"])).tolist() == [1, -1]
    # marks: which positions are new, a repeat counting once, whether all are marked, which are
    marks = ids.Marks(20)
    assert marks.first(np.array([3, 17, 3, 4])).tolist() == [True, True, False, True]
    assert marks.first(np.array([4, 5])).tolist() == [False, True] and marks.count == 4
    assert np.flatnonzero(marks.marked(0, 20)).tolist() == [3, 4, 5, 17]
    assert np.flatnonzero(marks.marked(16, 20)).tolist() == [1]
    assert marks.has(np.array([3, 0, 17, 5, 19])).tolist() == [True, False, True, True, False]
    assert not marks.all() and ids.Marks(0).all()
    marks.first(np.arange(20))
    assert marks.all() and marks.count == 20
    # results.parquet against the grid: exactly its ids, each once
    small = store.HeldIds(grid[:50])
    for held, expect in ((grid[:50][::-1], True), (grid[:49], False), (np.r_[grid[:50], grid[:1]], False),
                         (np.r_[grid[:49], grid[60:61]], False), (np.r_[grid[:49], grid[:1]], False)):
        pd.DataFrame({"episode_id": ids.id_strings(held)}).to_parquet(tmp_path / store.RESULTS, row_group_size=7)
        assert store.holds_exactly(tmp_path, small) is expect
    # a tally counts an id alike in either form it is held in; the order does not count, a repeat does
    first, second = ids.Tally(), ids.Tally()
    first.add(grid[:3])
    first.add(ids.id_values(["not hex"]))
    second.add(np.array([b"not hex", *(s.encode() for s in ids.id_strings(grid[:3][::-1]))]))
    assert first == second and first.count == 4
    second.add(grid[:1])
    assert first != second


def test_an_episode_listed_twice_is_refused_before_anything_is_written(tmp_path):
    """The grid's hash is worked out once, and the walk that works it out finds an episode listed twice."""
    from mpcbench.bench import api, runner
    from mpcbench.bench.jobs import expand

    specs = list(expand(load(_grid(tmp_path, 3, '"null"')).scenarios, ["null"]))
    with pytest.raises(runner.RunFolderError, match="the same episode appears twice"):
        api.execute([*specs, specs[1]], tmp_path / "run", opts=runner.RunOptions(jobs=1), quiet=True)
    assert not (tmp_path / "run").exists()
    assert runner.grid_id(specs) == runner.grid_id(specs[::-1])  # the sorted ids: not their order


@pytest.mark.slow  # a grid large enough to spill its ids: 10 s
def test_a_large_grids_ids_wait_in_an_unnamed_scratch_file_in_its_run_folder(tmp_path, monkeypatch):
    """Past ``spill_at()`` ids, ``expand`` writes them to a file with no name in the run folder: the same
    ids, slices, positions, pieces and digest as held ones; the run leaves nothing of it behind."""
    from mpcbench.bench import api, ids, runner
    from mpcbench.bench.jobs import expand

    monkeypatch.setenv("MPCBENCH_SPILL", "5")
    scenarios = load(_grid(tmp_path, 24, '"null"')).scenarios
    plain = expand(scenarios, ["null"])
    out = tmp_path / "a" / "run"
    specs = expand(scenarios, ["null"], spill=out)
    assert isinstance(specs.ids, ids.Spilled) and isinstance(plain.ids, np.ndarray)
    assert out.is_dir() and not list(out.iterdir())  # made, and nothing in it has a name
    held, spilled = plain.ids, specs.ids
    assert np.array_equal(spilled[0:24], held) and np.array_equal(spilled[7:9], held[7:9])
    assert np.array_equal(spilled[::-3], held[::-3]) and np.array_equal(spilled[2:20:5], held[2:20:5])
    at = np.array([23, 0, 5, 5, 21])
    assert np.array_equal(spilled[at], held[at]) and len(spilled[np.zeros(0, np.int64)]) == 0
    assert np.array_equal(np.concatenate(list(spilled.chunks())), held)
    # its pieces are read from the file, one pass each: more top bits for more ids
    monkeypatch.setattr(ids, "CHUNK", 1)
    monkeypatch.setattr(ids, "PIECE_IDS", 1)
    pieces = list(ids.set_pieces(spilled))
    assert len(pieces) == 32 and np.array_equal(np.concatenate(pieces), np.sort(held))
    monkeypatch.undo()
    assert [ids._top_bits(n) for n in (10, 10**7, 16 << 20, (16 << 20) + 1, 10**8, 10**12)] == [4, 4, 4, 5, 7, 16]
    assert runner.grid_id(specs) == runner.grid_id(plain)
    monkeypatch.setenv("MPCBENCH_SPILL", "5")
    api.execute(specs, out, opts=runner.RunOptions(jobs=1), quiet=True)
    assert sorted(pd.read_parquet(out / "results.parquet").episode_id) == sorted(id_strings(held))
    assert json.loads((out / "grid.json").read_text())["grid"] == runner.grid_id(plain)
    assert not [p for p in out.rglob("*") if "mpcbench-ids" in p.name]
    # ids that are not numbers after the spill are all held, as bytes, in their order
    gathered = ids.Gathered(None, spill=tmp_path / "g")
    gathered.add(np.arange(8, dtype=np.uint64))
    gathered.add(np.array([b"x", b"y"]))
    assert ids.id_strings(gathered.ids()) == [f"{k:016x}" for k in range(8)] + ["x", "y"]
    # nowhere to spill (a file where the folder would be): held
    (tmp_path / "file").write_text("not a folder")
    gathered = ids.Gathered(20, spill=tmp_path / "file")
    gathered.add(np.arange(12, dtype=np.uint64))
    assert isinstance(gathered.ids(), np.ndarray) and gathered.ids().tolist() == list(range(12))


def test_a_refused_run_removes_the_run_folder_its_ids_were_spilled_into(tmp_path, monkeypatch, capsys):
    """The scratch file needs the folder before the run is checked: a refusal removes what was made for it
    (and only that: a folder that was there stays)."""
    monkeypatch.setenv("MPCBENCH_SPILL", "3")
    grid = _grid(tmp_path, 6, '"null"')
    out = tmp_path / "a" / "b" / "run"
    assert main(["run", str(grid), "--out", str(out), "--executor", "dask", "--quiet", "--no-history"]) == 2
    assert "--executor dask needs --scheduler" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    there = tmp_path / "there"
    there.mkdir()
    assert main(["run", str(grid), "--out", str(there), "--executor", "dask", "--quiet", "--no-history"]) == 2
    assert there.is_dir() and not list(there.iterdir())
    # a full disk while the ids are written there: one line naming the folder, and the folder goes
    import errno
    import tempfile

    from mpcbench.bench import ids

    class Full:
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        flush = fileno = write

    real = tempfile.TemporaryFile
    monkeypatch.setattr(ids.tempfile, "TemporaryFile", lambda **kw: Full())
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history"]) == 2
    assert f"out = '{out}': no room for the grid's episode ids there (No space left on device)" in \
        capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    monkeypatch.setattr(ids.tempfile, "TemporaryFile", real)
    assert main(["run", str(grid), "--out", str(out), "--jobs", "1", "--quiet", "--no-history"]) == 0
    assert len(pd.read_parquet(out / "results.parquet")) == 6
    assert main(["run", str(grid), "--out", str(out), "--quiet", "--no-history"]) == 2
    assert "already holds this grid (6 of 6 episodes done)" in capsys.readouterr().err


def test_what_a_resume_has_left_is_a_bit_an_episode_read_like_the_positions_it_stands_for(tmp_path, monkeypatch):
    """``Picked``: marks read by index as the ascending positions they stand for; a whole grid's subset holds
    it as it is, and its spilled ids as a view of the same file."""
    from mpcbench.bench import ids
    from mpcbench.bench.jobs import expand

    monkeypatch.setattr(ids, "PICK_BLOCK", 16)
    rng = np.random.default_rng(3)
    for size, share in ((0, 0.5), (1, 1.0), (300, 0.02), (300, 0.5), (301, 1.0), (1000, 0.0)):
        want = np.flatnonzero(rng.random(size) < share)
        picked = ids.Picked.listing(want, size)
        assert len(picked) == len(want) and np.array_equal(picked[0:len(picked)], want)
        for a, b in ((0, 1), (3, 40), (15, 17), (len(want) - 5, len(want) + 9), (7, 3)):
            assert np.array_equal(picked[a:b], want[a:b]), (size, share, a, b)
        assert np.array_equal(picked[::7], want[::7])
        some = rng.integers(0, max(len(want), 1), size=min(len(want), 50))
        assert np.array_equal(picked[some], want[some])
    with pytest.raises(IndexError):
        ids.Picked.listing(np.array([1, 2]), 5)[np.array([2])]
    monkeypatch.setenv("MPCBENCH_SPILL", "5")
    scenarios = load(_grid(tmp_path, 24, '"null"')).scenarios
    plain, specs = expand(scenarios, ["null"]), expand(scenarios, ["null"], spill=tmp_path / "run")
    keep = np.flatnonzero(rng.random(24) < 0.4)
    for whole in (plain, specs):
        left = whole.at(ids.Picked.listing(keep, 24))
        assert [s.id for s in left] == [s.id for s in plain.at(keep)] == [plain[int(k)].id for k in keep]
        assert [s.id for s in left[2:5]] == [plain[int(k)].id for k in keep[2:5]]
        assert isinstance(left.ids, ids.Spilled) == (whole is specs)
    view = specs.at(ids.Picked.listing(keep, 24)).ids
    inner = ids.Picked.listing(np.array([0, 2, 3]), len(keep))
    assert np.array_equal(view.view(inner)[0:3], plain.ids[keep[[0, 2, 3]]])
