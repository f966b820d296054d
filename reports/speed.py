"""The speed section: per-step time distributions, summary per backend, ratios, scaling."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpcbench.reports.document import Block, Figure, Heading, Image, Table, Text
from mpcbench.reports.plots import STYLES, plain_log_ticks, png

SHIFT_S = 1e-4  # shift of the shifted geometric mean [s]


def shifted_geomean(values: np.ndarray, shift: float = SHIFT_S) -> float:
    """exp(mean(log(v + shift))) - shift."""
    return float(np.exp(np.mean(np.log(np.asarray(values) + shift))) - shift)


def growth_exponent(table: pd.DataFrame, by: str = "horizon") -> dict[str, float]:
    """Least-squares slope p of log(time) against log(``by``), per backend: time ~ N^p (or nx^p)."""
    out = {}
    for solver, sub in table.dropna(subset=["solve_time_median_s"]).groupby("solver", sort=False):
        if sub[by].nunique() >= 2:
            out[str(solver)] = float(np.polyfit(np.log(sub[by]), np.log(sub.solve_time_median_s), 1)[0])
    return out


def state_table(results: pd.DataFrame) -> pd.DataFrame:
    """Median per-step time by backend and state size, over scenarios whose variants span 3+ sizes (the chain)."""
    if "nx" not in results or results.empty:
        return pd.DataFrame()
    spans = results.groupby("scenario").nx.transform("nunique") >= 3
    eps = results[spans & (results.nx > 0)]
    if eps.empty:
        return pd.DataFrame()
    return eps.groupby(["solver", "nx"], sort=True).solve_time_median_s.median().reset_index()


PROBLEM = ["scenario", "variant", "profile", "warm_start"]  # what makes two backends' episodes comparable


def _problem_keys(results: pd.DataFrame) -> list[str]:
    return [k for k in PROBLEM if k in results]


def common_problems(results: pd.DataFrame) -> pd.DataFrame:
    """The episodes of the problems (scenario, variant, profile, warm start) that every backend ran."""
    keys = _problem_keys(results)
    counts = results.groupby(keys, sort=False).solver.nunique()
    common = counts[counts == results.solver.nunique()].index
    return results.set_index(keys).loc[common].reset_index() if len(common) else results.iloc[:0]


def episode_time(eps: pd.DataFrame) -> np.ndarray:
    """Per episode, the per-step median solve time [s]; an episode the solver ended counts at dt."""
    return np.where(eps.failed | eps.solve_time_median_s.isna(), eps.dt, eps.solve_time_median_s)


def scoreboard(results: pd.DataFrame, steps: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """Per backend: success rate, times slower than the fastest, median and p95 step time.

    With referenced scenarios, also ``solver failures [%]``: the share of the episodes on
    scenarios the reference solved that did not succeed (attributable to the backend).

    "times the fastest" is the shifted geometric mean of the per-episode step time over the
    episodes common to all the backends, divided by the smallest; returns the table and the
    number of common episodes (per backend).
    """
    common = common_problems(results)
    n_common = len(common) // max(1, results.solver.nunique())
    steady = steps[steps.steady]  # build_report gives an empty steps frame its columns
    rows = []
    for solver, eps in results.groupby("solver", sort=False):
        times = steady[steady.solver == solver].solve_time_s.to_numpy()
        mine = common[common.solver == solver]
        rows.append({
            "backend": solver,
            "episodes": len(eps),
            "success [%]": 100.0 * float(eps.succeeded.mean()),
            "goal reached [%]": 100.0 * float(eps.converged.mean()),
            "accurate steps [%]": 100.0 * float(eps.success_rate.mean()) if "success_rate" in eps else np.nan,
            "sgm": shifted_geomean(episode_time(mine)) if len(mine) else np.nan,
            "median [ms]": float(np.median(times)) * 1e3 if times.size else np.nan,
            "p95 [ms]": float(np.percentile(times, 95)) * 1e3 if times.size else np.nan,
        })
    df = pd.DataFrame(rows)
    if "failure_kind" in results and (results.reference_status.fillna("") != "").any():
        # failures the backend is to blame for: on scenarios the reference solved (bench/judge/attribution.py)
        solved = results[results.reference_solved]
        rate = solved.groupby("solver", sort=False).failure_kind.apply(
            lambda k: 100.0 * float((k == "solver").mean()))
        df.insert(3, "solver failures [%]", df.backend.map(rate))
    df.insert(len(df.columns) - 3, "times the fastest", df.sgm / df.sgm.min())
    df = df.drop(columns="sgm").sort_values(["times the fastest", "backend"], na_position="last")
    return df.reset_index(drop=True), n_common


SCOREBOARD_FORMATS = {"success [%]": ".0f", "goal reached [%]": ".0f", "accurate steps [%]": ".0f",
                      "solver failures [%]": ".1f",
                      "times the fastest": ".2f",
                      "median [ms]": "sig3", "p95 [ms]": "sig3"}


def fastest_line(board: pd.DataFrame, n_common: int, results: pd.DataFrame | None = None) -> str:
    """The verdict's speed line: the fastest backend that succeeded most often, and what any faster one lacks.

    Success is the episode verdict (``succeeded``: converged, and a closed loop as good as the
    reference's); a backend faster than the one named is named in the same line with what it
    lacks on the scenario where it falls short most often.
    """
    ranked = board.dropna(subset=["times the fastest"])
    if len(ranked) < 2:
        return "Speed: one backend only, nothing to rank." if len(board) < 2 else (
            "Speed: no episode was run by every backend, so none is ranked.")
    best = ranked["success [%]"].max()
    where = f"(shifted geometric mean of step time over the {n_common} episodes every backend ran)"
    if not best > 0:
        return f"No backend succeeded on any episode, so none is named fastest {where}."
    winner = ranked[ranked["success [%]"] == best].iloc[0]
    faster = ranked[ranked["times the fastest"] < winner["times the fastest"]]
    others = ranked[ranked.backend != winner.backend]
    if len(faster):
        rel = "; ".join(_lacking(str(b["backend"]), float(winner["times the fastest"] / b["times the fastest"]),
                                 float(b["success [%]"]), results) for b in faster.head(2).to_dict("records"))
    else:
        nxt = others.iloc[0]
        factor = float(nxt["times the fastest"] / winner["times the fastest"])
        rel = f"{factor:.2f} times faster than {nxt.backend}, the next"
    own = _shortfall(str(winner.backend), results)
    return (f"Fastest that succeeded most often ({best:.0f} %): `{winner.backend}`"
            + (f", short on {own}" if own else "") + f"; {rel} {where}.")


def _lacking(backend: str, factor: float, success: float, results: pd.DataFrame | None) -> str:
    """"b is 2.6x faster but <what it lacks> on <scenario>" (where it fell short most often)."""
    head = f"`{backend}` is {factor:.2g}x faster but succeeds in {success:.0f} %"
    short = _shortfall(backend, results)
    return f"{head}, short on {short}" if short else head


def _shortfall(backend: str, results: pd.DataFrame | None) -> str:
    """Where ``backend`` fell short and what it lacked there: "s1 (0 % of its steps are accurate) and 2 more"."""
    if results is None or "lacks" not in results:
        return ""
    short = results[(results.solver == backend) & ~results.succeeded & (results.lacks.fillna("") != "")]
    if short.empty:
        return ""
    where = short.scenario.value_counts().index.tolist()
    parts = [f"{sc} ({short[short.scenario == sc].lacks.value_counts().index[0]})" for sc in where[:2]]
    more = f" and {len(where) - 2} more scenario{'s' if len(where) > 3 else ''}" if len(where) > 2 else ""
    return " and ".join(parts) + more if not more else ", ".join(parts) + more


def backend_table(results: pd.DataFrame, steps: pd.DataFrame) -> pd.DataFrame:
    """Per backend, what the scoreboard leaves out: the worst step, deadline misses, harness overhead."""
    steady = steps[steps.steady]
    rows = []
    for solver, eps in results.groupby("solver", sort=False):
        times = steady[steady.solver == solver].solve_time_s.to_numpy()
        solved = steps[steps.solver == solver].solver_ok
        rows.append({
            "backend": solver,
            "steps": len(steps[steps.solver == solver]),
            "max [ms]": np.max(times) * 1e3 if times.size else np.nan,
            "first solve median [ms]": float(eps.first_solve_time_s.median()) * 1e3,
            "steps solved [%]": 100.0 * float(solved.mean()) if len(solved) else np.nan,
            "deadline misses": int(eps.deadline_misses.sum()),
            "harness per step [us]": float(eps.overhead_per_step_s.median()) * 1e6
            if "overhead_per_step_s" in eps else np.nan,
        })
    return pd.DataFrame(rows)


def performance_profile(results: pd.DataFrame, accurate_only: bool = False) -> tuple[pd.DataFrame, int]:
    """Dolan-More profile data: per backend, the ratio r = t / t_best on every common problem.

    A problem is one episode's configuration; t its per-step median solve time. A backend
    that failed the episode (or, with ``accurate_only``, whose judged steps were less than
    95 % within the profile's tolerances) has r = inf there. Returns ratios (problems x
    backends) and the number of problems.
    """
    common = common_problems(results)
    if common.empty:
        return pd.DataFrame(), 0
    t = pd.Series(np.where(common.failed | common.solve_time_median_s.isna(), np.inf,
                           common.solve_time_median_s), index=common.index)
    if accurate_only:
        t[~(common.success_rate >= 0.95)] = np.inf
    common = common.assign(t=t)
    table = common.pivot_table(index=_problem_keys(common), columns="solver", values="t", aggfunc="min")
    best = table.min(axis=1)
    ratios = table.div(best.where(np.isfinite(best)), axis=0)
    return ratios, len(table)


def profile_figure(panels: list[tuple[str, pd.DataFrame]]) -> Image:
    """Performance profiles: the share of problems on which a backend is within tau of the best."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False, sharey=True)
    for ax, (title, ratios) in zip(axes[0], panels, strict=True):
        finite = ratios.to_numpy()[np.isfinite(ratios.to_numpy())]
        top = max(2.0, float(finite.max()) * 1.2) if finite.size else 2.0
        taus = np.geomspace(1.0, top, 400)
        for i, solver in enumerate(ratios.columns):
            r = ratios[solver].to_numpy()
            share = [(r <= tau).mean() for tau in taus]
            ls, _ = STYLES[i % len(STYLES)]
            ax.step(taus, share, where="post", ls=ls, lw=1.5, label=str(solver))
        ax.set_xscale("log")
        ax.set_xlim(1.0, top)
        plain_log_ticks(ax.xaxis)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("tau: step time within tau times the best backend's")
        ax.set_title(f"{title} ({len(ratios)} problems)")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("share of problems")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return png(fig)


def _paired(results: pd.DataFrame, num: str, den: str) -> list[tuple[str, pd.DataFrame]]:
    """Per scenario, the per-step median times (``num``, ``den`` columns) of the problems both backends ran."""
    keys = _problem_keys(results)
    a = results[results.solver == num].set_index(keys).solve_time_median_s
    b = results[results.solver == den].set_index(keys).solve_time_median_s
    both = pd.concat({"num": a, "den": b}, axis=1, join="inner").dropna()
    return [(str(sc), sub) for sc, sub in both.groupby(level="scenario", sort=True)]


def ratio_table(results: pd.DataFrame, backends: dict[str, Any]) -> pd.DataFrame:
    """Per scenario, each backend's per-step median solve time against its reference's, in this run.

    ``backends`` is run.json's record of each backend; its ``reference`` names the backend it
    is measured against (the direct API for a wrapper, IPOPT for the fastest routes). Each
    ratio is taken over the problems (scenario variants, profiles, warm starts) that both
    ran, so the two medians always describe the same episodes; ``problems`` says how many.
    """
    rows = []
    pairs = [(num, str(b["reference"])) for num, b in sorted(backends.items()) if b.get("reference")]
    for num, den in pairs:
        for scenario, sub in _paired(results, num, den):
            rows.append({"ratio": f"{num} : {den}", "scenario": scenario, "problems": len(sub),
                         "numerator [ms]": float(sub.num.median()) * 1e3,
                         "denominator [ms]": float(sub.den.median()) * 1e3,
                         "times": float(sub.num.median() / sub.den.median())})
    if "overhead_per_step_s" in results and (results.solver == "rti-osqp").any():
        mine = results[results.solver == "rti-osqp"]
        for scenario, sub in mine.groupby("scenario", sort=True):
            rows.append({"ratio": "harness overhead per step : rti-osqp step", "scenario": scenario,
                         "problems": len(sub), "numerator [ms]": float(sub.overhead_per_step_s.median()) * 1e3,
                         "denominator [ms]": float(sub.solve_time_median_s.median()) * 1e3,
                         "times": float(sub.overhead_per_step_s.median() / sub.solve_time_median_s.median())})
    return pd.DataFrame(rows)


# The speed targets, set on fig7 with --jobs 1: numerator, denominator,
# the largest ratio that meets it. "fastest" is this run's fastest backend that is not acados;
# "wheels" the fastest of those on the libraries pip installs (no ``-native`` build of its own).
TARGETS = (("fatrop-ms", "ipopt-ms", 0.45), ("rti-osqp", "acados-rti", 1.5), ("fastest", "acados-rti", 1.0),
           ("fastest", "acados-rti-tuned", 1.0), ("wheels", "acados-rti-tuned", 1.0))


def target_table(results: pd.DataFrame, steps: pd.DataFrame) -> pd.DataFrame:
    """The speed targets as measured in this run, per scenario, where both backends of a pair ran.

    Each ratio is the median over the problems both ran of the per-step median time ratio.
    Against acados-rti it is given twice: against its wall time (the same measure as every
    backend's) and against acados' own ``time_tot`` (its C code alone, no Python interface).
    """
    ran = set(results.solver)
    others = results[~results.solver.str.startswith("acados-")]
    wheels = others[~others.solver.str.endswith("-native")]
    pick = {k: str(df.groupby("solver").solve_time_median_s.median().idxmin()) if len(df) else ""
            for k, df in (("fastest", others), ("wheels", wheels))}
    steady = steps[steps.steady] if "reported_time_s" in steps else steps.iloc[:0]
    rows, seen = [], set()
    for num, den, target in TARGETS:
        num = pick.get(num, num)
        if num not in ran or den not in ran or (num, den) in seen:
            continue
        seen.add((num, den))
        for scenario, sub in _paired(results, num, den):
            t_num = float(sub.num.median())
            measured = [(f"{num} : {den}", float(sub.den.median()), float((sub.num / sub.den).median()))]
            own = steady[(steady.solver == den) & (steady.scenario == scenario)].reported_time_s.median() \
                if den.startswith("acados-") else np.nan
            if np.isfinite(own):
                measured.append((f"{num} : {den}'s own time_tot", float(own), t_num / float(own)))
            rows += [{"ratio": label, "scenario": scenario, "problems": len(sub), "numerator [ms]": t_num * 1e3,
                      "denominator [ms]": t_den * 1e3, "times": ratio, "target": f"<= {target:g}",
                      "holds": "yes" if ratio <= target else "no"} for label, t_den, ratio in measured]
    return pd.DataFrame(rows)


def own_time_table(steps: pd.DataFrame) -> pd.DataFrame:
    """Backends whose solver reports its own time: the time of the call into the solver against it."""
    if "reported_time_s" not in steps:
        return pd.DataFrame()
    sub = steps[steps.reported_time_s > 0]
    rows = [{"backend": s, "route [ms]": g.inner_time_s.median() * 1e3,
             "solver's own [ms]": g.reported_time_s.median() * 1e3,
             "times": float((g.inner_time_s / g.reported_time_s).median()),
             "step minus own [us]": float((g.solve_time_s - g.reported_time_s).median()) * 1e6}
            for s, g in sub.groupby("solver", sort=True)]
    return pd.DataFrame(rows)


def distribution_figure(steps: pd.DataFrame, dt: float | None) -> Image:
    """Box plots of steady-state per-step solve times, one panel per scenario, at most 4 per row."""
    steady = steps[steps.steady]
    names = list(dict.fromkeys(steady.scenario))
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    order = steady.groupby("solver").solve_time_s.median().sort_values().index.tolist()
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 1.2, (0.24 * len(order) + 1.3) * rows),
                             squeeze=False, sharey=True)
    for ax, name in zip(axes.flat, names, strict=False):
        sub = steady[steady.scenario == name]
        data = [sub[sub.solver == s].solve_time_s.to_numpy() * 1e3 for s in order]
        ax.boxplot([d if d.size else [np.nan] for d in data], orientation="horizontal", tick_labels=order,
                   showfliers=True, flierprops={"markersize": 2})
        if dt is not None:
            ax.axvline(dt * 1e3, ls=":", color="tab:red", lw=0.8)
        ax.set_xscale("log")
        plain_log_ticks(ax.xaxis)
        ax.set_title(name)
        ax.set_xlabel("step time [ms]")
        ax.grid(alpha=0.3, which="both", axis="x")
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.tight_layout()
    return png(fig)


