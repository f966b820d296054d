"""The scaling study: per-step solve time against the horizon N for every backend."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.execute.pool import in_child, own_process

SCALING_TABLE = "scaling"
HORIZONS = (10, 20, 50, 100, 200)
STEPS = 8  # closed-loop steps per point: the first solve is kept apart, 7 steady samples
BUDGET_S = 0.5  # a backend whose median step exceeds this is not tried at larger N


def scaling_study(solvers: list[str], horizons: tuple[int, ...] = HORIZONS, steps: int = STEPS,
                  budget_s: float = BUDGET_S, scenario: str = "fig7",
                  progress: Callable[[str], None] | None = None) -> pd.DataFrame:
    """Median per-step solve time of ``solvers`` on ``scenario`` at each horizon.

    Each point is a short closed loop (``steps`` steps) from the scenario's start. Once a
    backend's median step exceeds ``budget_s`` the larger horizons are recorded as skipped,
    so the study ends in bounded time; an exception is recorded, not raised.
    """
    base = builtin(scenario)[0]
    rows: list[dict[str, Any]] = []
    for solver in solvers:
        too_slow = False
        for n in horizons:
            row: dict[str, Any] = {"solver": solver, "horizon": n, "scenario": scenario}
            if too_slow:
                rows.append(row | {"status": "skipped", "solve_time_median_s": np.nan})
                continue
            try:
                sc = base.with_(horizon=n, max_steps=steps)
                if own_process(solver):  # a native library that must not meet the others' (registry)
                    s = in_child(lambda sc=sc, solver=solver: run_episode(sc, solver, quality="off").summary)
                else:
                    s = run_episode(sc, solver, quality="off").summary
            except Exception as exc:  # a backend that breaks at large N is a result
                rows.append(row | {"status": f"crashed: {type(exc).__name__}", "solve_time_median_s": np.nan})
                too_slow = True
                continue
            rows.append(row | {"status": s["status"], "solve_time_median_s": s["solve_time_median_s"],
                               "solve_time_p95_s": s["solve_time_p95_s"],
                               "first_solve_time_s": s["first_solve_time_s"],
                               "build_time_s": s["build_time_s"]})
            too_slow = bool(s["solve_time_median_s"] > budget_s)
            if progress:
                progress(f"scaling {solver} N={n}: {s['solve_time_median_s'] * 1e3:.2f} ms")
    return pd.DataFrame(rows)
