"""Command line: mpcbench run | paper | report | compare | history | site | solvers | scenarios.

A thin argparse layer over the Python API (``bench/api.py``). Bad input ends with one line on
stderr naming the field and the value, exit status 2, and nothing written.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mpcbench.bench import api
from mpcbench.bench.define import grid as gridlib
from mpcbench.bench.define.generators import GeneratorError, Plan
from mpcbench.bench.define.scenarios import BUILTIN_SETS, Scenario, builtin
from mpcbench.bench.execute import certify as certifylib
from mpcbench.bench.execute import progress as progresslib
from mpcbench.bench.execute import runner
from mpcbench.bench.execute.jobs import expand, made
from mpcbench.bench.execute.pool import LocalPool
from mpcbench.bench.judge import compare as comparelib
from mpcbench.bench.judge import quality
from mpcbench.bench.record import folder, store
from mpcbench.bench.record import history as historylib
from mpcbench.bench.record import meta as metalib
from mpcbench.bench.record.status import Status
from mpcbench.solvers import registry
from mpcbench.solvers.base import SolverNotFound
from mpcbench.solvers.problem import ProblemError
from mpcbench.solvers.registry import PROFILES, WARM_STARTS

USER_ERRORS = (ProblemError, SolverNotFound, gridlib.GridError, store.RunError, comparelib.CompareError,
               historylib.HistoryError, runner.RunFolderError, folder.FolderError)
MAX_TIMEOUT_S = runner.MAX_TIMEOUT_S
DESCRIPTION = ("Reproducible solver comparisons for nonlinear MPC of non-holonomic robots. "
               "Bad input ends with one line and exit status 2.")


class UsageError(ValueError):
    """A command-line value that cannot be used."""


def _csv(flag: str, text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise UsageError(f"{flag} = {text!r}: expected one or more names, comma separated")
    return names


def _numbers(flag: str, text: str | None) -> list[float] | None:
    """A comma-separated list of numbers (a grid axis), or ``None``; each checked where it is used."""
    names = _csv(flag, text)
    if names is None:
        return None
    try:
        return [float(n) for n in names]
    except ValueError:
        raise UsageError(f"{flag} = {text!r}: expected numbers, comma separated") from None


def _out(text: str) -> Path:
    if not text.strip():
        raise UsageError(f"out = {text!r}: expected a folder (name the current one as '.')")
    return Path(text)


Resolver = Callable[[list[Plan]], list[Scenario]]


def _select(args: argparse.Namespace, resolve: Resolver | None = None
            ) -> tuple[gridlib.Sources, list[str] | None]:
    """The scenarios and backends the arguments name.

    ``resolve`` certifies a grid's pending generators; without it they give their first
    draws, uncertified.
    """
    _out(args.out)
    scenarios = gridlib.Sources()
    solvers = _csv("solvers", args.solvers)
    if args.max_episodes < 1:
        raise UsageError(f"max-episodes = {args.max_episodes}: must be at least 1")
    if args.grid:
        g = gridlib.load(Path(args.grid), args.max_episodes)
        if g.pending and resolve is not None:  # the backends are checked before certification's work
            registry.resolve(list(solvers if solvers is not None else g.solvers or []))
        pending = (resolve(g.pending) if resolve is not None else [s for p in g.pending for s in p.scenarios()]
                   ) if g.pending else []
        scenarios += g.with_certified(pending)
        solvers = solvers if solvers is not None else g.solvers
    for name in _csv("scenarios", args.scenarios) or []:
        scenarios += builtin(name)
    given = {"profile": _csv("profile", args.profile), "warm_start": _csv("warm-start", args.warm_start),
             "budget_ms": _numbers("budget-ms", getattr(args, "budget_ms", None)),
             "cpu_factor": _numbers("cpu-factor", getattr(args, "cpu_factor", None)),
             "on_overrun": _csv("on-overrun", getattr(args, "on_overrun", None))}
    axes = {key: names for key, names in given.items() if names}
    if axes and scenarios:
        scenarios = gridlib.vary(scenarios, axes)
    if not scenarios:
        raise UsageError("scenarios: none given (pass a GRID.toml or --scenarios NAME[,NAME])")
    return scenarios, solvers


def grid_source(args: argparse.Namespace) -> str | None:
    """A fingerprint of everything a run's episode ids come from, or ``None`` when it cannot be made.

    The grid file's bytes, the options that choose or vary the episodes, mpcbench's version
    and source files, and the installed plugins: equal fingerprints give the same grid, so a
    ``--resume`` of a sealed folder with the same one need not generate it again.
    """
    import hashlib
    import json
    from importlib import metadata

    import mpcbench
    from mpcbench.solvers import plugins

    h = hashlib.sha256()
    options = {k: getattr(args, k, None) for k in ("scenarios", "solvers", "profile", "warm_start", "scaling",
                                                    "max_episodes", "budget_ms", "cpu_factor", "on_overrun")}
    h.update(json.dumps([options, metalib.version()], sort_keys=True, default=str).encode())
    try:
        if args.grid:
            if not Path(args.grid).is_file():
                return None  # a pipe (``<(...)``) is read once, by the grid loader; no fingerprint
            h.update(Path(args.grid).read_bytes())
        for root, _, names in sorted(os.walk(Path(mpcbench.__file__).parent, followlinks=True)):
            for name in sorted(n for n in names if n.endswith(".py")):
                h.update(name.encode() + (Path(root) / name).read_bytes())
    except OSError:
        return None  # the run itself says what is wrong with the file
    for group in (plugins.MODEL_GROUP, plugins.BACKEND_GROUP):
        h.update(repr(sorted((ep.name, ep.value, ep.dist.version if ep.dist else "")
                             for ep in metadata.entry_points(group=group))).encode())
    return h.hexdigest()[:16]


def history_path(args: argparse.Namespace, out: Path | None = None) -> Path | None:
    """Where this command records its run: --history, $MPCBENCH_HISTORY, or beside the output folder."""
    if getattr(args, "no_history", False):
        return None
    given = getattr(args, "history", None) or os.environ.get("MPCBENCH_HISTORY")
    if given:
        return Path(given)
    return historylib.beside(out) if out is not None else historylib.DEFAULT_PATH


def cmd_run(args: argparse.Namespace) -> int:
    """Run a grid or built-in scenarios against backends."""
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"jobs = {args.jobs}: must be at least 1")
    if not 0 < args.episode_timeout <= MAX_TIMEOUT_S:  # also refuses nan
        raise UsageError(f"episode-timeout = {args.episode_timeout}: expected seconds in (0, {MAX_TIMEOUT_S:g}]")
    jobs = args.jobs or os.cpu_count() or 1
    _machine(args)
    if args.out.strip():
        _check_history(history_path(args, Path(args.out)))  # before any work (certification included)
    source = grid_source(args)
    if args.resume and not args.overwrite and args.out.strip():
        held = runner.complete(Path(args.out), source)
        if held is not None:  # the same grid file, options and code as the sealed run: nothing to generate
            print(f"nothing to do: all {held} episodes of this grid are already in {args.out}", file=sys.stderr)
            return 0
    records: list[certifylib.Certification] = []

    def resolve(plans: list[Plan]) -> list[Scenario]:
        """Certify in the worker pool (or read back what the run folder holds)."""
        pool = LocalPool(jobs, args.episode_timeout)
        try:
            with api.build_dir(None):
                held = None if args.overwrite else Path(args.out)  # --overwrite certifies again
                found, recs = certifylib.resolve(plans, held, pool.run, jobs, quiet=args.quiet)
        except GeneratorError as exc:
            raise UsageError(f"{args.grid}: {exc}") from None
        records.extend(recs)
        return found

    scenarios, solvers = _select(args, resolve)
    if solvers is not None:
        solvers = registry.resolve(solvers)
    if len(scenarios) * (len(solvers) if solvers is not None else 1) > args.max_episodes:
        raise UsageError(f"grid: {len(scenarios)} scenarios x {len(solvers or [1])} backends, more than "
                         f"--max-episodes {args.max_episodes}")
    out = Path(args.out)
    with folder.made_for(out):  # a refusal below leaves no folder it made behind
        specs = expand(scenarios, solvers, args.quality)
        if len(specs) > args.max_episodes:
            raise UsageError(f"grid: {len(specs)} episodes, more than --max-episodes {args.max_episodes}")
        for name in specs.solvers:
            registry.check_name(name)
        opts = runner.RunOptions(jobs=jobs, executor=args.executor,
                                 scheduler=args.scheduler, episode_timeout=args.episode_timeout,
                                 resume=args.resume, overwrite=args.overwrite, shared_dir=args.shared_dir,
                                 source=source)
        history = history_path(args, out)
        result = api.execute(specs, out, command=_command(), extra_studies=("scaling",) if args.scaling else (),
                             history=history, opts=opts, quiet=args.quiet, progress=_progress(args),
                             certified=records)
    if result is not None:
        _finish(args, result, out, history)
    return 0


def _progress(args: argparse.Namespace) -> str:
    return progresslib.choose(args.quiet, args.verbose, sys.stderr)


def _finish(args: argparse.Namespace, result: store.Run, out: Path, history: Path | None) -> None:
    if not args.quiet:
        print(api.summary_table(result.results, result.tables.get("totals")), file=sys.stderr)
    where = f"; history {history}" if history is not None and result.meta.get("history_run") else ""
    print(f"wrote {out / 'report.html'} ({result.meta['wall_time_s']:.1f} s{where})")


def _command() -> str:
    return "mpcbench " + shlex.join(sys.argv[1:])


def _check_history(path: Path | None) -> None:
    if path is not None:
        historylib.check(path)


def cmd_paper(args: argparse.Namespace) -> int:
    """Run the paper and reference scenarios and write the reproduction report."""
    out = _out(args.out)
    _machine(args)
    history = history_path(args, out)
    _check_history(history)
    result = api.reproduce(out, overwrite=args.overwrite, command=_command(), history=history,
                           quiet=args.quiet, progress=_progress(args))
    if result is not None:
        _finish(args, result, out, history)
    return 0


def cmd_agree(args: argparse.Namespace) -> int:
    """The agreement study: every backend against the reference on sampled states."""
    out = _out(args.out)
    args.max_episodes, args.profile, args.warm_start = gridlib.MAX_EPISODES, None, None
    scenarios, solvers = _select(args)
    from mpcbench.bench.studies.agree import MAX_STATES

    if not 1 <= args.states <= MAX_STATES:
        raise UsageError(f"states = {args.states}: expected 1 to {MAX_STATES} per scenario")
    if not 0 < args.timeout <= MAX_TIMEOUT_S:  # also refuses nan
        raise UsageError(f"timeout = {args.timeout}: expected seconds in (0, {MAX_TIMEOUT_S:g}]")
    table = api.agree([made(s) for s in scenarios], solvers or ["all"], out, args.states, args.timeout)
    print(f"wrote {out / 'agreement.html'} ({len(table)} answers, {int(table.flagged.sum())} flagged)")
    return 0


def _browser_ready(args: argparse.Namespace) -> None:
    """With --check, the browser must be there before anything is written."""
    if args.check:
        from mpcbench.reports import browser

        try:
            browser.available(args.chromium)
        except browser.BrowserMissing as exc:
            raise UsageError(f"--check: {exc}") from None


def _check_pages(args: argparse.Namespace, out: Path, pages: list[Path]) -> int:
    """--check: open ``pages`` in headless Chromium, keep the screenshots in ``out``'s manifest; 1 if one fails."""
    if not args.check:
        return 0
    from mpcbench.reports import browser

    try:
        outcomes = browser.run(pages, args.chromium)
    except browser.BrowserMissing as exc:
        raise UsageError(f"--check: {exc}") from None
    folder.record(out, [o.screenshot for o in outcomes if o.screenshot])
    print(browser.summary(outcomes))
    return 1 if any(o.failures for o in outcomes) else 0


