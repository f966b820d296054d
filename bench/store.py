"""Results on disk: results.parquet (one row per episode), steps.parquet (one per step), run.json.

Every file is written to a temporary name in the same folder and moved into place, so a
reader never sees a half-written file. Both tables are written batch by batch, so that no
process holds a whole grid: results.parquet holds the batches in the order they were
written, each sorted (readers sort: ``results_frame``); steps.parquet holds each episode's
steps together, episodes in the order they finished (readers sort by episode and step:
``steps_frame``). Past ``STEP_FILE_GROUPS`` row groups, the steps go on in further files
(``steps-<token>-<k>.parquet``) that steps.parquet's footer names, and steps.parquet holds
the last rows (``step_files``): one parquet writer holds every row group's description until
it closes, so one file of a grid's steps would grow with the grid.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import re
import secrets
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench import schema
from mpcbench.bench.ids import (
    CHUNK,
    Ids,
    Marks,
    Spilled,
    Tally,
    column_ids,
    contains,
    id_set,
    id_strings,
    id_values,
    joined,
    positions,
)

_UMASK = os.umask(0)
os.umask(_UMASK)

RESULTS = "results.parquet"
STEPS = "steps.parquet"
META = "run.json"

RESULT_KEY, STEP_KEY = schema.RESULT_KEY, schema.STEP_KEY


class RunError(ValueError):
    """A folder that does not hold a readable mpcbench run."""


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


def write_ids(path: Path, values: Ids | Iterable[Ids], count: int | None = None) -> None:
    """Write an array of ids in numpy's format (no pickle), atomically.

    ``values``: the array, or its pieces in order (``ids.set_pieces``), written one after the
    other under a header that says ``count`` ids (checked: else nothing is written).
    """
    def save(p: Path) -> None:
        with p.open("wb") as f:  # a file, not a name: ``np.save`` would add ".npy" to the temporary's
            if isinstance(values, np.ndarray):
                np.save(f, values, allow_pickle=False)
                return
            if count is None:
                raise TypeError("write_ids: pieces need their count")
            pieces = iter(values)
            first = next(pieces, np.zeros(0, dtype=np.uint64))
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(first.dtype),
                                                     "fortran_order": False, "shape": (count,)})
            written = 0
            for piece in itertools.chain([first], pieces):
                f.write(np.ascontiguousarray(piece, dtype=first.dtype).tobytes())
                written += len(piece)
            if written != count:
                raise ValueError(f"{path.name}: {written} ids where {count} were announced")

    _atomic(path, save)


BLOCK = 512  # ids an ids file is searched by (4 KB): ``FileIds`` holds every 512th, and reads the blocks it needs
QUERY = 2_048  # values looked up in an ids file at a time: at most as many blocks read together (8 MB)


class HeldIds:
    """An id set searched batch after batch (``positions``) and read in order (``chunks``).

    Made of an array (an ``id_set``), it is that array; a ``FileIds`` stays in its file.
    """

    def __init__(self, values: Ids) -> None:
        self._values = values

    def __len__(self) -> int:
        return len(self._values)

    def positions(self, values: Ids) -> np.ndarray:
        """Where each of ``values`` is in the set, -1 for those it lacks (``ids.positions``)."""
        return positions(self._values, values)

    def chunks(self) -> Iterator[Ids]:
        """The set ``CHUNK`` ids at a time, in order."""
        for start in range(0, len(self), CHUNK):
            yield self._values[start:start + CHUNK]

    def read(self) -> Ids:
        """The whole set as one array."""
        return self._values


class FileIds(HeldIds):
    """A set of numeric ids left in its file (``write_ids``): memory holds every ``BLOCK``th id.

    A search reads only the blocks its values fall in, so a grid's ids (80 MB at 10^7
    episodes) are not held while each batch is looked up in them: 160 KB of them are. (The
    file mapped instead is no lighter: on this machine a touch maps a megabyte of it.)
    """

    def __init__(self, path: Path, size: int, offset: int) -> None:
        self._path, self._size, self._offset = path, size, offset
        self._fence: Ids | None = None

    def __len__(self) -> int:
        return self._size

    def chunks(self) -> Iterator[Ids]:
        """The set ``CHUNK`` ids at a time, in order, read from the file."""
        with self._path.open("rb") as f:
            f.seek(self._offset)
            for start in range(0, self._size, CHUNK):
                want = min(CHUNK, self._size - start)
                piece = np.fromfile(f, dtype=np.uint64, count=want)
                if len(piece) != want:
                    raise ValueError(f"{self._path.name}: shorter than its header says")
                yield piece

    def read(self) -> Ids:
        """The whole set, read from the file."""
        return joined(list(self.chunks()))

    def positions(self, values: Ids) -> np.ndarray:
        """Where each of ``values`` is in the set, -1 for those it lacks: the blocks they fall in read.

        Many values are looked up in their sorted order, ``QUERY`` at a time, so that each
        group's blocks lie together, and consecutive blocks are read in one call: looking up
        a whole grid's ids, a chunk of 2^20 at a time, reads the file about once a chunk.
        """
        if values.dtype != np.uint64:  # ids that are not all 16 hex digits (none mpcbench makes): the whole set
            return positions(self.read(), values)
        if self._fence is None:  # the first id of each block (``CHUNK`` is a multiple of ``BLOCK``)
            self._fence = joined([piece[::BLOCK].copy() for piece in self.chunks()])
        order = np.argsort(values, kind="stable") if len(values) > QUERY else None
        ordered = values[order] if order is not None else values
        at = np.full(len(values), -1, dtype=np.int64)
        with self._path.open("rb") as f:
            for start in range(0, len(values) if self._size else 0, QUERY):
                query = ordered[start:start + QUERY]
                block = np.searchsorted(self._fence, query, side="right") - 1
                need = np.unique(block[block >= 0])
                first = need * BLOCK
                size = np.minimum(BLOCK, self._size - first)
                cuts = (np.flatnonzero(np.diff(need) != 1) + 1).tolist()  # consecutive blocks: one read a run
                spans = [(int(first[b]), int(first[e - 1] + size[e - 1])) for b, e in
                         zip([0, *cuts], [*cuts, len(need)], strict=True) if e > b]
                read = np.frombuffer(b"".join(os.pread(f.fileno(), (stop - a) * 8, self._offset + a * 8)
                                              for a, stop in spans), dtype=np.uint64)
                if len(read) != int(size.sum()):
                    raise ValueError(f"{self._path.name}: shorter than its header says")
                where = positions(read, query)  # the blocks read, in order, are a sorted run of the set
                found = where >= 0
                begins = np.cumsum(size) - size  # where each block starts in ``read``
                row = np.searchsorted(begins, where[found], side="right") - 1
                got = at[start:start + QUERY] if order is None else np.full(len(query), -1, dtype=np.int64)
                got[found] = first[row] + where[found] - begins[row]
                if order is not None:
                    at[order[start:start + QUERY]] = got
        return at


def held_ids(values: Iterable[str] | Ids | HeldIds) -> HeldIds:
    """``values`` as a ``HeldIds``: itself, or their ``id_set``."""
    return values if isinstance(values, HeldIds) else HeldIds(id_set(values))


def file_ids(path: Path) -> HeldIds | None:
    """What ``write_ids`` wrote, left in the file (``FileIds``), or ``None`` unless it is a whole array of ids.

    Ids held as bytes (none mpcbench makes) are read whole.
    """
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    try:
        with path.open("rb") as f:
            read = readers.get(np.lib.format.read_magic(f))
            if read is None:
                return None
            shape, fortran, dtype = read(f)
            offset, length = f.tell(), os.fstat(f.fileno()).st_size
            if len(shape) != 1 or fortran or not (dtype == np.uint64 or dtype.kind == "S"):
                return None
            if length != offset + shape[0] * dtype.itemsize:  # cut short, or more than it says
                return None
            if dtype != np.uint64:
                return HeldIds(np.fromfile(f, dtype=dtype, count=shape[0]))
    except (OSError, ValueError, EOFError):
        return None
    return FileIds(path, shape[0], offset)


def write_table(path: Path, df: pd.DataFrame) -> None:
    """Write a DataFrame as parquet, atomically."""
    _atomic(path, lambda p: df.to_parquet(p, index=False))


# run.json fields the reports read, and what each must be (a field a report reads is never taken on trust)
_META_FIELDS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "episodes": (int, "a count of episodes"), "wall_time_s": ((int, float), "seconds"), "kind": (str, "text"),
    "command": (str, "text"), "solvers": (list, "a list of backend names"), "executor": (str, "text"),
    "jobs": (int, "a count of workers"), "scenarios": (dict, "a table of scenarios"),
    "backends": (dict, "a table of backends"), "machine": (dict, "a table"), "packages": (dict, "a table"),
}


def _meta_problem(meta: dict[str, Any]) -> str:
    """What is wrong with ``meta``'s fields (the first), or empty."""
    for key, (kind, what) in _META_FIELDS.items():
        value = meta.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, kind)
                                  or (isinstance(value, int) and value < 0)):
            return f"{key} = {json.dumps(value)[:60]}: expected {what}"
    for name in meta.get("tables", []):
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name):
            return f"tables: {json.dumps(name)[:60]} is not a table name"
    return ""


