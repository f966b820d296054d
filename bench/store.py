"""Results on disk: results.parquet (one row per episode), steps.parquet (one per step), run.json.

Every file is written to a temporary name in the same folder and moved into place, so a
reader never sees a half-written file. Tables are sorted before writing so diffs are stable.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from mpcbench.bench import schema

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


def results_frame(rows: list[dict[str, Any]] | pd.DataFrame) -> pd.DataFrame:
    """Rows -> results table with the schema's columns and dtypes, missing fields filled, sorted."""
    df = schema.conform(pd.DataFrame(rows), schema.EPISODE)
    return df.sort_values(RESULT_KEY, kind="stable").reset_index(drop=True)


def steps_frame(rows: list[dict[str, Any]] | pd.DataFrame) -> pd.DataFrame:
    """Rows -> steps table with the schema's dtypes, sorted by episode and step."""
    df = pd.DataFrame(rows)
    if df.empty:
        return pd.DataFrame({c: pd.Series(dtype=schema.dtypes(schema.STEP)[c]) for c in STEP_KEY})
    df = schema.conform(df, schema.STEP)
    return df.sort_values(STEP_KEY, kind="stable").reset_index(drop=True)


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


def write_table(path: Path, df: pd.DataFrame) -> None:
    """Write a DataFrame as parquet, atomically."""
    _atomic(path, lambda p: df.to_parquet(p, index=False))


def load_run(path: Path, step_columns: list[str] | None = None) -> Run:
    """Read a run folder (``step_columns``: read only those); older runs are read in today's schema."""
    if not (path / META).is_file() or not (path / RESULTS).is_file():
        raise RunError(f"run = '{path}': not an mpcbench run (no {META} and {RESULTS})")
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"run = '{path}': {META} unreadable ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("tables", []), list):
        raise RunError(f"run = '{path}': {META} is not an mpcbench run's metadata")
    # pyarrow and pandas raise many types for a garbage or wrong-shaped file: each is one line here
    try:
        raw = pd.read_parquet(path / RESULTS)
    except Exception as exc:
        raise RunError(f"run = '{path}': {RESULTS} unreadable ({type(exc).__name__})") from None
    missing = [c for c in ("episode_id", "scenario", "solver", "status") if c not in raw]
    if missing:
        raise RunError(f"run = '{path}': {RESULTS} has no column {missing[0]!r}")
    try:
        results = results_frame(raw)
        has_steps = (path / STEPS).is_file()
        if has_steps and step_columns is not None:
            names = pq_names(path / STEPS)
            step_columns = [c for c in step_columns if c in names]
        steps = steps_frame(pd.read_parquet(path / STEPS, columns=step_columns)) if has_steps else steps_frame([])
        tables = {str(n): pd.read_parquet(path / f"{n}.parquet") for n in meta.get("tables", [])}
    except Exception as exc:
        raise RunError(f"run = '{path}': unreadable ({type(exc).__name__}: {str(exc)[:100]})") from None
    return Run(results=results, steps=steps, meta=meta, tables=tables)


def pq_names(path: Path) -> list[str]:
    """Column names of a parquet file, read from its footer."""
    import pyarrow.parquet as pq

    return list(pq.read_schema(path).names)


# -- incremental results: one part per finished episode ----------------------------------------
PARTS = "parts"
GRID = "grid.json"
ROW_GROUP = 4_000  # steps per row group of the consolidated steps.parquet


def write_part(out: Path, row: dict[str, Any], steps: list[dict[str, Any]]) -> None:
    """Store one finished episode: its steps, then its summary row (the row marks it done)."""
    parts = out / PARTS
    parts.mkdir(parents=True, exist_ok=True)
    eid = row["episode_id"]
    if steps:
        write_table(parts / f"{eid}.steps.parquet", steps_frame(steps))
    write_json(parts / f"{eid}.json", row)


def _read_row(path: Path) -> dict[str, Any]:
    row: dict[str, Any] = json.loads(path.read_text())
    return {k: (float(v) if v in ("inf", "-inf") else v) for k, v in row.items()}


