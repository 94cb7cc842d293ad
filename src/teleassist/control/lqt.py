r"""Multi-frame linear quadratic tracking as a distribution over controls (paper, Sections II-III).

Symbols (Table I of ``seeds/000_08b05cec281bef92.txt``), all 0-based in code:

- states ``zeta_0 .. zeta_{T-1}`` of size ``d = 2 D`` (``[x; xd]``, [m] and [m/s]), ``zeta_0`` given;
- controls ``u_0 .. u_{T-2}`` of size ``D`` (accelerations [m/s^2]), ``zeta_{t+1} = A zeta_t + B u_t``;
- ``P`` frames: per-frame world targets ``mu_t^(j)`` and precisions ``Q_t^(j)`` (PSD), control
  precision ``R_t`` (PD).

The cost of Section III is

.. math::  c(u) = \sum_j \sum_t (\mu^{(j)}_t - \zeta_t)^T Q^{(j)}_t (\mu^{(j)}_t - \zeta_t) + \sum_t u_t^T R_t u_t,

and ``exp(-c/2)`` is, up to normalization, the Gaussian ``N(u_hat, Sigma_u)`` with
``Sigma_u = (S_u^T Q_s S_u + R_s)^{-1}``, ``u_hat = Sigma_u S_u^T Q_s (mu_s - S_zeta zeta_0)``
(the paper's eq. (5) and its multi-frame version). Since the frames only enter through sums, the
frames are first fused step by step, ``Q_t = sum_j Q_t^(j)`` and ``q_t = sum_j Q_t^(j) mu_t^(j)``
(``mu_t = Q_t^{-1} q_t`` when ``Q_t`` is invertible: the product of the frames' Gaussians); the
multi-frame cost equals ``sum_t (mu_t - zeta_t)^T Q_t (mu_t - zeta_t)`` plus a constant.

Two solvers give the same distribution:

*batch* (``method="batch"``): the lifted formula. ``H = S_u^T Q_s S_u + R_s`` is assembled block by
block from the structure of ``S_u`` (block ``(r, r')``, ``r <= r'``, is ``(A^{r'-r} B)^T W_{r'+1} B``
with ``W_t = Q_t + A^T W_{t+1} A``), factored once by Cholesky (in reversed order,
``H = U U^T`` with ``U`` upper block-triangular) and solved; never an explicit inverse of ``H``.
Marginals come from ``Z = U^{-1}`` (triangular), full ``Sigma_u = Z^T Z``. Cost ``O((T D)^3)``.

*recursive* (``method="recursive"``, the default): dynamic programming. With the augmented state
``z_t = [zeta_t; 1]`` the cost-to-go is ``z^T P_t z``, ``P_{T-1} = Q~_{T-1}``,
``Q~_t = [[Q_t, -q_t], [-q_t^T, c_t]]``, and the backward Riccati step is

.. math::  H_t = R_t + B^T P_{t+1} B, \quad [K_t, -k_t] = H_t^{-1} B~^T P_{t+1} A~,
           \quad P_t = Q~_t + A~^T P_{t+1} A~ - A~^T P_{t+1} B~ H_t^{-1} B~^T P_{t+1} A~,

giving the time-varying feedback ``u_t = k_t - K_t zeta_t``. Completing the square step by step
writes the cost as ``c(u) = const + sum_t (u_t - k_t + K_t zeta_t)^T H_t (u_t - k_t + K_t zeta_t)``,
with ``zeta_t`` a function of ``u_0..u_{t-1}``. Hence the chain rule of ``N(u_hat, Sigma_u)`` is

.. math::  p(u_t | u_0..u_{t-1}) = N(k_t - K_t \zeta_t, H_t^{-1}),

i.e. the distribution over control sequences *is* the closed loop
``zeta_{t+1} = (A - B K_t) zeta_t + B k_t + B e_t`` driven by independent ``e_t ~ N(0, H_t^{-1})``.
The per-step marginals then follow from one forward pass,
``Sigma_zeta_{t+1} = F_t Sigma_zeta_t F_t^T + B H_t^{-1} B^T`` (``F_t = A - B K_t``,
``Sigma_zeta_0 = 0``) and ``Sigma_u_t = K_t Sigma_zeta_t K_t^T + H_t^{-1}`` (``e_t`` is independent
of ``zeta_t``). Sampling draws ``e_t`` and runs the same closed loop, exactly and without forming
the ``(T D)^2`` covariance. Cost ``O(T d^3)`` time, ``O(T d^2)`` memory.

Backends of the recursive solver: its two passes are loops over ``T`` steps of small matrix
products. ``backend="numpy"`` runs them as a few BLAS/LAPACK calls per step (``scipy.linalg.blas``
``dgemm``, ``lapack.dposv``, Fortran-ordered buffers; ~4 calls per step, i.e. ~1 ms for
``T = 200``); ``backend="numba"`` (the default ``"auto"`` when numba is installed) runs the same
recursions compiled (~0.1 ms for ``T = 200``, ``D = 2``). Both give the same numbers to rounding.

The Riccati gains are those of the batch solution: ``K_t`` is the first block row of
``Sigma_u^{tail} S_u^{tail T} Q S_zeta^{tail}`` of the problem that starts at ``zeta_t``
(``t = 0``: ``Sigma_u S_u^T Q_s S_zeta``). The batch solver computes them that way: the tail
Hessians are the trailing blocks ``H[t:, t:] = U[t:, t:] U[t:, t:]^T`` of the reversed Cholesky
factor, so the first block row of their inverse is ``Z[t, t]^T Z[t, t:]``; likewise
``H_t = U[t, t] U[t, t]^T`` is the Riccati ``R_t + B^T P_{t+1} B``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import blas, lapack, solve_triangular

from ..errors import InputError, NotPositiveDefiniteError
from .lifted import _check_system, double_integrator, lifted, matrix_powers

__all__ = ["BACKENDS", "HAVE_NUMBA", "LQTPlan", "MultiFrameLQT", "fuse_frames", "solve_lqt", "tracking_cost", "warmup"]

_METHODS = ("recursive", "batch")
_SYM_RTOL = 1e-6  # accepted asymmetry of a precision matrix, relative to its trace (then symmetrized)
_PSD_RTOL = 1e-10  # accepted negative eigenvalue of a precision matrix, relative to its trace


# --------------------------------------------------------------------------------------------
# Compiled kernels (numba, optional)
# --------------------------------------------------------------------------------------------
# The recursive solver is a loop over T steps of small (d <= ~12) matrix operations. In numpy each
# step costs a handful of library calls (~1 us each), which bounds a T = 200 solve near 1 ms; the
# same loops compiled by numba run in tens of microseconds. numba is optional: without it (or with
# TELEASSIST_NUMBA=0 in the environment) the numpy/BLAS implementation above is used, and the tests
# check that both give the same numbers.

from .._numba import HAVE_NUMBA, numba as _numba  # (teleassist._numba: the one optional import)

BACKENDS = ("auto", "numpy", "numba")


def warmup() -> None:
    """Compile the numba kernels now (a no-op without numba), so a first replan does not pay for it.

    numba caches the machine code on disk next to this module; a fresh install compiles once
    (a few seconds), later processes load it.
    """
    if HAVE_NUMBA:
        A = np.eye(2)
        B = np.array([[0.0], [1.0]])
        Q = np.repeat(np.eye(2)[None, None], 3, axis=1)
        Qs, q, c, _, _, _ = _nb_fuse(np.zeros((1, 3, 2)), Q, True, _SYM_RTOL, _PSD_RTOL)
        X, H_inv, _ = _nb_backward(A, B, Qs, q, np.ones((2, 1, 1)))
        _nb_forward(A, B, X, H_inv, np.zeros(2))
        X, H_inv, _ = _nb_backward_di(0.5, 1.0, Qs, q, np.ones((2, 1, 1)))
        _nb_forward_di(0.5, 1.0, X, H_inv, np.zeros(2))


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise InputError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "numba" and not HAVE_NUMBA:
        raise InputError("backend: 'numba' requested but numba is not installed")
    if backend == "auto":
        return "numba" if HAVE_NUMBA else "numpy"
    return backend


if HAVE_NUMBA:
    _jit = _numba.njit(cache=True, nogil=True)
    # Reassociation lets LLVM vectorize the small reductions; NaN/inf semantics are kept.
    _jit_fast = _numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})

    @_jit
    def _nb_symmetric_part(Q, j, t, S, L, check, sym_rtol, psd_rtol):  # pragma: no cover - compiled
        """S = sym(Q[j, t]); with ``check``: status 3 if Q[j, t] is asymmetric beyond ``sym_rtol``
        (relative to its trace), 4 if it is not PSD (the Cholesky of S + psd_rtol·tr·I, in L, fails
        iff an eigenvalue < −psd_rtol·tr), else 0. Shared by the position and the pose fusions."""
        d = S.shape[0]
        tr = 0.0
        for i in range(d):
            tr += Q[j, t, i, i]
        scale = abs(tr) + 1e-300
        for i in range(d):
            for k in range(d):
                S[i, k] = 0.5 * (Q[j, t, i, k] + Q[j, t, k, i])
        if not check:
            return 0
        for i in range(d):
            for k in range(i + 1, d):
                if abs(Q[j, t, i, k] - Q[j, t, k, i]) > sym_rtol * scale:
                    return 3
        for k in range(d):
            s = S[k, k] + psd_rtol * scale
            for m in range(k):
                s -= L[k, m] * L[k, m]
            if not s > 0.0:
                return 4
            L[k, k] = np.sqrt(s)
            for i in range(k + 1, d):
                s = S[i, k]
                for m in range(k):
                    s -= L[i, m] * L[k, m]
                L[i, k] = s / L[k, k]
        return 0

    @_jit
    def _nb_fuse(mu, Q, check, sym_rtol, psd_rtol):  # pragma: no cover - compiled
        """Fused Q_t, q_t, c_t; status: 0 ok, 1 NaN mu, 2 NaN Q, 3 asymmetric, 4 not PSD, at (j, t)."""
        P, T, d = mu.shape
        Qs = np.zeros((T, d, d))
        q = np.zeros((T, d))
        c = np.zeros(T)
        for j in range(P):
            for t in range(T):
                for i in range(d):
                    if not np.isfinite(mu[j, t, i]):
                        return Qs, q, c, 1, j, t
        for j in range(P):
            for t in range(T):
                for i in range(d):
                    for k in range(d):
                        if not np.isfinite(Q[j, t, i, k]):
                            return Qs, q, c, 2, j, t
        S = np.empty((d, d))
        L = np.zeros((d, d))
        for j in range(P):
            for t in range(T):
                status = _nb_symmetric_part(Q, j, t, S, L, check, sym_rtol, psd_rtol)
                if status:
                    return Qs, q, c, status, j, t
                for i in range(d):
                    s = 0.0
                    for k in range(d):
                        Qs[t, i, k] += S[i, k]
                        s += S[i, k] * mu[j, t, k]
                    q[t, i] += s
                    c[t] += mu[j, t, i] * s
        return Qs, q, c, 0, -1, -1

    @_jit_fast
    def _nb_backward(A, B, Qs, q, R):  # pragma: no cover - compiled
        """Backward Riccati (module docstring); returns X = [K_t, -k_t], H_t^{-1}, failing step or -1."""
        T, d = q.shape
        D = B.shape[1]
        X = np.zeros((T - 1, D, d + 1))
        Hinv = np.zeros((T - 1, D, D))
        P = Qs[T - 1].copy()
        p = q[T - 1].copy()
        PA = np.empty((d, d))
        PB = np.empty((d, D))
        H = np.empty((D, D))
        G = np.empty((D, d))
        g1 = np.empty(D)
        L = np.zeros((D, D))
        Y = np.empty((D, d + 1 + D))
        z = np.empty(D)
        Pn = np.empty((d, d))
        pn = np.empty(d)
        for t in range(T - 2, -1, -1):
            # Loops ordered so that the innermost index runs along rows (contiguous, vectorizable).
            PA[:, :] = 0.0
            PB[:, :] = 0.0
            for i in range(d):
                for m in range(d):
                    a = P[i, m]
                    for j in range(d):
                        PA[i, j] += a * A[m, j]
                    for j in range(D):
                        PB[i, j] += a * B[m, j]
            for i in range(D):
                for j in range(D):
                    s = R[t, i, j]
                    for m in range(d):
                        s += B[m, i] * PB[m, j]
                    H[i, j] = s
                for j in range(d):
                    s = 0.0
                    for m in range(d):
                        s += B[m, i] * PA[m, j]
                    G[i, j] = s
                s = 0.0
                for m in range(d):
                    s += B[m, i] * p[m]
                g1[i] = s
            # H = L L^T, then H Y = [G | g1 | I].
            for k in range(D):
                s = H[k, k]
                for m in range(k):
                    s -= L[k, m] * L[k, m]
                if not s > 0.0:
                    return X, Hinv, t
                L[k, k] = np.sqrt(s)
                for i in range(k + 1, D):
                    s = 0.5 * (H[i, k] + H[k, i])
                    for m in range(k):
                        s -= L[i, m] * L[k, m]
                    L[i, k] = s / L[k, k]
            for col in range(d + 1 + D):
                for i in range(D):
                    if col < d:
                        y = G[i, col]
                    elif col == d:
                        y = g1[i]
                    else:
                        y = 1.0 if i == col - d - 1 else 0.0
                    for m in range(i):
                        y -= L[i, m] * z[m]
                    z[i] = y / L[i, i]
                for i in range(D - 1, -1, -1):
                    y = z[i]
                    for m in range(i + 1, D):
                        y -= L[m, i] * z[m]
                    z[i] = y / L[i, i]
                for i in range(D):
                    Y[i, col] = z[i]
            for i in range(D):
                for j in range(d):
                    X[t, i, j] = Y[i, j]
                X[t, i, d] = -Y[i, d]
                for j in range(D):
                    Hinv[t, i, j] = Y[i, d + 1 + j]
            if t > 0:
                # P_t = Q_t + A^T P A - G^T K,  p_t = q_t + A^T p - G^T k  (G = B^T P A).
                for i in range(d):
                    for j in range(d):
                        Pn[i, j] = Qs[t, i, j]
                    for m in range(d):
                        a = A[m, i]
                        for j in range(d):
                            Pn[i, j] += a * PA[m, j]
                    for m in range(D):
                        a = G[m, i]
                        for j in range(d):
                            Pn[i, j] -= a * Y[m, j]
                for i in range(d):
                    s = q[t, i]
                    for m in range(d):
                        s += A[m, i] * p[m]
                    for m in range(D):
                        s -= G[m, i] * Y[m, d]
                    pn[i] = s
                for i in range(d):
                    p[i] = pn[i]
                    for j in range(d):
                        P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
        return X, Hinv, -1

    @_jit_fast
    def _nb_forward(A, B, X, Hinv, zeta1):  # pragma: no cover - compiled
        """Closed-loop means and per-step marginals (module docstring)."""
        n, D, n1 = X.shape
        d = n1 - 1
        u = np.empty((n, D))
        zeta = np.empty((n + 1, d))
        Su = np.empty((n, D, D))
        Sz = np.zeros((n + 1, d, d))
        for i in range(d):
            zeta[0, i] = zeta1[i]
        F = np.empty((d, d))
        KS = np.empty((D, d))
        FS = np.empty((d, d))
        BH = np.empty((d, D))
        for t in range(n):
            for i in range(D):
                s = -X[t, i, d]
                for m in range(d):
                    s -= X[t, i, m] * zeta[t, m]
                u[t, i] = s
            for i in range(d):
                s = 0.0
                for m in range(d):
                    s += A[i, m] * zeta[t, m]
                for m in range(D):
                    s += B[i, m] * u[t, m]
                zeta[t + 1, i] = s
                for j in range(d):
                    s = A[i, j]
                    for m in range(D):
                        s -= B[i, m] * X[t, m, j]
                    F[i, j] = s
                for j in range(D):
                    s = 0.0
                    for m in range(D):
                        s += B[i, m] * Hinv[t, m, j]
                    BH[i, j] = s
            KS[:, :] = 0.0
            for i in range(D):
                for m in range(d):
                    a = X[t, i, m]
                    for j in range(d):
                        KS[i, j] += a * Sz[t, m, j]
            for i in range(D):
                for j in range(D):
                    s = Hinv[t, i, j]
                    for m in range(d):
                        s += KS[i, m] * X[t, j, m]
                    Su[t, i, j] = s
            FS[:, :] = 0.0
            for i in range(d):
                for m in range(d):
                    a = F[i, m]
                    for j in range(d):
                        FS[i, j] += a * Sz[t, m, j]
            for i in range(d):
                for j in range(i, d):
                    s = 0.0
                    for m in range(d):
                        s += FS[i, m] * F[j, m]
                    for m in range(D):
                        s += BH[i, m] * B[j, m]
                    Sz[t + 1, i, j] = s
                    Sz[t + 1, j, i] = s
        return u, zeta, Su, Sz


    # Double-integrator kernels. For A = [[I, dt I], [0, I]], B = [[h I], [dt I]] (h = dt^2/2, the
    # system of :func:`~teleassist.control.lifted.double_integrator`) every product with A or B is a
    # combination of D x D blocks, so the Riccati step costs O(d^2) plus the D x D solve and the
    # symmetric rank-D update (instead of several d^3 products), and the forward covariance step
    # F S F^T + B H^-1 B^T = A S A^T - B M - (B M)^T + B Sigma_u B^T (M = K S A^T) needs one D x d x d
    # product. Same recursions as _nb_backward/_nb_forward (the tests check they agree); about 3x
    # faster for D = 12 (two hands, position and orientation).

    @_jit_fast
    def _nb_backward_di(h, dt, Qs, q, R):  # pragma: no cover - compiled
        """_nb_backward for the double integrator (see above)."""
        T, d = q.shape
        D = d // 2
        X = np.zeros((T - 1, D, d + 1))
        Hinv = np.zeros((T - 1, D, D))
        P = Qs[T - 1].copy()
        p = q[T - 1].copy()
        PA = np.empty((d, d))
        PB = np.empty((d, D))
        H = np.empty((D, D))
        G = np.empty((D, d))
        g1 = np.empty(D)
        L = np.zeros((D, D))
        Y = np.empty((D, d + 1))
        Li = np.zeros((D, D))
        for t in range(T - 2, -1, -1):
            for i in range(d):
                for j in range(D):
                    PA[i, j] = P[i, j]
                    PA[i, D + j] = dt * P[i, j] + P[i, D + j]
                    PB[i, j] = h * P[i, j] + dt * P[i, D + j]
            for i in range(D):
                for j in range(D):
                    H[i, j] = R[t, i, j] + h * PB[i, j] + dt * PB[D + i, j]
                for j in range(d):
                    G[i, j] = h * PA[i, j] + dt * PA[D + i, j]
                g1[i] = h * p[i] + dt * p[D + i]
            for k in range(D):
                sk = H[k, k]
                for m in range(k):
                    sk -= L[k, m] * L[k, m]
                if not sk > 0.0:
                    return X, Hinv, t
                L[k, k] = np.sqrt(sk)
                for i in range(k + 1, D):
                    sk = 0.5 * (H[i, k] + H[k, i])
                    for m in range(k):
                        sk -= L[i, m] * L[k, m]
                    L[i, k] = sk / L[k, k]
            # H^-1 = L^-T L^-1 from the triangular inverse, then [K | -k] = H^-1 [G | g1]
            # (fewer operations than substituting d + 1 + D right-hand sides).
            for j in range(D):
                for i in range(D):
                    Li[i, j] = 0.0
                Li[j, j] = 1.0 / L[j, j]
                for i in range(j + 1, D):
                    y = 0.0
                    for m in range(j, i):
                        y -= L[i, m] * Li[m, j]
                    Li[i, j] = y / L[i, i]
            for i in range(D):
                for j in range(i, D):
                    y = 0.0
                    for m in range(j, D):
                        y += Li[m, i] * Li[m, j]
                    Hinv[t, i, j] = y
                    Hinv[t, j, i] = y
            for i in range(D):
                for j in range(d):
                    Y[i, j] = 0.0
                y = 0.0
                for m in range(D):
                    a = Hinv[t, i, m]
                    for j in range(d):
                        Y[i, j] += a * G[m, j]
                    y += a * g1[m]
                Y[i, d] = y
            for i in range(D):
                for j in range(d):
                    X[t, i, j] = Y[i, j]
                X[t, i, d] = -Y[i, d]
            if t > 0:
                # P_t = Q_t + A^T (P A) - G^T K (symmetric: upper triangle, mirrored), p_t = q_t + A^T p - G^T k
                for i in range(d):
                    for j in range(i, d):
                        if i < D:
                            a = PA[i, j]
                        else:
                            a = dt * PA[i - D, j] + PA[i, j]
                        sk = Qs[t, i, j] + a
                        for m in range(D):
                            sk -= G[m, i] * Y[m, j]
                        P[i, j] = sk
                for i in range(d):
                    for j in range(i):
                        P[i, j] = P[j, i]
                pn0 = np.empty(d)
                for i in range(d):
                    a = p[i] if i < D else dt * p[i - D] + p[i]
                    sk = q[t, i] + a
                    for m in range(D):
                        sk -= G[m, i] * Y[m, d]
                    pn0[i] = sk
                for i in range(d):
                    p[i] = pn0[i]
        return X, Hinv, -1

    @_jit_fast
    def _nb_forward_di(h, dt, X, Hinv, zeta1):  # pragma: no cover - compiled
        """_nb_forward for the double integrator (see above)."""
        n, D, n1 = X.shape
        d = n1 - 1
        u = np.empty((n, D))
        zeta = np.empty((n + 1, d))
        Su = np.empty((n, D, D))
        Sz = np.zeros((n + 1, d, d))
        for i in range(d):
            zeta[0, i] = zeta1[i]
        KS = np.empty((D, d))
        AS = np.empty((d, d))
        M1 = np.empty((D, d))
        for t in range(n):
            for i in range(D):
                sk = -X[t, i, d]
                for m in range(d):
                    sk -= X[t, i, m] * zeta[t, m]
                u[t, i] = sk
            for i in range(D):
                zeta[t + 1, i] = zeta[t, i] + dt * zeta[t, D + i] + h * u[t, i]
                zeta[t + 1, D + i] = zeta[t, D + i] + dt * u[t, i]
            S = Sz[t]
            KS[:, :] = 0.0
            for i in range(D):
                for m in range(d):
                    a = X[t, i, m]
                    for j in range(d):
                        KS[i, j] += a * S[m, j]
            for i in range(D):
                for j in range(i, D):
                    sk = Hinv[t, i, j]
                    for m in range(d):
                        sk += KS[i, m] * X[t, j, m]
                    Su[t, i, j] = sk
                    Su[t, j, i] = sk
            # A S, then (A S) A^T; M1 = (K S) A^T
            for i in range(D):
                for j in range(d):
                    AS[i, j] = S[i, j] + dt * S[D + i, j]
                    AS[D + i, j] = S[D + i, j]
            for i in range(D):
                for j in range(D):
                    M1[i, j] = KS[i, j] + dt * KS[i, D + j]
                    M1[i, D + j] = KS[i, D + j]
            Sn = Sz[t + 1]
            for i in range(d):
                bi = h if i < D else dt
                ii = i if i < D else i - D
                for j in range(i, d):
                    bj = h if j < D else dt
                    jj = j if j < D else j - D
                    if j < D:
                        a = AS[i, j] + dt * AS[i, D + j]
                    else:
                        a = AS[i, j]
                    sk = a - bi * M1[ii, j] - bj * M1[jj, i] + bi * bj * Su[t, ii, jj]
                    Sn[i, j] = sk
                    Sn[j, i] = sk
        return u, zeta, Su, Sz


# --------------------------------------------------------------------------------------------
# Input checks and frame fusion
# --------------------------------------------------------------------------------------------


def _as_targets(mu, Q, d: int | None = None, finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Shapes ``mu (P, T, d)``, ``Q (P, T, d, d)`` (a missing frame axis is added)."""
    mu = np.asarray(mu, dtype=float)
    Q = np.asarray(Q, dtype=float)
    if mu.ndim == 2:
        mu = mu[None]
    if Q.ndim == 3:
        Q = Q[None]
    if mu.ndim != 3:
        raise InputError(f"mu: expected targets of shape (P, T, d) or (T, d), got shape {np.shape(mu)}")
    if Q.ndim != 4 or Q.shape[-1] != Q.shape[-2]:
        raise InputError(f"Q: expected precisions of shape (P, T, d, d) or (T, d, d), got shape {np.shape(Q)}")
    if Q.shape[:3] != mu.shape:
        raise InputError(f"Q: shape {Q.shape} does not match mu of shape {mu.shape} (expected {mu.shape + mu.shape[-1:]})")
    if d is not None and mu.shape[-1] != d:
        raise InputError(f"mu: state size {mu.shape[-1]} does not match the system's d = {d}")
    if mu.shape[1] < 2:
        raise InputError(f"mu: the horizon needs at least T = 2 steps, got T = {mu.shape[1]}")
    if finite and not np.isfinite(mu).all():
        bad = np.argwhere(~np.isfinite(mu))[0]
        raise InputError(f"mu: NaN or inf at frame {bad[0]}, step {bad[1]}")
    if finite and not np.isfinite(Q).all():
        bad = np.argwhere(~np.isfinite(Q))[0]
        raise InputError(f"Q: NaN or inf at frame {bad[0]}, step {bad[1]}")
    return mu, Q