def load_run(path: Path, step_columns: list[str] | None = None, step_episodes: int | None = None,
             result_episodes: int | None = None) -> Run:
    """Read a run folder (``step_columns``: read only those); older runs are read in today's schema.

    ``result_episodes``: read the summaries of at most that many episodes (the smallest ids,
    ``step_sample``; ``meta["results_sample"]`` says so); ``step_episodes``: the steps of at
    most that many of them.
    """
    if not (path / META).is_file() or not (path / RESULTS).is_file():
        raise RunError(f"run = '{path}': not an mpcbench run (no {META} and {RESULTS})")
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"run = '{path}': {META} unreadable ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("tables", []), list):
        raise RunError(f"run = '{path}': {META} is not an mpcbench run's metadata")
    why = _meta_problem(meta)
    if why:
        raise RunError(f"run = '{path}': {META}: {why}")
    # pyarrow and pandas raise many types for a garbage or wrong-shaped file: each is one line here
    try:
        raw, total = _read_results(path / RESULTS, result_episodes)
    except Exception as exc:
        raise RunError(f"run = '{path}': {RESULTS} unreadable ({type(exc).__name__})") from None
    missing = [c for c in ("episode_id", "scenario", "solver", "status") if c not in raw]
    if missing:
        raise RunError(f"run = '{path}': {RESULTS} has no column {missing[0]!r}")
    try:
        results = results_frame(raw)
        if total > len(results):
            meta = meta | {"results_sample": {"episodes": len(results), "of": total}}
        files = step_files(path)
        if files and step_columns is not None:
            names = pq_names(path / STEPS)
            step_columns = [c for c in step_columns if c in names]
        chosen = step_sample(results.episode_id, step_episodes) if step_episodes is not None else None
        if chosen is None and total > len(results):  # every step of the episodes sampled, and only theirs
            chosen = set(results.episode_id)
        steps = steps_frame(_read_steps(files, step_columns, chosen)) if files else steps_frame([])
        if chosen is not None:
            meta = meta | {"steps_sample": {"episodes": len(chosen), "of": total}}
        tables = {str(n): pd.read_parquet(path / f"{n}.parquet") for n in meta.get("tables", [])}
    except Exception as exc:
        raise RunError(f"run = '{path}': unreadable ({type(exc).__name__}: {str(exc)[:100]})") from None
    return Run(results=results, steps=steps, meta=meta, tables=tables)


