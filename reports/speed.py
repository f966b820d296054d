"""The speed section: per-step time distributions, summary per backend, ratios, scaling."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpcbench.reports.document import Block, Figure, Heading, Table, Text
from mpcbench.reports.plots import png

SHIFT_S = 1e-4  # shift of the shifted geometric mean [s]


def shifted_geomean(values: np.ndarray, shift: float = SHIFT_S) -> float:
    """exp(mean(log(v + shift))) - shift."""
    return float(np.exp(np.mean(np.log(np.asarray(values) + shift))) - shift)


def growth_exponent(table: pd.DataFrame) -> dict[str, float]:
    """Least-squares slope p of log(time) against log(N), per backend: time ~ N^p."""
    out = {}
    for solver, sub in table.dropna(subset=["solve_time_median_s"]).groupby("solver", sort=False):
        if len(sub) >= 2:
            out[str(solver)] = float(np.polyfit(np.log(sub.horizon), np.log(sub.solve_time_median_s), 1)[0])
    return out


def backend_table(results: pd.DataFrame, steps: pd.DataFrame) -> pd.DataFrame:
    """Per backend: step-time statistics, relative shifted geometric mean, success rates.

    The shifted geometric mean is taken over episodes of the per-step median, relative to the
    fastest backend; an episode whose solver failed is counted at the deadline dt.
    """
    steady = steps[steps.steady]
    rows = []
    for solver, eps in results.groupby("solver", sort=False):
        times = steady[steady.solver == solver].solve_time_s.to_numpy()
        per_episode = np.where(eps.failed | eps.solve_time_median_s.isna(), eps.dt, eps.solve_time_median_s)
        solved = steps[steps.solver == solver].solver_ok
        rows.append({
            "solver": solver,
            "episodes": len(eps),
            "median_ms": np.median(times) * 1e3 if times.size else np.nan,
            "p95_ms": np.percentile(times, 95) * 1e3 if times.size else np.nan,
            "max_ms": np.max(times) * 1e3 if times.size else np.nan,
            "sgm_s": shifted_geomean(per_episode),
            "goal_reached": float(eps.converged.mean()),
            "steps_solved": float(solved.mean()) if len(solved) else np.nan,
            "deadline_misses": int(eps.deadline_misses.sum()),
            "overhead_us": float(eps.overhead_per_step_s.median()) * 1e6
            if "overhead_per_step_s" in eps else np.nan,
        })
    df = pd.DataFrame(rows)
    df.insert(5, "sgm_relative", df.sgm_s / df.sgm_s.min())
    return df.drop(columns="sgm_s").sort_values("sgm_relative").reset_index(drop=True)


def ratio_table(results: pd.DataFrame, backends: dict[str, Any]) -> pd.DataFrame:
    """Per scenario, each backend's per-step median solve time against its reference's, in this run.

    ``backends`` is run.json's record of each backend; its ``reference`` names the backend it
    is measured against (the direct API for a wrapper, IPOPT for the fastest routes).
    """
    med = results.pivot_table(index="scenario", columns="solver", values="solve_time_median_s",
                              aggfunc="median")
    rows = []
    pairs = [(num, str(b["reference"])) for num, b in sorted(backends.items()) if b.get("reference")]
    for num, den in pairs:
        if num in med and den in med:
            label = f"{num} : {den}"
            for scenario in med.index:
                rows.append({"ratio": label, "scenario": scenario,
                             "numerator_ms": med.loc[scenario, num] * 1e3,
                             "denominator_ms": med.loc[scenario, den] * 1e3,
                             "ratio_value": med.loc[scenario, num] / med.loc[scenario, den]})
    if "rti-osqp" in med and "overhead_per_step_s" in results:
        over = results[results.solver == "rti-osqp"].set_index("scenario").overhead_per_step_s
        for scenario in med.index:
            if scenario in over:
                rows.append({"ratio": "harness overhead per step : rti-osqp step", "scenario": scenario,
                             "numerator_ms": over[scenario] * 1e3,
                             "denominator_ms": med.loc[scenario, "rti-osqp"] * 1e3,
                             "ratio_value": over[scenario] / med.loc[scenario, "rti-osqp"]})
    return pd.DataFrame(rows)


def own_time_table(steps: pd.DataFrame) -> pd.DataFrame:
    """Routes whose wrapper reports the solver's own time: the route's time in the QP against it."""
    if "reported_time_s" not in steps:
        return pd.DataFrame()
    sub = steps[steps.reported_time_s > 0]
    rows = [{"solver": s, "route_ms": g.inner_time_s.median() * 1e3,
             "solver_own_ms": g.reported_time_s.median() * 1e3,
             "ratio": float((g.inner_time_s / g.reported_time_s).median())}
            for s, g in sub.groupby("solver", sort=True)]
    return pd.DataFrame(rows)


def distribution_figure(steps: pd.DataFrame, dt: float | None) -> bytes:
    """Box plots of steady-state per-step solve times, one panel per scenario."""
    steady = steps[steps.steady]
    names = list(dict.fromkeys(steady.scenario))
    fig, axes = plt.subplots(1, len(names), figsize=(5.0 * len(names), 0.28 * steady.solver.nunique() + 1.5),
                             squeeze=False, sharey=True)
    order = steady.groupby("solver").solve_time_s.median().sort_values().index.tolist()
    for ax, name in zip(axes[0], names, strict=True):
        sub = steady[steady.scenario == name]
        data = [sub[sub.solver == s].solve_time_s.to_numpy() * 1e3 for s in order]
        ax.boxplot([d if d.size else [np.nan] for d in data], orientation="horizontal", tick_labels=order,
                   showfliers=True,
                   flierprops={"markersize": 2})
        if dt is not None:
            ax.axvline(dt * 1e3, ls=":", color="tab:red", lw=0.8)
        ax.set_xscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("solve time per step [ms]")
        ax.grid(alpha=0.3, which="both", axis="x")
    axes[0][0].tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    return png(fig)


def scaling_figure(table: pd.DataFrame, exponents: dict[str, float]) -> bytes:
    """Per-step median solve time against N, log-log, with each backend's growth exponent."""
    fig, ax = plt.subplots(figsize=(9.0, 6.0))
    styles = {"sqp-": ":", "rti-": "-", "cvxpy-": "-."}  # NLP backends: thick solid
    colors = [plt.get_cmap("tab20")(i) for i in range(20)]
    groups = table.dropna(subset=["solve_time_median_s"]).groupby("solver", sort=False)
    for i, (solver, sub) in enumerate(groups):
        name = str(solver)
        p = exponents.get(name)
        label = f"{name} (~N^{p:.1f})" if p is not None else name
        style = next((ls for prefix, ls in styles.items() if name.startswith(prefix)), "-")
        nlp = not any(name.startswith(prefix) for prefix in styles)
        ax.plot(sub.horizon, sub.solve_time_median_s * 1e3, ls=style, marker="o", ms=3,
                lw=2.2 if nlp else 1.1, color=colors[i % len(colors)], label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("median solve time per step [ms]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6, ncol=3, loc="upper left")
    return png(fig)


def section(results: pd.DataFrame, steps: pd.DataFrame, scaling: pd.DataFrame | None,
            machine: str, backends: dict[str, Any]) -> list[Block]:
    """The report's speed section (empty with fewer than two backends)."""
    if results.solver.nunique() < 2 or steps.empty:
        return []
    dts = results.dt.dropna().unique()
    blocks: list[Block] = [
        Heading("Speed"),
        Text(f"Measured on {machine}, every backend in this one run. Per-step times are the wall time of "
             "`Backend.solve` (perf_counter_ns around the call only), without each episode's first solve. "
             f"`sgm_relative`: shifted geometric mean (shift {SHIFT_S * 1e3:.1f} ms) over episodes of the "
             "per-step median, relative to the fastest; an episode whose solver failed counts at the deadline "
             "dt. `goal_reached`: episodes that converged; `steps_solved`: steps whose solver reported success; "
             "`overhead_us`: the harness's own time per step (loop wall time minus solve times). The "
             "linearized backends (sqp-*, rti-*, cvxpy-*) keep each obstacle out with a half-plane per node "
             "tangent to the grown obstacle, facing the linearization point, where the NLP backends use the "
             "exact distance; node 0 (the measured state) carries no obstacle row in the QPs."),
        Table("Speed per backend", backend_table(results, steps), floatfmt=".3g"),
    ]
    ratios = ratio_table(results, backends)
    if not ratios.empty:
        blocks.append(Table("Speed ratios (same run)", ratios, floatfmt=".3g"))
    own = own_time_table(steps)
    if not own.empty:
        blocks += [Text("qpsolvers routes: median time of the whole route call inside the QP step "
                        "(building the qpsolvers Problem, conversion, solve) against the solver's own cold-start "
                        "time as qpsolvers reports it (build + solve)."),
                   Table("qpsolvers route vs the solver's own time", own, floatfmt=".3g")]
    blocks.append(Figure("Per-step solve time distributions", "speed-distributions.png",
                         distribution_figure(steps, float(dts[0]) if len(dts) == 1 else None),
                         "boxes: quartiles; dotted red: the deadline dt"))
    if scaling is not None and not scaling.empty:
        exps = growth_exponent(scaling)
        blocks += [Figure("Per-step time against the horizon N", "speed-scaling.png",
                          scaling_figure(scaling, exps),
                          "fig7 from its start, 8 closed-loop steps per point; legend: fitted growth exponent"),
                   Table("Scaling: median step time [s] by N",
                         scaling.pivot_table(index="solver", columns="horizon", values="solve_time_median_s",
                                             sort=False).reset_index(), floatfmt=".3g"),
                   Table("Growth exponent p (time ~ N^p)",
                         pd.DataFrame(sorted(exps.items(), key=lambda kv: kv[1]), columns=["solver", "p"]),
                         floatfmt=".2f")]
    return blocks
