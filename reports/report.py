"""Build the run report (and the paper reproduction report) as a Document."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.reports import accuracy, plots, speed
from mpcbench.reports.document import Bullets, Document, Figure, Heading, Table, Text


def header_table(meta: dict[str, Any]) -> pd.DataFrame:
    """Run metadata as a two-column table: version, commit, date, machine, package versions."""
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
        ("run wall time [s]", f"{meta.get('wall_time_s', float('nan')):.1f}"),
    ]
    rows += [(f"package {k}", v) for k, v in sorted(meta.get("packages", {}).items())]
    return pd.DataFrame(rows, columns=["field", "value"])


MAX_EPISODE_ROWS = 300


def episodes_table(results: pd.DataFrame, columns: dict[str, str]) -> pd.DataFrame:
    """One row per episode with the schema's report columns (the first MAX_EPISODE_ROWS)."""
    cols = [c for c in columns if c in results]
    return results[cols].head(MAX_EPISODE_ROWS).rename(columns=columns)


def settings_table(meta: dict[str, Any], profiles: list[str] | None = None) -> pd.DataFrame:
    """Every backend's route and effective solver settings per profile run, as run.json records them."""
    rows = []
    for name, b in sorted(meta.get("backends", {}).items()):
        options = ", ".join(f"{k}={v}" for k, v in sorted(b.get("options", {}).items()))
        by_profile = b.get("profiles", {"default": b.get("settings", {})})
        for profile in profiles or ["default"]:
            settings = ", ".join(f"{k}={v}" for k, v in sorted(by_profile.get(profile, {}).items()))
            rows.append({"backend": name, "profile": profile, "route": b.get("route", ""),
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
    out = [Figure(f"{name}: closed-loop trajectories ({figure}){note}", f"{name}-trajectory.png",
                  plots.trajectory(config, paths, show_predictions=len(paths) <= 2),
                  "dashed: predicted horizons; circles: robot (hollow) and obstacle (filled), "
                  "dotted: obstacle grown by the robot radius")]
    if len(stairs) <= 3:
        out.append(Figure(f"{name}: control actions", f"{name}-controls.png",
                          plots.controls(config, stairs)))
    return out


def build_report(tables: Mapping[str, pd.DataFrame | None], meta: dict[str, Any], columns: dict[str, str],
                 title: str = "mpcbench report") -> Document:
    """The report of a run from its tables by name.

    ``results`` and ``steps`` are required; ``claims`` (paper vs ours), ``prediction_error``,
    ``scaling`` and ``trend`` add their sections when present. ``columns`` maps the results
    columns shown in the episode table to their labels (the result schema's ``report``).
    """
    results, steps = tables["results"], tables["steps"]
    assert results is not None and steps is not None
    claims, prediction = tables.get("claims"), tables.get("prediction_error")
    scaling, trend = tables.get("scaling"), tables.get("trend")
    doc = Document(title)
    doc.add(Heading("Run"), Table("Run metadata", header_table(meta)))
    profiles = sorted(set(results.profile)) if "profile" in results and len(results) else None
    settings = settings_table(meta, profiles)
    if not settings.empty:
        doc.add(Table("Backend settings (effective, as passed to each solver)", settings))
    if claims is not None and not claims.empty:
        counts = claims.verdict.value_counts().to_dict()
        doc.add(Heading("Paper vs mpcbench"),
                Text("Each of the paper's claims beside what this run measured. "
                     + ", ".join(f"{v}: {n}" for v, n in counts.items()) + "."),
                Table("Paper vs mpcbench", claims))
    assumptions = _assumptions(meta)
    if assumptions:
        doc.add(Heading("Assumptions"),
                Text("What the paper leaves open and this run chose:"), Bullets(assumptions))
    doc.add(Heading("Episodes"),
            Text("`steps`: closed-loop MPC steps until ||x - goal|| <= tol or a stop; "
                 "`min_clearance`: smallest robot-to-obstacle boundary distance along the plant "
                 "path, checked between samples (negative = collision); solve times are per "
                 "`Backend.solve` call, the median and p95 without the first solve."),
            Table("All episodes" if len(results) <= MAX_EPISODE_ROWS else
                  f"Episodes (the first {MAX_EPISODE_ROWS} of {len(results)}; all are in results.parquet)",
                  episodes_table(results, columns)))
    for name in dict.fromkeys(results.scenario):
        figs = _scenario_figures(str(name), results, steps, meta)
        if figs:
            doc.add(Heading(f"Scenario {name}", 3), *figs)
    if not steps.empty and "solve_time_s" in steps:
        dts = results.dt.dropna().unique()
        doc.add(Heading("Solve time per step"),
                Figure("Solve time of every step", "solve-times.png",
                       plots.solve_times(steps, float(dts[0]) if len(dts) == 1 else None),
                       "dotted red: the sampling time (deadline)"))
    machine = meta.get("machine", {})
    where = f"{machine.get('cpu', '?')} ({machine.get('cores', '?')} cores)"
    doc.add(*speed.section(results, steps, scaling, where, meta.get("backends", {})))
    doc.add(*accuracy.section(results))
    if trend is not None and not trend.empty:
        doc.add(Heading("History"),
                Text(f"{trend.run_id.nunique()} recorded runs of these scenarios and backends, oldest first."),
                Figure("Trend across recorded runs", "history-trend.png", plots.trend(trend)))
    if prediction is not None and not prediction.empty:
        doc.add(Heading("Euler vs RK4 prediction error"),
                Text("Open-loop prediction of the same control sequence by each integrator, "
                     "against the exact unicycle solution, for growing N (dt = 0.2 s)."),
                Figure("Prediction error against N", "prediction-error.png",
                       plots.prediction_error(prediction)),
                Table("Prediction error [m]", prediction, floatfmt=".3g"))
    return doc