def _read_results(path: Path, size: int | None) -> tuple[pd.DataFrame, int]:
    """results.parquet, or the rows of its ``size`` smallest episode ids (a row group at a time); and its rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path)
    total = f.metadata.num_rows
    if size is None or total <= size or "episode_id" not in f.schema_arrow.names:
        return f.read().to_pandas(), total
    smallest = pa.array([], pa.large_string())
    for i in range(f.num_row_groups):  # the ``size`` smallest ids, one row group at a time
        ids = pa.concat_arrays([smallest, f.read_row_group(i, columns=["episode_id"]).column(0)
                                .combine_chunks().cast(pa.large_string())])
        smallest = ids.take(pa.compute.array_sort_indices(ids)[:size])
    parts = [t.filter(pa.compute.is_in(t.column("episode_id"), value_set=smallest))
             for t in (f.read_row_group(i) for i in range(f.num_row_groups))]
    return pa.concat_tables(parts).to_pandas(), total


def _read_steps(files: list[Path], columns: list[str] | None, chosen: set[str] | None) -> pd.DataFrame:
    """The steps ``files`` hold (``columns`` of them), or those of the episodes ``chosen``, by row group."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if chosen is None:
        return pa.concat_tables([pq.ParquetFile(f).read(columns=columns) for f in files]).to_pandas()
    names = columns if columns is None or "episode_id" in columns else [*columns, "episode_id"]
    keep = pa.array(sorted(chosen))
    parts = []
    for path in files:
        f = pq.ParquetFile(path)
        for i in range(f.num_row_groups):  # memory of one row group at a time, not of the whole table
            table = f.read_row_group(i, columns=names)
            parts.append(table.filter(pa.compute.is_in(table.column("episode_id"), value_set=keep)))
    return pa.concat_tables(parts).to_pandas() if parts else pd.DataFrame(columns=names)


def pq_names(path: Path) -> list[str]:
    """Column names of a parquet file, read from its footer."""
    import pyarrow.parquet as pq

    return list(pq.read_schema(path).names)


# -- incremental results: batches of finished episodes -----------------------------------------
PARTS = "parts"
GRID = "grid.json"
# the grid's sorted episode ids (an ``id_set``), in numpy's binary format: as a string in
# grid.json they took some 50 bytes an episode to write and as many to read again
GRID_IDS = "grid-ids.npy"
# Steps per row group of the consolidated steps. The end phase holds about two row groups
# of them as it streams (the rows pending and the writer's pages): on 200,000 synthetic
# 30-step episodes its peak was 388 MB with 32,768, 365 with 16,384, 352 with 8,192.
ROW_GROUP = 8_192
# steps read at a time when streaming: decoding a whole row group of 32,768 steps with their
# predicted horizons took 200 MB at its peak, 4,096 at a time 70 MB
STEP_READ = 4_096
RESULT_READ = 4_096  # summaries read at a time (``iter_results``: totals and the history)
# episodes per row group of the consolidated results.parquet: RESULT_ROWS, or more for a grid of
# over RESULT_GROUPS of them, up to RESULT_ROWS_MAX. Its writer holds every row group's
# description until it closes (84 KB each: 51 MB at 10^7 episodes in groups of 16,384, 510 at
# 10^8) and a row group while it writes it (17 MiB at 16,384 summaries, 48 at 65,536, 84 at
# 131,072): so fewer, larger row groups for a larger grid, the two bounded until 1.3 x 10^8
RESULT_ROWS, RESULT_GROUPS, RESULT_ROWS_MAX = 16_384, 1_024, 131_072
RELEASE_EVERY = 16  # batches streamed between two ``release`` calls
BATCH_EPISODES = 256  # a batch is written once it holds this many episodes ...
BATCH_SECONDS = 2.0  # ... or this long after the previous write, whichever comes first
RESULTS_SUFFIX, STEPS_SUFFIX = ".results.parquet", ".steps.parquet"
# steps.parquet's footer key: the batches whose steps it holds (their own steps files are removed)
MERGED_KEY = b"mpcbench.batches"
# Row groups per file of consolidated steps (a million steps). A parquet writer keeps each
# row group's description (about 850 bytes a column: 38 KB a group of steps) until it closes,
# and doubles it then: one file for the steps of 10^6 episodes grew the end phase by 80 MB,
# of 10^7 it would by 750. The further files' names: steps.parquet's footer key.
STEP_FILE_GROUPS = 128
MORE_KEY = b"mpcbench.more_steps"
MORE_STEPS = re.compile(r"steps-[0-9a-f]{8}-[0-9]{4}\.parquet")


def batch_policy() -> tuple[int, float]:
    """Episodes and seconds per batch: ``$MPCBENCH_BATCH`` (``"K"`` or ``"K,T"``), else the defaults.

    A value that does not parse falls back to the defaults (this is a tuning knob, not input).
    """
    raw = os.environ.get("MPCBENCH_BATCH", "")
    try:
        parts = [p for p in raw.split(",") if p.strip()]
        episodes = max(1, int(parts[0])) if parts else BATCH_EPISODES
        seconds = max(0.0, float(parts[1])) if len(parts) > 1 else BATCH_SECONDS
    except ValueError:
        return BATCH_EPISODES, BATCH_SECONDS
    return episodes, seconds


