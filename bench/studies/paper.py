"""The paper's claims, evaluated against measured results, and the Euler-vs-RK4 prediction study.

Every number in the "ours" column comes from a results table or the prediction study;
nothing is typed in. A claim whose episodes were not run is reported as ``not run``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.define.scenarios import (
    PLACEMENT_ACROSS,
    PLACEMENT_ALONG,
    TERMINAL_WEIGHT,
    builtin,
    placement_variant,
)
from mpcbench.bench.record.status import Status
from mpcbench.solvers import registry
from mpcbench.solvers.integrators import discretize

REPRODUCED, DIFFERS, NOT_REPRODUCED, NOT_RUN = "reproduced", "differs", "not reproduced", "not run"
PREDICTION_HORIZONS = (5, 10, 20, 30, 50, 75, 100)
PREDICTION_TABLE = "prediction_error"


def step_tolerance(paper: int) -> int:
    """How far a step count may be from the paper's and still count as reproduced."""
    return max(2, round(0.1 * paper))


ERROR_TOLERANCE = 0.25  # relative, for final errors (all of them sit just under tol = 1e-2)
TOLERANCE_RULE = (f"The rule, for every row: a step count is reproduced when it is within max(2, 10 %) of the "
                  f"paper's steps, a final error within {ERROR_TOLERANCE:.0%} of the paper's, a comparison when "
                  "it holds in the paper's direction; `differs` otherwise, and `not reproduced` when the episode "
                  "did not converge or the comparison is reversed.")


def times(ratio: float) -> str:
    """A ratio as words: "1.9 times", "400,000 times"."""
    return f"{ratio:,.0f} times" if ratio >= 100 else f"{ratio:.2g} times" if ratio < 10 else f"{ratio:.0f} times"


@dataclass(frozen=True)
class Claim:
    """One statement of the paper and how to check it."""

    figure: str
    claim: str
    paper: str
    check: Callable[[pd.DataFrame, pd.DataFrame | None, pd.DataFrame | None], tuple[str, str, str]]


def _ep(results: pd.DataFrame, scenario: str, solver: str, variant: str = "") -> pd.Series | None:
    rows = results[(results.scenario == scenario) & (results.solver == solver)
                   & (results.variant == variant)]
    return None if rows.empty else rows.iloc[0]


def _describe(ep: pd.Series) -> str:
    return f"{ep.status}, {ep.steps} steps, final error {ep.final_error:.4f} m"


Judge = Callable[[pd.Series, pd.DataFrame], tuple[str, str, str]]


def _on_episode(scenario: str, solver: str, judge: Judge) -> Callable[..., tuple[str, str, str]]:
    """A claim check about one episode; ``not run`` when the run does not hold it."""
    def check(results: pd.DataFrame, *_: pd.DataFrame | None) -> tuple[str, str, str]:
        ep = _ep(results, scenario, solver)
        if ep is None:
            return "-", NOT_RUN, f"{scenario} with {solver} is not in this run"
        return judge(ep, results)
    return check


def _steps(scenario: str, solver: str, paper: int) -> Callable[..., tuple[str, str, str]]:
    def judge(ep: pd.Series, _results: pd.DataFrame) -> tuple[str, str, str]:
        if not ep.converged:
            return _describe(ep), NOT_REPRODUCED, f"did not converge ({ep.termination})"
        tol = step_tolerance(paper)
        off = f"{int(ep.steps) - paper:+d} steps from the paper's {paper} (allowed: {tol})"
        return f"{ep.steps} steps", REPRODUCED if abs(int(ep.steps) - paper) <= tol else DIFFERS, off
    return _on_episode(scenario, solver, judge)


def _error(scenario: str, solver: str, paper: float) -> Callable[..., tuple[str, str, str]]:
    def judge(ep: pd.Series, _results: pd.DataFrame) -> tuple[str, str, str]:
        ours = f"{ep.final_error:.4f} m"
        if not ep.converged:
            return ours, NOT_REPRODUCED, f"did not converge ({ep.termination})"
        off = f"{ep.final_error / paper:.2f} times the paper's {paper} m (allowed: {1 - ERROR_TOLERANCE:.2f}-" \
              f"{1 + ERROR_TOLERANCE:.2f})"
        return ours, REPRODUCED if abs(ep.final_error - paper) <= ERROR_TOLERANCE * paper else DIFFERS, off
    return _on_episode(scenario, solver, judge)


