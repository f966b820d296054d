"""The agreement study: every backend against the reference on the same sampled states.

States are drawn from each scenario's start and from its recorded closed-loop trajectory
(ipopt-ms, evenly spaced steps); generated scenarios contribute their random starts. At each
state every backend solves once *cold* (a fresh backend, its first solve) and, where the state
has a predecessor on the trajectory, once *warm* (after solving at that predecessor, as in
closed loop). Each answer is measured on the exact NLP against the reference solve
(``solvers/quality.py``): suboptimality, largest violation, |u0 - u0_ref|. A backend that
reports success with a violation above the profile's tolerance is flagged.

Every backend answers in a forked child of its own with a time limit, as an episode does: one
that raises is a ``crashed`` answer with its message, one that hangs a ``timeout`` one, and the
study goes on.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.define.scenarios import Scenario
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.execute.pool import ChildFailed, in_child
from mpcbench.bench.judge import quality
from mpcbench.bench.record.status import Status
from mpcbench.solvers import registry

TABLE = "agreement"
MAX_STATES = 1000  # per scenario: past this the states are closer together than the loop's steps
TIMEOUT_S = 300.0  # what one backend's answers at one state may take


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


def _modes(before: np.ndarray | None) -> tuple[str, ...]:
    return ("cold", "warm") if before is not None else ("cold",)


def _answers(sc: Scenario, solver: str, x: np.ndarray, before: np.ndarray | None,
             goal: np.ndarray) -> list[tuple[str, str, Any, float]]:
    """The backend's cold and warm answers at ``x``; a backend that raises gives its message instead."""
    out: list[tuple[str, str, Any, float]] = []
    for mode in _modes(before):
        try:
            backend = registry.create(solver, sc.profile, sc.warm_start)
            backend.setup(sc.problem)
            if mode == "warm" and before is not None:
                backend.solve(before, goal)
            res, seconds = _answer(backend, x, goal)
            np.asarray(res.x_plan, dtype=float), np.asarray(res.u_plan, dtype=float)  # a plan, or it raises
        except Exception as exc:  # a backend that fails is a result
            out.append((solver, mode, f"{Status.CRASHED}: {type(exc).__name__}: {str(exc)[:200]}", math.nan))
            continue
        out.append((solver, mode, res, seconds))
    return out


def _isolated(sc: Scenario, solver: str, x: np.ndarray, before: np.ndarray | None, goal: np.ndarray,
              timeout: float) -> list[tuple[str, str, Any, float]]:
    """``_answers`` in a forked child with a time limit; killed or dead, its answers say so."""
    try:
        answers: list[tuple[str, str, Any, float]] = in_child(_answers, sc, solver, x, before, goal,
                                                              timeout=timeout)
        return answers
    except ChildFailed as exc:
        return [(solver, mode, f"{exc.status}: {exc}", math.nan) for mode in _modes(before)]


def agreement(scenarios: list[Scenario], solvers: list[str], per_scenario: int = 4,
              timeout: float = TIMEOUT_S) -> pd.DataFrame:
    """One row per (scenario, state, backend, cold|warm): status, suboptimality, violation, u0 deviation.

    A backend that raises or outlives ``timeout`` at a state is a ``crashed`` or ``timeout`` row.
    """
    if isinstance(per_scenario, bool) or not isinstance(per_scenario, int) or not 1 <= per_scenario <= MAX_STATES:
        raise ValueError(f"states = {per_scenario!r}: expected an integer from 1 to {MAX_STATES}")
    rows: list[dict[str, Any]] = []
    for sc in scenarios:
        judge = quality.judge(sc.problem)
        goal = np.array(sc.problem.goal)
        tol_v, tol_s = quality.TOLERANCES[sc.profile]
        for i, (x, before) in enumerate(states(sc, per_scenario)):
            answers: list[tuple[str, str, Any, float]] = []
            for solver in solvers:  # each in a child of its own: isolated, with a time limit
                answers += _isolated(sc, solver, x, before, goal, timeout)
            starts = [(np.asarray(r.x_plan), np.asarray(r.u_plan)) for *_, r, _ in answers
                      if not isinstance(r, str)]
            ref = judge.reference(x, goal, starts)
            for solver, mode, res, seconds in answers:
                if isinstance(res, str):  # crashed or timed out: no plan to measure
                    status, _, why = res.partition(": ")
                    rows.append({"scenario": sc.label, "state": i, "solver": solver, "start": mode,
                                 "ref_status": ref.status, "status": status, "message": why,
                                 "solve_time_s": seconds, "suboptimality": math.nan, "violation": math.nan,
                                 "u0_deviation": math.nan, "flagged": False, "agrees": False})
                    continue
                m = judge.measure(x, goal, res.x_plan, res.u_plan)
                sub = judge.suboptimality(m.objective, ref.objective) if ref.ok else math.nan
                dev = float(np.max(np.abs(np.asarray(res.u_plan)[0] - ref.us[0]))) \
                    if ref.ok and ref.us is not None else math.nan
                rows.append({"scenario": sc.label, "state": i, "solver": solver, "start": mode,
                             "ref_status": ref.status,
                             "status": str(res.status), "message": "", "solve_time_s": seconds,
                             "suboptimality": sub,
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
