"""Figures in the paper's style, as PNG bytes: trajectories, controls, solve times, prediction error."""

from __future__ import annotations

import io
import math
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.text import Text
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

from mpcbench.reports.document import Image

DPI = 200  # figures are shown at half their pixel width: sharp on 2x screens
MAX_WIDTH_PX = 2300  # shown at <= 1150 px, inside the report's 1200 px column
plt.rcParams.update({"font.size": 9, "legend.fontsize": 7.5, "xtick.labelsize": 8, "ytick.labelsize": 8,
                     "axes.titlesize": 9.5, "axes.labelsize": 9, "axes.formatter.useoffset": False})


def smallest_font(fig: Figure) -> float:
    """The smallest font size [pt] of any text drawn in ``fig`` (tick labels, legends, annotations)."""
    sizes = [t.get_fontsize() for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    return float(min(sizes)) if sizes else float(plt.rcParams["font.size"])


def close_all() -> None:
    """Close every open figure (after a figure that could not be drawn)."""
    plt.close("all")


def png(fig: Figure) -> Image:
    """Render and close ``fig``: PNG at DPI, or at the dpi that makes it MAX_WIDTH_PX wide if wider.

    Rendered once (a second time only for a figure too wide); the smallest font is read after
    that render, when every tick label exists.
    """
    def render(dpi: float) -> bytes:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
        return buf.getvalue()

    dpi: float = DPI
    data = render(dpi)
    width = int.from_bytes(data[16:20], "big")
    if width > MAX_WIDTH_PX:
        dpi = DPI * MAX_WIDTH_PX / width
        data = render(dpi)
    font = smallest_font(fig)
    plt.close(fig)
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return Image(data, width, height, float(dpi), font)


def plain_log_ticks(axis: Any) -> None:
    """Plain numbers on a log axis (0.5, 1, 2, 5, 10; 1e-08), never 10^k or 2x10^0.

    Call it after the data is drawn: the ticks depend on how many decades the axis spans.
    """
    lo, hi = axis.get_view_interval()
    span = math.log10(hi / lo) if lo > 0 and hi > lo else 99.0
    if span < 0.6:
        axis.set_major_locator(MaxNLocator(nbins=4))
    elif span < 1.6:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 1.5, 2.0, 3.0, 5.0, 7.0)))
    elif span < 4:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    else:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0,)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: plain(v)))
    axis.set_minor_formatter(NullFormatter())


def plain(v: float) -> str:
    """A tick label without an exponent where one is not needed: 1000, 12.5, 0.002, 1e-08."""
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"
    return f"{v:.2g}"  # 1.5e-08 and 2e-08 stay apart


# Line style and marker per drawn backend, so that paths that coincide stay visible.
STYLES: tuple[tuple[Any, str], ...] = (("-", "o"), ((0, (6, 2)), "s"), ((0, (4, 1.5, 1, 1.5)), "^"),
                                       ((0, (1.5, 1.5)), "D"), ((0, (8, 2, 1, 2, 1, 2)), "v"),
                                       ((0, (3, 3)), "P"), ((0, (10, 3)), "X"), ((0, (2, 1)), "*"))
PANELS_PER_ROW = 4


def _pose(ax: Any, x: float, y: float, theta: float | None, color: str, label: str) -> None:
    ax.plot([x], [y], marker="o", color=color, ms=5)
    if theta is not None:  # a model without a heading gets no arrow
        ax.annotate("", xy=(x + 0.15 * np.cos(theta), y + 0.15 * np.sin(theta)), xytext=(x, y),
                    arrowprops={"arrowstyle": "->", "color": color})
    ax.annotate(label, (x, y), textcoords="offset points", xytext=(6, -12), fontsize=8, color=color)