def _compare(first: tuple[str, str], second: tuple[str, str], column: str
             ) -> Callable[..., tuple[str, str, str]]:
    """The claim that ``first`` has a smaller ``column`` than ``second``."""
    def check(results: pd.DataFrame, *_: pd.DataFrame | None) -> tuple[str, str, str]:
        a, b = _ep(results, *first), _ep(results, *second)
        if a is None or b is None:
            return "-", NOT_RUN, "an episode of this comparison is not in this run"
        va, vb = float(a[column]), float(b[column])
        fmt = (lambda v: f"{v:.0f} steps") if column == "steps" else (lambda v: f"{v:.4f} m")
        ours = f"{first[0]}/{first[1]} {fmt(va)} vs {second[0]}/{second[1]} {fmt(vb)}"
        if not (a.converged and b.converged):
            return ours, NOT_REPRODUCED, "not both converged"
        if va < vb:
            return ours, REPRODUCED, f"{column}: {fmt(va)} < {fmt(vb)}"
        if va == vb:
            return ours, DIFFERS, f"equal {column}"
        return ours, NOT_REPRODUCED, f"the opposite: {fmt(va)} > {fmt(vb)}"
    return check


def _same_path(steps: pd.DataFrame | None, scenario: str, solvers: tuple[str, str]
               ) -> tuple[str, str, str]:
    if steps is None or steps.empty:
        return "-", NOT_RUN, "no step trace"
    paths = [steps[(steps.scenario == scenario) & (steps.solver == s) & (steps.variant == "")]
             for s in solvers]
    if any(p.empty for p in paths):
        return "-", NOT_RUN, f"{scenario} with {' and '.join(solvers)} is not in this run"
    n = min(len(p) for p in paths)
    gap = float(np.max(np.hypot(paths[0].x.to_numpy()[:n] - paths[1].x.to_numpy()[:n],
                                paths[0].y.to_numpy()[:n] - paths[1].y.to_numpy()[:n])))
    ours = f"largest distance between the paths at equal steps: {gap:.2e} m"
    if gap < 0.05:
        return ours, REPRODUCED, "the paths coincide (< 5 cm apart)"
    return ours, NOT_REPRODUCED, "the paths differ by 5 cm or more"


def _stuck(scenario: str, solver: str, expect_converged: bool) -> Callable[..., tuple[str, str, str]]:
    def judge(ep: pd.Series, results: pd.DataFrame) -> tuple[str, str, str]:
        ours = f"{_describe(ep)}, clearance {ep.min_clearance:.4f} m"
        ok = bool(ep.converged) and not bool(ep.collided) if expect_converged else not ep.converged
        other = _ep(results, scenario, "ipopt-ms" if solver == "ipopt-ss" else "ipopt-ss")
        if (not expect_converged and ok and other is not None and not other.converged
                and abs(other.final_x - ep.final_x) + abs(other.final_y - ep.final_y) < 1e-3):
            return ours, DIFFERS, (f"{other.solver} stops at the same point: the stall is shared, "
                                   "not a single-shooting local minimum")
        if ok:
            return ours, REPRODUCED, "converged, no collision" if expect_converged else (
                f"did not reach the goal ({ep.termination})")
        if expect_converged:
            why = ("collided between samples" if ep.converged
                   else f"did not converge ({ep.termination} at error {ep.final_error:.4f} m)")
        else:
            why = "it converged"
        return ours, NOT_REPRODUCED, why
    return _on_episode(scenario, solver, judge)


def _euler_rk4(_results: pd.DataFrame, _steps: pd.DataFrame | None, pred: pd.DataFrame | None
               ) -> tuple[str, str, str]:
    if pred is None or pred.empty:
        return "-", NOT_RUN, "the prediction study is not in this run"
    turn = pred[pred.maneuver == PRIMARY_MANEUVER].set_index(["integrator", "horizon"])
    n_lo, n_hi = int(pred.horizon.min()), int(pred.horizon.max())
    e_lo, e_hi = turn.loc[("euler", n_lo), "max_position_error"], turn.loc[("euler", n_hi), "max_position_error"]
    r_hi = turn.loc[("rk4", n_hi), "max_position_error"]
    ours = (f"Euler position error {e_lo:.1e} m at N={n_lo}, {e_hi:.1e} m at N={n_hi}; "
            f"RK4 {r_hi:.1e} m at N={n_hi}")
    growth, ratio = e_hi / e_lo, e_hi / r_hi
    if growth >= 5 and ratio >= 100:
        return ours, REPRODUCED, f"Euler's error grows {times(growth)} with N and is {times(ratio)} RK4's"
    if ratio >= 100:
        return ours, DIFFERS, (f"Euler's error is {times(ratio)} RK4's, but it grows only "
                               f"{times(growth)} from N={n_lo} to N={n_hi}: it levels off once the "
                               "plan stops turning (straight segments are exact for Euler)")
    return ours, NOT_REPRODUCED, "Euler's prediction is not much worse than RK4's"


