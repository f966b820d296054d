"""Change points in the history: where a series of recorded runs shifted, and by how much.

A *series* is one scenario, variant and backend on one machine (``history.machine_name``:
its given name, else its CPU and cores), its runs in date order, numbered from 1. Runs of
two machines never share a series; where Python or a package version changes inside a
series, ``environment_changes`` says at which run.

Each metric of a series is searched for shifts in its mean with ruptures' PELT (least
squares, segments of at least ``MIN_RUNS`` runs), on the series divided by its own noise,
with a penalty of ``PENALTY`` log n per change. The noise is measured on the series: the
largest of the spread of run-to-run differences (their median absolute value, a figure a
shift does not move), the runs' own 95 % intervals of their median step time where
recorded, and a floor below which no change matters (``Metric.floor``). Each shift found is
then tested against the spread of the runs about the segments' means (Student's t at
``LEVEL``, pooled over the series): only a shift that passes is reported, with the ratio of
the mean after it to the mean before and that interval. Step time and steps are searched
in log scale (a ratio is a shift there); success and the share of accurate steps as they
are. On simulated series of 8 to 30 runs with log-normal noise of 3 to 25 %, this flags a
change in at most 2 % of series that did not change, and finds a 1.6x slowdown at its run
in 95 % of series of 12 runs or more at 10 % noise (``tests/test_changes.py``).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import t as student_t

SERIES = ["scenario", "variant", "solver", "machine"]
MIN_RUNS = 3  # runs on each side of a change: one or two odd runs are not a shift
PENALTY = 5.0  # times log(n), per change point, on the series in units of its noise
Z95 = 1.959964
LEVEL = 0.999  # of the test each shift found must pass


@dataclass(frozen=True)
class Metric:
    """A recorded column searched for change points."""

    column: str
    log: bool  # searched in log scale (ratios) rather than as it is
    floor: float  # the smallest noise assumed: in log units for a log metric, else in the column's units


METRICS = {
    "step_time": Metric("solve_time_median_s", True, 0.01),  # the median step time
    "steps": Metric("steps", True, 0.005),  # closed-loop steps
    "success": Metric("succeeded", False, 0.05),
    "accuracy": Metric("success_rate", False, 0.01),  # the share of accurate steps
}


def series(history: pd.DataFrame) -> pd.DataFrame:
    """The history's rows with their series' position (``position``, from 1) in date order."""
    df = history.copy()
    if df.empty:
        return df.assign(position=pd.Series(dtype="int64"))
    for col in ("variant", "machine"):
        df[col] = df[col].fillna("") if col in df else ""
    df = df.sort_values(["date", "run_id"], kind="stable")
    df["position"] = df.groupby(SERIES, sort=False).cumcount() + 1
    return df.reset_index(drop=True)


def _values(sub: pd.DataFrame, metric: Metric) -> np.ndarray:
    y = pd.to_numeric(sub[metric.column], errors="coerce").to_numpy(dtype=float)
    if metric.log:
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.where(y > 0, np.log(y), np.nan)
    return y


def noise(y: np.ndarray, metric: Metric, within: float = 0.0) -> float:
    """The series' noise: run-to-run spread (robust to a shift), the runs' own spread, or the floor."""
    d = np.abs(np.diff(y))
    spread = 1.4826 * float(np.median(d)) / math.sqrt(2) if d.size else 0.0
    return max(spread, within, metric.floor)


def _within(sub: pd.DataFrame, metric: Metric) -> float:
    """Typical width of the runs' own 95 % intervals of the median step time, as a standard deviation in log."""
    if metric.column != "solve_time_median_s" or "solve_time_median_low_s" not in sub:
        return 0.0
    lo = pd.to_numeric(sub.solve_time_median_low_s, errors="coerce").to_numpy(dtype=float)
    hi = pd.to_numeric(sub.solve_time_median_high_s, errors="coerce").to_numpy(dtype=float)
    ok = (lo > 0) & (hi > 0)
    return float(np.median(np.log(hi[ok] / lo[ok]) / (2 * Z95))) if ok.any() else 0.0


