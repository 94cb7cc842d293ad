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

from .._numba import HAVE_NUMBA, njit  # numba or its stand-in (TELEASSIST_NUMBA=0: off)

if HAVE_NUMBA:
    # scipy's LAPACK (scipy.linalg.cython_lapack: the very functions scipy.linalg.lapack's f2py
    # wrappers call) under symbols of their own, so that compiled kernels can call them and still be
    # cached (numba resolves an external symbol by name when it loads a cached kernel)
    import llvmlite.binding as _llvm
    from numba import types as _nbt
    from numba.core.extending import get_cython_function_address as _cython_address

    for _name in ("dpotrf", "dtrtrs"):
        _llvm.add_symbol(f"teleassist_{_name}", _cython_address("scipy.linalg.cython_lapack", _name))
    _vp = _nbt.voidptr
    HAVE_NUMPY_BLAS = False
    try:  # numpy's own OpenBLAS (matmul's cblas_dgemv, dot's cblas_ddot), found through threadpoolctl
        import ctypes as _ctypes
        import os as _os

        from threadpoolctl import threadpool_info as _threadpool_info

        _numpy_libs = _os.path.join(_os.path.dirname(_os.path.dirname(np.__file__)), "numpy.libs")
        _paths = [i["filepath"] for i in _threadpool_info()
                  if i.get("internal_api") == "openblas" and _os.path.dirname(i.get("filepath", "")) == _numpy_libs]
        if len(_paths) == 1:
            _lib = _ctypes.CDLL(_paths[0])
            for _name, _symbol in (("dgemv", "scipy_cblas_dgemv64_"), ("ddot", "scipy_cblas_ddot64_"), ("dsyrk", "scipy_cblas_dsyrk64_"),
                                   ("dgemm", "scipy_cblas_dgemm64_"), ("dgesv", "scipy_dgesv_64_")):
                _llvm.add_symbol(f"teleassist_numpy_{_name}", _ctypes.cast(getattr(_lib, _symbol), _ctypes.c_void_p).value)
            HAVE_NUMPY_BLAS = True
    except (ImportError, OSError, AttributeError):  # pragma: no cover - another numpy build: the numpy path
        pass
    _i32, _i64, _f8 = _nbt.int32, _nbt.int64, _nbt.float64
    # cblas_dgemv(order, trans, m, n, alpha, a, lda, x, incx, beta, y, incy), cblas_ddot(n, x, incx, y, incy) (ILP64)
    _numpy_dgemv = _nbt.ExternalFunction("teleassist_numpy_dgemv", _nbt.void(_i32, _i32, _i64, _i64, _f8, _vp, _i64, _vp, _i64, _f8, _vp, _i64))
    _numpy_ddot = _nbt.ExternalFunction("teleassist_numpy_ddot", _f8(_i64, _vp, _i64, _vp, _i64))
    # cblas_dsyrk(order, uplo, trans, n, k, alpha, a, lda, beta, c, ldc)
    _numpy_dsyrk = _nbt.ExternalFunction("teleassist_numpy_dsyrk", _nbt.void(_i32, _i32, _i32, _i64, _i64, _f8, _vp, _i64, _f8, _vp, _i64))
    # cblas_dgemm(order, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)
    _numpy_dgemm = _nbt.ExternalFunction(
        "teleassist_numpy_dgemm", _nbt.void(_i32, _i32, _i32, _i64, _i64, _i64, _f8, _vp, _i64, _vp, _i64, _f8, _vp, _i64))
    # LAPACK dgesv(n, nrhs, a, lda, ipiv, b, ldb, info) of numpy's OpenBLAS (ILP64: 64-bit integers), what
    # np.linalg.solve's gufunc calls
    _numpy_dgesv = _nbt.ExternalFunction("teleassist_numpy_dgesv", _nbt.void(_vp, _vp, _vp, _vp, _vp, _vp, _vp, _vp))
    _lapack_dpotrf = _nbt.ExternalFunction("teleassist_dpotrf", _nbt.void(_vp, _vp, _vp, _vp, _vp))  # uplo, n, a, lda, info
    _lapack_dtrtrs = _nbt.ExternalFunction(  # uplo, trans, diag, n, nrhs, a, lda, b, ldb, info
        "teleassist_dtrtrs", _nbt.void(_vp, _vp, _vp, _vp, _vp, _vp, _vp, _vp, _vp, _vp))


