"""Summary metrics of one closed-loop episode, computed from its per-step trace."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np


def steady_mask(steps: int) -> np.ndarray:
    """Which steps are steady-state samples: every one but the first solve.

    The one place the rule is written: it becomes the ``steady`` step column, which the
    summaries, compare and the report all select by.
    """
    mask = np.ones(steps, dtype=bool)
    mask[:1] = False
    return mask


def _stat(values: np.ndarray, fn: str) -> float:
    if values.size == 0:
        return float("nan")
    if fn == "median":
        return float(np.median(values))
    if fn == "p95":
        return float(np.percentile(values, 95))
    return float(np.max(values))


def median_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """A distribution-free interval for the median of ``values``: two order statistics.

    The count of samples below the true median is binomial(n, 1/2), so the j-th and the
    (n - j + 1)-th smallest values bracket it with probability at least ``level`` for the
    largest such j (Conover, Practical Nonparametric Statistics, 3.3). Below six samples no
    pair reaches 95 %: the interval is then the range. NaN for no sample.
    """
    n = values.size
    if n == 0:
        return float("nan"), float("nan")
    ordered = np.sort(values)
    j = _order(n, level)
    return float(ordered[j - 1]), float(ordered[n - j])


@functools.lru_cache(maxsize=1024)
def _order(n: int, level: float) -> int:
    """``median_interval``'s j: P(count <= j - 1) <= (1 - level) / 2, at least 1 (cached: ppf takes 0.2 ms)."""
    from scipy.stats import binom

    return max(int(binom.ppf((1 - level) / 2, n, 0.5)), 1)


def timing_summary(solve_times: np.ndarray, steady: np.ndarray, dt: float) -> dict[str, float | int]:
    """First solve, steady-state median (and its 95 % interval) / p95 / max, deadline misses (solve_time > dt).

    Deadline misses count every step, the first included: a controller has to answer then too.
    """
    rest = solve_times[steady]
    low, high = median_interval(rest)
    return {
        "first_solve_time_s": float(solve_times[0]) if solve_times.size else float("nan"),
        "solve_time_median_s": _stat(rest, "median"),
        "solve_time_median_low_s": low,
        "solve_time_median_high_s": high,
        "solve_time_p95_s": _stat(rest, "p95"),
        "solve_time_max_s": _stat(rest, "max"),
        "solve_time_total_s": float(np.sum(solve_times)),
        "deadline_misses": int(np.sum(solve_times > dt)),
    }


def path_summary(
    positions: np.ndarray, controls: np.ndarray, dt: float, clearances: np.ndarray
) -> dict[str, float]:
    """Path length of the densely sampled plant path, control effort and variation, smallest clearance.

    ``control_effort`` is ``sum_k ||u_k||^2 dt``; ``control_variation`` is
    ``sum_k ||u_k - u_(k-1)||_2``, how much the applied controls jump (chattering shows here
    before it shows in the path); ``min_clearance`` is ``inf`` without obstacles.
    """
    length = float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))) if len(positions) > 1 else 0.0
    effort = float(np.sum(controls**2) * dt) if controls.size else 0.0
    variation = float(np.sum(np.linalg.norm(np.diff(controls, axis=0), axis=1))) if len(controls) > 1 else 0.0
    return {
        "path_length": length,
        "control_effort": effort,
        "control_variation": variation,
        "min_clearance": float(np.min(clearances)) if clearances.size else float("inf"),
    }


def is_stuck(errors: list[float], window: int, tol: float) -> bool:
    """True when the last ``window`` errors never beat the best earlier error by ``tol``."""
    if window <= 0 or len(errors) <= window:
        return False
    return min(errors[-window:]) > min(errors[:-window]) - tol


def iteration_summary(iterations: np.ndarray, success: list[bool]) -> dict[str, Any]:
    """Mean and max solver iterations, and how many steps the solver did not succeed.

    A negative count means the solver does not report iterations: such steps are left out
    (the mean is NaN and the max -1 when no step reported any).
    """
    failures = [i for i, ok in enumerate(success) if not ok]
    known = iterations[iterations >= 0]
    return {
        "solver_iterations_mean": float(np.mean(known)) if known.size else float("nan"),
        "solver_iterations_max": int(np.max(known)) if known.size else -1,
        "solver_failures": len(failures),
        "first_failed_step": failures[0] if failures else -1,
    }