class PartWriter:
    """Finished episodes into ``parts/`` in batches: two files per batch, not two per episode.

    A batch is ``<name>.steps.parquet`` (each episode's steps together, in the order the
    episodes finished) written first, then ``<name>.results.parquet`` (one row per episode),
    each atomically: the results file marks the batch done, and it is the manifest of the
    episode ids the batch holds. A batch is written when it holds ``episodes`` episodes or
    ``seconds`` after the last write (``tick`` checks that while no episode finishes), and at
    ``close`` (also on Ctrl-C). A kill -9 loses at
    most the episodes not yet written, which ``--resume`` runs again; a batch cut short is
    never taken for a result (``scan_parts`` checks it whole).
    """

    def __init__(self, out: Path, episodes: int | None = None, seconds: float | None = None,
                 tag: str = "") -> None:
        import time

        env_episodes, env_seconds = batch_policy()
        self.out = out / PARTS
        self.episodes = episodes if episodes is not None else env_episodes
        self.seconds = seconds if seconds is not None else env_seconds
        self._clock = time.monotonic
        self._rows: list[dict[str, Any]] = []
        self._steps: list[list[dict[str, Any]]] = []
        self._last = self._clock()
        self._name = 0
        self._tag = f"-{tag}" if tag else ""  # a Dask task's: its batches, among every writer's

    def add(self, row: dict[str, Any], steps: list[dict[str, Any]]) -> None:
        """Buffer one finished episode; write the batch when it is due."""
        self._rows.append(row)
        self._steps.append(steps)
        if len(self._rows) >= self.episodes or self._clock() - self._last >= self.seconds:
            self.flush()

    def flush(self) -> None:
        """Write the buffered episodes as one batch (nothing when there are none)."""
        import time

        self._last = self._clock()
        if not self._rows:
            return
        # named by the clock: name order is write order, so the tables keep the order episodes finished in
        self._name = max(time.time_ns(), self._name + 1)
        name = f"b-{self._name:016x}{self._tag}"
        self.out.mkdir(parents=True, exist_ok=True)
        steps = [r for st in self._steps for r in st]
        if steps:  # each episode's steps together, in the order the episodes finished
            write_table(self.out / f"{name}{STEPS_SUFFIX}", steps_frame(steps, sort=False))
        write_table(self.out / f"{name}{RESULTS_SUFFIX}", results_frame(self._rows))
        self._rows, self._steps = [], []

    def tick(self) -> None:
        """Write what is buffered once it is due (called while no episode finishes)."""
        if self._rows and self._clock() - self._last >= self.seconds:
            self.flush()

    def close(self) -> None:
        """Write what is buffered."""
        self.flush()


BATCH_COLUMNS = ("episode_id", "status", "steps")


@dataclass(frozen=True, slots=True, eq=False)
class Batch:
    """One whole batch on disk: its episodes' ids and the steps their summaries announce.

    ``ids`` are ``id_values``, in the file's row order. Its rows are ``<name>.results.parquet``,
    its steps ``<name>.steps.parquet`` or, once consolidated, in steps.parquet. Plain values,
    not a table: a grid holds one per batch from the scan to the end (a DataFrame each cost
    about 120 KB: 46 MB at 100,000 episodes; a tuple of strings, 80 bytes an episode; the
    array, 8).
    """

    name: str
    ids: Ids
    steps: int

    @property
    def has_steps(self) -> bool:
        """Whether any of its episodes has a step."""
        return self.steps > 0


def _step_count(steps: Any) -> int:
    """Steps the summaries announce (an episode that produced none, e.g. crashed, counts -1 or NaN: none)."""
    return int(pd.to_numeric(pd.Series(steps), errors="coerce").fillna(0).clip(lower=0).sum())


def read_batch(parts: Path, name: str, merged: dict[str, int] | None = None) -> Batch:
    """Batch ``name`` checked whole; raises ``ValueError`` saying why not.

    ``merged``: the batches whose steps the consolidated steps.parquet holds, with their step
    counts (``merged_batches``); such a batch's own steps file is no longer needed.
    """
    import pyarrow.parquet as pq

    rpath, spath = parts / f"{name}{RESULTS_SUFFIX}", parts / f"{name}{STEPS_SUFFIX}"
    try:  # only what says the batch is whole: the rows themselves are read where they are used
        f = pq.ParquetFile(rpath)
        table = f.read(columns=[c for c in BATCH_COLUMNS if c in f.schema_arrow.names])
        ids = column_ids(table) if "episode_id" in table.column_names else id_values([])
        want = _step_count(table.column("steps").to_numpy()) if "steps" in table.column_names else 0
    except Exception as exc:  # pyarrow raises several types for a garbage file
        raise ValueError(f"{PARTS}/{rpath.name}: unreadable ({type(exc).__name__})") from None
    columns = table.column_names
    if "episode_id" not in columns or "status" not in columns or len(np.unique(ids)) != len(ids):
        raise ValueError(f"{PARTS}/{rpath.name}: not a batch of episode summaries")
    if want:
        if merged is not None and name in merged:
            got = merged[name]
        elif not spath.is_file():
            raise ValueError(f"{PARTS}/{spath.name}: missing, and {STEPS} does not hold its steps")
        else:
            try:
                got = pq.read_metadata(spath).num_rows
            except Exception as exc:
                raise ValueError(f"{PARTS}/{spath.name}: unreadable ({type(exc).__name__})") from None
        if got != want:
            raise ValueError(f"{PARTS}/{spath.name}: {got} steps where the summaries say {want}")
    return Batch(name, ids, want)


def merged_batches(out: Path) -> dict[str, int]:
    """Batch name -> steps, for the batches whose steps the consolidated steps.parquet holds.

    Read from its footer (``MERGED_KEY``); an absent or unreadable steps.parquet holds none,
    so those batches' episodes run again. So does one whose further files (``step_files``) are
    not all there with a readable footer.
    """
    import pyarrow.parquet as pq

    if not (out / STEPS).is_file():
        return {}
    try:
        data = json.loads((pq.read_schema(out / STEPS).metadata or {}).get(MERGED_KEY, b"{}"))
        for more in step_files(out)[:-1]:
            pq.read_metadata(more)
        return {str(k): int(v) for k, v in data.items()}
    except Exception:  # garbage, or a steps.parquet not written by consolidate: holds no batch
        return {}


