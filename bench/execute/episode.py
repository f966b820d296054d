"""One closed-loop run: the plant and a backend -> per-step trace and summary."""

from __future__ import annotations

import collections
import functools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.define.scenarios import Scenario, episode_id
from mpcbench.bench.judge import metrics
from mpcbench.bench.judge import quality as quality_
from mpcbench.bench.record.schema import ROUTE_FIGURES, shown
from mpcbench.bench.record.status import Status
from mpcbench.solvers import registry
from mpcbench.solvers.base import Backend, StepResult
from mpcbench.solvers.clearance import interval_clearance
from mpcbench.solvers.integrators import Plant
from mpcbench.solvers.problem import OcpProblem

PATH_SAMPLES = 16  # plant states per sample period in the drawn path and its length
COLLISION_TOL = 1e-6  # [m] clearance below -COLLISION_TOL is a collision (solver tolerances)


@dataclass
class Episode:
    """The outcome of one closed-loop run: a summary row and one row per step."""

    summary: dict[str, Any]
    steps: list[dict[str, Any]]

    def steps_frame(self) -> pd.DataFrame:
        """The per-step trace as a DataFrame, with the result schema's dtypes."""
        from mpcbench.bench.record.store import steps_frame

        return steps_frame(self.steps)


def run_episode(scenario: Scenario, solver: str, backend: Backend | None = None,
                quality: str = "sample") -> Episode:
    """Drive the plant from ``scenario.start`` to the goal with ``solver`` in closed loop.

    The loop stops when the error is within ``tol`` (``converged``), after ``max_steps``,
    when no progress is made over ``stuck_window`` steps (``stuck``), or when the backend
    returns a non-finite control (``solver_failed``). Steps where the solver reports failure
    but a finite plan are applied, and counted in ``solver_failures``. A collision (the
    plant path entering an obstacle anywhere in an interval: ``solvers/clearance.py``) does not stop the run: it
    sets ``status`` to ``collision`` while ``termination`` keeps why the loop ended and
    ``converged`` whether the goal was met.

    The plant receives the returned control clipped to the control bounds (actuators
    saturate); ``u0_violation`` keeps by how much it was out of bounds.

    Only the solve, the clipping, the plant step and the stop tests run inside the loop; the
    dense path, clearances, per-step rows and the plan-quality checks (``bench/judge/quality.py``,
    ``quality`` = ``off`` | ``sample`` | ``all``) are computed afterwards, so that the harness
    adds as little as possible to each step (``overhead_per_step_s`` reports what it adds).
    Wrong argument types raise ``TypeError`` naming the argument, an unknown ``quality``
    ``ValueError``. It runs here, without a time limit: ``mpcbench.run`` gives one.
    """
    _check_arguments(scenario, solver, quality)
    problem = scenario.problem
    backend = backend or registry.create(solver, scenario.profile, scenario.warm_start, scenario.native_budget_s)
    t_build = time.perf_counter_ns()
    backend.setup(problem)
    build_time = (time.perf_counter_ns() - t_build) * 1e-9
    plant = _plant(plant_model(scenario), scenario.plant, problem.dt)
    trace, status, loop_time = _closed_loop(scenario, backend, plant)
    summary, rows = _summarize(scenario, plant, trace, status, build_time, loop_time)
    # each plan is judged from the state its solver was given (measured, noise and all)
    q_rows, q_summary = quality_.assess(problem, scenario.profile, trace.seen, trace.results, quality,
                                        episode_id(scenario, solver, None), trace.towards())
    for row, extra in zip(rows, q_rows, strict=True):
        row |= extra
    return Episode(summary | q_summary, rows)


def _plant(model: Any, method: str, dt: float) -> Plant:
    """The plant of ``model`` (made once per process and model: its CasADi functions take 0.5 ms to make)."""
    try:
        return _made_plant(model, method, dt)
    except TypeError:  # a model with an unhashable field (a plugin's): made each time
        return Plant(model, method, dt)


@functools.lru_cache(maxsize=32)
def _made_plant(model: Any, method: str, dt: float) -> Plant:
    return Plant(model, method, dt)


def plant_model(scenario: Scenario) -> Any:
    """The model the plant integrates: the controller's, with ``plant_params`` where they differ."""
    model = scenario.problem.dynamics
    return model.bind(dict(scenario.plant_params)) if scenario.plant_params else model


