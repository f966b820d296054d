"""Build the run report (and the paper reproduction report) as a Document."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from functools import partial
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.reports import accuracy, plots, realtime, speed
from mpcbench.reports.document import (
    Block,
    Bullets,
    Contents,
    Details,
    Document,
    Figure,
    Heading,
    Table,
    Text,
    plural,
)


def header_table(meta: dict[str, Any]) -> pd.DataFrame:
    """Run metadata as a two-column table: version, commit, date, machine, command."""
    git = meta.get("git", {})
    commit = git.get("commit") or "none: not run from mpcbench's own checkout"
    if git.get("dirty"):
        commit += " (dirty tree)"
    machine = meta.get("machine", {})
    rows = [
        ("mpcbench", meta.get("mpcbench_version", "?")),
        ("git commit", commit),
        ("installed as", git.get("install", "?")),
        ("date (UTC)", meta.get("date", "?")),
        ("CPU", f"{machine.get('cpu', '?')} ({machine.get('cores', '?')} cores)"),
        ("platform", machine.get("platform", "?")),
        ("Python", machine.get("python", "?")),
        ("command", meta.get("command", "")),
    ]
    cond = meta.get("conditions")
    if isinstance(cond, dict):  # what else the machine was doing as the run began
        rows.append(("at the start", f"load average {cond.get('load_1min', '?')}, "
                     f"{cond.get('busy_processes', '?')} other busy processes, "
                     f"CPU governor {cond.get('governor', '?')}"
                     + (f"; timings may be doubtful: {'; '.join(map(str, cond['doubts']))}"
                        if isinstance(cond.get("doubts"), list) and cond["doubts"] else "")))
    if isinstance(meta.get("wall_time_s"), (int, float)):  # what was not measured is left out, not shown as nan
        rows.append(("run wall time [s]", f"{meta['wall_time_s']:.1f}"))
    return pd.DataFrame(rows, columns=["field", "value"])


def package_table(meta: dict[str, Any]) -> pd.DataFrame:
    """The versions of the packages the run used."""
    return pd.DataFrame(sorted(meta.get("packages", {}).items()), columns=["package", "version"])


MAX_EPISODE_ROWS = 300
IDENTITY = ("scenario", "variant", "solver", "horizon", "integrator", "profile", "warm_start")
TIME_COLUMNS = ("build_time_s", "first_solve_time_s", "solve_time_median_s", "solve_time_p95_s",
                "solver_iterations_mean", "solver_failures", "deadline_misses")


def episode_tables(results: pd.DataFrame, columns: dict[str, tuple[str, str, str]]) -> tuple[list[Table], str]:
    """The episodes as two tables (outcomes; times), and a line naming what all of them share.

    Seconds are shown in ms, rates in %; identity columns that hold one value for every
    episode (a single profile, say) are named in the line instead of repeated in each row.
    """
    shown = results.head(MAX_EPISODE_ROWS)
    same = [c for c in IDENTITY if c in shown and c not in ("scenario", "solver") and shown[c].nunique() <= 1]
    shared = ", ".join(f"{columns.get(c, (c, '', ''))[0]} {shown[c].iloc[0]}" for c in same
                       if len(shown) and str(shown[c].iloc[0]))
    ident = [c for c in IDENTITY if c in shown and c in columns and c not in same]

    def table(title: str, names: list[str]) -> Table:
        frame, formats = pd.DataFrame(index=shown.index), {}
        for name in [*ident, *names]:
            label, unit, fmt = columns[name]
            values = shown[name]
            if pd.api.types.is_integer_dtype(values):  # -1: the schema's "not measured" (a crash)
                values = values.astype("float64").where(values != -1)
            if unit == "s":
                label, values, fmt = f"{label} [ms]", values * 1e3, "sig3"
            elif name == "success_rate":
                label, values, fmt = f"{label} [%]", values * 100.0, ".0f"
            elif unit:
                label = f"{label} [{unit}]"
            frame[label] = values
            if fmt:
                formats[label] = fmt
        return Table(title, frame.reset_index(drop=True), formats=formats)

    rest = [c for c in columns if c in shown and c not in IDENTITY]
    outcome = [c for c in rest if c not in TIME_COLUMNS]
    times = [c for c in rest if c in TIME_COLUMNS]
    cut = "" if len(results) <= MAX_EPISODE_ROWS else (
        f" (the first {MAX_EPISODE_ROWS} of {len(results)}; all are in results.parquet)")
    out = [table(f"Episode outcomes{cut}", outcome)]
    if times:
        out.append(table(f"Episode times{cut}", times))
    return out, shared


def collision_text(results: pd.DataFrame) -> tuple[str, pd.DataFrame]:
    """Collisions in one sentence (how deep, where) and a table of the colliding episodes."""
    hit = results[results.collided]
    if hit.empty:
        return "", pd.DataFrame()
    depth = hit.collision_depth if "collision_depth" in hit else pd.Series(np.nan, index=hit.index)
    depth = depth.where(depth > 0, -hit.min_clearance) * 1e3
    where = hit.collision_at if "collision_at" in hit else pd.Series("", index=hit.index)
    between = int((where == "between samples").sum())
    nodes = int((where == "node").sum())
    place = (f"between samples in {between} and at a node in {nodes}" if between or nodes
             else "(this run does not record where)")
    converged = int(hit.converged.sum())
    n = len(hit)
    text = (f"{n} episode{'s' if n != 1 else ''} end{'s' if n == 1 else ''} `collision`: the robot's path cut at "
            f"most {depth.max():.3g} mm (median {depth.median():.3g} mm) into the obstacle grown by the robot "
            f"radius, {place}, by the exact minimum distance over each sampling interval. Obstacle constraints "
            "hold at the nodes (and, with `obstacle_substeps`, at points inside each interval), so the continuous "
            "path can cut a corner between two constrained points; "
            f"`termination` says how the loop itself ended ({converged} of them reached the goal).")
    table = pd.DataFrame({"scenario": hit.scenario, "variant": hit.variant, "backend": hit.solver,
                          "cut [mm]": depth, "where": where, "termination": hit.termination})
    table = table.reset_index(drop=True)
    return text, table


def settings_table(meta: dict[str, Any], profiles: list[str] | None = None) -> pd.DataFrame:
    """Every backend's route and effective solver settings per profile run, as run.json records them."""
    rows = []
    judged = (meta.get("verdict") or {}).get("tolerances") or {}
    for name, b in sorted(meta.get("backends", {}).items()):
        options = ", ".join(f"{k}={v}" for k, v in sorted(b.get("options", {}).items()))
        by_profile = b.get("profiles", {"default": b.get("settings", {})})
        for profile in profiles or ["default"]:
            settings = ", ".join(f"{k}={v}" for k, v in sorted(by_profile.get(profile, {}).items()))
            tol = judged.get(profile)
            at = f"violation <= {tol['violation']:g}, suboptimality <= {tol['suboptimality']:g}" if tol else ""
            rows.append({"backend": name, "profile": profile, "judged at": at,
                         "limit": b.get("limit", "") or "", "route": b.get("route", ""),
                         "qp_form": b.get("qp_form", ""), "options": options, "settings": settings,
                         "quirks": ", ".join(b.get("quirks", []))})
    return pd.DataFrame(rows)


