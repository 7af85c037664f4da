"""Calling CasADi functions on numpy arrays without DM conversions, for the per-step control path.

A plain ``fn(numpy...)`` converts every argument to a ``casadi.DM`` and every result back, element by
element. A real-time-iteration step passes some 12 000 numbers into the NLP solver and 4 000 out, and the
cost terms and the Sigma maps as many again, so the conversions are a noticeable part of a step.
:class:`BufferedCall` uses CasADi's buffer interface (``Function.buffer()``: the function reads and writes
numpy memory in place) instead.

The values are the same as a plain call's: inputs are given dense (any shape, column-major like CasADi; a
scalar fills the input, None gives the input's default) and scattered to the input's sparsity; outputs come
back dense, shaped as the output (``(n, 1)`` columns as
``(n,)`` vectors when ``squeeze``). With ``nonzeros`` a sparse input is given, and a sparse output comes
back, as its vector of structural nonzeros (CasADi's column-major order): the SQP's Hessian and Jacobian
(:mod:`lmpcc.control.sqp`) would otherwise be scattered into dense matrices of 10^5-10^6 entries.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["BufferedCall"]


class BufferedCall:
    """``fn`` called through its buffer interface; ``call(*args) -> list[np.ndarray]`` (see module docstring).

    Args:
        fn: any CasADi function (also an ``nlpsol``: :meth:`stats` then gives the solver's statistics of the
            last call).
        squeeze: return column outputs as 1-D arrays.
        nonzeros: sparse inputs and outputs as their nonzero vectors (module docstring).
        rebind: take a new buffer for every call. A ``conic`` (HPIPM, CasADi 3.8) evaluates only on the
            first trigger of its buffer and returns that solution ever after.
    """

    def __init__(self, fn: ca.Function, squeeze: bool = True, nonzeros: bool = False, rebind: bool = False) -> None:
        if not isinstance(fn, ca.Function):
            raise ValueError(f"BufferedCall: fn = {fn!r} is invalid: expected a casadi.Function")
        self.fn = fn
        self.squeeze = bool(squeeze)
        self.nonzeros = bool(nonzeros)
        self.rebind = bool(rebind)
        self._in = [self._layout(fn.sparsity_in(i)) for i in range(fn.n_in())]
        self._out = [self._layout(fn.sparsity_out(i)) for i in range(fn.n_out())]
        self._buffer: Any = None

    @staticmethod
    def _layout(sp: ca.Sparsity) -> tuple[tuple[int, int], np.ndarray | None, np.ndarray]:
        """(shape, column-major dense positions of the nonzeros or None when dense, nonzero storage)."""
        shape = (int(sp.size1()), int(sp.size2()))
        if sp.is_dense():
            return shape, None, np.zeros(sp.nnz())
        rows, cols = sp.get_triplet()
        return shape, np.asarray(rows, dtype=np.int64) + shape[0] * np.asarray(cols, dtype=np.int64), np.zeros(sp.nnz())

    def _bind(self) -> None:
        buf, trigger = self.fn.buffer()
        for i, (_, _, store) in enumerate(self._in):
            buf.set_arg(i, memoryview(store))
        for i, (_, _, store) in enumerate(self._out):
            buf.set_res(i, memoryview(store))
        self._buffer = (buf, trigger)

    def __call__(self, *args: Any) -> list[np.ndarray]:
        if len(args) != len(self._in):
            raise ValueError(f"BufferedCall({self.fn.name()}): {len(args)} arguments given, {len(self._in)} expected")
        if self._buffer is None or self.rebind:
            self._bind()
        for i, (value, (shape, pos, store)) in enumerate(zip(args, self._in)):
            if value is None:
                store[:] = self.fn.default_in(i)  # as a plain call fills an omitted input (nlpsol: lbx = -inf)
                continue
            flat = np.asarray(value, dtype=float).reshape(-1, order="F")
            if self.nonzeros and pos is not None:
                if flat.size == 1 and store.size != 1:
                    store[:] = flat[0]
                    continue
                if flat.size != store.size:
                    raise ValueError(
                        f"BufferedCall({self.fn.name()}): input {i} ({self.fn.name_in(i)}) has {flat.size} values, "
                        f"expected its {store.size} nonzeros"
                    )
                store[:] = flat
                continue
            n = shape[0] * shape[1]
            if flat.size == 1 and n != 1:  # a scalar for the whole input, as a plain call takes it
                store[:] = flat[0]
                continue
            if flat.size != n:
                raise ValueError(
                    f"BufferedCall({self.fn.name()}): input {i} ({self.fn.name_in(i)}) has {flat.size} values, "
                    f"expected {shape[0]} x {shape[1]}"
                )
            store[:] = flat if pos is None else flat[pos]
        buf, trigger = self._buffer
        trigger()
        out = []
        for shape, pos, store in self._out:
            if pos is None or self.nonzeros:
                if pos is not None:
                    out.append(store.copy())
                    continue
                dense = store.copy()
            else:
                dense = np.zeros(shape[0] * shape[1])
                dense[pos] = store
            out.append(dense if self.squeeze and shape[1] == 1 else dense.reshape(shape, order="F"))
        return out

    def stats(self) -> dict[str, Any]:
        """The function's statistics of the last call (an nlpsol's iteration count, status, timings)."""
        if self._buffer is None:
            return {}
        return dict(self._buffer[0].stats())

    def __getstate__(self) -> dict[str, Any]:  # the buffer holds raw pointers: rebuilt after unpickling
        state = dict(self.__dict__)
        state["_buffer"] = None
        return state
