"""The slow rate: the multi-frame MPC over a receding horizon (the paper's Section III).

From the measured hand state ζ and the phase φ: the state sequence ``s`` comes from the TP-GMM's
time model, the per-frame targets ``μ_s^(j), Q_s^(j)`` from the TP-GMM for the current frames, and
the recursive LQT gives ``N(û_t, Σ̂_u,t)``, ``ζ̂_t`` and the gains ``K_t``. The gains of the first
steps become the stiffness and damping (clamped to the robot's safe range,
:mod:`teleassist.control.impedance`) that the fast tick uses until the next plan.

A :class:`Plan` is immutable once made: the tick reads the newest finished one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..control.impedance import impedance_from_gains
from ..control.lifted import double_integrator
from ..frames import Frame
from .model import TaskModel

__all__ = ["Plan", "Planner"]


@dataclass(frozen=True)
class Plan:
    """One replan's result, time-indexed from ``t0`` [s] in steps of the model's ``dt``.

    Attributes:
        t0: time of the state the plan starts from [s].
        zeta: (T, 2D) planned hand states ζ̂_t [m, m/s].
        u: (T-1, D) feedforward accelerations û_t [m/s²].
        Sigma_u: (T-1, D, D) their covariances Σ̂_u,t [(m/s²)²].
        K: (n, D, D) clamped stiffness for the first n steps [1/s²] (per unit mass).
        Dm: (n, D, D) damping consistent with it [1/s].
        raw_eig: (n, D) eigenvalues of the unclamped stiffness [1/s²].
    """

    t0: float
    zeta: np.ndarray
    u: np.ndarray
    Sigma_u: np.ndarray
    K: np.ndarray
    Dm: np.ndarray
    raw_eig: np.ndarray


class Planner:
    """Replans a task's model for given frames.

    Args:
        model: the learned :class:`TaskModel`.
        k_range: (k_min, k_max) safe stiffness range per unit mass [1/s²].
        gain_steps: number of steps of ``dt`` whose gains become stiffness and damping (the steps
            the tick may reach before the next plan, with a margin).
    """

    def __init__(self, model: TaskModel, k_range: tuple[float, float], gain_steps: int) -> None:
        self.model = model
        self.D = 3 * len(model.hands)
        self.A, self.B = double_integrator(self.D, model.dt)
        self.R = model.control_weight * np.eye(self.D)
        self.k_range = k_range
        self.gain_steps = int(gain_steps)
        self._options: dict[int, "Planner"] = {}

    def for_option(self, i: int) -> "Planner":
        """The planner of option ``i`` of the model (itself for option 0 or a model without
        options: the model's own fields are option 0's)."""
        if i == 0 or not self.model.option_models:
            return self
        if i not in self._options:
            self._options[i] = Planner(self.model.option_model(i), self.k_range, self.gain_steps)
        return self._options[i]

    def solve(self, frames: Sequence[Frame], zeta: np.ndarray, phase: float, T: int, rate: float = 1.0, limit: float = 1.0):
        """The LQT over T steps from ζ at phase φ, the phase advancing at ``rate`` × nominal and
        held at ``limit`` (a gripper change the task waits for).

        The state sequence is soft (:meth:`TaskModel.sequence_weights`, blended by
        :meth:`TPGMM.targets_weighted`): the targets' precisions move continuously from one
        component to the next, so the gains (stiffness, damping) have no jump at a switch."""
        from ..control.lqt import solve_lqt

        # a slower phase is the demonstration played slower: the sequence stretches and the
        # demonstrated velocities shrink by the phase rate (a hand held up does not drift on); a
        # faster one (up to the task's max_rate) played faster: they grow by it
        h = self.model.sequence_weights(phase, T, rate, limit)
        mu, Q = self.model.tpgmm.targets_weighted(frames, h)
        if rate != 1.0:
            mu = mu.copy()
            mu[:, :, self.D :] *= rate
        return solve_lqt(mu, Q, self.R, zeta, self.A, self.B, method="recursive")

    def plan(self, t: float, frames: Sequence[Frame], zeta: np.ndarray, phase: float, rate: float, limit: float = 1.0) -> Plan:
        """The receding-horizon plan from the measured ζ at time ``t`` [s] (phases held at ``limit``)."""
        T = self.model.horizon
        sol = self.solve(frames, zeta, phase, T, rate, limit)
        n = min(T - 1, self.gain_steps)
        K = np.empty((n, self.D, self.D))
        Dm = np.empty_like(K)
        raw = np.empty((n, self.D))
        for k in range(n):
            imp = impedance_from_gains(sol.gains[k], *self.k_range)
            K[k], Dm[k], raw[k] = imp.stiffness, imp.damping, imp.raw_eigenvalues
        return Plan(t, np.asarray(sol.zeta), np.asarray(sol.u), np.asarray(sol.Sigma_u), K, Dm, raw)

    def nominal(self, frames: Sequence[Frame], zeta: np.ndarray, phase: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rest of the task planned from ζ at φ at the nominal speed (for display): the
        phases (T,), the planned positions' mean (T, D) [m] and σ (T, D) [m]."""
        T = max(2, int(math.ceil((1.0 - phase) * self.model.duration / self.model.dt)) + 1)
        sol = self.solve(frames, zeta, phase, T, 1.0)
        var = np.einsum("tii->ti", np.asarray(sol.Sigma_zeta)[:, : self.D, : self.D])
        phases = phase + np.arange(T) * self.model.dt / self.model.duration
        return phases, np.asarray(sol.zeta)[:, : self.D].copy(), np.sqrt(np.maximum(var, 0.0))
