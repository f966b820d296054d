"""The agreement study: every backend against the reference on the same sampled states.

States are drawn from each scenario's start and from its recorded closed-loop trajectory
(ipopt-ms, evenly spaced steps); generated scenarios contribute their random starts. At each
state every backend solves once *cold* (a fresh backend, its first solve) and, where the state
has a predecessor on the trajectory, once *warm* (after solving at that predecessor, as in
closed loop). Each answer is measured on the exact NLP against the reference solve
(``solvers/quality.py``): suboptimality, largest violation, |u0 - u0_ref|. A backend that
reports success with a violation above the profile's tolerance is flagged.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench import quality
from mpcbench.bench.episode import run_episode
from mpcbench.bench.pool import in_child, own_process
from mpcbench.bench.scenarios import Scenario
from mpcbench.solvers import registry

TABLE = "agreement"


def states(scenario: Scenario, per_scenario: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """(state, predecessor) pairs: the start, then evenly spaced states of an ipopt-ms closed loop."""
    out: list[tuple[np.ndarray, np.ndarray | None]] = [(np.array(scenario.start), None)]
    if per_scenario <= 1:
        return out
    trace = run_episode(scenario, "ipopt-ms", quality="off").steps
    xs = [np.array([row[s] for s in scenario.problem.dynamics.states]) for row in trace]
    for k in np.linspace(1, len(xs) - 1, per_scenario - 1).round().astype(int) if len(xs) > 1 else []:
        out.append((xs[int(k)], xs[int(k) - 1]))
    return out


def _answer(backend: Any, state: np.ndarray, goal: np.ndarray) -> tuple[Any, float]:
    t0 = time.perf_counter()
    res = backend.solve(state, goal)
    return res, time.perf_counter() - t0


def _answers(sc: Scenario, solver: str, x: np.ndarray, before: np.ndarray | None,
             goal: np.ndarray) -> list[tuple[str, str, Any, float]]:
    out = []
    for mode in ("cold", "warm") if before is not None else ("cold",):
        backend = registry.create(solver, sc.profile, sc.warm_start)
        backend.setup(sc.problem)
        if mode == "warm" and before is not None:
            backend.solve(before, goal)
        res, seconds = _answer(backend, x, goal)
        out.append((solver, mode, res, seconds))
    return out


def agreement(scenarios: list[Scenario], solvers: list[str], per_scenario: int = 4) -> pd.DataFrame:
    """One row per (scenario, state, backend, cold|warm): status, suboptimality, violation, u0 deviation."""
    rows: list[dict[str, Any]] = []
    for sc in scenarios:
        judge = quality.judge(sc.problem)
        goal = np.array(sc.problem.goal)
        tol_v, tol_s = quality.TOLERANCES[sc.profile]
        for i, (x, before) in enumerate(states(sc, per_scenario)):
            answers: list[tuple[str, str, Any, float]] = []
            for solver in solvers:
                if own_process(solver):  # a native library that must not meet the others' (registry)
                    answers += in_child(_answers, sc, solver, x, before, goal)
                else:
                    answers += _answers(sc, solver, x, before, goal)
            starts = [(np.asarray(r.x_plan), np.asarray(r.u_plan)) for *_, r, _ in answers]
            ref = judge.reference(x, goal, starts)
            for solver, mode, res, seconds in answers:
                m = judge.measure(x, goal, res.x_plan, res.u_plan)
                sub = judge.suboptimality(m.objective, ref.objective) if ref.ok else math.nan
                dev = float(np.max(np.abs(np.asarray(res.u_plan)[0] - ref.us[0]))) \
                    if ref.ok and ref.us is not None else math.nan
                rows.append({"scenario": sc.label, "state": i, "solver": solver, "start": mode,
                             "ref_status": ref.status,
                             "status": str(res.status), "solve_time_s": seconds, "suboptimality": sub,
                             "violation": m.violation, "u0_deviation": dev,
                             "flagged": bool(res.success and m.violation > tol_v),
                             "agrees": bool(res.success and m.violation <= tol_v and not sub > tol_s)})
    return pd.DataFrame(rows)


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per backend and start: how often it agrees with the reference, and the spread of its errors."""
    out = []
    for (solver, start), g in table.groupby(["solver", "start"], sort=True):
        sub = g.suboptimality.abs()
        out.append({"solver": solver, "start": start, "states": len(g),
                    "agree_pct": 100.0 * float(g.agrees.mean()), "flagged": int(g.flagged.sum()),
                    "suboptimality_median": float(sub.median()), "suboptimality_max": float(sub.max()),
                    "violation_max": float(g.violation.max()), "u0_deviation_max": float(g.u0_deviation.max()),
                    "median_ms": 1e3 * float(g.solve_time_s.median())})
    return pd.DataFrame(out)