def breakpoints(y: np.ndarray, sigma: float) -> list[int]:
    """Where the mean of ``y`` shifts (indices of the first value after each shift), by PELT."""
    import ruptures

    n = y.size
    if n < 2 * MIN_RUNS:
        return []
    algo = ruptures.Pelt(model="l2", min_size=MIN_RUNS, jump=1).fit((y / sigma).reshape(-1, 1))
    return [int(b) for b in algo.predict(pen=PENALTY * math.log(n))[:-1]]


def residual_noise(y: np.ndarray, edges: list[int], floor: float) -> tuple[float, int]:
    """The spread of ``y`` about its segments' means (pooled) and its degrees of freedom."""
    parts = [y[a:b] - np.mean(y[a:b]) for a, b in itertools.pairwise(edges)]
    dof = y.size - len(parts)
    ss = float(sum(np.sum(p**2) for p in parts))
    return max(math.sqrt(ss / dof) if dof > 0 else 0.0, floor), max(dof, 1)


def _ratio(before: np.ndarray, diff: float, half: float, metric: Metric) -> tuple[float, float, float]:
    """Ratio after / before of the segment means (``diff`` apart), with its interval (``diff`` +- ``half``)."""
    if metric.log:
        return math.exp(diff), math.exp(diff - half), math.exp(diff + half)
    base = float(np.mean(before))
    if base <= 0:
        return math.nan, math.nan, math.nan
    return (base + diff) / base, (base + diff - half) / base, (base + diff + half) / base


def _changes_of(sub: pd.DataFrame, name: str, metric: Metric) -> list[dict[str, Any]]:
    sub = sub[pd.to_numeric(sub[metric.column], errors="coerce").notna()] if metric.column in sub else sub.iloc[:0]
    y = _values(sub, metric)
    keep = np.isfinite(y)
    sub, y = sub[keep], y[keep]
    if y.size < 2 * MIN_RUNS:
        return []
    within = _within(sub, metric)
    cuts = breakpoints(y, noise(y, metric, within))
    edges = [0, *cuts, y.size]
    # each shift is then tested against the spread about the segments found (Student's t at LEVEL)
    resid, dof = residual_noise(y, edges, max(metric.floor, within))
    crit = float(student_t.ppf(1 - (1 - LEVEL) / 2, dof))
    out = []
    for i, cut in enumerate(cuts):
        before, after = y[edges[i]:cut], y[cut:edges[i + 2]]
        diff = float(np.mean(after) - np.mean(before))
        half = crit * resid * math.sqrt(1 / before.size + 1 / after.size)
        if abs(diff) <= half:
            continue
        ratio, lo, hi = _ratio(before, diff, half, metric)
        first, last_before = sub.iloc[cut], sub.iloc[cut - 1]
        out.append({"metric": name, "first_run": int(first.position), "ratio": ratio, "ci_low": lo, "ci_high": hi,
                    "noise": resid, "date": str(first.date), "run_id": str(first.run_id),
                    "commit_before": str(last_before.get("commit") or ""),
                    "commit": str(first.get("commit") or ""),
                    "before": _shown(before, metric), "after": _shown(after, metric),
                    "window": (str(sub.date.iloc[edges[i]]), str(sub.date.iloc[edges[i + 2] - 1]))})
    return out


def _shown(y: np.ndarray, metric: Metric) -> float:
    m = float(np.mean(y))
    return math.exp(m) if metric.log else m


def changes(history: pd.DataFrame, metrics: tuple[str, ...] = tuple(METRICS)) -> pd.DataFrame:
    """Every change point of every series and metric, one row each (see the module)."""
    df = series(history)
    rows = []
    for key, sub in df.groupby(SERIES, sort=True):
        for name in metrics:
            for c in _changes_of(sub, name, METRICS[name]):
                row = dict(zip(SERIES, key, strict=True)) | c
                ratio, count = machine_shift(df, row)
                rows.append(row | {"machine_ratio": ratio, "machine_series": count})
    cols = [*SERIES, "metric", "first_run", "ratio", "ci_low", "ci_high", "noise", "date", "run_id",
            "commit_before", "commit", "before", "after", "machine_ratio", "machine_series"]
    return pd.DataFrame(rows, columns=cols)


