"""The 1 kHz tick's compiled kernels (numba), each with its numpy path's floating-point operations.

``plan_command(...)``: the tick's reading of the newest plan (:meth:`teleassist.assistant.tick.Assistant.plan_command`
and its ``_replan_average``) in one call. For a plan read at step ``k`` and fraction ``a`` of it
(``_plan_at``): the reference ``ζ̂ = (1 − a) ζ_k + a ζ_{k+1}`` [m, m/s], the feedforward
``û = (1 − a) û_{k−1} + a û_k`` [m/s²] and ``Σ̂_u`` likewise [(m/s²)²] (step 0's own for k = 0); during a
cross-fade of weight β the blends ``β x + (1 − β) x_0`` with the previous plan's reference (read the
same way, plus its offset) and the command the fade starts from; the run's start fade
``(tick / start_fade_ticks) û``; then the moving average over the last ``replan_every`` ticks: the
tick's û and Σ̂_u written into the ring buffers at slot ``j`` and each summed over the ring in slot
order, divided by n, which is what ``np.add.reduce(ring, 0) / n`` computes (its reduction over the
first axis of a C-contiguous array adds the slots one after the other into the first, element by
element). It replaces ~25 numpy calls and their temporaries (~40 → ~20 µs of thread CPU in the
replay, most of the rest numba's dispatch of its 18 arguments).

``command_filter(...)``: one tick of :class:`teleassist.assistant.operator_input.OperatorReader`'s
command filter (two first-order stages over [p; v]), in place of its concatenate, two stage updates
and two copies.

Every product and sum is one rounded IEEE operation in the numpy path's order;
``tests/test_fast_paths.py`` compares each kernel with its numpy path bit for bit and finds no fused
multiply-add in their machine code. The callers pass float64 C-contiguous arrays only (the numpy
path otherwise); the kernels check the shapes and write nothing when they do not fit (their first
result False).
"""

from __future__ import annotations

import math

import numpy as np

from .._numba import HAVE_NUMBA, njit

__all__ = ["HAVE_KERNEL", "HAVE_Z2_KERNEL", "NO_MATRIX", "NO_PLAN", "NO_VECTOR", "command_filter", "plan_command", "warm_up"]

HAVE_KERNEL = HAVE_NUMBA


#: placeholders for the arguments of a call without a cross-fade (never read): NO_PLAN for the previous
#: plan's ζ̂, read-only as a plan's arrays are, so that the calls with and without a cross-fade have one
#: compiled signature
NO_VECTOR = np.empty(0)
NO_MATRIX = np.empty((0, 0))
NO_PLAN = np.empty((0, 0))
NO_PLAN.flags.writeable = False


@njit(cache=True, nogil=True)
def _unfit():  # pragma: no cover - compiled
    return False, np.empty(0), np.empty(0), np.empty((0, 0)), np.empty(0), np.empty((0, 0))


