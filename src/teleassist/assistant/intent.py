"""Yielding to an insistent operator: a sequential test of disagreement, a bounded widening of the
model's covariance along it, and the model's goal following the operator (DESIGN.md, "Second
wave": sharing over the model's intent).

**The statistic.** Every tick with the operator in the loop (engaged, the object held), the
disagreement between where the operator commands the hands and where the model expects them is
measured in the model's own metric, normalised by what agreement predicts. The model's
expectation is its components for the current frames (``N(μ_k, Σ_k)``, positions, world) within a
window of the phase, ``time_mean ∈ [φ − behind, φ + ahead]`` = [φ − 0.25, φ + 0.35]: an operator
ahead of or behind the model's timing is still on the demonstrated path and explained by a
component there (no alarm for timing); one who turns on past the demonstrated range is not. (With
φ − 0.1, a person who had taken over for the grasp and was still engaged, its device still at the
handle, while the model turned the first 20° — up to 0.14 of phase behind it — gave z² ≈ 6 for
0.8 s: 7 of the 9 false alarms of session 4's 80 nominal-type runs, valve seeds 6, 10 and 15.) Under agreement (H0) the commanded
position ``x_op ~ N(μ_k, Σ_k + Σ_x,op)`` for some k, so

    z² = min_k (x_op − μ_k)ᵀ (Σ_k + Σ_x,op)⁻¹ (x_op − μ_k) / D   ~ χ²_D / D   (mean 1, whatever D),

with ``Σ_x,op`` = (5 mm)² I the operator's own precision at holding a position (hand noise and
tremor, a few mm). The device's trust ``Σ_op`` is not used here: it says how much the command is
worth as an acceleration, not how far a person's intent can be from where they point. The model's
confident directions are included: z² is large wherever Σ_k is small.

**The test.** A one-sided CUSUM with a clipped increment (robust to outliers),

    C_t = min(C_max, max(0, C_{t−1} + dt (min(z², c_max) − κ))),

fires when ``C_t ≥ h`` and stays fired until C returns to 0 (hysteresis). Since each second adds at
most ``c_max − κ``, nothing shorter than ``h / (c_max − κ)`` seconds can fire it, however large (a
slip, a bad correction, a tremor burst); a push of normalised size ``z²`` fires it after
``h / (min(z², c_max) − κ)`` seconds.

**The threshold from a target false-alarm rate** (:func:`cusum_threshold`). A person's command is
a sequence of submovements (0.2–0.6 s, endpoint noise drawn once per submovement) held in between,
so z² is correlated in time. Measured on session 4's nominal-type valve runs with the yield on
(nine logs of /work/runs/final/A: nominal, noisy_delayed, dropout, out_of_range; 20–28 s of
evidence), the autocorrelation of ``min(z², c_max)`` falls to 1/e after 0.55–0.65 s and its
integrated correlation time is 0.38–0.67 s; a correlated sequence carries as much information as
independent blocks of twice the integrated time (the effective sample size of a time series), so
``τ_c`` = 1.0 s (it was 0.5 s, one submovement: optimistic). Over τ_c the CUSUM moves by one independent increment
``X = τ_c (min(Y, c_max) − κ)``, ``Y ~ χ²_D / D``, with E[X] < 0. For such a random walk each
excursion from 0 reaches h with probability at most ``exp(−θ* h)`` (Lundberg's inequality; Siegmund
1985, Sequential Analysis, ch. II), θ* > 0 the root of ``E[exp(θ X)] = 1``. A trial of ``T`` seconds
has at most ``T / τ_c`` excursions, so ``P(false alarm in a trial) ≤ (T/τ_c) exp(−θ* h)`` and

    h = ln(T / (τ_c α)) / θ*.

With α = 2 % per trial (the issue's target is ≤ 5 % on the nominal runs; the bound is
conservative), T = 14 s (the valve's time limit), τ_c = 1.0 s, κ = 2, c_max = 12: h = 5.4 s for
one hand (D = 3), 2.7 s for two (D = 6). The shortest slip that can fire it is then 0.54 s; a push
5 cm past the demonstrated end of the turn (the 120° operator, z² > 12) fires after 0.54 s.
The false-alarm rate measured on the nominal runs is in the closing notes (notes/yield.md,
notes/yield2.md). The H0 is still an idealisation: on those runs the clipped z² has a mean of
2.5–2.8, not 1 (the hand's offset from the demonstrations' product, a person correcting).

**The release waits for the operator** (:meth:`teleassist.assistant.tick.Assistant._release_wait`):
the model's own release of a held object waits ``release_window`` = 1.5 s, and on while an engaged
operator's C > 0; at once on the operator's release request.

**Yielding** (only after the test fired). (1) The model's covariance is widened along the
disagreement direction n (unit, world; the low-passed ``d = u_op − u_model``, time constant
``direction_time``, frozen when the test fires so that it cannot swing while d crosses zero):
``Σ̂_u' = Σ̂_u + W`` with W moving towards ``λ_max n nᵀ`` (fired) or 0 (not) by at most
``lambda_rate · dt`` per tick in Frobenius norm (a bounded rate whatever n does). The operator's
authority along n, ``Λ_n = (σ_n² + λ) / (σ_n² + λ + σ_op²)``, thus rises smoothly towards 1, and
the product of Gaussians (:mod:`teleassist.control.sharing`) stays the rule: only the model's
Gaussian changed. (2) The model's goal follows the operator (:meth:`Disagreement.goal_offset`): an
offset ``e_Y`` added to the model's reference moves towards where the operator commands the hands
(``x_op − μ_φ``, μ_φ the model's expected position at the phase; the last commanded position
after a release of the clutch) at most ``goal_speed`` (0.25 m/s, the reduced speed of an
operator-guided robot, ISO 10218-1; a rate-limited position, so the force it adds ramps), so the
model's stiffness takes the hand where the operator sends it and holds it there (no pull back when
the operator lets go of the clutch). The tick raises the model's stiffness along n to at least the
teleoperation one, weighted by the yield level ``ρ = tr W / λ_max`` (the demonstrations' spread at
the end of the turn makes it soft exactly along the turn); the tick also holds the phase and leaves the gripper to the
operator until the release (:mod:`teleassist.assistant.tick`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import _kernels
from ._vec import norm as _norm

_F64 = np.dtype(np.float64)


def _fits(a: np.ndarray) -> bool:
    """``a`` is of the one type the compiled z² is loaded for (float64, C-contiguous, writeable)."""
    return a.dtype == _F64 and a.flags.c_contiguous and a.flags.writeable

__all__ = ["Disagreement", "YieldSettings", "cusum_threshold", "operator_position_covariance"]

POSITION_FLOOR = 0.005**2  # [m²]


def operator_position_covariance(command, hands, D: int) -> np.ndarray:
    """The operator's position covariance (D, D) [m²] for the test: ``POSITION_FLOOR`` I (the
    command's own ``covariance`` is deliberately not used, see the module docstring)."""
    return POSITION_FLOOR * np.eye(D)


