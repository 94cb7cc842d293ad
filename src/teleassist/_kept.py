"""A computation's last result, kept while its inputs are the same to the bit.

The 1 kHz tick recomputes several small results whose inputs change far more rarely than every
tick: the operator's covariance Σ_op and its inverse (they change when the device's rest level, its
variance or a weld's trust does), the low-passed precision's inverse once the low-pass has settled,
the command's covariance term σ² I + K_op C K_opᵀ (the same for a whole device message), and the
fusion's checked, symmetrised Σ_op. Each costs 5–50 µs a tick through numpy's and LAPACK's Python
wrappers. A deterministic function of the same bytes gives the same bytes (one BLAS thread:
:mod:`teleassist.threads`), so returning the kept result is returning the result.

:class:`Kept` wraps such a function of arrays (and of ``None``, numbers and strings). Its key is
every array's dtype, shape and bytes: two arrays that compare equal but differ in a bit (−0 and +0,
two NaN payloads) are different inputs, so nothing but an exact repeat is ever kept. The kept
result is made read-only (it is handed to every later call with the same inputs: nobody may write
into it); a call that raises keeps nothing of its own (the next call with those inputs raises again;
the result kept before stays).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["Kept", "bytes_key"]

_ndarray = np.ndarray


def bytes_key(*inputs: Any) -> tuple:
    """A key equal for two input lists exactly when they are the same to the bit: an array as
    ``(dtype, shape, bytes)``, a float as its ``hex`` (−0.0 is not 0.0; a NaN is itself), ``None``,
    a bool, an int or a string as itself, a tuple or list element-wise (any other type is an error:
    its equality need not be bitwise)."""
    key = []
    append = key.append
    for x in inputs:
        t = type(x)
        if t is _ndarray:
            append((x.dtype, x.shape, x.tobytes()))
        elif t is float:
            append((t, x.hex()))
        elif x is None or t is bool or t is int or t is str:
            append((t, x))
        elif t is tuple or t is list:
            append((tuple, bytes_key(*x)))
        elif isinstance(x, float):  # e.g. numpy's float64
            append((float, float(x).hex()))
        else:
            raise TypeError(f"bytes_key: cannot key a {t.__name__} by its bits")
    return tuple(key)


class Kept:
    """``compute(*inputs)``, computed again only when the inputs' bits (:func:`bytes_key`) differ
    from the last call's; else the last result, the same object (read-only if an array).

    Holds one result: a computation whose inputs alternate between two values is computed at every
    call (as without it), at the price of the key (~0.3 µs an array)."""

    __slots__ = ("compute", "_key", "_value")

    def __init__(self, compute: Callable[..., Any]) -> None:
        self.compute = compute
        self._key: tuple | None = None
        self._value: Any = None

    def __call__(self, *inputs: Any) -> Any:
        key = bytes_key(*inputs)
        if key == self._key:
            return self._value
        value = self.compute(*inputs)
        if type(value) is _ndarray:
            value.flags.writeable = False  # handed to the next calls with the same inputs
        self._key, self._value = key, value
        return value

    def clear(self) -> None:
        """Forget the kept result (the next call computes)."""
        self._key = self._value = None
