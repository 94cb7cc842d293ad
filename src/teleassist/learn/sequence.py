"""State sequences ``s = (s_1, ..., s_T)``: which component the LQT tracks at each step.

Two ways, both learned from the EM responsibilities of the training demonstrations:

- :func:`time_based` (pbdlib's convention): each component gets a Gaussian over normalized time
  (phase in [0, 1]), ``N(phi | m_k, v_k)`` with the responsibility-weighted mean and variance of the
  phases of the training samples; ``s_t = argmax_k pi_k N(phi_t | m_k, v_k)`` with ``phi_t`` spread
  evenly over the horizon. The movement's timing is that of the demonstrations, stretched to T steps.
- :func:`normalized_sequence` (pbdlib's other convention): each component's responsibilities are first
  normalised over the data (the horizon's steps, or a demonstration's samples),
  ``h~_{k,t} = h_{k,t} / sum_t' h_{k,t'}``, then ``s_t = argmax_k h~_{k,t}``. A component that is never
  the most responsible one but peaks somewhere (a short phase, a small prior) still gets the steps
  where it peaks; ``time_based(..., normalized=True)`` applies it to the time-based responsibilities.
- :class:`DurationModel` (HSMM-style, explicit durations): each demonstration is segmented by the
  argmax of its responsibilities; the components' left-to-right order is the order in which the
  segments appear (mean phase of each component's samples), and each component's duration [s] is a
  Gaussian over the demonstrations. A sequence can then start in any component with time already spent
  in it (the remaining time is the mean of the duration given that it exceeds the time spent) and its
  durations can be stretched or shrunk, so a task phase can advance with progress rather than the clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from ..errors import InputError

__all__ = ["DurationModel", "TimeModel", "argmax_sequence", "normalized_sequence", "segments", "time_based"]


def _fitted_resp(model: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int], float]:
    for attr in ("responsibilities", "phase", "priors", "lengths", "dt"):
        if not hasattr(model, attr):
            raise InputError(f"model: expected a fitted TPGMM (missing {attr!r})")
    return model.responsibilities, model.phase, model.priors, list(model.lengths), float(model.dt)


def argmax_sequence(responsibilities: np.ndarray) -> np.ndarray:
    """``s_t = argmax_k h_{k,t}`` for responsibilities (K, T)."""
    h = np.asarray(responsibilities)
    if h.ndim != 2:
        raise InputError(f"responsibilities: expected shape (K, T), got {h.shape}")
    return np.argmax(h, axis=0)


def normalized_sequence(responsibilities: np.ndarray) -> np.ndarray:
    """``s_t = argmax_k h_{k,t} / sum_t' h_{k,t'}`` for responsibilities (K, T): each component's row is
    normalised over the data before the argmax (pbdlib). Components with no responsibility are never chosen."""
    h = np.asarray(responsibilities, float)
    if h.ndim != 2 or not np.all(np.isfinite(h)) or np.any(h < 0):
        raise InputError(f"responsibilities: expected finite non-negative (K, T), got shape {h.shape}")
    tot = h.sum(axis=1, keepdims=True)
    hn = np.where(tot > 0, h / np.where(tot > 0, tot, 1.0), -1.0)
    return np.argmax(hn, axis=0)


def segments(s: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of a sequence as ``(component, first_step, n_steps)``."""
    s = np.asarray(s).reshape(-1)
    if s.size == 0:
        return []
    cut = np.flatnonzero(np.diff(s)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [s.size]])
    return [(int(s[a]), int(a), int(b - a)) for a, b in zip(starts, ends)]


@dataclass(frozen=True)
class TimeModel:
    """Per-component Gaussian over the phase: prior ``priors (K,)``, mean ``means (K,)``, variance ``variances (K,)``."""

    priors: np.ndarray
    means: np.ndarray
    variances: np.ndarray

    @classmethod
    def fit(cls, model: object, min_var: float = 1e-6) -> TimeModel:
        """From a fitted TPGMM's responsibilities and sample phases (``min_var`` floors each variance)."""
        h, phase, priors, _, _ = _fitted_resp(model)
        w = h / np.maximum(h.sum(axis=1, keepdims=True), 1e-300)
        m = w @ phase
        v = np.einsum("kn,kn->k", w, (phase[None, :] - m[:, None]) ** 2)
        return cls(np.asarray(priors, float), m, np.maximum(v, min_var))

    def log_weights(self, phase: np.ndarray) -> np.ndarray:
        """``log pi_k + log N(phi_t | m_k, v_k)``, shape (K, T)."""
        phi = np.asarray(phase, float).reshape(-1)
        with np.errstate(divide="ignore"):
            return np.log(self.priors)[:, None] + norm.logpdf(phi[None, :], self.means[:, None], np.sqrt(self.variances)[:, None])

    def responsibilities(self, phase: np.ndarray) -> np.ndarray:
        """Time-based responsibilities (K, T) at the given phases."""
        lw = self.log_weights(phase)
        lw -= lw.max(axis=0)
        h = np.exp(lw)
        return h / h.sum(axis=0)

    def sequence(self, T: int, phase_start: float = 0.0, phase_end: float = 1.0, normalized: bool = False) -> np.ndarray:
        """``s (T,)`` for a horizon of T steps spanning phases ``phase_start .. phase_end`` (default: the
        whole movement; a receding horizon starts at the current phase). ``normalized``: the argmax of
        the responsibilities normalised over the horizon (:func:`normalized_sequence`)."""
        if not (np.isfinite(phase_start) and np.isfinite(phase_end)):
            raise InputError(f"phase_start, phase_end: expected finite phases, got {phase_start!r}, {phase_end!r}")
        phase = np.linspace(phase_start, phase_end, _check_T(T))
        if normalized:
            return normalized_sequence(self.responsibilities(phase))
        return np.argmax(self.log_weights(phase), axis=0)