def cmd_report(args: argparse.Namespace) -> int:
    """Re-render the reports of a stored run."""
    out = Path(args.run)
    _browser_ready(args)  # before the report is rewritten
    api.render(out, api.load(out, api.STEP_SAMPLE, api.RESULT_SAMPLE), history_path(args, out))
    print(f"wrote {out / 'report.html'}")
    return _check_pages(args, out, [out / "report.html"])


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
    from mpcbench.reports import compare as report_compare
    from mpcbench.reports import html, markdown

    tol = comparelib.Tolerances(time=_fraction(args.time_tolerance))
    if args.out is not None:
        if not args.out.strip():
            raise UsageError("out = '': expected a folder")
        folder.check_writable(Path(args.out))
    base, new = store.load_run(Path(args.base)), store.load_run(Path(args.new))
    result = comparelib.compare(base, new, tol, fail_on_speed=not args.no_fail_on_speed, match=args.match)
    lines = comparelib.verdict_lines(result)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        doc = report_compare.build_compare(result, base.meta, new.meta, tol.time, lines)
        folder.record(out, [*markdown.write(doc, out / "compare.md"), *html.write(doc, out / "compare.html")])
    print("\n".join(lines))
    return 1 if result.failed else 0


def _history_db(args: argparse.Namespace) -> Path:
    """The database ``history`` and ``site`` read: --db, else the one beside --out, else the default."""
    if args.db and args.out:
        raise UsageError(f"{args.command}: give --db PATH or --out DIR, not both")
    if args.db:
        path = Path(args.db)
    elif args.out:  # where `mpcbench run --out DIR` records: beside DIR
        path = history_path(args, Path(args.out)) or historylib.beside(Path(args.out))
    else:
        path = history_path(args) or historylib.DEFAULT_PATH
    if not path.exists() and not args.db:
        raise UsageError(f"history = '{path}': no such database; a run records beside its output folder "
                         "(--out runs/fig7 records in runs/history.sqlite): pass --out DIR or --db PATH")
    return path


