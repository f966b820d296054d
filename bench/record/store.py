"""Results on disk: results.parquet (one row per episode), steps.parquet/ (one row per step), run.json.

Any Parquet reader reads a run whole by its path: results.parquet is one file, steps.parquet a
folder of files of bounded size. While a grid runs, finished episodes go to ``parts/`` in
batches (``PartWriter``), each an atomic pair of files. Consolidation (DuckDB) makes the tables
of the batches: schemas matched by name, an episode stored twice counted once, its steps with
it. ``parts/steps.json`` names the files of steps.parquet/ and the batches they hold, written
once they are in place: a kill leaves the previous steps or the new ones, never a mix. Older
runs' single steps.parquet (and the files its footer named) are read as they are.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.record import schema
from mpcbench.bench.record.ids import Ids, as_bytes, column_ids, id_set, id_values
from mpcbench.bench.record.meta import RunError, read_run_meta

_UMASK = os.umask(0)
os.umask(_UMASK)

RESULTS = "results.parquet"
STEPS = "steps.parquet"
META = "run.json"
PARTS = "parts"
GRID = "grid.json"
GRID_IDS = "grid-ids.npy"  # the grid's sorted episode ids (an ``id_set``), in numpy's format
MERGED = "steps.json"  # in parts/: the files of steps.parquet/ and the batches they hold
STEP_PART = re.compile(r"part-[0-9a-f]{8}-[0-9]+\.parquet")
LEGACY_MORE = re.compile(r"steps-[0-9a-f]{8}-[0-9]{4}\.parquet")  # older runs' further steps files
RESULTS_SUFFIX, STEPS_SUFFIX = ".results.parquet", ".steps.parquet"
# Steps per row group of steps.parquet/: a row group is what the writer holds (with a predicted
# horizon of 30, 8,192 steps are some 10 MB decoded; 65,536 took the end phase of 10,000 null
# episodes from 280 to 800 MB)
ROW_GROUP = 8_192
STEP_FILE_GROUPS = 256  # row groups per file of steps.parquet/ (about two million steps)
RESULT_ROWS = 16_384  # episodes per row group of results.parquet
DUCK_MEMORY = "256MB"  # DuckDB's memory limit while it consolidates; past it, it spills into the run folder
BATCH_EPISODES = 256  # a batch is written once it holds this many episodes ...
BATCH_SECONDS = 2.0  # ... or this long after the previous write, whichever comes first
RESULT_READ = 4_096  # summaries read at a time (``iter_results``: totals and the history)

RESULT_KEY, STEP_KEY = schema.RESULT_KEY, schema.STEP_KEY


@dataclass
class Run:
    """A stored run: its tables and metadata."""

    results: pd.DataFrame
    steps: pd.DataFrame
    meta: dict[str, Any]
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)

    @property
    def episodes(self) -> int:
        """The episodes the run holds, also when ``results`` holds only a sample of them (``results_sample``)."""
        sample = self.meta.get("results_sample")
        return int(sample["of"]) if isinstance(sample, dict) and "of" in sample else len(self.results)

    @property
    def sampled(self) -> bool:
        """Whether ``results`` holds only a sample of the run's episodes (a grid too large to hold)."""
        return self.episodes > len(self.results)


def results_frame(rows: list[dict[str, Any]] | pd.DataFrame) -> pd.DataFrame:
    """Rows -> results table with the schema's columns and dtypes, missing fields filled, sorted."""
    df = schema.conform(pd.DataFrame(rows), schema.EPISODE)
    return df.sort_values(RESULT_KEY, kind="stable").reset_index(drop=True)


def steps_frame(rows: list[dict[str, Any]] | pd.DataFrame, sort: bool = True) -> pd.DataFrame:
    """Rows -> steps table with the schema's dtypes, sorted by episode and step (``sort``)."""
    df = pd.DataFrame(rows)
    if df.empty:
        return pd.DataFrame({c: pd.Series(dtype=schema.dtypes(schema.STEP)[c]) for c in STEP_KEY})
    df = schema.conform(df, schema.STEP)
    return df.sort_values(STEP_KEY, kind="stable").reset_index(drop=True) if sort else df.reset_index(drop=True)