def _check_T(T: int) -> int:
    if int(T) != T or T < 1:
        raise InputError(f"T: expected a positive integer number of steps, got {T!r}")
    return int(T)


def time_based(model: object, T: int, phase_start: float = 0.0, phase_end: float = 1.0,
               normalized: bool = False) -> np.ndarray:
    """pbdlib's time-based state sequence ``s (T,)`` for a fitted TPGMM (see :class:`TimeModel`);
    ``normalized=True``: responsibilities normalised over the horizon before the argmax."""
    return TimeModel.fit(model).sequence(T, phase_start, phase_end, normalized)


@dataclass(frozen=True)
class DurationModel:
    """HSMM-style explicit-duration model of the components.

    ``order``: the components in left-to-right order (those never visited by the demos are left out);
    ``duration_mean``, ``duration_std`` (K,) [s] (NaN for unvisited components); ``dt`` [s] the step.
    """

    order: tuple[int, ...]
    duration_mean: np.ndarray
    duration_std: np.ndarray
    dt: float

    @classmethod
    def fit(cls, model: object, min_std: float | None = None) -> DurationModel:
        """Learn order and durations from a fitted TPGMM's training responsibilities.

        Each demo is segmented by argmax of its responsibilities; component k's duration in a demo is the
        time of its samples there (0 if absent). ``min_std`` [s] floors the standard deviations (default:
        one step).
        """
        h, phase, _, lengths, dt = _fitted_resp(model)
        K = h.shape[0]
        labels = np.argmax(h, axis=0)
        durations = np.zeros((len(lengths), K))
        start = 0
        for n, T in enumerate(lengths):
            durations[n] = np.bincount(labels[start : start + T], minlength=K) * dt
            start += T
        visited = durations.sum(axis=0) > 0
        mean_phase = np.array([phase[labels == k].mean() if visited[k] else np.inf for k in range(K)])
        order = tuple(int(k) for k in np.argsort(mean_phase, kind="stable") if visited[k])
        mu = np.where(visited, durations.mean(axis=0), np.nan)
        ddof = 1 if len(lengths) > 1 else 0
        sd = np.where(visited, durations.std(axis=0, ddof=ddof), np.nan)
        floor = dt if min_std is None else float(min_std)
        return cls(order, mu, np.where(visited, np.maximum(sd, floor), np.nan), dt)

    def remaining(self, k: int, elapsed: float = 0.0, stretch: float = 1.0) -> float:
        """Expected time left in component k [s] after ``elapsed`` seconds in it:
        ``E[d - tau | d > tau]`` for ``d ~ N(stretch mu_k, (stretch sigma_k)^2)`` (at least one step)."""
        if k not in self.order:
            raise InputError(f"k: component {k} is not in the learned order {self.order}")
        if stretch <= 0 or not np.isfinite(stretch):
            raise InputError(f"stretch: expected a positive factor, got {stretch!r}")
        mu = stretch * self.duration_mean[k]
        sd = stretch * self.duration_std[k]
        a = (float(elapsed) - mu) / sd
        # mean of the normal truncated to d > tau, minus tau (inverse Mills ratio, in a stable form)
        mills = np.exp(norm.logpdf(a) - norm.logsf(a))
        return float(max(mu + sd * mills - float(elapsed), self.dt))

    def sequence(
        self,
        T: int,
        start: int | None = None,
        elapsed: float = 0.0,
        stretch: float | Sequence[float] | np.ndarray = 1.0,
    ) -> np.ndarray:
        """``s (T,)`` over a horizon of T steps of ``dt``, starting in component ``start`` (default: the
        first of the order) after ``elapsed`` seconds spent in it.

        The current component lasts its expected remaining time, the next ones in order their mean
        durations, each multiplied by ``stretch`` (a factor, or one per component: > 1 slows the phase
        down, < 1 speeds it up); the last component fills the rest of the horizon.
        """
        T = _check_T(T)
        K = self.duration_mean.size
        factors = np.asarray(stretch, dtype=float)
        factors = np.full(K, float(factors)) if factors.ndim == 0 else factors
        if factors.shape != (K,) or np.any(factors <= 0) or not np.all(np.isfinite(factors)):
            raise InputError(f"stretch: expected a positive factor or {K} of them, got {stretch!r}")
        k0 = self.order[0] if start is None else int(start)
        if k0 not in self.order:
            raise InputError(f"start: component {k0} is not in the learned order {self.order}")
        if elapsed < 0:
            raise InputError(f"elapsed: expected a non-negative time [s], got {elapsed!r}")
        pos = self.order.index(k0)
        comps = list(self.order[pos:])
        times = [self.remaining(k0, elapsed, float(factors[k0]))] + [float(factors[k] * self.duration_mean[k]) for k in comps[1:]]
        ends = np.floor(np.cumsum(times) / self.dt + 0.5).astype(int)  # rounded cumulative: no drift
        s = np.full(T, comps[-1], dtype=int)
        first = 0
        for k, end in zip(comps[:-1], ends[:-1]):
            last = min(max(end, first + 1), T)
            s[first:last] = k
            first = last
            if first >= T:
                break
        return s
