"""The stage-structured QP through HPIPM's own C API, with its data in generated C.

HPIPM (the Riccati-based interior point acados uses) ships as a shared library in CasADi's
wheel, beside the conic plugin ``hpipm_.py`` goes through; ``make acados`` builds it again
for this machine (``library(native=True)``). Here it is called directly through ctypes, as
acados does in C: the QP's dimensions, its memory and the solver's workspace are made once
per episode. The QP is in the step from the linearization point (the unknowns are the
changes of the states and controls), as acados poses it, so that the interior point starts
at zero, the point itself. Per QP:

- the horizon's linearization, in CasADi-generated C (``compiled.Linearized``), evaluated
  into one preallocated buffer laid out stage by stage as HPIPM reads it: A_k, B_k and the
  defects f(x_k, u_k) - x_{k+1} (column-major), per stage the general rows C_k, D_k and their
  lower bounds measured from the point (node k's obstacle half-planes, then interval k's
  substep rows), then the cost's gradient at the point (less the reference's part, added
  here) and the bounds less the point;
- ``d_ocp_qp_set_all`` on arrays of pointers into that buffer (and into the fixed Hessians);
- partial condensing, ``d_ocp_qp_ipm_solve``, expansion; ``d_ocp_qp_sol_get_all`` into
  preallocated solution buffers; the status, iteration count and objective.

One-sided rows (an obstacle's half-plane, a state bound that is finite on one side only)
have their other side masked out (HPIPM's ``*_mask``), not capped. x_0 is fixed by bounds
at stage 0. The solver's own time is condensing, interior point and expansion, measured
around them.
"""

from __future__ import annotations

import ctypes
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpcbench.solvers.base import StepStatus
from mpcbench.solvers.compiled import Generated, Linearized
from mpcbench.solvers.qp.forms import Layout, QpSolution, checked, failed
from mpcbench.solvers.qp.hpipm_ import NATIVE, STATUS_MAP

MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}  # enum hpipm_mode
# the partial condensing's argument and workspace structs (a pointer and a size or two; this HPIPM
# has no strsize function for them): room enough
PART_COND_STRUCT = 256
COND = "cond_N"  # stages after HPIPM's partial condensing (as acados' qp_solver_cond_N); absent: none
INT_ARGS = ("iter_max", "warm_start", "pred_corr", "cond_pred_corr", "ric_alg", "split_step", "var_init_scheme")
FLOAT_ARGS = ("tol_stat", "tol_eq", "tol_ineq", "tol_comp", "mu0", "alpha_min", "reg_prim")


