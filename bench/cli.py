"""Command line: mpcbench run | paper | report | solvers | scenarios.

Bad input ends with one line on stderr naming the field and the value, exit status 2,
and nothing written.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sqlite3
import sys
import time
from pathlib import Path
from typing import Any

from bench import compare as comparelib
from bench import grid as gridlib
from bench import history as historylib
from bench import meta as metalib
from bench import paper, runner, speed, store
from bench.runner import EpisodeSpec, expand
from bench.scenarios import BUILTIN_SETS, Scenario, builtin
from solvers import registry
from solvers.base import ProblemError, SolverNotFound

USER_ERRORS = (ProblemError, SolverNotFound, gridlib.GridError, store.RunError, comparelib.CompareError,
               historylib.HistoryError, runner.RunFolderError)


class UsageError(ValueError):
    """A command-line value that cannot be used."""


def _csv(text: str | None) -> list[str] | None:
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


def _select(args: argparse.Namespace) -> tuple[list[Scenario], list[str] | None]:
    scenarios: list[Scenario] = []
    solvers = _csv(args.solvers)
    if args.grid:
        g = gridlib.load(Path(args.grid))
        scenarios += g.scenarios
        solvers = solvers if solvers is not None else g.solvers
    for name in _csv(args.scenarios) or []:
        scenarios += builtin(name)
    if not scenarios:
        raise UsageError("scenarios: none given (pass a GRID.toml or --scenarios NAME[,NAME])")
    return scenarios, solvers


def history_path(args: argparse.Namespace) -> Path | None:
    """Where this command records its run: --history, $MPCBENCH_HISTORY, or the default."""
    if getattr(args, "no_history", False):
        return None
    given = getattr(args, "history", None) or os.environ.get("MPCBENCH_HISTORY")
    return Path(given) if given else historylib.DEFAULT_PATH


def execute(specs: list[EpisodeSpec], out: Path, command: str, quiet: bool = False,
            with_prediction: bool = False, scaling: bool = False, history: Path | None = None,
            opts: runner.RunOptions | None = None) -> store.Run | None:
    """Run ``specs`` into ``out`` (isolated, incremental, resumable), then write the run and its report.

    Returns ``None`` when ``--resume`` finds the grid already complete (nothing is done).
    """
    opts = opts or runner.RunOptions()
    todo = runner.prepare(out, specs, opts)  # raises before anything is written
    if opts.resume and not todo and (out / store.RESULTS).is_file():
        print(f"nothing to do: all {len(specs)} episodes of this grid are already in {out}", file=sys.stderr)
        return None
    t0 = time.perf_counter()
    interrupted = False
    try:
        runner.run_grid(specs, todo, out, opts, quiet)
    except KeyboardInterrupt:
        interrupted = True
    tables = {}
    if not interrupted and (with_prediction or any(s.scenario.name == "euler-vs-rk4" for s in specs)):
        tables[paper.PREDICTION_TABLE] = paper.prediction_error_study()
    if not interrupted and scaling:
        solvers = list(dict.fromkeys(s.solver for s in specs))
        say = None if quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
        tables[speed.SCALING_TABLE] = speed.scaling_study(solvers, progress=say)
    configs = {s.scenario.label: s.scenario.config() | {
        "description": s.scenario.description, "figure": s.scenario.figure,
        "assumptions": list(s.scenario.assumptions)} for s in specs}
    meta = metalib.collect() | {
        "command": command,
        "solvers": sorted({s.solver for s in specs}),
        "scenarios": configs,
        "episodes": len(specs),
        "executor": opts.executor,
        "jobs": opts.jobs,
        "wall_time_s": time.perf_counter() - t0,
    }
    run = store.consolidate(out, [s.id for s in specs], meta, tables)
    if interrupted:
        print(f"interrupted: {len(run.results)} of {len(specs)} episodes are stored in {out}; "
              "finish with --resume", file=sys.stderr)
        raise KeyboardInterrupt
    if history is not None:
        try:
            run_id = historylib.record(history, run.results, run.meta)
            if not quiet:
                print(f"recorded run {run_id} in {history}", file=sys.stderr)
        except (OSError, historylib.HistoryError, sqlite3.Error) as exc:  # the run itself is safe
            print(f"mpcbench: warning: history not recorded ({exc})", file=sys.stderr)
    render(out, store.load_run(out, _report_columns(out, len(specs))), history)
    if not quiet:
        print(summary_table(run.results), file=sys.stderr)
    return run


def _report_columns(out: Path, episodes: int) -> list[str] | None:
    """The step columns a report needs; large grids leave the predicted horizons out."""
    if episodes <= 200:
        return None
    import pyarrow.parquet as pq

    return [c for c in pq.read_schema(out / store.STEPS).names if not c.startswith("pred_")]


def summary_table(results: Any) -> str:
    """Per backend: episodes, converged, failed, median step time."""
    failed = results.status.isin(["crashed", "timeout", "solver_failed"])
    table = results.assign(failed=failed, median_ms=results.solve_time_median_s * 1e3).groupby("solver").agg(
        episodes=("episode_id", "size"), converged=("converged", "sum"), failed=("failed", "sum"),
        median_step_ms=("median_ms", "median"))
    return table.to_string(float_format=lambda v: f"{v:.3g}")


def _trend(history: Path | None, run: store.Run) -> Any:
    """History rows of this run's (scenario, solver) pairs, when at least two runs hold them."""
    if history is None or not history.is_file():
        return None
    try:
        df = historylib.trend(history)
    except (historylib.HistoryError, sqlite3.Error, ValueError):
        return None
    keys = set(zip(run.results.scenario, run.results.solver, strict=True))
    df = df[[k in keys for k in zip(df.scenario, df.solver, strict=True)]]
    return df if df.run_id.nunique() >= 2 else None