def cmd_history(args: argparse.Namespace) -> int:
    """Print the recorded trend of summaries, or (--changes) the change points of every series."""
    if args.json and not args.changes:
        raise UsageError("json: only with --changes")
    df = historylib.trend(_history_db(args), args.scenario, args.solver)
    if args.changes:
        from mpcbench.bench.judge import changes

        df = changes.series(df)
        found = changes.changes(df)
        if args.json:
            print(json.dumps(changes.as_json(found), indent=1))
        elif found.empty:
            print(f"no change found in {df.groupby(changes.SERIES).ngroups} series")
        else:
            print(changes.table(found).to_string(index=False))
        return 0
    if df.empty:
        print("no recorded runs match")
        return 0
    df["median_ms"] = df.solve_time_median_s * 1e3
    cols = ["date", "commit", "machine", "scenario", "variant", "solver", "status", "steps", "final_error",
            "median_ms"]
    print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return 0


def cmd_site(args: argparse.Namespace) -> int:
    """Write the results site of a history database (and check it in a browser with --check)."""
    path = _history_db(args)
    if not args.site.strip():
        raise UsageError(f"site = {args.site!r}: expected a folder")
    site = Path(args.site)
    folder.check_writable(site, "site")
    _browser_ready(args)
    pages = api.write_site(path, site)
    print(f"wrote {site / 'index.html'} ({len(pages) - 1} series pages)")
    return _check_pages(args, site, pages)