@njit(cache=True, nogil=True)
def plan_command(Z, U, S, k, a, fade, PZ, pk, pa, dz0, uf0, S0, beta, scaled, scale, ring_u, ring_S, j):  # pragma: no cover - compiled
    """(fits, ζ̂, û, Σ̂_u as commanded before the start fade, û averaged, Σ̂_u averaged): ``fits``
    False (and empty arrays, nothing written) when the shapes do not fit; else new arrays.

    ``Z`` (T, 2D), ``U`` (T−1, D), ``S`` (T−1, D, D): the plan's ζ̂, û, Σ̂_u; ``k``, ``a``: its step
    and the fraction into it. ``fade``: cross-fade with weight ``beta`` from the previous plan's
    ``PZ`` read at ``pk``, ``pa`` plus ``dz0`` (2D,), and ``uf0`` (D,), ``S0`` (D, D). ``scaled``:
    multiply û by ``scale`` (the start fade). ``ring_u`` (n, D), ``ring_S`` (n, D, D): the moving
    average's buffers, slot ``j`` written."""
    D = U.shape[1]
    T = Z.shape[0]
    n = ring_u.shape[0]
    if (Z.shape[1] != 2 * D or S.shape[0] != U.shape[0] or S.shape[1] != D or S.shape[2] != D
            or not (0 <= k < U.shape[0]) or k >= T or ring_S.shape[0] != n or ring_u.shape[1] != D
            or ring_S.shape[1] != D or ring_S.shape[2] != D or not (0 <= j < n)):
        return _unfit()
    if fade and (PZ.shape[1] != 2 * D or not (0 <= pk < PZ.shape[0]) or dz0.shape[0] != 2 * D
                 or uf0.shape[0] != D or S0.shape[0] != D or S0.shape[1] != D):
        return _unfit()
    zr = np.empty(2 * D)
    uc = np.empty(D)
    Sc = np.empty((D, D))
    b = 1 - a
    k1 = min(k + 1, T - 1)
    for i in range(2 * D):
        zr[i] = b * Z[k, i] + a * Z[k1, i]
    if k == 0:
        for i in range(D):
            uc[i] = U[0, i]
            for m in range(D):
                Sc[i, m] = S[0, i, m]
    else:
        for i in range(D):
            uc[i] = b * U[k - 1, i] + a * U[k, i]
            for m in range(D):
                Sc[i, m] = b * S[k - 1, i, m] + a * S[k, i, m]
    if fade:
        pb = 1 - pa
        pk1 = min(pk + 1, PZ.shape[0] - 1)
        c = 1 - beta
        for i in range(2 * D):
            zr0 = (pb * PZ[pk, i] + pa * PZ[pk1, i]) + dz0[i]
            zr[i] = beta * zr[i] + c * zr0
        for i in range(D):
            uc[i] = beta * uc[i] + c * uf0[i]
            for m in range(D):
                Sc[i, m] = beta * Sc[i, m] + c * S0[i, m]
    for i in range(D):
        ring_u[j, i] = scale * uc[i] if scaled else uc[i]
        for m in range(D):
            ring_S[j, i, m] = Sc[i, m]
    ua = np.empty(D)
    Sa = np.empty((D, D))
    for i in range(D):
        s = ring_u[0, i]
        for r in range(1, n):
            s = s + ring_u[r, i]
        ua[i] = s / n
        for m in range(D):
            s = ring_S[0, i, m]
            for r in range(1, n):
                s = s + ring_S[r, i, m]
            Sa[i, m] = s / n
    return True, zr, uc, Sc, ua, Sa


@njit(cache=True, nogil=True)
def command_filter(p, v, stages, alpha):  # pragma: no cover - compiled
    """(fits, p_f, v_f): the command filter's two stages ``stages`` (2, 2D) advanced in place by one
    tick towards z = [p; v] (D,) each, ``s_0 += α (z − s_0)``, then ``s_1 += α (s_0 − s_1)`` with the
    new s_0 (``alpha`` = α, each stage's gain per tick), and the second stage's p and v as new
    arrays; ``fits`` False (nothing written, empty arrays) when the shapes do not fit."""
    D = p.shape[0]
    if v.shape[0] != D or stages.shape[0] != 2 or stages.shape[1] != 2 * D:
        return False, np.empty(0), np.empty(0)
    for i in range(2 * D):
        z = p[i] if i < D else v[i - D]
        s0 = stages[0, i] + alpha * (z - stages[0, i])
        stages[0, i] = s0
        stages[1, i] = stages[1, i] + alpha * (s0 - stages[1, i])
    pf = np.empty(D)
    vf = np.empty(D)
    for i in range(D):
        pf[i] = stages[1, i]
        vf[i] = stages[1, D + i]
    return True, pf, vf


HAVE_Z2_KERNEL = False
if HAVE_NUMBA:
    from ..robot import _kernels as _robot_kernels

    HAVE_Z2_KERNEL = _robot_kernels.HAVE_NUMPY_BLAS