CLAIMS: tuple[Claim, ...] = (
    Claim("Figs. 3-5", "single shooting steps to the goal", "37 steps", _steps("fig3", "ipopt-ss", 37)),
    Claim("Figs. 3-5", "multiple shooting steps to the goal", "32 steps", _steps("fig3", "ipopt-ms", 32)),
    Claim("Figs. 3-5", "multiple shooting converges faster than single shooting", "32 < 37 steps",
          _compare(("fig3", "ipopt-ms"), ("fig3", "ipopt-ss"), "steps")),
    Claim("Fig. 3", "single and multiple shooting take the same trajectory", "same path",
          lambda _r, s, _p: _same_path(s, "fig3", ("ipopt-ss", "ipopt-ms"))),
    Claim("Fig. 6", "|v| <= 0.6: steps to the goal", "30 steps", _steps("fig6", "ipopt-ms", 30)),
    Claim("Fig. 6", "|v| <= 0.6: final error", "0.008 m", _error("fig6", "ipopt-ms", 0.008)),
    Claim("Fig. 7", "|v| <= 1.6: steps to the goal", "32 steps", _steps("fig7", "ipopt-ms", 32)),
    Claim("Fig. 7", "|v| <= 1.6: final error", "0.01 m", _error("fig7", "ipopt-ms", 0.01)),
    Claim("Figs. 6-7", "the wider velocity range takes more steps", "30 < 32 steps",
          _compare(("fig6", "ipopt-ms"), ("fig7", "ipopt-ms"), "steps")),
    Claim("Figs. 6-7", "the wider velocity range ends with a larger error", "0.008 < 0.01 m",
          _compare(("fig6", "ipopt-ms"), ("fig7", "ipopt-ms"), "final_error")),
    Claim("Fig. 8", "single shooting with the obstacle is stuck in a local minimum", str(Status.STUCK),
          _stuck("fig8-9", "ipopt-ss", expect_converged=False)),
    Claim("Fig. 9", "multiple shooting with the obstacle converges", "converges",
          _stuck("fig8-9", "ipopt-ms", expect_converged=True)),
    Claim("Figs. 8-9", "there are obstacle positions where the obstacle holds single shooting back and not "
          "multiple shooting (obstacle-placement map)", "such positions exist", lambda r, _s, _p: _placement(r)),
    Claim("Sec. II-B", "Euler prediction deteriorates as N grows, RK4 does not", "qualitative",
          _euler_rk4),
    Claim("eq. (8)", "the cost as printed (identity weights) gives Fig. 7's 32 steps", "32 steps",
          _steps("eq8-unweighted", "ipopt-ms", 32)),
)


# -- the paper's open questions (fig8-9 varied; scenarios.open_questions) -----------------------
SS_STUCK_MS_CONVERGES = "SS held back, MS gets past"
BOTH_CONVERGE, BOTH_PASS_STALL = "both converge", "both pass the obstacle, then stall near the goal"
NEAR_GOAL = 0.1  # [m]: an episode that ends this close got past the obstacle (the goal stall is another matter)


def _past(ep: pd.Series) -> bool:
    return ep.termination == Status.CONVERGED or float(ep.final_error) < NEAR_GOAL


def _outcome(ss: pd.Series, ms: pd.Series) -> str:
    """How SS and MS fared at one obstacle position.

    Every fig8-9 episode without a terminal cost stalls about 4 cm from the goal, whatever the
    obstacle does; what the paper's Figs. 8-9 are about is being held back by the obstacle (a
    local minimum in front of it), so an episode counts as getting past when it converges or
    ends within NEAR_GOAL of the goal.
    """
    a, b = _past(ss), _past(ms)
    if a and b:  # worded from how the loops ended: beside a table of `stuck`, "get past" alone misleads
        both = ss.termination == Status.CONVERGED and ms.termination == Status.CONVERGED
        return BOTH_CONVERGE if both else BOTH_PASS_STALL
    return SS_STUCK_MS_CONVERGES if b else "MS held back, SS gets past" if a else "both held back"


