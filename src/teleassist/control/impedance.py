"""Stiffness and damping of the hands from the multi-frame LQT (minimal intervention).

The mapping (one, documented): the impedance *is* the LQT's feedback gain. The recursive solver's
law around the plan is ``u_t = û_t + K_t (ζ̂_t − ζ_t)`` with ``K_t = [K^P_t, K^V_t]`` (D × 2D), so
``K^P_t`` is a stiffness and ``K^V_t`` a damping, both *per unit mass*: they map a position error
[m] and a velocity error [m/s] to a commanded hand acceleration [m/s²]. Units are therefore
1/s² for stiffness and 1/s for damping. (Multiply by the hand's operational-space inertia to read
N/m; the QP layer consumes accelerations, so we keep the mass-normalised form.)

For ``Q_t = Σ_t⁻¹`` and ``R = r I`` on a double integrator the infinite-horizon Riccati gain is
``K^P = (Σ⁻¹ / r)^½`` and ``K^V = (2 K^P)^½``: stiff along directions of low variance in the
demonstrations, compliant along directions of high variance (``tests/test_impedance.py`` checks
this limit). We

1. take the symmetric part of ``K^P`` (the LQT gain of a symmetric problem is symmetric up to
   round-off; across time-varying targets a small skew part can appear, which is not a spring),
2. clamp its eigenvalues to the robot's safe range ``[k_min, k_max]`` keeping its eigenvectors
   (coordination directions are preserved: full matrices, coupled across hands when D = 6),
3. recompute the damping from the *clamped* stiffness, ``D = 2 ξ K^½`` (matrix square root,
   ξ = 1/√2 by default, which is exactly the ``K^V = (2 K^P)^½`` of the Riccati limit), so damping
   stays consistent with what the clamp left of the stiffness.

Everything here is numpy (arrays in, arrays out), but for one small compiled check: whether a
stiffness is within the rate limit of the one before (:func:`rate_limited_stiffness`, numba when
installed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._numba import HAVE_NUMBA, njit as _njit
from ..errors import InputError

try:  # the LAPACK gufuncs numpy.linalg's eigh / cholesky / inv call, without their Python wrappers
    from numpy.linalg import _umath_linalg as _ul
except ImportError:  # another numpy layout: the public functions
    _ul = None

_sum = np.add.reduce
_F64 = np.dtype(np.float64)


def _lapack(kernel: str, fallback, M: np.ndarray):
    """``fallback(M)`` (numpy.linalg's public function) computed by its own LAPACK gufunc
    ``_umath_linalg.<kernel>`` without the Python wrapper: the same numbers, ~2 µs instead of ~8 µs
    for n ≤ 6 (these run on the 1 kHz tick's stiffness changes). A failure (no convergence, not
    positive definite, singular, NaN in M: NaN out, or a RuntimeWarning turned into an error) goes
    to ``fallback``, which raises numpy's error."""
    if _ul is not None and M.dtype == _F64:
        try:
            out = getattr(_ul, kernel)(M)
        except RuntimeWarning:  # (warnings turned into errors) numpy's error below
            pass
        else:
            if math.isfinite(_sum(out[0] if isinstance(out, tuple) else out, None)):
                return out
    return fallback(M)


# The rate limit's test, "K_target within [1/(1+r), 1+r] of K_prev in every direction", without
# LAPACK: most of the 1 kHz tick's stiffness changes (a new plan, the next gain step: ~1 tick in 5)
# are within it, and the exact test (a Cholesky, a triangular inverse and an eigh of 3H x 3H) took
# 60-90 µs of a tick in situ (cold LAPACK code on a loaded machine; ~25 µs hot). Here: the
# generalised eigenvalues of (sym K_target, sym K_prev) are > lo' iff sym K_target − lo'·sym K_prev
# is positive definite, and < hi' iff hi'·sym K_prev − sym K_target is: two Cholesky
# factorisations of 3H x 3H in one compiled call (~1 µs). With lo' = lo (1 + ε), hi' = hi (1 − ε),
# ε = _RATE_MARGIN, a "within" here is a "within" of the exact test too (its eigenvalues' round-off
# is ~n u κ(K_prev) ≈ 1e-13 for κ ≤ k_max / k_min = 40, against ε = 1e-7), so the same K_target is
# returned; anything else (outside, within ε of a bound, NaN) goes to the exact test, as before.
_RATE_MARGIN = 1e-7

if not HAVE_NUMBA:  # pragma: no cover - absent or disabled (teleassist._numba): the exact test only
    _within_rate = None
else:

    @_njit("boolean(float64[:, :], float64[:, :], float64, float64)", cache=True, nogil=True)
    def _within_rate(K_prev, K_target, lo, hi):  # pragma: no cover - compiled
        """True iff sym(K_target) − lo·sym(K_prev) and hi·sym(K_prev) − sym(K_target) are both
        positive definite (their Cholesky factorisations succeed with pivots > 0)."""
        n = K_prev.shape[0]
        if K_prev.shape[1] != n or K_target.shape[0] != n or K_target.shape[1] != n:
            return False
        A = np.empty((2, n, n))
        for i in range(n):
            for j in range(n):
                p = 0.5 * (K_prev[i, j] + K_prev[j, i])
                t = 0.5 * (K_target[i, j] + K_target[j, i])
                A[0, i, j] = t - lo * p
                A[1, i, j] = hi * p - t
        for m in range(2):
            L = A[m]  # factorised in place (lower triangle)
            for j in range(n):
                s = L[j, j]
                for k in range(j):
                    s -= L[j, k] * L[j, k]
                if not s > 0.0:  # also NaN
                    return False
                d = math.sqrt(s)
                L[j, j] = d
                for i in range(j + 1, n):
                    s = L[i, j]
                    for k in range(j):
                        s -= L[i, k] * L[j, k]
                    L[i, j] = s / d
        return True


def _eigh(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh(M)`` of a real symmetric (n, n) float64 matrix (eigenvalues, eigenvectors)."""
    return _lapack("eigh_lo", np.linalg.eigh, M)


def _cholesky(M: np.ndarray) -> np.ndarray:
    """``np.linalg.cholesky(M)`` (lower)."""
    return _lapack("cholesky_lo", np.linalg.cholesky, M)


def _inv(M: np.ndarray) -> np.ndarray:
    """``np.linalg.inv(M)``."""
    return _lapack("inv", np.linalg.inv, M)


__all__ = [
    "Impedance",
    "PoseImpedance",
    "clamp_stiffness",
    "damping_from_stiffness",
    "impedance_from_gains",
    "infinite_horizon_stiffness",
    "rate_limited_stiffness",
    "pose_impedance_from_gains",
    "split_hands",
]


@dataclass(frozen=True)
class Impedance:
    """Stiffness and damping of H hands stacked into one D = 3H space.

    Attributes:
        stiffness: (D, D) symmetric positive definite, per unit mass [1/s²].
        damping: (D, D) symmetric positive definite, per unit mass [1/s].
        raw_eigenvalues: (D,) eigenvalues of the symmetric part of ``K^P`` before the clamp [1/s²].
    """

    stiffness: np.ndarray
    damping: np.ndarray
    raw_eigenvalues: np.ndarray

    @property
    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the clamped stiffness, ascending [1/s²]."""
        return np.linalg.eigvalsh(self.stiffness)


def _check_square(M: np.ndarray, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise InputError(f"{name}: expected a square matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise InputError(f"{name}: contains NaN or inf")
    return M


def _check_range(k_min: float, k_max: float) -> None:
    if not (np.isfinite(k_min) and np.isfinite(k_max)) or not (0.0 < k_min <= k_max):
        raise InputError(f"stiffness range: expected 0 < k_min <= k_max, got ({k_min}, {k_max})")


def clamp_stiffness(K_P: np.ndarray, k_min: float, k_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Symmetrize ``K_P`` and clamp its eigenvalues to ``[k_min, k_max]`` [1/s²].

    Returns ``(K, raw_eigenvalues)`` with ``K`` symmetric positive definite and the same
    eigenvectors as ``(K_P + K_Pᵀ)/2``.
    """
    K_P = _check_square(K_P, "K_P")
    _check_range(k_min, k_max)
    sym = 0.5 * (K_P + K_P.T)
    w, V = _eigh(sym)
    wc = np.clip(w, k_min, k_max)
    K = (V * wc) @ V.T
    return 0.5 * (K + K.T), w


def damping_from_stiffness(K: np.ndarray, ratio: float = 1.0 / np.sqrt(2.0)) -> np.ndarray:
    """``D = 2 ξ K^½`` for a symmetric positive (semi)definite ``K`` [1/s² → 1/s].

    With ``ξ = 1/√2`` this is the Riccati limit ``K^V = (2 K^P)^½``; ``ξ = 1`` is critical damping.
    """
    K = _check_square(K, "stiffness")
    if not ratio > 0:
        raise InputError(f"damping ratio: expected > 0, got {ratio}")
    w, V = _eigh(0.5 * (K + K.T))
    if w[0] < -1e-9 * max(1.0, abs(w[-1])):
        raise InputError(f"stiffness: not positive semidefinite (smallest eigenvalue {w[0]:.3g})")
    D = (V * (2.0 * ratio * np.sqrt(np.clip(w, 0.0, None)))) @ V.T
    return 0.5 * (D + D.T)


def impedance_from_gains(
    gain: np.ndarray,
    k_min: float,
    k_max: float,
    damping_ratio: float = 1.0 / np.sqrt(2.0),
) -> Impedance:
    """Impedance from one LQT feedback gain ``K_t = [K^P_t, K^V_t]`` (D × 2D).

    Args:
        gain: (D, 2D) feedback gain of the state ``[x; ẋ]`` (``plan.gains[t]``).
        k_min, k_max: safe stiffness range of the robot configuration [1/s²].
        damping_ratio: ξ in ``D = 2 ξ K^½``.
    """
    gain = np.asarray(gain, dtype=float)
    if gain.ndim != 2 or gain.shape[1] != 2 * gain.shape[0]:
        raise InputError(f"gain: expected shape (D, 2D), got {gain.shape}")
    D = gain.shape[0]
    K, raw = clamp_stiffness(gain[:, :D], k_min, k_max)
    return Impedance(K, damping_from_stiffness(K, damping_ratio), raw)


def infinite_horizon_stiffness(Sigma: np.ndarray, r: float) -> np.ndarray:
    """Closed-form ``K^P = (Σ⁻¹ / r)^½`` of the infinite-horizon double-integrator LQT [1/s²].

    Args:
        Sigma: (D, D) positional covariance of the demonstrations [m²].
        r: control weight, ``R = r I`` [s⁴/m²].
    """
    Sigma = _check_square(Sigma, "Sigma")
    w, V = np.linalg.eigh(Sigma)
    if w[0] <= 0:
        raise InputError("Sigma: not positive definite")
    return (V * np.sqrt(1.0 / (w * r))) @ V.T


def split_hands(M: np.ndarray, n_hands: int) -> np.ndarray:
    """The (H, 3, 3) per-hand diagonal blocks of a (3H, 3H) stacked stiffness or damping."""
    M = np.asarray(M)
    d = M.shape[0] // n_hands
    return np.stack([M[h * d : (h + 1) * d, h * d : (h + 1) * d] for h in range(n_hands)])


def rate_limited_stiffness(K_prev: np.ndarray, K_target: np.ndarray, max_change: float) -> np.ndarray:
    """One tick of a multiplicative rate limit on a stiffness matrix [1/s² or N/m].

    In the metric of ``K_prev`` (whitened by its Cholesky factor L, ``M = L⁻¹ K_target L⁻ᵀ``) the
    eigenvalues of M are clipped to ``[1/(1+r), 1+r]`` with ``r = max_change``, and the result mapped
    back, ``K = L V diag(w) Vᵀ Lᵀ``. So ``K_prev^{-½} K K_prev^{-½}`` is within ``(1 ± r)`` in every
    direction and ``‖K − K_prev‖₂ ≤ r ‖K_prev‖₂``: no direction's stiffness changes by more than
    the fraction r per call, whatever the target does; a target within the bound is returned
    exactly (up to round-off). Both must be symmetric positive definite.
    """
    if not 0.0 < max_change:
        raise InputError(f"max_change: expected > 0, got {max_change}")
    lo, hi = 1.0 / (1.0 + max_change), 1.0 + max_change
    if (
        _within_rate is not None and type(K_prev) is np.ndarray and type(K_target) is np.ndarray
        and K_prev.dtype == _F64 and K_target.dtype == _F64 and K_prev.ndim == 2 and K_target.ndim == 2
        and _within_rate(K_prev, K_target, lo * (1.0 + _RATE_MARGIN), hi * (1.0 - _RATE_MARGIN))
    ):
        return K_target  # within the bound by more than round-off: what the exact test returns (see _within_rate)
    L = _cholesky(0.5 * (K_prev + K_prev.T))
    Li = _inv(L)  # 3H × 3H lower triangular, H ≤ 2
    M = Li @ K_target @ Li.T
    w, V = _eigh(0.5 * (M + M.T))
    if w[0] >= lo and w[-1] <= hi:
        return K_target
    wc = np.clip(w, lo, hi)
    LV = L @ V
    K = (LV * wc) @ LV.T
    return 0.5 * (K + K.T)


@dataclass(frozen=True)
class PoseImpedance:
    """Translational and rotational impedance of H hands from a 6-D-per-hand LQT gain.

    Attributes:
        linear: :class:`Impedance` over the stacked positions (3H, 3H), per unit mass [1/s², 1/s].
        angular: :class:`Impedance` over the stacked rotation vectors (3H, 3H), per unit rotational
            inertia [1/s², 1/s] (multiply by the hand's rotational inertia [kg·m²] for N·m/rad, N·m·s/rad).
    """

    linear: Impedance
    angular: Impedance


def pose_impedance_from_gains(
    gain: np.ndarray,
    n_hands: int,
    linear_range: tuple[float, float],
    angular_range: tuple[float, float],
    damping_ratio: float = 1.0 / np.sqrt(2.0),
) -> PoseImpedance:
    """Impedance from a pose-LQT gain ``K_t = [K^P_t, K^V_t]`` (6H × 12H, state ``[p_1, θ_1, ...; v_1, ω_1, ...]``,
    :mod:`teleassist.control.pose_lqt`).

    The stiffness ``K^P`` is split into its translational block (all hands' positions, 3H × 3H) and its
    rotational block (all hands' rotation coordinates, 3H × 3H); each is symmetrised and clamped to its
    own safe range (``linear_range`` [1/s²] per unit mass, ``angular_range`` [1/s²] per unit rotational
    inertia: the robot file's N/m and N·m/rad divided by the effective mass and inertia), and its damping
    recomputed from the clamped stiffness. The translation-rotation coupling blocks are left out: they map
    radians to m/s² (and metres to rad/s²), for which a stiffness range in either unit has no meaning.
    Coordination within translation and within rotation (across hands) is kept.
    """
    gain = np.asarray(gain, dtype=float)
    H = int(n_hands)
    D = 6 * H
    if gain.shape != (D, 2 * D):
        raise InputError(f"gain: expected shape ({D}, {2 * D}) for {H} hand(s) with position and orientation, got {gain.shape}")
    pos = np.concatenate([np.arange(6 * h, 6 * h + 3) for h in range(H)])
    rot = pos + 3
    K_P = gain[:, :D]
    lin_K, lin_raw = clamp_stiffness(K_P[np.ix_(pos, pos)], *linear_range)
    ang_K, ang_raw = clamp_stiffness(K_P[np.ix_(rot, rot)], *angular_range)
    return PoseImpedance(
        Impedance(lin_K, damping_from_stiffness(lin_K, damping_ratio), lin_raw),
        Impedance(ang_K, damping_from_stiffness(ang_K, damping_ratio), ang_raw),
    )
