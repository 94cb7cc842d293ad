"""Compiled (numba) kernels of the QP inverse-dynamics step: the same math as the numpy path of
:meth:`teleassist.robot.qpid.QPInverseDynamics.step`, in two calls instead of ~50 numpy calls.

``assemble`` builds the weighted hand rows J̃, b̃, the damped null-space projector, the QP cost
(P, c) and the bounds (lb, ub, lo, hi); ``check_and_clip`` computes τ = M q̈ + h, its bound
violations and the clipped torque. Both write into preallocated arrays. The numpy path stays the
reference (tests compare the two) and the fallback when numba is not importable.
"""

from __future__ import annotations

import math

import numpy as np

try:
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a declared dependency
    HAVE_NUMBA = False

    def njit(*args, **kwargs):
        def wrap(f):
            return f

        return wrap


@njit(cache=True)
def assemble(
    J, Jdqd, n_hands, hand_index, hand_rows, sqrt_w_lin_hand, sqrt_w_ang_hand, sw_lin, sw_ang, a_cmd,
    q, v, q_default, kp, kd, w_p, lambda2, lambda_max2, sigma0, sigma, refresh_sigma, p_diag,
    bounds_const, alpha4, beta4, tau_max, h,
    Jw, bw, A, X, qdd_p, P, c, lb, ub, lo, hi,
):  # pragma: no cover - compiled; exercised through QPInverseDynamics
    """Fill J̃ (m,nv), b̃, P, c, lb, ub, lo, hi; return (m, σ_min used, ok)."""
    nv = q.shape[0]
    # hand rows: J̃ = W½ J, b̃ = W½ (ẍ_des − J̇q̇)
    m = 0
    for s in range(n_hands):
        i = hand_index[s]
        for k in range(hand_rows[s]):
            w = sw_lin * sqrt_w_lin_hand[s, k] if k < 3 else sw_ang * sqrt_w_ang_hand[s]
            for j in range(nv):
                Jw[m, j] = w * J[i, k, j]
            bw[m] = w * (a_cmd[s, k] - Jdqd[i, k])
            m += 1
    for j in range(nv):
        qdd_p[j] = kp * (q_default[j] - q[j]) - kd * v[j]
    for a in range(nv):
        for b in range(nv):
            P[a, b] = 0.0
        P[a, a] = p_diag
        c[a] = -w_p * qdd_p[a]
    ok = True
    if m > 0:
        for a in range(m):
            for b in range(a + 1):
                acc = 0.0
                for j in range(nv):
                    acc += Jw[a, j] * Jw[b, j]
                A[a, b] = acc
                A[b, a] = acc
        if refresh_sigma and sigma0 > 0.0:
            sigma = math.sqrt(max(np.linalg.eigvalsh(A[:m, :m])[0], 0.0))
        lam2 = lambda2
        if sigma0 > 0.0 and sigma < sigma0:
            lam2 += lambda_max2 * (1.0 - (sigma / sigma0) ** 2)
        for a in range(m):
            A[a, a] += lam2
        # Cholesky A = L Lᵀ in place (lower triangle)
        for b in range(m):
            acc = A[b, b]
            for k in range(b):
                acc -= A[b, k] * A[b, k]
            if not acc > 0.0:
                ok = False
                break
            d = math.sqrt(acc)
            A[b, b] = d
            for a in range(b + 1, m):
                acc = A[a, b]
                for k in range(b):
                    acc -= A[a, k] * A[b, k]
                A[a, b] = acc / d
        if ok:
            # X = (J̃J̃ᵀ + λ²I)⁻¹ J̃, column by column
            for j in range(nv):
                for a in range(m):
                    acc = Jw[a, j]
                    for k in range(a):
                        acc -= A[a, k] * X[k, j]
                    X[a, j] = acc / A[a, a]
                for a in range(m - 1, -1, -1):
                    acc = X[a, j]
                    for k in range(a + 1, m):
                        acc -= A[k, a] * X[k, j]
                    X[a, j] = acc / A[a, a]
            # c = J̃ᵀ (w_p X q̈_p − b̃) − w_p q̈_p ;  P = J̃ᵀ (J̃ − w_p X) + (w_p + ε) I
            for a in range(m):
                acc = 0.0
                for j in range(nv):
                    acc += X[a, j] * qdd_p[j]
                r = w_p * acc - bw[a]
                for j in range(nv):
                    c[j] += Jw[a, j] * r
            for a in range(nv):
                for b in range(nv):
                    acc = 0.0
                    for k in range(m):
                        acc += Jw[k, a] * (Jw[k, b] - w_p * X[k, b])
                    P[a, b] += acc
    # bounds: C − α q − β q̇ (position upper/lower, velocity upper/lower); torque rows
    for j in range(nv):
        pu = bounds_const[0, j] - alpha4[0] * q[j] - beta4[0] * v[j]
        pl = bounds_const[1, j] - alpha4[1] * q[j] - beta4[1] * v[j]
        vu = bounds_const[2, j] - alpha4[2] * q[j] - beta4[2] * v[j]
        vl = bounds_const[3, j] - alpha4[3] * q[j] - beta4[3] * v[j]
        u = min(pu, vu)
        lo_b = max(pl, vl)
        if lo_b > u:  # contradictory (state far outside its limits): freeze at the midpoint
            mid = 0.5 * (lo_b + u)
            lo_b = mid
            u = mid
        lb[j] = lo_b
        ub[j] = u
        lo[j] = -tau_max[j] - h[j]
        hi[j] = tau_max[j] - h[j]
    return m, sigma, ok


@njit(cache=True)
def check_and_clip(M, x, h, tau_max, lb, ub, tau):  # pragma: no cover - compiled
    """τ = M x + h into ``tau`` (then clipped to ±tau_max); return (finite, torque violation before
    the clip [N·m], acceleration-bound violation [rad/s²])."""
    nv = x.shape[0]
    finite = True
    violation = 0.0
    accel_violation = 0.0
    for a in range(nv):
        acc = h[a]
        for b in range(nv):
            acc += M[a, b] * x[b]
        if not (math.isfinite(acc) and math.isfinite(x[a])):
            finite = False
        tau[a] = acc
        violation = max(violation, abs(acc) - tau_max[a])
        accel_violation = max(accel_violation, lb[a] - x[a], x[a] - ub[a])
        tau[a] = min(max(acc, -tau_max[a]), tau_max[a])
    return finite, violation, accel_violation
