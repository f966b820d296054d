"""The quality of every step's plan, off the clock: gaps, violations, suboptimality, success.

Run after an episode's closed loop, in the same worker, never inside a timing. Every step's
gaps and violations are measured; ``all`` also measures every step against a reference solve,
``sample`` (the default) the first step and a seeded eighth of the others (``sampled_steps``:
chosen by the episode's configuration and the step, never by timing, so a resumed run equals an
uninterrupted one); ``off`` records none of it. A step whose reference solve failed
(``ref_status = failed``) has no suboptimality or u0 deviation; the summary counts those steps
(``ref_failures``).

A step is a *success* (qpbenchmark's sense) when its solver reported success, its largest
violation is within its profile's tolerance and, where measured, so is its suboptimality.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepResult
from mpcbench.solvers.nlp import shift
from mpcbench.solvers.problem import OcpProblem
from mpcbench.solvers.quality import FAILED, Judge

MODES = ("off", "sample", "all")
# (largest violation, suboptimality) a successful step may have, per tolerance profile.
TOLERANCES = {"high-accuracy": (1e-8, 1e-7), "default": (1e-6, 1e-5), "low-accuracy": (1e-3, 1e-3)}
METRICS = ("dyn_gap", "u_violation", "x_violation", "obs_violation", "suboptimality")
_JUDGES: OrderedDict[OcpProblem, Judge] = OrderedDict()  # per worker: a grid reuses its problems


def judge(problem: OcpProblem) -> Judge:
    """The (cached) judge of ``problem``."""
    if problem in _JUDGES:
        _JUDGES.move_to_end(problem)
        return _JUDGES[problem]
    _JUDGES[problem] = found = Judge(problem)
    while len(_JUDGES) > 8:
        _JUDGES.popitem(last=False)
    return found


SAMPLE_RATE = 0.125  # under ``sample``: the share of steps after the first that get a reference solve


def sampled_steps(n: int, mode: str, key: str) -> list[int]:
    """The steps of an ``n``-step episode that get a reference solve, seeded by the episode's ``key``.

    ``all``: every step; ``sample``: step 0 and each later step whose draw, seeded by ``key``
    (the episode's configuration) and the step's index, falls below ``SAMPLE_RATE``; the same
    steps however the episode was scheduled, killed or resumed.
    """
    if mode == "all":
        return list(range(n))
    if mode != "sample" or n == 0:
        return []
    seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
    draws = np.random.default_rng(seed).random(n)  # a prefix of one stream: draw k belongs to step k
    return [k for k in range(n) if k == 0 or draws[k] < SAMPLE_RATE]


def assess(problem: OcpProblem, profile: str, states: list[np.ndarray], results: list[StepResult],
           mode: str, key: str, goals: list[np.ndarray] | None = None
           ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-step quality columns and the episode's summary of them (``key`` seeds the sampled steps).

    ``goals`` holds what each step was solved towards where it is not the problem's goal (a
    track's reference along the horizon).
    """
    if mode == "off" or not results:
        return [{} for _ in results], {}
    t0 = time.perf_counter()
    j = judge(problem)
    goal = np.array(problem.goal)
    towards = goals if goals is not None else [goal] * len(results)
    rows: list[dict[str, Any]] = []
    for k, res in enumerate(results):
        m = j.measure(states[k], towards[k], res.x_plan, res.u_plan)
        rows.append({"dyn_gap": m.dyn_gap, "u_violation": m.u_violation, "x_violation": m.x_violation,
                     "obs_violation": m.obs_violation, "violation": m.violation, "objective": m.objective,
                     "ref_objective": math.nan, "suboptimality": math.nan, "u0_deviation": math.nan,
                     "ref_status": "", "quality_sampled": False})
    picked = sampled_steps(len(results), mode, key)
    prev: tuple[np.ndarray, np.ndarray] | None = None
    last = 0
    for k in picked:
        if prev is not None:
            for _ in range(min(k - last, len(prev[1]))):  # beyond N shifts the plan is its last node repeated
                prev = (shift(prev[0]), shift(prev[1]))
        starts = [(np.asarray(results[k].x_plan), np.asarray(results[k].u_plan))]
        if prev is not None:
            starts.append(prev)
        ref = j.reference(states[k], towards[k], starts)
        rows[k] |= {"ref_status": ref.status, "quality_sampled": True}
        if ref.ok:
            assert ref.xs is not None and ref.us is not None
            rows[k] |= {"ref_objective": ref.objective,
                        "suboptimality": j.suboptimality(rows[k]["objective"], ref.objective),
                        "u0_deviation": float(np.max(np.abs(np.asarray(results[k].u_plan)[0] - ref.us[0])))}
            prev = (ref.xs, ref.us)
        last = k
    tol_v, tol_s = TOLERANCES[profile]
    for res, row in zip(results, rows, strict=True):
        sub = row["suboptimality"]
        row["success"] = bool(res.success and row["violation"] <= tol_v and (math.isnan(sub) or sub <= tol_s))
    return rows, _summary(rows, len(picked), time.perf_counter() - t0)


def _summary(rows: list[dict[str, Any]], sampled: int, spent: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in METRICS:
        values = np.array([r[name] for r in rows], dtype=float)
        values = values[np.isfinite(values)] if name == "suboptimality" else values
        out[f"{name}_max"] = float(np.max(values)) if values.size else math.nan
        out[f"{name}_p95"] = float(np.percentile(values, 95)) if values.size else math.nan
    dev = np.array([r["u0_deviation"] for r in rows], dtype=float)
    dev = dev[np.isfinite(dev)]
    out["u0_deviation"] = float(np.max(dev)) if dev.size else math.nan
    out["success_rate"] = float(np.mean([r["success"] for r in rows]))
    out["quality_steps"] = sampled
    out["ref_failures"] = sum(r["ref_status"] == FAILED for r in rows)
    out["quality_time_s"] = spent
    return out
