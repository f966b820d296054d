"""Running episodes isolated: the local pool's children, timeouts and crashes, Dask."""

import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.define.grid import load
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.record import schema
from mpcbench.bench.record.ids import id_strings
from mpcbench.solvers import registry
from mpcbench.solvers.registry import BackendSpec
from tests.helpers import poses_grid as _grid

# what differs between two runs of the same episodes: every measured time (the schema's columns in
# seconds, but the step length dt), the deadline misses they make, and the ids (the run's version)
TIMING = {c.name for c in schema.columns("episode") if c.unit == "s" and c.name != "dt"} | {
    "deadline_misses", "episode_id"}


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


def test_a_worker_lost_gives_back_the_episode_handed_to_it_ahead():
    """A worker holds the next episode before its own ends: one that dies gives it back, and it runs."""
    from mpcbench.bench.execute.jobs import expand
    from mpcbench.bench.execute.pool import LocalPool

    registry.register("test-segv", BackendSpec("tests.helpers:SegfaultBackend"))
    try:
        specs = expand([*builtin("fig7"), *builtin("fig6")], ["test-segv", "rti-osqp"], "off")
        got: list[Any] = []
        LocalPool(1, 120).run(specs, got.append)  # one worker: each rti-osqp episode is handed to a dying one
    finally:
        registry.unregister("test-segv")
    rows = {(r["scenario"], r["solver"]): r for r, _ in got}
    assert len(got) == 4 and set(rows) == {(sc, s) for sc in ("fig6", "fig7") for s in ("test-segv", "rti-osqp")}
    assert {rows[sc, "test-segv"]["status"] for sc in ("fig6", "fig7")} == {"crashed"}
    assert {rows[sc, "rti-osqp"]["status"] for sc in ("fig6", "fig7")} == {"converged"}
    assert all(len(steps) == r["steps"] > 0 for r, steps in got if r["solver"] == "rti-osqp")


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
    from mpcbench.bench.execute.pool import ChildFailed, _children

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
    from mpcbench.bench.execute import jobs
    from mpcbench.bench.execute.pool import LocalPool, forked_results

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
    from mpcbench.bench.record import store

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
    from mpcbench.bench.execute import pool
    from mpcbench.bench.execute.jobs import expand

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
    from mpcbench.bench.execute.jobs import expand
    from mpcbench.bench.execute.pool import run_dask, task_tag
    from mpcbench.bench.record import store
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
    batches, broken = store.batches(out)
    ids = [e for b in batches.values() for e in id_strings(b.ids)]
    assert broken == [] and sorted(ids) == sorted(s.id for s in specs)  # each stored once: none ran twice
    tag = task_tag(specs[:5])  # the task that lost its worker
    order = [id_strings(b.ids)[0] for name, b in sorted(batches.items()) if name.endswith(tag)]
    assert order[:2] == [specs[0].id, specs[1].id]  # stored before the loss, and not run again after it
