"""The Python API: run a grid, reproduce the paper, render a stored run's reports.

The command line (``bench/cli.py``) is a thin layer over these functions; a script calls
them the same way::

    from bench import api
    from bench.jobs import expand
    from bench.scenarios import builtin

    specs = expand(builtin("fig7"), ["ipopt-ms", "rti-osqp"])
    run = api.run(specs, Path("runs/fig7"))
"""

from __future__ import annotations

import sqlite3
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from bench import folder, paper, runner, schema, store, studies
from bench import history as historylib
from bench import meta as metalib
from bench.jobs import EpisodeSpec, expand
from bench.scenarios import BUILTIN_SETS
from solvers import registry

RUN_KINDS = ("run", "paper")
TITLES = {"run": "mpcbench report", "paper": "mpcbench: paper reproduction"}
FULL_STEPS_UP_TO = 200  # larger grids keep the predicted horizons out of the report's memory


def _say(quiet: bool) -> Callable[[str], None] | None:
    return None if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))


def _keep_step_column(episodes: int) -> Callable[[str], bool] | None:
    """The step columns a report needs; large grids leave the predicted horizons out."""
    return None if episodes <= FULL_STEPS_UP_TO else (lambda name: not name.startswith("pred_"))


def run(specs: list[EpisodeSpec], out: Path, *, kind: str = "run", command: str = "",
        extra_studies: tuple[str, ...] = (), history: Path | None = None,
        opts: runner.RunOptions | None = None, quiet: bool = False) -> store.Run | None:
    """Run ``specs`` into ``out`` (isolated, incremental, resumable), then write the run and its report.

    The studies the scenarios declare, and ``extra_studies``, run after the episodes. Returns
    ``None`` when ``opts.resume`` finds the grid already complete (nothing is done).
    """
    if kind not in RUN_KINDS:
        raise ValueError(f"kind = {kind!r}: expected one of {', '.join(RUN_KINDS)}")
    opts = opts or runner.RunOptions()
    wanted = [name for s in specs for name in s.scenario.studies] + list(extra_studies)
    studies.check(wanted)
    runner.prepare(out, specs, opts)  # raises before anything is written
    grid = runner.grid_id(specs)
    with folder.lock(out):
        todo = runner.prepare(out, specs, opts)  # again: another run may have used the folder meanwhile
        if opts.resume and not todo:
            if folder.sealed(out, grid, {s.id for s in specs}):
                print(f"nothing to do: all {len(specs)} episodes of this grid are already in {out}",
                      file=sys.stderr)
                return None
            print(f"all {len(specs)} episodes are in {out}/parts; writing its tables and report again",
                  file=sys.stderr)
        return _run_locked(specs, todo, out, kind, command, wanted, history, opts, quiet)


def _run_locked(specs: list[EpisodeSpec], todo: list[EpisodeSpec], out: Path, kind: str, command: str,
                wanted: list[str], history: Path | None, opts: runner.RunOptions, quiet: bool) -> store.Run:
    t0 = time.perf_counter()
    interrupted = False
    try:
        runner.run_grid(specs, todo, out, opts, quiet)
    except KeyboardInterrupt:
        interrupted = True
    solvers = list(dict.fromkeys(s.solver for s in specs))
    tables = {} if interrupted else studies.run(wanted, solvers, _say(quiet))
    meta = metalib.collect() | {
        "kind": kind,
        "command": command,
        "solvers": sorted(solvers),
        "backends": registry.describe(solvers),
        "scenarios": {s.scenario.label: s.scenario.config() | {
            "description": s.scenario.description, "figure": s.scenario.figure,
            "assumptions": list(s.scenario.assumptions)} for s in specs},
        "studies": list(dict.fromkeys(wanted)),
        "episodes": len(specs),
        "executor": opts.executor,
        "jobs": opts.jobs,
        "wall_time_s": time.perf_counter() - t0,
    }
    folder.unseal(out)
    result = store.consolidate(out, [s.id for s in specs], meta, tables, keep=_keep_step_column(len(specs)))
    written = (store.RESULTS, store.STEPS, store.META, *(f"{t}.parquet" for t in tables))
    folder.record(out, [out / name for name in written])
    if interrupted:
        print(f"interrupted: {len(result.results)} of {len(specs)} episodes are stored in {out}; "
              "finish with --resume", file=sys.stderr)
        raise KeyboardInterrupt
    if history is not None:
        try:
            run_id = historylib.record(history, result.results, result.meta)
            if not quiet:
                print(f"recorded run {run_id} in {history}", file=sys.stderr)
        except (OSError, historylib.HistoryError, sqlite3.Error) as exc:  # the run itself is safe
            print(f"mpcbench: warning: history not recorded ({exc})", file=sys.stderr)
    render(out, result, history)
    if len(result.results) == len(specs):
        folder.seal(out, runner.grid_id(specs))
    return result


