"""The run folder's tables: batches of finished episodes, their consolidation, and readers of every kind."""

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.record import store
from mpcbench.bench.record.ids import id_strings


def _episode(i: int, steps: int) -> tuple[dict, list[dict]]:
    eid = f"{i:016x}"
    row = {"episode_id": eid, "scenario": "s", "variant": f"{i}", "solver": "null", "status": "converged",
           "steps": steps}
    return row, [{"episode_id": eid, "scenario": "s", "variant": f"{i}", "solver": "null", "step": k,
                  "x": float(i + k), "pred_x": [float(k), float(k + 1)]} for k in range(steps)]


@pytest.fixture(params=["one file", "split"])
def split(request, monkeypatch) -> bool:
    """Consolidated steps in one file, or (small row groups, one per file) in several."""
    if request.param == "split":
        monkeypatch.setattr(store, "ROW_GROUP", 4)
        monkeypatch.setattr(store, "STEP_FILE_GROUPS", 1)
    return request.param == "split"


def _steps_files(out: Path, split: bool) -> pd.DataFrame:
    """Every consolidated step, read as any reader reads the folder: nothing left that steps.json does not name."""
    files = store.step_files(out)
    assert (len(files) > 1) == split and all(f.parent == out / "steps.parquet" for f in files)
    assert sorted(f.name for f in files) == sorted(json.loads((out / "parts" / "steps.json").read_text())["files"])
    return store.steps_frame(pd.read_parquet(out / "steps.parquet"))


def test_a_finished_episode_is_written_within_the_batch_time_even_if_no_other_finishes(tmp_path):
    row = {"episode_id": "0" * 16, "scenario": "s", "variant": "", "solver": "null", "status": "converged",
           "steps": 1}
    writer = store.PartWriter(tmp_path, episodes=100, seconds=0.2)
    writer.add(row, [{"episode_id": "0" * 16, "scenario": "s", "variant": "", "solver": "null", "step": 0}])
    writer.tick()
    assert store.batch_names(tmp_path) == []  # not yet due
    time.sleep(0.25)
    writer.tick()  # what the pool calls at least once a second while episodes run
    [name] = store.batch_names(tmp_path)
    whole, broken = store.batches(tmp_path)
    assert broken == [] and id_strings(whole[name].ids) == ["0" * 16] and whole[name].steps == 1


def _read_whole(reader: str, out: Path) -> tuple[int, set[str], float, int]:
    """Steps (rows, episodes, sum of x) and results (rows) as ``reader`` reads the folder, by its paths alone."""
    if reader == "pandas":
        steps, results = pd.read_parquet(out / "steps.parquet"), pd.read_parquet(out / "results.parquet")
        return len(steps), set(steps.episode_id), float(steps.x.sum()), len(results)
    if reader == "pyarrow.dataset":
        import pyarrow.dataset as ds

        steps = ds.dataset(out / "steps.parquet").to_table()
        return (steps.num_rows, set(steps.column("episode_id").to_pylist()),
                float(steps.column("x").to_numpy().sum()), ds.dataset(out / "results.parquet").count_rows())
    if reader == "duckdb":
        import duckdb

        n, ids, x = duckdb.sql(f"SELECT count(*), list(DISTINCT episode_id), sum(x) FROM "
                               f"read_parquet('{out}/steps.parquet/*.parquet')").fetchall()[0]
        return n, set(ids), x, duckdb.sql(f"SELECT count(*) FROM '{out}/results.parquet'").fetchall()[0][0]
    polars = pytest.importorskip("polars")
    steps = polars.read_parquet(out / "steps.parquet")
    return steps.height, set(steps["episode_id"].to_list()), float(steps["x"].sum()), \
        polars.read_parquet(out / "results.parquet").height


@pytest.mark.parametrize("reader", ["pandas", "pyarrow.dataset", "duckdb", "polars"])
def test_a_run_whose_steps_span_several_files_is_read_whole_by_every_reader(tmp_path, monkeypatch, reader):
    """Each reader reads the folder's tables by their paths alone, and mpcbench.load returns the same rows."""
    monkeypatch.setattr(store, "ROW_GROUP", 4)  # small row groups, one a file: the steps in several files
    monkeypatch.setattr(store, "STEP_FILE_GROUPS", 1)
    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=3, seconds=60)
    episodes = [_episode(i, 3 + i % 4) for i in range(9)]
    for row, steps in episodes:
        writer.add(row, steps)
    writer.close()
    run = store.consolidate(out, [row["episode_id"] for row, _ in episodes], {"kind": "run"}, {})
    assert len(store.step_files(out)) > 1
    want = store.steps_frame([s for _, steps in episodes for s in steps])
    rows, ids, x, results = _read_whole(reader, out)
    assert (rows, ids, results) == (len(want), set(want.episode_id), 9) and x == pytest.approx(want.x.sum())
    pd.testing.assert_frame_equal(run.steps[want.columns], want, check_dtype=False)  # mpcbench.load's rows
    pd.testing.assert_frame_equal(store.load_run(out).steps[want.columns], want, check_dtype=False)