def read_part(out: Path, eid: str) -> dict[str, Any]:
    """The summary row of episode ``eid``'s part, checked whole; raises ``ValueError`` saying why not."""
    import pyarrow.parquet as pq

    path = out / PARTS / f"{eid}.json"
    try:
        row = _read_row(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{PARTS}/{path.name}: unreadable ({type(exc).__name__})") from None
    if not isinstance(row, dict) or row.get("episode_id") != eid or not isinstance(row.get("status"), str):
        raise ValueError(f"{PARTS}/{path.name}: not the summary of episode {eid}")
    steps = row.get("steps", 0)
    if isinstance(steps, int) and steps > 0:
        spath = out / PARTS / f"{eid}.steps.parquet"
        try:
            rows = pq.read_metadata(spath).num_rows
        except Exception as exc:  # pyarrow raises several types for a garbage file
            raise ValueError(f"{PARTS}/{spath.name}: unreadable ({type(exc).__name__})") from None
        if rows != steps:
            raise ValueError(f"{PARTS}/{spath.name}: {rows} steps where the summary says {steps}")
    return row


def scan_parts(out: Path, ids: set[str]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The whole parts of the episodes ``ids`` (id -> row), and why each broken one is not."""
    parts = out / PARTS
    rows: dict[str, dict[str, Any]] = {}
    broken: list[str] = []
    if not parts.is_dir():
        return rows, broken
    for path in sorted(parts.glob("*.json")):
        eid = path.name[: -len(".json")]
        if path.name.startswith(".") or eid not in ids:
            continue
        try:
            rows[eid] = read_part(out, eid)
        except ValueError as exc:
            broken.append(str(exc))
    return rows, broken


def drop_part(out: Path, eid: str) -> None:
    """Remove episode ``eid``'s part (a broken one, before it is run again)."""
    for name in (f"{eid}.json", f"{eid}.steps.parquet"):
        (out / PARTS / name).unlink(missing_ok=True)


def consolidate(out: Path, ids: list[str], meta: dict[str, Any], tables: dict[str, pd.DataFrame],
                keep: Callable[[str], bool] | None = None) -> Run:
    """results.parquet, steps.parquet and run.json from the parts of ``ids``.

    Steps are streamed part by part (sorted like the results) in bounded row groups. The
    returned run holds the step columns ``keep`` accepts (all by default), gathered on the
    way, so the report needs no second read of steps.parquet.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = out / PARTS
    held, _ = scan_parts(out, set(ids))
    results = results_frame([held[i] for i in ids if i in held])
    files = [parts / f"{i}.steps.parquet" for i in results.episode_id]
    files = [f for f in files if f.is_file()]
    arrow = pa.unify_schemas([pq.read_schema(f) for f in files]) if files else None

    kept: list[Any] = []

    def write(path: Path) -> None:
        if arrow is None:
            steps_frame([]).to_parquet(path, index=False)
            return
        names = [n for n in arrow.names if keep is None or keep(n)]
        with pq.ParquetWriter(path, arrow) as writer:
            batch: list[Any] = []
            rows = 0
            for f in files:
                table = pq.read_table(f)
                for name in arrow.names:
                    if name not in table.column_names:
                        table = table.append_column(name, pa.nulls(len(table), arrow.field(name).type))
                batch.append(table.select(arrow.names).cast(arrow))
                rows += len(table)
                if rows >= ROW_GROUP:  # bounded memory, and few row groups for fast reads
                    merged = pa.concat_tables(batch)
                    writer.write_table(merged)
                    kept.append(merged.select(names))
                    batch, rows = [], 0
            if batch:
                merged = pa.concat_tables(batch)
                writer.write_table(merged)
                kept.append(merged.select(names))

    write_table(out / RESULTS, results)
    _atomic(out / STEPS, write)
    for name, table in tables.items():
        write_table(out / f"{name}.parquet", table)
    write_json(out / META, meta | {"tables": sorted(tables)})
    steps = steps_frame(pa.concat_tables(kept).to_pandas()) if kept else steps_frame([])
    return Run(results=results, steps=steps, meta=meta | {"tables": sorted(tables)}, tables=tables)


def clear_run(out: Path) -> None:
    """Remove what a run wrote into ``out`` (and nothing else)."""
    import shutil

    for name in (RESULTS, STEPS, META, GRID, "report.md", "report.html"):
        (out / name).unlink(missing_ok=True)
    for folder in (PARTS, "figures"):
        shutil.rmtree(out / folder, ignore_errors=True)
    for table in out.glob("*.parquet"):
        table.unlink()
