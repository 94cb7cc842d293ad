"""The task's phase φ ∈ [0, 1] and where the hands are with respect to the demonstrations.

φ advances with progress, not only with the clock: at full speed (``max_rate`` × the nominal
speed, the task's tempo: 1 = the demonstrations' mean pace) while the hands are within
``progress_tolerance[0]`` standard deviations (Mahalanobis distance) of the components the
demonstrations were in at φ, at ``min_rate`` of it beyond ``progress_tolerance[1]`` (linear in
between; never quite stopped, so a hand that cannot be where the demonstrations were, e.g. a valve
that turned less, does not deadlock the task), so a held-up operator (or a stiff valve) does not
make the plan run away, and a precise phase (grasp, turn) waits for the hand where a loose one
(approach) does not.

The distance alone reads a constant offset *across* the path as a lag: the frames' product (the
plan) runs ~1–3 cm off the rim the grasped hand is constrained to (more out of the demonstrated
range), so the phase crept at ``min_rate`` through turns the hand was making on time (valve_turn
out_of_range seed 0: 20° → 75° in 2.2 s, the demonstrations' pace being ~1.2 s). So φ is also
localised in time against the plan (Dynamic-time-warping-style phase estimation, as in
probabilistic movement primitives' phase estimation, Maeda et al. 2017, Auton. Robots 41: 593–612):
the phase φ* of the point of the nominal path ``μ(φ') = Σ_k h_k(φ') μ_k`` nearest to the hands
within ``[φ − lag_window[0], φ + lag_window[1]]`` (the latest within ``lag_tie`` [m] of the
nearest: in a hold every point of it is as near), the lag ``(φ − φ*) · duration`` [s] read along
the path. Full speed below ``lag_tolerance[0]``, ``min_rate`` beyond ``lag_tolerance[1]``; the
phase takes the faster of the two readings, the lag's only while the hands are within
``across_max`` [m] of the path (a hand pushed far off the path still holds the task up). A hand
held up or a stalled valve lags in both readings, so it is still waited for.

The gripper follows the same components: among those active at φ, each weighs by its time weight
times the likelihood of the hands' positions, so the gripper closes (or opens) where the
demonstrations did, not when the clock says so.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..frames import Frame
from .model import TaskModel

try:  # the kernel np.einsum calls (optimize=False), without its Python wrapper (~1 µs a call)
    from numpy._core._multiarray_umath import c_einsum as _c_einsum
except ImportError:  # another numpy layout: the public function, the same numbers
    _c_einsum = np.einsum

__all__ = ["Phase"]

_max, _min, _add = np.maximum.reduce, np.minimum.reduce, np.add.reduce  # = ndarray.max/min/sum of a vector
_LOG_TENTH = math.log(0.1)


class Phase:
    """The phase of one task run and the components' positions for the current frames.

    Args:
        model: the learned :class:`TaskModel`; ``D`` = 3 × hands (position dimensions).
    """

    def __init__(self, model: TaskModel, phase: float = 0.0) -> None:
        self.model = model
        self.D = 3 * len(model.hands)
        self.phase = float(phase)
        self.rate = 1.0  # phase speed relative to the nominal one, in [min_rate, 1]
        self.progress_sigma = 0.0  # the last distance used to advance [σ per dimension]
        self.t_last: float | None = None
        self.frames: Sequence[Frame] | None = None
        self._world_components: tuple[np.ndarray, np.ndarray] | None = None
        self._world_covariances: np.ndarray | None = None
        # (φ, model, its time arrays, active, their log weights) of the last call of active(): φ
        # moves at the phase's advance (once per replan), the tick asks every tick
        self._active_at: tuple | None = None
        self._selected: tuple | None = None  # (active, world components, their means and precisions there) (active())
        self._grip_at: tuple | None = None  # (active, model.grip, model.grip[active]) (grip())
        self.lag = 0.0  # the hands' lag behind φ along the nominal path [s] (negative: ahead)
        self.across = 0.0  # their distance to the nominal path [m]
        self.lag_window = (1.0, 0.3)  # [s of the nominal task] searched behind and ahead of φ
        self.lag_step = 0.02  # [s] grid of the search
        self.lag_tie = 0.0005  # [m]
        # [s]: full speed while the hands are at most 0.2 s behind the plan's phase, min_rate beyond
        # 0.6 s (a demonstrated segment is 0.4-2.2 s long)
        self.lag_tolerance = (0.2, 0.6)
        # [m]: measured (valve_turn out_of_range seed 0) 4-12 mm through the turn, 1.4-2.1 cm in the
        # approach; a hand held at the rest pose is 2.5-4.7 cm from the whole approach path
        self.across_max = 0.02
        # [1/s]: the rate moves towards what the readings give by at most this per second (min_rate to
        # max_rate in ~0.5 s): the two readings flip it between 0.44 and 1.25 within 80 ms at the
        # retract, and the plan's velocities, scaled by it, stepped the torque by 6 N·m
        # (valve_turn out_of_range seed 4)
        self.rate_slew = 2.0

    def set_frames(self, frames: Sequence[Frame]) -> None:
        self.frames = frames
        self._world_components = None  # recomputed when needed for the new frames
        self._world_covariances: np.ndarray | None = None

    def components_in_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The components' hand positions in the world for the current frames (cached): the
        product over the frames ``∏_j N(A_j μ_k^(j) + b_j, A_j Σ_k^(j) A_jᵀ)`` (what the LQT tracks),
        position marginal: means (K, D) [m] and precisions (K, D, D) [1/m²]."""
        if self._world_components is None:
            means, covs = self.model.tpgmm.in_world(self.frames)
            Pm = np.linalg.inv(covs[:, : self.D, : self.D])
            self._world_components = (means[:, : self.D], 0.5 * (Pm + np.swapaxes(Pm, -1, -2)))
        return self._world_components

    def component_covariances(self) -> np.ndarray:
        """The components' position covariances (K, D, D) [m²] in the world (cached per frames)."""
        if self._world_covariances is None:
            self._world_covariances = np.linalg.inv(self.components_in_world()[1])
        return self._world_covariances

    def active(self, x: np.ndarray, phase: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Components active at φ (time weight ≥ a tenth of the largest), their log time weights
        and the squared Mahalanobis distances [σ²] of the hands' positions ``x`` to them, under
        the model's prediction for the current frames (the product over frames)."""
        phase = self.phase if phase is None else phase
        world = self.components_in_world()
        means, precisions = world
        # (the 1 kHz tick's: numpy's reductions and einsum's kernel without their Python wrappers,
        # the same numbers as lw.max(), np.flatnonzero, np.einsum)
        m, c = self.model, self._active_at
        if c is not None and c[0] == phase and c[1] is m and c[2] is m.time_prior and c[3] is m.time_mean and c[4] is m.time_var:
            active, lw_active = c[5], c[6]  # the same φ and model as the last call: the same numbers
        else:
            lw = m._log_weights(np.array([phase]))[:, 0]
            active = (lw >= _max(lw) + _LOG_TENTH).nonzero()[0]
            lw_active = lw[active]
            self._active_at = (phase, m, m.time_prior, m.time_mean, m.time_var, active, lw_active)
        sel = self._selected
        if sel is not None and sel[0] is active and sel[1] is world:
            means_a, precisions_a = sel[2], sel[3]  # the same rows of the same world components
        else:
            means_a, precisions_a = means[active], precisions[active]
            self._selected = (active, world, means_a, precisions_a)
        diff = x[None, :] - means_a
        m2 = _c_einsum("ki,kij,kj->k", diff, precisions_a, diff)
        return active, lw_active, np.maximum(m2, 0.0)

    def distance(self, act) -> float:
        """RMS Mahalanobis distance per dimension [σ], ``sqrt(m² / D)``, the smallest over the
        active components ``act`` (from :meth:`active`): about 1 for a point drawn from the
        demonstrations, whatever D."""
        return math.sqrt(_min(act[2]) / self.D)  # (m² ≥ 0 or NaN: math.sqrt's result is np.sqrt's)

    def grip(self, act) -> float:
        """Expected gripper state [0, 1] over the active components ``act``, each weighed by its
        time weight times the likelihood of the hands' positions."""
        active, lw, m2 = act
        logit = lw - 0.5 * m2
        w = np.exp(logit - _max(logit))
        grip, c = self.model.grip, self._grip_at
        if c is not None and c[0] is active and c[1] is grip:
            grip_a = c[2]
        else:
            grip_a = grip[active]
            self._grip_at = (active, grip, grip_a)
        return float(w @ grip_a / _add(w))

    def path(self, phases: np.ndarray) -> np.ndarray:
        """The nominal path ``μ(φ') = Σ_k h_k(φ') μ_k`` [m] (P, D) at ``phases`` (P,): the
        components' positions for the current frames weighed by their time responsibilities."""
        means, _ = self.components_in_world()
        lw = self.model._log_weights(np.asarray(phases, float))
        w = np.exp(lw - lw.max(axis=0))
        return (w / w.sum(axis=0)).T @ means

    def localise(self, x: np.ndarray, phase: float | None = None) -> tuple[float, float]:
        """The hands' lag [s] behind φ along the nominal path (negative: ahead) and their distance
        to it [m]: φ* is the phase of the nearest point of the path to ``x`` within the window
        around φ (the latest within ``lag_tie`` of the nearest)."""
        phase = self.phase if phase is None else phase
        T = self.model.duration
        star, d_min = self.nearest(x, phase - self.lag_window[0] / T, phase + self.lag_window[1] / T)
        return (phase - star) * T, d_min

    def nearest(self, x: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
        """The phase φ* ∈ [lo, hi] of the point of the nominal path nearest to the hands' positions
        ``x`` [m] (the latest within ``lag_tie`` [m] of the nearest: in a hold every point of it is
        as near), on a grid of ``lag_step`` [s of the nominal task], and that distance [m]."""
        T = self.model.duration
        lo, hi = max(0.0, float(lo)), min(1.0, float(hi))
        hi = max(lo, hi)
        n = max(2, int(math.ceil((hi - lo) * T / self.lag_step)) + 1)
        phis = np.linspace(lo, hi, n)
        dist = np.linalg.norm(self.path(phis) - x[None, :], axis=1)
        d_min = float(dist.min())
        return float(phis[np.flatnonzero(dist <= d_min + self.lag_tie)[-1]]), d_min

    def relocalise(self, x: np.ndarray, lo: float = 0.0, hi: float = 1.0) -> float:
        """Put φ where the hands ``x`` [m] are along the nominal path within ``[lo, hi]``
        (:meth:`nearest`; backwards too): after a stretch in which φ did not drive the hands (pure
        teleoperation), the task resumes where the person left it. Returns the new φ."""
        self.phase, _ = self.nearest(x, lo, hi)
        return self.phase

    #: the fields :meth:`advance` moves, in the order of :meth:`state` (a planner worker advances a
    #: copy of the phase and hands them back with its plan: :class:`~teleassist.assistant.worker.PlanResult`)
    STATE = ("phase", "rate", "progress_sigma", "lag", "across", "t_last")

    def state(self) -> tuple:
        """(φ, rate, progress_sigma [σ], lag [s], across [m], t_last [s]): see :data:`STATE`."""
        return tuple(getattr(self, name) for name in self.STATE)

    def restore(self, state: tuple) -> None:
        """Set the fields of :data:`STATE` from a :meth:`state` tuple."""
        for name, value in zip(self.STATE, state, strict=True):
            setattr(self, name, value)

    def advance(self, t: float, x: np.ndarray, limit: float = 1.0) -> float:
        """Move φ forward by the time elapsed since the last call, slowed when the hands' positions
        ``x`` [m] are far (in σ) from where the demonstrations were at φ: full speed below
        ``progress_tolerance[0]``, ``min_rate`` above ``progress_tolerance[1]``; never beyond
        ``limit`` (a gripper change the task waits for), never backwards; or at the pace the lag
        along the path allows, when that is faster (:meth:`localise`). Returns the rate."""
        if self.t_last is None:
            self.t_last = t
            self.rate = 1.0
            return self.rate
        dt = max(0.0, t - self.t_last)
        self.t_last = t
        m0, m1 = self.model.progress_tolerance
        self.progress_sigma = self.distance(self.active(x))
        top = float(getattr(self.model, "max_rate", 1.0))
        rate = float(np.clip(top * (m1 - self.progress_sigma) / (m1 - m0), self.model.min_rate, top))
        self.lag, self.across = self.localise(x)
        if rate < top and self.across <= self.across_max:
            l0, l1 = self.lag_tolerance
            rate = max(rate, float(np.clip(top * (l1 - self.lag) / (l1 - l0), self.model.min_rate, top)))
        step = self.rate_slew * dt
        self.rate = float(np.clip(rate, self.rate - step, self.rate + step))
        self.phase = max(self.phase, min(1.0, limit, self.phase + self.rate * dt / self.model.duration))
        return self.rate
