"""A CasADi function of one dense vector, called through ``Function.buffer``.

The buffer API evaluates into preallocated numpy memory, without the DM conversions of an
ordinary call (about 12 us instead of 60 us for the horizon's linearization, 1 us instead of
25 us for one plant step). Used by the linearizer, the compiled QP data and the plant.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class Buffered:
    """``fn`` (one dense input, one dense output) evaluated on preallocated arrays."""

    def __init__(self, fn: ca.Function) -> None:
        self._fn = fn  # keep the function alive as long as its buffer
        self.arg = np.zeros(fn.nnz_in(0))
        self.res = np.zeros(fn.nnz_out(0))
        self._buf, self._eval = fn.buffer()
        # CasADi's typing stubs ask for a size argument the Python binding does not take.
        self._buf.set_arg(0, memoryview(self.arg))  # type: ignore[call-arg, arg-type]
        self._buf.set_res(0, memoryview(self.res))  # type: ignore[call-arg, arg-type]

    def __call__(self, *parts: np.ndarray) -> np.ndarray:
        """The output for the input ``parts`` concatenated (a view into the buffer: copy to keep it)."""
        np.concatenate([np.ravel(p) for p in parts], out=self.arg)
        self._eval()
        return self.res

    def run(self) -> np.ndarray:
        """The output for the input as it stands in ``arg`` (a caller that fills ``arg`` itself)."""
        self._eval()
        return self.res