def placement_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per obstacle position: where it is, how SS and MS ended, and which of the four outcomes that is."""
    sub = results[results.scenario == "fig8-9-placement"]
    rows = []
    for t in PLACEMENT_ALONG:
        for d in PLACEMENT_ACROSS:
            v = placement_variant(t, d)
            ss = sub[(sub.variant == v) & (sub.solver == "ipopt-ss")]
            ms = sub[(sub.variant == v) & (sub.solver == "ipopt-ms")]
            if ss.empty or ms.empty:
                continue
            a, b = ss.iloc[0], ms.iloc[0]
            rows.append({"along": t, "across [m]": d, "SS": str(a.termination), "MS": str(b.termination),
                         "SS final error [m]": float(a.final_error), "MS final error [m]": float(b.final_error),
                         "outcome": _outcome(a, b)})
    return pd.DataFrame(rows)


def _placement(results: pd.DataFrame) -> tuple[str, str, str]:
    table = placement_table(results)
    if table.empty:
        return "-", NOT_RUN, "the obstacle-placement study is not in this run"
    counts = table.outcome.value_counts()
    hits = int(counts.get(SS_STUCK_MS_CONVERGES, 0))
    ours = "; ".join(f"{k}: {v}" for k, v in counts.items()) + f" (of {len(table)} positions)"
    where = "see the obstacle-placement map under The paper's open questions"
    if hits:
        return ours, REPRODUCED, f"{hits} position{'s' if hits != 1 else ''}; {where}"
    return ours, NOT_REPRODUCED, f"no position; {where}"


def placement_answer(table: pd.DataFrame) -> str:
    """Where, if anywhere, the paper's Figs. 8-9 claim holds."""
    if table.empty:
        return ""
    hits = table[table.outcome == SS_STUCK_MS_CONVERGES]
    counts = ", ".join(f"{k}: {v}" for k, v in table.outcome.value_counts().items())
    if hits.empty:
        return (f"Over {len(table)} obstacle positions ({counts}; getting past: converging or ending within "
                f"{NEAR_GOAL:g} m of the goal), single shooting is never held back where multiple shooting gets "
                "past: the paper's claim holds nowhere in this region.")
    where = ", ".join(f"({r.along:.1f}, {r[2]:+.2f} m)" for r in hits.itertuples())
    return (f"Over {len(table)} obstacle positions ({counts}; getting past: converging or ending within "
            f"{NEAR_GOAL:g} m of the goal), the paper's claim holds at {where} (along, across).")


def terminal_table(results: pd.DataFrame) -> pd.DataFrame:
    """fig8-9 without and with the terminal cost, for SS and MS."""
    rows = []
    for scenario, weight in (("fig8-9", "none"), ("fig8-9-terminal", f"diag{TERMINAL_WEIGHT}")):
        for solver in ("ipopt-ss", "ipopt-ms"):
            ep = _ep(results, scenario, solver)
            if ep is not None:
                rows.append({"terminal weight": weight, "backend": solver, "termination": str(ep.termination),
                             "steps": int(ep.steps), "final error [m]": float(ep.final_error),
                             "final x [m]": float(ep.final_x), "final y [m]": float(ep.final_y)})
    return pd.DataFrame(rows)


def terminal_answer(table: pd.DataFrame) -> str:
    """The two terminal-cost questions, answered in one sentence from ``table``."""
    if table.empty:
        return ""
    with_p = table[table["terminal weight"] != "none"]
    without = table[table["terminal weight"] == "none"]
    if with_p.empty or without.empty:
        return ""
    gone = bool((with_p.termination == Status.CONVERGED).all())
    same = len(with_p) == 2 and abs(with_p["final x [m]"].diff().iloc[-1]) + abs(
        with_p["final y [m]"].diff().iloc[-1]) < 1e-3
    return (f"With the terminal cost the stall {'disappears' if gone else 'remains'}: final error "
            f"{without['final error [m]'].max():.4f} m without it, "
            f"{with_p['final error [m]'].max():.4f} m with it; "
            f"single and multiple shooting then {'end at the same point' if same else 'end at different points'}.")


