"""CasADi functions evaluated in place on NumPy arrays.

A keyword call of a CasADi Function converts every input and output to and from DM; for
the controller's per-step calls that costs more than the evaluation itself (measured:
0.35 ms of a 3.3 ms NLP solve, 0.08 of 0.09 ms for the plan's outputs). CasADi's buffer
interface instead reads and writes fixed NumPy arrays, with the same numbers to the last bit.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class InPlace:
    """``function`` bound to one array per input and output (dense, column-major nonzeros).

    Args:
        function: any CasADi Function.
        arrays: arrays to use for some inputs or outputs, by name (e.g. shared memory);
            each must be a contiguous float64 vector of the entry's nonzero count. The
            others are allocated here, inputs filled with ``defaults`` (else 0).
        defaults: constant values of inputs not set per call (an unset buffer entry reads as 0).
    """

    def __init__(self, function: ca.Function, arrays: dict[str, np.ndarray] | None = None,
                 defaults: dict[str, float] | None = None):
        arrays, defaults = arrays or {}, defaults or {}
        self.function = function
        self._buffer, self._evaluate = function.buffer()
        self.inputs: dict[str, np.ndarray] = {}
        self.outputs: dict[str, np.ndarray] = {}
        for i, name in enumerate(function.name_in()):
            array = arrays.get(name)
            if array is None:
                array = np.full(function.nnz_in(i), defaults.get(name, 0.0))
            self.inputs[name] = _checked(array, function.nnz_in(i), name)
            self._buffer.set_arg(i, memoryview(self.inputs[name]))
        self._shapes: dict[str, tuple[int, int]] = {}
        for i, name in enumerate(function.name_out()):
            array = arrays.get(name, np.zeros(function.nnz_out(i)))
            self.outputs[name] = _checked(array, function.nnz_out(i), name)
            self._buffer.set_res(i, memoryview(self.outputs[name]))
            self._shapes[name] = function.size_out(i)

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        """Copy the given inputs in, evaluate; the output arrays (overwritten by the next call).

        Raises:
            RuntimeError: the evaluation failed (e.g. a singular linear solve), as a keyword call would.
        """
        for name, value in inputs.items():
            self.inputs[name][:] = np.ravel(value)
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"evaluation of {self.function.name()} failed (return code {self._buffer.ret()})")
        return self.outputs

    def dense(self, name: str) -> np.ndarray:
        """A copy of output ``name`` in its matrix shape (it must be dense)."""
        return self.outputs[name].reshape(self._shapes[name], order="F").copy()

    def stats(self) -> dict:
        """The function's statistics of the last evaluation (e.g. a solver's return status)."""
        return self._buffer.stats()


def _checked(array: np.ndarray, size: int, name: str) -> np.ndarray:
    if array.dtype != np.float64 or array.ndim != 1 or array.size != size or not array.flags.c_contiguous:
        raise ValueError(f"array for {name!r} must be a contiguous float64 vector of {size}, "
                         f"got {array.dtype} {array.shape}")
    return array