def scaling_figure(table: pd.DataFrame, exponents: dict[str, float], by: str = "horizon") -> Image:
    """Per-step median solve time against N (or nx), log-log, with each backend's growth exponent."""
    symbol = "N" if by == "horizon" else "nx"
    fig, ax = plt.subplots(figsize=(9.0, 6.0))
    styles = {"sqp-": ":", "rti-": "-", "cvxpy-": "-."}  # NLP backends: thick solid
    colors = [plt.get_cmap("tab20")(i) for i in range(20)]
    groups = table.dropna(subset=["solve_time_median_s"]).groupby("solver", sort=False)
    for i, (solver, sub) in enumerate(groups):
        name = str(solver)
        p = exponents.get(name)
        label = f"{name} (~{symbol}^{p:.1f})" if p is not None else name
        style = next((ls for prefix, ls in styles.items() if name.startswith(prefix)), "-")
        nlp = not any(name.startswith(prefix) for prefix in styles)
        ax.plot(sub[by], sub.solve_time_median_s * 1e3, ls=style, marker="o", ms=3,
                lw=2.2 if nlp else 1.1, color=colors[i % len(colors)], label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    plain_log_ticks(ax.xaxis)
    plain_log_ticks(ax.yaxis)
    ax.set_xlabel("horizon N" if by == "horizon" else "states nx")
    ax.set_ylabel("median solve time per step [ms]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=3, loc="upper left")
    return png(fig)


PROFILE_GUIDE = ("How to read it: at tau = 1, the share of problems on which a backend was the fastest; "
                 "further right, the share it solved within tau times the fastest's step time; the curve "
                 "that is highest and reaches 1 soonest is best, and where a curve stops below 1 the "
                 "backend failed the rest.")


def profile_blocks(results: pd.DataFrame) -> list[Block]:
    """Performance profiles of step time over the run's episodes (and over accurate solves only)."""
    ratios, n = performance_profile(results)
    if n < 1 or ratios.shape[1] < 2:
        return []
    panels = [("every solve", ratios)]
    if "success_rate" in results and results.success_rate.notna().any():
        accurate, _ = performance_profile(results, accurate_only=True)
        panels.append(("accurate solves only", accurate))
    caption = ("per backend, the share of problems (episode configurations every backend ran) on which its "
               "per-step median solve time is within tau times the best; failed episodes never count")
    if len(panels) > 1:
        caption += ("; right: an episode counts only when at least 95 % of its judged steps were within the "
                    "profile's tolerances")
    return [Heading("Performance profiles", 3), Text(PROFILE_GUIDE),
            Figure("Performance profiles of step time (Dolan-More)", "speed-profiles.png",
                   profile_figure(panels), caption)]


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
             "`steps solved`: steps whose solver reported success; `harness per step`: the harness's own time "
             "per step (loop wall time minus solve times). The linearized backends (sqp-*, rti-*, cvxpy-*) "
             "keep each obstacle out with a half-plane per node tangent to the grown obstacle, facing the "
             "linearization point, where the NLP backends use the exact distance; node 0 (the measured state) "
             "carries no obstacle row in the QPs."),
        Table("Speed per backend (beside the scoreboard)", backend_table(results, steps),
              formats={"max [ms]": "sig3", "first solve median [ms]": "sig3", "steps solved [%]": ".1f",
                       "harness per step [us]": "sig3"}),
    ]
    blocks += profile_blocks(results)
    ratios = ratio_table(results, backends)
    if not ratios.empty:
        blocks.append(Table("Speed ratios (same run): numerator / denominator step time", ratios,
                            formats={"numerator [ms]": "sig3", "denominator [ms]": "sig3", "times": ".2f"}))
    # the targets were set on fig7: shown only in a run of fig7 alone (the speed comparison they belong to)
    targets = target_table(results, steps) if set(results.scenario) == {"fig7"} else pd.DataFrame()
    if not targets.empty:
        blocks += [Text("The project's speed targets, set on fig7 with `--jobs 1`, as this run measured them "
                        "per scenario: each ratio is the median over the problems both backends ran of their "
                        "per-step median times. This run's fastest backend that is not acados is set against "
                        "acados-rti and acados-rti-tuned; where it runs on libraries built for this machine (a "
                        "`-native` backend), the fastest on the libraries pip installs is set against "
                        "acados-rti-tuned as well. "
                        "Against acados-rti (default and tuned) twice: its wall time (measured like every "
                        "backend's) and acados' own `time_tot` (its C code alone)."),
                   Table("Speed targets (same run)", targets,
                         formats={"numerator [ms]": "sig3", "denominator [ms]": "sig3", "times": ".2f"})]
    own = own_time_table(steps)
    if not own.empty:
        blocks += [Text("Backends whose solver reports its own time: the median time of the call into the "
                        "solver (for the qpsolvers routes: building the qpsolvers Problem, conversion, solve) "
                        "against that own time (qpsolvers: its cold-start build + solve; IPOPT and fatrop: "
                        "CasADi's `t_wall_total`; OSQP, PIQP, HPIPM, acados: their own timers); `step minus "
                        "own`: the median whole step (what the harness times) less the solver's own time, "
                        "the cost of everything around the solver."),
                   Table("Time in the solver call vs the solver's own time", own,
                         formats={"route [ms]": "sig3", "solver's own [ms]": "sig3", "times": ".2f",
                                  "step minus own [us]": ".0f"})]
    blocks.append(Figure("Per-step solve time distributions", "speed-distributions.png",
                         distribution_figure(steps, float(dts[0]) if len(dts) == 1 else None),
                         "one panel per scenario; boxes: quartiles, whiskers 1.5 IQR, dots: outliers"
                         + ("; dotted red: the deadline dt" if len(dts) == 1 else "")))
    return blocks + horizon_blocks(scaling) + state_blocks(results)