def _assumptions(meta: dict[str, Any]) -> list[str]:
    seen: dict[str, None] = {}
    for cfg in meta.get("scenarios", {}).values():
        for a in cfg.get("assumptions", []):
            seen.setdefault(a, None)
    return list(seen)


MAX_PATHS = 8  # trajectories drawn in one figure


def _geometry(config: dict[str, Any]) -> Any:
    prob = config.get("problem", {})
    return (tuple(config.get("start", ())), tuple(prob.get("goal", ())), str(prob.get("obstacles", [])))


def _scenario_figures(name: str, results: pd.DataFrame, steps: pd.DataFrame,
                      meta: dict[str, Any]) -> list[Figure]:
    """Trajectory and control figures of one scenario name.

    Variants with the same start, goal and obstacles (integrator or horizon sweeps) share a
    figure; generated scenarios, whose geometry differs per variant, show their first variant.
    """
    sub = results[results.scenario == name]
    configs = meta.get("scenarios", {})
    labels = [f"{name}[{v}]" if v else name for v in sub.variant]
    if labels[0] not in configs:
        return []
    config = configs[labels[0]]
    same = [_geometry(configs.get(lbl, {})) == _geometry(config) for lbl in labels]
    shown = sub[same].head(MAX_PATHS)
    paths, stairs = [], []
    for _, ep in shown.iterrows():
        trace = steps[steps.episode_id == ep.episode_id]
        if trace.empty:
            continue
        tag = f"{ep.solver} [{ep.variant}]" if ep.variant else str(ep.solver)
        final = np.array([ep.get("final_x", np.nan), ep.get("final_y", np.nan)])
        paths.append((tag, trace, final))
        stairs.append((tag, trace))
    if not paths:
        return []
    figure = config.get("figure") or name
    note = f" ({len(paths)} of {len(sub)} episodes)" if len(paths) < len(sub) else ""
    image, caption = plots.trajectory(config, paths)
    out = [Figure(f"{name}: closed-loop trajectories ({figure}){note}", f"{name}-trajectory.png", image, caption)]
    if len(stairs) <= 3:
        image, caption = plots.controls(config, stairs)
        out.append(Figure(f"{name}: control actions", f"{name}-controls.png", image, caption))
    return out