def _check_psd(Q: np.ndarray, name: str) -> np.ndarray:
    """Check that every ``Q[..., :, :]`` is symmetric PSD (within tolerance); return it symmetrized.

    Tolerances are relative to each matrix's trace: asymmetry up to ``1e-6``, eigenvalues down to
    ``-1e-10`` (a frame may leave directions free, ``Q^(j)`` singular).
    """
    scale = np.abs(np.trace(Q, axis1=-2, axis2=-1)) + np.finfo(float).tiny
    S = Q - np.swapaxes(Q, -1, -2)
    asym = np.abs(S).max(axis=(-2, -1))
    bad = asym > _SYM_RTOL * scale
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise NotPositiveDefiniteError(f"{name}: matrix at index {idx} is not symmetric (max asymmetry {asym[idx]:.3g})")
    S *= 0.5
    Q = Q - S
    try:
        np.linalg.cholesky(Q + (_PSD_RTOL * scale)[..., None, None] * np.eye(Q.shape[-1]))
    except np.linalg.LinAlgError:
        low = np.linalg.eigvalsh(Q).min(axis=-1)
        bad = low < -_PSD_RTOL * scale
        idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.any() else ()
        raise NotPositiveDefiniteError(
            f"{name}: matrix at index {idx} is not positive semi-definite (smallest eigenvalue {low[idx]:.3g})"
        ) from None
    return Q


