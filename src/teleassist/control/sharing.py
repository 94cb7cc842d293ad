"""Sharing authority between the model and the operator (DESIGN.md, "Sharing authority").

Both are Gaussians over the current hand acceleration u [m/s²] (D = 3H, the hands stacked):
the model's ``N(û_t, Σ̂_u,t)`` from the multi-frame LQT (``û_t`` here already includes the feedback
``K_t (ζ̂_t − ζ_t)``), the operator's ``N(u_op, Σ_op)`` with ``u_op`` the acceleration that drives the
hand to the operator's commanded pose through the teleoperation impedance, and ``Σ_op`` the trust in
the operator (larger when the input is noisy or late, infinite when the link drops).

The executed command is their product (Appendix I)::

    Σ = (Σ̂_u⁻¹ + Σ_op⁻¹)⁻¹,   u = Σ (Σ̂_u⁻¹ û + Σ_op⁻¹ u_op) = û + Λ (u_op − û),

with the *operator authority* ``Λ = Σ̂_u (Σ̂_u + Σ_op)⁻¹ = I − α`` (``α = Σ_op (Σ̂_u + Σ_op)⁻¹`` is
the model's weight). Λ is a matrix: the operator leads along the directions where the model is
uncertain (demonstrations varied), the model along those where it is certain.

Modes: ``teleop`` (u = u_op, fixed stiffness), ``autonomous`` (u = û), ``shared`` (the product).
When the link drops, shared continues autonomously (Λ → 0). When it comes back, the authority is
ramped in: ``u = û + w Λ (u_op − û)`` with ``w`` rising linearly from 0 to 1 over ``ramp_time``, so
the step-to-step change of the command due to the link's return is bounded by
``control_dt / ramp_time · ‖Λ‖ ‖u_op − û‖`` (``AuthorityArbiter.max_jump``). A released clutch
(``released=True``: no input, the link is up) also gives Λ = 0; when it is pressed again the authority
returns over ``clutch_ramp_time`` (shorter: an indexed device starts from the hand's own pose, so
there is no gap to bound).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dpotrf as _dpotrf, dpotrs as _dpotrs

from .._kept import Kept
from . import _sharing_kernel
from ..errors import InputError, NotPositiveDefiniteError

# ndarray.all() / .any() / .max() over every axis without their Python wrappers (numpy 2's
# _methods): the ufunc reductions they call, the same results (run every tick)
_and_reduce, _or_reduce, _max_reduce = np.logical_and.reduce, np.logical_or.reduce, np.maximum.reduce

__all__ = [
    "MODES",
    "AuthorityArbiter",
    "Fusion",
    "fuse",
    "operator_acceleration",
]

MODES = ("teleop", "autonomous", "shared")


@dataclass(frozen=True)
class Fusion:
    """Result of one fusion.

    Attributes:
        u: (D,) executed acceleration [m/s²].
        authority: (D, D) operator authority Λ actually applied (0 = model only, I = operator only).
        weight: ramp weight w in [0, 1] applied to the nominal authority.
    """

    u: np.ndarray
    authority: np.ndarray
    weight: float

    @property
    def authority_level(self) -> float:
        """Scalar summary of Λ: trace(Λ) / D in [0, 1]."""
        return float(self.authority.trace() / self.authority.shape[0])  # (np.trace's call, without its wrapper)


def _vec(x: np.ndarray, name: str, D: int | None = None) -> np.ndarray:
    x = np.asarray(x, dtype=float).reshape(-1)
    if D is not None and x.shape[0] != D:
        raise InputError(f"{name}: expected {D} values, got {x.shape[0]}")
    if not _and_reduce(np.isfinite(x), None):
        raise InputError(f"{name}: contains NaN or inf")
    return x


def _cov(S: np.ndarray | float, name: str, D: int) -> np.ndarray:
    """``S`` as a checked symmetric (D, D) covariance ``0.5 (S + Sᵀ)`` (a scalar: ``S I``, a (D,)
    vector: ``diag(S)``)."""
    return _checked_cov(np.asarray(S, dtype=float), name, D)


def _checked_cov(S: np.ndarray, name: str, D: int) -> np.ndarray:
    if S.ndim == 0:
        S = float(S) * np.eye(D)
    elif S.ndim == 1:
        S = np.diag(S)
    if S.shape != (D, D):
        raise InputError(f"{name}: expected a scalar, ({D},) or ({D}, {D}), got shape {S.shape}")
    if not _and_reduce(np.isfinite(S), None):
        raise InputError(f"{name}: contains NaN or inf")
    # np.allclose(S, Sᵀ, rtol=1e-8, atol=1e-12 max(1, max|S|)), written out (it runs every tick)
    absS = np.abs(S)
    if _or_reduce(np.abs(S - S.T) > 1e-12 * max(1.0, _max_reduce(absS, None)) + 1e-8 * absS.T, None):
        raise NotPositiveDefiniteError(f"{name}: not symmetric")
    return 0.5 * (S + S.T)


def _checked_sigma_op(S: np.ndarray, D: int) -> np.ndarray:
    return _checked_cov(S, "Sigma_op", D)


def nominal_authority(Sigma_model: np.ndarray, Sigma_op: np.ndarray) -> np.ndarray:
    """Operator authority ``Λ = Σ̂_u (Σ̂_u + Σ_op)⁻¹`` (D × D), through a Cholesky solve."""
    S = Sigma_model + Sigma_op
    if not _and_reduce(np.isfinite(S), None):
        raise InputError("Sigma_model + Sigma_op: contains NaN or inf")
    L, info = _dpotrf(S, lower=1)
    if info != 0:
        raise NotPositiveDefiniteError(f"Sigma_model + Sigma_op: not positive definite (dpotrf info {info})")
    # Λ = Σ̂_u S⁻¹  ⇔  Λᵀ = S⁻¹ Σ̂_u (both symmetric)
    X, info = _dpotrs(L, Sigma_model, lower=1)
    return X.T


def fuse(
    u_model: np.ndarray,
    Sigma_model: np.ndarray | float,
    u_op: np.ndarray,
    Sigma_op: np.ndarray | float,
    weight: float = 1.0,
) -> Fusion:
    """Product of the model's and the operator's Gaussians over the acceleration.

    Args:
        u_model: (D,) model acceleration [m/s²].
        Sigma_model: model covariance Σ̂_u,t [(m/s²)²], scalar, (D,) diagonal or (D, D).
        u_op: (D,) operator acceleration [m/s²].
        Sigma_op: operator covariance Σ_op [(m/s²)²], same forms.
        weight: ramp weight w in [0, 1] on the operator's authority (1 = the exact product).
    """
    u_model = _vec(u_model, "u_model")
    D = u_model.shape[0]
    return _fuse_checked(u_model, _vec(u_op, "u_op", D), _cov(Sigma_model, "Sigma_model", D), _cov(Sigma_op, "Sigma_op", D), weight)


def _fuse_checked(u_model: np.ndarray, u_op: np.ndarray, Sm: np.ndarray, So: np.ndarray, weight: float) -> Fusion:
    """:func:`fuse` of checked (D,) accelerations and checked symmetric (D, D) covariances."""
    if not 0.0 <= weight <= 1.0:
        raise InputError(f"weight: expected in [0, 1], got {weight}")
    Lam = weight * nominal_authority(Sm, So)
    return Fusion(u_model + Lam @ (u_op - u_model), Lam, float(weight))


def operator_acceleration(
    position_cmd: np.ndarray,
    velocity_cmd: np.ndarray,
    position: np.ndarray,
    velocity: np.ndarray,
    stiffness: np.ndarray | float,
    damping: np.ndarray | float,
) -> np.ndarray:
    """Acceleration that drives the hands to the operator's command [m/s²].

    ``u_op = K_op (p_cmd − p) + D_op (v_cmd − v)`` with the teleoperation stiffness K_op [1/s²]
    and damping D_op [1/s] (scalars or (D, D)); positions [m] and velocities [m/s] in the world.
    """
    p_cmd = _vec(position_cmd, "operator position")
    D = p_cmd.shape[0]
    v_cmd = _vec(velocity_cmd, "operator velocity", D)
    p = _vec(position, "hand position", D)
    v = _vec(velocity, "hand velocity", D)
    K = np.asarray(stiffness, dtype=float)
    Dm = np.asarray(damping, dtype=float)
    K = K * np.eye(D) if K.ndim == 0 else K
    Dm = Dm * np.eye(D) if Dm.ndim == 0 else Dm
    return K @ (p_cmd - p) + Dm @ (v_cmd - v)


@dataclass
class AuthorityArbiter:
    """Mode logic and the link-recovery ramp, one tick at a time (mutable state of the loop).

    Args:
        mode: ``"teleop"``, ``"autonomous"`` or ``"shared"``.
        control_dt: inner-loop period [s].
        ramp_time: time for the operator's authority to return after the link comes back [s].
    """

    mode: str = "shared"
    control_dt: float = 1e-3
    ramp_time: float = 0.5
    clutch_ramp_time: float = 0.1
    weight: float = field(default=0.0, init=False)
    link_was_up: bool = field(default=False, init=False)
    released: bool = field(default=False, init=False)
    _sigma_op: Kept = field(init=False, repr=False, compare=False)
    _scratch: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {self.mode!r}")
        if not self.control_dt > 0 or not self.ramp_time >= 0:
            raise InputError("control_dt must be > 0 and ramp_time >= 0")
        # Σ_op checked and symmetrised again only when its bits change (teleassist._kept): the
        # operator's trust is the same for many ticks (~30 µs a tick of checks in the live loop);
        # the model's Σ̂_u changes every tick and is checked every tick
        self._sigma_op = Kept(_checked_sigma_op)

    @property
    def step(self) -> float:
        """Weight increment per tick while the ramp runs."""
        return 1.0 if self.ramp_time == 0 else min(1.0, self.control_dt / self.ramp_time)

    def max_jump(self, authority: np.ndarray, gap: np.ndarray) -> float:
        """Bound on the tick-to-tick command change caused by the ramp [m/s²]."""
        return self.step * float(np.linalg.norm(authority, 2) * np.linalg.norm(gap))

    def update(self, link_up: bool, released: bool = False) -> float:
        """Advance one tick; returns the weight w on the operator's authority.

        ``link_up=False, released=True``: no input because the clutch is released (the next ramp
        takes ``clutch_ramp_time``), ``released=False``: the link is down (``ramp_time``)."""
        if not link_up:
            self.weight = 0.0
            self.released = bool(released)
        else:
            step = self.step
            if self.released:
                step = 1.0 if self.clutch_ramp_time <= 0 else min(1.0, self.control_dt / self.clutch_ramp_time)
            self.weight = min(1.0, self.weight + step)
            if self.weight >= 1.0:
                self.released = False
        self.link_was_up = link_up
        return self.weight

    def command(
        self,
        u_model: np.ndarray,
        Sigma_model: np.ndarray | float,
        u_op: np.ndarray | None,
        Sigma_op: np.ndarray | float | None,
        released: bool = False,
    ) -> Fusion:
        """Executed acceleration for the current tick, given the link status (u_op None = down, or
        no input from a released clutch when ``released``).

        In ``teleop`` mode with the link down the caller decides what to hold (the assistant holds
        the last commanded pose); here the model's command is returned with zero authority.
        """
        link_up = u_op is not None
        w = self.update(link_up, released)
        u_model = _vec(u_model, "u_model")
        D = u_model.shape[0]
        if self.mode == "autonomous" or not link_up:
            return Fusion(u_model, np.zeros((D, D)), 0.0)
        u_op = _vec(u_op, "u_op", D)
        if self.mode == "teleop":
            return Fusion(u_op, np.eye(D), 1.0)
        # fuse's numbers, u_model checked once and Σ_op's check kept while its bits are the same
        So = self._sigma_op(np.asarray(Sigma_op, dtype=float), D)
        Sm = np.asarray(Sigma_model, dtype=float)
        if _sharing_kernel.HAVE_KERNEL and Sm.shape == (D, D) and Sm.flags.c_contiguous and 0.0 <= w <= 1.0:
            Lam = self._compiled_authority(Sm, So, w, D)  # (the same operations, one call: _sharing_kernel)
            return Fusion(u_model + Lam @ (u_op - u_model), Lam, float(w))
        return _fuse_checked(u_model, u_op, _cov(Sm, "Sigma_model", D), So, w)

    def _compiled_authority(self, Sm: np.ndarray, So: np.ndarray, w: float, D: int) -> np.ndarray:
        """w Λ by :func:`teleassist.control._sharing_kernel.authority`, with fuse's errors."""
        scratch = self._scratch
        if scratch is None or scratch[0].shape[0] != D:
            scratch = self._scratch = (np.empty((D, D)), np.empty((D, D)), np.zeros(3, np.int32), np.zeros(1, np.uint8))
        Lam = np.empty((D, D))
        k = _sharing_kernel
        status = k.authority(Sm, So, float(w), scratch[0], scratch[1], Lam, scratch[2], scratch[3])
        if status != 0:
            if status == k.SIGMA_MODEL_NONFINITE:
                raise InputError("Sigma_model: contains NaN or inf")
            if status == k.SIGMA_MODEL_ASYMMETRIC:
                raise NotPositiveDefiniteError("Sigma_model: not symmetric")
            if status == k.SUM_NONFINITE:
                raise InputError("Sigma_model + Sigma_op: contains NaN or inf")
            raise NotPositiveDefiniteError(f"Sigma_model + Sigma_op: not positive definite (dpotrf info {int(scratch[2][2])})")
        return Lam
