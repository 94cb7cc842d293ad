"""``np.linalg.inv`` with its last answer kept: the same inverse, not computed again, while the
matrix is the same to the bit.

The tick inverts the operator's covariance Σ_op and its low-passed precision at every tick
(:meth:`teleassist.assistant.tick.Assistant._step`, ~15–20 µs each through numpy's wrapper on a
3 × 3 or 6 × 6); Σ_op changes only when the rest level, the variance or a weld's trust does, and
the precision stops changing once its low-pass has settled. LAPACK's answer for the same bytes is
the same bytes (one BLAS thread: :mod:`teleassist.threads`), so a kept answer is the answer.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KeptInverse"]


class KeptInverse:
    """``inv(A)`` [A's units⁻¹] for a square float64 ``A``: ``np.linalg.inv(A)`` when ``A``'s bytes
    (and shape) differ from the last call's, else the last result (the same array object: callers
    must not write into it)."""

    __slots__ = ("_key", "_shape", "_value")

    def __init__(self) -> None:
        self._key: bytes | None = None
        self._shape: tuple | None = None
        self._value: np.ndarray | None = None

    def __call__(self, A: np.ndarray) -> np.ndarray:
        key = A.tobytes()
        if key == self._key and A.shape == self._shape and A.dtype == np.float64:
            return self._value
        value = np.linalg.inv(A)
        value.flags.writeable = False  # shared with the next calls that give the same A
        self._key, self._shape, self._value = key, A.shape, value
        return value

    def clear(self) -> None:
        self._key = self._shape = self._value = None
