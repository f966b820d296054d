"""History of runs in SQLite: one row per run, one per (run, scenario, variant, solver).

The summary columns are the episode columns the result schema marks ``history``
(``bench/record/schema.py``). A database made by an older version gets the columns it lacks by
``ALTER TABLE ... ADD COLUMN`` when it is opened; its old rows read NULL there.

Each record is one transaction (``BEGIN IMMEDIATE`` ... ``COMMIT``): a writer killed half-way
leaves nothing of its run and everything before it; concurrent writers wait for each other
(WAL journal, busy timeout) instead of failing.
"""

from __future__ import annotations

import json
import os
import sqlite3
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pandas as pd

from mpcbench.bench.record import schema

FILE_NAME = "history.sqlite"
DEFAULT_PATH = Path("runs") / FILE_NAME  # what `mpcbench history` reads without --db
HISTORY_CHUNK = 4_096  # summaries turned into rows at a time


def beside(out: Path) -> Path:
    """The default history of a run into ``out``: in the folder that holds it, beside the other runs."""
    return out.parent / FILE_NAME
RUNS = """
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY, date TEXT, git_commit TEXT, git_dirty INTEGER, machine TEXT,
    packages TEXT, command TEXT, mpcbench_version TEXT);
"""
# columns the runs table gained after its first version, added to an older database as it is opened:
# the machine's parts (its description, ``machine``, is what keeps series apart), the run folder
# (for links to its report) and what the machine was doing as the run began
RUN_COLUMNS = {"cpu": "TEXT", "cores": "INTEGER", "python": "TEXT", "out": "TEXT", "conditions": "TEXT"}
IDENTITY = "run_id TEXT REFERENCES runs(run_id), scenario TEXT, variant TEXT, solver TEXT"


def _summaries_sql() -> str:
    cols = ", ".join(f"{c.name} {schema.SQL_TYPES[c.dtype]}" for c in schema.history_columns())
    return (f"CREATE TABLE IF NOT EXISTS summaries ({IDENTITY}, {cols}, "
            "PRIMARY KEY (run_id, scenario, variant, solver));")


def _missing(conn: sqlite3.Connection) -> list[tuple[str, str, str]]:
    """(table, column, SQL type) of every column an older database lacks."""
    have = {row[1] for row in conn.execute("PRAGMA table_info(summaries)")}
    runs = {row[1] for row in conn.execute("PRAGMA table_info(runs)")}
    columns = schema.history_columns()
    return ([("summaries", c.name, schema.SQL_TYPES[c.dtype]) for c in columns if c.name not in have]
            + [("runs", name, sql) for name, sql in RUN_COLUMNS.items() if name not in runs])


def migrate(conn: sqlite3.Connection) -> list[str]:
    """Add the columns an older database lacks, in one transaction; returns their names."""
    if not _missing(conn):
        return []
    conn.execute("BEGIN IMMEDIATE")  # another process may be migrating too: look again inside
    try:
        added = []
        for table, name, sql in _missing(conn):
            conn.execute(f"ALTER TABLE {table} ADD COLUMN {name} {sql}")
            added.append(name)
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    return added


class HistoryError(ValueError):
    """A history database that cannot be used."""


def _tables(conn: sqlite3.Connection) -> set[str]:
    return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _check_ours(path: Path, tables: set[str]) -> None:
    """Refuse another program's SQLite database: it must hold mpcbench's tables or none."""
    if tables and not {"runs", "summaries"} <= tables:
        raise HistoryError(f"history = '{path}': a SQLite database, but not mpcbench's (it holds "
                           f"{', '.join(sorted(tables)[:3])}); give another --history path")


def check(path: Path) -> None:
    """Refuse, before a run, a history path that cannot take it (another program's database, a folder, not SQLite).

    Read only: nothing is made or changed. A path that does not exist yet is fine (``connect`` makes it).
    """
    if not os.path.lexists(path):
        return
    if not path.is_file():
        raise HistoryError(f"history = '{path}': not a file")
    if path.stat().st_size == 0:
        return  # an empty file: SQLite makes the database in it
    _read_only(path)[0].close()


def _read_only(path: Path) -> tuple[sqlite3.Connection, set[str]]:
    """``path`` opened without changing it, and its tables; another program's database is refused."""
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
        tables = _tables(conn)
    except sqlite3.DatabaseError as exc:
        raise HistoryError(f"history = '{path}': not a usable SQLite database ({exc})") from None
    try:
        _check_ours(path, tables)
    except HistoryError:
        conn.close()
        raise
    return conn, tables


