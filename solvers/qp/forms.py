"""The linearized MPC QP in sparse (multiple-shooting) and condensed (controls-only) form.

Around a trajectory (xbar, ubar) the dynamics become ``x_{k+1} = A_k x_k + B_k u_k + c_k``
and each obstacle j at node k (k = 1..N) the half-plane ``n_kj . p_k >= d_kj``, tangent to
the obstacle grown by the robot radius, facing the linearization point. Node 0 is the
measured state and carries no obstacle row (no decision can change it). The cost is the
problem's own quadratic cost, so its Hessian is exact (Gauss-Newton = exact Hessian here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.problem import OcpProblem


@dataclass(frozen=True)
class Layout:
    """Dimensions, weights and bounds of the QP, fixed for an episode."""

    N: int
    nx: int
    nu: int
    n_obs: int
    pos: tuple[int, int]
    q_diag: np.ndarray  # (nx,) stage state weight
    r_diag: np.ndarray  # (nu,)
    p_diag: np.ndarray  # (nx,) terminal weight (zeros without one)
    u_ref: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    x_lo: np.ndarray  # (nx,) -inf where free
    x_hi: np.ndarray

    @classmethod
    def from_problem(cls, problem: OcpProblem) -> Layout:
        """The layout of ``problem``'s linearized QP."""
        m = problem.dynamics
        nx = m.nx
        x_lo, x_hi = problem.state_bounds()
        return cls(
            N=problem.horizon, nx=nx, nu=m.nu, n_obs=len(problem.obstacles), pos=m.position,
            q_diag=np.array(problem.Q), r_diag=np.array(problem.R),
            p_diag=np.array(problem.terminal_weight) if problem.terminal_weight else np.zeros(nx),
            u_ref=np.array(problem.u_ref), u_lo=np.array(problem.u_min), u_hi=np.array(problem.u_max),
            x_lo=x_lo, x_hi=x_hi,
        )

    @property
    def nz(self) -> int:
        """Number of variables of the sparse form."""
        return self.N * (self.nx + self.nu) + self.nx

    def stack(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """(N+1, nx) states and (N, nu) controls -> z."""
        return np.concatenate([np.hstack([xs[:-1], us]).ravel(), xs[-1]])

    def unstack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z -> (states, controls)."""
        nxu = self.nx + self.nu
        stages = z[: self.N * nxu].reshape(self.N, nxu)
        xs = np.vstack([stages[:, : self.nx], z[self.N * nxu:][None, :]])
        return xs, stages[:, self.nx:].copy()


@dataclass
class StageData:
    """The linearization of one SQP iterate."""

    x0: np.ndarray  # measured state
    goal: np.ndarray
    A: np.ndarray  # (N, nx, nx)
    B: np.ndarray  # (N, nx, nu)
    c: np.ndarray  # (N, nx)
    obs_n: np.ndarray  # (N, M, 2) normals at nodes 1..N
    obs_d: np.ndarray  # (N, M)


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


def weights(layout: Layout) -> np.ndarray:
    """Diagonal of the sparse form's Hessian: 2 diag(Q, R, ..., Q, R, P)."""
    stage = np.concatenate([layout.q_diag, layout.r_diag])
    return 2.0 * np.concatenate([np.tile(stage, layout.N), layout.p_diag])


def linear_cost(layout: Layout, goal: np.ndarray) -> np.ndarray:
    """q = -2 W z_ref of the sparse form."""
    zref = np.concatenate([np.tile(np.concatenate([goal, layout.u_ref]), layout.N), goal])
    return -weights(layout) * zref


def variable_bounds(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of z: controls always, states of nodes 1..N where bounded, x0 free."""
    free = np.full(layout.nx, np.inf)
    lo = np.concatenate([np.concatenate([-free, layout.u_lo]),
                         np.tile(np.concatenate([layout.x_lo, layout.u_lo]), layout.N - 1), layout.x_lo])
    hi = np.concatenate([np.concatenate([free, layout.u_hi]),
                         np.tile(np.concatenate([layout.x_hi, layout.u_hi]), layout.N - 1), layout.x_hi])
    return lo, hi


class SparsePattern:
    """Fixed-pattern CSC matrices of the sparse form, filled from StageData in place.

    Rows: initial condition (nx), dynamics (N nx), obstacles (N M), and, when
    ``with_bounds``, one identity row per bounded variable (OSQP keeps bounds in A).
    ``data(stage)`` returns the CSC data array in the matrix's own order, so a solver can
    update its copy without rebuilding the pattern.
    """

    def __init__(self, layout: Layout, with_bounds: bool) -> None:
        N, nx, nu, M = layout.N, layout.nx, layout.nu, layout.n_obs
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        eye_r, eye_c = np.arange(nx), np.arange(nx)
        rows.append(eye_r)
        cols.append(eye_c)  # x0 = state
        kk, ii, jj = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nx), indexing="ij")
        rows.append((nx + kk * nx + ii).ravel())
        cols.append((kk * (nx + nu) + jj).ravel())  # -A_k at x_k
        kk, ii, jj = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nu), indexing="ij")
        rows.append((nx + kk * nx + ii).ravel())
        cols.append((kk * (nx + nu) + nx + jj).ravel())  # -B_k at u_k
        k2, i2 = np.meshgrid(np.arange(N), np.arange(nx), indexing="ij")
        rows.append((nx + k2 * nx + i2).ravel())
        cols.append(((k2 + 1) * (nx + nu) + i2).ravel())  # +I at x_{k+1}
        self.n_eq = nx + N * nx
        kk, jj, pp = np.meshgrid(np.arange(N), np.arange(M), np.arange(2), indexing="ij")
        rows.append((self.n_eq + kk * M + jj).ravel())
        cols.append(((kk + 1) * (nx + nu) + np.array(layout.pos)[pp]).ravel())  # n_kj . p_k
        self.n_obs_rows = N * M
        lo, hi = variable_bounds(layout)
        self.bounded = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi)) if with_bounds else np.array([], int)
        first_bound = self.n_eq + self.n_obs_rows
        rows.append(first_bound + np.arange(len(self.bounded)))
        cols.append(self.bounded)
        self.n_rows = first_bound + len(self.bounded)
        r, c = np.concatenate(rows), np.concatenate(cols)
        sizes = [nx, N * nx * nx, N * nx * nu, N * nx, N * M * 2, len(self.bounded)]
        self._offsets = np.cumsum([0, *sizes])  # where each block's values sit in the COO order
        ids = sp.coo_matrix((np.arange(1, len(r) + 1, dtype=float), (r, c)),
                            shape=(self.n_rows, layout.nz)).tocsc()
        self.perm = ids.data.astype(np.int64) - 1  # CSC slot -> COO entry
        self.indices, self.indptr = ids.indices.copy(), ids.indptr.copy()
        self.shape = (self.n_rows, layout.nz)
        self._values = np.ones(len(r))
        self.layout = layout
        self._lower = np.concatenate([np.zeros(self.n_eq + self.n_obs_rows), lo[self.bounded]])
        self._upper = np.concatenate([np.zeros(self.n_eq), np.full(self.n_obs_rows, np.inf), hi[self.bounded]])

    def data(self, stage: StageData) -> np.ndarray:
        """CSC data of A for this linearization."""
        s = self._offsets
        v = self._values
        v[s[1]:s[2]] = -stage.A.ravel()
        v[s[2]:s[3]] = -stage.B.ravel()
        v[s[4]:s[5]] = stage.obs_n.ravel()
        return v[self.perm]

    def matrix(self, stage: StageData) -> sp.csc_matrix:
        """A as a scipy CSC matrix."""
        return sp.csc_matrix((self.data(stage), self.indices, self.indptr), shape=self.shape)

    def bounds(self, stage: StageData) -> tuple[np.ndarray, np.ndarray]:
        """Row bounds l <= A z <= u (only the equality and obstacle parts change)."""
        lower, upper = self._lower, self._upper
        nx, n_eq = self.layout.nx, self.n_eq
        lower[:nx] = upper[:nx] = stage.x0
        lower[nx:n_eq] = upper[nx:n_eq] = stage.c.ravel()
        lower[n_eq:n_eq + self.n_obs_rows] = stage.obs_d.ravel()
        return lower.copy(), upper.copy()

    def shift_duals(self, y: np.ndarray) -> np.ndarray:
        """Shift row multipliers by one stage (the warm start of the next control step)."""
        L = self.layout
        N, nx, M = L.N, L.nx, L.n_obs
        out = y.copy()
        dyn = y[nx:self.n_eq].reshape(N, nx)
        out[:nx] = dyn[0]
        out[nx:self.n_eq] = np.vstack([dyn[1:], dyn[-1:]]).ravel()
        if M:
            obs = y[self.n_eq:self.n_eq + N * M].reshape(N, M)
            out[self.n_eq:self.n_eq + N * M] = np.vstack([obs[1:], obs[-1:]]).ravel()
        if len(self.bounded):
            full = np.zeros(L.nz)
            full[self.bounded] = y[self.n_eq + N * M:]
            full[: N * (nx + L.nu)] = np.concatenate([full[nx + L.nu: N * (nx + L.nu)],
                                                       full[(N - 1) * (nx + L.nu): N * (nx + L.nu)]])
            out[self.n_eq + N * M:] = full[self.bounded]
        return out


@dataclass
class Condensed:
    """The controls-only QP: min 1/2 U'HU + f'U  s.t.  G U <= h, lb <= U <= ub.

    ``s`` and ``gamma`` give the states of nodes 1..N as ``s + gamma U``; ``rows`` tells,
    per row of G, the node (1..N) and the gradient of the row in that node's state.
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
    qbar = np.concatenate([np.tile(layout.q_diag, N - 1), layout.p_diag])
    rbar = np.tile(layout.r_diag, N)
    H = 2.0 * (gam.T @ (qbar[:, None] * gam)) + np.diag(2.0 * rbar)
    f = 2.0 * gam.T @ (qbar * (s.ravel() - np.tile(stage.goal, N))) - 2.0 * rbar * np.tile(layout.u_ref, N)
    g_rows, h_rows, nodes, grads = [], [], [], []
    pos = np.array(layout.pos)
    for k in range(N):
        blk = gamma[k]
        for j in range(layout.n_obs):
            n = stage.obs_n[k, j]
            grad = np.zeros(nx)
            grad[pos] = -n  # -n . p_k <= -d
            g_rows.append(grad @ blk)
            h_rows.append(-stage.obs_d[k, j] - grad @ s[k])
            nodes.append(k + 1)
            grads.append(grad)
        for i in range(nx):
            for sign, bound in ((1.0, layout.x_hi[i]), (-1.0, -layout.x_lo[i])):
                if np.isfinite(bound):
                    grad = np.zeros(nx)
                    grad[i] = sign
                    g_rows.append(sign * blk[i])
                    h_rows.append(bound - sign * s[k, i])
                    nodes.append(k + 1)
                    grads.append(grad)
    G = np.array(g_rows).reshape(-1, N * nu)
    return Condensed(H=H, f=f, G=G, h=np.array(h_rows), lb=np.tile(layout.u_lo, N),
                     ub=np.tile(layout.u_hi, N), s=s, gamma=gam, row_node=np.array(nodes, dtype=int),
                     row_grad=np.array(grads).reshape(-1, nx))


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
        w = layout.p_diag if k == N else layout.q_diag
        grad = 2.0 * w * (xs[k] - stage.goal) + row_terms[k]
        lam[k - 1] = grad + (stage.A[k].T @ lam[k] if k < N else 0.0)
    return lam[:N]
