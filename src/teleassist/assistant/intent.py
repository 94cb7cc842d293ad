"""Yielding to an insistent operator: a sequential test of disagreement and a bounded widening of
the model's covariance along it (DESIGN.md, "Second wave": sharing over the model's intent).

Every tick with the operator in the loop, the disagreement between where the operator commands
the hands and where the model expects them is measured in the model's own metric, normalised by
what agreement predicts. The model's expectation is its components for the current frames
(``N(μ_k, Σ_k)``, positions, world) within a window of the phase, ``time_mean ∈ [φ − 0.1, φ + 0.35]``:
an operator ahead of or behind the model's timing is still on the demonstrated path and explained
by a component there (no alarm for timing); one who turns on past the demonstrated range is not.
Under agreement the commanded position ``x_op ~ N(μ_k, Σ_k + Σ_x,op)`` for some k, so

    z² = min_k (x_op − μ_k)ᵀ (Σ_k + Σ_x,op)⁻¹ (x_op − μ_k) / D   (≈ 1 when they agree, whatever D),

with ``Σ_x,op`` = (5 mm)² I the operator's own precision at holding a position (hand noise and
tremor, a few mm). The device's trust ``Σ_op`` is not used here: it says how much the command is
worth as an acceleration, not how far a person's intent can be from where they point.

The test is a one-sided CUSUM with a clipped increment (robust to outliers):

    C_t = min(C_max, max(0, C_{t−1} + dt (min(z², c_max) − κ))),

which fires when ``C_t ≥ h``. Since each second adds at most ``c_max − κ``, nothing shorter than
``h / (c_max − κ)`` seconds can fire it, however large (a slip, a bad correction, a tremor burst);
a push of normalised size ``z²`` fires it after ``h / (min(z², c_max) − κ)`` seconds. Settings
(``YieldSettings``): κ = 2, c_max = 12, h = 3 → no slip under 0.3 s fires, a push 5 cm past the
demonstrated end of the turn (the 120° operator, z² ≈ 10) fires after ~0.4 s. While fired, it stays so until C returns to 0 (hysteresis). The assistant feeds evidence
only while the model holds the object (gripper closed: the grasp and the turn, where the model is
confident and stiff); elsewhere the demonstrations vary and the product already leaves the
operator the authority, and the statistic decays.

Yielding: the model's covariance is widened along the disagreement direction n (unit, world; the
low-passed d, time constant ``direction_time``), ``Σ̂_u' = Σ̂_u + λ n nᵀ``, with λ [(m/s²)²]
rising at most ``lambda_rate`` per second up to ``lambda_max`` while fired and falling at the same
rate afterwards. The operator's authority along n, ``Λ_n = (σ_n² + λ) / (σ_n² + λ + σ_op²)``, thus
rises smoothly towards 1 (bounded rate: ``|dΛ/dt| ≤ lambda_rate / σ_op²``), and the product of
Gaussians (:mod:`teleassist.control.sharing`) stays the rule: only the model's Gaussian changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Disagreement", "YieldSettings", "operator_position_covariance"]

POSITION_FLOOR = 0.005**2  # [m²]


def operator_position_covariance(command, hands, D: int) -> np.ndarray:
    """The operator's position covariance (D, D) [m²] for the test: ``POSITION_FLOOR`` I (the
    command's own ``covariance`` is deliberately not used, see the module docstring)."""
    return POSITION_FLOOR * np.eye(D)


@dataclass(frozen=True)
class YieldSettings:
    """The test's and the yield's settings (see the module docstring; units there)."""

    drift: float = 2.0  # κ [1]
    clip: float = 12.0  # c_max [1]
    threshold: float = 3.0  # h [s]
    cap: float = 8.0  # C_max [s]
    direction_time: float = 0.2  # [s]
    lambda_rate: float = 100.0  # [(m/s²)² / s]
    lambda_max: float = 100.0  # [(m/s²)²]


class Disagreement:
    """The disagreement test and the covariance widening for one run (mutable state).

    Args:
        D: acceleration dimension (3 × hands); ``control_dt`` [s]; ``settings``.
    """

    def __init__(self, D: int, control_dt: float, settings: YieldSettings | None = None) -> None:
        self.D = int(D)
        self.dt = float(control_dt)
        self.s = settings or YieldSettings()
        self.reset()

    def reset(self) -> None:
        self.cusum = 0.0  # C [s]
        self.fired = False
        self.lam = 0.0  # λ [(m/s²)²]
        self.z2 = 0.0
        self.direction = np.zeros(self.D)
        self._d_filtered = np.zeros(self.D)

    @property
    def yielding(self) -> bool:
        """The model's covariance is widened (λ > 0)."""
        return self.lam > 0.0

    @staticmethod
    def position_z2(x_op: np.ndarray, cov_op: np.ndarray, means: np.ndarray, covs: np.ndarray, candidates: np.ndarray) -> float:
        """``z²`` of the module docstring: commanded positions ``x_op`` (D,) [m] with covariance
        ``cov_op`` (D, D) [m²] against the components ``candidates`` (means (K, D) [m], covs
        (K, D, D) [m²], world)."""
        if candidates.size == 0:
            return 0.0
        diff = x_op[None, :] - means[candidates]
        S = covs[candidates] + cov_op[None]
        m2 = np.einsum("ki,ki->k", diff, np.linalg.solve(S, diff[..., None])[..., 0])
        z2 = float(m2.min()) / x_op.shape[0]
        return z2 if math.isfinite(z2) else 0.0

    def update(self, u_model: np.ndarray, Sigma_model: np.ndarray, u_op: np.ndarray | None, z2: float | None) -> np.ndarray:
        """One tick with the normalised disagreement ``z2`` (:meth:`position_z2`); returns the
        model's covariance to fuse with, ``Σ̂_u + λ n nᵀ`` [(m/s²)²]. ``u_op`` None (link down,
        clutch released): no evidence, the statistic decays by κ dt."""
        s = self.s
        if u_op is None or z2 is None:
            self.z2 = 0.0
            inc = -s.drift
        else:
            d = np.asarray(u_op, float) - np.asarray(u_model, float)
            self.z2 = float(z2)
            a = min(1.0, self.dt / s.direction_time)
            self._d_filtered += a * (d - self._d_filtered)
            inc = min(self.z2, s.clip) - s.drift
        self.cusum = min(s.cap, max(0.0, self.cusum + self.dt * inc))
        if self.cusum >= s.threshold:
            self.fired = True
        elif self.cusum <= 0.0:
            self.fired = False
        step = s.lambda_rate * self.dt
        self.lam = min(s.lambda_max, self.lam + step) if self.fired else max(0.0, self.lam - step)
        n = float(np.linalg.norm(self._d_filtered))
        if n > 1e-9 and self.fired:
            self.direction = self._d_filtered / n  # the direction moves only while the test says so
        if self.lam <= 0.0:
            return Sigma_model
        v = self.direction
        return Sigma_model + self.lam * np.outer(v, v)
