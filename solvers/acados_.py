"""acados (SQP and SQP-RTI, HPIPM with partial condensing) on the same ``OcpProblem``.

The problem is handed to acados_template as it stands: the cost as LINEAR_LS (``W = 2 diag(Q,
R)``, terminal ``2 diag(P)``, the goal as ``yref``; cost scaling 1 on every stage, so the
objective is ours), the integrator as ERK (Euler: 1 stage, RK4: 4 stages, one step per
interval: the same discrete dynamics as every other backend), the control and state bounds,
and the obstacles as nonlinear constraints ``h(x) = ||p - c|| - (r + r_robot) >= 0`` at nodes
1..N (the terminal node included; node 0 is the measured state). Gauss-Newton Hessian.

acados generates and compiles C code once per problem *structure*: the model and its
parameters, the integrator, the horizon and step, the number of obstacles and substeps, which
states are bounded, the mode and the settings (``structure``). Everything else is set at
run time on every stage after the solver is loaded: the weights (``W``), the goal or a track's
reference (``yref`` per stage),
the bound values, and the obstacles as stage parameters ``p = (x, y, keep-out)`` per obstacle.
So a grid of obstacle fields of one shape compiles once. The code goes into one folder per
structure under the build directory (``$MPCBENCH_BUILD_DIR``, set by the harness inside the
run folder; a temporary folder otherwise) and is reused by later episodes.

SQP globalizes with acados' merit backtracking (full steps ran into an infeasible QP on
fig8-9, as a full-step SQP would). Warm start: acados keeps its last iterate (``previous``);
``shifted`` moves it one stage before the solve; ``cold`` resets the solver. RTI's very first
step, where no previous solution exists, is solved by acados' SQP to convergence (a second
solver built beside it), as the other RTI backends solve theirs by SQP, and its solution
becomes the RTI solver's iterate.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.nlp import substep_states
from mpcbench.solvers.problem import OcpProblem, horizon_reference
from mpcbench.solvers.quiet import quiet

# acados' own return codes -> the step-status vocabulary.
STATUS_MAP = {0: StepStatus.SOLVED, 1: StepStatus.FAILED, 2: StepStatus.MAX_ITER, 3: StepStatus.FAILED,
              4: StepStatus.FAILED, 5: StepStatus.SOLVED, 7: StepStatus.MAX_ITER}
NATIVE = {0: "ACADOS_SUCCESS", 1: "ACADOS_NAN_DETECTED", 2: "ACADOS_MAXITER", 3: "ACADOS_MINSTEP",
          4: "ACADOS_QP_FAILURE", 5: "ACADOS_READY", 7: "ACADOS_TIMEOUT"}
TIMEOUT = 7  # timeout_max_time (a step's compute budget) stopped the SQP
OBSTACLE_UPPER = 1e10  # acados' ACADOS_INFTY: bounds at it are masked out (a finite 1e9 made HPIPM stall)


def _load_libraries(acados: Path) -> None:
    """Load acados' shared libraries globally, so the generated solver finds them without LD_LIBRARY_PATH."""
    for name in ("libblasfeo.so", "libhpipm.so", "libacados.so"):
        path = acados / "lib" / name
        if path.is_file():
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


def _rows(problem: OcpProblem, x: Any, p: Any) -> list[Any]:
    """``||pos - c_j|| - keep_j >= 0`` with obstacle j's centre and keep-out in ``p[3j:3j+3]``."""
    import casadi as ca

    ix, iy = problem.dynamics.position
    return [ca.sqrt((x[ix] - p[3 * j]) ** 2 + (x[iy] - p[3 * j + 1]) ** 2) - p[3 * j + 2]
            for j in range(len(problem.obstacles))]