STEP_COLUMNS = {"episode_id": "string", "scenario": "string", "variant": "string", "solver": "string",
                "step": "int64", "steady": "bool", "solve_time_s": "float64", "solver_ok": "bool"}


TOTAL_KEYS = ["solver", "status"]


def totals(frames: Iterable[pd.DataFrame]) -> pd.DataFrame:
    """Per backend, over every episode, one chunk of the results at a time: outcome counts and means.

    For a grid too large to hold (its report shows a sample): memory holds one chunk and the
    per-(backend, status) sums, so it does not grow with the grid. Success and goal reached
    are counted as the scoreboard counts them.
    """
    acc: pd.DataFrame | None = None
    for df in frames:
        reached = df.converged & (df.steps >= 0)
        part = df.assign(goal=df.converged.astype(int), failed=df.failed.astype(int), won=df.succeeded.astype(int),
                         goal_steps=df.steps.where(reached, 0), error=df.final_error.fillna(0.0),
                         errors=df.final_error.notna().astype(int)).groupby(TOTAL_KEYS, sort=False).agg(
            episodes=("episode_id", "size"), goal=("goal", "sum"), failed=("failed", "sum"), won=("won", "sum"),
            goal_steps=("goal_steps", "sum"), error=("error", "sum"), errors=("errors", "sum"),
            clearance=("min_clearance", "min"))
        both = part if acc is None else pd.concat([acc, part])
        acc = both.groupby(level=TOTAL_KEYS, sort=False).agg(
            {"episodes": "sum", "goal": "sum", "failed": "sum", "won": "sum", "goal_steps": "sum", "error": "sum",
             "errors": "sum", "clearance": "min"})
    if acc is None or acc.empty:
        return pd.DataFrame(columns=["backend", "episodes"])
    acc = acc.reset_index()
    counts = acc.pivot_table(index="solver", columns="status", values="episodes", aggfunc="sum", fill_value=0)
    per = acc.groupby("solver").agg({"episodes": "sum", "goal": "sum", "failed": "sum", "won": "sum",
                                      "goal_steps": "sum", "error": "sum", "errors": "sum", "clearance": "min"})
    board = pd.DataFrame({
        "backend": per.index,
        "episodes": per.episodes.to_numpy(),
        "success [%]": (100.0 * per.won / per.episodes).to_numpy(),
        "goal reached [%]": (100.0 * per.goal / per.episodes).to_numpy(),
        **{str(s): counts[s].to_numpy() for s in counts.columns},
        "failed": per.failed.to_numpy(),
        "mean steps to goal": (per.goal_steps / per.goal.where(per.goal > 0)).to_numpy(),
        "mean final error [m]": (per.error / per.errors.where(per.errors > 0)).to_numpy(),
        "min clearance [m]": per.clearance.to_numpy(),
    })
    return board.reset_index(drop=True)


