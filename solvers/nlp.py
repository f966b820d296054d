"""IPOPT and fatrop (CasADi ``nlpsol`` plugins) on single- and multiple-shooting NLPs.

The NLP is built once per episode with SX expressions, parametric in the current state
and the state reference of every node (``p = [x0; ref_0; ...; ref_N]``: a fixed goal repeated,
or a track along the horizon), and solved with ``casadi.nlpsol`` directly (no Opti in
the timed loop). Each solve is warm-started with the previous solution shifted by one
stage (last stage repeated), as in the paper's reference code; in multiple shooting the
first node of the guess is set to the measured state.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.problem import OcpProblem, horizon_reference

# Native IPOPT return statuses -> the step-status vocabulary; anything else is FAILED.
IPOPT_STATUS_MAP = {
    "Solve_Succeeded": StepStatus.SOLVED,
    "Solved_To_Acceptable_Level": StepStatus.ACCEPTABLE,
    "Feasible_Point_Found": StepStatus.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": StepStatus.MAX_ITER,
    "Maximum_CpuTime_Exceeded": StepStatus.MAX_ITER,
    "Maximum_WallTime_Exceeded": StepStatus.MAX_ITER,
    "Infeasible_Problem_Detected": StepStatus.INFEASIBLE,
    "Restoration_Failed": StepStatus.FAILED,
}

# CasADi's unified return status (used for fatrop) -> the step-status vocabulary.
TIME_LIMITED = frozenset({"Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded"})  # IPOPT's time limits
UNIFIED_STATUS_MAP = {
    "SOLVER_RET_SUCCESS": StepStatus.SOLVED,
    "SOLVER_RET_LIMITED": StepStatus.MAX_ITER,
    "SOLVER_RET_INFEASIBLE": StepStatus.INFEASIBLE,
}


def stage_cost(problem: OcpProblem, x: Any, u: Any, goal: Any) -> Any:
    """Weighted squared deviation from the goal and the reference control."""
    dx = x - goal
    du = u - ca.DM(problem.u_ref)
    return ca.bilin(ca.DM(problem.weight("Q")), dx, dx) + ca.bilin(ca.DM(problem.weight("R")), du, du)


def terminal_cost(problem: OcpProblem, x: Any, goal: Any) -> Any:
    """``(x_N - goal)' P (x_N - goal)``, zero without a terminal weight."""
    if problem.terminal_weight is None:
        return 0
    dx = x - goal
    return ca.bilin(ca.DM(problem.weight("terminal_weight")), dx, dx)


def obstacle_rows(problem: OcpProblem, x: Any) -> list[Any]:
    """``||p - c|| - (r_obs + r_robot + margin) >= 0`` for every obstacle (paper eq. 11, margin 0)."""
    ix, iy = problem.dynamics.position
    return [
        ca.sqrt((x[ix] - o.x) ** 2 + (x[iy] - o.y) ** 2) - float(keep)
        for o, keep in zip(problem.obstacles, problem.keep_out(), strict=True)
    ]


def substep_states(problem: OcpProblem, Fh: ca.Function, x: Any, u: Any) -> list[Any]:
    """The integrator's states at ``obstacle_substeps`` evenly spaced times inside one interval.

    ``Fh(x, u, h)`` is the problem's integrator with the step length as an input: each point
    is one step of length ``j dt / (k + 1)`` from the interval's start, as the controller
    predicts it.
    """
    k = problem.obstacle_substeps if problem.obstacles else 0
    return [Fh(x, u, problem.dt * j / (k + 1)) for j in range(1, k + 1)]


def shift(traj: np.ndarray) -> np.ndarray:
    """Drop the first row and repeat the last: the warm start for the next step."""
    return np.concatenate((traj[1:], traj[-1:]))