@functools.lru_cache(maxsize=64)
def cusum_threshold(D: int, false_alarm: float, horizon: float, correlation_time: float, drift: float, clip: float) -> float:
    """The CUSUM threshold h [s] for a false-alarm probability ``false_alarm`` per trial of
    ``horizon`` [s] under agreement (module docstring): ``h = ln(T / (τ_c α)) / θ*`` with θ* [1/s]
    the positive root of ``E[exp(θ τ_c (min(Y, c_max) − κ))] = 1``, ``Y ~ χ²_D / D``."""
    from scipy import integrate, optimize, stats

    Y = stats.chi2(D, scale=1.0 / D)
    tau = float(correlation_time)

    def mgf(s: float) -> float:  # s = θ τ_c [1]
        body = integrate.quad(lambda y: math.exp(s * (y - drift)) * Y.pdf(y), 0.0, clip, limit=200)[0]
        return body + math.exp(s * (clip - drift)) * Y.sf(clip) - 1.0

    theta = optimize.brentq(mgf, 1e-6, 60.0 / (clip - drift)) / tau
    return float(math.log(horizon / (tau * false_alarm)) / theta)


@dataclass(frozen=True)
class YieldSettings:
    """The test's and the yield's settings (see the module docstring; units there).
    ``threshold`` None: derived from ``false_alarm`` (:func:`cusum_threshold`)."""

    drift: float = 2.0  # κ [1]
    clip: float = 12.0  # c_max [1]
    threshold: float | None = None  # h [s]
    false_alarm: float = 0.02  # α: target false-alarm probability per trial
    horizon: float = 14.0  # T [s]: a trial's length for α
    correlation_time: float = 1.0  # τ_c [s]: twice z²'s integrated correlation time on nominal runs
    behind: float = 0.25  # [1 of phase] candidates back to φ − behind (an operator lagging the model)
    ahead: float = 0.35  # [1 of phase] and up to φ + ahead (an operator ahead of it)
    release_window: float = 1.5  # [s] the model's own release of a held object waits this long for the operator
    cap: float = 8.0  # C_max [s]
    direction_time: float = 0.2  # [s]
    lambda_rate: float = 100.0  # [(m/s²)² / s]
    lambda_max: float = 100.0  # [(m/s²)²]
    goal_speed: float = 0.25  # [m/s] the model's goal follows the operator at most this fast