TOTAL_COLUMNS = ("backend", "episodes", "success [%]", "goal reached [%]", "failed", "mean steps to goal",
                 "mean final error [m]", "min clearance [m]")
TOTAL_FORMATS = {"success [%]": ".1f", "goal reached [%]": ".1f", "mean steps to goal": ".1f",
                 "mean final error [m]": "sig3", "min clearance [m]": "sig3"}


def success_text(meta: dict[str, Any], profiles: list[str]) -> str:
    """What `success` means in this run, with the thresholds of the profiles it ran."""
    rules = (meta.get("verdict") or {}).get("rules") or {}
    ref = (meta.get("verdict") or {}).get("reference", "the reference")
    if not rules:
        return "`success`: episodes that reached the goal without a collision or a solver failure."
    shown = "; ".join(f"{p}: {rules[p]}" for p in profiles if p in rules) or "; ".join(
        f"{p}: {r}" for p, r in rules.items())
    return ("`success`: the loop reached the goal without a collision beyond tolerance, and its closed loop is as "
            f"good as the reference's ({ref}, the scenario's own closed loop, off the clock) — {shown}. Without "
            "quality checks (`--quality off`) neither the reference nor accuracy is judged.")


def _attributed(results: pd.DataFrame) -> str:
    """" Of the N that did not succeed, F are shared with the reference ..." (empty without references)."""
    if "failure_kind" not in results or not (results.failure_kind.fillna("") != "").any():
        return ""
    short = results[~results.succeeded]
    kinds = short.failure_kind.value_counts()
    form, solver = int(kinds.get("formulation", 0)), int(kinds.get("solver", 0))
    return (f" Of the {plural(len(short), 'episode')} that did not succeed, {form} "
            f"{'are' if form != 1 else 'is'} the formulation's (the reference's own closed loop ends short of a "
            f"clean goal there too) and {solver} the backends' (see Against the reference).")


def verdict(results: pd.DataFrame, claims: pd.DataFrame | None, fastest: str, paper: bool,
            every: pd.DataFrame | None = None) -> list[str]:
    """Three lines: what ran, how the episodes ended, and the paper's claims (paper) or the fastest backend.

    ``every``: ``totals`` of every episode, when ``results`` holds a sample: the episode count
    and the outcomes are then counted from it.
    """
    keys = [k for k in speed.PROBLEM if k in results]
    problems = len(results.drop_duplicates(keys)) if len(results) else 0
    counts = results.status.value_counts()
    what = (f"{plural(len(results), 'episode')}: {plural(problems, 'problem')} (from "
            f"{plural(results.scenario.nunique(), 'scenario')}) and "
            f"{plural(results.solver.nunique(), 'backend')}.")
    if every is not None and not every.empty:
        statuses = [c for c in every.columns if c not in TOTAL_COLUMNS]
        counts = every[statuses].sum().astype(int).sort_values(ascending=False)
        counts = counts[counts > 0]
        what = (f"{plural(int(every.episodes.sum()), 'episode')} and {plural(len(every), 'backend')}; "
                f"the tables and figures below show a fixed sample of {len(results)} of them.")
    ended = ", ".join(f"{k} {v}" for k, v in counts.items())
    lines = [what,
             f"Outcomes: {ended}" + (" (collisions explained under Episodes)." if results.collided.any() else ".")
             + _attributed(results)]
    if paper and claims is not None and not claims.empty:
        c = claims.verdict.value_counts()
        lines.append(f"Paper claims: {c.get('reproduced', 0)} reproduced, {c.get('differs', 0)} differ, "
                     f"{c.get('not reproduced', 0)} not reproduced, of {len(claims)} checked.")
    else:
        lines.append(fastest)
    return lines


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def guarded(title: str, build: Callable[[], list[Block]], level: int = 2) -> list[Block]:
    """A section's blocks; one that cannot be drawn from what it is given says so, and the rest stands.

    The values of a run are whatever its backends and scenarios made (weights of 1e308, every
    episode crashed): a figure or table that cannot be made of them is named, with why.
    """
    try:
        return build()
    except Exception as exc:
        plots.close_all()
        return [Heading(title, level),
                Text(f"This section could not be drawn from this run's values ({_why(exc)}).")]


