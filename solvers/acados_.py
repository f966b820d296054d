"""acados (SQP and SQP-RTI, HPIPM with partial condensing) on the same ``OcpProblem``.

The problem is handed to acados_template as it stands: the cost as LINEAR_LS (``W = 2 diag(Q,
R)``, terminal ``2 diag(P)``, the goal as ``yref``; acados' cost scaling dt on every node, so
the objective is ours x dt and is reported divided by dt), the integrator as ERK (Euler: 1
stage, RK4: 4 stages, one step per interval: the same discrete dynamics as every other
backend), the control and state bounds,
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

Each step goes through acados' C entry points, bound once on preallocated buffers (``Direct``),
not acados_template's checked getters and setters.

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
import math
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
QP_ITER_ROW = 6  # the SQP statistics table's row of QP iterations (acados_template reads the same)
TIMEOUT = 7  # timeout_max_time (a step's compute budget) stopped the SQP
# acados' ACADOS_INFTY: bounds at it are masked out (a finite 1e9 made HPIPM stall: on a one-sided
# obstacle row, and on a one-sided state bound such as the chain's wall, 50 QP iterations every step)
INFTY = OBSTACLE_UPPER = 1e10
# what the generated code holds beyond the structure and the settings: a change here is a new build
GENERATED = {"cost_scaling": "dt on every node", "tolerances": "stationarity and complementarity x dt",
             "infinite bounds": INFTY}


def acados_root() -> Path:
    """acados' source folder, where ``make acados`` built it (lib/, bin/), as acados_template finds it.

    acados_template guesses the folder (three levels above it) and prints that it did: say it, so
    that it stays quiet.
    """
    import acados_template

    guess = Path(acados_template.__file__).resolve().parent.parent.parent.parent
    os.environ.setdefault("ACADOS_SOURCE_DIR", str(guess))
    return Path(acados_template.utils.get_acados_path())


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

        self.acados = acados_root()  # the t_renderer acados_template needs is found there (bin/)
        self._at = acados_template
        self.name, self.mode, self.warm_start = name, mode, warm_start
        self.settings = dict(settings or {})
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
        # acados' own scaling, dt on every node (its default but for the terminal node's 1): the
        # objective is ours x dt, so the argmin is ours and ``solve`` reports the cost / dt. With
        # scaling 1 the first SQP solve of fig7 stopped at the iteration limit (the merit line
        # search took steps of 0.06 from iteration 11); with dt it converges in 16 iterations.
        # Stationarity and complementarity scale with the objective: their tolerances too.
        opts.cost_scaling = np.full(N + 1, problem.dt)
        opts.print_level = 0
        for key, value in self.settings.items():
            if not hasattr(opts, key):
                raise ValueError(f"settings.{key} = {value!r}: not an acados solver option")
            setattr(opts, key, value)
        for key in ("nlp_solver_tol_stat", "nlp_solver_tol_comp", "qp_solver_tol_stat", "qp_solver_tol_comp"):
            value = getattr(opts, key)
            if value is not None:
                setattr(opts, key, value * problem.dt)
        if opts.qp_solver_cond_N is not None and opts.qp_solver_cond_N > N:
            opts.qp_solver_cond_N = N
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
        blob = json.dumps({"structure": self.structure(problem), "mode": mode, "settings": self.settings,
                           "generated": GENERATED},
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
                    solver.constraints_set(k, "lbx", np.maximum(elo[idx_e], -INFTY))
                    solver.constraints_set(k, "ubx", np.minimum(ehi[idx_e], INFTY))
                continue
            solver.cost_set(k, "W", W)
            solver.constraints_set(k, "lbu", np.array(problem.u_min, dtype=float))
            solver.constraints_set(k, "ubu", np.array(problem.u_max, dtype=float))
            if k and idx.size:
                solver.constraints_set(k, "lbx", np.maximum(lo[idx], -INFTY))
                solver.constraints_set(k, "ubx", np.minimum(hi[idx], INFTY))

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
        self._goal = b""  # the bytes of the goal or reference last set
        self._started = False
        self.scaling = problem.dt  # acados' cost_scaling on every node (``_ocp``): its objective is ours x dt
        solvers = [self.solver] if self.first is self.solver else [self.solver, self.first]
        self._directs = [Direct(s, self.N, self.nx, self.nu, mode) for s, mode in
                         zip(solvers, [self.mode, "sqp"], strict=False)]

    # -- solve ------------------------------------------------------------------------------
    def _set_goal(self, goal: np.ndarray) -> None:
        """``yref`` of every stage: the goal (set again only when it changes) or a track's rows."""
        key = np.asarray(goal, dtype=float).tobytes()  # a fixed goal compared as it came, not broadcast
        if key == self._goal:
            return
        ref = horizon_reference(goal, self.N, self.nx)
        for direct in self._directs:
            direct.set_yref(ref, self._u_ref)
        self._goal = key

    def solve(self, state: np.ndarray, goal: np.ndarray) -> StepResult:
        """One control step from ``state``, through acados' C entry points (``Direct``)."""
        t0 = time.perf_counter()
        first = not self._started
        s, d = (self.first, self._directs[-1]) if first else (self.solver, self._directs[0])
        self._set_goal(goal)
        if self.warm_start == "cold" or first:
            s.reset()
            d.x[:] = np.tile(state, self.N + 1)
            d.u[:] = 0.0
            d.put_iterate()
        elif self.warm_start == "shifted":
            d.shift()  # the iterate the last solve returned, one stage on (no second read from acados)
            d.put_iterate()
        d.fix_x0(state)
        t1 = time.perf_counter()
        status = d.solve()
        inner = time.perf_counter() - t1
        own = d.time_tot()
        iters = d.qp_iterations()
        xs, us = d.take_iterate()
        cost = d.cost() / self.scaling
        if first and s is not self.solver:  # RTI continues from the first step's converged plan
            main = self._directs[0]
            main.x[:], main.u[:] = d.x, d.u
            main.put_iterate()
        self._started = True
        step_status = STATUS_MAP.get(status, StepStatus.FAILED)
        if not math.isfinite(float(d.x.sum()) + float(d.u.sum())):  # a NaN or an infinity anywhere
            step_status = StepStatus.FAILED
        total = time.perf_counter() - t0
        return StepResult(u=us[0].copy(), u_plan=us, x_plan=xs, status=step_status,
                          native_status=NATIVE.get(status, str(status)), iterations=iters, cost=cost,
                          prepare_time=total - inner, inner_time=inner, extra={"reported_time_s": own},
                          timed_out=status == TIMEOUT)