def _atomic(path: Path, write: Callable[[Path], object]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file ordinary permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(value: Any) -> Any:
    """JSON has no infinity: write +-inf as strings."""
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically."""
    text = json.dumps(_jsonable(data), indent=2, sort_keys=True, default=str) + "\n"
    _atomic(path, lambda p: p.write_text(text))


def write_ids(path: Path, values: Ids) -> None:
    """Write an array of ids in numpy's format (no pickle), atomically."""
    def save(p: Path) -> None:
        with p.open("wb") as f:  # a file, not a name: ``np.save`` would add ".npy" to the temporary's
            np.save(f, values, allow_pickle=False)

    _atomic(path, save)


def read_ids(path: Path) -> Ids | None:
    """What ``write_ids`` wrote, or ``None`` unless it is a whole one-dimensional array of ids."""
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        return None
    if values.ndim != 1 or values.dtype != np.uint64:
        return None
    return values


def write_table(path: Path, df: pd.DataFrame) -> None:
    """Write a DataFrame as parquet, atomically."""
    _atomic(path, lambda p: df.to_parquet(p, index=False))


@contextmanager
def duck(out: Path) -> Iterator[Any]:
    """A DuckDB connection for storage work in ``out``: bounded memory, spilling into ``out`` only."""
    import duckdb

    scratch = out / f".duckdb-{secrets.token_hex(4)}.tmp"
    con = duckdb.connect(config={"memory_limit": DUCK_MEMORY, "temp_directory": str(scratch),
                                 "threads": max(1, min(4, os.cpu_count() or 1)),
                                 "preserve_insertion_order": True})
    try:
        yield con
    finally:
        con.close()
        shutil.rmtree(scratch, ignore_errors=True)


def _literal(path: Path) -> str:
    """``path`` as an SQL string literal (DuckDB's ``COPY ... TO`` takes no parameter)."""
    return "'" + str(path).replace("'", "''") + "'"


def _id_table(values: Ids, **columns: Any) -> Any:
    """An arrow table of ids (as the strings the tables hold) and ``columns``, for DuckDB to join with."""
    import pyarrow as pa

    ids = pa.array(as_bytes(values)).cast(pa.string())
    return pa.table({"episode_id": ids, **columns})


def load_run(path: Path, step_columns: list[str] | None = None, step_episodes: int | None = None,
             result_episodes: int | None = None) -> Run:
    """Read a run folder (``step_columns``: read only those); older runs are read in today's schema.

    ``result_episodes``: read the summaries of at most that many episodes (the smallest ids,
    ``meta["results_sample"]`` says so); ``step_episodes``: the steps of at most that many of them.
    """
    meta = read_run_meta(path)
    # pyarrow, DuckDB and pandas raise many types for a garbage or wrong-shaped file: each is one line here
    try:
        raw, total = _read_results(path, result_episodes)
    except Exception as exc:
        raise RunError(f"run = '{path}': {RESULTS} unreadable ({type(exc).__name__})") from None
    missing = [c for c in ("episode_id", "scenario", "solver", "status") if c not in raw]
    if missing:
        raise RunError(f"run = '{path}': {RESULTS} has no column {missing[0]!r}")
    try:
        results = results_frame(raw)
        if total > len(results):
            meta = meta | {"results_sample": {"episodes": len(results), "of": total}}
        chosen = results.episode_id.sort_values().iloc[:step_episodes] if step_episodes is not None else None
        if chosen is not None and len(chosen) >= total:
            chosen = None
        if chosen is None and total > len(results):  # every step of the episodes sampled, and only theirs
            chosen = results.episode_id
        files = step_files(path)
        steps = steps_frame(_read_steps(path, files, step_columns, chosen)) if files else steps_frame([])
        if chosen is not None:
            meta = meta | {"steps_sample": {"episodes": len(chosen), "of": total}}
        tables = {str(n): pd.read_parquet(path / f"{n}.parquet") for n in meta.get("tables", [])}
    except Exception as exc:
        raise RunError(f"run = '{path}': unreadable ({type(exc).__name__}: {str(exc)[:100]})") from None
    return Run(results=results, steps=steps, meta=meta, tables=tables)


def _read_results(path: Path, size: int | None) -> tuple[pd.DataFrame, int]:
    """results.parquet, or the rows of its ``size`` smallest episode ids; and how many rows it holds."""
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path / RESULTS)
    total = f.metadata.num_rows
    if size is None or total <= size or "episode_id" not in f.schema_arrow.names:
        return f.read().to_pandas(), total
    with duck(path) as con:
        table = con.sql("SELECT * FROM read_parquet($f) ORDER BY episode_id LIMIT $n",
                        params={"f": str(path / RESULTS), "n": size}).to_arrow_table()
    return table.to_pandas(), total