def _scenario_section(name: str, results: pd.DataFrame, steps: pd.DataFrame, meta: dict[str, Any]) -> list[Block]:
    figs = _scenario_figures(name, results, steps, meta)
    return [Heading(f"Scenario {name}", 3), *figs] if figs else []


def _no_episodes(title: str, meta: dict[str, Any]) -> Document:
    """The report of a run that holds no episode: it says so, and what the run was."""
    doc = Document(title)
    doc.add(Bullets(["No episodes: this run holds no results, so there is nothing to score, compare or draw."],
                    box=True))
    doc.add(Heading("Run"), Details("Run metadata and package versions",
                                    [Table("Run metadata", header_table(meta)),
                                     Table("Package versions", package_table(meta))]))
    return doc


def build_report(tables: Mapping[str, pd.DataFrame | None], meta: dict[str, Any],
                 columns: dict[str, tuple[str, str, str]], title: str = "mpcbench report",
                 notes: Mapping[str, str] | None = None, paper: bool = False) -> Document:
    """The report of a run from its tables by name.

    ``results`` and ``steps`` are required; ``claims`` (paper vs ours), ``prediction_error``,
    ``scaling`` and ``trend`` add their sections when present. ``columns`` maps the results
    columns shown in the episode tables to their labels and units (the result schema's ``report``);
    ``notes`` adds a sentence to a table's section by table name (``claims``: the tolerance rule);
    ``paper``: the verdict counts the paper's claims rather than naming the fastest backend.
    Order: verdict, contents, scoreboard, the sections, then run metadata (folded in HTML).
    """
    results, steps = tables["results"], tables["steps"]
    assert results is not None and steps is not None
    if results.empty:
        return _no_episodes(title, meta)
    if steps.empty:  # no step at all (every episode crashed at setup): the same sections, empty
        steps = pd.DataFrame({c: pd.Series(dtype=t) for c, t in STEP_COLUMNS.items()})
    doc = Document(title)
    _opening(doc, results, steps, tables, meta, paper)
    doc.add(*guarded("Against the reference", lambda: reference_section(results, tables.get("attribution"), meta)))
    claims = tables.get("claims")
    if claims is not None and not claims.empty:
        counts = claims.verdict.value_counts().to_dict()
        doc.add(Heading("Paper vs mpcbench"),
                Text("Each of the paper's claims beside what this run measured. "
                     + ", ".join(f"{v}: {n}" for v, n in counts.items()) + ". " + (notes or {}).get("claims", "")),
                Table("Paper vs mpcbench", claims))
    assumptions = _assumptions(meta)
    if assumptions:
        doc.add(Heading("Assumptions"),
                Text("What the paper leaves open and this run chose:"), Bullets(assumptions))
    _episodes(doc, results, steps, meta, columns)
    _figures(doc, results, steps, tables, meta)
    doc.add(*guarded("The paper's open questions", lambda: open_questions(tables, notes or {})))
    _run_details(doc, results, meta)
    return doc


