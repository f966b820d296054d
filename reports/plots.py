"""Figures in the paper's style, as PNG bytes: trajectories, controls, solve times, prediction error."""

from __future__ import annotations

import io
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Circle

DPI = 100


def png(fig: Figure) -> bytes:
    """Render and close ``fig``; its PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _pose(ax: Any, x: float, y: float, theta: float, color: str, label: str) -> None:
    ax.plot([x], [y], marker="o", color=color, ms=5)
    ax.annotate("", xy=(x + 0.15 * np.cos(theta), y + 0.15 * np.sin(theta)), xytext=(x, y),
                arrowprops={"arrowstyle": "->", "color": color})
    ax.annotate(label, (x, y), textcoords="offset points", xytext=(6, -12), fontsize=8, color=color)


def trajectory(config: dict[str, Any], episodes: list[tuple[str, pd.DataFrame, np.ndarray]],
               show_predictions: bool = True) -> bytes:
    """Closed-loop paths with robot and obstacle circles, and predicted horizons.

    ``episodes`` holds (label, steps of one episode, final state) triples.
    """
    prob = config["problem"]
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for obs in prob["obstacles"]:
        ax.add_patch(Circle((obs["x"], obs["y"]), obs["radius"], color="0.4", alpha=0.8))
        ax.add_patch(Circle((obs["x"], obs["y"]), obs["radius"] + prob["robot_radius"], fill=False,
                            ls=":", color="0.4"))
    for i, (label, steps, final) in enumerate(episodes):
        color = colors[i % len(colors)]
        xs = np.append(steps.x.to_numpy(), final[0])
        ys = np.append(steps.y.to_numpy(), final[1])
        ax.plot(xs, ys, "-", color=color, lw=1.6, label=f"{label} ({len(steps)} steps)")
        every = max(1, len(xs) // 12)
        for x, y in zip(xs[::every], ys[::every], strict=True):
            ax.add_patch(Circle((x, y), prob["robot_radius"], fill=False, color=color, alpha=0.35))
        if show_predictions and "pred_x" in steps:
            for px, py in zip(steps.pred_x.iloc[::every], steps.pred_y.iloc[::every], strict=True):
                ax.plot(px, py, "--", color=color, lw=0.7, alpha=0.6)
    start, goal = config["start"], prob["goal"]
    _pose(ax, start[0], start[1], start[2], "k", "start")
    _pose(ax, goal[0], goal[1], goal[2], "tab:red", "goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return png(fig)


def controls(config: dict[str, Any], episodes: list[tuple[str, pd.DataFrame]]) -> bytes:
    """Applied controls as stairs against time (the paper's Figs. 4-5), with the bounds."""
    prob = config["problem"]
    fig, axes = plt.subplots(2, 1, figsize=(6.4, 4.6), sharex=True)
    for label, steps in episodes:
        for ax, col in zip(axes, ("v", "omega"), strict=True):
            t = np.append(steps.t.to_numpy(), steps.t.to_numpy()[-1] + prob["dt"])
            vals = steps[col].to_numpy()
            ax.stairs(vals, t, label=label, lw=1.4, baseline=None)
    for ax, i, unit in ((axes[0], 0, "v [m/s]"), (axes[1], 1, "omega [rad/s]")):
        for bound in (prob["u_min"][i], prob["u_max"][i]):
            ax.axhline(bound, ls=":", color="0.5", lw=0.8)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("t [s]")
    return png(fig)


def solve_times(steps: pd.DataFrame, dt: float | None = None) -> bytes:
    """Per-step solve time of every episode, one panel per scenario, log scale."""
    names = list(dict.fromkeys(steps.scenario))
    cols = min(3, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        sub = steps[steps.scenario == name]
        episodes = sub.groupby(["variant", "solver"], sort=True)
        if episodes.ngroups <= 12:
            for (variant, solver), ep in episodes:
                label = f"{solver} [{variant}]" if variant else solver
                ax.plot(ep.step, ep.solve_time_s * 1e3, lw=1, label=label)
        else:  # many episodes: per backend, the median over episodes and a 10-90 % band
            for solver, ep in sub.groupby("solver", sort=True):
                q = ep.groupby("step").solve_time_s.quantile([0.1, 0.5, 0.9]).unstack() * 1e3
                line = ax.plot(q.index, q[0.5], lw=1, label=f"{solver} (median of {ep.variant.nunique()})")
                ax.fill_between(q.index, q[0.1], q[0.9], color=line[0].get_color(), alpha=0.2)
        if dt is not None:
            ax.axhline(dt * 1e3, ls=":", color="tab:red", lw=0.8)
        ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("solve time [ms]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.tight_layout()
    return png(fig)


def prediction_error(table: pd.DataFrame) -> bytes:
    """Largest open-loop position error of Euler and RK4 against the exact solution, vs N."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (maneuver, integrator), sub in table.groupby(["maneuver", "integrator"], sort=True):
        style = "-" if integrator == "euler" else "--"
        ax.plot(sub.horizon, sub.max_position_error, style, marker="o", ms=3,
                label=f"{integrator}: {maneuver}")
    ax.set_yscale("log")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("max position error [m]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return png(fig)


def trend(history: pd.DataFrame) -> bytes:
    """Median step time and steps per (scenario, backend) across recorded runs."""
    runs = list(dict.fromkeys(history.run_id))
    first = history.drop_duplicates("run_id").set_index("run_id")
    labels = [f"{first.loc[r, 'commit'] or '-'}\n{str(first.loc[r, 'date'])[5:16]}" for r in runs]
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.5), sharex=True)
    for (scenario, solver), sub in history.groupby(["scenario", "solver"], sort=True):
        x = [runs.index(r) for r in sub.run_id]
        axes[0].plot(x, sub.solve_time_median_s * 1e3, marker="o", ms=3, lw=1, label=f"{scenario} {solver}")
        axes[1].plot(x, sub.steps, marker="o", ms=3, lw=1)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("median step [ms]")
    axes[1].set_ylabel("steps")
    axes[1].set_xticks(range(len(runs)), labels, fontsize=6)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6, ncol=2)
    return png(fig)
