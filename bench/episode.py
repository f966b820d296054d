"""One closed-loop run: the plant and a backend -> per-step trace and summary."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench import metrics
from bench.scenarios import Scenario
from solvers import registry
from solvers.base import SUCCESS_STATUSES, Backend
from solvers.integrators import Plant

CLEARANCE_SAMPLES = 16  # plant states checked per sample period, between the samples too
COLLISION_TOL = 1e-6  # [m] clearance below -COLLISION_TOL is a collision (solver tolerances)


@dataclass
class Episode:
    """The outcome of one closed-loop run: a summary row and one row per step."""

    summary: dict[str, Any]
    steps: list[dict[str, Any]]


def run_episode(scenario: Scenario, solver: str, backend: Backend | None = None) -> Episode:
    """Drive the plant from ``scenario.start`` to the goal with ``solver`` in closed loop.

    The loop stops when the error is within ``tol`` (``converged``), after ``max_steps``,
    when no progress is made over ``stuck_window`` steps (``stuck``), or when the backend
    returns a non-finite control (``solver_failed``). Steps where the solver reports failure
    but a finite plan are applied, and counted in ``solver_failures``. A collision (the
    plant path entering an obstacle, checked between samples) does not stop the run: it
    sets ``status`` to ``collision`` while ``termination`` keeps why the loop ended and
    ``converged`` whether the goal was met.
    """
    problem = scenario.problem
    model = problem.dynamics
    backend = backend or registry.create(solver)
    wall0 = time.perf_counter_ns()
    backend.setup(problem)
    build_time = (time.perf_counter_ns() - wall0) * 1e-9
    plant = Plant(model, scenario.plant, problem.dt)
    goal = np.array(problem.goal)
    x = np.array(scenario.start)
    ix, iy = model.position
    errors = [float(np.linalg.norm(x - goal))]
    rows: list[dict[str, Any]] = []
    positions = [x[[ix, iy]]]
    clearances: list[float] = []
    cost = 0.0
    status = "max_steps"
    for k in range(scenario.max_steps):
        if errors[-1] <= scenario.tol:
            status = "converged"
            break
        t0 = time.perf_counter_ns()
        res = backend.solve(x, goal)
        solve_time = (time.perf_counter_ns() - t0) * 1e-9
        u = np.asarray(res.u, dtype=float)
        row = _row(k, problem.dt, x, u, errors[-1], solve_time, res, model.states, model.controls)
        if not np.all(np.isfinite(u)):
            rows.append(row | {"clearance": float("nan")})
            status = "solver_failed"
            break
        cost += float(_stage_cost(problem, x, u, goal))
        path = plant.path(x, u, CLEARANCE_SAMPLES)
        seg_clear = min(problem.clearance(p[ix], p[iy]) for p in path)
        clearances.append(seg_clear)
        positions.extend(path[1:, [ix, iy]])
        rows.append(row | {"clearance": seg_clear})
        x = path[-1]
        errors.append(float(np.linalg.norm(x - goal)))
        if metrics.is_stuck(errors, scenario.stuck_window, scenario.stuck_tol):
            status = "stuck"
            break
    else:
        if errors[-1] <= scenario.tol:
            status = "converged"
    wall = (time.perf_counter_ns() - wall0) * 1e-9
    termination = status
    clear = np.array(clearances)
    collided = bool(clear.size and np.min(clear) < -COLLISION_TOL)
    solve_times = np.array([r["solve_time_s"] for r in rows])
    summary: dict[str, Any] = {
        "status": "collision" if collided else termination,
        "converged": termination == "converged",
        "termination": termination,
        "collided": collided,
        "steps": len(rows),
        "final_error": errors[-1],
        **{f"final_{n}": float(v) for n, v in zip(model.states, x, strict=True)},
        **metrics.path_summary(np.array(positions), np.array([r_u(r, model.controls) for r in rows]),
                               problem.dt, clear),
        "closed_loop_cost": cost,
        "build_time_s": build_time,
        **metrics.timing_summary(solve_times, problem.dt),
        **metrics.iteration_summary(np.array([r["solver_iterations"] for r in rows]),
                                    [r["solver_status"] for r in rows], set(SUCCESS_STATUSES)),
        "wall_time_s": wall,
    }
    return Episode(summary=summary, steps=rows)


def r_u(row: dict[str, Any], controls: tuple[str, ...]) -> list[float]:
    """The applied control of a step row."""
    return [row[c] for c in controls]


def _stage_cost(problem: Any, x: np.ndarray, u: np.ndarray, goal: np.ndarray) -> float:
    dx, du = x - goal, u - np.array(problem.u_ref)
    return float(np.dot(np.array(problem.Q) * dx, dx) + np.dot(np.array(problem.R) * du, du))


def _row(k: int, dt: float, x: np.ndarray, u: np.ndarray, error: float, solve_time: float,
         res: Any, states: tuple[str, ...], controls: tuple[str, ...]) -> dict[str, Any]:
    row: dict[str, Any] = {"step": k, "t": k * dt}
    row |= {s: float(v) for s, v in zip(states, x, strict=True)}
    row |= {c: float(v) for c, v in zip(controls, u, strict=True)}
    row |= {
        "error": error,
        "solve_time_s": solve_time,
        "time_prepare_s": float(res.time_prepare),
        "time_solve_s": float(res.time_solve),
        "solver_iterations": int(res.iterations),
        "solver_status": res.status,
        "native_status": res.native_status,
        "plan_cost": float(res.cost),
    }
    plan = np.asarray(res.x_plan, dtype=float)
    row |= {f"pred_{s}": plan[:, i].tolist() for i, s in enumerate(states)}
    return row