def _opening(doc: Document, results: pd.DataFrame, steps: pd.DataFrame, tables: Mapping[str, pd.DataFrame | None],
             meta: dict[str, Any], paper: bool) -> None:
    """The verdict, the contents, what sample the report holds, the scoreboard and the totals of every episode."""
    try:
        board, n_common = speed.scoreboard(results, steps)
        fastest = speed.fastest_line(board, n_common, results)
    except Exception as exc:  # what there is is still reported: the scoreboard says why it is missing
        board, n_common, fastest = pd.DataFrame(), 0, f"No scoreboard: {_why(exc)}."
    every = tables.get("totals")
    if every is not None and (every.empty or int(every.episodes.sum()) <= len(results)):
        every = None  # the report holds every episode: no sample to speak of
    doc.add(Bullets(verdict(results, tables.get("claims"), fastest, paper, every), box=True), Contents())
    sample = meta.get("steps_sample")
    if every is not None:  # a grid too large to hold: a fixed sample; the totals count all
        doc.add(Text(f"This grid has {int(every.episodes.sum())} episodes. Every table and figure below uses a "
                     f"fixed sample of {len(results)} of them (the smallest episode ids, which are hashes), "
                     "except \"Every episode\", which counts all of them from results.parquet"
                     + (f"; the step-level ones use the steps of {sample.get('episodes')} of the sample"
                        if isinstance(sample, dict) else "") + "."))
    elif isinstance(sample, dict):  # a large grid: step-level figures from a fixed sample of its episodes
        doc.add(Text("Step-level tables and figures (per-step times, distributions, trajectories) use the "
                     f"steps of {sample.get('episodes')} of the {sample.get('of')} episodes, a fixed sample (the "
                     "smallest "
                     "episode ids); every episode-level table uses every episode."))
    n_back = results.solver.nunique()
    doc.add(Heading("Scoreboard"),
            Text(success_text(meta, sorted(set(results.profile)) if "profile" in results else [])
                 + " `goal reached`: the loop converged, collision or not; `accurate steps`: the mean share of "
                 "an episode's steps within the profile's violation and suboptimality tolerances; median and p95 "
                 "over every steady step "
                 "(each episode's first solve is reported apart). `times the fastest`: the shifted geometric "
                 f"mean (shift {speed.SHIFT_S * 1e3:.1f} ms) of each episode's median step time, divided by the "
                 "fastest backend's, so 2.00 reads \"twice as slow as the fastest\"; an episode whose solver "
                 "failed counts at the deadline dt. "
                 + (f"It is computed on the {plural(n_common, 'episode')} common to "
                    + ("both backends." if n_back == 2 else f"all {n_back} backends.") if n_back > 1 else "")),
            Table("Scoreboard", board, formats=speed.SCOREBOARD_FORMATS))
    if every is not None:
        doc.add(Heading("Every episode"),
                Text("Counted over all the grid's episodes, not the sample: episodes per status, `failed` "
                     "(a solver failure, a timeout or a crash), the mean steps of the episodes that reached the "
                     "goal, the mean final error, and the smallest clearance of any episode (a dash where there "
                     "is no obstacle)."),
                Table("Every episode", every, formats=TOTAL_FORMATS))


def _episodes(doc: Document, results: pd.DataFrame, steps: pd.DataFrame, meta: dict[str, Any],
              columns: dict[str, tuple[str, str, str]]) -> None:
    """The episode tables, the collisions explained, and a section of figures per scenario."""
    episode_tabs, shared = episode_tables(results, columns)
    doc.add(Heading("Episodes"),
            Text("`steps`: closed-loop MPC steps until ||x - goal|| <= tol or a stop; `status` is how the "
                 "episode is judged, `termination` why the loop ended (they differ on a collision); "
                 "`min clearance`: smallest robot-to-obstacle boundary distance along the plant path, checked "
                 "between samples (negative = collision, a dash where there is no obstacle); `accurate steps`: "
                 "judged steps within the profile's tolerances; step times without the first solve."
                 + (f" Every episode: {shared}." if shared else "")))
    collided, hit = collision_text(results)
    if collided:
        doc.add(Text(collided), Table("Collisions", hit, formats={"cut [mm]": "sig3"}))
    doc.add(*episode_tabs)
    for name in dict.fromkeys(results.scenario):
        doc.add(*guarded(f"Scenario {name}", partial(_scenario_section, str(name), results, steps, meta), level=3))