class Disagreement:
    """The disagreement test, the covariance widening and the goal offset for one run (mutable).

    Args:
        D: acceleration dimension (3 × hands); ``control_dt`` [s]; ``settings``.
    """

    def __init__(self, D: int, control_dt: float, settings: YieldSettings | None = None) -> None:
        self.D = int(D)
        self.dt = float(control_dt)
        self.s = settings or YieldSettings()
        s = self.s
        self.threshold = float(s.threshold) if s.threshold is not None else cusum_threshold(
            self.D, s.false_alarm, s.horizon, s.correlation_time, s.drift, s.clip
        )  # fmt: skip
        self.reset()

    def reset(self) -> None:
        self.cusum = 0.0  # C [s]
        self.fired = False
        self.W = np.zeros((self.D, self.D))  # the widening [(m/s²)²] (replaced, never written into)
        self._W_zero = self.W  # the W that is the all-zero target update() set (None: W is not it)
        self._lam: tuple | None = None  # (W, tr W) of the last lam read
        self.z2 = 0.0
        self.evidence = False  # z² was measured this tick
        self.direction = np.zeros(self.D)
        self._d_filtered = np.zeros(self.D)
        self.offset = np.zeros(self.D)  # e_Y [m] (replaced, never written into)
        self._offset0 = self.offset  # the reset's zero offset (goal_offset keeps it while it stays 0)

    @property
    def lam(self) -> float:
        """λ = tr W [(m/s²)²] (= λ along n when W is rank one)."""
        W, c = self.W, self._lam
        if c is not None and c[0] is W:  # read 3-5 times a tick; W is replaced once per update
            return c[1]
        lam = float(W.trace())
        self._lam = (W, lam)
        return lam

    @property
    def level(self) -> float:
        """The yield level ρ = tr W / λ_max in [0, 1]."""
        return min(1.0, self.lam / self.s.lambda_max)

    @property
    def yielding(self) -> bool:
        """The model's covariance is widened (W ≠ 0)."""
        return self.lam > 0.0

    @property
    def disagrees(self) -> bool:
        """This tick's evidence drives the CUSUM up (z² > κ)."""
        return self.evidence and self.z2 > self.s.drift

    @staticmethod
    def position_z2(x_op: np.ndarray, cov_op: np.ndarray, means: np.ndarray, covs: np.ndarray, candidates: np.ndarray) -> float:
        """``z²`` of the module docstring: commanded positions ``x_op`` (D,) [m] with covariance
        ``cov_op`` (D, D) [m²] against the components ``candidates`` (means (K, D) [m], covs
        (K, D, D) [m²], world)."""
        if candidates.size == 0:
            return 0.0
        if (_kernels.HAVE_Z2_KERNEL and x_op.shape[0] < 8 and _fits(x_op) and _fits(cov_op) and means.dtype == _F64
                and covs.dtype == _F64):  # the lines below in one compiled call (_kernels.position_z2: the same numbers)
            fits, z2 = _kernels.position_z2(x_op, cov_op, means[candidates], covs[candidates])
            if fits:
                return z2
        diff = x_op[None, :] - means[candidates]
        S = covs[candidates] + cov_op[None]
        m2 = np.einsum("ki,ki->k", diff, np.linalg.solve(S, diff[..., None])[..., 0])
        z2 = float(m2.min()) / x_op.shape[0]
        return z2 if math.isfinite(z2) else 0.0

    def release(self) -> None:
        """The object was let go: the evidence is over (C = 0, not fired); W decays at its rate."""
        self.cusum = 0.0
        self.fired = False

    def update(self, u_model: np.ndarray, Sigma_model: np.ndarray, u_op: np.ndarray | None, z2: float | None) -> np.ndarray:
        """One tick with the normalised disagreement ``z2`` (:meth:`position_z2`); returns the
        model's covariance to fuse with, ``Σ̂_u + W`` [(m/s²)²]. ``u_op`` or ``z2`` None (link
        down, clutch released, object not held): no evidence, the statistic decays by κ dt."""
        s = self.s
        if u_op is None or z2 is None:
            self.z2, self.evidence = 0.0, False
            inc = -s.drift
        else:
            d = np.asarray(u_op, float) - np.asarray(u_model, float)
            self.z2, self.evidence = float(z2), True
            a = min(1.0, self.dt / s.direction_time)
            self._d_filtered += a * (d - self._d_filtered)
            inc = min(self.z2, s.clip) - s.drift
        self.cusum = min(s.cap, max(0.0, self.cusum + self.dt * inc))
        if self.cusum >= self.threshold and not self.fired:
            n = _norm(self._d_filtered)
            if n > 1e-9:  # the direction is frozen at firing
                self.fired = True
                self.direction = self._d_filtered / n
        elif self.cusum <= 0.0:
            self.fired = False
        limit = s.lambda_rate * self.dt
        if not self.fired and self.W is self._W_zero and limit >= 0.0:
            pass  # W is the zero target and stays it: step 0 ≤ limit, W ← 0 (the numbers below, without them)
        else:
            target = s.lambda_max * np.outer(self.direction, self.direction) if self.fired else np.zeros((self.D, self.D))
            step = target - self.W
            norm = _norm(step)
            self.W = target if norm <= limit else self.W + step * (limit / norm)
            self._W_zero = target if (self.W is target and not self.fired) else None
        if not self.yielding:
            return Sigma_model
        return Sigma_model + self.W

    def goal_offset(self, error: np.ndarray | None, follow: bool) -> np.ndarray:
        """The model's goal offset e_Y (D,) [m] this tick. ``follow`` (the model has yielded with
        the object held): e_Y moves towards ``error`` = where the operator commands the hands minus
        the model's expected hand positions at the phase [m] (None: no position known; e_Y stays)
        by at most ``goal_speed · dt``; otherwise it returns to 0 at ``goal_speed``."""
        s = self.s
        if follow:
            if error is None:
                return self.offset
            step, limit = np.asarray(error, float) - self.offset, s.goal_speed * self.dt
        else:
            if self.offset is self._offset0:
                return self.offset  # 0 and going to 0: step 0, norm 0 ≤ 1e-12 (the numbers below, without them)
            step, limit = -self.offset, s.goal_speed * self.dt
        norm = _norm(step)
        if norm > 1e-12:
            self.offset = self.offset + step * min(1.0, limit / norm)
        return self.offset
