"""The quality of every step's plan, off the clock: gaps, violations, suboptimality, success.

Run after an episode's closed loop, in the same worker, never inside a timing. ``all``
measures every step against a reference solve; ``sample`` (the default) does the reference
solve every k-th step, k chosen from the mean cost of the reference solves so far (per problem
and worker) so that they cost no more than what is left of the episode's own loop time once the
cheap gap and violation checks (every step) are paid; before any estimate exists, the first step
alone is sampled. ``off`` records none of it.

A step is a *success* (qpbenchmark's sense) when its solver reported success, its largest
violation is within its profile's tolerance and, where measured, so is its suboptimality.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepResult
from mpcbench.solvers.nlp import shift
from mpcbench.solvers.problem import OcpProblem
from mpcbench.solvers.quality import Judge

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


def assess(problem: OcpProblem, profile: str, states: list[np.ndarray], results: list[StepResult],
           mode: str, budget_s: float) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-step quality columns and the episode's summary of them."""
    if mode == "off" or not results:
        return [{} for _ in results], {}
    t0 = time.perf_counter()
    j = judge(problem)
    goal = np.array(problem.goal)
    rows = []
    for k, res in enumerate(results):
        m = j.measure(states[k], goal, res.x_plan, res.u_plan)
        rows.append({"dyn_gap": m.dyn_gap, "u_violation": m.u_violation, "x_violation": m.x_violation,
                     "obs_violation": m.obs_violation, "violation": m.violation, "objective": m.objective,
                     "ref_objective": math.nan, "suboptimality": math.nan, "u0_deviation": math.nan})
    j.build_reference()
    n = len(results)
    if mode == "all":
        every = 1
    elif j.ref_cost is None:
        every = n  # the first step only: it prices the next episodes of this problem
    else:
        affordable = int((budget_s - (time.perf_counter() - t0)) // max(j.ref_cost, 1e-9))
        every = math.ceil(n / affordable) if affordable >= 1 else n + 1  # n + 1: none at all
    sampled, prev = 0, None
    k = 0 if every <= n else n
    while k < n:
        starts = [(np.asarray(results[k].x_plan), np.asarray(results[k].u_plan))]
        if prev is not None:
            starts.append(prev)
        ref = j.reference(states[k], goal, starts)
        if ref is not None:
            obj, xs, us = ref
            rows[k] |= {"ref_objective": obj, "suboptimality": j.suboptimality(rows[k]["objective"], obj),
                        "u0_deviation": float(np.max(np.abs(np.asarray(results[k].u_plan)[0] - us[0])))}
            prev = (xs, us)
        sampled += 1
        if prev is not None:
            for _ in range(min(every, len(prev[1]))):  # beyond N shifts the plan is its last node repeated
                prev = (shift(prev[0]), shift(prev[1]))
        k += every
    tol_v, tol_s = TOLERANCES[profile]
    for res, row in zip(results, rows, strict=True):
        sub = row["suboptimality"]
        row["success"] = bool(res.success and row["violation"] <= tol_v and (math.isnan(sub) or sub <= tol_s))
    spent = time.perf_counter() - t0
    for row in rows:
        row["quality_sampled"] = not math.isnan(row["ref_objective"])
    return rows, _summary(rows, sampled, spent)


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
    out["quality_time_s"] = spent
    return out
