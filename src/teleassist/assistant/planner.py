"""The slow rate: the multi-frame MPC over a receding horizon (the paper's Section III).

From the measured hand state ζ and the phase φ: the state sequence ``s`` comes from the TP-GMM's
time model, the per-frame targets ``μ_s^(j), Q_s^(j)`` from the TP-GMM for the current frames, and
the recursive LQT gives ``N(û_t, Σ̂_u,t)``, ``ζ̂_t`` and the gains ``K_t``. The gains of the first
steps become the stiffness and damping (clamped to the robot's safe range,
:mod:`teleassist.control.impedance`) that the fast tick uses until the next plan.

A :class:`Plan` is immutable once made: the tick reads the newest finished one.

**Hands as poses** (a model with :attr:`TaskModel.pose_tpgmm`, issue 14): the per-frame targets are
Gaussians on ``(R^3 x S^3)^H x R^{6H}`` (:func:`teleassist.assistant.pose.pose_targets_weighted`
along the same soft state sequence) and the plan is :class:`~teleassist.control.pose_lqt.PoseLQT`'s,
linearised around the previous plan's orientations (shifted to the new start; the first plan, or one
after a change of the frames, around the targets with ``FIRST_POSE_PASSES`` passes): ``N(û, Σ̂_u)``
over the linear *and* angular accelerations, coupled. The :class:`Plan` keeps the linear part in its
position fields (the tick's position law reads them as for a position model) and the rotational part
in its pose fields; the gains' translational and rotational blocks become the stiffness and the
rotational stiffness, each clamped to its range (:func:`~teleassist.control.impedance.pose_impedance_from_gains`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..control.impedance import impedance_from_gains
from ..control.lifted import double_integrator
from ..errors import InputError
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

    A pose plan (hands as poses) also has, else ``None``:
        orientations: (T, H, 4) planned orientations (unit quaternions x, y, z, w).
        angular_velocities: (T, H, 3) planned angular velocities [rad/s] (world).
        alpha: (T-1, D) feedforward angular accelerations [rad/s²] (the hands stacked).
        Sigma_alpha: (T-1, D, D) their covariances [(rad/s²)²] (the rotational block of Σ̂_u).
        K_rot: (n, D, D) clamped rotational stiffness per unit rotational inertia [1/s²].
        D_rot: (n, D, D) rotational damping consistent with it [1/s].
        raw_rot_eig: (n, D) eigenvalues of the unclamped rotational stiffness [1/s²].
    """

    t0: float
    zeta: np.ndarray
    u: np.ndarray
    Sigma_u: np.ndarray
    K: np.ndarray
    Dm: np.ndarray
    raw_eig: np.ndarray
    orientations: np.ndarray | None = None
    angular_velocities: np.ndarray | None = None
    alpha: np.ndarray | None = None
    Sigma_alpha: np.ndarray | None = None
    K_rot: np.ndarray | None = None
    D_rot: np.ndarray | None = None
    raw_rot_eig: np.ndarray | None = None

    @property
    def is_pose(self) -> bool:
        """Whether the plan carries the hands' orientations (a pose model's)."""
        return self.orientations is not None