def step_files(out: Path) -> list[Path]:
    """The files of the consolidated steps, in row order: those steps.parquet's footer names, then itself.

    Only steps.parquet for a grid of up to ``STEP_FILE_GROUPS`` row groups; none when it is
    absent. A footer that does not parse names no further file (its reader then says why).
    """
    import pyarrow.parquet as pq

    head = out / STEPS
    if not head.is_file():
        return []
    try:
        names = json.loads((pq.read_metadata(head).metadata or {}).get(MORE_KEY, b"[]"))
    except Exception:  # garbage: the reader of steps.parquet says what is wrong with it
        return [head]
    return [*(out / str(n) for n in names if MORE_STEPS.fullmatch(str(n))), head]


def stray_steps(out: Path) -> list[Path]:
    """Further steps files no steps.parquet names: written by a consolidation a kill cut short, or replaced."""
    named = {p.name for p in step_files(out)}
    return [p for p in out.glob("steps-*.parquet") if MORE_STEPS.fullmatch(p.name) and p.name not in named]


def tagged_rows(out: Path, tag: str) -> dict[str, dict[str, Any]]:
    """Episode id -> summary row, of the whole batches a writer with ``tag`` stored in ``out``.

    A Dask task run again after its worker was lost asks this to skip what its first run
    stored; a broken batch of the tag's is removed (its episodes run again).
    """
    parts = out / PARTS
    rows: dict[str, dict[str, Any]] = {}
    merged = merged_batches(out)
    for path in sorted(parts.glob(f"b-*-{tag}{RESULTS_SUFFIX}")):
        name = path.name[: -len(RESULTS_SUFFIX)]
        try:
            read_batch(parts, name, merged)
        except ValueError:
            drop_batch(out, name)
            continue
        for row in pd.read_parquet(path).to_dict("records"):
            rows.setdefault(str(row["episode_id"]), row)
    return rows


def batch_names(out: Path) -> list[str]:
    """Names of the batches whose results file is in place (whole or not)."""
    parts = out / PARTS
    if not parts.is_dir():
        return []
    return sorted(p.name[: -len(RESULTS_SUFFIX)] for p in parts.glob(f"*{RESULTS_SUFFIX}")
                  if not p.name.startswith("."))


def _scan(out: Path, drop: bool, merged: dict[str, int]) -> Iterator[Batch | str]:
    """Each whole batch, or why a batch is broken (``drop``: and remove it), in name order."""
    parts = out / PARTS
    for name in batch_names(out):
        try:
            batch = read_batch(parts, name, merged)
        except ValueError as exc:
            if drop:
                drop_batch(out, name)
            yield str(exc)
            continue
        yield batch


def scan_parts(out: Path, ids: Iterable[str] | Ids | None, drop: bool = False,
               merged: dict[str, int] | None = None) -> tuple[dict[str, Batch], list[str]]:
    """The whole batches (name -> batch) holding any of ``ids`` (``None``: any), and why each broken one is not.

    ``drop``: remove the broken batches (their episodes run again). An episode held by two
    batches counts once (the first by name). ``merged``: ``merged_batches(out)``, when the
    caller has read it already.
    """
    whole: dict[str, Batch] = {}
    broken: list[str] = []
    merged = merged if merged is not None else merged_batches(out)
    wanted = id_set(ids) if ids is not None else None
    for found in _scan(out, drop, merged):
        if isinstance(found, str):
            broken.append(found)
        elif wanted is None or contains(wanted, found.ids).any():
            whole[found.name] = found
    return whole, broken


def drop_broken(out: Path) -> list[str]:
    """Remove the broken batches (their episodes run again) and say why each is."""
    return [why for why in _scan(out, True, merged_batches(out)) if isinstance(why, str)]


def stored(out: Path, grid: HeldIds) -> Marks:
    """Which of ``grid``'s ids whole batches hold: a bit an id (``Marks``), the batches read one at a time."""
    held = Marks(len(grid))
    for batch in _scan(out, False, merged_batches(out)):
        if not isinstance(batch, str):
            at = grid.positions(batch.ids)
            held.first(at[at >= 0])
    return held


def done_ids(batches: dict[str, Batch]) -> Ids:
    """The ids the batches hold (an ``id_set``)."""
    return id_set(joined([b.ids for b in batches.values()]))


def _owned(at: np.ndarray, counted: Marks) -> np.ndarray | None:
    """Which of a batch's rows count: wanted, and not ``counted`` yet. ``None``: all of them.

    ``at``: its ids' positions among the wanted ids (``positions``; -1: not wanted). Marks
    them in ``counted`` (a bit per wanted id); an id the batch holds twice counts once.
    """
    counts = at >= 0
    counts[counts] = counted.first(at[counts])  # not stored by an earlier batch
    return None if counts.all() else counts


def drop_batch(out: Path, name: str) -> None:
    """Remove batch ``name``'s files (a broken one: its episodes run again)."""
    for suffix in (RESULTS_SUFFIX, STEPS_SUFFIX):
        (out / PARTS / f"{name}{suffix}").unlink(missing_ok=True)


def orphan_steps(out: Path) -> list[Path]:
    """Steps files without their results file: a batch a kill cut between its two writes."""
    parts = out / PARTS
    if not parts.is_dir():
        return []
    done = set(batch_names(out))
    return [p for p in parts.glob(f"*{STEPS_SUFFIX}")
            if not p.name.startswith(".") and p.name[: -len(STEPS_SUFFIX)] not in done]


def step_sample(ids: list[str] | pd.Series | Ids, size: int) -> set[str] | None:
    """A fixed sample of ``size`` episode ids (the smallest, ids being hashes), or ``None`` for all."""
    held = id_set(ids if isinstance(ids, np.ndarray) else [str(i) for i in ids])
    return None if len(held) <= size else set(id_strings(held[:size]))