def fuse_frames(mu, Q, d: int | None = None, check: bool = True,
                backend: str = "auto") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum the frames' quadratic terms step by step.

    ``sum_j (mu_t^(j) - zeta)^T Q_t^(j) (mu_t^(j) - zeta) = zeta^T Q_t zeta - 2 q_t^T zeta + c_t`` with
    ``Q_t = sum_j Q_t^(j)``, ``q_t = sum_j Q_t^(j) mu_t^(j)``, ``c_t = sum_j mu_t^(j)T Q_t^(j) mu_t^(j)``;
    where ``Q_t`` is invertible this is the product of the frames' Gaussians,
    ``N(Q_t^{-1} q_t, Q_t^{-1})``, plus a constant.

    Args:
        mu: world targets ``(P, T, d)`` or ``(T, d)`` (units of the state).
        Q: world precisions ``(P, T, d, d)`` or ``(T, d, d)``, each symmetric PSD.
        d: expected state size, if known.
        check: validate symmetry and PSD (skip only for inputs already checked); NaN and inf are
            always rejected.
        backend: ``"auto"``, ``"numpy"`` or ``"numba"`` (compiled loops, if installed).

    Returns:
        ``Q_t (T, d, d)``, ``q_t (T, d)``, ``c_t (T,)``.
    """
    if _resolve_backend(backend) == "numba":
        mu, Q = _as_targets(mu, Q, d, finite=False)
        mu, Q = np.ascontiguousarray(mu), np.ascontiguousarray(Q)
        Qs, q, c, status, j, t = _nb_fuse(mu, Q, bool(check), _SYM_RTOL, _PSD_RTOL)
        if status == 1:
            raise InputError(f"mu: NaN or inf at frame {j}, step {t}")
        if status == 2:
            raise InputError(f"Q: NaN or inf at frame {j}, step {t}")
        if status == 3:
            asym = np.abs(Q[j, t] - Q[j, t].T).max()
            raise NotPositiveDefiniteError(f"Q: matrix at index {(j, t)} is not symmetric (max asymmetry {asym:.3g})")
        if status == 4:
            low = np.linalg.eigvalsh(0.5 * (Q[j, t] + Q[j, t].T)).min()
            raise NotPositiveDefiniteError(
                f"Q: matrix at index {(j, t)} is not positive semi-definite (smallest eigenvalue {low:.3g})"
            )
        return Qs, q, c
    mu, Q = _as_targets(mu, Q, d)
    if check:
        Q = _check_psd(Q, "Q")
    Qmu = (Q @ mu[..., None])[..., 0]
    return Q.sum(axis=0), Qmu.sum(axis=0), np.einsum("ptd,ptd->t", mu, Qmu)


def _as_control_precision(R, D: int, T: int) -> np.ndarray:
    """``R`` as ``(T-1, D, D)``: from a positive scalar (``R = r I``), a ``(D, D)`` or a ``(T-1, D, D)``."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = R * np.eye(D)
    if R.shape == (D, D):
        R = np.broadcast_to(R, (T - 1, D, D))
    if R.shape != (T - 1, D, D):
        raise InputError(f"R: expected a scalar, a ({D}, {D}) matrix or ({T - 1}, {D}, {D}) per-step matrices, got shape {R.shape}")
    if not np.isfinite(R).all():
        raise InputError("R: contains NaN or inf")
    asym = np.abs(R - np.swapaxes(R, -1, -2)).max()
    if asym > _SYM_RTOL * np.abs(R).max():
        raise NotPositiveDefiniteError(f"R: control precision is not symmetric (max asymmetry {asym:.3g})")
    try:
        np.linalg.cholesky(R[:1] if R.strides[0] == 0 else R)
    except np.linalg.LinAlgError:
        raise NotPositiveDefiniteError("R: control precision must be positive definite (prior N(0, R^-1) on u_t)") from None
    return R