def connect(path: Path) -> sqlite3.Connection:
    """Open for writing (creating if needed) the history database at ``path``, migrated to today's schema."""
    if path.exists() and not path.is_file():
        raise HistoryError(f"history = '{path}': not a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        conn = sqlite3.connect(path, timeout=30.0, isolation_level=None)
        _check_ours(path, _tables(conn))
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA busy_timeout=30000")
        conn.executescript(RUNS + _summaries_sql())
        migrate(conn)
    except sqlite3.DatabaseError as exc:
        raise HistoryError(f"history = '{path}': not a usable SQLite database ({exc})") from None
    return conn


def open_read_only(path: Path) -> sqlite3.Connection:
    """Open an existing history database without changing it (no tables made, no migration)."""
    if not path.is_file():
        raise HistoryError(f"history = '{path}': no such database (run with history recording first)")
    conn, tables = _read_only(path)
    if not tables:
        conn.close()
        raise HistoryError(f"history = '{path}': holds no recorded run")
    return conn


def machine_name(machine: dict[str, Any]) -> str:
    """What keeps a machine's series apart: its given name (``--machine``), else its CPU and cores."""
    return str(machine.get("name") or f"{machine.get('cpu')} ({machine.get('cores')} cores)")


def record(path: Path, results: pd.DataFrame | Iterable[pd.DataFrame], meta: dict[str, Any],
           out: Path | None = None) -> str:
    """Add one run's summaries in a single transaction; returns the new run id.

    ``results``: a table, or tables one after the other (``store.iter_results``), so that a
    grid of any size is recorded holding one chunk at a time. ``out``: the run folder, named
    so that the results site can link to its report.
    """
    run_id = uuid.uuid4().hex[:12]
    git = meta.get("git", {})
    machine = meta.get("machine", {})
    metrics = [c.name for c in schema.history_columns()]
    chunks = [results] if isinstance(results, pd.DataFrame) else results

    def rows() -> Iterator[tuple[Any, ...]]:
        for chunk in chunks:
            for start in range(0, len(chunk), HISTORY_CHUNK):
                for r in chunk.iloc[start:start + HISTORY_CHUNK].to_dict("records"):
                    yield (run_id, r["scenario"], r["variant"], r["solver"], *(_plain(r.get(m)) for m in metrics))

    conn = connect(path)
    try:
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("INSERT INTO runs (run_id, date, git_commit, git_dirty, machine, packages, command, "
                     "mpcbench_version, cpu, cores, python, out, conditions) "
                     "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                     (run_id, meta.get("date"), git.get("commit"), int(bool(git.get("dirty"))),
                      machine_name(machine), json.dumps(meta.get("packages", {}), sort_keys=True),
                      meta.get("command", ""), meta.get("mpcbench_version"), machine.get("cpu"),
                      machine.get("cores"), machine.get("python"),
                      str(out.resolve()) if out is not None else None,
                      json.dumps(meta.get("conditions", {}), sort_keys=True)))
        names = ", ".join(["run_id", "scenario", "variant", "solver", *metrics])
        conn.executemany(f"INSERT INTO summaries ({names}) VALUES ({', '.join('?' * (4 + len(metrics)))})", rows())
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    finally:
        conn.close()
    return run_id


def _plain(value: Any) -> Any:
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float) and value != value:  # NaN
        return None
    return value


def trend(path: Path, scenario: str | None = None, solver: str | None = None) -> pd.DataFrame:
    """Every recorded summary joined with its run, oldest first (optionally filtered)."""
    conn = open_read_only(path)
    try:
        have = {row[1] for row in conn.execute("PRAGMA table_info(runs)")}
        wanted = ("machine", "packages", *RUN_COLUMNS)
        extra = "".join(f", r.{c}" if c in have else f", NULL AS {c}" for c in wanted)
        query = (f"SELECT r.date, r.run_id, substr(r.git_commit, 1, 10) AS commit_, r.git_dirty{extra}, s.* "
                 "FROM summaries s JOIN runs r USING (run_id) WHERE (? IS NULL OR s.scenario = ?) "
                 "AND (? IS NULL OR s.solver = ?) ORDER BY r.date, r.rowid, s.scenario, s.variant, s.solver")
        df = pd.read_sql_query(query, conn, params=(scenario, scenario, solver, solver))
    except (sqlite3.DatabaseError, pd.errors.DatabaseError) as exc:
        raise HistoryError(f"history = '{path}': unreadable ({exc})") from None
    finally:
        conn.close()
    return df.loc[:, ~df.columns.duplicated()].rename(columns={"commit_": "commit"})