def _figures(doc: Document, results: pd.DataFrame, steps: pd.DataFrame, tables: Mapping[str, pd.DataFrame | None],
             meta: dict[str, Any]) -> None:
    """Solve time per step, the speed and accuracy sections, the history trend and the prediction error."""
    if not steps.empty and "solve_time_s" in steps:
        dts = results.dt.dropna().unique()
        doc.add(*guarded("Solve time per step", lambda: [
            Heading("Solve time per step"),
            Figure("Solve time of every step", "solve-times.png",
                   plots.solve_times(steps, float(dts[0]) if len(dts) == 1 else None),
                   "one panel per scenario, a line per episode (or the median and a 10-90 % band "
                   "per backend when there are many)" + ("; dotted red: the sampling time (deadline)"
                                                         if len(dts) == 1 else ""))]))
    machine = meta.get("machine", {})
    where = f"{machine.get('cpu', '?')} ({machine.get('cores', '?')} cores)"
    scaling, trend, prediction = tables.get("scaling"), tables.get("trend"), tables.get("prediction_error")
    doc.add(*guarded("Speed", lambda: speed.section(results, steps, scaling, where, meta.get("backends", {}))))
    doc.add(*guarded("Accuracy", lambda: accuracy.section(results)))
    doc.add(*guarded("Real time", lambda: realtime.section(results, meta.get("backends", {}))))
    doc.add(*guarded("Under noise and mismatch", lambda: realtime.robust_section(results, meta)))
    doc.add(*guarded("Tracking", lambda: realtime.tracking_section(results)))
    if trend is not None and not trend.empty:
        doc.add(*guarded("History", lambda: [
            Heading("History"),
            Text(f"{trend.run_id.nunique()} recorded runs of these scenarios and backends, oldest first."),
            Figure("Trend across recorded runs", "history-trend.png", plots.trend(trend),
                   "x: each run's date (UTC) and commit; top: median step time, bottom: steps")]))
    if prediction is not None and not prediction.empty:
        doc.add(*guarded("Euler vs RK4 prediction error", lambda: [
            Heading("Euler vs RK4 prediction error"),
            Text("Open-loop prediction of the same control sequence by each integrator, "
                 "against the exact unicycle solution, for growing N (dt = 0.2 s)."),
            Figure("Prediction error against N", "prediction-error.png",
                   plots.prediction_error(prediction), "solid: Euler, dashed: RK4; log scale"),
            Table("Largest open-loop position error [m] by horizon N", prediction_table(prediction),
                  floatfmt=".2g")]))


def _run_details(doc: Document, results: pd.DataFrame, meta: dict[str, Any]) -> None:
    """Run metadata, backend settings and package versions, folded."""
    profiles = sorted(set(results.profile)) if "profile" in results and len(results) else None
    settings = settings_table(meta, profiles)
    run_blocks: list[Block] = [Table("Run metadata", header_table(meta))]
    if not settings.empty:
        run_blocks.append(Table("Backend settings (effective, as passed to each solver, beside the tolerances "
                                "its steps are judged at)", settings))
    run_blocks.append(Table("Package versions", package_table(meta)))
    doc.add(Heading("Run"), Details("Run metadata, backend settings and package versions", run_blocks))



ATTRIBUTION_FORMATS = {"solver failures [%]": ".1f", "same [%]": ".0f", "steps vs reference (median)": "+.1f"}