def render(out: Path, run: store.Run, history: Path | None = None) -> None:
    """Write report.md and report.html for a stored run."""
    from reports import html, markdown
    from reports.report import build

    prediction = run.tables.get(paper.PREDICTION_TABLE)
    claims = paper.claims_table(run.results, run.steps, prediction)
    claims = claims[claims.verdict != paper.NOT_RUN].reset_index(drop=True)
    is_paper = str(run.meta.get("command", "")).startswith("mpcbench paper")
    doc = build(run.results, run.steps, run.meta, claims, prediction,
                title="mpcbench: paper reproduction" if is_paper else "mpcbench report",
                scaling=run.tables.get(speed.SCALING_TABLE), trend=_trend(history, run))
    markdown.write(doc, out / "report.md")
    html.write(doc, out / "report.html")


def cmd_run(args: argparse.Namespace) -> int:
    """Run a grid or built-in scenarios against backends."""
    scenarios, solvers = _select(args)
    if solvers is not None:
        solvers = registry.resolve(solvers)
    specs = expand(scenarios, solvers)
    for s in specs:
        registry.check_name(s.solver)
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"jobs = {args.jobs}: must be at least 1")
    if args.episode_timeout <= 0:
        raise UsageError(f"episode-timeout = {args.episode_timeout}: must be positive")
    opts = runner.RunOptions(jobs=args.jobs or os.cpu_count() or 1, executor=args.executor,
                             scheduler=args.scheduler, episode_timeout=args.episode_timeout,
                             resume=args.resume, overwrite=args.overwrite)
    out = Path(args.out)
    if execute(specs, out, "mpcbench " + shlex.join(sys.argv[1:]), args.quiet, scaling=args.scaling,
               history=history_path(args), opts=opts) is not None:
        print(f"wrote {out / 'report.html'}")
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    """Run the paper and reference scenarios and write the reproduction report."""
    out = Path(args.out)
    scenarios = BUILTIN_SETS["paper"] + BUILTIN_SETS["mehrez"]
    # One job: the paper's timings are measured with the machine otherwise idle.
    opts = runner.RunOptions(jobs=1, overwrite=args.overwrite)
    run = execute(expand(scenarios, None), out, "mpcbench " + shlex.join(sys.argv[1:]),
                  args.quiet, with_prediction=True, history=history_path(args), opts=opts)
    if run is not None:
        print(f"wrote {out / 'report.html'} ({run.meta['wall_time_s']:.1f} s)")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Re-render the reports of a stored run."""
    out = Path(args.run)
    meta_file = out / store.META
    episodes = int(json.loads(meta_file.read_text()).get("episodes", 0)) if meta_file.is_file() else 0
    columns = _report_columns(out, episodes) if (out / store.STEPS).is_file() else None
    render(out, store.load_run(out, columns), history_path(args))
    print(f"wrote {out / 'report.html'}")
    return 0


def _fraction(text: str) -> float:
    value = text.strip()
    try:
        out = float(value[:-1]) / 100 if value.endswith("%") else float(value)
    except ValueError:
        raise UsageError(f"time-tolerance = {text!r}: expected a fraction or a percentage") from None
    if not 0 <= out < 10:
        raise UsageError(f"time-tolerance = {text!r}: expected a value between 0 and 1000%")
    return out


def cmd_compare(args: argparse.Namespace) -> int:
    """Compare two runs; exit 1 when something regressed."""
    from reports import compare as report_compare
    from reports import html, markdown

    tol = comparelib.Tolerances(time=_fraction(args.time_tolerance))
    base, new = store.load_run(Path(args.base)), store.load_run(Path(args.new))
    result = comparelib.compare(base, new, tol, fail_on_speed=not args.no_fail_on_speed)
    lines = comparelib.verdict_lines(result)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        doc = report_compare.build(result, base.meta, new.meta, tol.time, lines)
        markdown.write(doc, out / "compare.md")
        html.write(doc, out / "compare.html")
    print("\n".join(lines))
    return 1 if result.failed else 0


def cmd_history(args: argparse.Namespace) -> int:
    """Print the recorded trend of summaries."""
    path = Path(args.db) if args.db else (history_path(args) or historylib.DEFAULT_PATH)
    df = historylib.trend(path, args.scenario, args.solver)
    if df.empty:
        print("no recorded runs match")
        return 0
    df["median_ms"] = df.solve_time_median_s * 1e3
    cols = ["date", "commit", "scenario", "variant", "solver", "status", "steps", "final_error", "median_ms"]
    print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return 0


def cmd_solvers(_args: argparse.Namespace) -> int:
    """List every backend with its availability."""
    for name, spec in registry.REGISTRY.items():
        missing = registry.missing_modules(name)
        state = "available" if not missing else (
            f"missing {', '.join(missing)}: pip install 'mpcbench[{spec.extra}]'" if spec.extra
            else f"missing {', '.join(missing)}")
        print(f"{name:28s} {state:12s}  {spec.description}")
    return 0


def cmd_scenarios(_args: argparse.Namespace) -> int:
    """List the built-in scenario sets and the generators with their parameters."""
    for set_name, scenarios in BUILTIN_SETS.items():
        print(f"set {set_name}:")
        for s in scenarios:
            p = s.problem
            print(f"  {s.label:26s} N={p.horizon:<3d} {p.integrator:5s} goal={list(p.goal)} "
                  f"obstacles={len(p.obstacles)} solvers={','.join(s.solvers)}  {s.description}")
    from bench import generators

    print("generators ([[generator]] tables in a grid file, kind = NAME):")
    for kind in generators.BUILDERS:
        print(f"  {kind}")
        for name, param in generators.parameters(kind).items():
            print(f"    {name:13s} {param.default!s:24s} {param.help}")
    return 0


def _history_flags(p: argparse.ArgumentParser) -> None:
    default = f"$MPCBENCH_HISTORY or {historylib.DEFAULT_PATH}"
    p.add_argument("--history", help=f"record the run here (default {default})")
    p.add_argument("--no-history", action="store_true", help="do not record the run")


def parser() -> argparse.ArgumentParser:
    """The argument parser of ``mpcbench``."""
    ap = argparse.ArgumentParser(prog="mpcbench", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run scenarios x backends in closed loop")
    run.add_argument("grid", nargs="?", help="a TOML grid file")
    run.add_argument("--scenarios", help="built-in scenarios or sets, comma separated")
    run.add_argument("--solvers", help="backends, comma separated, or 'all'")
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    run.add_argument("--quiet", action="store_true", help="no per-episode progress lines")
    run.add_argument("--jobs", type=int, help="episodes in parallel on this machine (default: all cores)")
    run.add_argument("--executor", choices=["local", "dask"], default="local")
    run.add_argument("--scheduler", help="Dask scheduler address, with --executor dask")
    run.add_argument("--episode-timeout", type=float, default=300.0,
                     help="wall-clock limit of one episode [s]; beyond it the episode is 'timeout'")
    run.add_argument("--resume", action="store_true", help="run only the episodes --out does not hold yet")
    run.add_argument("--scaling", action="store_true",
                     help="also measure per-step time against N (10..200) for every backend")
    _history_flags(run)
    run.set_defaults(func=cmd_run)
    pap = sub.add_parser("paper", help="reproduce the paper: its scenarios and the reference's")
    pap.add_argument("--out", default="runs/paper")
    pap.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    pap.add_argument("--quiet", action="store_true")
    _history_flags(pap)
    pap.set_defaults(func=cmd_paper)
    rep = sub.add_parser("report", help="re-render report.md and report.html of a stored run")
    rep.add_argument("run", help="a run folder")
    rep.add_argument("--history", help="history database for the trend plots")
    rep.set_defaults(func=cmd_report)
    cmp = sub.add_parser("compare", help="compare two runs: regressions, speed, verdict")
    cmp.add_argument("base", help="the baseline run folder")
    cmp.add_argument("new", help="the run folder to check")
    cmp.add_argument("--time-tolerance", default="10%", help="slowdown allowed beyond noise (default 10%%)")
    cmp.add_argument("--no-fail-on-speed", action="store_true",
                     help="report slowdowns but fail only on quality (for CI machines that differ)")
    cmp.add_argument("--out", help="write compare.md and compare.html here")
    cmp.set_defaults(func=cmd_compare)
    his = sub.add_parser("history", help="print the trend of recorded runs")
    his.add_argument("--scenario")
    his.add_argument("--solver")
    his.add_argument("--db", help=f"history database (default $MPCBENCH_HISTORY or {historylib.DEFAULT_PATH})")
    his.set_defaults(func=cmd_history)
    sub.add_parser("solvers", help="list backends and whether they are installed").set_defaults(
        func=cmd_solvers)
    sub.add_parser("scenarios", help="list the built-in scenarios").set_defaults(func=cmd_scenarios)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mpcbench`` console script."""
    args = parser().parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except (*USER_ERRORS, UsageError) as exc:
        print(f"mpcbench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mpcbench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
