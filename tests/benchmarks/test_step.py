"""Micro-benchmarks: one warm-started closed-loop MPC step of fig7 (N = 30) per backend.

Run with ``make bench`` (skipped in the default test run). Each round is the next step of a
real closed loop, so every backend's warm start is the one it gets in an episode.
"""

import os
import warnings

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.solvers import registry
from mpcbench.solvers.integrators import Plant

warnings.filterwarnings("ignore", message=".*warm-start values.*")


class ClosedLoop:
    """Steps a plant with a backend; restarts from the start once the goal is reached."""

    def __init__(self, name: str) -> None:
        self.sc = builtin("fig7")[0]
        self.backend = registry.create(name)
        self.plant = Plant(self.sc.problem.dynamics, self.sc.plant, self.sc.problem.dt)
        self.goal = np.array(self.sc.problem.goal)
        self.restart()

    def restart(self) -> None:
        self.backend.setup(self.sc.problem)
        self.x = np.array(self.sc.start)
        self.step()  # the first (cold) solve is not what is measured

    def step(self):
        res = self.backend.solve(self.x, self.goal)
        self.x = self.plant.step(self.x, res.u)
        if np.linalg.norm(self.x - self.goal) <= self.sc.tol:
            self.restart()
        return res


# acados shares a soname with CasADi's HPIPM: its micro-benchmarks run in a pytest process of
# their own (`make bench` runs both), selected by MPCBENCH_BENCH_OWN_PROCESS=1.
_OWN = os.environ.get("MPCBENCH_BENCH_OWN_PROCESS") == "1"
NAMES = [n for n in registry.REGISTRY if ("own_process" in registry.REGISTRY[n].quirks) == _OWN]


@pytest.mark.parametrize("name", NAMES)
def test_warm_step(benchmark, name):
    missing = registry.missing_modules(name)
    if missing:
        pytest.skip(f"{name}: not installed (missing {', '.join(missing)})")
    loop = ClosedLoop(name)
    res = benchmark.pedantic(loop.step, rounds=25, iterations=1, warmup_rounds=3)
    benchmark.extra_info.update({"horizon": loop.sc.problem.horizon, "iterations": res.iterations,
                                 "status": res.status})
    assert np.all(np.isfinite(res.u))