class Planner:
    """Replans a task's model for given frames.

    Args:
        model: the learned :class:`TaskModel`.
        k_range: (k_min, k_max) safe stiffness range per unit mass [1/s²].
        gain_steps: number of steps of ``dt`` whose gains become stiffness and damping (the steps
            the tick may reach before the next plan, with a margin).
        rot_range: (k_min, k_max) safe rotational stiffness range per unit rotational inertia
            [1/s²] (a pose model's; default: :data:`teleassist.robot.model.DEFAULT_ROTATIONAL_STIFFNESS`
            taken per unit inertia, a stand-in for callers without a robot).
    """

    #: linearise-and-solve passes of a pose plan without a previous plan to linearise around
    FIRST_POSE_PASSES = 3

    def __init__(self, model: TaskModel, k_range: tuple[float, float], gain_steps: int,
                 rot_range: tuple[float, float] | None = None) -> None:
        self.model = model
        self.D = 3 * len(model.hands)
        self.A, self.B = double_integrator(self.D, model.dt)
        self.R = model.control_weight * np.eye(self.D)
        self.k_range = k_range
        self.gain_steps = int(gain_steps)
        self._options: dict[int, "Planner"] = {}
        self.pose = model.pose_tpgmm is not None
        if rot_range is None:
            from ..robot.model import DEFAULT_ROTATIONAL_STIFFNESS

            rot_range = DEFAULT_ROTATIONAL_STIFFNESS
        self.rot_range = (float(rot_range[0]), float(rot_range[1]))
        self._pose_lqt = None  # (T, PoseLQT)
        self._pose_frames = None  # (frames, their ManifoldFrames, world components)
        self._last_pose = None  # (t0, frames, orientations (T, H, 4)) of the last pose plan: the next one's linearisation

    def forget(self) -> None:
        """Forget the last pose plan (a new run: its first plan is linearised around its targets)."""
        self._last_pose = None

    def __getstate__(self):  # a worker process gets the planner without its compiled solver or memory
        state = dict(self.__dict__)
        state["_pose_lqt"], state["_pose_frames"], state["_last_pose"] = None, None, None
        return state

    def for_option(self, i: int) -> "Planner":
        """The planner of option ``i`` of the model (itself for option 0 or a model without
        options: the model's own fields are option 0's)."""
        if i == 0 or not self.model.option_models:
            return self
        if i not in self._options:
            self._options[i] = Planner(self.model.option_model(i), self.k_range, self.gain_steps, self.rot_range)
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

    def plan(self, t: float, frames: Sequence[Frame], zeta: np.ndarray, phase: float, rate: float, limit: float = 1.0,
             pose: np.ndarray | None = None) -> Plan:
        """The receding-horizon plan from the measured ζ at time ``t`` [s] (phases held at ``limit``).

        A pose model's also from the hands' orientations and angular velocities ``pose`` (7H,)
        ``[q_1..q_H, ω_1..ω_H]`` (unit quaternions x, y, z, w; [rad/s], world); ``None``: the hands
        at the first targets' orientations, at rest (a warm-up)."""
        if self.pose:
            return self._pose_plan(t, frames, zeta, phase, rate, limit, pose)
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

    # -- hands as poses -------------------------------------------------------------------------

    def pose_targets(self, frames: Sequence[Frame], phase: float, T: int, rate: float = 1.0, limit: float = 1.0):
        """A pose model's per-frame world targets ``mu (P, T, 13H)`` and precisions ``Q (P, T, 12H, 12H)``
        over T steps from φ (the soft state sequence of :meth:`solve`; velocities scaled by ``rate``)."""
        from .pose import grip_pose_model, pose_frames, pose_targets_weighted, world_components

        tp = self.model.pose_tpgmm
        cached = self._pose_frames
        if cached is None or len(cached[0]) != len(frames) or not all(a is b for a, b in zip(cached[0], frames)):
            mf = pose_frames(tp.manifold, frames)
            cached = self._pose_frames = (list(frames), mf, world_components(grip_pose_model(tp, frames, self.model.grip), mf), {})
        mu_w, Q_w = cached[2]
        h = self.model.sequence_weights(phase, T, rate, limit)
        mu, Q = pose_targets_weighted(tp.manifold, mu_w, Q_w, h, cached[3])
        if rate != 1.0:
            mu[:, :, 7 * len(self.model.hands) :] *= rate
        return mu, Q

    def _pose_plan(self, t, frames, zeta, phase, rate, limit, pose) -> Plan:
        from ..control.impedance import pose_impedance_from_gains
        from ..control.pose_lqt import PoseLQT, pose_state_index

        H, D = len(self.model.hands), self.D
        T = self.model.horizon
        if self._pose_lqt is None or self._pose_lqt[0] != T:
            self._pose_lqt = (T, PoseLQT(H, self.model.dt, T))
        lqt = self._pose_lqt[1]
        mu, Q = self.pose_targets(frames, phase, T, rate, limit)
        zeta = np.asarray(zeta, float)
        if pose is None:
            pose = np.concatenate([lqt.default_reference(mu, Q)[0].reshape(-1), np.zeros(3 * H)])
        pose = np.asarray(pose, float).reshape(-1)
        if pose.shape != (7 * H,):
            raise InputError(f"pose: expected {7 * H} values [q_1..q_H, w_1..w_H], got {pose.shape}")
        pose0 = np.concatenate([np.concatenate([zeta[3 * h : 3 * h + 3], pose[4 * h : 4 * h + 4]]) for h in range(H)])
        twist0 = np.concatenate([np.concatenate([zeta[D + 3 * h : D + 3 * h + 3], pose[4 * H + 3 * h : 4 * H + 3 * h + 3]]) for h in range(H)])
        ref, n_iter = None, self.FIRST_POSE_PASSES
        last = self._last_pose
        if last is not None and len(last[1]) == len(frames) and all(a is b for a, b in zip(last[1], frames)):
            k = int(round((t - last[0]) / self.model.dt))
            prev = last[2]
            if 0 <= k < prev.shape[0]:
                ref = np.concatenate([prev[k:], np.repeat(prev[-1:], k, axis=0)])[:T]
                if ref.shape[0] < T:
                    ref = np.concatenate([ref, np.repeat(ref[-1:], T - ref.shape[0], axis=0)])
                n_iter = 1
        sol = lqt.solve(mu, Q, self.model.control_weight, pose0, twist0, reference=ref, n_iter=n_iter, check_inputs=False)
        self._last_pose = (float(t), list(frames), sol.orientations)
        pos, rot = pose_state_index(H)
        lq = sol.lqt
        zi = np.concatenate([pos, 2 * D + pos])
        n = min(T - 1, self.gain_steps)
        K = np.empty((n, D, D))
        Dm = np.empty_like(K)
        raw = np.empty((n, D))
        Kr, Dr, raw_r = np.empty_like(K), np.empty_like(K), np.empty_like(raw)
        for k in range(n):
            imp = pose_impedance_from_gains(lq.gains[k], H, self.k_range, self.rot_range)
            K[k], Dm[k], raw[k] = imp.linear.stiffness, imp.linear.damping, imp.linear.raw_eigenvalues
            Kr[k], Dr[k], raw_r[k] = imp.angular.stiffness, imp.angular.damping, imp.angular.raw_eigenvalues
        Su = np.asarray(lq.Sigma_u)
        zeta, u, Sigma_u = (np.ascontiguousarray(np.asarray(lq.zeta)[:, zi]), np.ascontiguousarray(np.asarray(lq.u)[:, pos]),
                            np.ascontiguousarray(Su[:, pos][:, :, pos]))
        for x in (zeta, u, Sigma_u):
            # read-only as a point plan's (the LQT's plans are values) and a plan from the planner process
            # (worker._read_only): one numba type for the tick's compiled plan read, the one the warm-up
            # loads. Writeable, a pose trial compiled plan_command twice inside its ticks (no cache on
            # disk: 5.3 s in tick 1, 3.2 s in tick 10; valve_turn_pose shared nominal 1, 5f3e319)
            x.flags.writeable = False
        return Plan(
            t, zeta, u, Sigma_u, K, Dm, raw,
            orientations=np.asarray(sol.orientations, float), angular_velocities=np.asarray(sol.angular_velocities, float),
            alpha=np.ascontiguousarray(np.asarray(lq.u)[:, rot]), Sigma_alpha=np.ascontiguousarray(Su[:, rot][:, :, rot]),
            K_rot=Kr, D_rot=Dr, raw_rot_eig=raw_r,
        )
