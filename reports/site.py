"""The results site: a static folder that shows every series of a history database, opened from disk.

    mpcbench site runs/site --db runs/history.sqlite [--check]

- ``index.html``: per machine, a table of scenarios (rows) by backends (columns); each cell
  a sparkline of the median step time over the series' runs, red ticks where it shifted
  (``bench/judge/changes.py``), orange where steps, success or accuracy did; then every
  change point found, linked to its series.
- ``series/<name>.html``: one series (scenario, variant, backend, machine): its median step
  time with the run's 95 % interval, steps, success and share of accurate steps, run by run
  in date order, labelled by commit; the change points drawn and listed; where Python or a
  package version changed inside the series, marked and listed; every run with a link to its
  report where its run folder is still there.

Everything is embedded (figures as PNG data, sparklines as SVG): the folder opens offline.
``mpcbench.bench.api.write_site`` finds the changes and writes these pages into the folder.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import html
import json
import math
import os
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpcbench.reports import html as htmllib
from mpcbench.reports.document import Bullets, Document, Figure, Heading, Table, Text, plural
from mpcbench.reports.plots import plain_log_ticks, png

SERIES_DIR = "series"
SERIES = ("scenario", "variant", "solver", "machine")  # what a series is (bench.judge.changes.SERIES)
SPARK_W, SPARK_H = 132, 30


def slug(key: tuple[str, ...]) -> str:
    """A series' page name: readable, one file name, unique by a hash of the whole key."""
    text = re.sub(r"[^A-Za-z0-9=.,+-]+", "_", "__".join(key)).strip("_")[:80]
    return f"{text}-{hashlib.sha256(repr(key).encode()).hexdigest()[:8]}.html"


def _name(scenario: str, variant: str) -> str:
    return f"{scenario}[{variant}]" if variant else scenario


def sparkline(times: np.ndarray, shifts: list[int], others: list[int]) -> str:
    """An inline SVG of a series' median step times (log scale); ticks at the runs that began a shift."""
    n = times.size
    ok = np.isfinite(times) & (times > 0)
    if not ok.any():
        return '<span class="na">no times</span>'
    y = np.log(np.where(ok, times, np.nan))
    lo, hi = np.nanmin(y), np.nanmax(y)
    span = hi - lo if hi > lo else 1.0
    xs = np.linspace(4, SPARK_W - 4, n) if n > 1 else np.array([SPARK_W / 2])
    ys = SPARK_H - 4 - (y - lo) / span * (SPARK_H - 8)
    pts = " ".join(f"{x:.1f},{v:.1f}" for x, v, good in zip(xs, ys, ok, strict=True) if good)
    marks = "".join(f'<line x1="{(xs[p - 1] + xs[p - 2]) / 2:.1f}" x2="{(xs[p - 1] + xs[p - 2]) / 2:.1f}" '
                    f'y1="0" y2="{SPARK_H}" stroke="{color}" stroke-width="2"/>'
                    for ps, color in ((others, "#e39b1a"), (shifts, "#c62828")) for p in ps if 1 < p <= n)
    last = f'<circle cx="{xs[-1]:.1f}" cy="{ys[-1]:.1f}" r="2.2" fill="#1f4e9c"/>' if ok[-1] else ""
    return (f'<svg class="spark" width="{SPARK_W}" height="{SPARK_H}" viewBox="0 0 {SPARK_W} {SPARK_H}" '
            f'role="img" aria-label="median step time over {n} runs">{marks}'
            f'<polyline fill="none" stroke="#1f4e9c" stroke-width="1.3" points="{pts}"/>{last}</svg>')


def _ms(value: float) -> str:
    return f"{value * 1e3:.3g} ms" if math.isfinite(value) else "\u2014"