def _scene(ax: Any, config: dict[str, Any]) -> None:
    """Obstacles (filled, and grown by the robot radius, dotted), start and goal poses."""
    prob = config["problem"]
    for obs in prob["obstacles"]:
        ax.add_patch(Circle((obs["x"], obs["y"]), obs["radius"], color="0.4", alpha=0.8))
        ax.add_patch(Circle((obs["x"], obs["y"]), obs["radius"] + prob["robot_radius"], fill=False,
                            ls=":", color="0.4"))
    drawn = track_path(config)
    if drawn is not None:
        ax.plot(drawn[:, 0], drawn[:, 1], "--", color="tab:green", lw=1.0, alpha=0.8, zorder=1)
    start, goal = config["start"], prob["goal"]
    model = config.get("controls") or {}
    (ix, iy), ih = model.get("position", (0, 1)), model.get("heading", 2)  # runs before it: (x, y, theta)
    same = np.allclose([start[ix], start[iy]], [goal[ix], goal[iy]])  # a closed track ends where it began
    _pose(ax, start[ix], start[iy], start[ih] if ih >= 0 else None, "k", "start = goal" if same else "start")
    if not same:
        _pose(ax, goal[ix], goal[iy], goal[ih] if ih >= 0 else None, "tab:red", "goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def track_path(config: dict[str, Any]) -> np.ndarray | None:
    """The positions of a scenario's track (run.json's ``track_path``), or ``None`` without one."""
    path = config.get("track_path")
    return np.asarray(path, dtype=float).reshape(-1, 2) if path else None


def _xy(steps: pd.DataFrame, final: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.append(steps.x.to_numpy(), final[0]), np.append(steps.y.to_numpy(), final[1])


def _counted(episodes: list[tuple[str, pd.DataFrame, np.ndarray]]) -> str:
    """What the overlaid paths are: "3 backends", "1 backend in 8 variants", "2 backends in 5 variants"."""
    backends = list(dict.fromkeys(label.split(" [")[0] for label, *_ in episodes))
    variants = list(dict.fromkeys(label.split(" [", 1)[1] for label, *_ in episodes if " [" in label))
    head = f"{len(backends)} backend{'s' if len(backends) != 1 else ''}"
    return f"{head} in {len(variants)} variants" if len(variants) > 1 else head


def trajectory(config: dict[str, Any], episodes: list[tuple[str, pd.DataFrame, np.ndarray]],
               show_predictions: bool = True) -> tuple[Image, str]:
    """Closed-loop paths, and a caption saying what was drawn.

    ``episodes`` holds (label, steps of one episode, final state) triples. One path: one panel
    with the robot's circle and the predicted horizons every k steps. Several: an overlay
    (a line style and marker per backend, the first drawn widest, so coinciding paths stay
    visible) above one small panel per backend with its robot circles and predicted horizons.
    """
    prob = config["problem"]
    n = len(episodes)
    cols = min(n, PANELS_PER_ROW)
    rows = 0 if n == 1 else -(-n // cols)
    panel_h = 10.5 / cols * 0.75
    fig = plt.figure(figsize=(6.6, 5.2) if n == 1 else (10.5, 5.6 + panel_h * rows))
    grid = fig.add_gridspec(1 + rows, cols, height_ratios=[5.6] + [panel_h] * rows)
    overlay = fig.add_subplot(grid[0, :])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    drew_pred = drew_cut = False
    every_k = 1
    for i, (label, steps, final) in enumerate(episodes):
        color, (ls, marker) = colors[i % len(colors)], STYLES[i % len(STYLES)]
        xs, ys = _xy(steps, final)
        every = max(1, len(xs) // 10)
        every_k = every
        lw = 1.6 if n == 1 else max(0.9, 3.4 - 0.45 * i)
        overlay.plot(xs, ys, ls=ls, color=color, lw=lw, marker=marker, ms=4.5, markevery=(i % every, every),
                     mfc="none" if i % 2 else color, label=f"{label} ({len(steps)} steps)")
        cut = steps[steps.clearance < -1e-6] if "clearance" in steps else steps.iloc[:0]
        for ax in ([overlay] if n == 1 else [overlay, fig.add_subplot(grid[1 + i // cols, i % cols])]):
            if ax is not overlay:
                ax.plot(xs, ys, ls="-", color=color, lw=1.3)
                ax.set_title(label, fontsize=8)
                ax.tick_params(labelsize=7)
            if ax is not overlay or n == 1:
                for x, y in zip(xs[::every], ys[::every], strict=True):
                    ax.add_patch(Circle((x, y), prob["robot_radius"], fill=False, color=color, alpha=0.35))
                if show_predictions and "pred_x" in steps:
                    # on top of the path, in black with the nodes marked: a plan that the loop then
                    # follows lies on the path, and would vanish under it in the path's own colour
                    for px, py in zip(steps.pred_x.iloc[::every], steps.pred_y.iloc[::every], strict=True):
                        ax.plot(px, py, "-", color="k", lw=0.6, alpha=0.45, marker=".", ms=2.5, zorder=4)
                        drew_pred = True
                ax.plot(cut.x, cut.y, "x", color="tab:red", ms=7, mew=1.6)
                drew_cut = drew_cut or not cut.empty
            _scene(ax, config)
    overlay.set_xlabel("x [m]")
    overlay.set_ylabel("y [m]")
    overlay.legend(loc="best")
    fig.tight_layout()
    return png(fig), _caption(config, episodes, drew_pred, drew_cut, every_k)


def _caption(config: dict[str, Any], episodes: list[tuple[str, pd.DataFrame, np.ndarray]], drew_pred: bool,
             drew_cut: bool, every_k: int) -> str:
    """What the trajectory figure drew, in words."""
    n, prob = len(episodes), config["problem"]
    parts = ([f"{_counted(episodes)} overlaid (a line style and marker each), then one panel per path"]
             if n > 1 else [])
    if drew_pred:
        parts.append(f"thin black lines with dots: the predicted horizon (its nodes) every {every_k} steps")
    parts += [f"hollow circles: the robot every {every_k} steps",
              *(["green dashes: the track"] if track_path(config) is not None else [])]
    if prob["obstacles"]:
        parts.append("grey: obstacle, dotted: obstacle grown by the robot radius")
    if drew_cut:
        parts.append("red x: a step whose path cuts into the grown obstacle")
    return "; ".join(parts)


def controls(config: dict[str, Any], episodes: list[tuple[str, pd.DataFrame]]) -> tuple[Image, str]:
    """Applied controls as stairs against time (the paper's Figs. 4-5), with the bounds."""
    prob = config["problem"]
    # run.json records each scenario's control names and units (runs before it: the unicycle's)
    controls = config.get("controls") or {"names": ["v", "omega"], "units": ["m/s", "rad/s"]}
    names, units = list(controls["names"]), list(controls["units"]) or [""] * len(controls["names"])
    fig, axes = plt.subplots(len(names), 1, figsize=(6.6, 2.3 * len(names)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for i, (label, steps) in enumerate(episodes):
        t = np.append(steps.t.to_numpy(), steps.t.to_numpy()[-1] + prob["dt"])
        for ax, col in zip(axes, names, strict=True):
            ax.stairs(steps[col].to_numpy(), t, label=label, lw=max(0.9, 2.6 - 0.5 * i),
                      ls=STYLES[i % len(STYLES)][0], baseline=None)
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        for bound in (prob["u_min"][i], prob["u_max"][i]):
            ax.axhline(bound, ls=":", color="0.5", lw=0.8)
        ax.set_ylabel(f"{name} [{units[i]}]" if units[i] else name)
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    what = "applied controls, held over each step" + (", a line style per backend" if len(episodes) > 1 else "")
    return png(fig), what + "; dotted: the control bounds"


def solve_times(steps: pd.DataFrame, dt: float | None = None) -> Image:
    """Per-step solve time of every episode, one panel per scenario, log scale."""
    names = list(dict.fromkeys(steps.scenario))
    cols = min(3, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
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
        plain_log_ticks(ax.yaxis)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.set_ylabel("solve time [ms]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.tight_layout()
    return png(fig)


def prediction_error(table: pd.DataFrame) -> Image:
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
    ax.legend()
    return png(fig)


def run_labels(history: pd.DataFrame) -> list[str]:
    """One x label per recorded run, oldest first: its date (UTC) and commit, the run id where two coincide."""
    first = history.drop_duplicates("run_id").set_index("run_id")
    labels = []
    for run in dict.fromkeys(history.run_id):
        date = pd.to_datetime(first.loc[run, "date"], utc=True, errors="coerce")
        when = date.strftime("%Y-%m-%d %H:%M") if not pd.isna(date) else str(first.loc[run, "date"])[:16]
        labels.append(f"{when}\n{(first.loc[run, 'commit'] or '-')[:7]}")
    seen: dict[str, int] = {}
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
    runs = list(dict.fromkeys(history.run_id))
    return [f"{lbl}\nrun {runs[i][:6]}" if seen[lbl] > 1 else lbl for i, lbl in enumerate(labels)]


def trend(history: pd.DataFrame) -> Image:
    """Median step time and steps per (scenario, backend) across recorded runs."""
    runs = list(dict.fromkeys(history.run_id))
    labels = run_labels(history)
    fig, axes = plt.subplots(2, 1, figsize=(10.0, 6.5), sharex=True)
    keys = [k for k in ("scenario", "variant", "solver") if k in history]
    for i, (key, sub) in enumerate(history.groupby(keys, sort=True)):
        x = [runs.index(r) for r in sub.run_id]
        label = " ".join(str(k) for k in key if str(k))
        ls = STYLES[(i // 10) % len(STYLES)][0]
        axes[0].plot(x, sub.solve_time_median_s * 1e3, marker="o", ms=3, lw=1, ls=ls, label=label)
        axes[1].plot(x, sub.steps, marker="o", ms=3, lw=1, ls=ls)
    axes[0].set_yscale("log")
    plain_log_ticks(axes[0].yaxis)
    axes[0].set_ylabel("median step [ms]")
    axes[1].set_ylabel("steps")
    axes[1].set_xticks(range(len(runs)), labels, fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(*axes[0].get_legend_handles_labels(), fontsize=7, ncol=4, loc="upper center",
                   bbox_to_anchor=(0.5, -0.25))
    fig.tight_layout()
    return png(fig)


OUTCOME_COLORS = {"both converge": "#2f7d3f", "both pass the obstacle, then stall near the goal": "#6fae7b",
                  "SS held back, MS gets past": "#e3a21a",
                  "MS held back, SS gets past": "#5b7bd6", "both held back": "#b84a4a"}


def placement_map(table: pd.DataFrame) -> tuple[Image, str]:
    """The obstacle-placement study as a map: one cell per obstacle position, coloured by outcome."""
    alongs, acrosses = sorted(set(table["along"])), sorted(set(table["across [m]"]))
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for r in table.itertuples():
        i, j = alongs.index(r.along), acrosses.index(r[2])
        ax.add_patch(plt.Rectangle((i - 0.45, j - 0.45), 0.9, 0.9, color=OUTCOME_COLORS.get(r.outcome, "0.7")))
        ax.annotate(f"SS {r[5]:.3f}\nMS {r[6]:.3f}", (i, j), ha="center", va="center", fontsize=7, color="white")
    ax.set_xlim(-0.5, len(alongs) - 0.5)
    ax.set_ylim(-0.5, len(acrosses) - 0.5)
    ax.set_xticks(range(len(alongs)), [f"{a:.1f}" for a in alongs])
    ax.set_yticks(range(len(acrosses)), [f"{d:+.2f}" for d in acrosses])
    ax.set_xlabel("obstacle centre along the start-goal segment (fraction of its length)")
    ax.set_ylabel("across the segment [m] (+: left)")
    present = [k for k in OUTCOME_COLORS if k in set(table.outcome)]
    handles = [plt.Rectangle((0, 0), 1, 1, color=OUTCOME_COLORS[k]) for k in present]
    ax.legend(handles, present, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=min(3, len(present)) or 1,
              fontsize=7.5)
    fig.tight_layout()
    caption = ("one cell per obstacle position of fig8-9 (same start, goal and radius), coloured by whether "
               "single (SS) and multiple shooting (MS) got past the obstacle (converged, or stalled near the "
               "goal: the table's termination says which); the numbers are their final errors [m]")
    return png(fig), caption


def sweep_table(results: pd.DataFrame) -> pd.DataFrame:
    """Success rate [%] per (generator, knob, knob value, backend) of a difficulty sweep's episodes.

    ``reference [%]``: how often the reference solved those scenarios (NaN without references).
    """
    if "knob" not in results:
        return pd.DataFrame()
    swept = results[results.knob.fillna("") != ""]
    if swept.empty:
        return pd.DataFrame()
    refd = swept.assign(ref_ok=swept.reference_solved.where(swept.reference_status != ""))
    table = refd.groupby(["scenario", "knob", "knob_value", "solver"], sort=True).agg(
        episodes=("status", "size"), success=("succeeded", lambda s: 100.0 * float(s.mean())),
        reference=("ref_ok", lambda s: 100.0 * float(s.mean()) if s.notna().any() else np.nan)).reset_index()
    return table.rename(columns={"success": "success [%]", "reference": "reference [%]"})


def backend_lines(ax: Any, table: pd.DataFrame, x: str, y: str) -> None:
    """``y`` against ``x``, a line per backend (``table.solver``), each in its own style."""
    for i, (solver, line) in enumerate(table.groupby("solver", sort=True)):
        ls, marker = STYLES[i % len(STYLES)]
        ax.plot(line[x], line[y], ls=ls, marker=marker, ms=4, lw=2.2 - 0.2 * (i % 5), label=str(solver))


def sweep(table: pd.DataFrame) -> Image:
    """Success rate against the difficulty knob, a line per backend, one panel per swept generator."""
    panels = list(table.groupby(["scenario", "knob"], sort=True))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.6), squeeze=False)
    for ax, ((name, knob), sub) in zip(axes[0], panels, strict=True):
        backend_lines(ax, sub, "knob_value", "success [%]")
        ref = sub.groupby("knob_value")["reference [%]"].first()
        if ref.notna().any():
            ax.plot(ref.index, ref.to_numpy(), color="black", ls=":", lw=1.2, label="reference")
        ax.set_xlabel(str(knob))
        ax.set_ylabel("success [%]")
        ax.set_ylim(-5, 105)
        ax.set_title(f"{name}: success against {knob}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5)
    return png(fig)