def library(native: bool = False) -> ctypes.CDLL:
    """HPIPM as CasADi's wheel ships it (its libblasfeo beside it, generic kernels), or built here.

    ``native``: the HPIPM and BLASFEO that ``make acados`` builds from acados' source tree, with
    BLASFEO's kernels chosen for this machine (X64_AUTOMATIC). Their sonames are CasADi's, so a
    process that loads these must load CasADi's neither (the backends say ``own_process``).
    """
    if native:
        from mpcbench.solvers.acados_ import acados_root

        where = acados_root() / "lib"
        path = where / "libhpipm.so"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no HPIPM built here (make acados builds it)")
        maps = Path("/proc/self/maps")
        other = sorted({line.split()[-1] for line in (maps.read_text().splitlines() if maps.is_file() else [])
                        if "libblasfeo" in line and Path(line.split()[-1]).parent != where})
        if other:  # libhpipm.so asks for libblasfeo.so.0 by name: it would get this one
            raise RuntimeError(f"{other[0]} is loaded in this process: the HPIPM built here would run on it "
                               "(a -native backend needs a process of its own)")
        ctypes.CDLL(str(where / "libblasfeo.so.0"))  # by its path: the name libhpipm.so asks for is then known
    else:
        import casadi

        path = Path(casadi.__file__).resolve().parent / "libhpipm.so"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: CasADi's wheel holds no libhpipm.so")
    lib = ctypes.CDLL(str(path))
    vp, sz = ctypes.c_void_p, ctypes.c_size_t
    for name in ("d_ocp_qp_dim_strsize", "d_ocp_qp_strsize", "d_ocp_qp_sol_strsize", "d_ocp_qp_ipm_arg_strsize",
                 "d_ocp_qp_ipm_ws_strsize"):
        getattr(lib, name).restype, getattr(lib, name).argtypes = sz, []
    lib.d_ocp_qp_dim_memsize.restype, lib.d_ocp_qp_dim_memsize.argtypes = sz, [ctypes.c_int]
    for name in ("d_ocp_qp_memsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_memsize"):
        getattr(lib, name).restype, getattr(lib, name).argtypes = sz, [vp]
    lib.d_ocp_qp_ipm_ws_memsize.restype, lib.d_ocp_qp_ipm_ws_memsize.argtypes = sz, [vp, vp]
    ci, cp = ctypes.c_int, ctypes.c_char_p
    signatures = {"d_ocp_qp_dim_create": [ci, vp, vp], "d_ocp_qp_dim_set": [cp, ci, ci, vp],
                  "d_ocp_qp_create": [vp] * 3, "d_ocp_qp_sol_create": [vp] * 3,
                  "d_ocp_qp_ipm_arg_create": [vp] * 3,
                  "d_ocp_qp_ipm_arg_set_default": [ci, vp], "d_ocp_qp_ipm_arg_set": [cp, vp, vp],
                  "d_ocp_qp_ipm_ws_create": [vp] * 4,
                  **{f"d_ocp_qp_set_{b}_mask": [ci, vp, vp] for b in ("lbx", "ubx", "lbu", "ubu", "ug")}}
    signatures |= {"d_part_cond_qp_compute_block_size": [ci, ci, vp], "d_part_cond_qp_compute_dim": [vp] * 3,
                   "d_part_cond_qp_arg_create": [ci, vp, vp], "d_part_cond_qp_arg_set_default": [vp],
                   "d_part_cond_qp_ws_create": [vp] * 6, "d_part_cond_qp_cond": [vp] * 4,
                   "d_part_cond_qp_expand_sol": [vp] * 5}
    lib.d_part_cond_qp_arg_memsize.restype, lib.d_part_cond_qp_arg_memsize.argtypes = sz, [ci]
    lib.d_part_cond_qp_ws_memsize.restype, lib.d_part_cond_qp_ws_memsize.argtypes = sz, [vp] * 4
    for name, args in signatures.items():
        getattr(lib, name).argtypes, getattr(lib, name).restype = args, None
    lib.d_ocp_qp_set_all.argtypes = [vp] * 27
    lib.d_ocp_qp_sol_get_all.argtypes = [vp] * 12
    lib.d_ocp_qp_ipm_solve.argtypes = [vp] * 4
    for name in ("d_ocp_qp_ipm_get_status", "d_ocp_qp_ipm_get_iter", "d_ocp_qp_ipm_get_obj"):
        getattr(lib, name).argtypes = [vp, vp]
    return lib


