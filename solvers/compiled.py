"""The linearization and the QP data in CasADi-generated C, compiled with gcc and cached.

The uncompiled SQP/RTI backends linearize in one mapped CasADi call and then build the QP's
matrix values and bounds in numpy (``forms.StageData`` -> ``SparsePattern.data/bounds``).
Here one SX function does all of it: from the linearization point ``z`` (stacked as the
sparse form's variables, x_0 = the measured state), the state and the obstacles (centre and
keep-out per obstacle, an input, so one library serves every field of the same shape) to

- the CSC values of the route's constraint matrix, in the pattern's own slot order;
- the head of the row bounds that change: initial condition, dynamics offsets ``c_k``, the
  node half-planes' offsets and the substep rows' offsets.

The function's C code is generated with ``Function.generate``, compiled with ``gcc -O2`` into a
shared library under the build directory (``$MPCBENCH_BUILD_DIR``/compiled/<hash of the C
source>), loaded with ``casadi.external`` and called on preallocated numpy arrays
(``buffered.Buffered``). The library is built once per structure and reused by every later
episode (and every worker) that generates the same source; ``build_time`` shows the cost.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpcbench.solvers.buffered import Buffered
from mpcbench.solvers.integrators import discretize
from mpcbench.solvers.nlp import substep_states
from mpcbench.solvers.problem import OcpProblem
from mpcbench.solvers.qp.forms import Layout, SparsePattern

CFLAGS = ("-O2", "-fPIC", "-shared")


def build_root() -> Path:
    """Where generated code goes: the harness's build folder, or a temporary one."""
    return Path(os.environ.get("MPCBENCH_BUILD_DIR") or tempfile.gettempdir()) / "compiled"


def compiled(fn: ca.Function) -> tuple[ca.Function, bool]:
    """``fn`` as generated C, compiled and loaded; and whether the library was already built.

    The cache key is the generated source and the flags, so a changed function never reuses
    a stale library. Concurrent workers may compile the same source: each compiles into its
    own temporary file and renames it into place, so a library is never seen half-written.
    """
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{fn.name()}.c"
        cwd = os.getcwd()
        os.chdir(tmp)  # Function.generate writes into the cwd
        try:
            fn.generate(src.name, {"with_header": False})
        finally:
            os.chdir(cwd)
        code = src.read_bytes()
        salt = (" ".join(CFLAGS) + str(ca.CasadiMeta.version())).encode()
        key = hashlib.sha256(code + salt).hexdigest()[:16]
        where = build_root() / f"{fn.name()}-{key}"
        lib = where / f"{fn.name()}.so"
        hit = lib.is_file()
        if not hit:
            where.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, where / src.name)
            part = where / f".{fn.name()}.{os.getpid()}.so"
            subprocess.run(["gcc", *CFLAGS, "-o", str(part), str(where / src.name), "-lm"], check=True,
                           capture_output=True)
            os.replace(part, lib)
    return ca.external(fn.name(), str(lib)), hit


