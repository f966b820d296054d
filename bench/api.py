"""The Python API: run a grid, reproduce the paper, render a stored run's reports.

The command line (``bench/cli.py``) is a thin layer over these functions; a script calls
them the same way::

    from mpcbench.bench import api
    from mpcbench.bench.execute.jobs import expand
    from mpcbench.bench.define.scenarios import builtin

    specs = expand(builtin("fig7"), ["ipopt-ms", "rti-osqp"])
    run = api.run(specs, Path("runs/fig7"))
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench import studies
from mpcbench.bench.define.scenarios import BUILTIN_SETS, Scenario
from mpcbench.bench.execute import certify as certifylib
from mpcbench.bench.execute import progress as progresslib
from mpcbench.bench.execute import runner
from mpcbench.bench.execute.jobs import EpisodeSpec, Specs, expand
from mpcbench.bench.judge import attribution
from mpcbench.bench.judge import quality as qualitylib
from mpcbench.bench.record import folder, schema, store
from mpcbench.bench.record import history as historylib
from mpcbench.bench.record import meta as metalib
from mpcbench.bench.record.ids import Ids
from mpcbench.bench.record.status import Status
from mpcbench.bench.studies import paper
from mpcbench.solvers import registry

RUN_KINDS = ("run", "paper")
BUILD_VARIABLE = "MPCBENCH_BUILD_DIR"
TITLES = {"run": "mpcbench report", "paper": "mpcbench: paper reproduction"}
FULL_STEPS_UP_TO = 200  # larger grids keep the predicted horizons out of the report's memory
# The report of a grid of any size holds the steps of at most this many episodes (a fixed
# sample; episode-level tables use every episode), so that its memory does not grow with it.
STEP_SAMPLE = 2_000
# Past this many episodes the end phase holds the summaries of a fixed sample of them (the
# smallest ids) for the report; results.parquet and the history keep every one, streamed, and
# the report's "Every episode" table counts them all (``reports.report.totals``).
RESULT_SAMPLE = 20_000
# run.json describes at most this many scenarios (their configs, for the report's figures and
# compare's pairing by configuration); past it, compare pairs the rest by label and config_key.
SCENARIOS_IN_META = 2_000


def _described(specs: Sequence[EpisodeSpec]) -> tuple[list[EpisodeSpec], bool]:
    """One spec per scenario label, at most ``SCENARIOS_IN_META`` of them; and whether there are more.

    The first in grid order; it stops reading the grid at the first label past the limit.
    """
    seen: dict[str, EpisodeSpec] = {}
    for s in specs:
        if s.label not in seen:
            if len(seen) >= SCENARIOS_IN_META:
                return list(seen.values()), True
            seen[s.label] = s
    return list(seen.values()), False


@contextlib.contextmanager
def build_dir(path: Path | None) -> Iterator[None]:
    """Put generated code (acados, CasADi's JIT) under ``path``, or a temporary folder removed after.

    Worker processes inherit the variable that says so; the previous value comes back after.
    """
    previous = os.environ.get(BUILD_VARIABLE)
    with contextlib.ExitStack() as stack:
        where = path if path is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        os.environ[BUILD_VARIABLE] = str(where.resolve())
        try:
            yield
        finally:
            if previous is None:
                os.environ.pop(BUILD_VARIABLE, None)
            else:
                os.environ[BUILD_VARIABLE] = previous


def _say(quiet: bool) -> Callable[[str], None] | None:
    return None if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))


def _keep_step_column(episodes: int) -> Callable[[str], bool] | None:
    """The step columns a report needs; large grids leave the predicted horizons out."""
    return None if episodes <= FULL_STEPS_UP_TO else (lambda name: not name.startswith("pred_"))


def _scenarios_arg(scenarios: Any) -> list[Scenario]:
    group = [scenarios] if isinstance(scenarios, Scenario) else scenarios
    if isinstance(group, str | bytes) or not isinstance(group, Sequence) or not all(
            isinstance(s, Scenario) for s in group):
        shown = repr(scenarios)[:60]
        raise TypeError(f"scenarios = {shown}: expected a Scenario or a list of them "
                        "(mpcbench.builtin('fig7') gives the built-in ones)")
    return list(group)


def _solvers_arg(solvers: Any) -> list[str] | None:
    if solvers is None:
        return None
    if isinstance(solvers, str | bytes) or not isinstance(solvers, Sequence) or not all(
            isinstance(s, str) for s in solvers):
        raise TypeError(f"solvers = {repr(solvers)[:60]}: expected a list of backend names, e.g. ['ipopt-ms']")
    return list(solvers)


def run(scenarios: Scenario | Sequence[Scenario], solvers: Sequence[str] | None = None,
        out: Path | str | None = None, *, jobs: int | None = None, overwrite: bool = False,
        resume: bool = False, history: Path | None = None, quiet: bool = True,
        timeout: float = 3600.0) -> store.Run:
    """Run ``scenarios`` x ``solvers`` in closed loop; the results and steps as DataFrames.

    With ``out`` the grid runs as ``mpcbench run`` does (worker processes, a run folder with
    its tables and report, resumable); without, every episode runs in a forked child of this
    process, one after the other, and nothing is written. A backend that fails is a result
    row either way. ``solvers=None`` runs each scenario's own backends. ``timeout``: seconds
    each episode (and, apart, its reference) may take; past it the episode is a ``timeout``
    row. Wrong argument types raise ``TypeError`` naming the argument.
    """
    group = _scenarios_arg(scenarios)
    given = _solvers_arg(solvers)
    limit = runner.MAX_TIMEOUT_S
    if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not 0 < timeout <= limit:
        raise ValueError(f"timeout = {timeout!r}: expected seconds in (0, {runner.MAX_TIMEOUT_S:g}]")
    names = registry.resolve(given) if given is not None else None
    specs = expand(group, names)
    if out is None:
        from mpcbench.bench.execute.pool import forked_results

        with build_dir(None):  # nothing written that outlives the call
            done = list(forked_results(list(specs), float(timeout)))  # isolated, each within its limit
        return store.Run(store.results_frame([row for row, _ in done]),
                         store.steps_frame([step for _, steps in done for step in steps]), {"kind": "run"})
    opts = runner.RunOptions(jobs=jobs or os.cpu_count() or 1, overwrite=overwrite, resume=resume,
                             episode_timeout=float(timeout))
    result = execute(specs, Path(out), history=history, opts=opts, quiet=quiet)
    return result if result is not None else load(Path(out))


def report(results: pd.DataFrame, steps: pd.DataFrame, out: Path | str, meta: dict[str, Any] | None = None,
           title: str = TITLES["run"]) -> Path:
    """Render report.md and report.html of any results and steps DataFrames into ``out``; returns the HTML."""
    target = Path(out)
    folder.check_writable(target)
    target.mkdir(parents=True, exist_ok=True)
    run_ = store.Run(store.results_frame(results), store.steps_frame(steps), meta or {"kind": "run"})
    render(target, run_, title=title)
    return target / "report.html"


def execute(specs: Sequence[EpisodeSpec], out: Path, *, kind: str = "run", command: str = "",
            extra_studies: tuple[str, ...] = (), history: Path | None = None,
            opts: runner.RunOptions | None = None, quiet: bool = False, progress: str | None = None,
            certified: Sequence[certifylib.Certification] = ()) -> store.Run | None:
    """Run ``specs`` into ``out`` (isolated, incremental, resumable), then write the run and its report.

    The studies the scenarios declare, and ``extra_studies``, run after the episodes. Returns
    ``None`` when ``opts.resume`` finds the grid already complete (nothing is done).
    ``certified``: what certifying the grid's generators found, kept in the folder
    (``certified.json``, so that ``--resume`` need not certify again) and in run.json.
    """
    if kind not in RUN_KINDS:
        raise ValueError(f"kind = {kind!r}: expected one of {', '.join(RUN_KINDS)}")
    opts = opts or runner.RunOptions()
    specs = Specs.of(specs)
    wanted = specs.studies + list(extra_studies)
    studies.check(wanted)
    grid = runner.grid_id(specs)  # refuses an episode listed twice
    runner.prepare(out, specs, grid, opts, scan=False)  # raises before anything is written
    client = runner.connect(opts)  # an unreachable scheduler too: before the folder's lock is written
    try:
        with folder.lock(out):
            return _execute_locked(specs, grid, out, kind, command, wanted, history, opts, quiet, progress,
                                   certified, client)
    finally:
        if client is not None:  # run_grid closes it too; closing is idempotent
            client.close()


def _execute_locked(specs: Specs, grid: str, out: Path, kind: str, command: str, wanted: list[str],
                    history: Path | None, opts: runner.RunOptions, quiet: bool, progress: str | None,
                    certified: Sequence[certifylib.Certification], client: Any) -> store.Run | None:
    """``execute`` once the folder's lock is held."""
    todo = runner.prepare(out, specs, grid, opts)  # again: another run may have used the folder meanwhile
    if opts.resume and not todo:
        if folder.sealed(out, grid, specs.ids):
            print(f"nothing to do: all {len(specs)} episodes of this grid are already in {out}",
                  file=sys.stderr)
            return None
        print(f"all {len(specs)} episodes are in {out}/parts; writing its tables and report again",
              file=sys.stderr)
    mode = progress or progresslib.choose(quiet, verbose=False)
    return _run_locked(specs, todo, grid, out, kind, command, wanted, history, opts, quiet, mode,
                       list(certified), client)


def _run_locked(specs: Specs, todo: Specs, grid: str, out: Path, kind: str, command: str,
                wanted: list[str], history: Path | None, opts: runner.RunOptions, quiet: bool,
                progress: str, certified: list[certifylib.Certification], client: Any = None) -> store.Run:
    t0, start = time.perf_counter(), metalib.conditions()  # what else the machine was doing as the run began
    if start["doubts"] and not quiet:
        print(f"mpcbench: warning: timings may be doubtful: {'; '.join(start['doubts'])}", file=sys.stderr)
    interrupted = False
    solvers = specs.solvers
    described, more = _described(specs)
    tables: dict[str, pd.DataFrame] = {}
    with build_dir(out / folder.BUILD):  # generated code stays inside the run folder
        try:
            runner.run_grid(specs, todo, grid, out, opts, progress,
                            {certifylib.FILE: certifylib.as_json(certified)} if certified else None, client)
        except KeyboardInterrupt:
            interrupted = True
        if not interrupted:
            tables = studies.run(wanted, solvers, _say(quiet))
    meta = _run_meta(specs, described, more, kind, command, wanted, opts, certified) \
        | {"wall_time_s": time.perf_counter() - t0, "conditions": start}
    folder.unseal(out)

    def episode_ids() -> Ids:  # given to consolidate to load
        found = runner.grid_set(out, grid)
        return found if found is not None else specs.ids

    result = store.consolidate(out, episode_ids, meta, tables, keep=_keep_step_column(len(specs)),
                               sample=STEP_SAMPLE, rows=RESULT_SAMPLE)
    written = (store.RESULTS, store.META, *(f"{t}.parquet" for t in tables))
    folder.record(out, [*(out / name for name in written), *store.step_files(out)])
    if interrupted:
        print(f"interrupted: {result.episodes} of {len(specs)} episodes are stored in {out}; "
              "finish with --resume", file=sys.stderr)
        raise KeyboardInterrupt
    _count_every_episode(out, result)
    if history is not None:
        _record_history(out, result, history, progress)
    render(out, result, history)
    if result.episodes == len(specs):
        folder.seal(out, grid)
    return result


def _track_path(sc: Any) -> list[list[float]]:
    """A track's positions, 400 points over its duration (the report draws it)."""
    t = np.linspace(0.0, sc.track.duration, 400)
    return [[round(float(x), 5), round(float(y), 5)] for x, y in sc.track.poses(t)[:, :2]]


def _run_meta(specs: Specs, described: list[Any], more: bool, kind: str, command: str, wanted: list[str],
              opts: runner.RunOptions, certified: list[certifylib.Certification]) -> dict[str, Any]:
    """run.json's fields: the machine, the command, the backends and scenarios, the verdict's rules."""
    solvers = specs.solvers
    return metalib.collect() | {
        "kind": kind,
        "command": command,
        "solvers": sorted(solvers),
        "backends": registry.describe(solvers),
        "scenarios": {label: sc.config() | {
            "description": sc.description, "figure": sc.figure,
            "assumptions": [*sc.assumptions, *sc.lived_notes()],
            "controls": _controls(sc), **({"reference": sc.reference_outcome} if sc.reference else {}),
            **({"track_path": _track_path(sc)} if sc.track is not None else {})}
            for label, sc in ((s.label, s.scenario) for s in described)},
        **({"scenarios_described": SCENARIOS_IN_META} if more else {}),
        **({"certification": [{"name": c.name, "kind": c.kind, "certify": c.certify, "count": c.count,
                               "kept": c.kept, "drawn": c.drawn, "rejected": c.rejected,
                               "reference": attribution.REFERENCE_NAME}
                              for c in certified]}
           if certified else {}),
        "verdict": {"reference": attribution.REFERENCE_NAME,
                    "rules": {name: rule.text() for name, rule in attribution.RULES.items()},
                    "tolerances": {name: {"violation": v, "suboptimality": sub}
                                   for name, (v, sub) in qualitylib.TOLERANCES.items()}},
        "studies": list(dict.fromkeys(wanted)),
        "episodes": len(specs),
        "executor": opts.executor,
        "jobs": opts.jobs,
    }


def _record_history(out: Path, result: store.Run, history: Path, progress: str) -> None:
    """Every episode into the history, a row group at a time (the result may hold a sample); never fatal."""
    try:
        run_id = historylib.record(history, store.iter_results(out), result.meta, out)
        result.meta["history_run"] = run_id  # in memory only: what the last line may claim
        if progress != "none":
            print(f"recorded run {run_id} in {history}", file=sys.stderr)
    except (OSError, historylib.HistoryError, sqlite3.Error) as exc:  # the run itself is safe
        print(f"mpcbench: warning: history not recorded ({exc})", file=sys.stderr)


def _count_every_episode(out: Path, run_: store.Run) -> None:
    """A run that holds a sample of its summaries gets the totals of every episode (``tables["totals"]``)."""
    from mpcbench.reports.report import totals

    if run_.sampled and "totals" not in run_.tables:
        run_.tables["totals"] = totals(store.iter_results(out))


def paper_specs() -> Specs:
    """The paper's scenarios and its reference's, each with its own backends."""
    return expand(BUILTIN_SETS["paper"] + BUILTIN_SETS["mehrez"], None)


def reproduce(out: Path, *, overwrite: bool = False, command: str = "", history: Path | None = None,
              quiet: bool = False, progress: str | None = None) -> store.Run | None:
    """The paper reproduction: one episode at a time, so its timings see an otherwise idle machine."""
    opts = runner.RunOptions(jobs=1, overwrite=overwrite)
    return execute(paper_specs(), out, kind="paper", command=command, history=history, opts=opts, quiet=quiet,
                   progress=progress)


def load(out: Path | str, step_sample: int | None = None, result_sample: int | None = None) -> store.Run:
    """A stored run, with the step columns its report needs.

    ``step_sample``: only the steps of at most that many episodes, as a large grid's report
    holds them; ``result_sample``: only the summaries of at most that many, and then the
    totals of every episode (``tables["totals"]``).
    """
    if not isinstance(out, str | os.PathLike):
        raise TypeError(f"out = {repr(out)[:60]}: expected a path to a run folder")
    out = Path(out)
    columns = None
    if (out / store.META).is_file() and store.step_files(out):
        import json

        try:
            meta = json.loads((out / store.META).read_text())
            episodes = int(meta.get("episodes", 0)) if isinstance(meta, dict) else 0
        except (OSError, ValueError, TypeError):
            episodes = 0  # load_run below says what is wrong with it
        keep = _keep_step_column(episodes)
        if keep is not None:
            columns = [c for c in store.step_names(out) if keep(c)]
    run_ = store.load_run(out, columns, step_sample, result_sample)
    _count_every_episode(out, run_)
    return run_


def _trend(history: Path | None, result: store.Run) -> pd.DataFrame | None:
    """History rows of this run's (scenario, solver) pairs, when at least two runs hold them."""
    if history is None or not history.is_file() or result.sampled:  # a line per pair: none for a huge grid
        return None
    try:
        df = historylib.trend(history)
    except (historylib.HistoryError, sqlite3.Error, ValueError):
        return None
    keys = set(zip(result.results.scenario, result.results.solver, strict=True))
    df = df[[k in keys for k in zip(df.scenario, df.solver, strict=True)]]
    return df if df.run_id.nunique() >= 2 else None


def _controls(sc: Scenario) -> dict[str, Any]:
    """The model's control names and units, and where its position and heading are (the report's plots)."""
    model = sc.problem.dynamics
    return {"names": list(model.controls), "units": list(model.units[model.nx:]),
            "position": list(model.position), "heading": model.heading}


def kind_of(meta: dict[str, Any]) -> str:
    """The run kind run.json records (runs made before it was recorded: from the command)."""
    if meta.get("kind") in RUN_KINDS:
        return str(meta["kind"])
    return "paper" if str(meta.get("command", "")).startswith("mpcbench paper") else "run"


def render(out: Path, result: store.Run, history: Path | None = None, title: str | None = None) -> None:
    """Write report.md and report.html for a run."""
    from mpcbench.reports import html, markdown
    from mpcbench.reports.report import build_report

    prediction = result.tables.get(paper.PREDICTION_TABLE)
    claims = paper.claims_table(result.results, result.steps, prediction)
    claims = claims[claims.verdict != paper.NOT_RUN].reset_index(drop=True)
    placement = paper.placement_table(result.results)
    terminal, substeps = paper.terminal_table(result.results), paper.substeps_table(result.results)
    tables: dict[str, pd.DataFrame | None] = dict(result.tables) | {
        "results": result.results, "steps": result.steps, "claims": claims, "trend": _trend(history, result),
        "open_placement": placement if len(placement) else None,
        "open_terminal": terminal if not terminal.empty and terminal["terminal weight"].nunique() > 1 else None,
        "open_substeps": substeps if len(substeps) > 1 else None,
        "attribution": attribution.summary(result.results)}
    kind = kind_of(result.meta)
    doc = build_report(tables, result.meta, schema.report_columns(), title=title or TITLES[kind],
                       notes={"claims": paper.TOLERANCE_RULE, "open_terminal": paper.terminal_answer(terminal),
                              "open_substeps": paper.substeps_answer(substeps),
                              "open_placement": paper.placement_answer(placement)},
                       paper=kind == "paper")
    folder.record(out, [*markdown.write(doc, out / "report.md"), *html.write(doc, out / "report.html")])


def summary_table(results: pd.DataFrame, every: pd.DataFrame | None = None) -> str:
    """Per backend, a small plain table: episodes, each status that occurred, failed, median step time.

    Every episode is counted under exactly one status, so the columns add up to ``episodes``.
    ``every``: the totals of every episode when ``results`` holds a sample (the counts come
    from it; the median step time from the sample, and its header says so).
    """
    from mpcbench.reports.report import totals

    counts = (every if every is not None else totals([store.results_frame(results)])).set_index("backend")
    present = [str(s) for s in Status if str(s) in counts and counts[str(s)].sum() > 0]
    header = ["backend", "episodes", *present, "failed",
              "median step [ms]" + (f" ({len(results)}-episode sample)" if every is not None else "")]
    medians = results.groupby("solver").solve_time_median_s.median()
    rows = []
    for solver, c in counts.sort_index().iterrows():
        median = medians.get(solver, float("nan"))
        rows.append([str(solver), str(int(c.episodes)), *(str(int(c[s])) for s in present),
                     str(int(c.failed)), f"{median * 1e3:.3g}" if pd.notna(median) else "-"])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                       for i, (c, w) in enumerate(zip(r, widths, strict=True))) for r in [header, *rows]]
    return "\n".join(lines)