def cmd_solvers(_args: argparse.Namespace) -> int:
    """List every backend with its availability."""
    for name, spec in (registry.REGISTRY | registry.INSTRUMENTS).items():
        missing = registry.missing_modules(name)
        state = "available" if not missing else f"missing {', '.join(missing)}: {registry.install_hint(name)}"
        from mpcbench.solvers.plugins import FOUND

        plugin = f" (plugin {FOUND[name]})" if name in FOUND else ""
        print(f"{name:28s} {state:12s}  {spec.description}{plugin}")
    return 0


def cmd_scenarios(_args: argparse.Namespace) -> int:
    """List the models, the built-in scenario sets and the generators with their parameters."""
    from mpcbench.solvers.models import MODELS

    print("models (model = NAME; model_params = {...}):")
    for m in MODELS.values():
        params = ", ".join(f"{k}={v:g}" for k, v in m.params)
        print(f"  {m.name:13s} states ({', '.join(m.states)}), controls ({', '.join(m.controls)})"
              f"{'; ' + params if params else ''}; plant {'exact' if m.exact_flow else 'cvodes'}: "
              f"{m.description}")
    for set_name, scenarios in BUILTIN_SETS.items():
        print(f"set {set_name}:")
        for s in scenarios:
            p = s.problem
            goal = [round(v, 4) + 0.0 for v in p.goal[:6]] + (["..."] if len(p.goal) > 6 else [])  # + 0.0: no -0.0
            print(f"  {s.label:26s} {p.model:12s} N={p.horizon:<3d} {p.integrator:5s} goal={goal} "
                  f"obstacles={len(p.obstacles)} solvers={','.join(s.solvers)}  {s.description}")
    from mpcbench.bench.define import generators

    print("generators ([[generator]] tables in a grid file, kind = NAME):")
    for kind in generators.BUILDERS:
        print(f"  {kind}")
        for name, param in generators.parameters(kind).items():
            print(f"    {name:13s} {param.default!s:24s} {param.help}")
    return 0