def _grid(machine: str, sub: pd.DataFrame, found: pd.DataFrame) -> str:
    """The index's table of one machine: scenarios by backends, a sparkline per cell."""
    solvers = sorted(sub.solver.unique())
    rows = []
    for (scenario, variant), part in sub.groupby(["scenario", "variant"], sort=True):
        cells = []
        for solver in solvers:
            s = part[part.solver == solver]
            if s.empty:
                cells.append("<td></td>")
                continue
            key = (str(scenario), str(variant), solver, machine)
            here = found[(found.scenario == scenario) & (found.variant == variant) & (found.solver == solver)]
            shifts = here[here.metric == "step_time"].first_run.astype(int).tolist()
            others = here[here.metric != "step_time"].first_run.astype(int).tolist()
            times = pd.to_numeric(s.solve_time_median_s, errors="coerce").to_numpy(dtype=float)
            note = f"{len(s)} runs, last {_ms(times[-1])}"
            note += f", {plural(len(here), 'change')}" if len(here) else ""
            cells.append(f'<td><a href="{SERIES_DIR}/{slug(key)}">{sparkline(times, shifts, others)}</a>'
                         f'<div class="cellnote nw">{html.escape(note)}</div></td>')
        name = htmllib.inline(_name(str(scenario), str(variant)))
        rows.append(f'<tr><th class="nw">{name}</th>{"".join(cells)}</tr>')
    head = "".join(f'<th class="nw">{htmllib.inline(s)}</th>' for s in solvers)
    return (f'<div class="tbl-title">Median step time per run, oldest left</div><div class="scroll">'
            f'<table class="tbl"><thead><tr><th>scenario</th>{head}</tr></thead><tbody>'
            + "\n".join(rows) + "</tbody></table></div>")


def _machine_table(sub: pd.DataFrame) -> pd.DataFrame:
    runs = sub.drop_duplicates("run_id")
    return pd.DataFrame([{
        "CPU": ", ".join(sorted({str(c) for c in runs.cpu.dropna()})) or "\u2014",
        "cores": ", ".join(sorted({str(int(c)) for c in runs.cores.dropna()})) or "\u2014",
        "Python": ", ".join(sorted({str(p) for p in runs.python.dropna()})) or "\u2014",
        "runs": len(runs), "first": str(runs.date.min())[:16], "last": str(runs.date.max())[:16]}])


def _packages(sub: pd.DataFrame) -> str:
    """Every package version the machine's runs recorded, in the order first seen: ``name a, b``."""
    seen: dict[str, list[str]] = {}
    for text in sub.drop_duplicates("run_id").packages.dropna():
        try:
            packages = json.loads(text)
        except ValueError:
            continue
        for name, version in (packages.items() if isinstance(packages, dict) else []):
            if str(version) not in seen.setdefault(str(name), []):
                seen[str(name)].append(str(version))
    return ", ".join(f"{name} {' / '.join(v)}" for name, v in sorted(seen.items())) or "none recorded"


def _changes_table(found: pd.DataFrame, shown: pd.DataFrame, link_prefix: str) -> Table:
    links = [f"[{label}]({link_prefix}{slug((r['scenario'], r['variant'], r['solver'], r['machine']))})"
             for label, r in zip(shown.series, found.to_dict("records"), strict=True)]
    return Table("Change points (ratio: the mean after the change over the mean before, with its interval)",
                 shown.assign(series=links))


