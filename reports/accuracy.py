"""The accuracy section: what each solve was worth beside what it cost, per backend and profile."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.ticker import FuncFormatter

from mpcbench.reports.document import Block, Figure, Heading, Image, Table, Text
from mpcbench.reports.plots import plain, plain_log_ticks, png

FLOOR = 1e-16  # where zeros sit on a log axis
SYMLOG_LINTHRESH = 1e-10  # the signed suboptimality's axis is linear within this of zero


def accuracy_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per backend, profile and warm-start policy: step time, success rate, suboptimality, violation."""
    keys = [k for k in ("solver", "profile", "warm_start") if k in results]
    rows = []
    for key, eps in results.groupby(keys, sort=True):
        label = dict(zip(keys, key if isinstance(key, tuple) else (key,), strict=True))
        violation = eps[["dyn_gap_max", "u_violation_max", "x_violation_max", "obs_violation_max"]].max(axis=1)
        rows.append(label | {
            "episodes": len(eps),
            "median step [ms]": float(eps.solve_time_median_s.median()) * 1e3,
            "accurate [%]": 100.0 * float(eps.success_rate.mean()),
            "suboptimality p95": float(eps.suboptimality_p95.max()),
            "violation max": float(violation.max()),
            "u0 deviation max": float(eps.u0_deviation.max()),
            "iterations (mean)": float(eps.solver_iterations_mean.mean()),
        })
    return pd.DataFrame(rows)


def accuracy_figure(table: pd.DataFrame) -> Image:
    """Median step time against p95 suboptimality (signed: symlog) and the largest violation, a point per row."""
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.6), sharex=True)
    markers = {"default": "o", "high-accuracy": "^", "low-accuracy": "v"}
    colors = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(dict.fromkeys(table.solver))}
    for ax, col, label in ((axes[0], "suboptimality p95", "p95 suboptimality (relative, signed)"),
                           (axes[1], "violation max", "largest violation")):
        for _, r in table.iterrows():
            value = float(r[col])
            y = (value if col.startswith("suboptimality") else max(value, FLOOR)) if np.isfinite(value) else np.nan
            ax.scatter(r["median step [ms]"], y, color=colors[r.solver],
                       marker=markers.get(str(r.get("profile", "default")), "o"), s=36, zorder=3)
        _time_axis(ax)
        if col.startswith("suboptimality"):  # negative values are round-off below the reference: keep their sign
            ax.set_yscale("symlog", linthresh=SYMLOG_LINTHRESH)
            ax.axhline(0.0, color="0.5", lw=0.6)
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: plain(v)))
        else:
            ax.set_yscale("log")
            plain_log_ticks(ax.yaxis)
        ax.set_ylabel(label)
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=s) for s, c in colors.items()]
    handles += [plt.Line2D([], [], color="0.3", marker=m, ls="", label=p) for p, m in markers.items()
                if "profile" in table and p in set(table.profile)]
    axes[1].legend(handles=handles, fontsize=7, loc="best")
    fig.tight_layout()
    return png(fig)


def _time_axis(ax: Any) -> None:
    ax.set_xscale("log")
    # plain numbers at 1, 2 and 5 of each decade (matplotlib's default labels overlap here)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "25" else ""))
    ax.set_xlabel("median solve time per step [ms]")
    ax.grid(alpha=0.3, which="both")


def pareto_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per backend: step time, closed-loop cost over the reference's, accurate steps (medians, 10-90 % spread)."""
    rows = []
    for solver, eps in results.groupby("solver", sort=True):
        t = eps.solve_time_median_s.dropna().to_numpy() * 1e3
        c = eps.cost_vs_reference.dropna().to_numpy() if "cost_vs_reference" in eps else np.zeros(0)
        a = eps.success_rate.dropna().to_numpy() * 100.0
        if not t.size:
            continue
        rows.append({"backend": solver, "episodes": len(eps), **_spread("step [ms]", "step", t),
                     **_spread("cost ratio", "cost", c), **_spread("accurate [%]", "accurate", a)})
    return pd.DataFrame(rows)


def _spread(label: str, key: str, values: np.ndarray) -> dict[str, float]:
    """The median of ``values`` as ``label`` and its 10th and 90th percentiles as ``key p10`` / ``key p90``."""
    if not values.size:
        return {label: np.nan, f"{key} p10": np.nan, f"{key} p90": np.nan}
    p10, median, p90 = np.percentile(values, [10, 50, 90])
    return {label: float(median), f"{key} p10": float(p10), f"{key} p90": float(p90)}