def substeps_table(results: pd.DataFrame) -> pd.DataFrame:
    """fig8-9 with ipopt-ms for k = 0 (the paper's formulation) and each k of the substep study."""
    rows = []
    base = _ep(results, "fig8-9", "ipopt-ms")
    eps = [(0, base)] if base is not None else []
    sub = results[(results.scenario == "fig8-9-substeps") & (results.solver == "ipopt-ms")]
    eps += [(int(str(r.variant).split("=")[1]), r) for _, r in sub.iterrows()]
    for k, ep in sorted(eps, key=lambda kv: kv[0]):
        depth = float(ep.get("collision_depth", max(0.0, -ep.min_clearance)))
        rows.append({"k": k, "collision": bool(ep.collided), "cut [mm]": depth * 1e3,
                     "where": str(ep.get("collision_at", "")) or "-",
                     "median step [ms]": float(ep.solve_time_median_s) * 1e3, "termination": str(ep.termination)})
    df = pd.DataFrame(rows)
    if not df.empty and (df.k == 0).any():
        df["times k = 0"] = df["median step [ms]"] / float(df.loc[df.k == 0, "median step [ms]"].iloc[0])
    return df


def substeps_answer(table: pd.DataFrame) -> str:
    """The smallest k with no collision, and what it costs per step."""
    if table.empty or "times k = 0" not in table:
        return ""
    clear = table[~table.collision & (table.k > 0)]
    if clear.empty:
        cuts = ", ".join(f"k = {int(r.k)} by {r['cut [mm]']:.3g} mm" for _, r in table.iterrows() if r.collision)
        return (f"No k up to {int(table.k.max())} keeps the path clear between samples (the exact continuous "
                f"check: {cuts}).")
    k = clear.iloc[0]
    later = table[(table.k > k.k) & table.collision]
    again = ", ".join(str(int(v)) for v in later.k)
    tail = (f" (k = {again} cut again, by at most {later['cut [mm]'].max():.3g} mm: a different path, and "
            "points between the substeps)" if not later.empty else "")
    return (f"The smallest k with no collision is {int(k.k)}: its median step takes "
            f"{k['median step [ms]']:.2f} ms, {k['times k = 0']:.1f} times the paper's formulation{tail}.")


def claims_table(results: pd.DataFrame, steps: pd.DataFrame | None,
                 prediction: pd.DataFrame | None) -> pd.DataFrame:
    """Paper vs mpcbench: one row per claim with the paper's figure, ours and a verdict."""
    rows = []
    for c in CLAIMS:
        ours, verdict, reason = c.check(results, steps, prediction)
        rows.append({"figure": c.figure, "claim": c.claim, "paper": c.paper, "mpcbench": ours,
                     "verdict": verdict, "reason": reason})
    return pd.DataFrame(rows)


# -- Euler vs RK4 open-loop prediction error -------------------------------------------------
PRIMARY_MANEUVER = "fig7 first MPC plan"


def _maneuvers(n: int) -> dict[str, np.ndarray]:
    """Control sequences of length ``n`` whose predictions are compared.

    The verdict uses the MPC's own first plan of fig7 at that N (what the controller
    predicts in practice); a constant turn is shown beside it.
    """
    turn = np.tile([0.6, math.pi / 8], (n, 1))
    return {PRIMARY_MANEUVER: _fig7_plan(n), "constant turn (v=0.6, omega=pi/8)": turn}


def _fig7_plan(n: int) -> np.ndarray:
    """The first open-loop plan of fig7 (ipopt-ms) at horizon ``n``."""
    sc = builtin("fig7")[0].with_(horizon=n)
    backend = registry.create("ipopt-ms")
    backend.setup(sc.problem)
    return np.asarray(backend.solve(np.array(sc.start), np.array(sc.problem.goal)).u_plan)


def prediction_error_study(horizons: tuple[int, ...] = PREDICTION_HORIZONS) -> pd.DataFrame:
    """Open-loop prediction error of Euler and RK4 against the exact unicycle solution.

    For each horizon N and control sequence, the states predicted by each integrator are
    compared with the exact flow at every node; the table keeps the largest and the final
    position error.
    """
    sc = builtin("fig7")[0]
    model, dt = sc.problem.dynamics, sc.problem.dt
    assert model.exact_flow is not None
    steppers = {name: discretize(model, name, dt) for name in ("euler", "rk4")}
    rows: list[dict[str, Any]] = []
    for n in horizons:
        for maneuver, us in _maneuvers(n).items():
            exact = [np.array(sc.start)]
            for u in us:
                exact.append(model.exact_flow(exact[-1], u, dt))
            for name, F in steppers.items():
                pred = [np.array(sc.start)]
                for u in us:
                    pred.append(np.asarray(F(pred[-1], u)).ravel())
                err = np.hypot(*(np.array(pred)[:, :2] - np.array(exact)[:, :2]).T)
                rows.append({"maneuver": maneuver, "integrator": name, "horizon": n,
                             "max_position_error": float(err.max()),
                             "final_position_error": float(err[-1])})
    return pd.DataFrame(rows)