def paper_specs() -> list[EpisodeSpec]:
    """The paper's scenarios and its reference's, each with its own backends."""
    return expand(BUILTIN_SETS["paper"] + BUILTIN_SETS["mehrez"], None)


def reproduce(out: Path, *, overwrite: bool = False, command: str = "", history: Path | None = None,
              quiet: bool = False) -> store.Run | None:
    """The paper reproduction: one episode at a time, so its timings see an otherwise idle machine."""
    opts = runner.RunOptions(jobs=1, overwrite=overwrite)
    return run(paper_specs(), out, kind="paper", command=command, history=history, opts=opts, quiet=quiet)


def load(out: Path) -> store.Run:
    """A stored run, with the step columns its report needs."""
    columns = None
    if (out / store.META).is_file() and (out / store.STEPS).is_file():
        import json

        try:
            meta = json.loads((out / store.META).read_text())
            episodes = int(meta.get("episodes", 0)) if isinstance(meta, dict) else 0
        except (OSError, ValueError, TypeError):
            episodes = 0  # load_run below says what is wrong with it
        keep = _keep_step_column(episodes)
        if keep is not None:
            columns = [c for c in store.pq_names(out / store.STEPS) if keep(c)]
    return store.load_run(out, columns)


def _trend(history: Path | None, result: store.Run) -> pd.DataFrame | None:
    """History rows of this run's (scenario, solver) pairs, when at least two runs hold them."""
    if history is None or not history.is_file():
        return None
    try:
        df = historylib.trend(history)
    except (historylib.HistoryError, sqlite3.Error, ValueError):
        return None
    keys = set(zip(result.results.scenario, result.results.solver, strict=True))
    df = df[[k in keys for k in zip(df.scenario, df.solver, strict=True)]]
    return df if df.run_id.nunique() >= 2 else None


def kind_of(meta: dict[str, Any]) -> str:
    """The run kind run.json records (runs made before it was recorded: from the command)."""
    if meta.get("kind") in RUN_KINDS:
        return str(meta["kind"])
    return "paper" if str(meta.get("command", "")).startswith("mpcbench paper") else "run"


def render(out: Path, result: store.Run, history: Path | None = None) -> None:
    """Write report.md and report.html for a run."""
    from reports import html, markdown
    from reports.report import build_report

    prediction = result.tables.get(paper.PREDICTION_TABLE)
    claims = paper.claims_table(result.results, result.steps, prediction)
    claims = claims[claims.verdict != paper.NOT_RUN].reset_index(drop=True)
    tables: dict[str, pd.DataFrame | None] = dict(result.tables) | {
        "results": result.results, "steps": result.steps, "claims": claims, "trend": _trend(history, result)}
    doc = build_report(tables, result.meta, schema.report_columns(), title=TITLES[kind_of(result.meta)])
    folder.record(out, [*markdown.write(doc, out / "report.md"), *html.write(doc, out / "report.html")])


def summary_table(results: pd.DataFrame) -> str:
    """Per backend: episodes, converged, failed, median step time."""
    table = results.assign(median_ms=results.solve_time_median_s * 1e3).groupby("solver").agg(
        episodes=("episode_id", "size"), converged=("converged", "sum"), failed=("failed", "sum"),
        median_step_ms=("median_ms", "median"))
    return table.to_string(float_format=lambda v: f"{v:.3g}")