class AcadosBackend:
    """acados' OCP solver on ``problem``; ``mode`` is ``"sqp"`` or ``"rti"``."""

    def __init__(self, name: str, settings: dict[str, Any] | None = None, warm_start: str = "shifted",
                 mode: str = "rti") -> None:
        if mode not in ("sqp", "rti"):
            raise ValueError(f"mode = {mode!r}: expected 'sqp' or 'rti'")
        import acados_template  # imported here, outside the timed setup

        # acados_template guesses its source folder (three levels up) and prints that it did:
        # say it, so that it stays quiet; the t_renderer it needs is found there (bin/).
        guess = Path(acados_template.__file__).resolve().parent.parent.parent.parent
        os.environ.setdefault("ACADOS_SOURCE_DIR", str(guess))
        self._at = acados_template
        self.name, self.mode, self.warm_start = name, mode, warm_start
        self.settings = dict(settings or {})
        self.acados = Path(acados_template.utils.get_acados_path())
        self.reused = True  # whether setup found every solver it needed already built

    # -- build ------------------------------------------------------------------------------
    def _ocp(self, problem: OcpProblem, mode: str) -> Any:
        import casadi as ca

        at = self._at
        m = problem.dynamics
        N, nx, nu = problem.horizon, m.nx, m.nu
        model = at.AcadosModel()
        model.name = f"mpcbench_{mode}_" + self._key(problem, mode)[:10]
        model.x, model.u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        model.f_expl_expr = m.rhs(model.x, model.u)
        ocp = at.AcadosOcp()
        ocp.model = model
        ocp.name = model.name  # acados would append a hash of the values: the library is per structure
        opts = ocp.solver_options
        opts.N_horizon = N
        opts.tf = N * problem.dt
        opts.integrator_type = "ERK"
        opts.sim_method_num_stages = {"euler": 1, "rk4": 4}[problem.integrator]
        opts.sim_method_num_steps = 1
        opts.nlp_solver_type = "SQP_RTI" if mode == "rti" else "SQP"
        if mode == "sqp":
            opts.globalization = "MERIT_BACKTRACKING"
        opts.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        opts.hessian_approx = "GAUSS_NEWTON"
        opts.cost_scaling = np.ones(N + 1)
        opts.print_level = 0
        for key, value in self.settings.items():
            if not hasattr(opts, key):
                raise ValueError(f"settings.{key} = {value!r}: not an acados solver option")
            setattr(opts, key, value)
        _cost(ocp.cost, problem, nx, nu)
        _constraints(ocp.constraints, problem, nx, nu)
        if problem.obstacles:
            self._obstacles(ocp, problem)
        return ocp

    def _obstacles(self, ocp: Any, problem: OcpProblem) -> None:
        """The NLP backends' own rows: the node distance, and obstacle_substeps as h(x, u).

        At the integrator's states inside the interval (acados' ERK stages match it); the
        obstacles are parameters, so another field of the same shape reuses the code.
        """
        import casadi as ca

        model, con, m = ocp.model, ocp.constraints, problem.dynamics
        model.p = ca.SX.sym("p", 3 * len(problem.obstacles))
        ocp.parameter_values = self._parameters(problem)
        node = _rows(problem, model.x, model.p)
        sub = [r for x in substep_states(problem, discretize(m, problem.integrator), model.x, model.u)
               for r in _rows(problem, x, model.p)]
        model.con_h_expr, model.con_h_expr_e = ca.vertcat(*node, *sub), ca.vertcat(*node)
        con.lh, con.uh = np.zeros(len(node) + len(sub)), np.full(len(node) + len(sub), OBSTACLE_UPPER)
        con.lh_e, con.uh_e = np.zeros(len(node)), np.full(len(node), OBSTACLE_UPPER)
        if sub:  # node 0 is the measured state: only its interval's substeps
            model.con_h_expr_0 = ca.vertcat(*sub)
            con.lh_0, con.uh_0 = np.zeros(len(sub)), np.full(len(sub), OBSTACLE_UPPER)

    @staticmethod
    def structure(problem: OcpProblem) -> dict[str, Any]:
        """What the generated code depends on; the rest is set at run time (``_apply``)."""
        lo, hi = problem.state_bounds()
        elo, ehi = problem.terminal_bounds(lo, hi)
        return {"model": problem.model, "model_params": dict(problem.model_params),
                "integrator": problem.integrator, "horizon": problem.horizon, "dt": problem.dt,
                "obstacles": len(problem.obstacles),
                "substeps": problem.obstacle_substeps if problem.obstacles else 0,
                "bounded": np.flatnonzero(np.isfinite(lo) | np.isfinite(hi)).tolist(),
                "bounded_e": np.flatnonzero(np.isfinite(elo) | np.isfinite(ehi)).tolist()}

    def _key(self, problem: OcpProblem, mode: str) -> str:
        blob = json.dumps({"structure": self.structure(problem), "mode": mode, "settings": self.settings},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @staticmethod
    def _parameters(problem: OcpProblem) -> np.ndarray:
        """Each obstacle's centre and keep-out distance, the stage parameters ``p``."""
        return np.array([[o.x, o.y, keep] for o, keep in zip(problem.obstacles, problem.keep_out(), strict=True)],
                        dtype=float).ravel()

    def _apply(self, solver: Any, problem: OcpProblem) -> None:
        """Set this problem's weights, bounds and obstacles on every stage of a loaded solver."""
        N, nx, nu = problem.horizon, problem.dynamics.nx, problem.dynamics.nu
        q, r, p = problem.weight("Q"), problem.weight("R"), problem.weight("terminal_weight")
        W = 2.0 * np.block([[q, np.zeros((nx, nu))], [np.zeros((nu, nx)), r]])
        lo, hi = problem.state_bounds()
        idx = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
        elo, ehi = problem.terminal_bounds(lo, hi)
        idx_e = np.flatnonzero(np.isfinite(elo) | np.isfinite(ehi))
        params = self._parameters(problem)
        for k in range(N + 1):
            if params.size:
                solver.set(k, "p", params)
            if k == N:
                solver.cost_set(k, "W", 2.0 * p)
                if idx_e.size:
                    solver.constraints_set(k, "lbx", np.maximum(elo[idx_e], -1e9))
                    solver.constraints_set(k, "ubx", np.minimum(ehi[idx_e], 1e9))
                continue
            solver.cost_set(k, "W", W)
            solver.constraints_set(k, "lbu", np.array(problem.u_min, dtype=float))
            solver.constraints_set(k, "ubu", np.array(problem.u_max, dtype=float))
            if k and idx.size:
                solver.constraints_set(k, "lbx", np.maximum(lo[idx], -1e9))
                solver.constraints_set(k, "ubx", np.minimum(hi[idx], 1e9))

    def _build(self, problem: OcpProblem, mode: str) -> Any:
        root = Path(os.environ.get("MPCBENCH_BUILD_DIR") or tempfile.gettempdir()) / "acados"
        where = root / f"{mode}-{self._key(problem, mode)}"
        ocp = self._ocp(problem, mode)
        code = where / "c_generated_code"
        ocp.code_export_directory = str(code)
        json_file = "ocp.json"  # acados writes it into code_export_directory
        # the library acados names after the ocp (ours: the structure key), not any older build's
        built = (code / json_file).is_file() and (code / f"libacados_ocp_solver_{ocp.name}.so").is_file()
        where.mkdir(parents=True, exist_ok=True)
        cwd = os.getcwd()
        os.chdir(where)  # acados writes beside the cwd too; keep all of it in the build folder
        try:
            with quiet(1, 2):  # acados_template prints what it reuses or compiles; a run's log is ours
                # acados' own reuse check compares values too (weights, bounds, parameters) and
                # would regenerate; the key covers the structure and _apply sets the values
                solver = self._at.AcadosOcpSolver(ocp, json_file=json_file, build=not built, generate=not built,
                                                  verbose=False, check_reuse_possible=False)
        finally:
            os.chdir(cwd)
        self.reused = self.reused and built  # both solvers of RTI were found built
        self._apply(solver, problem)  # the code holds the first problem of this structure's values
        return solver

    def setup(self, problem: OcpProblem) -> None:
        """Generate and compile (or reuse) the solver for ``problem`` (RTI: and its first-step SQP)."""
        _load_libraries(self.acados)
        self.reused = True
        self.solver = self._build(problem, self.mode)
        self.first = self._build(problem, "sqp") if self.mode == "rti" else self.solver
        self.problem = problem
        self.N, self.nx, self.nu = problem.horizon, problem.dynamics.nx, problem.dynamics.nu
        self._u_ref = np.array(problem.u_ref)
        self._goal: np.ndarray | None = None
        self._started = False
        self._last = (np.zeros((self.N + 1, self.nx)), np.zeros((self.N, self.nu)))

    # -- solve ------------------------------------------------------------------------------
    def _set_goal(self, goal: np.ndarray) -> None:
        """``yref`` of every stage: the goal (set again only when it changes) or a track's rows."""
        ref = horizon_reference(goal, self.N, self.nx)
        if self._goal is not None and np.array_equal(ref, self._goal):
            return
        fixed = np.asarray(goal).ndim == 1
        for solver in {id(self.solver): self.solver, id(self.first): self.first}.values():
            if fixed:  # one yref for stages 0..N-1
                yref = np.concatenate([ref[0], self._u_ref])
                for k in range(self.N):
                    solver.set(k, "yref", yref)
            else:
                for k in range(self.N):
                    solver.set(k, "yref", np.concatenate([ref[k], self._u_ref]))
            solver.set(self.N, "yref", np.array(ref[self.N]))
        self._goal = np.array(ref)

    def _shift(self) -> None:
        xs, us = self._last  # the iterate the last solve returned (no second read from acados)
        self.solver.set_flat("x", np.concatenate([xs[1:], xs[-1:]]).ravel())
        self.solver.set_flat("u", np.concatenate([us[1:], us[-1:]]).ravel())

    def solve(self, state: np.ndarray, goal: np.ndarray) -> StepResult:
        """One control step from ``state``."""
        t0 = time.perf_counter()
        first = not self._started
        s = self.first if first else self.solver
        self._set_goal(goal)
        if self.warm_start == "cold" or first:
            s.reset()
            s.set_flat("x", np.tile(state, self.N + 1))
            s.set_flat("u", np.zeros(self.N * self.nu))
        elif self.warm_start == "shifted":
            self._shift()
        s.set(0, "lbx", state)
        s.set(0, "ubx", state)
        t1 = time.perf_counter()
        status = s.solve()
        inner = time.perf_counter() - t1
        own = float(s.get_stats("time_tot"))
        iters = int(np.sum(s.get_stats("qp_iter")))
        xs = s.get_flat("x").reshape(self.N + 1, self.nx)
        us = s.get_flat("u").reshape(self.N, self.nu)
        if first and s is not self.solver:  # RTI continues from the first step's converged plan
            self.solver.set_flat("x", xs.ravel())
            self.solver.set_flat("u", us.ravel())
        self._started = True
        self._last = (xs, us)
        step_status = STATUS_MAP.get(status, StepStatus.FAILED)
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            step_status = StepStatus.FAILED
        cost = float(s.get_cost())
        total = time.perf_counter() - t0
        return StepResult(u=us[0].copy(), u_plan=us, x_plan=xs, status=step_status,
                          native_status=NATIVE.get(status, str(status)), iterations=iters, cost=cost,
                          prepare_time=total - inner, inner_time=inner, extra={"reported_time_s": own},
                          timed_out=status == TIMEOUT)


def _cost(cost: Any, problem: OcpProblem, nx: int, nu: int) -> None:
    """LINEAR_LS stage and terminal costs: acados weighs 1/2 ||y - yref||^2_W, so W is twice our weights."""
    q, r, p = problem.weight("Q"), problem.weight("R"), problem.weight("terminal_weight")
    cost.cost_type = cost.cost_type_0 = "LINEAR_LS"
    cost.cost_type_e = "LINEAR_LS"
    cost.Vx = cost.Vx_0 = np.vstack([np.eye(nx), np.zeros((nu, nx))])
    cost.Vu = cost.Vu_0 = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
    cost.W = cost.W_0 = 2.0 * np.block([[q, np.zeros((nx, nu))], [np.zeros((nu, nx)), r]])
    cost.yref = cost.yref_0 = np.concatenate([problem.goal, problem.u_ref])
    cost.Vx_e, cost.W_e, cost.yref_e = np.eye(nx), 2.0 * p, np.array(problem.goal)


def _constraints(con: Any, problem: OcpProblem, nx: int, nu: int) -> None:
    """Control bounds, the bounded states and the terminal box (infinite bounds left out)."""
    con.x0 = np.zeros(nx)
    con.lbu, con.ubu, con.idxbu = np.array(problem.u_min), np.array(problem.u_max), np.arange(nu)
    lo, hi = problem.state_bounds()
    idx = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
    if idx.size:
        con.idxbx = idx
        con.lbx, con.ubx = np.maximum(lo[idx], -1e9), np.minimum(hi[idx], 1e9)
    elo, ehi = problem.terminal_bounds(lo, hi)
    idx_e = np.flatnonzero(np.isfinite(elo) | np.isfinite(ehi))
    if idx_e.size:  # x_N: the state bounds within the terminal box
        con.idxbx_e = idx_e
        con.lbx_e, con.ubx_e = np.maximum(elo[idx_e], -1e9), np.minimum(ehi[idx_e], 1e9)