def test_consolidated_steps_are_on_disk_once_and_every_round_keeps_every_episode_once(tmp_path, split):
    """Batches -> steps.parquet/, more batches -> steps.parquet/ again; kills that left copies behind."""
    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=2, seconds=60)
    episodes = [_episode(i, 3 + i % 4) for i in range(9)]
    ids = [row["episode_id"] for row, _ in episodes]
    for row, steps in episodes[:4]:
        writer.add(row, steps)
    store.consolidate(out, ids, {}, {})
    assert list((out / "parts").glob("*.steps.parquet")) == []  # steps.parquet/ holds them now
    assert set(store.steps_held(out)[1]) == set(store.batch_names(out))
    before = store.step_files(out)
    for row, steps in episodes[4:6]:
        writer.add(row, steps)
    last = store.batch_names(out)[-1]
    kept = tmp_path / "copy"
    shutil.copy(out / "parts" / f"{last}.steps.parquet", kept)
    store.consolidate(out, ids, {}, {})
    assert not any(f.exists() for f in before)  # the first round's files are replaced
    shutil.copy(kept, out / "parts" / f"{last}.steps.parquet")  # as if killed before the removal
    # as if a kill cut a consolidation short after it moved a file into place, before steps.json named it
    shutil.copy(store.step_files(out)[0], out / "steps.parquet" / "part-0123abcd-0.parquet")
    (out / ".steps-0123abcd.tmp").mkdir()  # ... or while DuckDB wrote its staging folder
    for row, steps in episodes[6:]:
        writer.add(row, steps)
    writer.close()
    run = store.consolidate(out, ids, {}, {})
    want = store.steps_frame([s for _, steps in episodes for s in steps])
    got = _steps_files(out, split)
    pd.testing.assert_frame_equal(got[want.columns], want, check_dtype=False)
    pd.testing.assert_frame_equal(store.load_run(out).steps[want.columns], want, check_dtype=False)
    assert len(run.results) == 9 and run.results.episode_id.is_unique
    assert list((out / "parts").glob("*.steps.parquet")) == [] and not list(out.glob(".*.tmp"))
    whole, broken = store.batches(out)  # every batch is whole, its steps counted in steps.json
    assert broken == [] and len(store.done_ids(whole)) == 9


def test_an_episode_stored_twice_counts_once_from_its_first_batch(tmp_path):
    """A Dask task run again after its worker was lost may store an episode a second time."""
    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=2, seconds=60)
    episodes = [_episode(i, 3) for i in range(4)]
    for row, steps in [*episodes, episodes[1], episodes[2]]:
        writer.add(row, steps)
    second = _episode(3, 5)
    second[0]["status"] = "collision"
    writer.add(*second)
    writer.close()
    assert len(store.batch_names(out)) == 4
    run = store.consolidate(out, [row["episode_id"] for row, _ in episodes], {}, {})
    results = pd.read_parquet(out / "results.parquet")
    assert len(results) == 4 and results.episode_id.is_unique and set(results.status) == {"converged"}
    steps = pd.read_parquet(out / "steps.parquet")
    assert len(steps) == 12 and not steps[["episode_id", "step"]].duplicated().any()
    assert len(run.steps) == 12


def test_a_consolidated_batch_dropped_and_run_again_keeps_its_steps_once(tmp_path, split):
    """steps.parquet/ holds a batch whose summaries were then lost: its episodes ran again in a new
    batch, and the old copy of their steps does not count (it was kept beside the new one)."""
    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=3, seconds=60)
    episodes = [_episode(i, 2 + i % 3) for i in range(6)]
    ids = [row["episode_id"] for row, _ in episodes]
    for row, steps in episodes:
        writer.add(row, steps)
    store.consolidate(out, ids, {}, {})
    first = store.batch_names(out)[0]
    (out / "parts" / f"{first}.results.parquet").write_bytes(b"garbage")  # lost: its 3 episodes run again
    _, broken = store.batches(out, drop=True)
    assert len(broken) == 1 and len(store.done_ids(store.batches(out)[0])) == 3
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


def test_a_sample_of_a_large_grid_is_its_smallest_ids_and_their_every_step(tmp_path):
    out = tmp_path / "run"
    writer = store.PartWriter(out, episodes=4, seconds=60)
    episodes = [_episode(int(i), 3) for i in np.random.default_rng(1).permutation(40)]
    for row, steps in episodes:
        writer.add(row, steps)
    writer.close()
    run = store.consolidate(out, [row["episode_id"] for row, _ in episodes], {}, {}, sample=3, rows=10)
    smallest = sorted(row["episode_id"] for row, _ in episodes)
    assert list(run.results.episode_id) == smallest[:10] and run.episodes == 40 and run.sampled
    assert sorted(set(run.steps.episode_id)) == smallest[:3] and len(run.steps) == 9
    assert run.meta["results_sample"] == {"episodes": 10, "of": 40}
    assert len(pd.read_parquet(out / "results.parquet")) == 40  # the table keeps every episode


def test_an_older_run_with_steps_in_one_file_is_read_as_it_is(tmp_path):
    """steps.parquet as one file (and further files its footer named), as older runs wrote it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [s for i in range(4) for s in _episode(i, 3)[1]]
    store.write_table(tmp_path / "results.parquet", store.results_frame([_episode(i, 3)[0] for i in range(4)]))
    store.write_json(tmp_path / "run.json", {"kind": "run"})
    table = pa.Table.from_pandas(store.steps_frame(rows), preserve_index=False)
    pq.write_table(table.slice(0, 6), tmp_path / "steps-0123abcd-0000.parquet")
    more = {b"mpcbench.more_steps": json.dumps(["steps-0123abcd-0000.parquet"]).encode()}
    pq.write_table(table.slice(6).replace_schema_metadata(more), tmp_path / "steps.parquet")
    run = store.load_run(tmp_path)
    assert len(run.steps) == 12 and len(run.results) == 4