def _as_state(zeta1, d: int, name: str = "zeta1") -> np.ndarray:
    zeta1 = np.asarray(zeta1, dtype=float)
    if zeta1.shape != (d,):
        raise InputError(f"{name}: expected the state [x; xd] of shape ({d},), got shape {zeta1.shape}")
    if not np.isfinite(zeta1).all():
        raise InputError(f"{name}: state contains NaN or inf")
    return zeta1


def tracking_cost(u, mu, Q, R, zeta1, A, B) -> float:
    """The multi-frame cost of Section III, ``c(u)``, for a control sequence ``u (T-1, D)``.

    ``sum_j sum_t (mu_t^(j) - zeta_t)^T Q_t^(j) (mu_t^(j) - zeta_t) + sum_t u_t^T R_t u_t`` with
    ``zeta`` rolled out from ``zeta1`` through ``A, B`` (the ``t = 0`` term is a constant).
    """
    A, B = _check_system(A, B)
    d, D = B.shape
    mu, Q = _as_targets(mu, Q, d)
    T = mu.shape[1]
    R = _as_control_precision(R, D, T)
    u = np.asarray(u, dtype=float)
    if u.shape != (T - 1, D):
        raise InputError(f"u: expected controls of shape ({T - 1}, {D}), got shape {u.shape}")
    zeta = np.empty((T, d))
    zeta[0] = _as_state(zeta1, d)
    for t in range(T - 1):
        zeta[t + 1] = A @ zeta[t] + B @ u[t]
    e = mu - zeta[None]
    return float(np.einsum("pti,ptij,ptj->", e, Q, e) + np.einsum("ti,tij,tj->", u, R, u))