class Generated:
    """A function of (z, x0, obstacles) as compiled C, evaluated into one preallocated array (``res``).

    The obstacles (centre and keep-out of each) are an input, fixed for the episode.
    """

    def __init__(self, problem: OcpProblem, fn: ca.Function) -> None:
        lib, self.reused = compiled(fn)
        self.call = Buffered(lib)
        self.res = self.call.res
        self.obstacles = np.array([[o.x, o.y, keep] for o, keep in zip(problem.obstacles, problem.keep_out(),
                                                                         strict=True)], dtype=float).ravel()

    def evaluate(self, z: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """``res`` at ``z`` with x_0 = ``x0`` (a view into the buffer)."""
        return self.call(z, x0, self.obstacles)


class QpData(Generated):
    """The compiled map (z, x0, obstacles) -> (CSC values of A, head of the row bounds)."""

    def __init__(self, problem: OcpProblem, layout: Layout, pattern: SparsePattern) -> None:
        super().__init__(problem, self.function(problem, layout, pattern))
        self._n_values = len(pattern.perm)

    def __call__(self, z: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values of A (the pattern's CSC order) and the changing bounds' head at ``z``."""
        out = self.evaluate(z, x0)
        return out[: self._n_values], out[self._n_values:]

    @staticmethod
    def function(problem: OcpProblem, layout: Layout, pattern: SparsePattern) -> ca.Function:
        """The SX function that ``SparsePattern.data`` and ``bounds`` compute in numpy."""
        lin = Linearized(problem, layout)
        nx, N = layout.nx, layout.N
        A = [ca.vec(Ak.T) for Ak in lin.A]  # row-major, as numpy ravels (N, nx, nx)
        B = [ca.vec(Bk.T) for Bk in lin.B]
        obs_n = [n for node in lin.obs_n for n in node]
        obs_d = [d for node in lin.obs_d for d in node]
        sub_a = [a for interval in lin.sub_a for a in interval]
        sub_b = [b for interval in lin.sub_b for b in interval]
        values = ca.vertcat(ca.DM.ones(nx), -ca.vertcat(*A), -ca.vertcat(*B), ca.DM.ones(N * nx),
                            *obs_n, *sub_a, ca.DM.ones(len(pattern.bounded)))
        csc = values[pattern.perm.tolist()]
        head = ca.vertcat(lin.x0, *lin.c, *obs_d, *sub_b)
        # one input (z, x0, obstacles) and one output (values, head): the form ``Buffered`` calls
        return ca.Function("mpcbench_qp_data", [lin.input], [ca.densify(ca.vertcat(csc, head))])


class Linearized:
    """The linearization of the horizon at a symbolic point, stage by stage.

    Inputs ``z`` (stacked as the sparse form's variables), ``x0`` and ``obs`` (centre and
    keep-out per obstacle), concatenated in ``input``. Per interval k: ``A[k]``, ``B[k]``,
    ``c[k]`` (x_{k+1} = A x_k + B u_k + c); per node k+1: the obstacles' half-planes
    ``obs_n[k][j] . p >= obs_d[k][j]``; per interval k: the substep rows
    ``sub_a[k][i] . [x_k; u_k] >= sub_b[k][i]``.

    One interval's pieces are an SX function of (x_k, u_k, x_{k+1}, obs), called once per
    interval in an MX graph: the generated C holds that function once and N calls to it, so
    its size (and gcc's time and memory) does not grow with the horizon times the model (a
    chain of 8 masses inlined N times made gcc run for minutes in 4 GB).
    """

    def __init__(self, problem: OcpProblem, layout: Layout) -> None:
        N, nx, nu, M = layout.N, layout.nx, layout.nu, layout.n_obs
        nxu = nx + nu
        stage = self.stage(problem, layout)
        z, self.x0, obs = ca.MX.sym("z", layout.nz), ca.MX.sym("x0", nx), ca.MX.sym("obs", 3 * M)
        self.input = ca.vertcat(z, self.x0, obs)
        xs = [z[k * nxu: k * nxu + nx] for k in range(N)] + [z[N * nxu:]]
        us = [z[k * nxu + nx: (k + 1) * nxu] for k in range(N)]
        self.A: list[Any] = []
        self.B: list[Any] = []
        self.c: list[Any] = []
        self.obs_n: list[list[Any]] = []
        self.obs_d: list[list[Any]] = []
        self.sub_a: list[list[Any]] = []
        self.sub_b: list[list[Any]] = []
        for k in range(N):
            Ak, Bk, ck, normals, offsets, rows_a, rows_b = stage(xs[k], us[k], xs[k + 1], obs)
            self.A.append(Ak)
            self.B.append(Bk)
            self.c.append(ck)
            self.obs_n.append([normals[:, j] for j in range(M)])
            self.obs_d.append([offsets[j] for j in range(M)])
            self.sub_a.append([rows_a[:, i] for i in range(layout.n_sub)])
            self.sub_b.append([rows_b[i] for i in range(layout.n_sub)])

    @staticmethod
    def stage(problem: OcpProblem, layout: Layout) -> ca.Function:
        """(x, u, x_next, obs) -> A, B, c, normals (2 x M), offsets, substep rows ((nx+nu) x S), their bounds."""
        model = problem.dynamics
        nx, nu, M = layout.nx, layout.nu, layout.n_obs
        F = discretize(model, problem.integrator, problem.dt)
        Fh = discretize(model, problem.integrator)
        x, u, xn = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("xn", nx)
        obs = ca.SX.sym("obs", 3 * M)

        def half_planes(p: Any) -> tuple[list[Any], list[Any]]:  # normals and offsets at point p
            normals, offsets = [], []
            for j in range(M):
                c = obs[3 * j: 3 * j + 2]
                diff = p - c
                dist = ca.norm_2(diff)
                n = ca.if_else(dist > 1e-9, diff / ca.fmax(dist, 1e-9), ca.DM([1.0, 0.0]))
                normals.append(n)
                offsets.append(ca.dot(n, c) + obs[3 * j + 2])
            return normals, offsets

        pos = list(layout.pos)
        fx = F(x, u)
        A, B = ca.jacobian(fx, x), ca.jacobian(fx, u)
        normals, offsets = half_planes(xn[pos])
        rows_a, rows_b = [], []
        if layout.n_sub:
            xu = ca.vertcat(x, u)
            for xi in substep_states(problem, Fh, x, u):
                p = xi[pos]
                J = ca.jacobian(p, xu)
                for n, d in zip(*half_planes(p), strict=True):
                    a = J.T @ n
                    rows_a.append(a)
                    rows_b.append(d - ca.dot(n, p) + ca.dot(a, xu))
        return ca.Function("mpcbench_stage", [x, u, xn, obs], [
            A, B, fx - A @ x - B @ u, ca.horzcat(*normals) if normals else ca.SX(2, 0), ca.vertcat(*offsets),
            ca.horzcat(*rows_a) if rows_a else ca.SX(nx + nu, 0), ca.vertcat(*rows_b)])
