"""The operator authority of :mod:`teleassist.control.sharing` in one compiled call.

``authority(Sigma_model, Sigma_op, weight, ...)`` performs what :func:`~teleassist.control.sharing.fuse`
does between its vector checks and its product, with the same floating-point operations: Σ̂_u's
finiteness and symmetry checks (``np.allclose``'s tolerances, written out as ``sharing._checked_cov``
does), its symmetrisation ``0.5 (Σ̂_u + Σ̂_uᵀ)``, ``S = Σ̂_u + Σ_op`` and its finiteness, the Cholesky
factor of S (LAPACK ``dpotrf``) and the solve ``Λᵀ = S⁻¹ Σ̂_u`` (``dpotrs``), then ``w Λ``. The LAPACK
functions are scipy's (``scipy.linalg.cython_lapack``: the ones ``scipy.linalg.lapack.dpotrf`` /
``dpotrs`` call), on the same bytes: S and Σ̂_u are exactly symmetric, so their C-order buffers are
their Fortran-order ones, and the solution's Fortran-order buffer read in C order is Λ = Xᵀ. In the
1 kHz tick this replaces ~15 numpy and f2py calls (~25–40 µs in the live loop) by one.
``tests/test_fast_paths.py`` compares it with the numpy path bit for bit and finds no fused
multiply-add in its machine code.
"""

from __future__ import annotations

import math

import numpy as np

from .._numba import HAVE_NUMBA, njit

__all__ = ["HAVE_KERNEL", "authority"]

HAVE_KERNEL = False
if HAVE_NUMBA:
    try:
        import llvmlite.binding as _llvm
        from numba import types as _nbt
        from numba.core.extending import get_cython_function_address as _cython_address

        for _name in ("dpotrf", "dpotrs"):
            _llvm.add_symbol(f"teleassist_sharing_{_name}", _cython_address("scipy.linalg.cython_lapack", _name))
        _vp = _nbt.voidptr
        _dpotrf = _nbt.ExternalFunction("teleassist_sharing_dpotrf", _nbt.void(_vp, _vp, _vp, _vp, _vp))  # uplo, n, a, lda, info
        # uplo, n, nrhs, a, lda, b, ldb, info
        _dpotrs = _nbt.ExternalFunction("teleassist_sharing_dpotrs", _nbt.void(_vp, _vp, _vp, _vp, _vp, _vp, _vp, _vp))
        HAVE_KERNEL = True
    except (ImportError, ValueError, AttributeError):  # pragma: no cover - another scipy or numba: the numpy path
        HAVE_KERNEL = False

#: authority's status codes: 0 done, then the error the numpy path raises
OK, SIGMA_MODEL_NONFINITE, SIGMA_MODEL_ASYMMETRIC, SUM_NONFINITE, NOT_POSITIVE_DEFINITE = range(5)

if HAVE_KERNEL:

    @njit(cache=True, nogil=True)
    def authority(Sm, So, weight, S, X, Lam, ints, chars):  # pragma: no cover - compiled
        """``Lam`` ← w Σ̂_u' (Σ̂_u' + Σ_op)⁻¹ for a C-contiguous (D, D) Σ̂_u ``Sm`` (checked and
        symmetrised into Σ̂_u' here) and a checked symmetric (D, D) ``So``; ``S``, ``X`` (D, D) and
        ``ints`` (3,) int32, ``chars`` (1,) uint8 are scratch. Returns a status (module constants);
        ``ints[2]`` holds dpotrf's info on ``NOT_POSITIVE_DEFINITE``."""
        n = Sm.shape[0]
        for i in range(n):
            for j in range(n):
                if not math.isfinite(Sm[i, j]):
                    return SIGMA_MODEL_NONFINITE
        m = 0.0
        for i in range(n):
            for j in range(n):
                a = abs(Sm[i, j])
                if a > m:
                    m = a
        tol = 1e-12 * max(1.0, m)
        for i in range(n):
            for j in range(n):
                if abs(Sm[i, j] - Sm[j, i]) > tol + 1e-8 * abs(Sm[j, i]):
                    return SIGMA_MODEL_ASYMMETRIC
        for i in range(n):
            for j in range(n):
                s = 0.5 * (Sm[i, j] + Sm[j, i])
                X[i, j] = s
                S[i, j] = s + So[i, j]
        for i in range(n):
            for j in range(n):
                if not math.isfinite(S[i, j]):
                    return SUM_NONFINITE
        ints[0] = n
        ints[1] = n
        ints[2] = 0
        chars[0] = 76  # "L"
        _dpotrf(chars.ctypes, ints.ctypes, S.ctypes, ints.ctypes, ints[2:].ctypes)
        if ints[2] != 0:
            return NOT_POSITIVE_DEFINITE
        _dpotrs(chars.ctypes, ints.ctypes, ints[1:].ctypes, S.ctypes, ints.ctypes, X.ctypes, ints.ctypes, ints[2:].ctypes)
        for i in range(n):
            for j in range(n):
                Lam[i, j] = weight * X[i, j]
        return OK

else:  # pragma: no cover - numba off: sharing takes its numpy path
    authority = None