class NlpBackend:
    """A CasADi ``nlpsol`` backend; ``transcription`` is ``"single"`` or ``"multiple"``.

    Parameters
    ----------
    name : registry name
    transcription : ``"single"`` (controls only) or ``"multiple"`` (states and controls,
        variables ordered stage by stage: x0, u0, x1, u1, ..., xN)
    solver : CasADi nlpsol plugin: ``"ipopt"``, or ``"fatrop"`` (multiple shooting only; its
        structure detection sees one stage per (x_k, u_k) block)
    warm_start_multipliers : also pass the previous multipliers as the initial guess (the
        registry's IPOPT settings switch IPOPT's warm-start options on with it)
    settings : nlpsol options, as the registry record gives them; fatrop's structure
        detection (``structure_detection``, ``equality``, ``expand``) is added at setup
    warm_start : ``"shifted"`` (the previous solution shifted by one stage, its multipliers as
        they were), ``"previous"`` (the previous solution and multipliers as they were) or
        ``"cold"`` (the current state repeated, zero controls, no multipliers)

    """

    def __init__(
        self,
        name: str,
        transcription: str = "multiple",
        solver: str = "ipopt",
        warm_start_multipliers: bool = False,
        settings: dict[str, Any] | None = None,
        warm_start: str = "shifted",
    ) -> None:
        if transcription not in ("single", "multiple"):
            raise ValueError(f"transcription = {transcription!r}: expected 'single' or 'multiple'")
        if solver == "fatrop" and transcription != "multiple":
            raise ValueError("fatrop needs the multiple-shooting transcription")
        self.name = name
        self.transcription = transcription
        self.solver_name = solver
        self.warm_start = warm_start
        self.warm_start_multipliers = warm_start_multipliers and warm_start != "cold"
        self.options = self.settings = dict(settings or {})  # passed to nlpsol as they are
        self.status_key = "return_status" if solver == "ipopt" else "unified_return_status"
        self.status_map = IPOPT_STATUS_MAP if solver == "ipopt" else UNIFIED_STATUS_MAP

    # -- build -------------------------------------------------------------------------------
    def setup(self, problem: OcpProblem) -> None:
        """Build the NLP and the solver once for this problem."""
        self.problem = problem
        model = problem.dynamics
        nx, nu, n = model.nx, model.nu, problem.horizon
        F = discretize(model, problem.integrator, problem.dt)
        self._Fh = discretize(model, problem.integrator)  # the step length as an input (substeps)
        p = ca.SX.sym("p", nx * (n + 2))
        x0, ref = p[:nx], [p[nx * (k + 1): nx * (k + 2)] for k in range(n + 1)]
        if self.transcription == "single":
            w, xs, us, g, lbg, ubg = self._single(problem, F, x0)
        else:
            w, xs, us, g, lbg, ubg = self._multiple(problem, F, x0)
        cost = sum((stage_cost(problem, xs[k], us[k], ref[k]) for k in range(n)), ca.SX(0))
        cost += terminal_cost(problem, xs[n], ref[n])
        nlp = {"x": w, "f": cost, "g": ca.vertcat(*g), "p": p}
        options = dict(self.options)
        where = Path.cwd()
        if options.get("jit"):  # CasADi writes its C source into the cwd: make that the build folder
            where = Path(os.environ.get("MPCBENCH_BUILD_DIR") or tempfile.gettempdir()) / "jit"
            where.mkdir(parents=True, exist_ok=True)
        if self.solver_name == "fatrop":  # exploit the stage structure (see _multiple)
            options |= {"structure_detection": "auto", "expand": True,
                        "equality": [bool(a == b) for a, b in zip(lbg, ubg, strict=True)]}
        cwd = Path.cwd()
        os.chdir(where)
        try:
            self._solver = ca.nlpsol("mpc", self.solver_name, nlp, options)
        finally:
            os.chdir(cwd)
        # single shooting's states are a simulation of w; multiple shooting's are w itself (``_split``)
        self._trajectory = (ca.Function("traj", [w, p], [ca.horzcat(*xs).T, ca.horzcat(*us).T])
                            if self.transcription == "single" else None)
        self._lbg, self._ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self._lbx, self._ubx = self._variable_bounds(problem)
        self._nu, self._nx = nu, nx
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._lam: tuple[Any, Any] | None = None

    def _single(self, problem: OcpProblem, F: ca.Function, x0: Any) -> tuple[Any, ...]:
        n, nu = problem.horizon, problem.dynamics.nu
        u_all = ca.SX.sym("U", nu, n)
        xs, us = [x0], [u_all[:, k] for k in range(n)]
        for k in range(n):
            xs.append(F(xs[k], us[k]))
        g, lbg, ubg = [], [], []
        lo, hi = problem.state_min, problem.state_max
        for k, x in enumerate(xs):
            rows = obstacle_rows(problem, x) if k > 0 else []  # node 0 is the measured state: no rows on it
            if k < n:
                rows += [r for xi in substep_states(problem, self._Fh, x, us[k])
                         for r in obstacle_rows(problem, xi)]
            g += rows
            lbg += [0.0] * len(rows)
            ubg += [np.inf] * len(rows)
            box_lo, box_hi = problem.terminal_bounds(lo, hi) if k == n else (lo, hi)
            if k > 0 and box_lo is not None and box_hi is not None:  # state bounds become constraint rows here
                for i, (a, b) in enumerate(zip(box_lo, box_hi, strict=True)):
                    if np.isfinite(a) or np.isfinite(b):
                        g.append(x[i])
                        lbg.append(a)
                        ubg.append(b)
        return ca.vec(u_all), xs, us, g, lbg, ubg

    def _multiple(self, problem: OcpProblem, F: ca.Function, x0: Any) -> tuple[Any, ...]:
        n, nx, nu = problem.horizon, problem.dynamics.nx, problem.dynamics.nu
        xs = [ca.SX.sym(f"X{k}", nx) for k in range(n + 1)]
        us = [ca.SX.sym(f"U{k}", nu) for k in range(n)]
        w = [v for k in range(n) for v in (xs[k], us[k])] + [xs[n]]
        # Stage by stage, the dynamics gap first, then (at stage 0) the initial condition and
        # the path constraints: the layout fatrop's structure detection recognises.
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        for k in range(n + 1):
            if k < n:
                g.append(xs[k + 1] - F(xs[k], us[k]))
                lbg += [0.0] * nx
                ubg += [0.0] * nx
            if k == 0:
                g.append(xs[0] - x0)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
            # node 0 is fixed to the measured state: a row on it alone is a constant, which makes the
            # NLP infeasible when the state grazes an obstacle (interval 0's substeps depend on u0)
            rows = obstacle_rows(problem, xs[k]) if k > 0 else []
            if k < n:  # a stage constraint of (x_k, u_k): fatrop's structure still holds
                rows += [r for xi in substep_states(problem, self._Fh, xs[k], us[k])
                         for r in obstacle_rows(problem, xi)]
            g += rows
            lbg += [0.0] * len(rows)
            ubg += [np.inf] * len(rows)
        return ca.vertcat(*w), xs, us, g, lbg, ubg

    def _split(self, w: Any, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The solution ``w`` as (states (N+1, nx), controls (N, nu))."""
        if self._trajectory is not None:
            xs_dm, us_dm = self._trajectory(w, p)
            return np.array(xs_dm), np.array(us_dm)
        n, nx = self.problem.horizon, self._nx  # w = [x_0; u_0; ...; x_{N-1}; u_{N-1}; x_N]: a reshape
        flat = np.asarray(w).ravel()
        stages = flat[: n * (nx + self._nu)].reshape(n, nx + self._nu)
        return np.vstack([stages[:, :nx], flat[None, n * (nx + self._nu):]]), stages[:, nx:].copy()

    def _variable_bounds(self, problem: OcpProblem) -> tuple[np.ndarray, np.ndarray]:
        n = problem.horizon
        ulo, uhi = np.array(problem.u_min), np.array(problem.u_max)
        if self.transcription == "single":
            return np.tile(ulo, n), np.tile(uhi, n)
        xlo, xhi = problem.state_bounds()
        elo, ehi = problem.terminal_bounds(xlo, xhi)
        lo = np.concatenate([np.tile(np.concatenate([xlo, ulo]), n), np.asarray(elo)])
        hi = np.concatenate([np.tile(np.concatenate([xhi, uhi]), n), np.asarray(ehi)])
        nx = len(xlo)
        lo[:nx], hi[:nx] = -np.inf, np.inf  # x0 is fixed by its equality: no bound on the measured state
        return lo, hi

    # -- solve -------------------------------------------------------------------------------
    def _guess(self, state: np.ndarray, plan: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        n, nu = self.problem.horizon, self._nu
        if plan is not None:
            xs, us = np.array(plan[0], dtype=float), np.array(plan[1], dtype=float)
        elif self._prev is None or self.warm_start == "cold":
            xs, us = np.tile(state, (n + 1, 1)), np.zeros((n, nu))
        elif self.warm_start == "previous":
            xs, us = self._prev[0].copy(), self._prev[1].copy()
        else:
            xs, us = shift(self._prev[0]), shift(self._prev[1])
        xs[0] = state
        if self.transcription == "single":
            return us.ravel()
        stages = np.hstack([xs[:n], us]).ravel()
        return np.concatenate([stages, xs[n]])

    def solve(self, state: np.ndarray, goal: np.ndarray,
              plan: tuple[np.ndarray, np.ndarray] | None = None) -> StepResult:
        """Solve the NLP from ``state`` towards ``goal`` (nx,) or along a reference (N+1, nx).

        ``plan`` (states, controls) replaces the policy's guess, without multipliers: the
        quality check's reference solve starts from the plan it judges.
        """
        t0 = time.perf_counter()
        args: dict[str, Any] = {
            "x0": self._guess(state, plan),
            "p": np.concatenate([state, horizon_reference(goal, self.problem.horizon, self._nx).ravel()]),
            "lbx": self._lbx,
            "ubx": self._ubx,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        if self.warm_start_multipliers and self._lam is not None and plan is None:
            args["lam_x0"], args["lam_g0"] = self._lam
        t1 = time.perf_counter()
        sol = self._solver(**args)
        t2 = time.perf_counter()
        stats = self._solver.stats()
        xs, us = self._split(sol["x"], args["p"])
        native = str(stats.get(self.status_key, "unknown"))
        status = self.status_map.get(native, StepStatus.FAILED)
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            status = StepStatus.FAILED
        else:
            self._prev = (xs, us)
            self._lam = (sol["lam_x"], sol["lam_g"])
        t3 = time.perf_counter()
        return StepResult(
            u=us[0].copy(),
            u_plan=us,
            x_plan=xs,
            status=status,
            native_status=native,
            iterations=int(stats.get("iter_count", 0)),
            cost=float(sol["f"]),
            prepare_time=(t1 - t0) + (t3 - t2),
            inner_time=t2 - t1,
            extra={"reported_time_s": float(stats.get("t_wall_total", float("nan")))},
            timed_out=native in TIME_LIMITED,
        )