if HAVE_Z2_KERNEL:
    _numpy_solve = _robot_kernels.numpy_solve

    @njit(cache=True, nogil=True)
    def position_z2(x_op, cov_op, means, covs):  # pragma: no cover - compiled
        """(fits, z²) of :meth:`teleassist.assistant.intent.Disagreement.position_z2` for the candidates'
        rows ``means`` (K, D) and ``covs`` (K, D, D) (already selected), with its numpy lines' operations:
        per component the difference and S = Σ_k + Σ_op elementwise, S⁻¹ diff by the dgesv call of
        np.linalg.solve's gufunc (numpy's OpenBLAS, :func:`teleassist.robot._kernels.numpy_solve`), the
        product diffᵀ S⁻¹ diff summed as ``np.einsum("ki,ki->k", ·, ·)``'s contiguous kernel sums for
        D < 8 (two lanes of even and odd i, each ``d_i y_i + lane`` in order, then lane 0 + lane 1, then
        0 + that), the smallest (NaN if any is), / D, and 0 when not finite. ``fits`` False (z² 0) for
        D ≥ 8 (einsum's unrolled loop sums otherwise) or a singular S: the caller takes the numpy path."""
        K, D = means.shape
        if D >= 8 or x_op.shape[0] != D or cov_op.shape[0] != D or cov_op.shape[1] != D or covs.shape[0] != K:
            return False, 0.0
        diff, y = np.empty(D), np.empty(D)
        S, A_f = np.empty((D, D)), np.empty((D, D))
        ipiv, ints = np.empty(D, dtype=np.int64), np.empty(4, dtype=np.int64)
        best, nan = np.inf, False
        for k in range(K):
            for i in range(D):
                diff[i] = x_op[i] - means[k, i]
                for j in range(D):
                    S[i, j] = covs[k, i, j] + cov_op[i, j]
            if _numpy_solve(S, diff, A_f, y, ipiv, ints) != 0:
                return False, 0.0
            lane0, lane1 = 0.0, 0.0
            for i in range(D):
                if i % 2 == 0:
                    lane0 = diff[i] * y[i] + lane0
                else:
                    lane1 = diff[i] * y[i] + lane1
            m2 = 0.0 + (lane0 + lane1)
            if m2 != m2:
                nan = True
            elif m2 < best:
                best = m2
        if K == 0:
            return False, 0.0
        z2 = (np.nan if nan else best) / D
        return True, z2 if math.isfinite(z2) else 0.0


def warm_up(D: int) -> None:
    """Load both kernels (numba's cache, or a compile when there is none) for the argument types of
    the tick's calls with D = 3H rows (a plan's arrays read-only, with and without a cross-fade), on
    throw-away arrays: at the assistant's construction, not in its first ticks."""
    if not HAVE_KERNEL:
        return
    Z, U, S = np.zeros((3, 2 * D)), np.zeros((2, D)), np.zeros((2, D, D))
    for x in (Z, U, S):
        x.flags.writeable = False
    ring_u, ring_S = np.zeros((2, D)), np.zeros((2, D, D))
    plan_command(Z, U, S, 1, 0.5, False, NO_PLAN, 0, 0.0, NO_VECTOR, NO_VECTOR, NO_MATRIX, 1.0, False, 1.0, ring_u, ring_S, 0)
    plan_command(Z, U, S, 1, 0.5, True, Z, 0, 0.0, np.zeros(2 * D), np.zeros(D), np.zeros((D, D)), 0.5, True, 0.5, ring_u, ring_S, 1)
    command_filter(np.zeros(D), np.zeros(D), np.zeros((2, 2 * D)), 0.5)
    if HAVE_Z2_KERNEL:  # the disagreement's z² (its caller passes float64 C-contiguous arrays only)
        position_z2(np.zeros(D), np.eye(D), np.zeros((1, D)), np.eye(D)[None].copy())
