"""Linearized SQP and real-time iteration (RTI) over a QP route.

Each iteration linearizes the dynamics (and their Jacobians) over the whole horizon in one
mapped CasADi call, linearizes every obstacle into a half-plane per node, and solves the
resulting QP (``solvers/qp/forms.py``) with the chosen route. The cost is quadratic, so the
QP Hessian is the exact cost Hessian; the constraints' curvature is left out (Gauss-Newton).

``mode="sqp"`` iterates to convergence. Steps are accepted by a backtracking line search on
the l1 merit function ``phi = J + mu * (||dynamics gaps||_1 + sum max(0, -h_obs))`` with the
Armijo condition ``phi(z + a d) <= phi(z) + 1e-4 a D``, ``D = grad J . d - mu * violation``
and ``mu`` kept above 1.1 times the largest QP multiplier; it stops when the accepted step's
infinity norm is below ``tol``.

``mode="rti"`` solves one QP per control step, linearized around the previous solution
shifted by one stage, and applies the full step. The very first control step, where no
previous solution exists, is solved by SQP to convergence (the robot is at rest; it is
reported apart as the first solve).
"""

from __future__ import annotations

import time
from typing import Any, Protocol, cast

import casadi as ca
import numpy as np

from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.buffered import Buffered
from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.nlp import shift, substep_states
from mpcbench.solvers.problem import OcpProblem, horizon_reference
from mpcbench.solvers.qp.forms import Layout, QpSolution, SparsePattern, StageData

ARMIJO = 1e-4
MIN_STEP = 2.0**-12


class QpRoute(Protocol):
    """A QP solver route for the linearized problem (one row of ``registry.QP_ROUTES``).

    Constructed as ``Route(settings, quirks, **args)``; it imports its library there, outside
    the timed setup, and keeps the settings it passes to the solver in ``settings``.
    """

    form: str
    settings: dict[str, Any]
    warm_start: str  # "shifted", "previous" or "cold": how the route warms its own solver

    def setup(self, layout: Layout) -> None:
        """Build what stays fixed over an episode."""
        ...

    def solve(self, stage: StageData, guess: tuple[np.ndarray, np.ndarray], new_step: bool) -> QpSolution:
        """Solve the QP of this linearization."""
        ...


class DataRoute(QpRoute, Protocol):
    """A sparse route that also takes the QP's values as they are (the compiled backends' route)."""

    pattern: SparsePattern

    def solve_data(self, values: np.ndarray, lo: np.ndarray, hi: np.ndarray, goal: np.ndarray,
                   guess: tuple[np.ndarray, np.ndarray], new_step: bool,
                   z: np.ndarray | None = None) -> QpSolution:
        """Solve with A's values in the pattern's CSC order and the row bounds ``lo``, ``hi``.

        ``z`` is ``guess`` stacked as the sparse form's variables, where the caller has it.
        """
        ...