def horizon_blocks(scaling: pd.DataFrame | None) -> list[Block]:
    """Per-step time against the horizon N (the scaling study), when it ran."""
    if scaling is None or scaling.empty:
        return []
    exps = growth_exponent(scaling)
    by_n = scaling.pivot_table(index="solver", columns="horizon", values="solve_time_median_s", sort=False) * 1e3
    by_n.columns = [f"N={c}" for c in by_n.columns]
    return [Figure("Per-step time against the horizon N", "speed-scaling.png", scaling_figure(scaling, exps),
                   "fig7 from its start, 8 closed-loop steps per point; legend: fitted growth exponent"),
            Table("Scaling: median step time [ms] by N",
                  by_n.reset_index().rename(columns={"solver": "backend"}), floatfmt="sig3"),
            Table("Growth exponent p (time ~ N^p)",
                  pd.DataFrame(sorted(exps.items(), key=lambda kv: kv[1]), columns=["backend", "p"]),
                  floatfmt=".2f")]


def state_blocks(results: pd.DataFrame) -> list[Block]:
    """Per-step time against the number of states, where a scenario's variants span several (the chain)."""
    table = state_table(results)
    if table.empty:
        return []
    exps = growth_exponent(table, "nx")
    by_nx = table.pivot_table(index="solver", columns="nx", values="solve_time_median_s", sort=False) * 1e3
    by_nx.columns = [f"nx={c}" for c in by_nx.columns]
    return [Text("Growth in the state's size: the per-step median over each backend's episodes of the scenarios "
                 "whose variants differ in nx (the chain: nx = 6 M - 3, nu = 3, the same horizon). A solver "
                 "that exploits the stages (a Riccati recursion: HPIPM, fatrop, acados) costs about N nx^3 a "
                 "step, so q near 3 where the factorization dominates and less where the model's evaluation "
                 "does; a general sparse or dense solver grows faster once fill-in or the condensed Hessian "
                 "((N nu)^2 entries, each a sum over the states) takes over. Read q over this range only."),
            Figure("Per-step time against the number of states", "speed-states.png",
                   scaling_figure(table, exps, "nx"), "legend: fitted growth exponent q (time ~ nx^q)"),
            Table("Median step time [ms] by nx", by_nx.reset_index().rename(columns={"solver": "backend"}),
                  floatfmt="sig3"),
            Table("Growth exponent q (time ~ nx^q)",
                  pd.DataFrame(sorted(exps.items(), key=lambda kv: kv[1]), columns=["backend", "q"]),
                  floatfmt=".2f")]