def _read_steps(path: Path, files: list[Path], columns: list[str] | None,
                chosen: pd.Series | None) -> pd.DataFrame:
    """The steps ``files`` hold (``columns`` of them), or those of the episodes ``chosen``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if columns is not None:
        names = set(step_names(path))
        columns = [c for c in columns if c in names]
    if chosen is None:
        return pa.concat_tables([pq.read_table(f, columns=columns) for f in files],
                                promote_options="permissive").to_pandas()
    picked = ", ".join(f'"{c}"' for c in columns) if columns is not None else "*"
    with duck(path) as con:
        con.register("chosen", _id_table(id_values(list(chosen))))
        table = con.sql(f"SELECT {picked} FROM read_parquet($f, union_by_name = true) "
                        "WHERE episode_id IN (SELECT episode_id FROM chosen)",
                        params={"f": [str(f) for f in files]}).to_arrow_table()
    return table.to_pandas()


def step_names(path: Path) -> list[str]:
    """The columns of a run's steps, read from a footer."""
    import pyarrow.parquet as pq

    files = step_files(path)
    return list(pq.read_schema(files[-1]).names) if files else []


def step_files(out: Path) -> list[Path]:
    """The files of a run's steps: those of steps.parquet/ (an older run's file and the further ones it names)."""
    import pyarrow.parquet as pq

    head = out / STEPS
    if head.is_dir():
        return sorted(p for p in head.iterdir() if p.suffix == ".parquet" and not p.name.startswith((".", "_")))
    if not head.is_file():
        return []
    try:  # an older run: steps.parquet, and the files its footer names
        names = json.loads((pq.read_metadata(head).metadata or {}).get(b"mpcbench.more_steps", b"[]"))
    except Exception:  # garbage: the reader of steps.parquet says what is wrong with it
        return [head]
    return [*(out / str(n) for n in names if LEGACY_MORE.fullmatch(str(n))), head]


# -- incremental results: batches of finished episodes -----------------------------------------
def batch_policy() -> tuple[int, float]:
    """Episodes and seconds per batch: ``$MPCBENCH_BATCH`` ("K" or "K,T"); the defaults where it does not parse."""
    k, _, t = os.environ.get("MPCBENCH_BATCH", "").partition(",")
    try:
        episodes = max(1, int(k)) if k.strip() else BATCH_EPISODES
        return episodes, max(0.0, float(t)) if t.strip() else BATCH_SECONDS
    except ValueError:  # a tuning knob, not input
        return BATCH_EPISODES, BATCH_SECONDS


class PartWriter:
    """Finished episodes into ``parts/`` in batches: two files per batch, not two per episode.

    A batch is ``<name>.steps.parquet`` (each episode's steps together, in the order the
    episodes finished) written first, then ``<name>.results.parquet`` (one row per episode),
    each atomically: the results file marks the batch done, and it is the manifest of the
    episode ids the batch holds. A batch is written when it holds ``episodes`` episodes or
    ``seconds`` after the last write (``tick`` checks that while no episode finishes), and at
    ``close`` (also on Ctrl-C). A kill -9 loses at most the episodes not yet written, which
    ``--resume`` runs again; a batch cut short is never taken for a result (``batches``
    checks it whole).
    """

    def __init__(self, out: Path, episodes: int | None = None, seconds: float | None = None,
                 tag: str = "") -> None:
        env_episodes, env_seconds = batch_policy()
        self.out = out / PARTS
        self.episodes = episodes if episodes is not None else env_episodes
        self.seconds = seconds if seconds is not None else env_seconds
        self._rows: list[dict[str, Any]] = []
        self._steps: list[dict[str, Any]] = []  # each episode's together, in the order they finished
        self._last = time.monotonic()
        self._name = 0
        self._tag = f"-{tag}" if tag else ""  # a Dask task's: its batches, among every writer's

    def add(self, row: dict[str, Any], steps: list[dict[str, Any]]) -> None:
        """Buffer one finished episode; write the batch when it is due."""
        self._rows.append(row)
        self._steps.extend(steps)
        if len(self._rows) >= self.episodes or time.monotonic() - self._last >= self.seconds:
            self.flush()

    def flush(self) -> None:
        """Write the buffered episodes as one batch (nothing when there are none)."""
        self._last = time.monotonic()
        if not self._rows:
            return
        # named by the clock: name order is write order, so the first copy of an episode is the first stored
        self._name = max(time.time_ns(), self._name + 1)
        name = f"b-{self._name:016x}{self._tag}"
        self.out.mkdir(parents=True, exist_ok=True)
        if self._steps:
            write_table(self.out / f"{name}{STEPS_SUFFIX}", steps_frame(self._steps, sort=False))
        write_table(self.out / f"{name}{RESULTS_SUFFIX}", results_frame(self._rows))
        self._rows, self._steps = [], []

    def tick(self) -> None:
        """Write what is buffered once it is due (called while no episode finishes)."""
        if self._rows and time.monotonic() - self._last >= self.seconds:
            self.flush()

    def close(self) -> None:
        """Write what is buffered."""
        self.flush()