class Linearizer:
    """Dynamics values and Jacobians over the horizon in one mapped CasADi call."""

    def __init__(self, problem: OcpProblem) -> None:
        model = problem.dynamics
        N, nx, nu = problem.horizon, model.nx, model.nu
        F = discretize(model, problem.integrator, problem.dt)
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        fx = F(x, u)
        jx, ju = ca.jacobian(fx, x), ca.jacobian(fx, u)
        # the affine term c = F - A x - B u in the same call: two numpy einsums fewer per iteration
        jac = ca.Function("lin", [x, u], [fx - jx @ x - ju @ u, jx, ju]).map(N)
        X, U = ca.SX.sym("X", nx, N), ca.SX.sym("U", nu, N)
        v = ca.vertcat(ca.vec(X), ca.vec(U))  # = [xs[:-1].ravel(), us.ravel()] in numpy order
        f, a, b = jac(X, U)
        lin_all = ca.densify(ca.vertcat(ca.vec(f), ca.vec(a), ca.vec(b)))
        self._lin = Buffered(ca.Function("lin_all", [v], [lin_all]))
        self._F = Buffered(ca.Function("step_all", [v], [ca.densify(ca.vec(F.map(N)(X, U)))]))
        self.nx, self.nu, self.N = nx, nu, N
        self.S = problem.obstacle_substeps if problem.obstacles else 0
        if self.S:  # positions of the substep points and their Jacobians in (x_k, u_k)
            Fh = discretize(model, problem.integrator)
            pos = list(model.position)
            p = ca.vertcat(*[xi[pos] for xi in substep_states(problem, Fh, x, u)])  # (2 S,)
            sub = ca.Function("sub", [x, u], [p, ca.jacobian(p, ca.vertcat(x, u))]).map(N)
            ps, J = sub(X, U)
            self._sub = Buffered(ca.Function("sub_all", [v], [ca.densify(ca.vertcat(ca.vec(ps), ca.vec(J)))]))
            self._sub_p = Buffered(ca.Function("sub_pos", [v], [ca.densify(ca.vec(ps))]))

    def __call__(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, ...]:
        """(c, A, B) at the N stages of (xs[:-1], us), ``F(x, u) = A x + B u + c`` to first order.

        Shapes (N, nx), (N, nx, nx), (N, nx, nu).
        """
        N, nx, nu = self.N, self.nx, self.nu
        out = self._lin(xs[:-1], us)
        f = out[: N * nx].reshape(N, nx)
        # vec() of an (nx, N nx) matrix is column-major: stage k, column j, row i.
        A = out[N * nx: N * nx * (1 + nx)].reshape(N, nx, nx).transpose(0, 2, 1)
        B = out[N * nx * (1 + nx):].reshape(N, nu, nx).transpose(0, 2, 1)
        return f.copy(), A.copy(), B.copy()

    def step(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """F(x_k, u_k) for every stage, shape (N, nx)."""
        return self._F(xs[:-1], us).reshape(self.N, self.nx).copy()

    def substeps(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Substep positions (N, S, 2) of every interval and their Jacobians (N, S, 2, nx + nu)."""
        N, S, nxu = self.N, self.S, self.nx + self.nu
        out = self._sub(xs[:-1], us)
        p = out[: N * 2 * S].reshape(N, S, 2)
        J = out[N * 2 * S:].reshape(N, nxu, 2 * S).transpose(0, 2, 1).reshape(N, S, 2, nxu)
        return p.copy(), J.copy()

    def substep_positions(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Substep positions (N, S, 2), without Jacobians (for the merit function)."""
        return self._sub_p(xs[:-1], us).reshape(self.N, self.S, 2).copy()


class SqpBackend:
    """Linearized SQP (``mode="sqp"``) or RTI (``mode="rti"``) over the QP route ``qp``.

    Parameters
    ----------
    name : registry name
    route : the QP route, built by the registry from its row
    mode : ``"sqp"`` or ``"rti"``
    max_iter : SQP iterations per control step (and for RTI's first step)
    tol : step size (infinity norm) at which SQP stops
    warm_start : where the SQP starts (RTI: where it linearizes): the previous solution
        ``"shifted"`` by one stage, as it was (``"previous"``), or the current state repeated
        with zero controls (``"cold"``); the route warms its QP solver the same way

    """

    def __init__(self, name: str, route: QpRoute, mode: str = "sqp", max_iter: int = 50,
                 tol: float = 1e-6, warm_start: str = "shifted", compiled: bool = False,
                 budget_s: float | None = None) -> None:
        if mode not in ("sqp", "rti"):
            raise ValueError(f"mode = {mode!r}: expected 'sqp' or 'rti'")
        self.name, self.route, self.mode, self.warm_start = name, route, mode, warm_start
        self.max_iter, self.tol, self.compiled = max_iter, tol, compiled
        self.budget_s = budget_s  # a step's compute budget: no SQP iteration starts that would end past it

    def setup(self, problem: OcpProblem) -> None:
        """Build the linearizer and the QP route (compiled: and the QP data's C library)."""
        self.problem = problem
        self.layout = Layout.from_problem(problem)
        self.lin = Linearizer(problem)
        self.route.setup(self.layout)
        self._data: Any = None
        self._at: Any = None  # a route that takes the linearization point itself (HPIPM's C API)
        if hasattr(self.route, "solve_at"):
            from mpcbench.solvers.qp.hpipm_c import HpipmData

            self._at = self.route
            self._at.bind(HpipmData(problem, self.layout))
        elif self.compiled:  # a sparse route with ``solve_data``: the QP's values come from generated C
            from mpcbench.solvers.compiled import QpData

            self._sparse = cast(DataRoute, self.route)
            self._data = QpData(problem, self.layout, self._sparse.pattern)
        self._centers = np.array([[o.x, o.y] for o in problem.obstacles]).reshape(-1, 2)
        self._radii = problem.keep_out()
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._ref_key: bytes | None = None  # the bytes of the goal ``_ref`` was made from
        self._ref = np.zeros(0)
        self._offset_goal = b""  # the bytes of the reference the offset was made for
        self._offset_value = 0.0

    # -- pieces of an iteration --------------------------------------------------------------
    def _stage(self, xs: np.ndarray, us: np.ndarray, state: np.ndarray, goal: np.ndarray) -> StageData:
        c, A, B = self.lin(xs, us)
        normal, d = self._half_planes(xs[1:, list(self.layout.pos)])  # nodes 1..N
        sub_a, sub_b = self._substep_rows(xs, us)
        ref = horizon_reference(goal, self.layout.N, self.layout.nx)
        return StageData(state, ref, A, B, c, normal, d, sub_a, sub_b)

    def _half_planes(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (..., M, 2) and offsets (..., M) of the half-planes ``n . p >= d`` at points p (..., 2)."""
        if not len(self._radii):  # no obstacle: nothing to compute
            return np.zeros((*p.shape[:-1], 0, 2)), np.zeros((*p.shape[:-1], 0))
        diff = p[..., None, :] - self._centers
        dist = np.linalg.norm(diff, axis=-1, keepdims=True)
        normal = np.where(dist > 1e-9, diff / np.maximum(dist, 1e-9), np.array([1.0, 0.0]))
        return normal, np.einsum("...jp,jp->...j", normal, self._centers) + self._radii

    def _substep_rows(self, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The half-planes at the substep points, linearized in (x_k, u_k): rows a . [x_k; u_k] >= b."""
        L = self.layout
        if not L.n_sub:
            return np.zeros((L.N, 0, L.nx + L.nu)), np.zeros((L.N, 0))
        p, J = self.lin.substeps(xs, us)  # (N, S, 2), (N, S, 2, nxu)
        normal, d = self._half_planes(p)  # (N, S, M, 2), (N, S, M)
        a = np.einsum("ksmp,kspc->ksmc", normal, J)
        z = np.hstack([xs[:-1], us])
        b = d - np.einsum("ksmp,ksp->ksm", normal, p) + np.einsum("ksmc,kc->ksm", a, z)
        return a.reshape(L.N, L.n_sub, -1), b.reshape(L.N, L.n_sub)

    def cost(self, xs: np.ndarray, us: np.ndarray, goal: np.ndarray) -> float:
        """The problem's objective of a trajectory."""
        return self.layout.cost(xs, us, goal)

    def _offset(self, goal: np.ndarray) -> float:
        """The cost's constant beyond the QP objective (``Layout.cost_offset``), kept per reference."""
        key = goal.tobytes()
        if key != self._offset_goal:
            self._offset_goal, self._offset_value = key, self.layout.cost_offset(goal)
        return self._offset_value

    def violation(self, xs: np.ndarray, us: np.ndarray, state: np.ndarray) -> float:
        """l1 norm of the nonlinear constraint violation (dynamics gaps, obstacles)."""
        gaps = np.abs(xs[1:] - self.lin.step(xs, us)).sum() + np.abs(xs[0] - state).sum()
        if len(self._radii):
            points = [xs[1:, list(self.layout.pos)]]
            if self.layout.n_sub:
                points.append(self.lin.substep_positions(xs, us).reshape(-1, 2))
            p = np.vstack(points)
            dist = np.linalg.norm(p[:, None, :] - self._centers[None, :, :], axis=2)
            gaps += np.maximum(0.0, self._radii[None, :] - dist).sum()
        return float(gaps)

    def _line_search(self, xs: np.ndarray, us: np.ndarray, dx: np.ndarray, du: np.ndarray,
                     state: np.ndarray, goal: np.ndarray, mu: float) -> float:
        viol0 = self.violation(xs, us, state)
        phi0 = self.cost(xs, us, goal) + mu * viol0
        gx, gu = self.layout.cost_gradient(xs, us, goal)
        slope = float(np.sum(gx * dx) + np.sum(gu * du)) - mu * viol0
        alpha = 1.0
        while alpha > MIN_STEP:
            xt, ut = xs + alpha * dx, us + alpha * du
            phi = self.cost(xt, ut, goal) + mu * self.violation(xt, ut, state)
            if phi <= phi0 + ARMIJO * alpha * min(slope, 0.0):
                return alpha
            alpha *= 0.5
        return alpha

    # -- solve -------------------------------------------------------------------------------
    def _start(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first iterate, as the warm-start policy says, from ``state``."""
        L = self.layout
        if self._prev is None or self.warm_start == "cold":
            xs, us = np.tile(state, (L.N + 1, 1)), np.clip(np.zeros((L.N, L.nu)), L.u_lo, L.u_hi)
        elif self.warm_start == "previous":
            xs, us = self._prev[0].copy(), self._prev[1].copy()
        else:
            xs, us = shift(self._prev[0]), shift(self._prev[1])
        xs[0] = state
        return xs, us

    def _qp(self, xs: np.ndarray, us: np.ndarray, state: np.ndarray, goal: np.ndarray,
            new_step: bool, duals: bool = True) -> QpSolution:
        """The QP linearized at (xs, us), solved by the route: from generated data where it has some."""
        if self._at is not None:
            return cast(QpSolution, self._at.solve_at(state, goal, (xs, us), duals=duals))
        if self._data is not None:
            z = self.layout.stack(xs, us)
            values, head = self._data(z, state)
            return self._sparse.solve_data(values, *self._sparse.pattern.bounds_from(head), goal, (xs, us),
                                           new_step=new_step, z=z)
        return self.route.solve(self._stage(xs, us, state, goal), (xs, us), new_step=new_step)

    def solve(self, state: np.ndarray, goal: np.ndarray) -> StepResult:
        """One control step: RTI's single QP, or SQP iterations to convergence."""
        t0 = time.perf_counter()
        L = self.layout
        key = goal.tobytes() if isinstance(goal, np.ndarray) else None
        if key is None or key != self._ref_key:  # the reference of nodes 0..N, made again when the goal moves
            self._ref, self._ref_key = horizon_reference(goal, L.N, L.nx), key
        goal = self._ref
        xs, us = self._start(state)
        one_qp = self.mode == "rti" and self._prev is not None
        qp_iters, t_solve, t_own, mu, it, t_it = 0, 0.0, 0.0, 0.0, 0, t0
        status, native = StepStatus.MAX_ITER, ""
        known_iters, timed_out, cost = True, False, float("nan")
        for it in range(1, (1 if one_qp else self.max_iter) + 1):
            now = time.perf_counter()
            # acados' "LAST" heuristic: no iteration starts that would end past the budget if it took
            # as long as the last one
            if it > 1 and self.budget_s is not None and 2 * now - t_it - t0 > self.budget_s:
                it -= 1  # the iterations made
                status, native, timed_out = StepStatus.MAX_ITER, f"budget spent after {it} SQP iterations", True
                break
            sol = self._qp(xs, us, state, goal, new_step=it == 1, duals=not one_qp)
            t_solve += sol.inner_time
            t_own += sol.reported_time
            known_iters &= sol.iterations >= 0
            qp_iters += max(sol.iterations, 0)
            native = sol.native_status
            if not sol.ok:
                status = sol.status
                timed_out = self.budget_s is not None and "time" in native.lower()  # the QP's own limit
                break
            if one_qp:
                xs, us, status = sol.xs, sol.us, sol.status
                if np.isfinite(sol.objective):  # the plan is the QP's solution: its objective is the cost
                    cost = sol.objective + self._offset(goal)
                break
            dx, du = sol.xs - xs, sol.us - us
            t_it = now  # when this iteration began
            mu = max(mu, 1.1 * sol.multiplier_norm + 1e-3)
            alpha = self._line_search(xs, us, dx, du, state, goal, mu)
            xs, us = xs + alpha * dx, us + alpha * du
            if alpha * max(np.max(np.abs(dx)), np.max(np.abs(du))) < self.tol:
                status, native = StepStatus.SOLVED, f"converged in {it} SQP iterations"
                break
        else:
            native = f"no convergence in {it} SQP iterations (last QP: {native})"
        if np.isfinite(xs).all() and np.isfinite(us).all():
            self._prev = (xs, us)
        total = time.perf_counter() - t0
        return StepResult(
            u=us[0].copy(), u_plan=us, x_plan=xs, status=status, native_status=native,
            iterations=qp_iters if known_iters else -1,
            # a plan without the QP's objective is priced when the record asks, after the step's time
            cost=cost if np.isfinite(cost) else (lambda: self.cost(xs, us, goal)),
            prepare_time=total - t_solve, inner_time=t_solve,
            extra={"sqp_iterations": float(it), "reported_time_s": t_own},
            timed_out=timed_out,
        )