class _Memory:
    """Blocks of memory HPIPM's structures live in, aligned to 64 bytes and kept alive here."""

    def __init__(self) -> None:
        self._blocks: list[np.ndarray] = []

    def block(self, size: int) -> ctypes.c_void_p:
        buf = np.zeros(int(size) + 64, dtype=np.uint8)
        self._blocks.append(buf)
        return ctypes.c_void_p((buf.ctypes.data + 63) // 64 * 64)


def _pointers(arrays: list[np.ndarray]) -> Any:
    """A C array of pointers to ``arrays``' data (each must stay alive and in place)."""
    return (ctypes.c_void_p * len(arrays))(*[a.ctypes.data for a in arrays])


class HpipmCRoute:
    """HPIPM through its C API on the stage-structured QP; the SQP gives it the linearization point.

    ``solve_at(z, x0, goal, guess, new_step)``: one QP at the point ``z`` (the sparse form's
    stacking), x_0 = ``x0``, towards ``goal`` (the reference of nodes 0..N).
    """

    form = "sparse"

    def __init__(self, settings: dict[str, Any], quirks: frozenset[str] = frozenset(),
                 native: bool = False) -> None:
        self.settings = dict(settings)
        unknown = set(self.settings) - {"mode", COND, *INT_ARGS, *FLOAT_ARGS}
        if self.settings.get("mode", "speed") not in MODES:
            raise ValueError(f"HPIPM mode = {self.settings['mode']!r}: expected one of {sorted(MODES)}")
        if unknown:
            raise ValueError(f"HPIPM settings: unknown {sorted(unknown)}")
        self.warm_start = "shifted"
        self._native = native
        if not native:  # the libraries built here load where the backend runs, at setup (as acados' do)
            self._load()

    def _load(self) -> None:
        self._lib = library(self._native)
        # the two per-QP copies once more without argtypes: their arguments are ctypes objects already,
        # and ctypes' conversion of 27 of them took a few microseconds a call
        unchecked = ctypes.CDLL(self._lib._name)
        self._set_all, self._get_all = unchecked.d_ocp_qp_set_all, unchecked.d_ocp_qp_sol_get_all
        self._set_all.restype = self._get_all.restype = None

    # -- setup --------------------------------------------------------------------------------
    def setup(self, layout: Layout) -> None:
        """Dimensions, QP, solution, solver argument and workspace for ``layout``; fixed data set once."""
        if not hasattr(self, "_lib"):
            self._load()
        self.layout = L = layout
        N, nx, nu = L.N, L.nx, L.nu
        self.ng = hpipm_rows(L)
        bx, bu = bounded(L)
        dims = {"nx": np.full(N + 1, nx, dtype=np.int32), "nu": np.array([nu] * N + [0], dtype=np.int32),
                "nbx": np.array([len(b) for b in bx], dtype=np.int32),
                "nbu": np.array([len(bu)] * N + [0], dtype=np.int32), "ng": self.ng}
        self._make(dims)
        self._fixed_data(bx, bu)
        self._data: Any = None
        self._goal = b""

    def _make(self, dims: dict[str, np.ndarray]) -> None:
        lib, mem, N = self._lib, _Memory(), self.layout.N
        self._mem = mem
        self.dim = mem.block(lib.d_ocp_qp_dim_strsize())
        lib.d_ocp_qp_dim_create(N, self.dim, mem.block(lib.d_ocp_qp_dim_memsize(N)))
        for field, values in dims.items():
            for k, v in enumerate(values):
                lib.d_ocp_qp_dim_set(field.encode(), k, int(v), self.dim)
        # no soft constraints: the slack dimensions stay 0 as created (this HPIPM exits on unknown fields)
        self.qp, self.sol = self._qp_and_sol(self.dim)
        solved = self.dim  # the dimensions of the QP the interior point solves
        self.cond_N = int(self.settings.get(COND, N))
        if 0 < self.cond_N < N:  # HPIPM's partial condensing: N stages into cond_N blocks
            N2 = self.cond_N
            self._block = (ctypes.c_int * (N2 + 1))()
            lib.d_part_cond_qp_compute_block_size(N, N2, self._block)
            solved = mem.block(lib.d_ocp_qp_dim_strsize())
            lib.d_ocp_qp_dim_create(N2, solved, mem.block(lib.d_ocp_qp_dim_memsize(N2)))
            lib.d_part_cond_qp_compute_dim(self.dim, self._block, solved)
            self.cond_arg = mem.block(PART_COND_STRUCT)
            lib.d_part_cond_qp_arg_create(N2, self.cond_arg, mem.block(lib.d_part_cond_qp_arg_memsize(N2)))
            lib.d_part_cond_qp_arg_set_default(self.cond_arg)
            self.cond_ws = mem.block(PART_COND_STRUCT)
            lib.d_part_cond_qp_ws_create(self.dim, self._block, solved, self.cond_arg, self.cond_ws, mem.block(
                lib.d_part_cond_qp_ws_memsize(self.dim, self._block, solved, self.cond_arg)))
            self.part_qp, self.part_sol = self._qp_and_sol(solved)
        else:
            self.cond_N = N
            self.part_qp, self.part_sol = self.qp, self.sol
        self.arg = mem.block(lib.d_ocp_qp_ipm_arg_strsize())
        lib.d_ocp_qp_ipm_arg_create(solved, self.arg, mem.block(lib.d_ocp_qp_ipm_arg_memsize(solved)))
        lib.d_ocp_qp_ipm_arg_set_default(MODES[str(self.settings.get("mode", "speed"))], self.arg)
        for name in INT_ARGS + FLOAT_ARGS:
            if name in self.settings:
                value = (ctypes.c_int if name in INT_ARGS else ctypes.c_double)(self.settings[name])
                lib.d_ocp_qp_ipm_arg_set(name.encode(), ctypes.byref(value), self.arg)
        self.ws = mem.block(lib.d_ocp_qp_ipm_ws_strsize())
        ws_memory = mem.block(lib.d_ocp_qp_ipm_ws_memsize(solved, self.arg))
        lib.d_ocp_qp_ipm_ws_create(solved, self.arg, self.ws, ws_memory)

    def _qp_and_sol(self, dim: ctypes.c_void_p) -> tuple[ctypes.c_void_p, ctypes.c_void_p]:
        lib, mem = self._lib, self._mem
        qp, sol = mem.block(lib.d_ocp_qp_strsize()), mem.block(lib.d_ocp_qp_sol_strsize())
        lib.d_ocp_qp_create(dim, qp, mem.block(lib.d_ocp_qp_memsize(dim)))
        lib.d_ocp_qp_sol_create(dim, sol, mem.block(lib.d_ocp_qp_sol_memsize(dim)))
        return qp, sol

    def _fixed_data(self, bx: list[np.ndarray], bu: np.ndarray) -> None:
        """The buffers set_all reads, and the masks of one-sided rows (set once: set_all keeps them)."""
        L, lib = self.layout, self._lib
        N, nx, nu = L.N, L.nx, L.nu
        keep: list[np.ndarray] = []

        def arr(values: Any, dtype: Any = float) -> np.ndarray:
            a = np.ascontiguousarray(values, dtype=dtype)
            keep.append(a)
            return a

        Q = [arr(2.0 * L.q.T)] * N + [arr(2.0 * L.p.T)]  # column-major
        R = [arr(2.0 * L.r.T)] * N + [arr(np.zeros(0))]
        Sm = [arr(np.zeros(nu * nx))] * N + [arr(np.zeros(0))]
        self._idxbx = [arr(b, np.int32) for b in bx]
        idxbu = [arr(bu, np.int32)] * N + [arr(np.zeros(0), np.int32)]
        ug = [arr(np.zeros(g)) for g in self.ng]
        empty = [arr(np.zeros(0))] * (N + 1)
        self._fixed = {"Q": Q, "S": Sm, "R": R, "idxbx": self._idxbx, "idxbu": idxbu, "ug": ug, "empty": empty,
                       "idxs": [arr(np.zeros(0), np.int32)] * (N + 1)}
        self._keep = keep
        for k in range(N + 1):  # the infinite side of a bound, and every general row's upper side
            if k:
                both = (L.x_lo, L.x_hi) if k < N else (L.xN_lo, L.xN_hi)
                lib.d_ocp_qp_set_lbx_mask(k, arr(np.isfinite(both[0][bx[k]]) * 1.0).ctypes.data, self.qp)
                lib.d_ocp_qp_set_ubx_mask(k, arr(np.isfinite(both[1][bx[k]]) * 1.0).ctypes.data, self.qp)
            if k < N:
                lib.d_ocp_qp_set_lbu_mask(k, arr(np.isfinite(L.u_lo[bu]) * 1.0).ctypes.data, self.qp)
                lib.d_ocp_qp_set_ubu_mask(k, arr(np.isfinite(L.u_hi[bu]) * 1.0).ctypes.data, self.qp)
            if self.ng[k]:
                lib.d_ocp_qp_set_ug_mask(k, arr(np.zeros(self.ng[k])).ctypes.data, self.qp)

    def bind(self, data: HpipmData) -> None:
        """Point set_all at the compiled linearization's buffer (``data.res``, laid out by ``stage_views``)."""
        L, N = self.layout, self.layout.N
        self._data = data
        arg, nz = data.call.arg, L.nz  # the generated function's input (z, x0, obstacles), filled here
        self._arg_xu = arg[: N * (L.nx + L.nu)].reshape(N, L.nx + L.nu)
        self._arg_xN, self._arg_x0 = arg[N * (L.nx + L.nu): nz], arg[nz: nz + L.nx]
        arg[nz + L.nx:] = data.obstacles
        views, spans = stage_views(L, self.ng, data.res)
        self._gradient = data.res[spans["q"]]  # q_k of every node, less the reference's part (added per QP)
        f = self._fixed
        # the solution's buffers: one array each, a row (or a slice) per stage
        self._x, self._u, self._pi = np.zeros((N + 1, L.nx)), np.zeros((N + 1, L.nu)), np.zeros((N + 1, L.nx))
        self._lam_g = np.zeros(2 * int(self.ng.sum()) + 2)  # lower sides, then upper sides
        g_at = np.concatenate([[0], np.cumsum(self.ng)])
        lam_lg = [self._lam_g[g_at[k]:] for k in range(N + 1)]
        lam_ug = [self._lam_g[g_at[-1] + 1 + g_at[k]:] for k in range(N + 1)]
        nb = [len(self._idxbx[k]) + (L.nu if k < N else 0) for k in range(N + 1)]
        lam_lb, lam_ub = ([np.zeros(max(b, 1)) for b in nb] for _ in range(2))
        u, x, pi = list(self._u), list(self._x), list(self._pi)
        self._sol = {"lam_lb": lam_lb, "lam_ub": lam_ub, "lam_lg": lam_lg, "lam_ug": lam_ug}
        e = f["empty"]
        self._set_args = [_pointers(a) for a in (
            views["A"] + [e[0]], views["B"] + [e[0]], views["b"] + [e[0]], f["Q"], f["S"], f["R"], views["q"],
            views["r"] + [e[0]], f["idxbx"], views["lbx"], views["ubx"], f["idxbu"], views["lbu"] + [e[0]],
            views["ubu"] + [e[0]], views["C"], views["D"], views["lg"],
            f["ug"], e, e, e, e, f["idxs"])] + [None] + [_pointers(e), _pointers(e)]  # idxs_rev: none
        nothing = _pointers([np.zeros(1) for _ in range(N + 1)])
        self._nothing = nothing
        self._get_args = [_pointers(u), _pointers(x), nothing, nothing, _pointers(pi), _pointers(lam_lb),
                          _pointers(lam_ub), _pointers(lam_lg), _pointers(lam_ug), nothing, nothing]
        self._status, self._iter, self._obj = ctypes.c_int(0), ctypes.c_int(0), ctypes.c_double(0.0)
        self._set_args.append(self.qp)
        self._get_args.insert(0, self.sol)

    # -- a QP -------------------------------------------------------------------------------
    def solve_at(self, x0: np.ndarray, goal: np.ndarray, guess: tuple[np.ndarray, np.ndarray],
                 duals: bool = True) -> QpSolution:
        """The QP linearized at ``guess`` (states, controls) with x_0 = ``x0`` towards ``goal`` ((N+1, nx)).

        HPIPM solves for the step from the guess (as acados does): it starts at zero, the linearization
        point. ``duals``: report the multipliers' largest magnitude (an SQP's merit needs it; RTI does not).
        """
        lib, L = self._lib, self.layout
        xs, us = guess
        self._arg_xu[:, : L.nx] = xs[:-1]
        self._arg_xu[:, L.nx:] = us
        self._arg_xN[:] = xs[-1]
        self._arg_x0[:] = x0
        self._data.call.run()  # the step's QP data, with the gradient of the cost less the reference's part
        key = goal.tobytes()
        if key != self._goal:
            self._pull = np.concatenate([(-2.0 * goal[:-1] @ L.q.T).ravel(), -2.0 * goal[-1] @ L.p.T])
            self._offset = L.cost_offset(goal)  # the cost's constant beyond the QP objective
            self._goal = key
        self._gradient += self._pull
        self._set_all(*self._set_args)
        condensed = self.part_qp is not self.qp
        t0 = time.perf_counter()  # HPIPM's own work from here: condensing, the interior point, expansion
        if condensed:
            lib.d_part_cond_qp_cond(self.qp, self.part_qp, self.cond_arg, self.cond_ws)
        lib.d_ocp_qp_ipm_solve(self.part_qp, self.part_sol, self.arg, self.ws)
        if condensed:
            lib.d_part_cond_qp_expand_sol(self.qp, self.part_sol, self.sol, self.cond_arg, self.cond_ws)
        t1 = time.perf_counter()
        self._get_all(*self._get_args)
        lib.d_ocp_qp_ipm_get_status(self.ws, ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self.ws, ctypes.byref(self._iter))
        code, iters = int(self._status.value), int(self._iter.value)
        xs, us = xs + self._x, us + self._u[:-1]
        status = checked(STATUS_MAP.get(code, StepStatus.FAILED), xs)
        if not status.success:
            return failed(NATIVE.get(code, str(code)), guess, iters, t1 - t0, status)
        objective = float("nan")  # a condensed QP's objective lacks the constants condensing took out
        if not condensed:  # the step's objective, plus the QP's at the point it starts from
            lib.d_ocp_qp_ipm_get_obj(self.ws, ctypes.byref(self._obj))
            objective = float(self._obj.value) + L.cost(*guess, goal) - self._offset
        mult = max(float(np.max(np.abs(self._pi[:-1]))), float(np.max(np.abs(self._lam_g)))) if duals else 0.0
        return QpSolution(status, NATIVE[code], xs, us, mult, iters, t1 - t0, t1 - t0, objective)


def bounded(layout: Layout) -> tuple[list[np.ndarray], np.ndarray]:
    """The bounded states of each node (all of node 0's: x_0 is fixed by bounds) and the bounded controls."""
    L, N = layout, layout.N
    bx = [np.arange(L.nx)] + [np.flatnonzero(np.isfinite(L.x_lo) | np.isfinite(L.x_hi))] * (N - 1) + [
        np.flatnonzero(np.isfinite(L.xN_lo) | np.isfinite(L.xN_hi))]
    return bx, np.flatnonzero(np.isfinite(L.u_lo) | np.isfinite(L.u_hi))


class HpipmData(Generated):
    """The compiled map (z, x0, obstacles) -> the QP's changing data, stage by stage (``stage_views``).

    The QP is in the step from ``z``: its dynamics offsets are the defects f(x_k, u_k) - x_{k+1}, its
    rows and bounds are measured from ``z``, its cost gradient is the cost's at ``z`` (here without
    the reference's part, ``-2 Q ref``, which the route adds: the reference is not an input).
    """

    def __init__(self, problem: Any, layout: Layout) -> None:
        super().__init__(problem, self.function(problem, layout))

    @staticmethod
    def function(problem: Any, layout: Layout) -> Any:
        """A_k, B_k, b_k (column-major, k < N), per stage k <= N C_k, D_k, lg_k; then q, r, lbx, ubx, lbu, ubu."""
        import casadi as ca

        lin = Linearized(problem, layout)
        L = layout
        N, nx, nu = L.N, L.nx, L.nu
        ix, iy = L.pos
        z = lin.input[: L.nz]
        xs = [z[k * (nx + nu): k * (nx + nu) + nx] for k in range(N)] + [z[N * (nx + nu):]]
        us = [z[k * (nx + nu) + nx: (k + 1) * (nx + nu)] for k in range(N)]
        defects = [lin.c[k] + lin.A[k] @ xs[k] + lin.B[k] @ us[k] - xs[k + 1] for k in range(N)]
        parts = [ca.vec(a) for a in lin.A] + [ca.vec(b) for b in lin.B] + defects
        for k in range(N + 1):
            rows_c, rows_d, lower = [], [], []
            if k:  # node k's half-planes n . p >= d, on x_k
                for n, d in zip(lin.obs_n[k - 1], lin.obs_d[k - 1], strict=True):
                    at = {ix: n[0], iy: n[1]}
                    rows_c.append(ca.horzcat(*[at.get(i, ca.MX(1, 1)) for i in range(nx)]))
                    rows_d.append(ca.MX(1, nu))
                    lower.append(d - n[0] * xs[k][ix] - n[1] * xs[k][iy])
            if k < N:  # interval k's substep rows a . [x_k; u_k] >= b
                for a, b in zip(lin.sub_a[k], lin.sub_b[k], strict=True):
                    rows_c.append(a[:nx].T)
                    rows_d.append(a[nx:].T)
                    lower.append(b - ca.dot(a, ca.vertcat(xs[k], us[k])))
            if rows_c:
                parts.append(ca.vec(ca.vertcat(*rows_c)))
                if k < N:
                    parts.append(ca.vec(ca.vertcat(*rows_d)))
                parts.append(ca.vertcat(*lower))
        parts += [2.0 * ca.DM(L.q) @ xs[k] for k in range(N)] + [2.0 * ca.DM(L.p) @ xs[N]]
        parts += [2.0 * ca.DM(L.r) @ (us[k] - ca.DM(L.u_ref)) for k in range(N)]
        bx, bu = bounded(L)

        # a bound less the point; an infinite side is masked, so any value does there
        def step(bound: Any, v: Any, idx: np.ndarray) -> Any:
            if not len(idx):
                return ca.MX(0, 1)
            return ca.DM(np.nan_to_num(bound, posinf=0.0, neginf=0.0)) - v[idx.tolist()]

        for side in (0, 1):
            x_mid, x_end = (L.x_lo, L.xN_lo) if side == 0 else (L.x_hi, L.xN_hi)
            parts += [lin.x0 - xs[0]] + [step(x_mid[bx[k]], xs[k], bx[k]) for k in range(1, N)]
            parts.append(step(x_end[bx[N]], xs[N], bx[N]))
        parts += [step(L.u_lo[bu], us[k], bu) for k in range(N)] + [step(L.u_hi[bu], us[k], bu) for k in range(N)]
        return ca.Function("mpcbench_hpipm_data", [lin.input], [ca.densify(ca.vertcat(*parts))])


TAIL = ("q", "r", "lbx", "ubx", "lbu", "ubu")  # after the stages' data, in this order


def hpipm_rows(layout: Layout) -> np.ndarray:
    """General rows per stage: interval 0's substep rows; node k's half-planes and interval k's rows; node N's."""
    L = layout
    return np.array([L.n_sub] + [L.n_obs + L.n_sub] * (L.N - 1) + [L.n_obs], dtype=np.int32)


def stage_views(layout: Layout, ng: np.ndarray, buf: np.ndarray
                ) -> tuple[dict[str, list[np.ndarray]], dict[str, slice]]:
    """Views into the compiled function's output, stage by stage, and where each kind of ``TAIL`` lies in it.

    A, B, b (k < N), C, D, lg (k <= N), then ``TAIL``: q (k <= N), r (k < N), lbx, ubx (k <= N), lbu, ubu (k < N).
    """
    N, nx, nu = layout.N, layout.nx, layout.nu
    bx, bu = bounded(layout)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("A", "B", "b", "C", "D", "lg", *TAIL)}
    spans: dict[str, slice] = {}
    at = 0
    sizes = [("A", [nx * nx] * N), ("B", [nx * nu] * N), ("b", [nx] * N)]
    sizes += [(name, [size]) for k in range(N + 1) for name, size in (
        ("C", ng[k] * nx), ("D", ng[k] * (nu if k < N else 0)), ("lg", ng[k]))]
    sizes += [("q", [nx] * (N + 1)), ("r", [nu] * N), ("lbx", [len(b) for b in bx]), ("ubx", [len(b) for b in bx]),
              ("lbu", [len(bu)] * N), ("ubu", [len(bu)] * N)]
    for name, each in sizes:
        first = at
        for size in each:
            out[name].append(buf[at:at + int(size)])
            at += int(size)
        if name in TAIL:  # each of these lies in one piece
            spans[name] = slice(first, at)
    assert at == buf.size, (at, buf.size)
    return out, spans