class Direct:
    """acados' C entry points for one loaded solver, bound once, on preallocated buffers.

    acados_template's ``set``/``get_flat``/``get_stats`` check dimensions, convert and copy on
    every call, and ``get_stats('qp_iter')`` builds the whole statistics table: together they
    cost as much as acados' own solve on fig7. Here each call is one ctypes call on a buffer
    that lives as long as the solver: ``ocp_nlp_set_all``/``get_all`` for the iterate,
    ``ocp_nlp_constraints_model_set`` for x0, ``ocp_nlp_cost_model_set`` for ``yref``,
    ``ocp_nlp_get`` for ``time_tot``, the QP iterations and the cost. The argument types are the
    ones acados_template declares on the same library.
    """

    def __init__(self, solver: Any, N: int, nx: int, nu: int, mode: str) -> None:
        lib, vp = solver.acados_lib, ctypes.c_void_p
        self.N, self.nx, self.nu, self.mode = N, nx, nu, mode
        self._config, self._dims = vp(solver.nlp_config), vp(solver.nlp_dims)
        self._in, self._out, self._solver = vp(solver.nlp_in), vp(solver.nlp_out), vp(solver.nlp_solver)
        self._capsule = vp(solver.capsule)
        self._solve = getattr(solver.shared_lib, f"{solver.ocp.name}_acados_solve")
        self._set_all, self._get_all = lib.ocp_nlp_set_all, lib.ocp_nlp_get_all
        self._constraint, self._cost_set = lib.ocp_nlp_constraints_model_set, lib.ocp_nlp_cost_model_set
        self._get, self._eval_cost = lib.ocp_nlp_get, lib.ocp_nlp_eval_cost
        self.x, self.u = np.zeros((N + 1) * nx), np.zeros(N * nu)
        self._x0, self._yref = np.zeros(nx), np.zeros(nx + nu)
        self._ptr = {name: vp(a.ctypes.data) for name, a in
                     (("x", self.x), ("u", self.u), ("x0", self._x0), ("yref", self._yref))}
        self._double, self._int = ctypes.c_double(0.0), ctypes.c_int(0)
        self._pd, self._pi = vp(ctypes.addressof(self._double)), vp(ctypes.addressof(self._int))
        if mode == "sqp":  # the statistics table (stat_n + 1 rows of up to stat_m iterations)
            self._get(self._solver, b"stat_n", self._pi)
            rows = self._int.value + 1
            self._get(self._solver, b"stat_m", self._pi)
            self._stat_m = self._int.value
            self._stats = np.zeros(rows * self._stat_m)
            self._pstats = vp(self._stats.ctypes.data)

    def set_yref(self, ref: np.ndarray, u_ref: np.ndarray) -> None:
        """``yref`` of stages 0..N-1 (``[ref_k; u_ref]``) and N (``ref_N``)."""
        self._yref[self.nx:] = u_ref
        for k in range(self.N + 1):
            self._yref[: self.nx] = ref[k]
            self._cost_set(self._config, self._dims, self._in, k, b"yref", self._ptr["yref"])

    def shift(self) -> None:
        """The iterate in the buffers, moved one stage on (the last stage repeated)."""
        nx, nu = self.nx, self.nu
        self.x[:-nx] = self.x[nx:]
        self.u[:-nu] = self.u[nu:]

    def put_iterate(self) -> None:
        """The buffers' iterate into the solver."""
        self._set_all(self._solver, self._in, self._out, b"x", self._ptr["x"])
        self._set_all(self._solver, self._in, self._out, b"u", self._ptr["u"])

    def take_iterate(self) -> tuple[np.ndarray, np.ndarray]:
        """The solver's iterate into the buffers, and copies of it as (states, controls)."""
        self._get_all(self._solver, self._in, self._out, b"x", self._ptr["x"])
        self._get_all(self._solver, self._in, self._out, b"u", self._ptr["u"])
        return self.x.reshape(self.N + 1, self.nx).copy(), self.u.reshape(self.N, self.nu).copy()

    def fix_x0(self, state: np.ndarray) -> None:
        """Node 0's bounds: the measured state."""
        self._x0[:] = state
        for field in (b"lbx", b"ubx"):
            self._constraint(self._config, self._dims, self._in, self._out, 0, field, self._ptr["x0"])

    def solve(self) -> int:
        """acados' solve; its status."""
        return int(self._solve(self._capsule))

    def time_tot(self) -> float:
        """acados' own time of the last solve [s]."""
        self._get(self._solver, b"time_tot", self._pd)
        return self._double.value

    def qp_iterations(self) -> int:
        """QP iterations of the last solve: the one QP's (RTI), or summed over the SQP iterations."""
        if self.mode == "rti":
            self._get(self._solver, b"qp_iter", self._pi)
            return self._int.value
        self._get(self._solver, b"nlp_iter", self._pi)
        used = min(self._int.value + 1, self._stat_m)  # acados writes row r of the table at [r used, (r+1) used)
        self._get(self._solver, b"statistics", self._pstats)
        return int(np.sum(self._stats[QP_ITER_ROW * used: (QP_ITER_ROW + 1) * used]))

    def cost(self) -> float:
        """The (scaled) objective of the current iterate, as acados evaluates it."""
        self._eval_cost(self._solver, self._in, self._out)
        self._get(self._solver, b"cost_value", self._pd)
        return self._double.value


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
        con.lbx, con.ubx = np.maximum(lo[idx], -INFTY), np.minimum(hi[idx], INFTY)
    elo, ehi = problem.terminal_bounds(lo, hi)
    idx_e = np.flatnonzero(np.isfinite(elo) | np.isfinite(ehi))
    if idx_e.size:  # x_N: the state bounds within the terminal box
        con.idxbx_e = idx_e
        con.lbx_e, con.ubx_e = np.maximum(elo[idx_e], -INFTY), np.minimum(ehi[idx_e], INFTY)
