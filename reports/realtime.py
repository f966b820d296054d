"""Closed loops as a robot lives them: real time, noise and mismatch, tracking.

The real-time section shows success against a step's compute budget, per backend, and where
each breaks; then the backends ranked under noise and mismatch, and how each followed a track.
"""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpcbench.reports.document import Block, Figure, Heading, Image, Table, Text
from mpcbench.reports.plots import backend_lines, plain_log_ticks, png

FORMATS = {"reached [%]": ".0f", "success [%]": ".0f", "cost vs reference": ".3f", "best [%]": ".0f",
           "misses [%]": ".1f", "longest streak": ".0f", "holds from [ms]": "sig3"}


def budgeted(results: pd.DataFrame) -> pd.DataFrame:
    """The episodes run under a compute budget."""
    if "budget_ms" not in results:
        return results.iloc[:0]
    return results[results.budget_ms.notna()]


def budget_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per backend, computer (``cpu_factor``), overrun policy and budget: success, misses, longest streak."""
    eps = budgeted(results)
    keys = ["solver", "cpu_factor", "on_overrun", "budget_ms"]
    clean = eps.converged & ~eps.collided
    ended = eps.longest_miss_streak >= eps.horizon  # a horizon of misses in a row ends the loop
    table = eps.assign(share=eps.budget_misses.clip(lower=0) / eps.steps.clip(lower=1), clean=clean,
                       ended=ended).groupby(
        keys, sort=True).agg(episodes=("status", "size"), reached=("clean", lambda s: 100.0 * float(s.mean())),
                             success=("succeeded", lambda s: 100.0 * float(s.mean())),
                             cost=("cost_vs_reference", "median"),
                             misses=("share", lambda s: 100.0 * float(s.mean())),
                             streak=("longest_miss_streak", "max"),
                             overrun=("ended", "sum")).reset_index()
    return table.rename(columns={"reached": "reached [%]", "success": "success [%]", "cost": "cost vs reference",
                                 "misses": "misses [%]", "streak": "longest streak", "overrun": "ended by misses"})


def breaks(table: pd.DataFrame) -> pd.DataFrame:
    """Per backend and computer: the smallest budget from which it reaches the goal as often as at its best.

    ``holds from [ms]``: NaN when it never reaches it; ``best [%]``: that share.
    """
    rows = []
    for key, line in table.groupby(["solver", "cpu_factor", "on_overrun"], sort=True):
        line = line.sort_values("budget_ms")
        success = line["reached [%]"].to_numpy()
        best = float(success.max())
        holds = np.flatnonzero(np.minimum.accumulate(success[::-1])[::-1] >= best - 1e-9)
        first = float(line.budget_ms.iloc[holds[0]]) if best > 0 and holds.size else float("nan")
        rows.append(dict(zip(["solver", "cpu_factor", "on_overrun"], key, strict=True))
                    | {"best [%]": best, "holds from [ms]": first,
                       "fails at [ms]": ", ".join(f"{b:g}" for b, s in zip(line.budget_ms, success, strict=True)
                                                  if s < best - 1e-9) or "-"})
    return pd.DataFrame(rows)


def sweep_figure(table: pd.DataFrame) -> Image:
    """Success against the budget (log axis), a line per backend, a panel per computer."""
    panels = list(table.groupby(["cpu_factor", "on_overrun"], sort=True))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.6 * len(panels), 3.8), squeeze=False)
    for ax, ((factor, policy), sub) in zip(axes[0], panels, strict=True):
        backend_lines(ax, sub, "budget_ms", "reached [%]")
        ax.set_xscale("log")
        plain_log_ticks(ax.xaxis)
        ax.set_xlabel("budget per step [ms]")
        ax.set_ylabel("goal reached cleanly [%]")
        ax.set_ylim(-5, 105)
        ax.set_title(f"cpu_factor {factor:g}, on overrun: {policy}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5)
    return png(fig)


NOISY = ("process_noise", "measurement_noise", "plant_params", "actuator_gain", "delay_steps")


def robust_table(results: pd.DataFrame, meta: dict[str, Any]) -> pd.DataFrame:
    """Per backend over the episodes with noise or a plant unlike the model: ranked by success, then cost."""
    lived = {label for label, cfg in meta.get("scenarios", {}).items() if any(cfg.get(k) for k in NOISY)}
    labels = results.scenario + np.where(results.variant.fillna("") != "", "[" + results.variant + "]", "")
    eps = results[labels.isin(lived).to_numpy()]
    if eps.empty:
        return pd.DataFrame()
    table = eps.assign(clean=eps.converged & ~eps.collided).groupby("solver", sort=True).agg(
        episodes=("status", "size"), success=("succeeded", lambda s: 100.0 * float(s.mean())),
        reached=("clean", lambda s: 100.0 * float(s.mean())), cost=("cost_vs_reference", "median"),
        clearance=("min_clearance", "min")).reset_index()
    table = table.sort_values(["success", "reached", "cost"], ascending=[False, False, True], kind="stable")
    return table.rename(columns={"solver": "backend", "success": "success [%]", "reached": "reached [%]",
                                 "cost": "cost vs reference", "clearance": "min clearance"})


def robust_section(results: pd.DataFrame, meta: dict[str, Any]) -> list[Block]:
    """The backends ranked under noise and mismatch, or nothing when no scenario has them."""
    table = robust_table(results, meta)
    if table.empty:
        return []
    return [Heading("Under noise and mismatch"),
            Text("The episodes whose plant is noisy or unlike the controller's model (their assumptions say how), "
                 "ranked by success, then by goal reached, then by the median closed-loop cost over the "
                 "reference's. Every backend of a scenario meets the same noise sequence (`noise_seed`), and "
                 "the reference runs under it too, so the differences are the solvers'."),
            Table("Backends under noise and mismatch", table,
                  formats=FORMATS | {"min clearance": ".4f"})]


def section(results: pd.DataFrame, backends: dict[str, dict[str, object]]) -> list[Block]:
    """The section, or nothing when no episode ran under a budget."""
    eps = budgeted(results)
    if eps.empty:
        return []
    table = budget_table(results)
    held = breaks(table)
    factors = sorted(set(eps.cpu_factor))
    limits = pd.DataFrame([{"backend": n, "its own limit": str(backends.get(n, {}).get("time_limit", "?"))}
                           for n in sorted(set(eps.solver))])
    blocks: list[Block] = [
        Heading("Real time"),
        Text("Each step's answer must arrive within its compute budget; one that arrives later is not applied "
             "(the overrun policy's control is, and a horizon of misses in a row ends the episode as `overrun`). "
             "Every solver also gets its own time limit where it has one (below), so that it stops in time. "
             "`reached`: the episode reached the goal without a collision; `success`: the verdict (reached, and "
             "as good as the reference, which runs without a budget under the same noise and plant; real-time "
             "iteration's one QP a step misses its accuracy rule under any budget); `cost vs reference`: the "
             "median closed-loop cost over the reference's; `misses`: the share of an episode's steps whose "
             "answer was not applied; `holds from`: the smallest budget from which the backend reaches the "
             "goal as often as at its best over the sweep, `fails at` the budgets below where it does not. Each "
             "episode's first solve, from a cold start, counts like any other."),
    ]
    if any(f != 1.0 for f in factors):
        blocks.append(Text("With `cpu_factor` F, each measured step time is multiplied by F before the budget is "
                           "applied: a model of a computer F times slower than this one. It scales compute alone "
                           "(not caches, memory or the operating system), so read it as an estimate. To calibrate "
                           "it, run `make bench` on the target computer and here: F is the ratio of their median "
                           "step times."))
    blocks += [Figure("Success against the compute budget", "budget-sweep.png", sweep_figure(table),
                      "a line per backend, one panel per computer model and overrun policy; log scale"),
               Table("Where each backend holds its budget", held, formats=FORMATS),
               Table("Success and misses per budget", table, formats=FORMATS),
               Table("The solvers' own time limits", limits)]
    return blocks


def tracking_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per tracking scenario and backend: how closely it followed the track, and at what cost."""
    if "track" not in results:
        return pd.DataFrame()
    eps = results[results.track.fillna("") != ""]
    if eps.empty:
        return pd.DataFrame()
    table = eps.assign(rms=1e3 * eps.tracking_rms, most=1e3 * eps.tracking_max,
                       median=1e3 * eps.solve_time_median_s)
    table = table.groupby(["scenario", "track", "solver"], sort=True).agg(
        episodes=("status", "size"), success=("succeeded", lambda s: 100.0 * float(s.mean())),
        rms=("rms", "median"), most=("most", "max"), cost=("closed_loop_cost", "median"),
        accurate=("success_rate", "median"), median=("median", "median")).reset_index()
    table = table.sort_values(["scenario", "rms"], kind="stable")
    return table.rename(columns={"solver": "backend", "success": "success [%]", "rms": "tracking rms [mm]",
                                 "most": "tracking max [mm]", "cost": "closed-loop cost",
                                 "accurate": "accurate steps", "median": "median step [ms]"})


def tracking_section(results: pd.DataFrame) -> list[Block]:
    """How each backend followed each track, or nothing when no scenario has one."""
    table = tracking_table(results)
    if table.empty:
        return []
    return [Heading("Tracking"),
            Text("Episodes that follow a track: the stage cost of node k takes the track's pose at time t + k dt, "
                 "and the loop may end only after the track does (then within tol of its last pose). "
                 "`tracking rms` and `tracking max`: the distance of the robot's position from the track's at "
                 "each step while the track lasts (the median over episodes, and the largest); `closed-loop "
                 "cost`: the stage cost against the moving reference, summed along the applied trajectory. "
                 "Backends that solve the same problem exactly follow the same path; a backend far from them "
                 "lagged or cut the curve (its trajectory figure shows where)."),
            Table("How each backend followed each track", table,
                  formats=FORMATS | {"tracking rms [mm]": ".2f", "tracking max [mm]": ".2f",
                                     "closed-loop cost": ".3f", "accurate steps": ".2f",
                                     "median step [ms]": "sig3"})]