@dataclass(frozen=True, slots=True, eq=False)
class Batch:
    """One whole batch on disk: its episodes' ids (in row order) and the steps their summaries announce."""

    name: str
    ids: Ids
    steps: int
    forms: tuple[int, int] = (0, -1)  # its results' and its own steps file's schema (``_form``)


def batch_names(out: Path) -> list[str]:
    """Names of the batches whose results file is in place (whole or not), in name order."""
    parts = out / PARTS
    if not parts.is_dir():
        return []
    return sorted(p.name[: -len(RESULTS_SUFFIX)] for p in parts.glob(f"*{RESULTS_SUFFIX}")
                  if not p.name.startswith("."))


def steps_held(out: Path) -> tuple[list[str], dict[str, int]]:
    """The files of steps.parquet/ and, by batch name, the steps they hold (``parts/steps.json``).

    Nothing when steps.json is absent or unreadable, or a file it names is missing, unreadable or
    the files hold another number of steps than it says: those batches' episodes then run again.
    """
    import pyarrow.parquet as pq

    try:
        data = json.loads((out / PARTS / MERGED).read_text())
        files, batches = list(data["files"]), {str(k): int(v) for k, v in data["batches"].items()}
        if all(isinstance(f, str) and STEP_PART.fullmatch(f) for f in files) and \
                sum(pq.read_metadata(out / STEPS / f).num_rows for f in files) == sum(batches.values()):
            return files, batches
    except Exception:  # garbage of any kind (json, pyarrow and int raise several types): holds no batch
        pass
    return [], {}


def _form(schema: Any) -> int:
    """A schema's fingerprint, its metadata aside: files alike in columns and types have equal ones."""
    return hash(schema.remove_metadata().to_string())


