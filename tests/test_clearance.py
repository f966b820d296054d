"""The exact continuous collision check: closed form on arcs and lines, a bounded search elsewhere."""

from dataclasses import replace

import numpy as np
import pytest

from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.solvers import clearance
from mpcbench.solvers.integrators import Plant


def _draws(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xs = np.column_stack([rng.uniform(0.3, 1.5, n), rng.uniform(0.0, 1.2, n), rng.uniform(-3, 3, n)])
    us = np.column_stack([rng.uniform(-1.6, 0.6, n), rng.uniform(-0.78, 0.78, n)])
    us[:10, 1] = 0.0  # straight lines
    us[10:15, 0] = 0.0  # turning on the spot
    return xs, us


def _dense(problem, plant, xs, us, samples=20000):
    path = plant.paths(xs, us, samples)
    return problem.clearance(path[..., 0], path[..., 1]).min(axis=1)


@pytest.mark.parametrize(("model", "method"), [("unicycle", "exact"), ("bicycle", "exact"), ("unicycle", "euler")])
def test_the_closed_form_is_the_minimum_of_the_densely_sampled_path(model, method):
    problem = replace(builtin("fig8-9")[0].problem, model=model)
    plant = Plant(problem.dynamics, method, problem.dt)
    assert clearance.closed_form(problem, plant)
    xs, us = _draws(400 if method == "exact" else 60)  # the Euler plant's dense path is a CasADi call per point
    exact = clearance.interval_clearance(problem, plant, xs, us)
    sampled = _dense(problem, plant, xs, us)
    # a dense sampling can only miss the minimum, never go below it; at 20,000 samples by < 2e-9 m
    assert np.all(sampled >= exact - 1e-12) and np.max(sampled - exact) < 2e-9


@pytest.mark.parametrize("method", ["rk4", "cvodes"])
def test_the_search_is_within_its_bound_where_there_is_no_closed_form(method):
    problem = replace(builtin("fig8-9")[0].problem, model="unicycle")
    plant = Plant(problem.dynamics, method, problem.dt)
    assert not clearance.closed_form(problem, plant)
    xs, us = _draws(30, seed=1)
    found = clearance.interval_clearance(problem, plant, xs, us)
    sampled = _dense(problem, plant, xs, us, 4000)
    bound = np.maximum(clearance.SEARCH_TOL, clearance.SEARCH_REL * np.abs(found))
    # the search's value is within its bound above the true minimum, which a dense sampling bounds from above
    assert np.all(np.abs(found - sampled) <= bound + 1e-9)


def test_a_cut_between_samples_that_16_samples_miss_is_a_collision():
    """fig8-9 with two obstacle substeps: ipopt-ms cuts 9.5 um into the grown obstacle at step 9, about
    0.07 s into the period, between two of 16 evenly spaced samples."""
    sc = next(s for s in builtin("paper") if s.name == "fig8-9-substeps" and s.variant == "k=2")
    ep = run_episode(sc, "ipopt-ms", quality="off")
    assert ep.summary["status"] == "collision" and ep.summary["collision_at"] == "between samples"
    assert 9.0e-6 < ep.summary["collision_depth"] < 1.0e-5
    k = int(np.argmin([r["clearance"] for r in ep.steps]))
    x = ep.steps[k]
    plant = Plant(sc.problem.dynamics, "exact", sc.problem.dt)
    state, u = np.array([x["x"], x["y"], x["theta"]]), np.array([x["v"], x["omega"]])
    sixteen = _dense(sc.problem, plant, state[None], u[None], 16)[0]
    assert sixteen > -1e-6 > x["clearance"]  # the samples see no collision; the exact check does
