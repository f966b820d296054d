"""The linearized MPC QP in sparse (multiple-shooting) and condensed (controls-only) form.

Around a trajectory (xbar, ubar) the dynamics become ``x_{k+1} = A_k x_k + B_k u_k + c_k``
and each obstacle j at node k (k = 1..N) the half-plane ``n_kj . p_k >= d_kj``, tangent to
the obstacle grown by the robot radius, facing the linearization point. Node 0 is the
measured state and carries no obstacle row (no decision can change it). With
``obstacle_substeps`` the same half-planes are also taken at the integrator's intermediate
states inside each interval k = 0..N-1; such a point is a function of (x_k, u_k), so its row
``a . [x_k; u_k] >= b`` is a stage row of interval k (interval 0 included: u_0 moves it).
The cost is the problem's own quadratic cost (full Q, R and terminal matrices), so its
Hessian is exact (Gauss-Newton = exact Hessian here).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.problem import OcpProblem, horizon_reference


@dataclass(frozen=True)
class Layout:
    """Dimensions, weights and bounds of the QP, fixed for an episode."""

    N: int
    nx: int
    nu: int
    n_obs: int
    pos: tuple[int, int]
    q: np.ndarray  # (nx, nx) stage state weight
    r: np.ndarray  # (nu, nu)
    p: np.ndarray  # (nx, nx) terminal weight (zeros without one)
    u_ref: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    x_lo: np.ndarray  # (nx,) -inf where free, nodes 1..N-1
    x_hi: np.ndarray
    xN_lo: np.ndarray  # (nx,) node N: the state bounds within the terminal box
    xN_hi: np.ndarray
    substeps: int = 0  # obstacle points inside each interval (0 without obstacles)

    @classmethod
    def from_problem(cls, problem: OcpProblem) -> Layout:
        """The layout of ``problem``'s linearized QP."""
        m = problem.dynamics
        x_lo, x_hi = problem.state_bounds()
        xN_lo, xN_hi = problem.terminal_bounds(x_lo, x_hi)
        return cls(
            N=problem.horizon, nx=m.nx, nu=m.nu, n_obs=len(problem.obstacles), pos=m.position,
            q=problem.weight("Q"), r=problem.weight("R"), p=problem.weight("terminal_weight"),
            u_ref=np.array(problem.u_ref), u_lo=np.array(problem.u_min), u_hi=np.array(problem.u_max),
            x_lo=x_lo, x_hi=x_hi, xN_lo=xN_lo, xN_hi=xN_hi,
            substeps=problem.obstacle_substeps if problem.obstacles else 0,
        )

    @property
    def n_sub(self) -> int:
        """Substep obstacle rows per interval (substeps x obstacles)."""
        return self.substeps * self.n_obs

    @cached_property
    def hessian(self) -> sp.csc_matrix:
        """The sparse form's Hessian 2 blockdiag(Q, R, ..., Q, R, P), stage-block structured.

        Its pattern is the blocks' own (a diagonal weight gives a diagonal Hessian); stored
        entries that are zero are dropped, so OSQP, PIQP and HPIPM see the true structure.
        Built once: ``linear_cost`` needs it at every goal (every QP in the qpsolvers routes).
        """
        nx, nxu = self.nx, self.nx + self.nu
        stage = np.zeros((nxu, nxu))
        stage[:nx, :nx], stage[nx:, nx:] = self.q, self.r
        i, j = np.nonzero(stage)  # the stage block's entries, repeated N times, then P's
        off = (np.arange(self.N) * nxu)[:, None]
        it, jt = np.nonzero(self.p)
        rows = np.concatenate([(off + i).ravel(), self.N * nxu + it])
        cols = np.concatenate([(off + j).ravel(), self.N * nxu + jt])
        vals = 2.0 * np.concatenate([np.tile(stage[i, j], self.N), self.p[it, jt]])
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.nz, self.nz))

    @cached_property
    def node_weights(self) -> np.ndarray:
        """(N, nx, nx): the state weight of nodes 1..N (Q, ..., Q, terminal)."""
        return np.concatenate([np.broadcast_to(self.q, (self.N - 1, self.nx, self.nx)), self.p[None]])

    def cost(self, xs: np.ndarray, us: np.ndarray, goal: np.ndarray) -> float:
        """The problem's objective of a trajectory towards ``goal`` (nx,) or a reference (N+1, nx)."""
        dx, du = xs - goal, us - self.u_ref
        stage = np.sum((dx[:-1] @ self.q) * dx[:-1]) + np.sum((du @ self.r) * du)
        return float(stage + dx[-1] @ self.p @ dx[-1])

    def cost_offset(self, goal: np.ndarray) -> float:
        """``cost - (1/2 z'Hz + q'z)`` of the sparse form (q = ``linear_cost``): 1/2 z_ref' H z_ref."""
        zref = self.reference(goal)
        return 0.5 * float(zref @ (self.hessian @ zref))

    def reference(self, goal: np.ndarray) -> np.ndarray:
        """z_ref: the state reference of every node (``goal`` (nx,) or (N+1, nx)) and ``u_ref``, stacked."""
        ref = horizon_reference(goal, self.N, self.nx)
        return self.stack(ref, np.broadcast_to(self.u_ref, (self.N, self.nu)))

    def cost_gradient(self, xs: np.ndarray, us: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient of ``cost`` in the states (N+1, nx) and the controls (N, nu)."""
        dx = xs - goal
        gx = np.vstack([2.0 * dx[:-1] @ self.q, 2.0 * self.p @ dx[-1]])
        return gx, 2.0 * (us - self.u_ref) @ self.r

    @property
    def nz(self) -> int:
        """Number of variables of the sparse form."""
        return self.N * (self.nx + self.nu) + self.nx

    def stack(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """(N+1, nx) states and (N, nu) controls -> z."""
        return np.concatenate([np.hstack([xs[:-1], us]).ravel(), xs[-1]])

    def unstack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z -> (states, controls)."""
        N, nx = self.N, self.nx
        stages = z[: N * (nx + self.nu)].reshape(N, nx + self.nu)
        xs = np.empty((N + 1, nx))
        xs[:N] = stages[:, :nx]
        xs[N] = z[N * (nx + self.nu):]
        return xs, stages[:, nx:].copy()


@dataclass
class StageData:
    """The linearization of one SQP iterate."""

    x0: np.ndarray  # measured state
    goal: np.ndarray  # (N+1, nx) the state reference of nodes 0..N (a fixed goal repeated)
    A: np.ndarray  # (N, nx, nx)
    B: np.ndarray  # (N, nx, nu)
    c: np.ndarray  # (N, nx)
    obs_n: np.ndarray  # (N, M, 2) normals at nodes 1..N
    obs_d: np.ndarray  # (N, M)
    sub_a: np.ndarray  # (N, n_sub, nx + nu) substep rows of interval k on [x_k; u_k]
    sub_b: np.ndarray  # (N, n_sub) their lower bounds

    @classmethod
    def zero(cls, layout: Layout) -> StageData:
        """All-zero data of ``layout``'s shapes (to fix a pattern before the first linearization)."""
        N, nx, nu, M, S = layout.N, layout.nx, layout.nu, layout.n_obs, layout.n_sub
        return cls(np.zeros(nx), np.zeros((N + 1, nx)), np.zeros((N, nx, nx)), np.zeros((N, nx, nu)),
                   np.zeros((N, nx)), np.zeros((N, M, 2)), np.zeros((N, M)), np.zeros((N, S, nx + nu)),
                   np.zeros((N, S)))


@dataclass
class QpSolution:
    """A QP route's answer, in trajectory form."""

    status: StepStatus  # mapped through the route's STATUS_MAP
    native_status: str  # the solver's own code or message
    xs: np.ndarray
    us: np.ndarray
    multiplier_norm: float  # largest |multiplier| of the dynamics and obstacle rows
    iterations: int  # -1 where the solver does not report them
    inner_time: float  # seconds inside the solver call
    reported_time: float = float("nan")  # the solver's own time where a wrapper reports it
    objective: float = float("nan")  # the sparse form's 1/2 z'Hz + q'z at the solution, if the solver says

    @property
    def ok(self) -> bool:
        """Whether the QP was solved (possibly to a looser tolerance) with a finite solution."""
        return self.status.success


def failed(native: str, guess: tuple[np.ndarray, np.ndarray], iterations: int, inner_time: float,
           status: StepStatus = StepStatus.FAILED) -> QpSolution:
    """The answer of a QP that gave no usable solution: the guess back, with why."""
    return QpSolution(status, native, guess[0], guess[1], 0.0, iterations, inner_time)


def checked(status: StepStatus, z: np.ndarray) -> StepStatus:
    """``status``, or FAILED when a 'successful' solution holds a NaN or an infinity."""
    return status if not status.success or bool(np.all(np.isfinite(z))) else StepStatus.FAILED


def hessian(layout: Layout) -> sp.csc_matrix:
    """The sparse form's Hessian (``Layout.hessian``, built once per layout)."""
    return layout.hessian


def linear_cost(layout: Layout, goal: np.ndarray) -> np.ndarray:
    """q = -H z_ref of the sparse form (``goal`` (nx,) or a reference (N+1, nx))."""
    return -(hessian(layout) @ layout.reference(goal))


def variable_bounds(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of z: controls always, states of nodes 1..N where bounded, x0 free.

    Node N takes the state bounds within the terminal box.
    """
    free = np.full(layout.nx, np.inf)
    lo = np.concatenate([np.concatenate([-free, layout.u_lo]),
                         np.tile(np.concatenate([layout.x_lo, layout.u_lo]), layout.N - 1), layout.xN_lo])
    hi = np.concatenate([np.concatenate([free, layout.u_hi]),
                         np.tile(np.concatenate([layout.x_hi, layout.u_hi]), layout.N - 1), layout.xN_hi])
    return lo, hi


class SparsePattern:
    """Fixed-pattern CSC matrices of the sparse form, filled from StageData in place.

    Rows: initial condition (nx), dynamics (N nx), obstacle rows (``n_obs_rows``: the node
    half-planes, N M, then the substep rows, N n_sub, interval by interval), and, when
    ``with_bounds``, one identity row per bounded variable (OSQP keeps bounds in A).
    ``data(stage)`` returns the CSC data array in the matrix's own order, so a solver can
    update its copy without rebuilding the pattern.
    """

    def __init__(self, layout: Layout, with_bounds: bool, infinity: float = np.inf) -> None:
        N, nx, nu, M, S = layout.N, layout.nx, layout.nu, layout.n_obs, layout.n_sub
        nxu = nx + nu
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        eye_r, eye_c = np.arange(nx), np.arange(nx)
        rows.append(eye_r)
        cols.append(eye_c)  # x0 = state
        kk, ii, jj = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nx), indexing="ij")
        rows.append((nx + kk * nx + ii).ravel())
        cols.append((kk * nxu + jj).ravel())  # -A_k at x_k
        kk, ii, jj = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nu), indexing="ij")
        rows.append((nx + kk * nx + ii).ravel())
        cols.append((kk * nxu + nx + jj).ravel())  # -B_k at u_k
        k2, i2 = np.meshgrid(np.arange(N), np.arange(nx), indexing="ij")
        rows.append((nx + k2 * nx + i2).ravel())
        cols.append(((k2 + 1) * nxu + i2).ravel())  # +I at x_{k+1}
        self.n_eq = nx + N * nx
        kk, jj, pp = np.meshgrid(np.arange(N), np.arange(M), np.arange(2), indexing="ij")
        rows.append((self.n_eq + kk * M + jj).ravel())
        cols.append(((kk + 1) * nxu + np.array(layout.pos)[pp]).ravel())  # n_kj . p_k
        self.n_node_rows = N * M
        kk, jj, cc = np.meshgrid(np.arange(N), np.arange(S), np.arange(nxu), indexing="ij")
        rows.append((self.n_eq + self.n_node_rows + kk * S + jj).ravel())
        cols.append((kk * nxu + cc).ravel())  # a . [x_k; u_k]
        self.n_obs_rows = N * M + N * S
        lo, hi = variable_bounds(layout)
        self.bounded = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi)) if with_bounds else np.array([], int)
        first_bound = self.n_eq + self.n_obs_rows
        rows.append(first_bound + np.arange(len(self.bounded)))
        cols.append(self.bounded)
        self.n_rows = first_bound + len(self.bounded)
        r, c = np.concatenate(rows), np.concatenate(cols)
        sizes = [nx, N * nx * nx, N * nx * nu, N * nx, N * M * 2, N * S * nxu, len(self.bounded)]
        self._offsets = np.cumsum([0, *sizes])  # where each block's values sit in the COO order
        ids = sp.coo_matrix((np.arange(1, len(r) + 1, dtype=float), (r, c)),
                            shape=(self.n_rows, layout.nz)).tocsc()
        self.perm = ids.data.astype(np.int64) - 1  # CSC slot -> COO entry
        self.indices, self.indptr = ids.indices.copy(), ids.indptr.copy()
        self.shape = (self.n_rows, layout.nz)
        self._values = np.ones(len(r))
        self.layout = layout
        self._lower = np.concatenate([np.zeros(self.n_eq + self.n_obs_rows), lo[self.bounded]]).clip(-infinity)
        self._upper = np.concatenate([np.zeros(self.n_eq), np.full(self.n_obs_rows, np.inf),
                                      hi[self.bounded]]).clip(None, infinity)
        # shift_duals as one gather: row r of the shifted multipliers is row _shift[r] (n_rows: zero)
        self._shift = np.rint(self._shifted(np.arange(1.0, self.n_rows + 1)) - 1).astype(np.int64)
        self._shift[self._shift < 0] = self.n_rows

    def data(self, stage: StageData) -> np.ndarray:
        """CSC data of A for this linearization."""
        s = self._offsets
        v = self._values
        v[s[1]:s[2]] = -stage.A.ravel()
        v[s[2]:s[3]] = -stage.B.ravel()
        v[s[4]:s[5]] = stage.obs_n.ravel()
        v[s[5]:s[6]] = stage.sub_a.ravel()
        return v[self.perm]

    def matrix(self, stage: StageData) -> sp.csc_matrix:
        """A as a scipy CSC matrix."""
        return sp.csc_matrix((self.data(stage), self.indices, self.indptr), shape=self.shape)

    def bounds(self, stage: StageData) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds l <= A z <= u (only the equality and obstacle parts change)."""
        head = np.concatenate([stage.x0, stage.c.ravel(), stage.obs_d.ravel(), stage.sub_b.ravel()])
        lower, upper = self.bounds_from(head)
        return lower.copy(), upper.copy()

    def bounds_from(self, head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds from the part that changes: ``head`` = (x0, c_k, node offsets, substep offsets).

        The rows up to ``n_eq`` are equalities (both bounds = head), the obstacle rows have
        ``head`` as lower bound. Returns the pattern's own buffers, valid until the next call.
        """
        self._lower[: len(head)] = head
        self._upper[: self.n_eq] = head[: self.n_eq]
        return self._lower, self._upper

    def shift_duals(self, y: np.ndarray) -> np.ndarray:
        """Shift row multipliers by one stage (the warm start of the next control step)."""
        return np.append(y, 0.0)[self._shift]

    def _shifted(self, y: np.ndarray) -> np.ndarray:
        """``shift_duals`` spelled out (run once, on row numbers, to build the gather)."""
        L = self.layout
        N, nx = L.N, L.nx
        out = y.copy()
        dyn = y[nx:self.n_eq].reshape(N, nx)
        out[:nx] = dyn[0]
        out[nx:self.n_eq] = np.vstack([dyn[1:], dyn[-1:]]).ravel()
        start = self.n_eq
        for per_stage in (L.n_obs, L.n_sub):  # node rows, then substep rows, N blocks each
            if per_stage:
                block = y[start:start + N * per_stage].reshape(N, per_stage)
                out[start:start + N * per_stage] = np.vstack([block[1:], block[-1:]]).ravel()
            start += N * per_stage
        if len(self.bounded):
            full = np.zeros(L.nz)
            full[self.bounded] = y[self.n_eq + self.n_obs_rows:]
            full[: N * (nx + L.nu)] = np.concatenate([full[nx + L.nu: N * (nx + L.nu)],
                                                       full[(N - 1) * (nx + L.nu): N * (nx + L.nu)]])
            out[self.n_eq + self.n_obs_rows:] = full[self.bounded]
        return out


@dataclass
class Condensed:
    """The controls-only QP: min 1/2 U'HU + f'U  s.t.  G U <= h, lb <= U <= ub.

    ``s`` and ``gamma`` give the states of nodes 1..N as ``s + gamma U``; ``row_node`` and
    ``row_grad`` tell, per row of G, the node (0..N; node 0 for interval 0's substep rows)
    and the gradient of the row in that node's state.
    """

    H: np.ndarray
    f: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    s: np.ndarray  # (N, nx)
    gamma: np.ndarray  # (N * nx, N * nu)
    row_node: np.ndarray  # (rows,)
    row_grad: np.ndarray  # (rows, nx)


def condense(layout: Layout, stage: StageData) -> Condensed:
    """Eliminate the states of the sparse form through the linearized dynamics."""
    N, nx, nu = layout.N, layout.nx, layout.nu
    s = np.empty((N, nx))
    gamma = np.zeros((N, nx, N * nu))
    x = stage.x0
    for k in range(N):
        x = stage.A[k] @ x + stage.c[k]
        s[k] = x
        if k:
            gamma[k] = stage.A[k] @ gamma[k - 1]
        gamma[k][:, k * nu:(k + 1) * nu] = stage.B[k]
    gam = gamma.reshape(N * nx, N * nu)
    w_gam = np.einsum("kij,kjl->kil", layout.node_weights, gamma).reshape(N * nx, N * nu)
    w_dev = np.einsum("kij,kj->ki", layout.node_weights, s - stage.goal[1:]).ravel()
    rbar = np.kron(np.eye(N), layout.r)
    H = 2.0 * (gam.T @ w_gam) + 2.0 * rbar
    f = 2.0 * gam.T @ w_dev - 2.0 * rbar @ np.tile(layout.u_ref, N)
    # x_k in the controls: x_0 is fixed (no columns), x_k = s[k-1] + gamma[k-1] U for k >= 1
    gam0 = np.concatenate([np.zeros((1, nx, N * nu)), gamma])  # (N+1, nx, N nu), node 0..N
    s0 = np.vstack([stage.x0, s])  # (N+1, nx)
    # row families (G rows, h, node, gradient in the node's state), starting from an empty one
    fam: list[tuple[np.ndarray, ...]] = [(np.zeros((0, N * nu)), np.zeros(0), np.zeros(0, dtype=int),
                                          np.zeros((0, nx)))]
    if layout.n_sub:  # interval k's substep rows a . [x_k; u_k] >= b, as -a . [x_k; u_k] <= -b
        ax, au = stage.sub_a[:, :, :nx], stage.sub_a[:, :, nx:]  # (N, S, nx), (N, S, nu)
        rows = -np.einsum("kji,kil->kjl", ax, gam0[:N])
        for k in range(N):
            rows[k, :, k * nu:(k + 1) * nu] -= au[k]
        h = -stage.sub_b + np.einsum("kji,ki->kj", ax, s0[:N])
        fam.append((rows, h, np.repeat(np.arange(N), layout.n_sub), -ax))
    if layout.n_obs:  # node k+1's half-planes -n . p <= -d
        grad = np.zeros((N, layout.n_obs, nx))
        grad[:, :, list(layout.pos)] = -stage.obs_n
        rows = np.einsum("kji,kil->kjl", grad, gamma)
        h = -stage.obs_d - np.einsum("kji,ki->kj", grad, s)
        fam.append((rows, h, np.repeat(np.arange(1, N + 1), layout.n_obs), grad))
    lo = np.vstack([np.tile(layout.x_lo, (N - 1, 1)), layout.xN_lo])  # (N, nx) node 1..N
    hi = np.vstack([np.tile(layout.x_hi, (N - 1, 1)), layout.xN_hi])
    for sign, bound in ((1.0, hi), (-1.0, -lo)):  # sign x_k,i <= bound where finite
        node, i = np.nonzero(np.isfinite(bound))
        grad = np.zeros((len(node), nx))
        grad[np.arange(len(node)), i] = sign
        fam.append((sign * gamma[node, i], bound[node, i] - sign * s[node, i], node + 1, grad))
    return Condensed(H=H, f=f, G=np.vstack([part[0].reshape(-1, N * nu) for part in fam]),
                     h=np.concatenate([part[1].ravel() for part in fam]), lb=np.tile(layout.u_lo, N),
                     ub=np.tile(layout.u_hi, N), s=s, gamma=gam,
                     row_node=np.concatenate([part[2] for part in fam]).astype(int),
                     row_grad=np.vstack([part[3].reshape(-1, nx) for part in fam]))


def expand(layout: Layout, stage: StageData, cq: Condensed, u: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Controls of the condensed QP -> (states, controls) trajectories."""
    xs = np.vstack([stage.x0[None, :], (cq.s.ravel() + cq.gamma @ u).reshape(layout.N, layout.nx)])
    return xs, u.reshape(layout.N, layout.nu)


def dynamics_multipliers(layout: Layout, stage: StageData, cq: Condensed, xs: np.ndarray,
                         z: np.ndarray) -> np.ndarray:
    """Recover the dynamics multipliers the condensed QP eliminated (adjoint recursion).

    Stationarity in x_k (k = 1..N) of the sparse form gives
    ``lambda_{k-1} = grad_{x_k} J + sum_r z_r a_r + A_k' lambda_k`` with ``lambda_N = 0``.
    """
    N = layout.N
    lam = np.zeros((N + 1, layout.nx))
    row_terms = np.zeros((N + 1, layout.nx))
    if len(z):
        np.add.at(row_terms, cq.row_node, z[:, None] * cq.row_grad)
    for k in range(N, 0, -1):
        w = layout.p if k == N else layout.q
        grad = 2.0 * w @ (xs[k] - stage.goal[k]) + row_terms[k]
        lam[k - 1] = grad + (stage.A[k].T @ lam[k] if k < N else 0.0)
    return lam[:N]
