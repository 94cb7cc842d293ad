"""The assistant: the two-rate loop a real robot runs (it knows no simulator).

Inputs at every control tick (1 kHz): the measured joint state (q, q̇), the scene's frames (poses
of the robot base and of the object; they may move at any time) and the operator's command (or
``None`` when the link is down). Output: joint torques from the QP inverse-dynamics layer, the
gripper requests, and what happened inside (logged by whoever runs it).

Slow rate (every ``replan_every`` ticks, e.g. 50 Hz): the multi-frame MPC replans over a receding
horizon of T steps of ``dt`` from the measured hand state ζ: the state sequence ``s`` comes from the
task *phase* φ ∈ [0, 1] through the TP-GMM's time model, the per-frame targets
``μ_s^(j), Q_s^(j)`` from the TP-GMM for the current frames, and the recursive LQT gives
``N(û_t, Σ̂_u,t)``, ``ζ̂_t`` and the gains ``K_t``.

Fast rate (every tick): the model's acceleration ``u_model = û_k + K^P (x̂_k − x) + K^V (ẋ̂_k − ẋ)``
with the stiffness ``K^P`` clamped to the robot's safe range and the damping recomputed from it
(:mod:`teleassist.control.impedance`), fused with the operator's acceleration
``u_op = K_op (p_op − x) + D_op (v_op − ẋ)`` as a product of Gaussians
(:mod:`teleassist.control.sharing`), then handed to the QP layer as hand acceleration targets.

Phase: φ advances with progress, not only with the clock: at full speed while the hands are within
``progress_tolerance[0]`` standard deviations (Mahalanobis distance) of the components the
demonstrations were in at φ, at ``min_rate`` of it beyond ``progress_tolerance[1]`` (linear in
between; never quite stopped, so a hand that cannot be where the demonstrations were, e.g. a valve
that turned less, does not deadlock the task), so a
held-up operator (or a stiff valve) does not make the plan run away, and a precise phase (grasp,
turn) waits for the hand where a loose one (approach) does not.

Stiffness units: the LQT's gains are per unit mass [1/s²]. The robot configuration's safe range
[N/m] is divided by the hands' effective mass (trace of the operational-space inertia at the
default posture / 3) to clamp them; logged stiffness is reported in N/m (× that mass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pinocchio as pin

from .control.impedance import damping_from_stiffness, impedance_from_gains
from .control.sharing import MODES, AuthorityArbiter, operator_acceleration
from .errors import InputError
from .frames import Frame, StateLayout

__all__ = ["Assistant", "AssistantOutput", "TaskModel"]


@dataclass
class TaskModel:
    """A learned task: the TP-GMM, its time model, the gripper per component and the settings.

    Attributes:
        tpgmm: fitted :class:`teleassist.learn.TPGMM` over the state ``[x_1..x_H, ẋ_1..ẋ_H]``.
        time_prior, time_mean, time_var: (K,) the components' Gaussians over the phase φ ∈ [0, 1].
        grip: (K,) mean gripper state of each component (1 closed, 0 open).
        hands: the robot hands the state is about, in order.
        frame_names: the frames, in the TP-GMM's order.
        dt: step of the demonstrations and of the MPC [s]; duration: nominal task duration [s].
        horizon, replan_every, control_weight, progress_tolerance, operator_variance, ramp_time:
            from the task file's ``[model]`` and ``[sharing]`` tables.
    """

    tpgmm: Any
    time_prior: np.ndarray
    time_mean: np.ndarray
    time_var: np.ndarray
    grip: np.ndarray
    hands: tuple[str, ...]
    frame_names: tuple[str, ...]
    dt: float
    duration: float
    horizon: int = 80
    replan_every: int = 20
    control_weight: float = 0.05
    progress_tolerance: tuple[float, float] = (2.0, 4.0)
    min_rate: float = 0.2
    load_compensation: float = 0.0
    operator_variance: float = 4.0
    ramp_time: float = 0.5
    task_name: str = ""

    @property
    def layout(self) -> StateLayout:
        return StateLayout(len(self.hands), 3, 2)

    @property
    def n_components(self) -> int:
        return int(self.time_mean.shape[0])

    @classmethod
    def fit(cls, task: Any, demos: Sequence[Any]) -> "TaskModel":
        """Learn a task's model from its demonstrations (``task.demonstrations(...)`` or recorded)."""
        from .learn import TPGMM, TimeModel

        ms = task.model
        tpgmm = TPGMM(ms.n_components, init=ms.init, reg=ms.reg).fit(demos)
        tm = TimeModel.fit(tpgmm)
        h = tpgmm.responsibilities
        grip_samples = np.concatenate([np.asarray(getattr(d, "grip", np.zeros(d.n_steps))) for d in demos])
        grip = (h @ grip_samples) / np.maximum(h.sum(axis=1), 1e-300)
        duration = float(np.mean([d.t[-1] - d.t[0] for d in demos]))
        return cls(
            tpgmm=tpgmm,
            time_prior=np.asarray(tm.priors, float),
            time_mean=np.asarray(tm.means, float),
            time_var=np.asarray(tm.variances, float),
            grip=grip,
            hands=tuple(task.hands),
            frame_names=tuple(task.frame_names),
            dt=ms.dt,
            duration=duration,
            horizon=ms.horizon,
            replan_every=ms.replan_every,
            control_weight=ms.control_weight,
            progress_tolerance=tuple(ms.progress_tolerance),
            min_rate=ms.min_rate,
            load_compensation=ms.load_compensation,
            operator_variance=task.sharing.operator_variance,
            ramp_time=task.sharing.ramp_time,
            task_name=task.name,
        )

    # -- phase → components ---------------------------------------------------------------------

    def _log_weights(self, phase: np.ndarray) -> np.ndarray:
        phi = np.asarray(phase, float).reshape(-1)
        with np.errstate(divide="ignore"):
            return (
                np.log(self.time_prior)[:, None]
                - 0.5 * (phi[None, :] - self.time_mean[:, None]) ** 2 / self.time_var[:, None]
                - 0.5 * np.log(2 * np.pi * self.time_var)[:, None]
            )

    def sequence(self, phase: float, T: int, rate: float = 1.0) -> np.ndarray:
        """State sequence s (T,) from phase φ over T steps of dt at ``rate`` × the nominal speed."""
        phis = np.clip(phase + rate * np.arange(T) * self.dt / self.duration, 0.0, 1.0)
        return np.argmax(self._log_weights(phis), axis=0)

    def grip_at(self, phase: float) -> float:
        """Expected gripper state at phase φ (time-based responsibilities × components' grip)."""
        lw = self._log_weights(np.array([phase]))[:, 0]
        w = np.exp(lw - lw.max())
        return float(w @ self.grip / w.sum())

    # -- persistence ----------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Save as ``.npz`` (arrays + a JSON header; no pickle)."""
        import json

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        t = self.tpgmm
        header = dict(
            hands=list(self.hands),
            frame_names=list(self.frame_names),
            dt=self.dt,
            duration=self.duration,
            horizon=self.horizon,
            replan_every=self.replan_every,
            control_weight=self.control_weight,
            progress_tolerance=list(self.progress_tolerance),
            min_rate=self.min_rate,
            load_compensation=self.load_compensation,
            operator_variance=self.operator_variance,
            ramp_time=self.ramp_time,
            task_name=self.task_name,
            reg=float(t.reg),
            init=t.init,
        )
        np.savez(
            path,
            header=np.array(json.dumps(header)),
            priors=t.priors,
            means=t.means,
            covariances=t.covariances,
            time_prior=self.time_prior,
            time_mean=self.time_mean,
            time_var=self.time_var,
            grip=self.grip,
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TaskModel":
        import json

        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
            header = json.loads(str(z["header"]))
            arrays = {k: np.asarray(z[k]) for k in ("priors", "means", "covariances", "time_prior", "time_mean", "time_var", "grip")}
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f"{path}: not a teleassist model file ({err})") from None
        from .learn import TPGMM

        tp = TPGMM.from_parameters(
            arrays["priors"], arrays["means"], arrays["covariances"], dt=float(header["dt"]), reg=header["reg"], init=header["init"]
        )
        return cls(
            tpgmm=tp,
            time_prior=arrays["time_prior"],
            time_mean=arrays["time_mean"],
            time_var=arrays["time_var"],
            grip=arrays["grip"],
            hands=tuple(header["hands"]),
            frame_names=tuple(header["frame_names"]),
            dt=float(header["dt"]),
            duration=float(header["duration"]),
            horizon=int(header["horizon"]),
            replan_every=int(header["replan_every"]),
            control_weight=float(header["control_weight"]),
            progress_tolerance=tuple(header["progress_tolerance"]),
            min_rate=float(header.get("min_rate", 0.2)),
            load_compensation=float(header.get("load_compensation", 0.0)),
            operator_variance=float(header["operator_variance"]),
            ramp_time=float(header["ramp_time"]),
            task_name=header.get("task_name", ""),
        )