def _check_arguments(scenario: Any, solver: Any, quality: Any) -> None:
    """``TypeError`` or ``ValueError`` naming the first argument of ``run_episode`` that is wrong."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario = {repr(scenario)[:60]}: expected a Scenario (mpcbench.builtin('fig7')[0])")
    if not isinstance(solver, str):
        raise TypeError(f"solver = {repr(solver)[:60]}: expected a backend name, e.g. 'ipopt-ms'")
    if quality not in quality_.MODES:
        raise ValueError(f"quality = {quality!r}: expected one of {', '.join(quality_.MODES)}")


class _Budget:
    """Which control a step applies: the answer, or, when it missed the step's budget, the policy's.

    A miss: the answer arrived after the budget (measured time x ``cpu_factor``), or the
    solver's own limit stopped it (then, under ``iterate``, its iterate is applied). A horizon
    of misses in a row ends the loop (``overrun``): the previous plan has run out.
    """

    def __init__(self, sc: Scenario) -> None:
        p = sc.problem
        self.budget_ns = sc.budget_ms * 1e6 if sc.budget_ms is not None else math.inf
        self.factor, self.policy, self.horizon = sc.cpu_factor, sc.on_overrun, p.horizon
        self.lo, self.hi = np.array(p.u_min), np.array(p.u_max)
        rest = np.clip(np.array(p.u_ref, dtype=float), self.lo, self.hi)
        self.plan, self.age, self.last = rest[None, :], 0, rest
        self.streak = self.longest = self.misses = 0
        self.sources: list[str] = []

    def choose(self, res: StepResult, ns: int) -> np.ndarray | Status | None:
        """The control to apply (clipped); ``Status.OVERRUN`` when misses end the loop; ``None``: not finite."""
        late = ns * self.factor > self.budget_ns
        stopped = res.timed_out and self.policy != "iterate" and self.budget_ns < math.inf
        if not late and not stopped:
            u = np.asarray(res.u, dtype=float)
            if not all(map(math.isfinite, u)):
                return None
            self.streak, self.age = 0, 0
            if self.budget_ns < math.inf:  # kept only where a miss may need it
                self.plan = np.clip(np.asarray(res.u_plan, dtype=float).reshape(-1, len(u)), self.lo, self.hi)
            self.last = np.minimum(np.maximum(u, self.lo), self.hi)
            self.sources.append("iterate" if res.timed_out and self.budget_ns < math.inf else "answer")
            return self.last
        self.misses, self.streak = self.misses + 1, self.streak + 1
        self.longest = max(self.longest, self.streak)
        if self.streak >= self.horizon:
            self.sources.append("none")  # the loop ends here: nothing reaches the plant
            return Status.OVERRUN
        self.age += 1
        if self.policy != "hold" and self.age < len(self.plan):
            self.last = self.plan[self.age]
        self.sources.append("hold" if self.policy == "hold" else "previous-plan")
        return self.last


class _Plant:
    """The plant as the robot has it: noise, a model unlike the controller's, actuator gains, delay."""

    def __init__(self, sc: Scenario, plant: Plant) -> None:
        nx = sc.problem.dynamics.nx
        process, measurement = np.random.SeedSequence(sc.noise_seed).spawn(2)  # each its own stream
        self.w = (np.random.default_rng(process).standard_normal((sc.max_steps, nx)) * np.array(sc.process_noise)
                  if sc.process_noise is not None else None)
        self.v = (np.random.default_rng(measurement).standard_normal((sc.max_steps, nx))
                  * np.array(sc.measurement_noise) if sc.measurement_noise is not None else None)
        self.gain = np.array(sc.actuator_gain) if sc.actuator_gain is not None else None
        rest = np.clip(np.array(sc.problem.u_ref, dtype=float), sc.problem.u_min, sc.problem.u_max)
        self.queue = collections.deque([rest] * sc.delay_steps)
        self.plant = plant

    def measure(self, x: np.ndarray, k: int) -> np.ndarray:
        """The state the controller is given at step ``k``."""
        return x if self.v is None else x + self.v[k]

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The next state under command ``u``, and the input the plant received."""
        if self.queue:
            self.queue.append(u)
            u = self.queue.popleft()
        if self.gain is not None:
            u = self.gain * u
        x = self.plant.step(x, u)
        return (x if self.w is None else x + self.w[k]), u


@dataclass
class _Trace:
    """What the loop records: true and measured states, answers, their times, the plant's inputs."""

    states: list[np.ndarray]
    seen: list[np.ndarray]
    results: list[StepResult]
    times: list[int]
    inputs: list[np.ndarray]
    errors: list[float]
    budget: _Budget
    refs: np.ndarray | None  # on a track: the state reference at every step's time, rows 0..max_steps + N
    horizon: int

    def towards(self) -> list[np.ndarray] | None:
        """On a track, what each step was solved towards: the reference's rows k..k+N."""
        if self.refs is None:
            return None
        return [self.refs[k: k + self.horizon + 1] for k in range(len(self.results))]