def index(history: pd.DataFrame, found: pd.DataFrame, shown: pd.DataFrame, source: Path) -> str:
    """The index page (``shown``: ``found`` as ``history --changes`` prints it, row for row)."""
    doc = Document("mpcbench results")
    runs = history.drop_duplicates("run_id")
    doc.add(Bullets([f"{plural(len(runs), 'recorded run')} from `{source}`, {str(runs.date.min())[:16]} to "
                     f"{str(runs.date.max())[:16]}; {plural(history.machine.nunique(), 'machine')}, "
                     f"{history.groupby(list(SERIES)).ngroups} series, "
                     f"{plural(len(found), 'change point')} found",
                     f"written {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')}"], box=True),
            Text("Each cell is one series: a scenario and backend on one machine, its runs oldest to newest. "
                 "The line is the median step time (log scale), red ticks mark the run from which it shifted, "
                 "orange ticks a change in steps, success or accurate steps. A series never mixes machines; "
                 "where Python or a package version changed, its page says at which run."))
    blocks = [htmllib.block_html(b, doc) for b in doc.blocks]
    for machine, sub in history.groupby("machine", sort=True):
        h = Heading(f"Machine: {machine}")
        packages = Text(f"Packages (where a version changed: old / new): {_packages(sub)}.")
        blocks += [htmllib.block_html(h, doc), htmllib.table_html(Table("The machine", _machine_table(sub))),
                   htmllib.block_html(packages, doc), _grid(str(machine), sub, found[found.machine == machine])]
    blocks.append(htmllib.block_html(Heading("Change points"), doc))
    if found.empty:
        blocks.append(htmllib.block_html(Text("None found in any series."), doc))
    else:
        blocks.append(htmllib.table_html(_changes_table(found, shown, f"{SERIES_DIR}/")))
    return htmllib.page(doc.title, blocks)


def figure(sub: pd.DataFrame, found: pd.DataFrame, env: list[tuple[int, str]]) -> Figure:
    """One series' metrics over its runs, the change points and environment changes drawn."""
    x = sub.position.to_numpy(dtype=int)
    t = pd.to_numeric(sub.solve_time_median_s, errors="coerce").to_numpy(dtype=float) * 1e3
    lo = pd.to_numeric(sub.get("solve_time_median_low_s"), errors="coerce").to_numpy(dtype=float) * 1e3
    hi = pd.to_numeric(sub.get("solve_time_median_high_s"), errors="coerce").to_numpy(dtype=float) * 1e3
    fig, axes = plt.subplots(4, 1, figsize=(10.0, 8.4), sharex=True)
    err = np.vstack([np.where(np.isfinite(lo), t - lo, 0), np.where(np.isfinite(hi), hi - t, 0)])
    axes[0].errorbar(x, t, yerr=np.clip(err, 0, None), fmt="o-", ms=3.5, lw=1, capsize=2, color="#1f4e9c")
    if np.isfinite(t).any() and (t > 0).any():
        axes[0].set_yscale("log")
        plain_log_ticks(axes[0].yaxis)
    axes[0].set_ylabel("median step [ms]\n(95 % interval)")
    panels = [("steps", "steps"), ("succeeded", "success"), ("success_rate", "accurate steps")]
    for ax, (col, name) in zip(axes[1:], panels, strict=True):
        ax.plot(x, pd.to_numeric(sub[col], errors="coerce").astype(float), "o-", ms=3.5, lw=1, color="#333")
        ax.set_ylabel(name)
    for ax in axes:
        for p in found.first_run:
            ax.axvline(p - 0.5, color="#c62828", ls="--", lw=1.2)
        for p, _ in env:
            ax.axvline(p - 0.5, color="0.45", ls=":", lw=1.2)
        ax.grid(alpha=0.3)
    axes[1].yaxis.get_major_locator().set_params(integer=True)
    for ax in axes[2:]:
        ax.set_ylim(-0.05, 1.05)
    commits = [f"{p}\n{(c or '-')[:7]}" for p, c in zip(x, sub["commit"], strict=True)]
    step = max(1, math.ceil(len(x) / 30))
    axes[-1].set_xticks(x[::step], commits[::step], fontsize=7)
    axes[-1].set_xlabel("run (position in the series) and commit")
    fig.tight_layout()
    caption = "red dashed: the run from which a metric shifted; grey dotted: Python or a package changed"
    return Figure("The series run by run", "series.png", png(fig), caption)


def _report_link(out: object, page_dir: Path) -> str:
    if not isinstance(out, str) or not out:
        return "\u2014"
    report = Path(out) / "report.html"
    if not report.is_file():
        return "gone"
    return f"[report]({Path(os.path.relpath(report, page_dir)).as_posix()})"


