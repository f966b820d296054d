"""The compare report: verdict, regressions, improvements, speed ratios with intervals."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpcbench.reports.document import Bullets, Contents, Document, Figure, Heading, Image, Table, Text, plural
from mpcbench.reports.plots import plain_log_ticks, png


def _run_row(name: str, meta: dict[str, Any]) -> dict[str, Any]:
    git = meta.get("git", {})
    return {"run": name, "commit": (git.get("commit") or "-")[:12] + (" (dirty)" if git.get("dirty") else ""),
            "date": meta.get("date", "?"), "cpu": meta.get("machine", {}).get("cpu", "?"),
            "mpcbench": meta.get("mpcbench_version", "?"), "command": meta.get("command", "")}


def ratio_figure(speed: pd.DataFrame, tolerance: float) -> Image:
    """Speed ratio new/base per (scenario, backend) with its 95 % interval, log scale."""
    df = speed.sort_values("ratio").reset_index(drop=True)
    fig, ax = plt.subplots(figsize=(7.0, 0.25 * len(df) + 1.5))
    y = np.arange(len(df))
    colors = df.verdict.map({"slower": "tab:red", "faster": "tab:green"}).fillna("tab:gray")
    ax.errorbar(df.ratio, y, xerr=[df.ratio - df.ci_low, df.ci_high - df.ratio], fmt="none", ecolor=colors)
    ax.scatter(df.ratio, y, c=colors, s=12, zorder=3)
    for x in (1.0, 1 + tolerance, 1 / (1 + tolerance)):
        ax.axvline(x, ls=":" if x != 1.0 else "-", color="0.5", lw=0.8)
    ax.set_yticks(y, [f"{r.scenario} {r.solver}" for r in df.itertuples()], fontsize=7.5)
    ax.set_xscale("log")
    plain_log_ticks(ax.xaxis)
    ax.set_xlabel("median step time, new / base")
    ax.grid(alpha=0.3, axis="x", which="both")
    return png(fig)


def build_compare(c: Any, base_meta: dict[str, Any], new_meta: dict[str, Any], tolerance: float,
          verdict: list[str]) -> Document:
    """The compare document for a ``bench.judge.compare.Comparison``."""
    doc = Document("mpcbench compare")
    doc.add(Bullets(verdict, box=True), Contents(), Heading("Runs compared"),
            Table("Runs compared", pd.DataFrame([_run_row("base", base_meta), _run_row("new", new_meta)])))
    if c.warnings:
        doc.add(Heading("Warnings"), Bullets(list(c.warnings)))
    rules = Text("Quality regressions fail the comparison: an episode that no longer converges, a worse status, "
                 "more steps than the tolerance, a larger final error, a smaller obstacle clearance, a new "
                 "collision. One line per episode and change.")
    if len(c.regressions):
        doc.add(Heading("Regressions"), rules, Table("Regressions", c.regressions))
    else:
        doc.add(Heading("Regressions"), rules, Text(f"None in {plural(len(c.pairs), 'paired episode')}."))
    if len(c.improvements):
        doc.add(Heading("Improvements"), Table("Improvements", c.improvements))
    if not c.attribution.empty:
        doc.add(Heading("Against the reference"),
                Text("Failures on scenarios the reference solved are the backend's (`solver failures`); where the "
                     "reference failed too, the formulation's. An episode whose `vs reference` turns `worse` is "
                     "listed above as a regression."),
                Table("Failures by kind, base and new", c.attribution, formats={"same [%] base": ".0f",
                                                                                "same [%] new": ".0f"}))
    if not c.speed.empty:
        speed = c.speed.assign(detectable=c.speed.detectable * 100).rename(columns={
            "solver": "backend", "base_ms": "base [ms]", "new_ms": "new [ms]", "ratio": "new / base",
            "ci_low": "95 % low", "ci_high": "95 % high", "detectable": "smallest detectable slowdown [%]"})
        doc.add(Heading("Speed"),
                Text(f"Ratio of median per-step solve times (new / base) with a 95 % bootstrap interval from the "
                     f"per-step samples. A backend is `slower` only when the whole interval lies above "
                     f"1 + {tolerance:g}. The smallest detectable slowdown is the ratio this pair's noise "
                     f"would have flagged: (1 + {tolerance:g}) x ratio / low end, at an interval as wide."),
                Table("Speed ratios", speed, floatfmt=".3g", formats={"base [ms]": "sig3", "new [ms]": "sig3",
                                                                     "new / base": ".2f", "95 % low": ".2f",
                                                                     "95 % high": ".2f",
                                                                     "smallest detectable slowdown [%]": ".0f"}),
                Figure("Speed ratios with 95 % intervals", "compare-speed.png", ratio_figure(c.speed, tolerance),
                       "red: slower beyond the tolerance, green: faster, grey: within noise"))
    if not c.config_changes.empty:
        doc.add(Heading("Configuration changes"),
                Text("Episodes paired by scenario and backend whose configuration differs:"),
                Table("Configuration changes", c.config_changes))
    renamed = c.pairs[c.pairs.matched_by == "config, renamed"] if "matched_by" in c.pairs else c.pairs.iloc[:0]
    if len(renamed):
        doc.add(Heading("Renamed scenarios"),
                Text("Paired by their configuration, names left out:"),
                Table("Renamed", pd.DataFrame({"base": renamed.scenario_base, "new": renamed.scenario_new,
                                               "backend": renamed.solver}).drop_duplicates()))
    cols = ["scenario", "variant", "solver", "status", "steps"]
    if len(c.only_base) or len(c.only_new):
        doc.add(Heading("Episodes in one run only"))
        if len(c.only_base):
            doc.add(Table(f"Only in base ({plural(len(c.only_base), 'episode')})", c.only_base[cols]))
        if len(c.only_new):
            doc.add(Table(f"Only in new ({plural(len(c.only_new), 'episode')})", c.only_new[cols]))
    return doc