def machine_shift(df: pd.DataFrame, change: dict[str, Any]) -> tuple[float, int]:
    """How the machine's other backends moved across a change: the median of their series' ratios, and how many.

    Each series of another backend on the machine with at least 2 runs on each side of the change's date,
    within the change's window (the runs of the two segments it parts), gives the ratio of its
    mean after to its mean before (in the metric's scale). A backend that alone became slower
    shows a ratio here near 1; a machine that became slower, one near the change's own.
    """
    metric = METRICS[change["metric"]]
    lo, hi = change["window"]
    near = df[((df.solver != change["solver"]) & (df.machine == change["machine"])
               & (df.date >= lo) & (df.date <= hi)).to_numpy(dtype=bool)]
    ratios = []
    for _, other in near.groupby(SERIES, sort=False):
        y = _values(other, metric)
        after = (other.date >= change["date"]).to_numpy()
        ok = np.isfinite(y)
        before_y, after_y = y[ok & ~after], y[ok & after]
        if before_y.size < 2 or after_y.size < 2:
            continue
        if metric.log:
            ratios.append(math.exp(float(np.mean(after_y) - np.mean(before_y))))
        elif np.mean(before_y) > 0:
            ratios.append(float(np.mean(after_y) / np.mean(before_y)))
    return (float(np.median(ratios)) if ratios else math.nan), len(ratios)


def environment(row: pd.Series) -> dict[str, str]:
    """A run's Python and package versions, as one mapping."""
    try:
        packages = json.loads(row.get("packages") or "{}")
    except (TypeError, ValueError):
        packages = {}
    return {"python": str(row.get("python") or "?")} | {str(k): str(v) for k, v in packages.items()}


def environment_changes(sub: pd.DataFrame) -> list[tuple[int, str]]:
    """(position, what changed) for each run of one series whose Python or packages differ from the run before."""
    out = []
    prev: dict[str, str] | None = None
    for _, row in sub.iterrows():
        env = environment(row)
        if prev is not None and env != prev:
            changed = [f"{k} {prev.get(k, 'absent')} -> {env.get(k, 'absent')}"
                       for k in sorted(set(prev) | set(env)) if prev.get(k) != env.get(k)]
            out.append((int(row.position), ", ".join(changed)))
        prev = env
    return out


def as_json(found: pd.DataFrame) -> list[dict[str, Any]]:
    """The change points as plain objects (``history --changes --json``)."""
    def plain(v: Any) -> Any:
        v = v.item() if hasattr(v, "item") else v
        return None if isinstance(v, float) and not math.isfinite(v) else v

    keep = [*SERIES[:3], "machine", "metric", "first_run", "ratio", "ci_low", "ci_high", "date", "run_id",
            "commit_before", "commit", "machine_ratio", "machine_series"]
    return [{k: plain(r[k]) for k in keep} for r in found.to_dict("records")]


def label(row: Any) -> str:
    """A series as one name: ``scenario[variant] backend @ machine``."""
    name = f"{row['scenario']}[{row['variant']}]" if row["variant"] else str(row["scenario"])
    return f"{name} {row['solver']} @ {row['machine']}"


def table(found: pd.DataFrame) -> pd.DataFrame:
    """The change points as ``history --changes`` prints them: series, first run after, ratio, commit range."""
    rows = []
    for r in found.to_dict("records"):
        interval = (f"x{r['ratio']:.3g} [{r['ci_low']:.3g}, {r['ci_high']:.3g}]" if math.isfinite(r["ratio"])
                    else f"{r['before']:.3g} -> {r['after']:.3g}")
        others = (f"x{r['machine_ratio']:.3g} ({r['machine_series']})" if r["machine_series"] else "\u2014")
        rows.append({"series": label(r), "metric": r["metric"],
                     "first run after": f"{r['first_run']} ({r['date'][:16]})", "ratio [99.9 %]": interval,
                     "other backends on the machine": others,
                     "commits": f"{(r['commit_before'] or '-')[:7]}..{(r['commit'] or '-')[:7]}"})
    return pd.DataFrame(rows, columns=["series", "metric", "first run after", "ratio [99.9 %]",
                                       "other backends on the machine", "commits"])