@njit(cache=True, nogil=True)
def assemble(
    J, Jdqd, n_hands, hand_index, hand_rows, sqrt_w_lin_hand, sqrt_w_ang_hand, sw_lin, sw_ang, a_cmd,
    q, v, q_default, kp, kd, w_p, lambda2, lambda_max2, sigma0, sigma, refresh_sigma, p_diag,
    bounds_const, alpha4, beta4, tau_max, h,
    Jw, bw, A, qdd_p, P, c, lb, ub, lo, hi,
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
        _gram(Jw, m, A)
        if refresh_sigma and sigma0 > 0.0:
            sigma = math.sqrt(max(np.linalg.eigvalsh(A[:m, :m])[0], 0.0))
        lam2 = lambda2
        if sigma0 > 0.0 and sigma < sigma0:
            lam2 += lambda_max2 * (1.0 - (sigma / sigma0) ** 2)
        for a in range(m):
            A[a, a] += lam2
        ok = _task_and_posture(A[:m, :m], Jw[:m], Jw, bw, qdd_p, w_p, P, c)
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


@njit(cache=True, nogil=True)
def clamped_posture(Jw, bw, m, qdd_p, scale, pin, w_p, p_diag, lambda2, lambda_max2, sigma0, P, c):  # pragma: no cover - compiled
    """:func:`teleassist.robot.qpid.clamped_posture_numpy`: P = J̃ᵀJ̃ + w_p N_f + (w_p + ε) I − w_p I,
    c = −J̃ᵀb̃ − w_p N_f q̈_p' with N_f from J̃_f = J̃ (``Jw[:m]``) with column j times ``scale[j]``
    (1: a free joint, 0: one pinned on a position limit, qpid.py) and q̈_p'_j = scale_j q̈_p,j + pin_j
    (``pin``: the pinned share of the joint's bound). Returns False when J̃_fJ̃_fᵀ + λ²I is not
    positive definite."""
    nv = qdd_p.shape[0]
    Jf = np.empty((m, nv))
    p = np.empty(nv)
    for j in range(nv):
        s = scale[j]
        p[j] = s * qdd_p[j] + pin[j]
        for a in range(m):
            Jf[a, j] = s * Jw[a, j]
    G = np.empty((m, m))
    _gram(Jf, m, G)
    lam2 = lambda2
    if sigma0 > 0.0:  # damped least squares on J̃_f's own σ_min (as assemble does on J̃'s)
        sigma = math.sqrt(max(np.linalg.eigvalsh(G)[0], 0.0))
        if sigma < sigma0:
            lam2 += lambda_max2 * (1.0 - (sigma / sigma0) ** 2)
    for a in range(m):
        G[a, a] += lam2
    for a in range(nv):
        for b in range(nv):
            P[a, b] = 0.0
        P[a, a] = p_diag
        c[a] = -w_p * p[a]
    return _task_and_posture(G, Jf, Jw, bw, p, w_p, P, c)


@njit(cache=True, nogil=True)
def _gram(J, m, G):  # pragma: no cover - compiled
    """G[:m, :m] = J[:m] J[:m]ᵀ (both triangles from the lower one's sums)."""
    nv = J.shape[1]
    for a in range(m):
        for b in range(a + 1):
            acc = 0.0
            for j in range(nv):
                acc += J[a, j] * J[b, j]
            G[a, b] = acc
            G[b, a] = acc


@njit(cache=True, nogil=True)
def _task_and_posture(G, Jn, Jw, bw, p, w_p, P, c):  # pragma: no cover - compiled
    """The hands' and the posture's cost added into P, c (P = (w_p + ε) I, c = −w_p p on entry): with
    G = J_nJ_nᵀ + λ²I (m × m, factorised here in place: G = L Lᵀ, lower triangle) and Y = L⁻¹J_n,
    J_nᵀG⁻¹J_n = YᵀY, so (one forward substitution) c += w_p Yᵀ(Y p) − J̃ᵀb̃ and
    P += J̃ᵀJ̃ − w_p YᵀY. J_n is the Jacobian whose null space holds the posture: J̃ itself
    (:func:`assemble`) or J̃ without the clamped joints' columns (:func:`clamped_posture`); J̃ is
    ``Jw[:m]``. False (P, c left part-filled) when G is not positive definite."""
    m = G.shape[0]
    nv = p.shape[0]
    for b in range(m):  # Cholesky G = L Lᵀ in place (lower triangle)
        acc = G[b, b]
        for k in range(b):
            acc -= G[b, k] * G[b, k]
        if not acc > 0.0:
            return False
        d = math.sqrt(acc)
        G[b, b] = d
        for a in range(b + 1, m):
            acc = G[a, b]
            for k in range(b):
                acc -= G[a, k] * G[b, k]
            G[a, b] = acc / d
    Y = _forward(G, Jn)
    for a in range(m):
        acc = 0.0
        for j in range(nv):
            acc += Y[a, j] * p[j]
        for j in range(nv):
            c[j] += w_p * Y[a, j] * acc - Jw[a, j] * bw[a]
    for a in range(nv):
        for b in range(nv):
            acc = 0.0
            for k in range(m):
                acc += Jw[k, a] * Jw[k, b] - w_p * Y[k, a] * Y[k, b]
            P[a, b] += acc
    return True


@njit(cache=True, nogil=True)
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


if HAVE_NUMBA:

    @njit(cache=True, nogil=True)
    def _forward(L, B):  # pragma: no cover - compiled
        """L⁻¹ B for a lower-triangular L (forward substitution, column by column)."""
        Y = np.empty_like(B)
        rows, cols = B.shape
        for j in range(cols):
            for a in range(rows):
                acc = B[a, j]
                for k in range(a):
                    acc -= L[a, k] * Y[k, j]
                Y[a, j] = acc / L[a, a]
        return Y

else:  # pragma: no cover - numba is a declared dependency

    def _forward(L, B):
        """L⁻¹ B (LAPACK through numpy)."""
        return np.linalg.solve(L, B)


if HAVE_NUMBA:

    @njit(cache=True, nogil=True)
    def inverse_lambda_factors(M, Jp, L, Y, ints, chars, factor):  # pragma: no cover - compiled
        """The LAPACK calls of Λ⁻¹ = J_p M⁻¹ J_pᵀ = YᵀY, Y = L⁻¹ J_pᵀ (M = L Lᵀ), without f2py's
        argument handling: ``factor`` (bool): ``L`` ← dpotrf("L") of M; then ``Y`` ← dtrtrs("L", "N",
        "N") of J_pᵀ on ``L``. The same LAPACK functions as ``scipy.linalg.lapack.dpotrf(M, lower=1)``
        and ``dtrtrs(L, J_p.T, lower=1)`` on the same input (M is exactly symmetric, so its C-order
        copy is also its Fortran-order copy), hence the same numbers: ``L`` (n, n) C-order holds the
        Fortran-order factor (its lower triangle is ``L.T``'s; the rest is M's), ``Y`` (3, n) C-order
        is the Fortran-order (n, 3) solution (``Y.T`` is what dtrtrs returns). ``ints`` (4,) int32 and
        ``chars`` (2,) uint8 are scratch for the Fortran arguments. Returns LAPACK's info (0: done)."""
        n = M.shape[0]
        ints[0] = n
        ints[1] = 0
        ints[2] = Jp.shape[0]
        chars[0] = 76  # "L"
        chars[1] = 78  # "N"
        if factor:
            for a in range(n):
                for b in range(n):
                    L[a, b] = M[a, b]
            _lapack_dpotrf(chars.ctypes, ints.ctypes, L.ctypes, ints.ctypes, ints[1:].ctypes)
            if ints[1] != 0:
                return ints[1]
        if Jp.shape[0] == 0:
            return 0
        for k in range(Jp.shape[0]):
            for j in range(n):
                Y[k, j] = Jp[k, j]
        _lapack_dtrtrs(chars.ctypes, chars[1:].ctypes, chars[1:].ctypes, ints.ctypes, ints[2:].ctypes, L.ctypes, ints.ctypes,
                       Y.ctypes, ints.ctypes, ints[1:].ctypes)
        return ints[1]


if HAVE_NUMBA:

    @njit(cache=True, nogil=True)
    def _matvec3(K, x, y):  # pragma: no cover - compiled
        """y ← K x for a C-contiguous (3, 3) K and contiguous (3,) x, y: the call numpy's matmul makes
        (cblas_dgemv(ColMajor, Trans, 3, 3, 1, K, 3, x, 1, 0, y, 1) of numpy's OpenBLAS)."""
        _numpy_dgemv(102, 112, 3, 3, 1.0, K.ctypes, 3, x.ctypes, 1, 0.0, y.ctypes, 1)

    @njit(cache=True, nogil=True)
    def force_impedance(K, p_ref, p, D, has_damping, v_ref, has_v_ref, v, Y, acc, has_acc, a_max, a_max2, a, work):  # pragma: no cover - compiled
        """The linear force-level impedance of :meth:`QPInverseDynamics.commanded_acceleration` into
        ``a`` (3,): ẍ = ẍ_ff + sat_{a_max}(Λ⁻¹ K (p_ref − p)) + Λ⁻¹ D (v_ref − ṗ), Λ⁻¹ = YᵀY (``Y`` (3, nv)
        C-order: :func:`inverse_lambda_factors`' solution, i.e. the Fortran-order (nv, 3) Y), with the
        operations of the numpy code in its order: Λ⁻¹ the cblas_dsyrk(RowMajor, Upper, NoTrans, 3, nv, 1,
        Y, nv, 0, ·, 3) numpy's matmul makes for ``Y.T @ Y`` (then its lower triangle copied from the
        upper, as numpy does), the differences elementwise, each 3 × 3 product the very cblas_dgemv call
        numpy's matmul makes, ‖·‖² as numpy's dot (0 + cblas_ddot), the saturation's scale a_max / √n²,
        then a = 0 (or ẍ_ff) + spring, + damper. ``work`` (7, 3) scratch (rows 4–6: Λ⁻¹)."""
        e, sp, vel, dmp = work[0], work[1], work[2], work[3]
        inv_lambda = work[4:7]
        _numpy_dsyrk(101, 121, 111, 3, Y.shape[1], 1.0, Y.ctypes, Y.shape[1], 0.0, inv_lambda.ctypes, 3)
        for r in range(3):
            for c in range(r + 1, 3):
                inv_lambda[c, r] = inv_lambda[r, c]
        for j in range(3):
            e[j] = p_ref[j] - p[j]
        _matvec3(K, e, sp)  # K (p_ref − p)
        if has_damping:
            for j in range(3):
                vel[j] = v_ref[j] - v[j] if has_v_ref else -v[j]
            _matvec3(D, vel, dmp)  # D (v_ref − ṗ)
        _matvec3(inv_lambda, sp, e)  # Λ⁻¹ K (p_ref − p) (e is free again)
        if has_damping:
            _matvec3(inv_lambda, dmp, vel)  # Λ⁻¹ D (v_ref − ṗ)
        n2 = 0.0 + _numpy_ddot(3, e.ctypes, 1, e.ctypes, 1)
        if n2 > a_max2:
            scale = a_max / math.sqrt(n2)
            for j in range(3):
                e[j] *= scale
        for j in range(3):
            x = acc[j] if has_acc else 0.0
            x = x + e[j]
            if has_damping:
                x = x + vel[j]
            a[j] = x


    @njit(cache=True, nogil=True)
    def acceleration_impedance(K, p_ref, p, D, has_damping, v_ref, has_v_ref, v, acc, has_acc, a_max, a_max2, a, work):  # pragma: no cover - compiled
        """The linear impedance in acceleration units of :meth:`QPInverseDynamics.commanded_acceleration`
        (its fast path) into ``a`` (3,): ẍ = sat_{a_max}(K (p_ref − p)) + D (v_ref − ṗ) + ẍ_ff, with the
        operations of the numpy lines in their order: the difference elementwise, each 3 × 3 product the
        cblas_dgemv numpy's matmul makes (``K``, ``D`` C-contiguous), ‖·‖² as numpy's dot (0 + cblas_ddot),
        the saturation's scale a_max / √n², then + damper, + ẍ_ff. ``work`` (7, 3) scratch."""
        e, vel, dmp = work[0], work[2], work[3]
        for j in range(3):
            e[j] = p_ref[j] - p[j]
        _matvec3(K, e, a)  # K (p_ref − p)
        n2 = 0.0 + _numpy_ddot(3, a.ctypes, 1, a.ctypes, 1)
        if n2 > a_max2:
            scale = a_max / math.sqrt(n2)
            for j in range(3):
                a[j] *= scale
        if has_damping:
            for j in range(3):
                vel[j] = v_ref[j] - v[j] if has_v_ref else -v[j]
            _matvec3(D, vel, dmp)  # D (v_ref − ṗ)
            for j in range(3):
                a[j] = a[j] + dmp[j]
        if has_acc:
            for j in range(3):
                a[j] = a[j] + acc[j]

    @njit(cache=True, nogil=True)
    def numpy_solve(A, b, A_f, x, ipiv, ints):  # pragma: no cover - compiled
        """x ← A⁻¹ b for a (n, n) A and (n,) b, C-contiguous float64: the LAPACK call numpy's
        ``np.linalg.solve`` gufunc makes (``dgesv`` of numpy's OpenBLAS on A copied to Fortran order and
        a copy of b, nrhs = 1), hence its numbers. ``A_f`` (n, n) C-order scratch (holds A's Fortran-order
        copy, then its LU factors), ``ipiv`` (n,) and ``ints`` (4,) int64 scratch. Returns LAPACK's info
        (0: done; > 0: A singular, ``x`` is then not numpy's NaN fill)."""
        n = A.shape[0]
        for r in range(n):
            for c in range(n):
                A_f[c, r] = A[r, c]
            x[r] = b[r]
        ints[0] = n
        ints[1] = 1
        ints[2] = 0
        _numpy_dgesv(ints.ctypes, ints[1:].ctypes, A_f.ctypes, ints.ctypes, ipiv.ctypes, x.ctypes, ints.ctypes, ints[2:].ctypes)
        return ints[2]

    @njit(cache=True, nogil=True)
    def force_bound_shift(J, M, n_forces, index, forces, tau_ext, r, A_f, a_ext, ipiv, ints, lb, ub):  # pragma: no cover - compiled
        """The bound shift of :meth:`QPInverseDynamics._shift_bounds_by_forces` once its forces are checked:
        τ_ext = Σ_s J_p,iᵀ f_s (``index[s]``, ``forces[s]``, s < ``n_forces``), a_ext = M⁻¹ τ_ext, lb, ub −= a_ext,
        with the numpy lines' operations in their order: τ_ext from +0, each ``J[i][:3].T @ f`` the
        cblas_dgemv(RowMajor, Trans, 3, nv, 1, J_p, nv, f, 1, 0, ·, 1) numpy's matmul makes for that
        strided (nv, 3) view, added elementwise; the solve :func:`numpy_solve`; its finiteness test as
        numpy's ``x @ x`` (0 + cblas_ddot). Returns 0 (shifted), 1 (τ_ext is all zeros: no shift, as
        ``any(τ_ext)`` is false) or 2 (LAPACK's info ≠ 0 or a non-finite a_ext: nothing shifted, the
        caller takes the numpy path on ``tau_ext`` for its numbers or its error)."""
        nv = M.shape[0]
        for a in range(nv):
            tau_ext[a] = 0.0
        for s in range(n_forces):
            Jp = J[index[s]]
            _numpy_dgemv(101, 112, 3, nv, 1.0, Jp.ctypes, nv, forces[s].ctypes, 1, 0.0, r.ctypes, 1)
            for a in range(nv):
                tau_ext[a] = tau_ext[a] + r[a]
        nonzero = False
        for a in range(nv):
            if tau_ext[a] != 0.0:  # (NaN too: Python's truthiness of the floats)
                nonzero = True
        if not nonzero:
            return 1
        if numpy_solve(M, tau_ext, A_f, a_ext, ipiv, ints) != 0:
            return 2
        if not math.isfinite(0.0 + _numpy_ddot(nv, a_ext.ctypes, 1, a_ext.ctypes, 1)):
            return 2
        for a in range(nv):
            lb[a] = lb[a] - a_ext[a]
            ub[a] = ub[a] - a_ext[a]
        return 0

    @njit(cache=True, nogil=True)
    def torque_rate(M, h, tau_prev, w, P, c, MM, dh, Mdh):  # pragma: no cover - compiled
        """The torque-rate term of :meth:`QPInverseDynamics.step` (½ w_Δτ ‖M q̈ + h − τ⁻‖²: P += w M M,
        c += w M (h − τ⁻)) with the operations of its numpy lines ``np.matmul(M, M, out=MM); MM *= w;
        P += MM; np.subtract(h, τ⁻, out=dh); np.matmul(M, dh, out=Mdh); Mdh *= w; c += Mdh`` in their
        order: M M the cblas_dgemm(RowMajor, NoTrans, NoTrans, n, n, n, 1, M, n, M, n, 0, ·, n) numpy's
        matmul makes for a C-contiguous (n, n) M (M is the same array twice but not its own transpose:
        no syrk), M dh its cblas_dgemv(ColMajor, Trans, n, n, 1, M, n, dh, 1, 0, ·, 1), into numpy's own
        OpenBLAS; the rest elementwise. ``MM`` (n, n), ``dh``, ``Mdh`` (n,) C-contiguous buffers."""
        n = M.shape[0]
        _numpy_dgemm(101, 111, 111, n, n, n, 1.0, M.ctypes, n, M.ctypes, n, 0.0, MM.ctypes, n)
        for i in range(n):
            for j in range(n):
                b = MM[i, j] * w
                MM[i, j] = b
                P[i, j] = P[i, j] + b
        for i in range(n):
            dh[i] = h[i] - tau_prev[i]
        _numpy_dgemv(102, 112, n, n, 1.0, M.ctypes, n, dh.ctypes, 1, 0.0, Mdh.ctypes, 1)
        for i in range(n):
            b = Mdh[i] * w
            Mdh[i] = b
            c[i] = c[i] + b

    @njit(cache=True, nogil=True)
    def wb_torque_rate_terms(B, h_a, tau_prev, w, eps_f, nv, P, c, BtB, dh, g):  # pragma: no cover - compiled
        """The whole torque-rate term of :meth:`WholeBodyQP.step` (w_Δτ ‖B x + h_a − τ⁻‖², B = [M_a, −J_c,aᵀ]
        the (n_a, n) C-contiguous torque rows of A): the products of its numpy lines ``np.matmul(B.T, B,
        out=BtB)``, ``g = B.T @ (h_a − τ⁻)`` as the calls numpy's matmul makes for them (BᵀB: Bᵀ and B
        are one buffer transposed, so the cblas_dsyrk(RowMajor, Upper, Trans, n, n_a, 1, B, n, 0, ·, n)
        and the lower triangle copied from the upper; Bᵀ dh: B.T is Fortran-ordered, so the
        cblas_dgemv(RowMajor, Trans, n_a, n, 1, B, n, dh, 1, 0, ·, 1)), into numpy's own OpenBLAS,
        dh = h_a − τ⁻ elementwise, then :func:`wb_torque_rate` (the elementwise rest). ``BtB`` (n, n),
        ``dh`` (n_a,), ``g`` (n,) C-contiguous buffers."""
        na, n = B.shape
        _numpy_dsyrk(101, 121, 112, n, na, 1.0, B.ctypes, n, 0.0, BtB.ctypes, n)
        for i in range(n):
            for j in range(i + 1, n):
                BtB[j, i] = BtB[i, j]
        for i in range(na):
            dh[i] = h_a[i] - tau_prev[i]
        _numpy_dgemv(101, 112, na, n, 1.0, B.ctypes, n, dh.ctypes, 1, 0.0, g.ctypes, 1)
        wb_torque_rate(BtB, g, w, eps_f, nv, P, c)


@njit(cache=True, nogil=True)
def log3(R):  # pragma: no cover - compiled
    """ω = log(R) (3,) [rad] of a rotation matrix, θ = |ω| ∈ [0, π] (pinocchio.log3's result; at θ = π
    either of the two opposite axes). θ = atan2(|v|/2, (tr R − 1)/2) with v = vee(R − Rᵀ) = 2 sin θ n;
    near π the axis comes from the symmetric part, R + Rᵀ = 2 cos θ I + 2 (1 − cos θ) n nᵀ."""
    vx, vy, vz = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s2 = math.sqrt(vx * vx + vy * vy + vz * vz)  # 2 sin θ
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    theta = math.atan2(0.5 * s2, c)
    out = np.empty(3)
    if theta > math.pi - 1e-3:
        oc = 1.0 - min(max(c, -1.0), 1.0)  # 1 − cos θ ≈ 2
        k = 0
        for j in range(1, 3):
            if R[j, j] > R[k, k]:
                k = j
        nk = math.sqrt(max((R[k, k] - c) / oc, 0.0))
        for j in range(3):
            out[j] = nk if j == k else (R[j, k] + R[k, j]) / (2.0 * oc * nk)
        if out[0] * vx + out[1] * vy + out[2] * vz < 0.0:  # the axis along 2 sin θ n
            for j in range(3):
                out[j] = -out[j]
        norm = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        for j in range(3):
            out[j] *= theta / norm
    else:
        f = 0.5 if s2 < 1e-12 else theta / s2  # θ / (2 sin θ) → 1/2 as θ → 0
        out[0], out[1], out[2] = f * vx, f * vy, f * vz
    return out


# --------------------------------------------------------------------------------------------------
# whole-body (floating base, feet in contact): :class:`teleassist.robot.wholebody.WholeBodyQP`
#
# Written with array operations that numba compiles and numpy runs: the compiled kernel and its
# ``py_func`` (the numpy reference, and the path when numba is missing) are one source.
# Row layout of A (m, n), n = nv + 6 n_c, x = [q̈, f]: floating-base rows (6), contact equalities
# (6 n_c), contact rows (11 n_c: 10 friction/CoP, then the normal force), torque rows (n_a, last).
# The bounds b_l, b_u (n + m) are DAQP's: the n variable bounds, then the m rows.


@njit(cache=True, nogil=True)
def wb_assemble(J, Jdqd, hand_pos, hand_rot, hand_vel, n_slots, hand_index, hand_rows, hand_law, law, R_ref, a_max,
                alpha_max, w_rows, a_cmd,
                Jcom, com_gains, com_ref, com, vcom, acom_drift, sqrt_wc, R, omega_dot, sqrt_wb,
                J_extra, b_extra, refresh, lambda2, An, bt, proj,
                dq_p, kp, kd_p, w_p, eps, M, h, Jc, Jc_drift, v, kd, fz_lo, fz_hi, tau_max_a,
                bounds_const, alpha4, beta4, q_a, v_a, P, c, A, bl, bu):  # pragma: no cover - compiled
    """Fill the whole-body QP; return the number of task rows.

    Hands: a slot with ``hand_law[s]`` > 0 has its command computed here
    (:meth:`QPInverseDynamics.commanded_acceleration`'s law for a target in acceleration units) from
    ``law[s]`` (6, 9): rows 0–2 [K | D | p_ref | v_ref | ẍ_ff], ẍ = ẍ_ff + sat_{a_max}(K (p_ref − p))
    + D (v_ref − ṗ) (K = D = 0 without a reference position); for a 6-row slot rows 3–5
    [K_r | D_r | ω_ref | α_ff | ·], α = α_ff + sat_{α_max}(K_r log3(R_ref Rᵀ)) + D_r (ω_ref − ω)
    when ``hand_law[s]`` is 2 (a reference rotation ``R_ref[s]``), α = α_ff when it is 1; into
    ``a_cmd[s]``. Slots with ``hand_law[s]`` = 0 bring their command in ``a_cmd``.
    Task rows A_t q̈ ≈ b_t (weighted) into ``An[r0:]``, ``bt`` (A_n = [J_c; A_t] is ``An[:r0 + m]``):
    per hand slot the rows of J[i] times ``w_rows`` (W½), b = W½ (ẍ_cmd − J̇q̇); the CoM rows
    W_c½ J_com, W_c½ (c̈_des − J̇_com q̇) with c̈_des = K_c (c_ref − c) − D_c ċ (``com_gains`` (2, 3):
    K_c, D_c per axis); the pelvis orientation rows w_b½ [0 R 0],
    w_b½ ω̇_des; then ``J_extra``, ``b_extra`` (weighted free-foot rows, usually none). If ``refresh``:
    ``proj`` = A_nᵀ(A_nA_nᵀ + λ²I)⁻¹A_n (= I − N). Cost P[:nv,:nv] = A_tᵀA_t + w_p(I − proj) + εI,
    c[:nv] = w_p(proj − I) q̈_p − A_tᵀb_t; constraint matrix A (the M, J_c blocks; the contact rows'
    constant blocks are set once by the caller); row bounds (floating base = −h_u, contacts =
    −K_d J_c q̇ − J̇_c q̇, normal force ∈ [fz_lo, fz_hi], torque ∈ ±τ_max − h_a); q̈_a bounds (frozen
    at their midpoint where they contradict: the state is outside its limits)."""
    r0 = Jc.shape[0]
    An[:r0] = Jc
    m = 0
    for s in range(n_slots):
        i = hand_index[s]
        if hand_law[s]:
            L = law[s]
            n2 = 0.0
            for r in range(3):  # spring K (p_ref − p)
                acc = 0.0
                for k in range(3):
                    acc += L[r, k] * (L[k, 6] - hand_pos[i, k])
                a_cmd[s, r] = acc
                n2 += acc * acc
            scale = a_max / math.sqrt(n2) if n2 > a_max * a_max else 1.0
            for r in range(3):  # saturated spring + damper D (v_ref − ṗ) + feed-forward
                acc = 0.0
                for k in range(3):
                    acc += L[r, 3 + k] * (L[k, 7] - hand_vel[i, k])
                a_cmd[s, r] = scale * a_cmd[s, r] + acc + L[r, 8]
            if hand_rows[s] == 6:
                for r in range(3):
                    a_cmd[s, 3 + r] = L[3 + r, 7]  # α_ff
                if hand_law[s] == 2:
                    w = log3(R_ref[s] @ hand_rot[i].T)
                    sp = np.zeros(3)
                    for r in range(3):
                        for k in range(3):
                            sp[r] += L[3 + r, k] * w[k]
                    n2 = sp[0] * sp[0] + sp[1] * sp[1] + sp[2] * sp[2]
                    scale = alpha_max / math.sqrt(n2) if n2 > alpha_max * alpha_max else 1.0
                    for r in range(3):
                        acc = 0.0
                        for k in range(3):
                            acc += L[3 + r, 3 + k] * (L[3 + k, 6] - hand_vel[i, 3 + k])
                        a_cmd[s, 3 + r] += scale * sp[r] + acc
        for k in range(hand_rows[s]):
            w = w_rows[s, k]
            An[r0 + m] = w * J[i, k]
            bt[m] = w * (a_cmd[s, k] - Jdqd[i, k])
            m += 1
    com_acc = com_gains[0] * (com_ref - com) - com_gains[1] * vcom - acom_drift
    for k in range(3):
        An[r0 + m] = sqrt_wc[k] * Jcom[k]
        bt[m] = sqrt_wc[k] * com_acc[k]
        m += 1
    for k in range(3):
        An[r0 + m] = 0.0
        An[r0 + m, 3:6] = sqrt_wb * R[k]  # world ω of the free-flyer = R ω_local (no drift term)
        bt[m] = sqrt_wb * omega_dot[k]
        m += 1
    for k in range(J_extra.shape[0]):
        An[r0 + m] = J_extra[k]
        bt[m] = b_extra[k]
        m += 1
    At = An[r0 : r0 + m]
    b_t = bt[:m]
    if refresh:
        A_n = An[: r0 + m]
        G = A_n @ A_n.T
        for k in range(r0 + m):
            G[k, k] += lambda2
        L = np.linalg.cholesky(G)  # G = L Lᵀ, so proj = (L⁻¹A_n)ᵀ(L⁻¹A_n): one forward substitution
        Y = _forward(L, A_n)
        proj[:, :] = Y.T @ Y
    nv = M.shape[0]
    nc = r0 // 6
    n = nv + r0
    t0 = 6 + 17 * nc  # first torque row
    qdd_p = kp * dq_p - kd_p * v  # posture: q̈_p = K_p (q_default ⊖ q) − D_p q̇
    P[:nv, :nv] = At.T @ At - w_p * proj
    for i in range(nv):
        P[i, i] += w_p + eps
    c[:nv] = w_p * (proj @ qdd_p - qdd_p) - At.T @ b_t
    A[:6, :nv] = M[:6]
    A[t0:, :nv] = M[6:]
    if nc > 0:
        JcT = Jc.T
        A[:6, nv:] = -JcT[:6]
        A[t0:, nv:] = -JcT[6:]
        A[6 : 6 + r0, :nv] = Jc
        rhs = -kd * (Jc @ v) - Jc_drift
        bl[n + 6 : n + 6 + r0] = rhs
        bu[n + 6 : n + 6 + r0] = rhs
        for j in range(nc):
            row = n + 6 + r0 + 11 * j + 10
            bl[row] = fz_lo[j]
            bu[row] = fz_hi[j]
    bl[n : n + 6] = -h[:6]
    bu[n : n + 6] = -h[:6]
    bl[n + t0 :] = -tau_max_a - h[6:]
    bu[n + t0 :] = tau_max_a - h[6:]
    # q̈_a: critically damped approach to the position limits and velocity limits over the horizon
    lba = np.maximum(bounds_const[1] - alpha4[1] * q_a - beta4[1] * v_a, bounds_const[3] - beta4[3] * v_a)
    uba = np.minimum(bounds_const[0] - alpha4[0] * q_a - beta4[0] * v_a, bounds_const[2] - beta4[2] * v_a)
    for j in range(nv - 6):
        if lba[j] > uba[j]:  # contradictory (state far outside its limits): freeze at the midpoint
            mid = 0.5 * (lba[j] + uba[j])
            lba[j] = mid
            uba[j] = mid
    bl[6:nv] = lba
    bu[6:nv] = uba
    return m


@njit(cache=True, nogil=True)
def wb_check(A, x, bl, bu, h, tau_max_a, nv, nc, tau):  # pragma: no cover - compiled
    """Residuals of a whole-body QP solution x (layout of :func:`wb_assemble`). Writes the actuated
    torque τ_a = A_τ x + h_a, clipped to ±τ_max, into ``tau[6:]`` (zeros on the free-flyer). Returns
    (finite, equality residual relative to 1 + max|b| per block, max floating-base residual [N·m],
    torque excess before the clip [N·m], friction/CoP/normal-force row excess, q̈_a bound excess)."""
    n = x.shape[0]
    r0 = 6 * nc
    t0 = 6 + 17 * nc
    finite = np.isfinite(x).all()
    Ax = A @ x
    e_fb = np.abs(Ax[:6] - bu[n : n + 6]).max()
    eq_err = e_fb / (1.0 + np.abs(bu[n : n + 6]).max())
    if nc > 0:
        b2 = bu[n + 6 : n + 6 + r0]
        eq_err = max(eq_err, np.abs(Ax[6 : 6 + r0] - b2).max() / (1.0 + np.abs(b2).max()))
        fr = Ax[6 + r0 : t0]
        fr_violation = max(0.0, (fr - bu[n + 6 + r0 : n + t0]).max(), (bl[n + 6 + r0 : n + t0] - fr).max())
    else:
        fr_violation = 0.0
    tau_a = Ax[t0:] + h[6:]
    violation = max(0.0, (np.abs(tau_a) - tau_max_a).max())
    qa = x[6:nv]
    accel_violation = max(0.0, (bl[6:nv] - qa).max(), (qa - bu[6:nv]).max())
    tau[:6] = 0.0
    tau[6:] = np.minimum(np.maximum(tau_a, -tau_max_a), tau_max_a)
    finite = finite and np.isfinite(tau).all()
    return finite, eq_err, e_fb, violation, fr_violation, accel_violation


@njit(cache=True, nogil=True)
def wb_torque_rate(BtB, g, w, eps_f, nv, P, c):  # pragma: no cover - compiled
    """The torque-rate term's elementwise part (:meth:`WholeBodyQP.step`, w_Δτ ‖B x + h_a − τ⁻‖²):
    ``BtB`` ← w BᵀB (BᵀB, (n, n), and g = Bᵀ(h_a − τ⁻), (n,), are numpy's products), P[:nv, :nv] +=
    that block, P's other blocks = it, + ε_f on the force diagonal, c[:nv] += w g[:nv], c[nv:] = 0 +
    w g[nv:]. The operations of ``BtB *= w; P[:nv, :nv] += BtB[:nv, :nv]; P[:nv, nv:] = BtB[:nv, nv:];
    …; P.flat[nv (n + 1)::n + 1] += ε_f; c[nv:] = 0; c += w * g`` element by element (the same
    numbers)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            b = BtB[i, j] * w
            BtB[i, j] = b
            if i < nv and j < nv:
                P[i, j] = P[i, j] + b
            else:
                P[i, j] = b
    for i in range(nv, n):
        P[i, i] = P[i, i] + eps_f
    for j in range(n):
        t = w * g[j]
        if j < nv:
            c[j] = c[j] + t
        else:
            c[j] = 0.0 + t


@njit(cache=True, nogil=True)
def wb_limit_disturbance(v_a, v_prev, qdd_prev, dt, d_max, alpha, d_hat, bl, bu, first):  # pragma: no cover - compiled
    """The limit disturbance d̂ of :meth:`WholeBodyQP.step` for ``d_max`` > 0: per actuated joint the
    sample e = (q̇ − q̇⁻)/Δt − q̈⁻ clipped to ±d_max (np.maximum, then np.minimum: NaN propagates),
    d̂ += α (e − d̂), and the q̈ bounds ``bl``, ``bu`` from index ``first`` shifted by −d̂: numpy's
    operations element by element (the same numbers)."""
    lo = -d_max
    for j in range(v_a.shape[0]):
        e = (v_a[j] - v_prev[j]) / dt - qdd_prev[j]
        if not (e >= lo or e != e):
            e = lo
        if not (e <= d_max or e != e):
            e = d_max
        d = d_hat[j] + alpha * (e - d_hat[j])
        d_hat[j] = d
        bl[first + j] = bl[first + j] - d
        bu[first + j] = bu[first + j] - d