def consolidate(out: Path, ids: Iterable[str] | Ids | HeldIds | Callable[[], Ids | HeldIds], meta: dict[str, Any],
                tables: dict[str, pd.DataFrame],
                keep: Callable[[str], bool] | None = None, sample: int | None = None,
                rows: int | None = None) -> Run:
    """results.parquet, steps.parquet and run.json from the batches holding ``ids``, streamed.

    ``ids`` may be a function that gives them (grid-ids.npy, ``file_ids``): they are then
    held while the batches are counted only, not while the tables are streamed.

    Both tables are written batch by batch, so memory holds one batch (or row group) at a
    time, not the grid. results.parquet holds the episodes in the order their batches were
    written, each batch's rows sorted (readers sort: ``results_frame``). Steps go first those
    the previous steps.parquet already holds, then each batch's (each episode's steps
    together). The new steps.parquet names in its footer the batches it holds
    (``MERGED_KEY``), and once every table is in place their steps files are removed, so the
    steps are on disk once. A kill before that leaves both copies, and the footer says which
    one counts.

    The returned run holds, gathered on the way so that the report reads nothing twice: with
    ``rows``, the summaries of at most that many episodes (the smallest ids, ``step_sample``;
    ``meta["results_sample"]`` says so and ``Run.episodes`` counts them all); the step columns
    ``keep`` accepts (all by default), of at most ``sample`` episodes (the smallest ids again,
    so a subset of the summaries held).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    # arrow's default pool (mimalloc) keeps what each streamed table freed, so the process would
    # grow with the steps; the system allocator gives it back (20,000 episodes: 358 -> 313 MB peak)
    pa.set_memory_pool(pa.system_memory_pool())
    parts = out / PARTS
    merged = merged_batches(out)
    count = _count(out, ids, merged, rows, sample)
    release()  # the id arrays it sorted
    old = {name for name in count.steps if name in merged}  # their steps are in the previous steps.parquet
    fresh = [name for name in count.steps if name not in old]  # names, not paths: 75 bytes each, not 325
    shown = _Gather(count.summaries)
    kept = _Gather(count.chosen)

    def write_results(path: Path) -> None:
        if not count.names:
            results_frame([]).to_parquet(path, index=False)
            return
        # the schema's columns and types, then any other column a batch has (a plugin's); a batch is
        # written sorted and conformed (``PartWriter``), and readers conform what an older one lacks
        declared = pa.Schema.from_pandas(results_frame([]), preserve_index=False).remove_metadata()
        def results_of(name: str) -> Path:
            return parts / f"{name}{RESULTS_SUFFIX}"

        schemas = (pq.read_schema(results_of(name)).remove_metadata() for name in count.names)
        arrow = _unified(itertools.chain([declared], schemas), "permissive")
        sources = ((_read(results_of(name)), m) for name, m in zip(count.names, count.owned, strict=True))
        for table in _stream(path, arrow, sources, result_rows(count.episodes)):
            shown.add(table)


    def step_tables() -> Iterator[tuple[Any, np.ndarray | None]]:
        """Each source (a piece of the previous steps' files, or of a batch) and which of its rows count."""
        owned = {} if count.exact else dict(zip(count.names, count.owned, strict=True))
        if old:
            theirs = None if count.exact else _mine(out, owned, sorted(old), merged)
            for table in (t for f in step_files(out) for t in _pieces(f)):
                yield table, None if theirs is None else contains(theirs, column_ids(table))
        for name in fresh:
            mine = None if count.clean else _mine(out, owned, [name], merged)
            for table in _pieces(parts / f"{name}{STEPS_SUFFIX}"):
                yield table, None if mine is None else contains(mine, column_ids(table))

    def write_steps(path: Path) -> None:
        if not old and not fresh:
            steps_frame([]).to_parquet(path, index=False)
            return
        arrow = _unified(itertools.chain([pq.read_schema(out / STEPS)] if old else [],
                                         (pq.read_schema(parts / f"{n}{STEPS_SUFFIX}") for n in fresh)), "default")
        names = [n for n in arrow.names if keep is None or keep(n)]
        footer = (arrow.metadata or {}) | {MERGED_KEY: json.dumps(count.steps, sort_keys=True).encode()}
        taken = {p.name[:14] for p in step_files(out)}  # "steps-<token>": not a token the files read have
        token = secrets.token_hex(4)
        while f"steps-{token}" in taken:
            token = secrets.token_hex(4)
        for table in _stream(path, arrow.with_metadata(footer), step_tables(), ROW_GROUP, STEP_FILE_GROUPS,
                             lambda k: out / f"steps-{token}-{k:04d}.parquet"):
            kept.add(table.select(names))

    _atomic(out / RESULTS, write_results)
    _atomic(out / STEPS, write_steps)
    for stray in stray_steps(out):  # the previous steps' further files, or a cut-short write's
        stray.unlink(missing_ok=True)
    for name, table in tables.items():
        write_table(out / f"{name}.parquet", table)
    write_json(out / META, meta | {"tables": sorted(tables)})
    for name in count.steps:  # steps.parquet holds them now
        (parts / f"{name}{STEPS_SUFFIX}").unlink(missing_ok=True)
    results = results_frame(shown.frame()) if shown.tables else results_frame([])
    steps = steps_frame(kept.frame()) if kept.tables else steps_frame([])
    meta = meta | {"tables": sorted(tables)}
    if count.summaries is not None:
        meta |= {"results_sample": {"episodes": len(results), "of": count.episodes}}
    if count.chosen is not None:
        meta |= {"steps_sample": {"episodes": len(count.chosen), "of": count.episodes}}
    return Run(results=results, steps=steps, meta=meta, tables=tables)


def result_rows(episodes: int) -> int:
    """Summaries a row group of results.parquet holds for ``episodes``: in ``RESULT_GROUPS`` row groups at most.

    Each holds ``RESULT_ROWS`` to ``RESULT_ROWS_MAX`` of them.
    """
    return min(max(RESULT_ROWS, -(-episodes // RESULT_GROUPS)), RESULT_ROWS_MAX)


def _unified(schemas: Iterable[Any], promote: str) -> Any:
    """``pa.unify_schemas`` of ``schemas`` (the first's metadata kept), each new one merged as it comes.

    Not a list of them all: a batch's schema takes some 16 KB, so the schemas of 10^6
    episodes' batches took 63 MB, and nearly all of them are the same.
    """
    import pyarrow as pa

    arrow, seen = None, set()
    for one in schemas:
        if one not in seen:
            seen.add(one)
            arrow = one if arrow is None else pa.unify_schemas([arrow, one], promote_options=promote)
    return arrow


@dataclass(frozen=True)
class _Counted:
    """What ``consolidate`` streams: which batches, which of their rows count, which are sampled.

    Made by ``_count``, so that the arrays of every episode's id it needed are gone before
    the tables are streamed.
    """

    names: list[str]  # the whole batches holding wanted episodes, in name (write) order
    owned: list[np.ndarray | None]  # per batch, which of its rows count (``None``: all)
    steps: dict[str, int]  # the batches with steps, and how many
    clean: bool  # each wanted episode in one batch, each batch's rows all wanted
    exact: bool  # clean, and the previous steps.parquet holds only batches that count
    episodes: int
    summaries: Ids | None  # the sample of summaries held (``None``: all)
    chosen: Ids | None  # the sample of steps held (``None``: all)


def _count(out: Path, ids: Iterable[str] | Ids | HeldIds | Callable[[], Ids | HeldIds], merged: dict[str, int],
           rows: int | None, sample: int | None) -> _Counted:
    """Which rows of which batches count: each wanted episode's first (batches in name order).

    The batches are read one at a time and only what counts is kept of each (a mask, or
    ``None`` for all its rows), so memory holds the wanted ids and a bit for each, not every
    batch's ids too; wanted ids left in grid-ids.npy (``FileIds``) are a 512th of that.
    """
    wanted = held_ids(ids() if callable(ids) else ids)
    counted = Marks(len(wanted))
    names: list[str] = []
    owned: list[np.ndarray | None] = []
    steps: dict[str, int] = {}
    for batch in _scan(out, False, merged):
        if isinstance(batch, str):
            continue  # broken: the run dropped it and ran its episodes again, or it ends as not stored
        at = wanted.positions(batch.ids)
        if not (at >= 0).any():
            continue  # none of this grid's episodes
        names.append(batch.name)
        owned.append(_owned(at, counted))
        if batch.steps:
            steps[batch.name] = batch.steps
    clean = all(m is None for m in owned)
    summaries = _first(wanted, counted, rows) if rows is not None and counted.count > rows else None
    chosen = None
    if sample is not None:  # the steps of the smallest ids among the summaries held (all of theirs, at most)
        if summaries is not None:
            chosen = summaries[:sample].copy() if len(summaries) > sample else summaries
        elif counted.count > sample:
            chosen = _first(wanted, counted, sample)
    return _Counted(names, owned, steps, clean, clean and set(merged) <= set(steps), counted.count,
                    summaries, chosen)


def _first(wanted: HeldIds, counted: Marks, k: int) -> Ids:
    """The ``k`` smallest of ``wanted``'s ids that are ``counted``."""
    found: list[Ids] = []
    n = 0
    for start, piece in zip(itertools.count(0, CHUNK), wanted.chunks(), strict=False):
        found.append(piece[counted.marked(start, start + len(piece))][:k - n])
        n += len(found[-1])
        if n >= k:
            break
    return joined(found)


def _mine(out: Path, owned: dict[str, np.ndarray | None], names: Iterable[str], merged: dict[str, int]) -> Ids:
    """The episodes whose steps count of batches ``names`` (an ``id_set``): their ids, read again.

    ``owned``: ``_Counted.owned`` by name. Only a run that is not ``clean`` needs them, so a
    clean one does not hold every batch's ids.
    """
    ids = [read_batch(out / PARTS, name, merged).ids for name in names]
    return id_set(joined([i if owned[n] is None else i[owned[n]] for n, i in zip(names, ids, strict=True)]))


class _Gather:
    """The rows of the episodes ``ids`` (an ``id_set``; ``None``: every row) of each streamed table.

    Held as a few large tables: thousands of small filtered ones (a few rows of each batch)
    cost several times their data in buffers and headers, and their number grows with the grid.
    """

    EVERY = 64  # tables gathered between two merges

    def __init__(self, ids: Ids | None) -> None:
        import pyarrow as pa

        self.ids = pa.array(id_strings(ids), pa.large_string()) if ids is not None else None
        self.tables: list[Any] = []
        self._small = 0

    def add(self, table: Any) -> None:
        import pyarrow as pa

        if self.ids is not None:
            table = table.filter(pa.compute.is_in(table.column("episode_id"), value_set=self.ids))
        if not len(table):
            return
        self.tables.append(table)
        self._small += 1
        if self._small >= self.EVERY:
            merged = pa.concat_tables(self.tables).combine_chunks()
            self.tables, self._small = [merged], 0

    def frame(self) -> pd.DataFrame:
        import pyarrow as pa

        return pa.concat_tables(self.tables).to_pandas()


class _Files:
    """A parquet writer that, every ``per_file`` row groups, moves the file written so far to ``more(k)``.

    It goes on at ``path``, so the file there when it closes holds the last rows, and its
    footer names the files moved (``MORE_KEY``), in order. ``per_file`` 0: one file. So that a
    writer holds the descriptions of at most ``per_file`` row groups, whatever the table's size.
    """

    def __init__(self, path: Path, arrow: Any, per_file: int = 0, more: Callable[[int], Path] | None = None):
        import pyarrow.parquet as pq

        self.path, self.arrow, self.per_file, self.more = path, arrow, per_file, more
        self.moved: list[Path] = []
        self.groups = 0
        self.writer = pq.ParquetWriter(path, arrow)

    def write_table(self, table: Any) -> None:
        import pyarrow.parquet as pq

        if self.per_file and self.more is not None and self.groups >= self.per_file:
            self.writer.close()
            target = self.more(len(self.moved))
            os.chmod(self.path, 0o666 & ~_UMASK)
            os.replace(self.path, target)
            self.moved.append(target)
            self.writer, self.groups = pq.ParquetWriter(self.path, self.arrow), 0
        self.writer.write_table(table)
        self.groups += 1

    def close(self) -> None:
        if self.moved:
            self.writer.add_key_value_metadata({MORE_KEY: json.dumps([p.name for p in self.moved])})
        self.writer.close()

    def abort(self) -> None:
        """Close, and remove the files moved (a write that failed: the file at ``path`` is its caller's)."""
        self.writer.close()
        for p in self.moved:
            p.unlink(missing_ok=True)


def _stream(path: Path, arrow: Any, sources: Iterator[tuple[Any, np.ndarray | None]], group: int,
            per_file: int = 0, more: Callable[[int], Path] | None = None) -> Iterator[Any]:
    """Write ``sources`` into a parquet file of schema ``arrow``, in row groups of about ``group`` rows.

    Each source is a table and which of its rows count (a boolean mask; ``None``: all). Yields
    each table as written, so a caller gathers what it needs on the way; memory holds one
    source and one row group. ``per_file``, ``more``: past that many row groups, the rows so far
    go to further files (``_Files``).
    """
    import pyarrow as pa

    pending: list[Any] = []
    writer = _Files(path, arrow, per_file, more)
    try:
        for n, (table, rows) in enumerate(sources, 1):
            if n % RELEASE_EVERY == 0:
                release()
            if rows is not None:
                table = table.filter(pa.array(rows))
            for col in arrow.names:
                if col not in table.column_names:
                    table = table.append_column(col, pa.nulls(len(table), arrow.field(col).type))
            table = table.select(arrow.names).cast(arrow)
            yield table
            pending.append(table)
            if sum(len(t) for t in pending) >= group:
                _flush(writer, pending, group)
        _flush(writer, pending, 0)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    # a closed writer still holds the file's description (about 60 KB a row group of summaries)
    # until it is freed: free it before giving the heap back
    del writer, pending
    release()


def _flush(writer: Any, pending: list[Any], group: int) -> None:
    """Write ``pending`` as row groups of ``group`` rows, keeping back the rest (``group`` 0: write it all)."""
    import pyarrow as pa

    if not pending:
        return
    table = pa.concat_tables(pending)
    pending.clear()
    size = group or max(1, len(table))
    whole = len(table) - len(table) % size
    for start in range(0, whole, size):
        writer.write_table(table.slice(start, size))
    if whole < len(table):
        pending.append(table.slice(whole))


def release() -> None:
    """Give the heap memory freed so far back to the system, where the C library can (glibc's ``malloc_trim``).

    glibc keeps what a streamed table freed in its heap, fragmented among live objects, so a
    phase that holds one batch at a time would look as if it held them all (100,000 episodes:
    180 MB given back after consolidation). A few milliseconds; called every few batches.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    import ctypes
    import ctypes.util

    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), "malloc_trim", None)
    except OSError:  # no C library to load (not Linux): nothing to give back this way
        return None


def _pieces(path: Path, size: int = STEP_READ) -> Iterator[Any]:
    """A parquet file as tables of ``size`` rows, decoded one at a time, row group by row group.

    Not ``iter_batches`` over the whole file: its read-ahead (``pre_buffer``) kept what it had
    read until the reader was dropped, 145 MB over 400 row groups of steps (the whole end phase
    of 10^6 episodes grew to 620 MB by it); read this way, memory is flat.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path, pre_buffer=False)
    for i in range(f.num_row_groups):
        for batch in f.iter_batches(batch_size=size, row_groups=[i], use_threads=False):
            yield pa.Table.from_batches([batch])


def _read(path: Path) -> Any:
    """One parquet file as an arrow table.

    Not ``pq.read_table``: it goes through arrow's dataset layer, which keeps about 0.15 MB per
    file it has read (60 MB over the 400 batches of 100,000 episodes).
    """
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).read()


def holds_exactly(out: Path, grid: HeldIds | Spilled | Ids) -> bool:
    """Whether results.parquet holds each of ``grid``'s ids once and no other: the same ``Tally``.

    Read a row group at a time, and ``grid`` (a ``HeldIds``, or an array of distinct ids in any
    order) a chunk at a time: not a sorted set of either (results.parquet's took 16 bytes an
    episode, and its read 24 more).
    """
    import pyarrow.parquet as pq

    f = pq.ParquetFile(out / RESULTS)
    if f.metadata.num_rows != len(grid):
        return False
    theirs, ours = Tally(), Tally()
    for i in range(f.num_row_groups):
        theirs.add(column_ids(f.read_row_group(i, columns=["episode_id"])))
    for piece in grid.chunks() if isinstance(grid, HeldIds | Spilled) else HeldIds(grid).chunks():
        ours.add(piece)
    return theirs == ours


def iter_results(out: Path) -> Iterator[pd.DataFrame]:
    """results.parquet ``RESULT_READ`` rows at a time, each conformed to the schema."""
    for n, table in enumerate(_pieces(out / RESULTS, RESULT_READ)):
        yield results_frame(table.to_pandas())
        if n % 4 == 3:
            release()