# --------------------------------------------------------------------------------------------
# The plan
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LQTPlan:
    """The LQT solution as distributions ``N(u_hat, Sigma_u)`` and ``N(zeta_hat, Sigma_zeta)``.

    Attributes:
        u: ``(T-1, D)`` mean controls ``u_hat`` (accelerations [m/s^2]).
        zeta: ``(T, d)`` mean states ``zeta_hat`` (``[x; xd]``), ``zeta[0]`` the given initial state.
        Sigma_u: ``(T-1, D, D)`` per-step marginal covariances of ``u_t``.
        Sigma_zeta: ``(T, d, d)`` per-step marginal covariances of ``zeta_t`` (``Sigma_zeta[0] = 0``).
        gains: ``(T-1, D, d)`` feedback gains ``K_t = [K^P_t, K^V_t]``; around the plan the optimal
            control is ``u_t = u[t] + gains[t] @ (zeta[t] - zeta_t)``.
        innovation_cov: ``(T-1, D, D)`` ``H_t^{-1} = (R_t + B^T P_{t+1} B)^{-1}``, the covariance of
            ``u_t`` given the state ``zeta_t`` (the conditional of the chain rule).
        A, B: the discrete system the plan was made for.
        method: ``"recursive"`` or ``"batch"``.
        Sigma_u_full: ``((T-1) D, (T-1) D)`` lifted covariance, only when asked for.
        Sigma_zeta_full: ``(T d, T d)`` lifted covariance, only when asked for.
    """

    u: np.ndarray
    zeta: np.ndarray
    Sigma_u: np.ndarray
    Sigma_zeta: np.ndarray
    gains: np.ndarray
    innovation_cov: np.ndarray
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)
    method: str = "recursive"
    Sigma_u_full: np.ndarray | None = field(default=None, repr=False)
    Sigma_zeta_full: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        # The plan is a value: its arrays are read-only (an MPC may share them between plans).
        for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains", "innovation_cov", "Sigma_u_full", "Sigma_zeta_full"):
            arr = getattr(self, name)
            if arr is not None:
                arr.flags.writeable = False

    @property
    def T(self) -> int:
        return self.zeta.shape[0]

    @property
    def D(self) -> int:
        return self.u.shape[1]

    @property
    def K_P(self) -> np.ndarray:
        """``(T-1, D, D)`` stiffness-like gains on the position error [1/s^2]."""
        return self.gains[:, :, : self.D]

    @property
    def K_V(self) -> np.ndarray:
        """``(T-1, D, D)`` damping-like gains on the velocity error [1/s]."""
        return self.gains[:, :, self.D:]

    @property
    def feedforward(self) -> np.ndarray:
        """``(T-1, D)`` ``k_t`` of the law ``u_t = k_t - K_t zeta_t``."""
        return self.u + (self.gains @ self.zeta[:-1, :, None])[..., 0]

    def control(self, t: int, zeta_t) -> np.ndarray:
        """The feedback control ``u_t`` [m/s^2] at step ``t`` for the measured state ``zeta_t``."""
        return self.u[t] + self.gains[t] @ (self.zeta[t] - np.asarray(zeta_t, dtype=float))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` control sequences from ``N(u_hat, Sigma_u)`` and their state trajectories.

        Exact: runs the closed loop ``u_t = u_hat_t - K_t (zeta_t - zeta_hat_t) + e_t`` with
        independent ``e_t ~ N(0, H_t^{-1})`` (see the module docstring); ``O(n T d^2)``, no lifted
        covariance is formed.

        Returns:
            ``u (n, T-1, D)``, ``zeta (n, T, d)`` with ``zeta[:, 0]`` the initial state.
        """
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"n: expected a positive number of samples, got {n!r}")
        T, D = self.u.shape[0] + 1, self.D
        d = self.zeta.shape[1]
        L = np.linalg.cholesky(self.innovation_cov)  # (T-1, D, D)
        e = rng.standard_normal((T - 1, n, D)) @ np.swapaxes(L, -1, -2)
        du = np.empty((T - 1, n, D))
        dz = np.zeros((T, n, d))
        At, Bt = self.A.T, self.B.T
        Kt = np.swapaxes(self.gains, -1, -2)
        for t in range(T - 1):
            du[t] = e[t] - dz[t] @ Kt[t]
            dz[t + 1] = dz[t] @ At + du[t] @ Bt
        u = self.u[None] + du.transpose(1, 0, 2)
        zeta = self.zeta[None] + dz.transpose(1, 0, 2)
        return u, zeta


# --------------------------------------------------------------------------------------------
# Solvers
# --------------------------------------------------------------------------------------------


def _double_integrator_step(A: np.ndarray, B: np.ndarray) -> tuple[float, float] | None:
    """``(dt^2 / 2, dt)`` if ``(A, B)`` is exactly :func:`double_integrator` ``(D, dt)``'s system, else None."""
    d, D = B.shape
    if d != 2 * D:
        return None
    dt = float(A[0, D])
    if not dt > 0:
        return None
    A_ref, B_ref = double_integrator(D, dt)
    if np.array_equal(A, A_ref) and np.array_equal(B, B_ref):
        return float(B_ref[0, 0]), dt
    return None


class MultiFrameLQT:
    """Multi-frame LQT for a fixed system ``(A, B)`` and horizon ``T``, reusing its buffers.

    ``solve(mu, Q, R, zeta1)`` returns an :class:`LQTPlan`. The recursive solver's work splits in a
    backward pass that depends only on the targets and ``R`` (:meth:`backward`) and a forward pass
    from the initial state (:meth:`forward`), so a caller (e.g. :class:`~teleassist.control.mpc.MPC`)
    can keep the backward pass when only the state changed.
    """

    def __init__(self, A, B, T: int, backend: str = "auto") -> None:
        A, B = _check_system(A, B)
        if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T < 2:
            raise InputError(f"T: expected an integer horizon >= 2, got {T!r}")
        self.A, self.B, self.T = np.ascontiguousarray(A), np.ascontiguousarray(B), int(T)
        self.backend = _resolve_backend(backend)
        d, D = B.shape
        self.d, self.D = d, D
        n1 = d + 1
        # Augmented system on z = [zeta; 1]: A~ = blockdiag(A, 1), B~ = [B; 0].
        self._At = np.zeros((n1, n1))
        self._At[:d, :d] = A
        self._At[d, d] = 1.0
        self._Bt = np.zeros((n1, D))
        self._Bt[:d] = B
        # N~ = [B~, A~] and, for the product P N, a copy with D zero columns that bring the identity
        # of C_t into the right-hand side of the per-step solve: [B~^T P A~ | I]. Fortran order: the
        # BLAS/LAPACK wrappers then take the arrays without copies.
        self._N0 = np.asfortranarray(np.hstack([self._Bt, self._At]))
        self._N = np.asfortranarray(np.hstack([self._N0, np.zeros((n1, D))]))
        self._di = _double_integrator_step(A, B)  # (h, dt) when (A, B) is a double integrator, else None
        self._C: np.ndarray | None = None  # numpy backward pass buffer, allocated on first use
        self._Apow: np.ndarray | None = None  # powers of A for the batch solver
        self._R_key: object = None

    # -- recursive ------------------------------------------------------------------------------

    def _set_R(self, R: np.ndarray) -> None:
        if self._C is None:
            # C_t = [[R_t, 0, I], [0, Q~_t, 0]] for t = 0..T-2, each C[t] Fortran-contiguous.
            D, n1 = self.D, self.d + 1
            self._C = np.zeros((self.T - 1, D + n1 + D, D + n1)).transpose(0, 2, 1)
            self._C[:, :D, D + n1:] = np.eye(D)
        key = R if R.strides[0] == 0 else None
        if key is not None and self._R_key is not None and np.array_equal(key[0], self._R_key):
            return
        self._C[:, :self.D, :self.D] = R
        self._R_key = R[0].copy() if key is not None else None

    def backward(self, Qs: np.ndarray, q: np.ndarray, c: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Backward Riccati pass on fused targets.

        Args:
            Qs: ``(T, d, d)`` fused precisions ``Q_t``; ``q``: ``(T, d)`` ``sum_j Q_t^(j) mu_t^(j)``;
            ``c``: ``(T,)`` constants; ``R``: ``(T-1, D, D)`` (checked, see ``_as_control_precision``).

        Returns:
            ``X (T-1, D, d+1) = [K_t, -k_t]`` and ``H_inv (T-1, D, D)``.
        """
        if self.backend == "numba":
            if self._di is not None:
                X, H_inv, failed = _nb_backward_di(self._di[0], self._di[1], np.ascontiguousarray(Qs),
                                                   np.ascontiguousarray(q), np.ascontiguousarray(R))
            else:
                X, H_inv, failed = _nb_backward(self.A, self.B, np.ascontiguousarray(Qs), np.ascontiguousarray(q),
                                                np.ascontiguousarray(R))
            if failed >= 0:
                raise NotPositiveDefiniteError(
                    f"R + B^T P B is not positive definite at step {failed}; check R (must be PD) and the scale of Q"
                )
            return X, H_inv
        return self._backward_numpy(Qs, q, c, R)

    def _backward_numpy(self, Qs, q, c, R):
        T, d, D = self.T, self.d, self.D
        n1 = d + 1
        self._set_R(R)
        C = self._C
        C[:, D:D + d, D:D + d] = Qs[:-1]
        C[:, D:D + d, D + d] = -q[:-1]
        C[:, D + d, D:D + d] = -q[:-1]
        C[:, D + d, D + d] = c[:-1]
        P = np.empty((n1, n1), order="F")
        P[:d, :d] = Qs[-1]
        P[:d, d] = -q[-1]
        P[d, :d] = -q[-1]
        P[d, d] = c[-1]
        N, N0 = self._N, self._N0
        dgemm, dsymm, dposv = blas.dgemm, blas.dsymm, lapack.dposv
        uu, us, su, ss = slice(0, D), slice(D, None), slice(None, D), slice(D, D + n1)
        xs = []
        for t in range(T - 2, -1, -1):
            # G = N~^T P_{t+1} [N~ | 0] + C_t: [[H_t, B~^T P A~, I], [A~^T P B~, A~^T P A~ + Q~_t, 0]].
            # dsymm reads only P's upper triangle: rounding asymmetry cannot build up over the steps.
            G = dgemm(1.0, N0, dsymm(1.0, P, N), 1.0, C[t], trans_a=1)
            _, x, info = dposv(G[uu, uu], G[uu, us])
            if info != 0:
                raise NotPositiveDefiniteError(
                    f"R + B^T P B is not positive definite at step {t} (info {info}); "
                    "check R (must be PD) and the scale of Q"
                )
            xs.append(x)
            if t:
                P = dgemm(-1.0, G[us, su], x[:, :n1], 1.0, G[us, ss])
        X = np.array(xs[::-1])
        return X[:, :, :n1], X[:, :, n1:]

    def forward(self, X: np.ndarray, H_inv: np.ndarray, zeta1: np.ndarray):
        """Closed-loop forward pass: means and per-step marginal covariances (see module docstring).

        Returns ``u (T-1, D)``, ``zeta (T, d)``, ``Sigma_u (T-1, D, D)``, ``Sigma_zeta (T, d, d)``.
        """
        if self.backend == "numba" and self._di is not None:
            return _nb_forward_di(self._di[0], self._di[1], np.ascontiguousarray(X), np.ascontiguousarray(H_inv),
                                  np.ascontiguousarray(zeta1))
        if self.backend == "numba":
            return _nb_forward(self.A, self.B, np.ascontiguousarray(X), np.ascontiguousarray(H_inv),
                               np.ascontiguousarray(zeta1))
        return self._forward_numpy(X, H_inv, zeta1)

    def _forward_numpy(self, X, H_inv, zeta1):
        T, d, D = self.T, self.d, self.D
        n = T - 1
        n1 = d + 1
        # Closed loop on z = [zeta; 1]: F~_t = A~ - B~ X_t = [[A - B K_t, B k_t], [0, 1]], innovation
        # W_t = B H_t^{-1} B^T. One step maps M_t = [Sigma~_t | z_t] ((d+1, d+2), Sigma~ = Sigma
        # padded with a zero row and column) to M_{t+1} = (F~_t M_t) E_t + [W~_t | 0] with
        # E_t = blockdiag(F~_t^T, 1): two BLAS calls per step for mean and covariance together.
        # Every per-step matrix is stored Fortran-contiguous (as the transpose of a C array).
        BX = (self._Bt @ X.transpose(1, 0, 2).reshape(D, n * n1)).reshape(n1, n, n1).transpose(1, 0, 2)
        Et = np.zeros((n, d + 2, d + 2))  # E_t^T = blockdiag(F~_t, 1)
        np.subtract(self._At, BX, out=Et[:, :n1, :n1])
        Et[:, n1, n1] = 1.0
        Ft = np.ascontiguousarray(np.swapaxes(Et[:, :n1, :n1], -1, -2))  # F~_t^T
        HB = (H_inv.reshape(n * D, D) @ self.B.T).reshape(n, D, d)
        Wt = np.zeros((n, d + 2, n1))  # [W~_t | 0]^T
        Wt[:, :d, :d] = (self.B @ HB.transpose(1, 0, 2).reshape(D, n * d)).reshape(d, n, d).transpose(1, 2, 0)
        E, F, Wx = Et.transpose(0, 2, 1), Ft.transpose(0, 2, 1), Wt.transpose(0, 2, 1)
        M = np.zeros((n1, d + 2), order="F")
        M[:d, n1] = zeta1
        M[d, n1] = 1.0
        Ms = [M]
        dgemm = blas.dgemm
        for t in range(n):
            M = dgemm(1.0, dgemm(1.0, F[t], M), E[t], 1.0, Wx[t])
            Ms.append(M)
        Ms = np.array(Ms)
        zeta = Ms[:, :d, n1]
        Sigma_zeta = Ms[:, :d, :d]
        K = X[:, :, :d]
        u = -(K @ zeta[:-1, :, None])[..., 0] - X[:, :, d]
        Sigma_u = K @ Sigma_zeta[:-1] @ np.swapaxes(K, -1, -2)
        Sigma_u += H_inv
        return u, zeta, Sigma_u, Sigma_zeta

    def _full_from_chain(self, X: np.ndarray, H_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lifted covariances from the chain ``du = M e``, ``dzeta = N e`` (``O(T^2)`` memory)."""
        T, d, D = self.T, self.d, self.D
        n = (T - 1) * D
        K = X[:, :, :d]
        Mu = np.zeros((T - 1, D, n))
        Mz = np.zeros((T, d, n))
        for t in range(T - 1):
            Mu[t] = -K[t] @ Mz[t]
            Mu[t, :, t * D:(t + 1) * D] += np.eye(D)
            Mz[t + 1] = self.A @ Mz[t] + self.B @ Mu[t]
        Mu = Mu.reshape(n, n)
        Mz = Mz.reshape(T * d, n)
        L = np.linalg.cholesky(H_inv)
        Lb = np.zeros((T - 1, D, T - 1, D))
        Lb[np.arange(T - 1), :, np.arange(T - 1), :] = L
        Lb = Lb.reshape(n, n)
        Ru, Rz = Mu @ Lb, Mz @ Lb
        return Ru @ Ru.T, Rz @ Rz.T

    # -- batch ----------------------------------------------------------------------------------

    def _batch(self, Qs, q, R, zeta1, full: bool):
        T, d, D = self.T, self.d, self.D
        A, B = self.A, self.B
        n = (T - 1) * D
        if self._Apow is None:
            self._Apow = matrix_powers(A, T)  # A^0 .. A^{T-1}, kept for the next solve
        Apow = self._Apow
        Pw = Apow[:-1] @ B  # A^k B, k = 0..T-2
        # W_t = sum_{s >= t} (A^T)^{s-t} Q_s A^{s-t};  w_t = sum_{s >= t} (A^T)^{s-t} (q_s - Q_s A^s zeta_0).
        free = Apow @ zeta1
        r = q - (Qs @ free[:, :, None])[..., 0]
        W = np.empty_like(Qs)
        w = np.empty_like(q)
        W[-1], w[-1] = Qs[-1], r[-1]
        for t in range(T - 2, 0, -1):
            W[t] = Qs[t] + A.T @ W[t + 1] @ A
            w[t] = r[t] + A.T @ w[t + 1]
        Cb = W[1:] @ B  # C_r = W_{r+1} B, (T-1, d, D)
        # H = S_u^T Q_s S_u + R_s by diagonals: block (r, r + k) = (A^k B)^T C_{r+k}.
        H4 = np.zeros((T - 1, D, T - 1, D))
        idx = np.arange(T - 1)
        for k in range(T - 1):
            blocks = Pw[k].T @ Cb[k:]
            H4[idx[: T - 1 - k], :, idx[k:], :] = blocks
            if k:
                H4[idx[k:], :, idx[: T - 1 - k], :] = np.swapaxes(blocks, -1, -2)
        H4[idx, :, idx, :] += R
        H = H4.reshape(n, n)
        rhs = (B.T @ w[1:, :, None]).reshape(n)  # S_u^T Q_s (mu_s - S_zeta zeta_0)
        # Reversed Cholesky H = U U^T (U upper): the tails H[t:, t:] = U[t:, t:] U[t:, t:]^T.
        try:
            U = np.linalg.cholesky(np.ascontiguousarray(H[::-1, ::-1]))[::-1, ::-1]
        except np.linalg.LinAlgError:
            raise NotPositiveDefiniteError("S_u^T Q_s S_u + R_s is not positive definite") from None
        Z = solve_triangular(U, np.eye(n), lower=False)  # U^{-1}, upper
        u = (Z.T @ (Z @ rhs)).reshape(T - 1, D)
        Sigma_u_full = Z.T @ Z
        S4 = Sigma_u_full.reshape(T - 1, D, T - 1, D)
        Sigma_u = S4[idx, :, idx, :].copy()
        Zb = Z.reshape(T - 1, D, T - 1, D)
        Ztt = Zb[idx, :, idx, :]  # U_tt^{-1}
        H_inv = np.swapaxes(Ztt, -1, -2) @ Ztt
        # Gains: K_t = Z_tt^T sum_{r >= t} Z[t, r] C_r^T A^{r+1-t} (first block row of the tail solve).
        gains = np.empty((T - 1, D, d))
        CbT = np.swapaxes(Cb, -1, -2)
        for t in range(T - 1):
            E = (CbT[t:] @ Apow[1:T - t]).reshape(-1, d)
            gains[t] = Ztt[t].T @ (Z[t * D:(t + 1) * D, t * D:] @ E)
        # Means and per-step state marginals by the state equation (3), using Cov(zeta_t, u_t).
        zeta = np.empty((T, d))
        zeta[0] = zeta1
        Sigma_zeta = np.zeros((T, d, d))
        Prow = Pw[::-1].transpose(1, 0, 2).reshape(d, n)  # [A^{T-2} B, .., B]
        AB = np.hstack([A, B])
        J = np.empty((d + D, d + D))
        for t in range(T - 1):
            zeta[t + 1] = A @ zeta[t] + B @ u[t]
            X_t = Prow[:, n - t * D:] @ S4[:t, :, t, :].reshape(t * D, D) if t else np.zeros((d, D))
            J[:d, :d] = Sigma_zeta[t]
            J[:d, d:] = X_t
            J[d:, :d] = X_t.T
            J[d:, d:] = Sigma_u[t]
            Sigma_zeta[t + 1] = AB @ J @ AB.T
        Sigma_zeta_full = None
        if full:
            _, S_u = lifted(A, B, T)
            Sigma_zeta_full = S_u @ Sigma_u_full @ S_u.T
        return u, zeta, Sigma_u, Sigma_zeta, gains, H_inv, (Sigma_u_full if full else None), Sigma_zeta_full

    # -- entry point ----------------------------------------------------------------------------

    def solve(self, mu, Q, R, zeta1, method: str = "recursive", full_covariance: bool = False,
              check_inputs: bool = True) -> LQTPlan:
        """Solve the multi-frame LQT (see :func:`solve_lqt`)."""
        if method not in _METHODS:
            raise InputError(f"method: expected one of {_METHODS}, got {method!r}")
        Qs, q, c = fuse_frames(mu, Q, self.d, check=check_inputs, backend=self.backend)
        if Qs.shape[0] != self.T:
            raise InputError(f"mu: horizon T = {Qs.shape[0]} does not match the solver's T = {self.T}")
        Rt = _as_control_precision(R, self.D, self.T)
        zeta1 = _as_state(zeta1, self.d)
        return self.solve_fused(Qs, q, c, Rt, zeta1, method, full_covariance)

    def solve_fused(self, Qs, q, c, R, zeta1, method: str = "recursive", full_covariance: bool = False) -> LQTPlan:
        """Solve from already fused and checked targets (``fuse_frames``) and ``R (T-1, D, D)``."""
        if method == "batch":
            u, zeta, Sigma_u, Sigma_zeta, gains, H_inv, Su_full, Sz_full = self._batch(Qs, q, R, zeta1, full_covariance)
        else:
            X, H_inv = self.backward(Qs, q, c, R)
            u, zeta, Sigma_u, Sigma_zeta = self.forward(X, H_inv, zeta1)
            gains = X[:, :, : self.d]
            Su_full = Sz_full = None
            if full_covariance:
                Su_full, Sz_full = self._full_from_chain(X, H_inv)
        return LQTPlan(u=u, zeta=zeta, Sigma_u=Sigma_u, Sigma_zeta=Sigma_zeta, gains=gains,
                       innovation_cov=H_inv, A=self.A, B=self.B, method=method,
                       Sigma_u_full=Su_full, Sigma_zeta_full=Sz_full)


def solve_lqt(mu, Q, R, zeta1, A, B, method: str = "recursive", full_covariance: bool = False,
              check_inputs: bool = True, backend: str = "auto") -> LQTPlan:
    """Multi-frame LQT of Section III as distributions over controls and states.

    Args:
        mu: per-frame world targets ``(P, T, d)`` or ``(T, d)`` (state units: [m], [m/s]).
        Q: per-frame world precisions ``(P, T, d, d)`` or ``(T, d, d)``; each symmetric PSD
            (a frame may leave directions free); ``R_t + B^T P_{t+1} B`` must be PD.
        R: control precision: a positive scalar ``r`` (``R = r I``), ``(D, D)`` or ``(T-1, D, D)``
            [1/(m/s^2)^2].
        zeta1: initial state ``(d,)``, fixed (its tracking term is a constant).
        A, B: discrete system ``(d, d)``, ``(d, D)``, e.g. :func:`~teleassist.control.lifted.double_integrator`.
        method: ``"recursive"`` (Riccati + closed-loop scan, ``O(T)``) or ``"batch"`` (lifted
            Cholesky, ``O((T D)^3)``).
        full_covariance: also return the lifted ``Sigma_u_full`` and ``Sigma_zeta_full``.
        check_inputs: validate symmetry/PSD of every ``Q_t^(j)`` (skip only for checked inputs).
        backend: ``"auto"`` (numba's compiled loops when installed, else numpy), ``"numpy"`` or
            ``"numba"``; same numbers either way (to rounding).

    Returns:
        An :class:`LQTPlan`.
    """
    A, B = _check_system(A, B)
    mu_arr = np.asarray(mu)
    if mu_arr.ndim not in (2, 3):
        raise InputError(f"mu: expected targets of shape (P, T, d) or (T, d), got shape {mu_arr.shape}")
    T = mu_arr.shape[-2]
    if T < 2:
        raise InputError(f"mu: the horizon needs at least T = 2 steps, got T = {T}")
    return MultiFrameLQT(A, B, T, backend=backend).solve(mu, Q, R, zeta1, method=method,
                                                         full_covariance=full_covariance, check_inputs=check_inputs)