def pareto_figure(table: pd.DataFrame) -> Image:
    """Step time against closed-loop cost ratio and against accurate steps, a point per backend with its spread."""
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.6), sharex=True)
    for i, r in enumerate(table.to_dict("records")):
        color = plt.get_cmap("tab10")(i % 10)
        t = r["step [ms]"]
        xerr = [[max(0.0, t - r["step p10"])], [max(0.0, r["step p90"] - t)]]
        for ax, name in zip(axes, ("cost", "accurate"), strict=True):
            y, lo, hi = r["cost ratio" if name == "cost" else "accurate [%]"], r[f"{name} p10"], r[f"{name} p90"]
            if np.isfinite(y):
                ax.errorbar(t, y, xerr=xerr, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="o",
                            color=color, ms=5, capsize=2, lw=0.9, label=r["backend"])
    for ax, label in ((axes[0], "closed-loop cost / the reference's"), (axes[1], "accurate steps [%]")):
        _time_axis(ax)
        ax.set_ylabel(label)
    axes[0].axhline(1.0, color="0.4", lw=0.7, ls=":")
    axes[1].set_ylim(-3, 103)
    handles, labels = max((ax.get_legend_handles_labels() for ax in axes), key=lambda hl: len(hl[1]))
    if handles:
        axes[1].legend(handles, labels, fontsize=7, loc="best")
    fig.tight_layout()
    return png(fig)


def section(results: pd.DataFrame) -> list[Block]:
    """The accuracy section (empty when the run measured no plan quality)."""
    if "success_rate" not in results or results.success_rate.isna().all():
        return []
    table = accuracy_table(results[results.success_rate.notna()])
    pareto = pareto_table(results)
    front = [Figure("Time against closed-loop quality", "pareto.png", pareto_figure(pareto),
                    f"one point per backend ({len(pareto)} drawn): the median over its episodes, 10-90 % bars; "
                    "left: closed-loop cost over the reference closed loop's (episodes where both reached the "
                    "goal; dotted: equal), right: the share of accurate steps; lower left and upper left are "
                    "better")] if len(pareto) else []
    ref_failed = int(results.ref_failures.sum()) if "ref_failures" in results else 0
    return [
        Heading("Accuracy"),
        Text("Every plan measured on the exact NLP of its problem (its integrator, bounds and the exact obstacle "
             "distance, not the backend's approximation), off the clock. `accurate`: steps whose solver "
             "reported success with the largest violation and, where a reference solve measured it, the "
             "suboptimality within the profile's tolerances; `suboptimality p95`: the worst episode's 95th "
             "percentile of (J - J_ref) / max(|J_ref|, 0.01) against IPOPT at tol 1e-10 from the same state; "
             "`violation max`: the largest dynamics gap or bound or obstacle violation of any plan. "
             + (f"The reference solve failed at {ref_failed} judged step{'s' if ref_failed != 1 else ''} "
                "(every start: the plan, the previous reference shifted, cold): nothing is measured against it "
                "there, and those steps are judged on their violations only." if ref_failed else
                "Every judged step's reference solve converged.")),
        Table("Accuracy per backend, profile and warm start", table.rename(columns={"solver": "backend"}),
              floatfmt=".3g", formats={"median step [ms]": "sig3", "accurate [%]": ".1f"}),
        Figure("Time against accuracy", "accuracy-time.png", accuracy_figure(table),
               f"one point per backend and profile ({len(table)} drawn; circle: default, triangles: high / low "
               f"accuracy); lower left is better; suboptimality on a symmetric log axis (linear within "
               f"+-{SYMLOG_LINTHRESH:g}), zero violations drawn at {FLOOR:g}"),
        *front,
    ]


def agreement_figure(table: pd.DataFrame) -> Image:
    """|suboptimality| and violation per backend, cold and warm, as strip plots on log axes."""
    solvers = sorted(set(table.solver))
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 0.32 * len(solvers) + 1.8), sharey=True)
    for ax, col, label in ((axes[0], "suboptimality", "|suboptimality|"), (axes[1], "violation", "violation")):
        for offset, start, color in ((-0.15, "cold", "tab:blue"), (0.15, "warm", "tab:orange")):
            sub = table[table.start == start]
            for i, s in enumerate(solvers):
                v = np.maximum(np.abs(sub[sub.solver == s][col].to_numpy(dtype=float)), FLOOR)
                ax.scatter(v, np.full(v.shape, i + offset), s=10, color=color, label=start if i == 0 else None)
        ax.set_xscale("log")
        plain_log_ticks(ax.xaxis)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3, which="both", axis="x")
    axes[0].set_yticks(range(len(solvers)), solvers, fontsize=8)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    return png(fig)


def agreement_section(summary: pd.DataFrame, table: pd.DataFrame) -> list[Block]:
    """The agreement study's section."""
    flagged = table[table.flagged]
    blocks: list[Block] = [
        Heading("Agreement with the reference"),
        Text("Each backend solved the same sampled states once cold (a fresh backend) and once warm (after the "
             "state before it on a recorded closed loop); every answer is measured on the exact NLP against IPOPT "
             "at tol 1e-10 from the same state. `agree_pct`: answers reported solved, within the profile's "
             "violation and suboptimality tolerances; `flagged`: answers reported solved with a violation above "
             "the tolerance."),
        Table("Agreement per backend and start", summary, floatfmt=".3g"),
        Figure("Suboptimality and violation of every answer", "agreement.png", agreement_figure(table),
               "one dot per state; blue: cold, orange: warm; zeros drawn at 1e-16"),
    ]
    if not flagged.empty:
        blocks.append(Table("Reported solved, violation above tolerance",
                            flagged[["scenario", "state", "solver", "start", "status", "violation"]],
                            floatfmt=".3g"))
    return blocks