def _summaries(out: Path, names: list[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """Per batch its ids and the steps its rows announce, read together; and why each unreadable one is not."""
    import pyarrow.parquet as pq

    found: dict[str, Any] = {}
    broken: dict[str, str] = {}
    for name in names:
        path = out / PARTS / f"{name}{RESULTS_SUFFIX}"
        try:  # only what says the batch is whole: the rows themselves are read where they are used
            f = pq.ParquetFile(path)
            have = f.schema_arrow.names
            table = f.read(columns=[c for c in ("episode_id", "steps") if c in have])
        except Exception as exc:  # pyarrow raises several types for a garbage file
            broken[name] = f"{PARTS}/{path.name}: unreadable ({type(exc).__name__})"
            continue
        try:  # each an id mpcbench wrote, and once
            ids = column_ids(table) if "status" in have else None
        except (KeyError, ValueError):
            ids = None
        if ids is None or len(np.unique(ids)) != len(ids):
            broken[name] = f"{PARTS}/{path.name}: not a batch of episode summaries"
        else:
            found[name] = (ids, _step_count(table), _form(f.schema_arrow))
    return found, broken


def _step_count(table: Any) -> int:
    """Steps the summaries announce (an episode that produced none, e.g. crashed, counts -1 or NaN: none)."""
    if "steps" not in table.column_names:
        return 0
    steps = pd.to_numeric(pd.Series(table.column("steps").to_numpy(zero_copy_only=False)), errors="coerce")
    return int(steps.fillna(0).clip(lower=0).sum())


def _step_rows(out: Path, names: Iterable[str]) -> dict[str, tuple[int, int]]:
    """Rows (-1 where the file is missing, -2 unreadable) and schema of each batch's steps file, from footers."""
    import pyarrow.parquet as pq

    rows = {}
    for name in names:
        path = out / PARTS / f"{name}{STEPS_SUFFIX}"
        try:
            md = pq.read_metadata(path) if path.is_file() else None
            rows[name] = (md.num_rows, _form(md.schema.to_arrow_schema())) if md is not None else (-1, -1)
        except Exception:
            rows[name] = (-2, -1)
    return rows


def batches(out: Path, drop: bool = False) -> tuple[dict[str, Batch], list[str]]:
    """The whole batches (name -> batch, in name order) and why each broken one is not (``drop``: removed).

    Whole: its results file reads, names each episode once, and its steps are where they
    should be (its own steps file, or steps.parquet/), as many as its rows announce.
    """
    names = batch_names(out)
    found, broken = _summaries(out, names)
    merged = steps_held(out)[1]
    rows = _step_rows(out, [n for n in found if n not in merged])
    whole: dict[str, Batch] = {}
    for name, (ids, want, form) in found.items():
        got, steps_form = (merged[name], -1) if name in merged else rows.get(name, (-1, -1))
        got = got if want else 0
        if got == -1:
            broken[name] = f"{PARTS}/{name}{STEPS_SUFFIX}: missing, and {STEPS} does not hold its steps"
        elif got == -2:
            broken[name] = f"{PARTS}/{name}{STEPS_SUFFIX}: unreadable"
        elif got != want:
            broken[name] = f"{PARTS}/{name}{STEPS_SUFFIX}: {got} steps where the summaries say {want}"
        else:
            whole[name] = Batch(name, ids, want, (form, steps_form))
    if drop:
        for name in broken:
            drop_batch(out, name)
    return whole, [broken[n] for n in names if n in broken]


def drop_batch(out: Path, name: str) -> None:
    """Remove batch ``name``'s files (a broken one: its episodes run again)."""
    for suffix in (RESULTS_SUFFIX, STEPS_SUFFIX):
        (out / PARTS / f"{name}{suffix}").unlink(missing_ok=True)


def tidy(out: Path) -> list[str]:
    """Remove what a kill left, and the broken batches (their episodes run again); say why each of those is.

    What a kill leaves: a write's temporary, a batch cut between its two files (its steps file
    alone), a consolidation cut short (``clean_steps``).
    """
    parts = out / PARTS
    done = set(batch_names(out))
    for p in parts.iterdir() if parts.is_dir() else []:
        hidden, name = p.name.startswith("."), p.name.removesuffix(STEPS_SUFFIX)
        if (hidden and p.name.endswith(".tmp")) or (not hidden and name != p.name and name not in done):
            p.unlink(missing_ok=True)
    clean_steps(out)
    return batches(out, drop=True)[1]


def stored(out: Path, grid: Ids) -> np.ndarray:
    """Which of ``grid``'s ids whole batches hold: a boolean mask over them."""
    return np.isin(grid, done_ids(batches(out)[0]))


def done_ids(whole: dict[str, Batch]) -> Ids:
    """The ids the batches hold (an ``id_set``)."""
    return id_set(np.concatenate([b.ids for b in whole.values()])) if whole else id_values([])


def tagged_rows(out: Path, tag: str) -> dict[str, dict[str, Any]]:
    """Episode id -> summary row, of the whole batches a writer with ``tag`` stored in ``out``.

    A Dask task run again after its worker was lost asks this to skip what its first run
    stored; a broken batch of the tag's is removed (its episodes run again).
    """
    whole, _ = batches(out)
    rows: dict[str, dict[str, Any]] = {}
    for name in batch_names(out):
        if not name.endswith(f"-{tag}"):
            continue
        if name not in whole:
            drop_batch(out, name)
            continue
        for row in pd.read_parquet(out / PARTS / f"{name}{RESULTS_SUFFIX}").to_dict("records"):
            rows.setdefault(str(row["episode_id"]), row)
    return rows


# -- consolidation: the batches into the tables ---------------------------------------------
def _counted(whole: dict[str, Batch], wanted: Ids, merged: dict[str, int]) -> Any:
    """Each wanted episode's first batch by name: an arrow table (episode_id, batch, merged)."""
    import pyarrow as pa

    names = list(whole)
    if not names:
        return _id_table(id_values([]), batch=pa.array([], pa.string()), merged=pa.array([], pa.bool_()))
    ids = np.concatenate([whole[n].ids for n in names])
    where = np.repeat(np.arange(len(names)), [len(whole[n].ids) for n in names])
    keep = np.isin(ids, wanted)
    ids, where = ids[keep], where[keep]
    _, first = np.unique(ids, return_index=True)  # batches are in name order: the first copy counts
    batch = np.array(names, dtype=object)[where[first]]
    return _id_table(ids[first], batch=pa.array(batch, pa.string()),
                     merged=pa.array([b in merged for b in batch], pa.bool_()))


def _write_results(con: Any, out: Path, files: list[str], union: bool) -> None:
    """results.parquet: the rows that count, in the order their batches were written (each batch sorted).

    ``union``: the batches' schemas differ (a plugin's column in some), so DuckDB matches their
    columns by name; it then holds every file's schema at once (700 MB over 3,906 files), so
    only then.
    """
    def write(p: Path) -> None:
        if not files:
            results_frame([]).to_parquet(p, index=False)
            return
        con.execute(
            f"COPY (SELECT * EXCLUDE (filename) FROM read_parquet($f, union_by_name = {union}, filename = true) r "
            "SEMI JOIN counted c ON c.episode_id = r.episode_id "
            "AND c.batch = regexp_extract(r.filename, '([^/]+)\\.results\\.parquet$', 1)) "
            f"TO {_literal(p)} (FORMAT parquet, ROW_GROUP_SIZE {RESULT_ROWS})", {"f": files})

    _atomic(out / RESULTS, write)


def _write_steps(con: Any, out: Path, old: list[Path], fresh: list[Path], union: bool) -> list[str]:
    """The steps that count into new files of steps.parquet/; their names (not yet committed).

    DuckDB reads the sources and keeps the rows that count, streamed a row group at a time
    into files of ``STEP_FILE_GROUPS`` row groups (pyarrow's writer): memory holds a row group,
    not the steps. (``pyarrow.dataset.write_dataset`` queues rows ahead of its writes, with no bound
    to set: on 20,000 null episodes it took the run's peak RSS from 389 to 759 MB.)
    """
    import pyarrow.parquet as pq

    token = secrets.token_hex(4)
    staging = out / f".steps-{token}.tmp"
    staging.mkdir()
    made: list[str] = []
    writer, rows = None, 0
    if old or fresh:  # rows of steps.parquet/ count when their episode counts from a batch it holds
        query = con.sql(
            f"SELECT s.* EXCLUDE (filename) FROM read_parquet($f, union_by_name = {union}, filename = true) s "
            "SEMI JOIN counted c ON c.episode_id = s.episode_id AND (c.batch = regexp_extract("
            "s.filename, '([^/]+)\\.steps\\.parquet$', 1) "
            "OR (c.merged AND s.filename NOT LIKE '%.steps.parquet'))",
            params={"f": [str(p) for p in [*old, *fresh]]})
        for batch in query.to_arrow_reader(ROW_GROUP):
            if writer is None or rows >= ROW_GROUP * STEP_FILE_GROUPS:
                if writer is not None:
                    writer.close()
                made.append(f"part-{token}-{len(made)}.parquet")
                writer, rows = pq.ParquetWriter(staging / made[-1], batch.schema), 0
            writer.write_batch(batch)
            rows += batch.num_rows
    if writer is not None:
        writer.close()
    if not made:  # no step counts: an empty table, so that readers still find the columns
        made = [f"part-{token}-0.parquet"]
        steps_frame([]).to_parquet(staging / made[0], index=False)
    target = out / STEPS
    if target.is_file():  # an older run's single file: its rows are in the new files
        target.unlink()
    target.mkdir(exist_ok=True)
    for name in made:
        os.chmod(staging / name, 0o666 & ~_UMASK)
        os.replace(staging / name, target / name)
    staging.rmdir()
    return made


def stray_steps(out: Path) -> list[Path]:
    """Steps files no steps.json names: written by a consolidation a kill cut short, or replaced."""
    named = set(steps_held(out)[0])
    found = [p for p in (out / STEPS).iterdir() if STEP_PART.fullmatch(p.name) and p.name not in named] \
        if (out / STEPS).is_dir() else []
    return found + [p for p in out.glob("steps-*.parquet") if LEGACY_MORE.fullmatch(p.name)
                    and (out / STEPS).is_dir()]


def clean_steps(out: Path) -> None:
    """Remove what a consolidation a kill cut short left: staging folders, files steps.json does not name."""
    for stale in out.glob(".steps-*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    for stale in out.glob(".duckdb-*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    for p in stray_steps(out):
        p.unlink(missing_ok=True)


def _mixed(old: list[Path], fresh: list[Path], forms: list[int]) -> bool:
    """Whether the steps' sources differ in schema: the fresh batches' among them, or against steps.parquet/'s."""
    import pyarrow.parquet as pq

    heads = {_form(pq.read_schema(p)) for p in [*old, *fresh[:1]]}  # steps.parquet/ has a few files
    return len(set(forms) | heads) > 1


def _write_tables(out: Path, wanted: Ids) -> None:
    """results.parquet and steps.parquet/ from the whole batches, the batches' steps files then removed."""
    clean_steps(out)
    whole, _ = batches(out)
    files, merged = steps_held(out)
    counted = _counted(whole, wanted, merged)
    used = set(counted.column("batch").to_pylist())
    results = [str(out / PARTS / f"{n}{RESULTS_SUFFIX}") for n in whole if n in used]
    with_steps = {n: whole[n].steps for n in whole if whole[n].steps and n in used}
    fresh = [out / PARTS / f"{n}{STEPS_SUFFIX}" for n in with_steps if n not in merged]
    old = [out / STEPS / f for f in files] if merged else []
    with duck(out) as con:
        con.register("counted", counted)
        _write_results(con, out, results, len({whole[n].forms[0] for n in whole if n in used}) > 1)
        if fresh or set(merged) != set(with_steps) or not (out / STEPS).is_dir():
            mixed = _mixed(old, fresh, [whole[n].forms[1] for n in with_steps if n not in merged])
            made = _write_steps(con, out, old, fresh, mixed)
            (out / PARTS).mkdir(exist_ok=True)
            write_json(out / PARTS / MERGED, {"files": made, "batches": with_steps})
            clean_steps(out)  # the previous files
    for name in with_steps:  # steps.parquet/ holds them now
        (out / PARTS / f"{name}{STEPS_SUFFIX}").unlink(missing_ok=True)


def consolidate(out: Path, ids: Ids | Callable[[], Ids], meta: dict[str, Any], tables: dict[str, pd.DataFrame],
                keep: Callable[[str], bool] | None = None, sample: int | None = None,
                rows: int | None = None) -> Run:
    """results.parquet, steps.parquet/ and run.json from the whole batches holding ``ids``.

    An episode stored twice counts once, from the first batch by name. The steps of the
    batches steps.parquet/ already holds are carried over (those that still count), the rest
    come from the batches' own files, which are removed once ``parts/steps.json`` names the
    new files. The returned run holds the summaries of at most ``rows`` episodes and the steps
    (the columns ``keep`` accepts) of at most ``sample`` of them: the smallest ids.
    """
    import pyarrow as pa

    _write_tables(out, id_set(ids() if callable(ids) else ids))
    pa.default_memory_pool().release_unused()  # what the streamed tables freed, before the sample is read
    for name, table in tables.items():
        write_table(out / f"{name}.parquet", table)
    meta = meta | {"tables": sorted(tables)}
    write_json(out / META, meta)
    names = step_names(out)
    stored = load_run(out, [n for n in names if keep is None or keep(n)], sample, rows)
    return Run(stored.results, stored.steps, meta | {k: stored.meta[k] for k in ("results_sample", "steps_sample")
                                                      if k in stored.meta}, tables)


def holds_exactly(out: Path, grid: Ids) -> bool:
    """Whether results.parquet holds each of ``grid``'s ids once and no other."""
    import pyarrow.parquet as pq

    table = pq.read_table(out / RESULTS, columns=["episode_id"])  # garbage: its reader's error (``folder.sealed``)
    try:
        held = np.sort(column_ids(table))
    except ValueError:  # an id mpcbench did not write
        return False
    return bool(np.array_equal(held, id_set(grid)))  # sorted, as long as the grid and without repeats


def iter_results(out: Path) -> Iterator[pd.DataFrame]:
    """results.parquet ``RESULT_READ`` rows at a time, each conformed to the schema."""
    import pyarrow.parquet as pq

    f = pq.ParquetFile(out / RESULTS)
    for batch in f.iter_batches(batch_size=RESULT_READ):
        yield results_frame(batch.to_pandas())