def reference_section(results: pd.DataFrame, board: pd.DataFrame | None, meta: dict[str, Any]) -> list[Block]:
    """Outcomes against the reference, what certification drew, and the difficulty sweep, where present.

    ``board`` is ``bench.judge.attribution.summary`` of the results.
    """
    board = board if board is not None else pd.DataFrame()
    sweep = plots.sweep_table(results)
    certs = meta.get("certification") or []
    if board.empty and sweep.empty:
        return []
    blocks: list[Block] = [Heading("Against the reference")]
    if certs:
        table = pd.DataFrame([{"generator": c["name"], "kind": c["kind"],
                               "certified": c["kept"] if c["certify"] else 0, "drawn": c["drawn"],
                               "rejected": c["rejected"]} for c in certs])
        blocks += [Text("A certified generator keeps drawing until each of its scenarios is solved by the "
                        f"reference ({certs[0].get('reference', 'the reference')}, the scenario's own "
                        "problem, off the clock): within tol of the goal, collision-free, within max_steps. "
                        "`rejected`: draws the reference did not solve."),
                   Table("Certification", table)]
    if not board.empty:
        solved = board["reference solved"].sum() / max(1, board.episodes.sum())
        blocks += [Text(f"The reference solved {100 * solved:.0f} % of these scenarios. `solver failures`: "
                        "episodes that did not succeed for a reason of the backend's own (the reference "
                        "succeeded there, or the episode reached the goal cleanly but lacks accuracy, cost or "
                        "smoothness), as a share of its episodes in [%]; `formulation failures`: neither it nor "
                        "the reference reached the goal cleanly (a corner cut they share, say). `same`: the same "
                        "outcome as the reference (converged within max(2, 10 %) of its steps, or failed as it "
                        "did); `steps vs reference`: steps minus the reference's where both converged."),
                   Table("Outcomes against the reference", board, formats=ATTRIBUTION_FORMATS)]
    if not sweep.empty:
        blocks += [Figure("Difficulty sweep", "difficulty-sweep.png", plots.sweep(sweep),
                          "success rate against the generator's difficulty knob, a line per backend; dotted "
                          "black: the reference, where it ran"),
                   Details("The sweep's numbers", [Table("Difficulty sweep", sweep,
                                                         formats={"success [%]": ".0f", "reference [%]": ".0f"})])]
    return blocks


def prediction_table(prediction: pd.DataFrame) -> pd.DataFrame:
    """The prediction study as one row per manoeuvre and integrator, one column per N."""
    wide = prediction.pivot_table(index=["maneuver", "integrator"], columns="horizon", values="max_position_error",
                                  sort=False)
    wide.columns = [f"N={n}" for n in wide.columns]
    return wide.reset_index()


def open_questions(tables: Mapping[str, pd.DataFrame | None], notes: Mapping[str, str]) -> list[Block]:
    """The paper's open questions on fig8-9: terminal cost, substeps, obstacle placement."""
    terminal, substeps, placement = (tables.get(k) for k in ("open_terminal", "open_substeps", "open_placement"))
    blocks: list[Block] = []
    if terminal is not None and not terminal.empty:
        blocks += [Heading("With a terminal cost", 3), Text(notes.get("open_terminal", "")),
                   Table("fig8-9 without and with a terminal cost", terminal, formats={"final error [m]": ".4f"})]
    if substeps is not None and not substeps.empty:
        blocks += [Heading("With obstacle substeps", 3), Text(notes.get("open_substeps", "")),
                   Table("fig8-9 with ipopt-ms, obstacles kept out at k points inside each interval", substeps,
                         formats={"cut [mm]": "sig3", "median step [ms]": "sig3", "times k = 0": ".2f"})]
    if placement is not None and not placement.empty:
        image, caption = plots.placement_map(placement)
        blocks += [Heading("Where single shooting is stuck and multiple shooting converges", 3),
                   Text(notes.get("open_placement", "")),
                   Figure("Obstacle-placement map", "placement-map.png", image, caption),
                   Table("Obstacle positions and outcomes", placement,
                         formats={"SS final error [m]": ".4f", "MS final error [m]": ".4f"})]
    if not blocks:
        return []
    return [Heading("The paper's open questions"),
            Text("fig8-9 varied where the paper is silent; these runs are part of the reproduction."), *blocks]
