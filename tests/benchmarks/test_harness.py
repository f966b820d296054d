"""Micro-benchmarks of the harness's own paths, with the ``null`` instrument as the backend.

``make bench-compare`` fails when one of them got 15 % slower than the saved run, so a
slowdown of the harness shows up like a slowdown of a solver.
"""

import os

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.jobs import EpisodeSpec, run_one
from mpcbench.bench.record.store import PartWriter, results_frame, steps_frame
from mpcbench.solvers import registry
from mpcbench.solvers.integrators import Plant

if os.environ.get("MPCBENCH_BENCH_OWN_PROCESS") == "1":  # `make bench`'s second pass is acados' alone
    pytest.skip("harness benchmarks run in the first pass", allow_module_level=True)

FIG7 = builtin("fig7")[0].with_(max_steps=60, stuck_window=1000)  # 60 steps: the null backend never arrives


def test_null_step(benchmark):
    """One closed-loop step's harness share: the null backend's answer and the plant step."""
    sc = FIG7
    backend = registry.create("null")
    backend.setup(sc.problem)
    plant = Plant(sc.problem.dynamics, sc.plant, sc.problem.dt)
    x, goal = np.array(sc.start), np.array(sc.problem.goal)

    def step():
        res = backend.solve(x, goal)
        return plant.step(x, res.u)

    benchmark.pedantic(step, rounds=200, iterations=10, warmup_rounds=5)


def test_null_episode(benchmark):
    """A whole 60-step episode with the null backend, quality off: setup, loop, summary, rows."""
    spec = EpisodeSpec(FIG7, "null", "off")
    row, steps = benchmark.pedantic(run_one, args=(spec,), rounds=30, iterations=1, warmup_rounds=2)
    assert row["steps"] == 60 and len(steps) == 60
    benchmark.extra_info["loop_share"] = row["loop_time_s"] / row["wall_time_s"]


def test_episode_serialization(benchmark, tmp_path):
    """A batch of 64 episodes into the results and steps tables on disk (per episode: time / 64)."""
    row, steps = run_one(EpisodeSpec(FIG7, "null", "off"))
    episodes = [({**row, "episode_id": f"{i:016x}"}, [{**st, "episode_id": f"{i:016x}"} for st in steps])
                for i in range(64)]

    def store_batch():
        writer = PartWriter(tmp_path, episodes=64, seconds=3600)
        for r, st in episodes:
            writer.add(r, st)

    benchmark.pedantic(store_batch, rounds=10, iterations=1, warmup_rounds=1)
    benchmark.extra_info["episodes"] = 64
    assert len(results_frame([r for r, _ in episodes])) == 64 and len(steps_frame(steps)) == 60