def agree(scenarios: list[Scenario], solvers: list[str], out: Path, per_scenario: int = 4,
          timeout: float = 300.0) -> pd.DataFrame:
    """The agreement study into ``out``: agreement.parquet, agreement.md and agreement.html.

    ``timeout``: seconds one backend's answers at one state may take (each runs in a child).
    """
    from mpcbench.bench.studies import agree as agreelib
    from mpcbench.reports import accuracy, html, markdown
    from mpcbench.reports.document import Document, Table
    from mpcbench.reports.report import header_table

    folder.check_writable(out)
    names = registry.resolve(solvers)
    t0 = time.perf_counter()
    with build_dir(out / folder.BUILD):
        table = agreelib.agreement(scenarios, names, per_scenario, timeout)
    out.mkdir(parents=True, exist_ok=True)
    store.write_table(out / f"{agreelib.TABLE}.parquet", table)
    doc = Document("mpcbench: agreement with the reference")
    meta = metalib.collect() | {"command": "mpcbench agree", "backends": registry.describe(names),
                                "wall_time_s": time.perf_counter() - t0}
    doc.add(Table("Run metadata", header_table(meta)), *accuracy.agreement_section(agreelib.summary(table), table))
    written = [out / f"{agreelib.TABLE}.parquet", *markdown.write(doc, out / "agreement.md"),
               *html.write(doc, out / "agreement.html")]
    folder.record(out, written)
    return table


def write_site(history: Path, site: Path) -> list[Path]:
    """The results site of a history database, written into ``site``; returns its pages, the index first.

    Each page is written atomically and listed in the folder's manifest; what an earlier site
    wrote and this one does not (pages of series no longer in the history, old screenshots) is
    removed, nothing else is.
    """
    from mpcbench.bench.judge import changes as changelib
    from mpcbench.reports import site as sitelib
    from mpcbench.reports.document import write_atomically

    df = changelib.series(historylib.trend(history))
    found = changelib.changes(df)
    envs = {tuple(str(k) for k in key): changelib.environment_changes(sub)
            for key, sub in df.groupby(changelib.SERIES, sort=True)}
    site.mkdir(parents=True, exist_ok=True)
    with folder.lock(site):
        (site / sitelib.SERIES_DIR).mkdir(exist_ok=True)
        pages = sitelib.pages(df, found, changelib.table(found), envs, history, site)
        written = [write_atomically(path, page) for path, page in pages.items()]
        folder.prune(site, written)  # pages of series gone, screenshots of the last site
        folder.record(site, written)
    return written