@dataclass
class AssistantOutput:
    """One tick's result: torques [N·m], gripper requests and the internals worth logging."""

    tau: np.ndarray
    grasp: dict[str, bool]
    internals: dict[str, np.ndarray]
    qp: Any = None


@dataclass
class _Plan:
    t0: float
    zeta: np.ndarray  # (T, d)
    u: np.ndarray  # (T-1, D)
    Sigma_u: np.ndarray  # (T-1, D, D)
    K: np.ndarray  # (n, D, D) clamped stiffness for the first n steps [1/s²]
    Dm: np.ndarray  # (n, D, D) damping [1/s]
    raw_eig: np.ndarray  # (n, D) eigenvalues of the unclamped stiffness


class Assistant:
    """Shared-autonomy controller for one task on one robot.

    Args:
        model: the learned :class:`TaskModel`.
        robot: a :class:`teleassist.robot.Robot` (its hands must include the model's hands).
        mode: ``"teleop"``, ``"autonomous"`` or ``"shared"``.
        control_dt: inner-loop period [s].
        solver: QP solver name for :class:`teleassist.robot.QPInverseDynamics` (default: its own).
    """

    def __init__(
        self,
        model: TaskModel,
        robot: Any,
        mode: str = "shared",
        control_dt: float = 1e-3,
        solver: str | None = None,
        orientation_stiffness: float = 100.0,
        orientation_damping: float = 20.0,
    ) -> None:
        from .control.lifted import double_integrator
        from .robot import QPInverseDynamics

        if mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
        self.model = model
        self.robot = robot
        self.mode = mode
        self.control_dt = float(control_dt)
        self.hands = [robot.hand(h) for h in model.hands]
        self.H = len(self.hands)
        self.D = 3 * self.H
        if getattr(robot, "floating_base", False):
            # whole body on its feet: the floating-base QP with contact wrenches (same interface)
            from .robot.wholebody import WholeBodyQP

            kwargs = {} if solver is None else {"solver": solver}
            self.qp = WholeBodyQP(robot, control_dt=control_dt, **kwargs)
        else:
            self.qp = QPInverseDynamics(robot) if solver is None else QPInverseDynamics(robot, solver=solver)
        self.A, self.B = double_integrator(self.D, model.dt)
        self.R = model.control_weight * np.eye(self.D)
        self.data = robot.model.createData()
        self.m_eff = self._effective_mass()
        k_min, k_max = robot.stiffness_range
        self.k_range = (k_min / self.m_eff, k_max / self.m_eff)  # [1/s²]
        self.K_op = robot.teleop_stiffness / self.m_eff * np.eye(self.D)
        self.D_op = damping_from_stiffness(self.K_op, ratio=1.0)
        self.replan_ticks = max(1, int(round(model.replan_every)))
        self.orientation_gains = (float(orientation_stiffness), float(orientation_damping))
        # orientation of each hand held at the default posture's
        pin.forwardKinematics(robot.model, self.data, robot.q_default)
        self.rotation_ref = [robot.hand_placement(self.data, h).rotation.copy() for h in self.hands]
        self.reset()

    # -- state ----------------------------------------------------------------------------------

    def reset(self, phase: float = 0.0) -> None:
        """Forget the plan and the scene; start the task at ``phase``."""
        self.phase = float(phase)
        self.tick = 0
        self.plan: _Plan | None = None
        self.frames: list[Frame] | None = None
        self._frame_key: np.ndarray | None = None
        self._world_components: tuple[np.ndarray, np.ndarray] | None = None
        self._nominal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._nominal_stale = True
        self.rate = 1.0
        self.progress_sigma = 0.0
        self.arbiter = AuthorityArbiter(self.mode, self.control_dt, self.model.ramp_time)
        self.last_op_position: np.ndarray | None = None
        self._model_grip = False
        self._last_grasp: dict[str, bool] = {}
        self._load = np.zeros(self.H)  # low-pass filtered vertical wrist force per hand [N]
        self.t_last_replan: float | None = None

    def _effective_mass(self) -> float:
        """Mean translational operational-space inertia of the hands at the default posture [kg]."""
        m, d = self.robot.model, self.data
        q = self.robot.q_default
        pin.computeJointJacobians(m, d, q)
        pin.framesForwardKinematics(m, d, q)
        M = pin.crba(m, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        masses = []
        for h in self.hands:
            J = pin.getFrameJacobian(m, d, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:3]
            Lam = np.linalg.inv(J @ np.linalg.solve(M, J.T))
            masses.append(np.trace(Lam) / 3.0)
        return float(np.mean(masses))

    def set_frames(self, frames: Mapping[str, Any] | Sequence[Any]) -> None:
        """The scene's frames: a mapping name → pose (``pin.SE3`` or (R, p)) or a sequence in order.

        A change larger than 1 mm (or 1e-3 in a rotation entry) is taken into account at the next replan.
        """
        if isinstance(frames, Mapping):
            missing = [n for n in self.model.frame_names if n not in frames]
            if missing:
                raise InputError(f"frames: missing {missing}; the model needs {list(self.model.frame_names)}")
            poses = [frames[n] for n in self.model.frame_names]
        else:
            poses = list(frames)
            if len(poses) != len(self.model.frame_names):
                raise InputError(f"frames: expected {len(self.model.frame_names)} poses, got {len(poses)}")
        layout = self.model.layout
        new = [Frame.from_pose(p, layout=layout, name=n) for p, n in zip(poses, self.model.frame_names)]
        key = np.concatenate([np.concatenate([f.A.ravel(), f.b]) for f in new])
        if not np.all(np.isfinite(key)):
            raise InputError("frames: NaN or inf in a frame pose")
        if self._frame_key is not None and np.max(np.abs(key - self._frame_key)) < 1e-3:
            return
        self.frames = new
        self._frame_key = key
        self._world_components = None  # recomputed when needed for the new frames
        self._nominal_stale = True  # the displayed whole-task plan is redone at the next replan

    # -- kinematics -----------------------------------------------------------------------------

    def hand_state(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """ζ = [x_1..x_H, ẋ_1..ẋ_H] of the model's hands [m, m/s] (world)."""
        m, d = self.robot.model, self.data
        pin.forwardKinematics(m, d, q, v)
        x = np.empty(self.D)
        xd = np.empty(self.D)
        for i, h in enumerate(self.hands):
            pin.updateFramePlacement(m, d, h.tool_frame_id)
            x[3 * i : 3 * i + 3] = d.oMf[h.tool_frame_id].translation
            xd[3 * i : 3 * i + 3] = pin.getFrameVelocity(m, d, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED).linear
        return np.concatenate([x, xd])

    # -- slow rate: planning --------------------------------------------------------------------

    def _solve(self, zeta: np.ndarray, phase: float, T: int):
        from .control.lqt import solve_lqt

        # a slower phase is the demonstration played slower: the sequence stretches and the
        # demonstrated velocities shrink by the phase rate (a hand held up does not drift on)
        s = self.model.sequence(phase, T, self.rate)
        mu, Q = self.model.tpgmm.targets(self.frames, s)
        if self.rate < 1.0:
            mu = mu.copy()
            mu[:, :, self.D :] *= self.rate
        return solve_lqt(mu, Q, self.R, zeta, self.A, self.B, method="recursive")

    def _components_in_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The components' hand positions in the world for the current frames (cached): the
        product over the frames ``∏_j N(A_j μ_k^(j) + b_j, A_j Σ_k^(j) A_jᵀ)`` (what the LQT tracks),
        position marginal: means (K, D) [m] and precisions (K, D, D) [1/m²]."""
        if self._world_components is None:
            means, covs = self.model.tpgmm.in_world(self.frames)
            Pm = np.linalg.inv(covs[:, : self.D, : self.D])
            self._world_components = (means[:, : self.D], 0.5 * (Pm + np.swapaxes(Pm, -1, -2)))
        return self._world_components

    def _active(self, x: np.ndarray, phase: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Components active at φ (time weight ≥ a tenth of the largest), their log time weights
        and the squared Mahalanobis distances [σ²] of the hands' positions ``x`` to them, under
        the model's prediction for the current frames (the product over frames)."""
        means, precisions = self._components_in_world()
        lw = self.model._log_weights(np.array([phase]))[:, 0]
        active = np.flatnonzero(lw >= lw.max() + math.log(0.1))
        diff = x[None, :] - means[active]
        m2 = np.einsum("ki,kij,kj->k", diff, precisions[active], diff)
        return active, lw[active], np.maximum(m2, 0.0)

    def progress_distance(self, x: np.ndarray, phase: float) -> float:
        """RMS Mahalanobis distance per dimension [σ], ``sqrt(m² / D)``, of the hands' positions to
        the components active at ``phase`` (about 1 for a point drawn from the demonstrations,
        whatever D).

        The distance is the smallest over the active components (between two components the hand
        may be near either). It is small when the hand is where the demonstrations were at φ.
        """
        return self._distance(self._active(x, phase))

    def _distance(self, act) -> float:
        return float(np.sqrt(act[2].min() / self.D))

    def _grip(self, act) -> float:
        active, lw, m2 = act
        logit = lw - 0.5 * m2
        w = np.exp(logit - logit.max())
        return float(w @ self.model.grip[active] / w.sum())

    def grip_state(self, x: np.ndarray, phase: float) -> float:
        """Expected gripper state [0, 1] given the phase *and* where the hands are.

        Among the components active at φ, each weighs by its time weight times the likelihood of
        the hands' positions: the gripper closes (or opens) where the demonstrations did, not when
        the clock says so, so a hand that lags at the end of a turn keeps holding until it is there.
        """
        return self._grip(self._active(x, phase))

    def _advance_phase(self, t: float, zeta: np.ndarray) -> float:
        """Move φ forward by the elapsed time, slowed when the hands are far (in σ) from where the
        demonstrations were at φ: full speed below ``progress_tolerance[0]``, stopped above
        ``progress_tolerance[1]``."""
        if self.t_last_replan is None:
            self.t_last_replan = t
            return 1.0
        dt = max(0.0, t - self.t_last_replan)
        self.t_last_replan = t
        m0, m1 = self.model.progress_tolerance
        self.progress_sigma = self.progress_distance(zeta[: self.D], self.phase)
        rate = float(np.clip((m1 - self.progress_sigma) / (m1 - m0), self.model.min_rate, 1.0))
        self.phase = min(1.0, self.phase + rate * dt / self.model.duration)
        return rate

    def _nominal_plan(self, zeta: np.ndarray) -> None:
        """The rest of the task planned from ``zeta`` at the current phase for the current frames
        (for display: the planned distribution's mean and σ over the phase, logged as
        ``plan_mean``/``plan_std``); redone when the frames move."""
        T = max(2, int(math.ceil((1.0 - self.phase) * self.model.duration / self.model.dt)) + 1)
        rate, self.rate = self.rate, 1.0
        plan = self._solve(zeta, self.phase, T)
        self.rate = rate
        var = np.einsum("tii->ti", np.asarray(plan.Sigma_zeta)[:, : self.D, : self.D])
        phases = self.phase + np.arange(T) * self.model.dt / self.model.duration
        self._nominal = (phases, np.asarray(plan.zeta)[:, : self.D].copy(), np.sqrt(np.maximum(var, 0.0)))
        self._nominal_stale = False

    def _nominal_at(self, phase: float) -> tuple[np.ndarray, np.ndarray]:
        phases, mean, std = self._nominal
        i = int(np.clip(np.searchsorted(phases, phase), 0, len(phases) - 1))
        return mean[i].reshape(self.H, 3), std[i].reshape(self.H, 3)

    def replan(self, t: float, zeta: np.ndarray) -> None:
        if self.frames is None:
            raise InputError("set_frames(...) must be called before the first step")
        if self._nominal is None or self._nominal_stale:
            self._nominal_plan(zeta)
        self.rate = self._advance_phase(t, zeta)
        T = self.model.horizon
        plan = self._solve(zeta, self.phase, T)
        n = min(T - 1, int(math.ceil(self.replan_ticks * self.control_dt / self.model.dt)) + 2)
        K = np.empty((n, self.D, self.D))
        Dm = np.empty_like(K)
        raw = np.empty((n, self.D))
        for k in range(n):
            imp = impedance_from_gains(plan.gains[k], *self.k_range)
            K[k], Dm[k], raw[k] = imp.stiffness, imp.damping, imp.raw_eigenvalues
        self.plan = _Plan(t, np.asarray(plan.zeta), np.asarray(plan.u), np.asarray(plan.Sigma_u), K, Dm, raw)

    # -- fast rate --------------------------------------------------------------------------------

    def _operator_input(self, command: Any, zeta: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, dict]:
        """(u_op, Σ_op, grasp flags) from an operator command (``None`` = link down)."""
        if command is None:
            return None, None, {}
        hands = getattr(command, "hands", None)
        if not hands:
            return None, None, {}
        p = np.empty(self.D)
        v = np.empty(self.D)
        grasp = {}
        for i, h in enumerate(self.model.hands):
            hc = hands.get(h)
            if hc is None:  # the operator does not drive this hand: hold where it is
                p[3 * i : 3 * i + 3] = zeta[3 * i : 3 * i + 3]
                v[3 * i : 3 * i + 3] = 0.0
                continue
            p[3 * i : 3 * i + 3] = hc.position
            vel = getattr(hc, "velocity", None)
            v[3 * i : 3 * i + 3] = 0.0 if vel is None else vel
            g = getattr(hc, "grasp", None)
            if g is not None:
                grasp[h] = bool(g)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return None, None, {}  # never pass a bad command on: treat as link down
        self.last_op_position = p.copy()
        u_op = operator_acceleration(p, v, zeta[: self.D], zeta[self.D :], self.K_op, self.D_op)
        Sigma = self.model.operator_variance * np.eye(self.D)
        cov = getattr(command, "covariance", None)
        if isinstance(cov, Mapping):
            cov = np.stack([np.asarray(cov[h], float) if h in cov else np.zeros((3, 3)) for h in self.model.hands])
        if cov is not None:
            C = np.asarray(cov, dtype=float)
            if C.ndim == 0:
                C = float(C) * np.eye(self.D)
            elif C.shape == (self.H, 3, 3):
                C = _block_diag(C)
            if C.shape == (self.D, self.D) and np.all(np.isfinite(C)):
                Sigma = Sigma + self.K_op @ C @ self.K_op.T
        return u_op, Sigma, grasp

    def step(
        self, t: float, q: np.ndarray, v: np.ndarray, command: Any = None, wrist_forces: Mapping[str, np.ndarray] | None = None
    ) -> AssistantOutput:
        """One control tick at time ``t`` [s] from the measured (q, q̇) and the operator's command.

        ``wrist_forces``: hand name → (3,) force [N, world] that the held object exerts on the
        hand (the wrist force/torque sensor). With the model's ``load_compensation`` gain g > 0 its
        vertical part (the load's weight), low-pass filtered over 0.2 s, is fed forward:
        ``τ += −g J_handᵀ [0, 0, f_z]`` (then clipped to the torque limits), so a held box does not
        sag on the stiffness. Horizontal forces are not fed forward: between two hands holding one
        rigid object they are internal forces, and feeding them back would only squeeze harder.
        """
        from .robot import HandTarget

        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        zeta = self.hand_state(q, v)
        if self.plan is None or self.tick % self.replan_ticks == 0:
            self.replan(t, zeta)
        self.tick += 1
        plan = self.plan
        tau_k = (t - plan.t0) / self.model.dt
        k = int(min(max(tau_k, 0.0), plan.u.shape[0] - 1))
        a = min(max(tau_k - k, 0.0), 1.0)
        kk = min(k, plan.K.shape[0] - 1)
        zeta_ref = (1 - a) * plan.zeta[k] + a * plan.zeta[min(k + 1, plan.zeta.shape[0] - 1)]
        K, Dm = plan.K[kk], plan.Dm[kk]
        x, xd = zeta[: self.D], zeta[self.D :]
        u_model = plan.u[k] + K @ (zeta_ref[: self.D] - x) + Dm @ (zeta_ref[self.D :] - xd)
        u_op, Sigma_op, op_grasp = self._operator_input(command, zeta)

        if self.mode == "teleop" and u_op is None:
            # link down in pure teleoperation: hold the last commanded pose
            hold = x if self.last_op_position is None else self.last_op_position
            u_op_hold = operator_acceleration(hold, np.zeros(self.D), x, xd, self.K_op, self.D_op)
            fusion = self.arbiter.command(u_op_hold, plan.Sigma_u[k], None, None)
            u = u_op_hold
            K_exec = self.K_op
            authority = 0.0
        else:
            fusion = self.arbiter.command(u_model, plan.Sigma_u[k], u_op, Sigma_op)
            u = fusion.u
            K_exec = self.K_op if self.mode == "teleop" else K
            authority = fusion.authority_level

        # gripper: the model's phase in autonomous mode; the operator's flags where it gives them
        # the gripper changes only where the demonstrations were (within progress_tolerance[1]);
        # far from them it keeps its state: never closes in the air, never drops what it holds
        act = self._active(x, self.phase)  # once for both (progress_distance, grip_state)
        if self._distance(act) <= self.model.progress_tolerance[1]:
            self._model_grip = self._grip(act) > 0.5
        model_grip = self._model_grip
        grasp = {}
        for h in self.model.hands:
            if self.mode == "autonomous":
                grasp[h] = model_grip
            elif self.mode == "teleop":
                # link down: keep the gripper as the operator last left it
                grasp[h] = op_grasp.get(h, False) if u_op is not None else self._last_grasp.get(h, False)
            else:
                # shared: close when either asks (the world checks the hand is at the handle),
                # open only when both agree: nothing is dropped on a late or mistaken request
                op = op_grasp.get(h) if u_op is not None else None
                grasp[h] = model_grip if op is None else (op or model_grip)
        self._last_grasp = grasp

        targets = {}
        for i, h in enumerate(self.hands):
            targets[h.name] = HandTarget(
                acceleration=u[3 * i : 3 * i + 3],
                rotation=self.rotation_ref[i],
                angular_stiffness=self.orientation_gains[0],
                angular_damping=self.orientation_gains[1],
            )
        result = self.qp.step(q, v, targets)
        tau = np.asarray(result.tau, dtype=float)
        if self.model.load_compensation > 0.0:
            tau = self._compensate_load(q, tau, wrist_forces)
        nominal_mean, nominal_std = self._nominal_at(self.phase)
        internals = {
            "phase": np.array(self.phase),
            "authority": np.array(authority),
            "stiffness": (self.m_eff * np.stack([K_exec[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(self.H)])),
            "stiffness_full": self.m_eff * K_exec,
            "u_model": u_model,
            "u_command": u,
            "u_operator": np.full(self.D, np.nan) if u_op is None else u_op,
            # the operator's share of the executed acceleration, Λ u_op [m/s²] (0 when link down)
            "operator_share": np.zeros(self.D) if u_op is None else fusion.authority @ u_op,
            "plan_target": zeta_ref[: self.D].reshape(self.H, 3),
            "plan_mean": nominal_mean,
            "plan_std": nominal_std,
            "phase_rate": np.array(self.rate),
            "progress_sigma": np.array(self.progress_sigma),
            "plan_path": plan.zeta[:: max(1, plan.zeta.shape[0] // 10), : self.D][:10].reshape(-1, self.H, 3)
            if plan.zeta.shape[0] >= 10
            else np.repeat(plan.zeta[-1:, : self.D], 10, 0).reshape(-1, self.H, 3),
            "plan_sigma": np.sqrt(np.maximum(np.einsum("kii->ki", plan.Sigma_u[:1]), 0))[0],
            "grip_model": np.array(float(model_grip)),
            "qp_ok": np.array(float(result.status == "ok")),
        }
        internals["load"] = self._load.copy()
        return AssistantOutput(tau, grasp, internals, result)

    def _compensate_load(self, q: np.ndarray, tau: np.ndarray, wrist_forces: Mapping[str, np.ndarray] | None) -> np.ndarray:
        alpha = min(1.0, self.control_dt / 0.2)
        for i, h in enumerate(self.model.hands):
            f = None if wrist_forces is None else wrist_forces.get(h)
            fz = float(np.asarray(f, dtype=float).reshape(-1)[2]) if f is not None else 0.0
            if not math.isfinite(fz):
                fz = 0.0  # a bad sensor reading is ignored, never passed on
            self._load[i] += alpha * (fz - self._load[i])
        if not np.any(self._load):
            return tau
        m, d = self.robot.model, self.data
        pin.computeJointJacobians(m, d, q)
        extra = np.zeros(m.nv)
        for i, h in enumerate(self.hands):
            J = pin.getFrameJacobian(m, d, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:3]
            extra -= self.model.load_compensation * J[2] * self._load[i]
        return np.clip(tau + extra, -self.robot.tau_max, self.robot.tau_max)


def _block_diag(C: np.ndarray) -> np.ndarray:
    H = C.shape[0]
    out = np.zeros((3 * H, 3 * H))
    for i in range(H):
        out[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = C[i]
    return out
