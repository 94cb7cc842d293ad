"""numba, optional: the one import every compiled kernel of the package goes through.

numba is a declared dependency, but each kernel keeps its numpy code as the reference and the
path taken without it. numba is off when it is not importable (or fails to import: a version that
does not support this numpy), and when ``TELEASSIST_NUMBA=0`` is set in the environment (the
numpy paths everywhere: the tests compare the two). Used by :mod:`teleassist.control.lqt`,
:mod:`teleassist.control.pose_lqt`, :mod:`teleassist.control.impedance`,
:mod:`teleassist.robot._kernels` and :mod:`teleassist.sim._kernels`.

``numba`` is the module (``None`` without it), ``HAVE_NUMBA`` whether it is there, ``njit`` its
decorator (without numba: one that returns the function as it is, so a kernel's source still
defines its numpy reference).
"""

from __future__ import annotations

import os

__all__ = ["HAVE_NUMBA", "njit", "numba"]

try:
    if os.environ.get("TELEASSIST_NUMBA", "1") == "0":
        raise ImportError("disabled by TELEASSIST_NUMBA=0")
    import numba
except Exception:  # pragma: no cover - absent, disabled, or incompatible with this numpy
    numba = None

HAVE_NUMBA = numba is not None

if HAVE_NUMBA:
    njit = numba.njit
else:  # pragma: no cover - numba is a declared dependency

    def njit(*args, **kwargs):
        """numba's ``njit`` without numba: ``@njit(...)`` returns the function unchanged."""

        def wrap(f):
            return f

        return wrap