def _closed_loop(scenario: Scenario, backend: Backend, plant: Plant) -> tuple[_Trace, Status, float]:
    """The loop itself: measure, solve, choose the control, step the plant, test for a stop; nothing else.

    On a track, step k is solved towards the reference of times k dt .. (k + N) dt, the error
    is the distance to the reference's state at k dt, and the loop may converge (or be stuck)
    only once the track has ended.
    """
    goal = np.array(scenario.problem.goal)
    n = scenario.problem.horizon
    refs = scenario.reference_states(scenario.max_steps) if scenario.track is not None else None
    ends = scenario.track_steps
    x = np.array(scenario.start)
    robot, budget = _Plant(scenario, plant), _Budget(scenario)
    tr = _Trace([x], [], [], [], [], [float(np.linalg.norm(x - (goal if refs is None else refs[0])))], budget,
                refs, n)
    status = Status.MAX_STEPS
    perf = time.perf_counter_ns
    t_loop = perf()
    for k in range(scenario.max_steps):
        if tr.errors[-1] <= scenario.tol and k >= ends:
            status = Status.CONVERGED
            break
        y = robot.measure(x, k)
        towards = goal if refs is None else refs[k: k + n + 1]
        t0 = perf()
        res = backend.solve(y, towards)
        tr.times.append(perf() - t0)
        tr.seen.append(y)
        tr.results.append(res)
        u = budget.choose(res, tr.times[-1])
        if not isinstance(u, np.ndarray):
            status = Status.SOLVER_FAILED if u is None else u
            break
        x, applied = robot.step(x, u, k)
        tr.inputs.append(applied)
        tr.states.append(x)
        tr.errors.append(math.dist(x, goal if refs is None else refs[k + 1]))
        if k + 1 >= ends and metrics.is_stuck(tr.errors if not ends else tr.errors[ends:], scenario.stuck_window,
                                              scenario.stuck_tol):
            # no progress because no answer came in time is the budget's doing, not the formulation's
            status = Status.OVERRUN if budget.streak >= scenario.stuck_window else Status.STUCK
            break
    else:
        if tr.errors[-1] <= scenario.tol and scenario.max_steps >= ends:
            status = Status.CONVERGED
    return tr, status, (perf() - t_loop) * 1e-9


def _summarize(scenario: Scenario, plant: Plant, tr: _Trace, termination: Status, build_time: float,
               loop_time: float) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    problem = scenario.problem
    model = problem.dynamics
    states, results = tr.states, tr.results
    solve_times = np.array(tr.times, dtype=float) * 1e-9
    applied = len(states) - 1  # steps whose control reached the plant
    xs = np.array(states)
    us = np.array(tr.inputs, dtype=float).reshape(applied, model.nu)  # what the plant received
    clear = np.zeros(0)
    positions = xs[:, list(model.position)]
    if applied:
        path = plant.paths(xs[:-1], us, PATH_SAMPLES)
        positions = np.vstack([path[0, :1], path[:, 1:].reshape(-1, model.nx)])[:, list(model.position)]
        clear = interval_clearance(problem, plant, xs[:-1], us)  # exact over each interval
    collided = bool(clear.size and np.min(clear) < -COLLISION_TOL)
    # a sampled state inside the grown obstacle, or only the path between two samples
    at_node = collided and float(np.min(problem.clearance(xs[:, model.position[0]], xs[:, model.position[1]]))) \
        < -COLLISION_TOL
    steady = metrics.steady_mask(len(results))
    budgeted = scenario.budget_ms is not None
    rows = [_row(k, problem, states[k], res, tr.errors[k], float(solve_times[k]),
                 float(clear[k]) if k < applied else float("nan"), bool(steady[k]),
                 us[k] if k < applied else None,
                 tr.budget.sources[k] if budgeted and k < len(tr.budget.sources) else "")
            for k, res in enumerate(results)]
    steps = len(results)
    status = Status.COLLISION if collided else termination
    summary: dict[str, Any] = {
        "status": str(status),
        "failed": status.failed,
        "converged": termination is Status.CONVERGED,
        "termination": str(termination),
        "collided": collided,
        "collision_depth": float(max(0.0, -np.min(clear))) if collided else 0.0,
        "collision_at": ("node" if at_node else "between samples") if collided else "",
        "steps": steps,
        "final_error": tr.errors[-1],
        **{f"final_{n}": float(v) for n, v in zip(model.states, xs[-1], strict=True)},
        **metrics.path_summary(positions, us, problem.dt, clear),
        "closed_loop_cost": _closed_loop_cost(problem, xs[:applied], us,
                                              np.array(problem.goal) if tr.refs is None else tr.refs[:applied]),
        **_tracking(scenario, xs, tr.refs),
        "build_time_s": build_time,
        **metrics.timing_summary(solve_times, steady, problem.dt),
        **metrics.iteration_summary(np.array([r.iterations for r in results], dtype=float),
                                    [r.success for r in results]),
        "loop_time_s": loop_time,
        "overhead_per_step_s": (loop_time - float(np.sum(solve_times))) / steps if steps else float("nan"),
        **({"budget_misses": tr.budget.misses, "longest_miss_streak": tr.budget.longest} if budgeted else {}),
    }
    return summary, rows


