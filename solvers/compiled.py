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


class QpData:
    """The compiled map (z, x0, obstacles) -> (CSC values of A, head of the row bounds)."""

    def __init__(self, problem: OcpProblem, layout: Layout, pattern: SparsePattern) -> None:
        fn, self.reused = compiled(self.function(problem, layout, pattern))
        self._call = Buffered(fn)
        self.obstacles = np.array([[o.x, o.y, keep] for o, keep in zip(problem.obstacles, problem.keep_out(),
                                                                         strict=True)], dtype=float).ravel()
        self._n_values = len(pattern.perm)

    def __call__(self, z: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values of A (the pattern's CSC order) and the changing bounds' head at ``z``."""
        out = self._call(z, x0, self.obstacles)
        return out[: self._n_values], out[self._n_values:]

    @staticmethod
    def function(problem: OcpProblem, layout: Layout, pattern: SparsePattern) -> ca.Function:
        """The SX function that ``SparsePattern.data`` and ``bounds`` compute in numpy."""
        model = problem.dynamics
        N, nx, nu, M = layout.N, layout.nx, layout.nu, layout.n_obs
        nxu = nx + nu
        F = discretize(model, problem.integrator, problem.dt)
        Fh = discretize(model, problem.integrator)
        z, x0, obs = ca.SX.sym("z", layout.nz), ca.SX.sym("x0", nx), ca.SX.sym("obs", 3 * M)
        xs = [z[k * nxu: k * nxu + nx] for k in range(N)] + [z[N * nxu:]]
        us = [z[k * nxu + nx: (k + 1) * nxu] for k in range(N)]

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
        A, B, c, obs_n, obs_d, sub_a, sub_b = [], [], [], [], [], [], []
        for k in range(N):
            x, u = xs[k], us[k]
            fx = F(x, u)
            Ak, Bk = ca.jacobian(fx, x), ca.jacobian(fx, u)
            A.append(ca.vec(Ak.T))  # row-major, as numpy ravels (N, nx, nx)
            B.append(ca.vec(Bk.T))
            c.append(fx - Ak @ x - Bk @ u)
            normals, offsets = half_planes(xs[k + 1][pos])
            obs_n += normals
            obs_d += offsets
            if layout.n_sub:
                xu = ca.vertcat(x, u)
                for xi in substep_states(problem, Fh, x, u):
                    p = xi[pos]
                    J = ca.jacobian(p, xu)
                    normals, offsets = half_planes(p)
                    for n, d in zip(normals, offsets, strict=True):
                        a = J.T @ n
                        sub_a.append(a)
                        sub_b.append(d - ca.dot(n, p) + ca.dot(a, xu))
        n_bounded = len(pattern.bounded)
        values = ca.vertcat(ca.DM.ones(nx), -ca.vertcat(*A), -ca.vertcat(*B), ca.DM.ones(N * nx),
                            *obs_n, *sub_a, ca.DM.ones(n_bounded))
        csc = values[pattern.perm.tolist()]
        head = ca.vertcat(x0, *c, *obs_d, *sub_b)
        # one input (z, x0, obstacles) and one output (values, head): the form ``Buffered`` calls
        return ca.Function("mpcbench_qp_data", [ca.vertcat(z, x0, obs)], [ca.densify(ca.vertcat(csc, head))])