def _history_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--history", help="record the run in this SQLite file (default: $MPCBENCH_HISTORY, else "
                                     f"{historylib.FILE_NAME} beside the output folder)")
    p.add_argument("--no-history", action="store_true", help="do not record the run")
    p.add_argument("--machine", help=f"a name for this machine (default: ${metalib.MACHINE_ENV}, else its CPU "
                                     "and cores): the history keeps each machine's series apart")


def _machine(args: argparse.Namespace) -> None:
    """The machine's name, checked, where the run's metadata reads it ($MPCBENCH_MACHINE; workers inherit it)."""
    name = args.machine if args.machine is not None else os.environ.get(metalib.MACHINE_ENV)
    if name is None:
        return
    try:
        os.environ[metalib.MACHINE_ENV] = metalib.check_machine_name(name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows every default."""


def _sub(sub: Any, name: str, text: str) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(name, help=text, description=text, formatter_class=_Help)
    return p


def _progress_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true",
                   help="no progress output at all (errors, warnings and the final line still print)")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="one progress line per finished episode (default on a terminal: a bar; in a log: "
                        "a line every 10%% or 30 s)")


def parser() -> argparse.ArgumentParser:
    """The argument parser of ``mpcbench``."""
    ap = argparse.ArgumentParser(prog="mpcbench", formatter_class=_Help, description=DESCRIPTION)
    ap.add_argument("--version", action="version", version=f"mpcbench {metalib.version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _run_parser(sub)
    pap = _sub(sub, "paper", "reproduce the paper: its scenarios and its reference's, and the report")
    pap.add_argument("--out", default="runs/paper", help="output folder: new, empty or mpcbench's own")
    pap.add_argument("--overwrite", action="store_true",
                     help="replace a run already in --out (removes only what mpcbench wrote)")
    _progress_flags(pap)
    _history_flags(pap)
    pap.set_defaults(func=cmd_paper)
    _reading_parsers(sub)
    _sub(sub, "solvers", "list every backend, whether it is installed, and how to install it").set_defaults(
        func=cmd_solvers)
    _sub(sub, "scenarios", "list the built-in scenario sets and the generators with their parameters"
         ).set_defaults(func=cmd_scenarios)
    return ap


def _run_parser(sub: Any) -> None:
    """``mpcbench run``."""
    run = _sub(sub, "run", "run scenarios x backends in closed loop into a folder, with its report")
    run.add_argument("grid", nargs="?", help="a TOML grid file (see examples/custom.toml)")
    run.add_argument("--scenarios", help="built-in scenarios or sets, comma separated (mpcbench scenarios)")
    run.add_argument("--solvers", help="backends, comma separated, or 'all' (default: each scenario's own)")
    run.add_argument("--out", required=True, help="output folder: new, empty or mpcbench's own")
    run.add_argument("--overwrite", action="store_true",
                     help="replace a run already in --out (removes only what mpcbench wrote)")
    run.add_argument("--resume", action="store_true", help="run only the episodes --out does not hold yet")
    run.add_argument("--jobs", type=int, help="episodes in parallel on this machine (default: all cores)")
    run.add_argument("--executor", choices=["local", "dask"], default="local",
                     help="where episodes run: worker processes here, or a Dask cluster")
    run.add_argument("--scheduler", help="Dask scheduler address (tcp://HOST:PORT), with --executor dask")
    run.add_argument("--shared-dir", help="with --executor dask: the path at which the workers see --out (a "
                                          "shared file system); they store the episodes there themselves")
    run.add_argument("--episode-timeout", type=float, default=300.0,
                     help=f"wall-clock limit of one episode [s]; beyond it the episode is '{Status.TIMEOUT}'")
    run.add_argument("--max-episodes", type=int, default=gridlib.MAX_EPISODES, help="refuse a larger grid")
    run.add_argument("--profile", help="tolerance profiles as a grid axis, comma separated: "
                                       f"{', '.join(PROFILES)} (default: each scenario's, 'default')")
    run.add_argument("--warm-start", help="warm-start policies as a grid axis, comma separated: "
                                          f"{', '.join(WARM_STARTS)} (default: each scenario's, 'shifted')")
    run.add_argument("--budget-ms", help="compute budgets of a step [ms] as a grid axis, comma separated: an "
                                         "answer later than its budget is not applied (default: none)")
    run.add_argument("--cpu-factor", help="step times x this before the budget is applied, as a grid axis: "
                                          "a model of a computer that many times slower (default 1)")
    run.add_argument("--on-overrun", help="what a step that missed its budget applies, as a grid axis: "
                                          "previous-plan (default), hold, iterate")
    run.add_argument("--quality", choices=quality.MODES, default="sample",
                     help="measure each plan on the exact NLP against a reference solve: every step, step 0 "
                          "and an eighth of the others (picked by the episode's configuration and step), or "
                          "not at all (off the clock either way)")
    run.add_argument("--scaling", action="store_true",
                     help="also measure per-step time against N (10..200) for every backend")
    _progress_flags(run)
    _history_flags(run)
    run.set_defaults(func=cmd_run)


def _reading_parsers(sub: Any) -> None:
    """``agree``, ``report``, ``compare`` and ``history``."""
    agr = _sub(sub, "agree", "every backend against the reference on sampled states, cold and warm")
    agr.add_argument("grid", nargs="?", help="a TOML grid file")
    agr.add_argument("--scenarios", help="built-in scenarios or sets, comma separated")
    agr.add_argument("--solvers", help="backends, comma separated, or 'all' (default: all installed)")
    agr.add_argument("--states", type=int, default=4,
                     help="states per scenario: its start, then states of a recorded closed loop")
    agr.add_argument("--out", required=True, help="output folder: new, empty or mpcbench's own")
    agr.add_argument("--timeout", type=float, default=300.0,
                     help="seconds one backend's answers at one state may take (each runs isolated)")
    agr.set_defaults(func=cmd_agree)
    rep = _sub(sub, "report", "re-render report.md and report.html of a stored run")
    rep.add_argument("run", help="a run folder")
    rep.add_argument("--history", help="history database for the trend plots (default: the run's, beside it)")
    rep.add_argument("--check", action="store_true",
                     help="then open report.html in headless Chromium at 1400x900 and check it (no sideways "
                          "scroll, images at >= half size, text >= 9 px, no network); screenshots go to "
                          "RUN/screenshots/; exit 1 if a check fails")
    rep.add_argument("--chromium", help="the Chromium executable for --check (default: $CHROMIUM, else on PATH)")
    rep.set_defaults(func=cmd_report)
    cmp = _sub(sub, "compare", "compare two runs: quality regressions, speed ratios, a verdict (exit 1 if worse)")
    cmp.add_argument("base", help="the baseline run folder")
    cmp.add_argument("new", help="the run folder to check")
    cmp.add_argument("--time-tolerance", default="10%", help="slowdown allowed beyond noise")
    cmp.add_argument("--no-fail-on-speed", action="store_true",
                     help="report slowdowns but fail only on quality (for CI machines that differ)")
    cmp.add_argument("--out", help="write compare.md and compare.html into this folder")
    cmp.add_argument("--match", choices=comparelib.MATCHES, default="auto",
                     help="how episodes are paired: label (scenario, variant, backend), config (the "
                          "configuration alone, so renamed scenarios pair), or auto (by configuration and "
                          "version-free hash, then label, then configuration without names)")
    cmp.set_defaults(func=cmd_compare)
    his = _sub(sub, "history", "print the trend of recorded runs (read-only)")
    his.add_argument("--scenario", help="only this scenario")
    his.add_argument("--solver", help="only this backend")
    his.add_argument("--db", help=f"history database (default: $MPCBENCH_HISTORY, else {historylib.DEFAULT_PATH})")
    his.add_argument("--out", help="the history that runs into DIR recorded (the one beside DIR, as `run` writes)")
    his.add_argument("--changes", action="store_true",
                     help="list the change points of each series (scenario, variant, backend, machine) and metric")
    his.add_argument("--json", action="store_true", help="with --changes: print them as a JSON list of objects")
    his.set_defaults(func=cmd_history)
    sit = _sub(sub, "site", "write a static results site of the history: an index of every series, a page each")
    sit.add_argument("site", nargs="?", default="runs/site", help="its folder: new, empty or mpcbench's own")
    sit.add_argument("--db", help=f"history database (default: $MPCBENCH_HISTORY, else {historylib.DEFAULT_PATH})")
    sit.add_argument("--out", help="the history that runs into DIR recorded (the one beside DIR)")
    sit.add_argument("--check", action="store_true", help="open every page in headless Chromium and check it "
                                                          "(as `report --check`); exit 1 if a check fails")
    sit.add_argument("--chromium", help="Chromium executable for --check (default: $CHROMIUM or chromium on PATH)")
    sit.set_defaults(func=cmd_site)



def _terminate(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a run like Ctrl-C: finished episodes kept, resumable


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mpcbench`` console script."""
    args = parser().parse_args(argv)
    from mpcbench.solvers import plugins

    plugins.load()
    for line in dict.fromkeys(plugins.ERRORS):  # a broken plugin: one line each, and carry on
        print(f"mpcbench: warning: {line}", file=sys.stderr)
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        code: int = args.func(args)
        return code
    except (*USER_ERRORS, UsageError) as exc:
        print(f"mpcbench: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a folder or file the system refuses: full disk, permissions, loops
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"mpcbench: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mpcbench: interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