def _tracking(scenario: Scenario, xs: np.ndarray, refs: np.ndarray | None) -> dict[str, float]:
    """RMS and largest distance of the robot's position from the track's, at the steps the track lasts."""
    if refs is None:
        return {}
    ends = min(scenario.track_steps + 1, len(xs))  # states 0..ends-1: times 0 .. the track's end
    pos = list(scenario.problem.dynamics.position)
    dist = np.linalg.norm(xs[:ends, pos] - refs[:ends, pos], axis=1)
    return {"tracking_rms": float(np.sqrt(np.mean(dist**2))), "tracking_max": float(np.max(dist))}


def _closed_loop_cost(problem: OcpProblem, xs: np.ndarray, us: np.ndarray, ref: np.ndarray) -> float:
    """Sum of the stage costs of the applied steps (states before each step, the clipped controls)."""
    dx, du = xs - ref, us - np.array(problem.u_ref)
    return float(np.sum((dx @ problem.weight("Q")) * dx) + np.sum((du @ problem.weight("R")) * du))


def _figure(name: str, value: Any) -> float:
    """A number a backend reported, or the error that names it."""
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} = {shown(value)}: expected a number") from None


def _row(k: int, problem: OcpProblem, x: np.ndarray, res: StepResult, error: float, solve_time: float,
         clearance: float, steady: bool, applied: np.ndarray | None, source: str) -> dict[str, Any]:
    """Step ``k``'s row: ``applied`` the plant's input (``None``: none reached it), ``source`` its origin."""
    model = problem.dynamics
    row: dict[str, Any] = {"step": k, "steady": steady, "t": k * problem.dt}
    row |= {s: float(v) for s, v in zip(model.states, x, strict=True)}
    u = np.asarray(res.u, dtype=float)
    u_clip = np.clip(u, problem.u_min, problem.u_max)
    row |= {c: float(v) for c, v in zip(model.controls, u_clip if applied is None else applied, strict=True)}
    if source:  # under a compute budget: whether the answer was applied, or what instead
        row |= {"applied": source, "budget_miss": source not in ("answer", "iterate")}
    row["u0_violation"] = float(np.max(np.abs(u - u_clip))) if np.all(np.isfinite(u)) else float("inf")
    row |= {
        "error": error,
        "clearance": clearance,
        "solve_time_s": solve_time,
        "prepare_time_s": _figure("prepare_time_s", res.prepare_time),
        "inner_time_s": _figure("inner_time_s", res.inner_time),
        "solver_iterations": res.iterations,  # as reported: the worker checks that it can be stored
        "solver_status": str(res.status),
        "solver_ok": bool(res.success),
        "native_status": res.native_status,
        "plan_cost": _figure("plan_cost", res.cost),
    }
    for key, value in res.extra.items():  # a route's own figures, never the harness's columns
        if key not in ROUTE_FIGURES:
            raise ValueError(f"extra figure {key!r} is not a route figure ({', '.join(ROUTE_FIGURES)}): "
                             "a backend may not write the harness's columns")
        row[key] = _figure(key, value)
    plan = np.asarray(res.x_plan, dtype=float)
    # arrays, not lists: the parent turns them into parquet list columns twice as fast (the same file)
    row |= {f"pred_{s}": plan[:, i].copy() for i, s in enumerate(model.states)}
    return row