def _runs_table(sub: pd.DataFrame, page_dir: Path) -> Table:
    frame = pd.DataFrame({
        "run": sub.position.astype(int), "date": sub.date.astype(str).str[:16],
        "commit": [f"{(c or '-')[:10]}{' (dirty)' if d else ''}" for c, d in zip(sub["commit"], sub.git_dirty,
                                                                              strict=True)],
        "median [ms]": pd.to_numeric(sub.solve_time_median_s, errors="coerce") * 1e3,
        "95 % low": pd.to_numeric(sub.get("solve_time_median_low_s"), errors="coerce") * 1e3,
        "95 % high": pd.to_numeric(sub.get("solve_time_median_high_s"), errors="coerce") * 1e3,
        "steps": sub.steps, "status": sub.status, "succeeded": sub.succeeded.map(
            lambda v: "\u2014" if v is None or v != v else ("yes" if v else "no")),
        "accurate steps": pd.to_numeric(sub.success_rate, errors="coerce"),
        "report": [_report_link(o, page_dir) for o in sub.out]})
    return Table("Runs, oldest first", frame, formats={"median [ms]": "sig3", "95 % low": "sig3",
                                                      "95 % high": "sig3", "steps": "d", "accurate steps": ".2f"})


def series_page(key: tuple[str, ...], sub: pd.DataFrame, found: pd.DataFrame, shown: pd.DataFrame,
                env: list[tuple[int, str]], page_dir: Path) -> str:
    """One series' page (``env``: the runs at which Python or a package changed, and what)."""
    scenario, variant, solver, machine = key
    doc = Document(f"{_name(scenario, variant)} {solver}")
    first = sub.iloc[0]
    doc.add(Bullets([f"machine {machine}: {first.get('cpu') or '?'}, {first.get('cores') or '?'} cores",
                     f"{plural(len(sub), 'run')}, {str(sub.date.iloc[0])[:16]} to {str(sub.date.iloc[-1])[:16]}",
                     f"{plural(len(found), 'change point')}, {plural(len(env), 'change')} of Python or packages"],
                    box=True),
            Text("[All series](../index.html)"), Heading("Over the runs"), figure(sub, found, env))
    doc.add(Heading("Change points"))
    if found.empty:
        doc.add(Text("None found: no metric of this series shifted beyond its noise."))
    else:
        doc.add(_changes_table(found, shown, ""))
    if env:
        doc.add(Heading("Environment changes"),
                Table("Python or package versions that changed, at the run they first appear",
                      pd.DataFrame(env, columns=["run", "changed"])))
    doc.add(Heading("Runs"), _runs_table(sub, page_dir))
    return htmllib.render(doc)


def pages(df: pd.DataFrame, found: pd.DataFrame, shown: pd.DataFrame,
          envs: dict[tuple[str, ...], list[tuple[int, str]]], source: Path, site: Path) -> dict[Path, str]:
    """Every page of the site in folder ``site``, the index first: path -> HTML.

    ``df``: the history with each row's ``position`` in its series; ``found``: its change
    points and ``shown`` the same as printed; ``envs``: per series, its environment changes.
    """
    if df.empty:
        empty = htmllib.page("mpcbench results", ["<p>The history holds no recorded run.</p>"])
        return {site / "index.html": empty}
    out = {site / "index.html": index(df, found, shown, source)}
    for key, sub in df.groupby(list(SERIES), sort=True):
        key = tuple(str(k) for k in key)
        mask = ((found.scenario == key[0]) & (found.variant == key[1]) & (found.solver == key[2])
                & (found.machine == key[3])).to_numpy(dtype=bool)
        page = series_page(key, sub, found[mask], shown[mask], envs.get(key, []), site / SERIES_DIR)
        out[site / SERIES_DIR / slug(key)] = page
    return out
