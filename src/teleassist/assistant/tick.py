"""The fast rate: the assistant's control tick, the loop a real robot runs (it knows no simulator).

Inputs at every control tick (1 kHz): the measured joint state (q, q̇), the scene's frames (poses
of the robot base and of the object; they may move at any time) and the operator's command (or
``None`` when the link is down). Output: joint torques from the QP inverse-dynamics layer, the
gripper requests, and what happened inside (logged by whoever runs it).

Every ``replan_every`` ticks the tick advances the :class:`~teleassist.assistant.phase.Phase` and
asks the :class:`~teleassist.assistant.planner.Planner` for a plan from the measured hand state,
through a hand-over (:mod:`teleassist.assistant.worker`: in the tick's thread at a set latency, a
thread or a process; with a thread or a process the worker advances the phase too, and the
advanced phase arrives with the plan made from it); it never waits for one and uses the newest
finished plan. The plan's age
``t − t0`` [s] is logged every tick (``plan_age``) with its state (``plan_state``): 0 fresh (age ≤
``max_plan_age``), 1 tail (older: the tick tracks the rest of the last plan), 2 hold (past that plan's
end: the hands are held at its last point with its last stiffness, no feed-forward); it recovers
as soon as a plan arrives. Every tick, the
model's acceleration ``u_model = û_k + K^P (x̂_k − x) + K^V (ẋ̂_k − ẋ)`` with the stiffness
``K^P`` clamped to the robot's safe range and the damping recomputed from it
(:mod:`teleassist.control.impedance`) is fused with the operator's acceleration
(:mod:`teleassist.assistant.operator_input`) as a product of Gaussians
(:mod:`teleassist.control.sharing`), then handed to the QP layer as hand acceleration targets.

Stiffness units: the LQT's gains are per unit mass [1/s²]. The robot configuration's safe range
[N/m] is divided by the hands' effective mass (trace of the operational-space inertia at the
default posture / 3) to clamp them; logged stiffness is reported in N/m (× that mass).
"""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import pinocchio as pin

from ..control.impedance import clamp_stiffness, damping_from_stiffness, rate_limited_stiffness, split_hands
from .._kept import Kept
from ..control.sharing import MODES, AuthorityArbiter, operator_acceleration
from ..errors import InputError
from ..frames import Frame
from .collector import TickCollector
from .gripper import ModelGripper
from .held import ReleaseOrientation, WeldLeave, held_centres, rotation_errors, turn_with_held
from .intent import Disagreement, operator_position_covariance
from .loads import LoadCompensation
from .wrist import WristForces
from ._vec import norm as _norm
from .model import TaskModel
from .operator_input import OperatorReader
from .options import OptionPosterior

#: [s] after an option switch, the cross-fades into the other option's plans last this long
OPTION_SWITCH_FADE = 0.2
from .phase import Phase
from .planner import Plan, Planner
from . import _kernels
from ..threads import pin_blas_threads
from .worker import PlanJob, PlanResult, make_handover, prime

_log = logging.getLogger("teleassist.assistant")
_add_reduce = np.add.reduce
_max_reduce = np.maximum.reduce  # ndarray.max() without its Python wrapper (NaN propagates the same)
_F64 = np.dtype(np.float64)


def _f64c(x: Any) -> bool:
    """``x`` is a float64 C-contiguous ndarray (what the compiled kernels are called with)."""
    return type(x) is np.ndarray and x.dtype == _F64 and x.flags.c_contiguous


def _plan_step(plan, t: float, dt: float) -> tuple[int, float]:
    """The step k of ``plan`` (steps of ``dt`` [s] from ``plan.t0``) at time ``t`` [s], clamped to its
    steps, and the fraction a ∈ [0, 1] of the way to step k + 1: the read of ``Assistant._plan_at``,
    ``_plan_reference_at`` and the compiled ``plan_command``."""
    tau_k = (t - plan.t0) / dt
    k = int(min(max(tau_k, 0.0), plan.u.shape[0] - 1))
    return k, min(max(tau_k - k, 0.0), 1.0)


_HandTarget = None  # teleassist.robot.HandTarget, imported at the first tick (not with this module: numba)


def _hand_target_class():
    """``teleassist.robot.HandTarget``, imported once (a ``from ..robot import`` inside the tick
    went through the import machinery at every tick: ~1-2 µs, more under load)."""
    global _HandTarget
    from ..robot import HandTarget

    _HandTarget = HandTarget
    return HandTarget
_LWA = pin.LOCAL_WORLD_ALIGNED

#: ``plan_state`` values logged every tick
PLAN_FRESH, PLAN_TAIL, PLAN_HOLD = 0, 1, 2

__all__ = ["Assistant", "AssistantOutput"]


def _faded(u: np.ndarray, fade: tuple | None) -> tuple[np.ndarray, tuple | None]:
    """``u`` plus what is left of a linear fade ``(jump, left, n)`` (``left / n`` of ``jump``
    [m/s²]), and the fade's state for the next tick (``None`` once it is over)."""
    if fade is None:
        return u, None
    jump, left, n = fade
    return u + jump * (left / n), ((jump, left - 1, n) if left > 1 else None)


#: a scene frame farther than this from the world origin [m] is refused: a hand cannot reach it, and
#: it is what a unit error looks like (a valve 0.6 m away given in millimetres is 600 m away)
MAX_FRAME_DISTANCE = 10.0


def _rigid_pose(pose: Any, name: str) -> tuple:
    """The arguments of :meth:`Frame.from_pose` for a scene frame's pose (``pin.SE3``, ``(R, p)`` or a
    4 x 4 homogeneous matrix; the README's "pin.SE3 or (R, p)", of which ecad187 took only the first), checked: a rotation (RᵀR = I
    within 1e-6, det +1), finite, ``‖p‖`` ≤ :data:`MAX_FRAME_DISTANCE`. A TP-GMM frame may be any
    invertible map (:meth:`teleassist.frames.Frame.from_pose`), but a scene's frame is a rigid pose:
    on ecad187 a valve frame scaled by 2 or mirrored was taken without a word by a position model
    (the task learnt in metres replayed stretched or mirrored) and a pose 1 km away was reached for."""
    if hasattr(pose, "rotation") and hasattr(pose, "translation"):
        R, p = np.asarray(pose.rotation, float), np.asarray(pose.translation, float)
    elif isinstance(pose, (tuple, list)) and len(pose) == 2:
        R, p = np.asarray(pose[0], float), np.asarray(pose[1], float)
    elif np.shape(pose) == (4, 4) and np.array_equal(np.asarray(pose, float)[3], [0.0, 0.0, 0.0, 1.0]):
        R, p = np.asarray(pose, float)[:3, :3], np.asarray(pose, float)[:3, 3]
    else:
        raise InputError(f"frames: {name}: expected a pin.SE3, (R, p) or a 4 x 4 homogeneous matrix, got {type(pose).__name__} {np.shape(pose)}")
    if R.shape != (3, 3) or p.shape != (3,):
        raise InputError(f"frames: {name}: expected R (3, 3) and p (3,), got {R.shape} and {p.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
        raise InputError(f"frames: {name}: NaN or inf in the pose")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"frames: {name}: the rotation is not a rotation (RᵀR ≠ I or det < 0): {np.round(R, 6).tolist()}")
    if math.sqrt(float(p @ p)) > MAX_FRAME_DISTANCE:
        raise InputError(f"frames: {name}: {np.linalg.norm(p):.4g} m from the world origin (at most {MAX_FRAME_DISTANCE} m; metres expected)")
    return (pose,) if hasattr(pose, "rotation") else (R, p)  # a pose object goes on as it came (bit for bit)


@dataclass
class AssistantOutput:
    """One tick's result: torques [N·m], gripper requests and the internals worth logging."""

    tau: np.ndarray
    grasp: dict[str, bool]
    internals: dict[str, np.ndarray]
    qp: Any = None


class Assistant:
    """Shared-autonomy controller for one task on one robot.

    Args:
        model: the learned :class:`TaskModel`.
        robot: a :class:`teleassist.robot.Robot` (its hands must include the model's hands).
        mode: ``"teleop"``, ``"autonomous"`` or ``"shared"``.
        control_dt: inner-loop period [s].
        solver: QP solver name for :class:`teleassist.robot.QPInverseDynamics` (default: its own).
        orientation_stiffness [N·m/rad per unit inertia], orientation_damping: the hands'
            orientation law (each hand held at the default posture's orientation, or at the
            operator's commanded orientation, see below).
        max_angular_speed: [rad/s] the orientation target moves towards the commanded one at most
            this fast (a device's orientation that jumps, or a clutch press, is no torque step).
        planner_worker: where plans are made: ``"sync"`` (in the tick, handed over
            ``planner_latency`` [s] after the request: reproducible, the simulator's default with
            latency 0, i.e. the plan used in the tick that asks for it), ``"thread"`` or
            ``"process"`` (asynchronous: what runs live).
        max_plan_age: [s] a plan older than this is "behind": the tick tracks its tail, then holds.
        blas_threads: BLAS / LAPACK threads of the whole process, pinned at construction
            (:func:`teleassist.threads.pin_blas_threads`); ``None`` leaves them alone.
        warm_up: run the QP, the planner and the tick's own kernels once on throw-away copies at
            construction so the numba kernels are loaded before the first tick (they are compiled once per machine, cached).
        device: keyword arguments of the :class:`~teleassist.assistant.operator_input.OperatorReader`
            (rest reading of a still device: ``rest_radius`` [m], ``rest_time`` [s], ``rest_gain``...).
        torque_rate_weight: w_Δτ [1/(N·m)²] of the QP's torque-rate cost ½ w_Δτ ‖τ − τ⁻‖² (0: off).
            ``None``: the robot file's ``[qp] torque_rate_weight`` if nonzero, else
            :attr:`TORQUE_RATE_WEIGHT` (0.1) on a fixed base; the whole-body QP's own default standing.

    Operator command semantics: ``None`` = link down; ``engaged=False`` = clutch released, no input
    (shared: the model alone, authority 0; teleop: the hand holds the pose where the clutch was
    released); a device at rest is a weak vote in shared mode (see
    :mod:`teleassist.assistant.operator_input`).

    Orientation: the learned model is about hand positions only, so it has no say on the hands'
    orientation (an infinitely wide model Gaussian there: the product is the operator's). A hand
    whose command carries a ``rotation`` (engaged, teleop or shared) turns to it; without one, and
    in autonomous mode, it turns back to the default posture's orientation (shared: the model
    carries on; teleop: it keeps the last commanded one, as it holds its position). The target moves
    at most ``max_angular_speed``; the QP keeps the wrist within its joint limits.

    Hands as poses (a model with orientation, :attr:`TaskModel.pose_tpgmm`): the plans carry the
    hands' orientations (:class:`~teleassist.assistant.planner.Plan`). In autonomous and shared mode
    each hand's orientation target ``R̂`` and angular velocity ``ω̂`` are the plan's, and its angular
    acceleration is ``α_model = α̂ + K_r log(R̂ Rᵀ) + D_r (ω̂ − ω)`` with the feedforward α̂ and Σ̂_α
    from the plan (faded in at the start and averaged over a replan period as û and Σ̂_u), and the
    rotational stiffness ``K_r`` from the gains' rotational block, clamped to the robot's
    ``rotational_stiffness_range`` [N·m/rad] divided by the hands' effective rotational inertia
    (:attr:`I_eff` [kg·m²]), rate-limited by ``stiffness_rate`` as the stiffness is; ``D_r`` from it.
    Shared mode fuses it with the operator's rotation, ``α_op = k_o log(R_op Rᵀ) − d_o ω`` (the
    orientation law's gains) with the operator's variance (the mean of the hand's block of Σ_op, over
    ``ROTATION_LEVER``² to bring it to (rad/s²)²), as a product of Gaussians with its own authority ramp; teleop keeps the operator's orientation law above.
    Logged: ``rotation_target`` (the plan's), ``rotational_stiffness`` (H, 3, 3) [N·m/rad],
    ``u_angular`` (3H,) [rad/s²] and ``rotation_error`` (H,) [deg] (hand to target).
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
        planner_worker: str = "sync",
        planner_latency: float = 0.0,
        max_plan_age: float = 0.1,
        blas_threads: int | None = 1,
        warm_up: bool = True,
        device: Mapping[str, Any] | None = None,
        max_angular_speed: float = 2.0,
        torque_rate_weight: float | None = None,
    ) -> None:
        from ..robot import QPInverseDynamics

        if mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
        if blas_threads is not None:
            pin_blas_threads(blas_threads)
        self.model = model  # the active option's model (the model itself without options)
        self.task_model = model  # every option's (teleassist.assistant.options)
        self.robot = robot
        self.mode = mode
        self.control_dt = float(control_dt)
        self.hands = [robot.hand(h) for h in model.hands]
        self.H = len(self.hands)
        self.D = 3 * self.H
        self._floating = bool(getattr(robot, "floating_base", False))
        self.limit_forces = True  # put the wrist forces into the QP's joint-limit bounds
        self.grasp_retry = 0.2  # [s] teleop, shared: a close that did not take is tried again after this
        self.grasp_brake = 0.3  # [s] teleop: longest a close request holds the hand still (_grasp_brake)
        if getattr(robot, "floating_base", False):
            # whole body on its feet: the floating-base QP with contact wrenches (same interface)
            from ..robot.wholebody import WholeBodyQP

            kwargs = {} if solver is None else {"solver": solver}
            if torque_rate_weight is not None:
                kwargs["torque_rate_weight"] = torque_rate_weight
            self.qp = WholeBodyQP(robot, control_dt=control_dt, **kwargs)
            kwargs["control_dt"] = control_dt
        else:
            # the assistant's QP pulls τ towards its last command (qpid.py, "Torque rate"): in teleop a
            # held valve keeps the hand from following the operator's command, the wrist saturates
            # (its torque limits, 3-6.6 N·m, and its roll's position limit) and every change of
            # that active set was handed to the torso within 3 ms (valve_turn teleop, root seed
            # 7121606: 5.9-12.8 N·m per tick; nominal seed 7858312209457358635: 7.8 -> 0.68 N·m
            # with w_Δτ = 0.1, 7.0 with 0.02). A robot file's nonzero torque_rate_weight replaces it;
            # ``torque_rate_weight=`` (0: off) replaces both.
            if torque_rate_weight is None:
                w_dtau = robot.qp.get("torque_rate_weight", 0.0) or self.TORQUE_RATE_WEIGHT
            else:
                w_dtau = torque_rate_weight
            kwargs = {"torque_rate_weight": w_dtau} if solver is None else {"solver": solver, "torque_rate_weight": w_dtau}
            if model.pose_tpgmm is None or mode == "teleop":
                # the robot file's joint-limit avoidance (qpid.py) is for a pose model's own 6-D commands,
                # whose welded hold spends the arm's redundancy; a point model's hands turn freely (its rows
                # unchanged). Not in teleop: there the operator's orientation law drives the wrist, and the
                # term measured worse (valve_turn_pose teleop other_intent plain seed 0: 109.0 -> 103.2 deg,
                # a fail; notes/s19/wrist19.md)
                kwargs["limit_avoidance_margin"] = 0.0
            self.qp = QPInverseDynamics(robot, **kwargs)
        self._qp_kwargs = kwargs  # the warm-up's throw-away QP is built as this one (_warm_up)
        self.data = robot.model.createData()
        # live views of the hands' frame placements in self.data (never replaced): the numpy arrays
        # data.oMf[fid].translation / .rotation return, refreshed by every updateFramePlacement
        self._hand_translations = [self.data.oMf[h.tool_frame_id].translation for h in self.hands]
        self._hand_rotations = [self.data.oMf[h.tool_frame_id].rotation for h in self.hands]
        self.m_eff = self._effective_mass()
        self._push_scale = np.zeros(len(self.hands))  # per hand, the fraction of its push removed (_limit_push)
        self._f_lims: tuple | None = None  # (f_lim [N], (H,) f_lim, finite) the last _limit_push without limits read
        self._closed_at = np.full(len(self.hands), np.nan)  # per hand, t [s] its grasp closed (nan: open; _grasp_limits)
        self._summary: tuple | None = None  # (plan, plan_path, plan_sigma) of the last plan logged (_plan_summary)
        self._stiffness_logged: tuple | None = None  # (K, blocks, full) of the last stiffness logged (_logged_stiffness)
        self._nan_D = np.full(self.D, np.nan)  # template of a logged vector that is absent this tick (copied)
        k_min, k_max = robot.stiffness_range
        self.k_range = (k_min / self.m_eff, k_max / self.m_eff)  # [1/s²]
        self.pose = model.pose_tpgmm is not None  # the hands are poses: the plans carry orientations
        # shared, a pose model: when a command leaves the welded object (held.py; the task's [sharing] weld_* keys)
        self.weld_leave = WeldLeave(model.weld_leave_distance, model.weld_on_plane, model.weld_leave_trust)
        self.k_rot_range = None
        if self.pose:
            if model.options:
                raise InputError("model: a pose model (orientation) with options is not supported")
            self.I_eff = self._effective_inertia()  # [kg·m²]
            r_min, r_max = robot.rotational_stiffness_range
            self.k_rot_range = (r_min / self.I_eff, r_max / self.I_eff)  # [1/s²] per unit rotational inertia
        self.K_op = robot.teleop_stiffness / self.m_eff * np.eye(self.D)
        self.D_op = damping_from_stiffness(self.K_op, ratio=1.0)
        self.replan_ticks = max(1, int(round(model.replan_every)))
        self.start_fade_ticks = 2 * self.replan_ticks  # the first plan's feedforward fades in (plan_command)
        gain_steps = int(math.ceil(self.replan_ticks * self.control_dt / model.dt)) + 2
        self.planner = Planner(model, self.k_range, gain_steps, self.k_rot_range)
        self.planner_worker, self.planner_latency = planner_worker, float(planner_latency)
        self.max_plan_age = float(max_plan_age)
        if not (self.max_plan_age > 0):
            raise InputError(f"max_plan_age: expected > 0 s, got {max_plan_age!r}")
        self._blas_threads = 1 if blas_threads is None else int(blas_threads)
        self._handover = None
        reader_kwargs = {"filter_hz": model.command_filter_hz, **dict(device or {})}
        self.reader = OperatorReader(model.hands, self.control_dt, reindex=mode == "shared", **reader_kwargs)
        self.orientation_gains = (float(orientation_stiffness), float(orientation_damping))
        if not (math.isfinite(float(max_angular_speed)) and float(max_angular_speed) > 0):
            raise InputError(f"max_angular_speed: expected a finite number > 0 rad/s, got {max_angular_speed!r}")
        self.max_angular_speed = float(max_angular_speed)
        self.operator_trust_time = 0.05  # [s] low-pass of Σ_op⁻¹
        self._trust_alpha = min(1.0, self.control_dt / self.operator_trust_time)
        self.loads = LoadCompensation(robot, self.hands, model.load_compensation, self.control_dt)
        self.wrist = WristForces([h.name for h in self.hands], self.control_dt)  # read once per tick
        self.collector = TickCollector()  # CPython's cyclic collector off inside each tick (assistant.collector)
        # orientation of each hand held at the default posture's
        pin.forwardKinematics(robot.model, self.data, robot.q_default)
        self.rotation_ref = [robot.hand_placement(self.data, h).rotation.copy() for h in self.hands]
        self._warm = bool(warm_up)
        if warm_up:
            self._warm_up(solver)
        self.reset()

    def _warm_job(self) -> PlanJob:
        """A throw-away plan job (identity frames, the default posture at rest) to prime a worker."""
        eye = [Frame.from_pose(np.eye(3), np.zeros(3), layout=self.model.layout, name=n) for n in self.model.frame_names]
        zeta = self.hand_state(self.robot.q_default, np.zeros(self.robot.model.nv))
        return PlanJob(0.0, eye, zeta, 0.0, 1.0, 0.95)

    def _warm_up(self, solver: str | None) -> None:
        """Two QP steps, one plan and the arbiter's fusion on throw-away objects (this assistant's
        state untouched), so that every numba kernel a tick calls is compiled (or loaded from the
        cache) here, for the signatures the ticks call it with, and not inside a tick.

        The throw-away QP is built with this assistant's QP settings (``_qp_kwargs``: w_Δτ, the
        limit avoidance, the solver), and stepped twice: the first step of a QP has no τ⁻, so only
        the second reaches the torque-rate kernels (``torque_rate``, ``wb_torque_rate_terms``) and
        the whole-body QP's limit-disturbance filter. (One step with a default-built QP, as before,
        left them to the first ticks of a run: 2.9 s in tick 1 with no numba cache on disk.)"""
        from ..robot import HandTarget

        qp = type(self.qp)(self.robot, **self._qp_kwargs)
        q, v = self.robot.q_default, np.zeros(self.robot.model.nv)
        targets = {h.name: HandTarget(acceleration=np.zeros(3)) for h in self.hands}
        for _ in range(2):
            if getattr(qp, "_shift_kernel", False):  # with a held object's force on each hand: the bound shift's kernel too
                qp.step(q, v, targets, {h.name: np.array([0.0, 0.0, -1.0]) for h in self.hands})
            else:
                qp.step(q, v, targets)
        if hasattr(qp, "warm_clamped_posture"):  # reached in a tick only once a joint sits on a limit
            qp.warm_clamped_posture()
        eye = [Frame.from_pose(np.eye(3), np.zeros(3), layout=self.model.layout, name=n) for n in self.model.frame_names]
        planner = Planner(self.model, self.k_range, self.planner.gain_steps, self.k_rot_range)
        zeta = self.hand_state(q, v)
        planner.plan(0.0, eye, zeta, 0.0, 1.0)
        planner.nominal(eye, zeta, 0.95)  # the whole-task plan's kernels (a short one)
        _kernels.warm_up(self.D)  # the plan read's and the command filter's kernels
        # the shared fusion's compiled authority (control/_sharing_kernel), for the arrays a tick
        # hands it: Σ̂_u and Σ_op fresh (D, D) float64 arrays, as _replan_average and the reader make them
        # (whatever this assistant's mode: set_mode may switch it to shared)
        arbiter = AuthorityArbiter("shared", self.control_dt, self.model.ramp_time)
        arbiter.command(np.zeros(self.D), np.eye(self.D), np.zeros(self.D), np.eye(self.D))

    def close(self) -> None:
        """Stop the planner's worker (thread or process); the assistant can be reset and used again."""
        if self._handover is not None:
            self._handover.close()
            self._handover = None

    def __enter__(self) -> "Assistant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state ----------------------------------------------------------------------------------

    def reset(self, phase: float = 0.0) -> None:
        """Forget the plan and the scene; start the task at ``phase``."""
        top = self.task_model
        self.options: OptionPosterior | None = None
        self._option = 0  # the active option (index into task_model.options)
        self._force_replan = False
        if top.options:
            self.options = OptionPosterior(
                [top.option_model(i) for i in range(top.n_options)], top.option_prior, self.control_dt, evidence=top.option_evidence
            )
            self._option = self.options.active
            self.model = top.option_model(self._option)
        self._phase = Phase(self.model, phase)
        self.tick = 0
        self._push_scale[:] = 0.0
        self._closed_at[:] = np.nan
        self.qp.forget_last_command()  # the torque-rate term pulls towards this run's last τ, not the old run's
        self.close()  # a result in flight belongs to the old run
        self.planner.forget()  # a pose plan is linearised around the last one: not the old run's
        self._Kr_exec = self._Dr_exec = None  # the executed rotational stiffness [1/s²] and damping [1/s] (pose)
        self._ff_a = self._ff_Sa = None  # the last ticks' α̂ [rad/s²], Σ̂_α (pose, _replan_average_rot)
        self._rot_bump = None  # (jump [rad/s²], ticks left, ticks): the operator's rotation input ended (pose, shared)
        self._had_rot_input = False
        self._last_alpha = None
        self._pose_log = None  # (R̂ quaternions (H, 4), K_r [1/s²], α [rad/s²], errors [deg], rotation authority) of the last pose tick
        self._posture = None  # (key, q_from, q_to, t0 [s]) the QP's posture reference's ramp (pose, _pose_posture)
        if self.pose and hasattr(self.qp, "q_default"):
            self.qp.q_default = np.array(self.robot.q_default, dtype=float)
        self._handover = make_handover(self.planner_worker, self.planner, self.planner_latency, self._blas_threads)
        self._polled: PlanResult | None = None  # a worker's plan read in the last tick, installed in this one (_step)
        if self.planner_worker != "sync" and self._warm:
            prime(self._handover, self._warm_job())  # the worker's first plans on time in a paced loop
        self.plan_state = PLAN_FRESH
        self.last_plan_compute_time = float("nan")  # [s] wall time of the last plan's computation
        self.plan: Plan | None = None
        self.frames: list[Frame] | None = None
        self._frame_key: np.ndarray | None = None
        self._nominal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._nominal_stale = True
        self.arbiter = AuthorityArbiter(self.mode, self.control_dt, self.model.ramp_time)
        self.arbiter_rot = AuthorityArbiter(self.mode, self.control_dt, self.model.ramp_time)  # the rotations' (pose)
        self.last_op_position: np.ndarray | None = None
        self.reader.reset()
        # the hands' orientation targets (3, 3) (the default posture's until an operator turns them)
        self.rotation_target = [R.copy() for R in self.rotation_ref]
        self._rotation_checked: list = [None] * len(self.rotation_ref)  # the targets HandTarget.oriented last checked (step)
        self._rotation_at_ref = [True] * self.H
        self.gripper = ModelGripper(self.model)
        self._release_rot = ReleaseOrientation()  # a pose model's held hands at the release's orientation (held.py)
        self._close_wait = 0.0  # [s] a pose model's close not made with the hands at its hold (_close_wait_at_hold)
        self.disagreement = Disagreement(self.D, self.control_dt)
        # the model yielded to the operator with the object held: until the release, the phase
        # holds, the goal follows the operator and the gripper changes only on the operator's request
        self.yielded = False
        # after a yield the person let go of the object: the gripper is theirs until they close it
        # again (the model's own gripper does not re-close on its phase's "grip"; see step)
        self._gripper_handed = False
        self._bump = None  # bumpless transfer when the operator's input ends: (jump [m/s²], ticks left)
        self._had_input = False
        self._release_since: float | None = None  # [s] the model would have let go of the object since
        self._release_held = False  # its release waits for the operator (shared, yield on)
        self._e_I_last: np.ndarray | None = None  # the integral pull as commanded last tick [m]
        self._e_I_in: np.ndarray | None = None  # the array _pull_fade was given last tick
        self._e_I_fade: tuple | None = None  # (jump [m], ticks left, ticks) of a dropped pull
        self._last_u: np.ndarray | None = None
        self._K_exec: np.ndarray | None = None  # the executed (rate-limited) stiffness [1/s²]
        self._D_exec: np.ndarray | None = None
        # (plan, gain index) whose stiffness _K_exec equals (a copy of it, the rate limit not acting):
        # while plan_command reads the same one, executed_impedance has nothing to compare or limit
        self._K_settled: tuple | None = None
        self._K_source: tuple | None = None  # (plan, gain index) plan_command read this tick
        self._nominal_read: tuple | None = None  # (φ, the nominal, its mean and σ there) of the last _nominal_at
        self._previous_plan: Plan | None = None
        self._plan_tick = 0
        self._replan_time = 0.0
        self._advance_from: tuple | None = None  # (φ, t_last [s], option) a worker's phase advance started from (_install)
        self._commanded: tuple | None = None  # (ζ̂, û, Σ̂_u) plan_command gave last tick (before the start fade)
        self._fade_from: tuple | None = None  # (ζ̂ offset from the previous plan's [m, m/s], û, Σ̂_u) a cross-fade starts from
        self._fade_ticks = self.replan_ticks  # the current cross-fade's length [ticks]
        self._ff_u: np.ndarray | None = None  # (replan_ticks, D) the last ticks' û [m/s²] (_replan_average)
        self._ff_S: np.ndarray | None = None  # (replan_ticks, D, D) their Σ̂_u [(m/s²)²]
        self._plan_fit: tuple | None = None  # (plan, previous plan, fade start, ring, all float64 C-contiguous): _plan_command_compiled
        self._switch_fade_until = 0  # tick until which the cross-fades of an option switch last
        self._P_op: np.ndarray | None = None  # low-passed operator precision Σ_op⁻¹
        self._inv_Sigma_op, self._inv_P_op = Kept(np.linalg.inv), Kept(np.linalg.inv)  # Σ_op⁻¹ and the low-pass's inverse
        self._last_grasp: dict[str, bool] = {}
        self._held_hold: np.ndarray | None = None  # teleop, no input: where the hands are held [m] (step)
        self._yield_hold: np.ndarray | None = None  # shared, yielded, no input: the yielded goal g = μ_φ + e_Y held [m] (_yielded_hold)
        self._weld_left = False  # shared, a pose weld: the operator's command has left the welded object in this engagement (step)
        self._axial_scale = np.zeros(len(self.hands))  # teleop: per hand, the fraction r of its command along n̂ removed (_limit_axial)
        self._axes_key: np.ndarray | None = None  # the world means (K, D) _held_axes was computed from
        self._axes: np.ndarray | None = None  # (H, 3) n̂ per hand (nan: none)
        self._follow_undo: tuple | None = None  # shared: the model's gripper before it followed an operator's close
        self._grasp_retry_at: dict[str, float] = {}  # [s] teleop, shared: the next close attempt of a hand (_close_attempt)
        self._brake_from: dict[str, tuple] = {}  # teleop: hand -> (t [s], x [m], gave up) of its pending close
        self._braking: set[str] = set()  # teleop: the hands _grasp_brake holds this tick
        self._grasp_from: dict[str, tuple] = {}  # teleop: hand -> (t [s], x [m]) of its fresh grasp (_grasp_brake)
        self._was_held: dict[str, bool] = {}  # teleop: hand -> it held at the last _grasp_brake
        self._fading: set[str] = set()  # teleop: the fresh grasps whose operator command is being faded in
        self._last_x: np.ndarray | None = None  # the hands' measured positions at the last tick [m]
        self._changes_made = 0  # the task's gripper changes the executed gripper made (relocalise)
        self._mode_switched = False  # set_mode was called since the last tick (_mode_fade)
        self._mode_bump: tuple | None = None  # (jump [m/s²], ticks left, ticks)
        self._u_executed: np.ndarray | None = None  # the hands' command of the last tick [m/s²]
        self._orientation_scale = np.ones(len(self.hands))  # of the orientation law (held_orientation_gain)
        self._option_waited = 0.0  # [s] waited where the options part (option_hold)
        self.loads.reset()
        self.wrist.reset()

    def set_mode(self, mode: str) -> None:
        """Switch between ``teleop``, ``shared`` and ``autonomous`` between two ticks (the console's
        mode switch). The phase, the plan and the link ramp go on: returning to shared mode after a
        pause does not restart the task. Leaving teleop, where the phase did not drive the hands,
        the phase and the model's gripper are re-localised from the measured state
        (:meth:`relocalise`): the assistant carries on from where the person left the task."""
        if mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
        leaving_teleop = self.mode == "teleop" and mode != "teleop"
        if mode != self.mode:
            self._mode_switched = True  # the command's jump is faded out (_mode_fade)
            self._had_input, self._last_u, self._bump = False, None, None  # shared's own fade: from now on
            self._gripper_handed = False  # a mode switch says who has the gripper
            self._was_held, self._grasp_from = {}, {}  # a grasp held across the switch is not fresh (_grasp_brake)
        self.mode = mode
        if leaving_teleop and self._last_x is not None and self.frames is not None:
            self.relocalise()
        self.arbiter.mode = mode
        self.arbiter_rot.mode = mode
        self.reader.reindex = mode == "shared"  # a resting device follows the hand only when sharing

    def relocalise(self) -> float:
        """Put the phase and the model's gripper where the measured state says the task is.

        The task's gripper changes made so far (:attr:`changes_made`: the demonstrations' changes the
        executed gripper made where they made them) pick the segment of the task between two of
        them (the rest pose before the grasp and after the release look alike; what the gripper did
        tells them apart). Within it, from that segment's change to the hold of the next one, φ goes
        to the nearest point of the nominal path to the hands (:meth:`Phase.relocalise`); the
        model's gripper takes the segment's state (a close in the air, which grasped nothing, is
        undone: shared mode opens only when the model agrees, and it now does) and awaits the
        segment's next change; the plan is replaced at the next tick. Returns the new φ."""
        g = self.gripper
        changes, after = g.changes, g.after
        j = min(self._changes_made, len(changes))
        executed = bool(self._last_grasp.get(self.model.hands[0], False)) if self.model.hands else g.closed
        closed = bool(after[j - 1]) if j > 0 else (bool(not after[0]) if len(changes) else executed)
        lo = float(changes[j - 1]) if j > 0 else 0.0
        hi = float(g.limits[j]) if j < len(changes) else 1.0
        phase = self._phase.relocalise(self._last_x, lo, hi)
        g.closed, g.next, g.waited, g.passed = closed, j, 0.0, False
        g.e_I, g._x_wait, g._e_wait = None, None, None
        self._changes_made = j
        self._release_since, self._release_held = None, False
        self._nominal_stale = True
        self._force_replan = True
        _log.info("mode %s: phase re-localised to %.3f (gripper %s, change %d of %d)", self.mode, phase, "closed" if closed else "open", j, len(changes))
        return phase

    def _count_change(self, closed: bool, x: np.ndarray) -> None:
        """Teleop: the executed gripper made a change. It is the task's next one (:attr:`changes_made`)
        if it is the expected one and, for a close, the hands are within twice ``progress_tolerance[1]``
        σ per dimension of that change's hold (a close in the air grasps nothing; the person of
        valve_turn seed 0 closed 1.5 cm from the grasp hold, 2.8 σ: its spread is ~5 mm); a
        release after the counted close is the next change wherever it happens (the object is let go)."""
        g, k = self.gripper, self._changes_made
        if k >= len(g.changes) or bool(g.after[k]) != closed:
            return
        if closed and g.holds[k] >= 0:
            means, precisions = self._phase.components_in_world()
            d = x - means[g.holds[k]]
            if float(d @ precisions[g.holds[k]] @ d) / self.D > (2.0 * self.model.progress_tolerance[1]) ** 2:
                return
        self._changes_made = k + 1

    @property
    def changes_made(self) -> int:
        """How many of the demonstrations' gripper changes the executed gripper has made so far."""
        return self._changes_made

    @property
    def phase(self) -> float:
        """The task's phase φ ∈ [0, 1]."""
        return self._phase.phase

    @property
    def rate(self) -> float:
        """The phase's speed relative to the nominal one (``min_rate`` … 1)."""
        return self._phase.rate

    @property
    def progress_sigma(self) -> float:
        """The hands' distance to the demonstrations at the last replan [σ per dimension]."""
        return self._phase.progress_sigma

    TORQUE_RATE_WEIGHT = 0.1  # w_Δτ [1/(N·m)²] of the fixed-base QP (a 5 N·m step costs as much as a 1.6 m/s² hand error)

    PUSH_RELEASE = 0.1  # [s] τ_r: the push limit's factor s falls from 1 to 0 in no less (_limit_push)

    GRASP_GENTLE = 0.5  # [s] T_g: a fresh grasp's hand force limit is the robot's grasp_force_limit this long...
    GRASP_GENTLE_RAMP = 0.5  # [s] T_r: ...then rises linearly to hand_force_limit over this (_grasp_limits)

    GRASP_FADE_IN = 0.2  # [s] T_in: teleop: a fresh grasp is held at its grasp point, the operator's command faded in over this (_grasp_brake)
    GRASP_ACCEL = 1.0  # [m/s²] a_g: teleop: a braked hand's close also waits for its commanded acceleration ≤ a_g (step)
    GRASP_SETTLE_SPEED = 0.007  # [m/s] teleop: ...and for its speed ≤ this (a weld at 13.5 mm/s: 18.5 N at the handle at once)
    TELEOP_HOLD_LIMIT = 0.5  # f_h / f_lim: a teleoperated hand's limit on a held free object (no n̂) rises to f_h only (_grasp_limits)

    def _grasp_limits(self, t: float, closed: Mapping[str, bool], axes: np.ndarray | None = None) -> np.ndarray | None:
        """Per hand, the force limit f_lim,i [N] of :meth:`_limit_push` at time ``t`` [s]; ``closed``:
        hand name → its gripper holds (the gripper's report, else the request). ``None``: the robot's
        ``hand_force_limit`` for every hand (no ``grasp_force_limit``, or no fresh grasp).

        A gentle grasp, whoever commands the hand: for T_g = ``GRASP_GENTLE`` after a hand's grasp
        closes its limit is the robot's ``grasp_force_limit`` f_g, then it rises linearly to f_lim
        over T_r = ``GRASP_GENTLE_RAMP`` (no step in s: it falls at most Δt/τ_r per tick). Why: in
        teleoperation the person starts the turn ~0.2 s after the close with a submovement whose
        target leaves the handle along the valve's axis (1.7 cm) as much as along the rim, and the
        teleoperation spring pulls the handle with 25–36 N, 80–90 % of it across the rim where the
        valve cannot move (session 8's final, valve teleop dropout seed 921930182244289749: 34 N,
        29 N of it axial, 5 N tangential); the model's own grasps put 7–17 N on the handle, also
        mostly axial. The turn needs ~6 N along the rim; :meth:`_limit_push` removes only the part of
        the command along the force, so the tangential push that turns the valve is kept.

        In teleoperation, the person's pull on a held handle along the direction it cannot move
        is removed from the command itself (:meth:`_limit_axial`); session 10's limit of the whole
        teleoperated hold to 20 N (TELEOP_HOLD_LIMIT) also cut the turn's own push and lost turns
        (session 10's final, valve teleop dropout 20/20 on session 9's code → 18/20), so a hand on a
        constrained handle (``axes`` (H, 3), :meth:`_held_axes`: its row not nan) rises back to f_lim.
        A teleoperated hand on a free object (a lifted box: no n̂, nothing the push turns) keeps
        session 10's f_h = max(f_g, ``TELEOP_HOLD_LIMIT`` · f_lim) (20 N on talos_upper and talos) for
        the rest of the hold: without it the person's squeeze of the box grew to 25–31 N and a
        lift was lost (session 11's final, bimanual_reach teleop noisy_delayed seed
        7148364069257352841: lifted 4.0 cm with f_h, −0.6 cm without). Shared and autonomous hands
        (the model's own pushes) rise back to f_lim."""
        f_g = self.robot.grasp_force_limit
        if not math.isfinite(f_g):
            return None
        f_lim = self.robot.hand_force_limit
        limits = None  # made when a hand's limit differs from f_lim (most ticks: none)
        teleop = self.mode == "teleop"
        f_free = max(f_g, self.TELEOP_HOLD_LIMIT * f_lim)  # f_h
        fresh = False
        for i, h in enumerate(self.hands):
            if not closed.get(h.name, False):
                self._closed_at[i] = np.nan
                continue
            if math.isnan(self._closed_at[i]):
                self._closed_at[i] = t
            age = t - self._closed_at[i]
            free = teleop and axes is not None and not (axes[i, 0] == axes[i, 0])
            f_rise = f_free if free else f_lim
            if age <= self.GRASP_GENTLE:
                limit = f_g
            elif age < self.GRASP_GENTLE + self.GRASP_GENTLE_RAMP:
                w = (age - self.GRASP_GENTLE) / self.GRASP_GENTLE_RAMP
                limit = f_g + w * (f_rise - f_g)
            elif free:
                limit = f_rise  # a free object held on in teleop: f_h for the rest of the hold
            else:
                continue
            if limits is None:
                limits = np.full(len(self.hands), f_lim)
            limits[i] = limit
            fresh = True
        return limits if fresh else None

    def _limit_push(self, u: np.ndarray, wrist_forces: Mapping[str, np.ndarray] | None,
                    filtered: Mapping[str, np.ndarray] | None = None, limits: np.ndarray | None = None) -> np.ndarray:
        """The command ``u`` (D,) [m/s²] with each hand's push on what it holds limited to the
        robot's ``hand_force_limit`` f_lim [N] (``[stiffness] force_limit``; ∞: ``u`` unchanged).

        f is the force the held object exerts on the hand (wrist sensor; ``wrist_forces``: hand name
        → (3,) [N, world], the tick's guarded raw reading, :class:`~teleassist.assistant.wrist.WristForces`),
        f̄ the same reading low-passed over 20 ms (``filtered``, :attr:`WristReading.filtered`;
        without it f̄ = f), f̂ = f̄/‖f̄‖. Above ½ f_lim the part of the hand's command that pushes
        against f̄, p = max(0, −f̂·u_h), is removed by the fraction s = (‖f̄‖ − ½ f_lim) / (½ f_lim)
        ∈ [0, 1] (continuous: no step in the command); above f_lim the hand is also made to give way
        along f̂ by κ (‖f‖ − f_lim) / m_eff, on the *raw* ‖f‖ (the immediate safety: not delayed by the
        filter), a force feedback with gain κ = 0.2 on the hands' effective mass (a rigid hold answers
        a change of commanded acceleration with about m_eff times it in force). Whatever the
        operator, the model or the sharing asks for, a robot standing on its feet cannot then be
        pulled over through its own hand (standing Talos, valve_turn teleop seed 2: ~100 N through
        the grasped handle tipped it over before). Per hand, the factor s is logged as ``push_limit``.
        ``limits`` (H,) [N]: per hand f_lim instead of the robot's (a fresh grasp's, :meth:`_grasp_limits`).

        s acts on the force of the same tick through a rigid hold: the loop force → s → command →
        force has a gain K = m_eff·p/(½ f_lim), above 1 once the removed push p is worth more than
        ½ f_lim. Two things keep it stable. (1) s falls by at most Δt/τ_r per tick (τ_r =
        ``PUSH_RELEASE`` [s]): an s that followed the raw reading both ways oscillated with period 2
        ticks (standing Talos, valve shared passive seed 6152666263337889155: s 0.32 ↔ 1.0, ‖f‖
        26 ↔ 47 N, torso yaw τ stepping 11.3 N·m every tick). (2) s and f̂ are read from f̄, not f:
        through the 20 ms low-pass (α = Δt/T_f = 0.05) the loop's pole is 1 − α(1 + K), inside the
        unit circle up to K = 39 and without sign change up to K = 19. With s from the raw reading
        (session 7) a large push made a relaxation cycle: s jumped up at once with the reading (0.63
        → 0.74 in one tick), removed 3.75 m/s² of push at once (torso yaw 6 N·m in one tick), the force
        fell 35 → 20 N, s crept back at Δt/τ_r and the force with it, every 10–40 ms (standing Talos,
        valve teleop noisy_delayed seed 2524374817027161662, 5.97 N·m); and the raw f̂ flipped between
        two directions 35° apart every tick (valve teleop out_of_range seed 1858609068346072299:
        torso yaw 24 N·m steps at a steady s). The filter delays the push's removal by ~20 ms
        (63 %); a push beyond f_lim meanwhile meets the raw give-way.
        """
        if limits is None:  # the robot's f_lim for every hand (built once per value)
            f_lim = self.robot.hand_force_limit
            cached = self._f_lims
            if cached is None or not (cached[0] == f_lim):
                cached = self._f_lims = (f_lim, np.full(len(self.hands), f_lim), math.isfinite(f_lim))
            f_lims, any_finite = cached[1], cached[2]
        else:
            f_lims, any_finite = limits, bool(np.isfinite(limits).any())
        scale = self._push_scale
        if not any_finite or not wrist_forces:
            scale[:] = 0.0
            return u
        u = np.array(u, dtype=float)
        release = self.control_dt / self.PUSH_RELEASE
        for i, h in enumerate(self.hands):
            f = wrist_forces.get(h.name)
            f_lim = float(f_lims[i])
            f_on = 0.5 * f_lim
            if f is None or not math.isfinite(f_lim):
                scale[i] = 0.0
                continue  # no (good) reading: WristForces left it out
            n = _norm(f)
            f_dir = None if filtered is None else filtered.get(h.name)
            n_dir = n if f_dir is None else _norm(f_dir)
            s = max(min(1.0, (n_dir - f_on) / (f_lim - f_on)), scale[i] - release, 0.0)
            scale[i] = s
            if s <= 0.0 and n <= f_lim:
                continue
            if f_dir is not None and n_dir > 1e-9:
                f_hat = f_dir / n_dir
            elif n > 1e-9:
                f_hat = f / n
            else:
                continue
            u_h = u[3 * i : 3 * i + 3]
            push = -float(f_hat @ u_h)
            if push > 0.0 and s > 0.0:
                u_h += s * push * f_hat
            if n > f_lim:
                u_h += 0.2 * (n - f_lim) / self.m_eff * f_hat
        return u

    HELD_AXIS_RAMP = 0.1  # [s] the fraction r of a held hand's command along n̂ that is removed changes from 0 to 1 in this (_limit_axial)
    HELD_AXIS_PLANAR = 0.05  # λ_3 / λ_2 below which the demonstrations' held positions are taken to lie in a plane (_held_axes)

    def _held_axes(self, means: np.ndarray) -> np.ndarray:
        """Per hand, the direction n̂ (H, 3) [unit, world] along which what it holds does not move
        in the demonstrations (nan rows: none): the normal of the plane of the positions of the
        components in which the hand grips (``model.grip`` > ½; ``means`` (K, D) [m], the current
        frames'), when they lie in a plane: the least eigenvalue λ_3 of their covariance below
        ``HELD_AXIS_PLANAR`` λ_2 and λ_2 ≥ (5 mm)². A valve's handle moves on its rim: n̂ is the
        valve's axis. A lift (the held positions on a line) has no such normal."""
        if self._axes is not None and self._axes_key.shape == means.shape and np.array_equal(self._axes_key, means):
            return self._axes
        axes = np.full((self.H, 3), np.nan)
        grip = np.asarray(self.model.grip) > 0.5
        for i in range(self.H):
            P = means[grip, 3 * i : 3 * i + 3]
            if P.shape[0] < 3:
                continue
            w, V = np.linalg.eigh(np.cov(P.T))
            if w[1] >= 2.5e-5 and w[0] <= self.HELD_AXIS_PLANAR * w[1]:
                axes[i] = V[:, 0]
        self._axes, self._axes_key = axes, np.array(means)
        return axes

    def _yielded_hold(self, x: np.ndarray, means: np.ndarray, target: np.ndarray | None) -> np.ndarray | None:
        """Shared mode, the model yielded with the object held, the operator's input absent (clutch
        released, link down): where the yielded goal g = μ_φ + e_Y is held (D,) [m]. A hand whose
        held object has a constrained direction n̂ (:meth:`_held_axes`: a valve's handle; its
        gripper closed at the last tick) is held where it is at the first tick without input, the
        other hands at ``target`` (the operator's last commanded position, as before); fixed until
        the input comes back (the goal offset e_Y moves to it at ``goal_speed``, as it follows the
        operator, :meth:`Disagreement.goal_offset <teleassist.assistant.intent.Disagreement.goal_offset>`).
        Why: the person who turned the object to where *they* decided (the model yielded to them) and
        let go expects it to stay there. The last commanded position of a hand on a handle is off the
        handle's path (the reacting person's device lags the hand or leads it by up to ~10 cm): held
        as the goal, the spring drives the welded handle along its rim towards that point's nearest
        place, with the model's phase held (valve_turn_pose shared out_of_range plain seed 3 with
        grasp20's faster grasp: 110 deg -> 3 deg in 5 s with authority 0; other_intent plain seeds
        0 and 2 on main ea01383: 99.7 -> 113.7 and 99.4 -> 104.5 deg turned on with the clutch released).
        As the teleop hold (``_held_hold``), the person's next engagement takes the object from
        where they left it."""
        if self._yield_hold is None:
            pinned = self._pinned_hands(means)
            if not any(pinned):
                return target
            hold = np.array(x if target is None else target, dtype=float)
            for i in range(self.H):
                if pinned[i]:
                    hold[3 * i : 3 * i + 3] = x[3 * i : 3 * i + 3]
            self._yield_hold = hold
        return self._yield_hold

    def _leaving_weld(self, x_op: np.ndarray, x: np.ndarray, means: np.ndarray, precisions: np.ndarray) -> bool:
        """Shared mode, a pose model (the gripper holds the hand's whole pose: a 6-D weld), the
        gripper closed: does the operator command the hands *away* from what they hold rather than
        move it? :meth:`WeldLeave.leaving <teleassist.assistant.held.WeldLeave.leaving>` with the
        task's thresholds (:attr:`weld_leave`, the ``[sharing]`` keys ``weld_*``), the planes of
        :meth:`_held_axes` and the components where the gripper is closed."""
        return self.weld_leave.leaving(x_op, x, means, precisions, self._held_axes(means), np.asarray(self.model.grip) > 0.5)

    def _limit_axial(self, u: np.ndarray, held: Sequence[bool], means: np.ndarray) -> np.ndarray:
        """Teleoperation: the command ``u`` (D,) [m/s²] without the fraction r of each held hand's
        part along n̂ (:meth:`_held_axes`), u_h ← u_h − r (n̂·u_h) n̂; r rises to 1 over
        ``HELD_AXIS_RAMP`` [s] once the hand holds (``held`` (H,)) and falls back to 0 as fast once
        it lets go (no step in the command). Why: the person's target leaves a grasped valve's
        handle 1.6–4.4 cm along the valve's axis, where it cannot move, and the teleoperation spring
        pulls it there with 25–36 N (80–90 % of the handle's force), through the arm's coupled
        inertia drags it back along the rim and drives the arm into its joint stops (session 9's
        final: 4 of 5 failed valve teleop trials at −6 … −14° one second after the grasp). The push
        along the rim that turns the valve is untouched (a limit on the whole push along the
        measured force, session 10's 20 N hold, also cut the turn's push: slower, stuck turns)."""
        axes = self._held_axes(means)
        step = self.control_dt / self.HELD_AXIS_RAMP
        r = self._axial_scale
        out = None
        for i in range(self.H):
            n = axes[i]
            goal = 1.0 if (held[i] and n[0] == n[0]) else 0.0
            r[i] = min(r[i] + step, goal) if goal > r[i] else max(r[i] - step, goal)
            if r[i] > 0.0 and n[0] == n[0]:
                if out is None:
                    out = np.array(u, dtype=float)
                u_h = out[3 * i : 3 * i + 3]
                u_h -= r[i] * float(n @ u_h) * n
        return u if out is None else out

    def _effective_mass(self) -> float:
        """Mean translational operational-space inertia of the hands at the default posture [kg]."""
        return self._operational_inertia(slice(0, 3), self.data)

    def _effective_inertia(self) -> float:
        """The hands' effective rotational inertia at the default posture [kg·m²]: the mean over the
        hands of trace(Λ_ω) / 3, Λ_ω = (J_ω M⁻¹ J_ωᵀ)⁻¹ the angular operational-space inertia (as
        :meth:`_effective_mass` for the positions)."""
        return self._operational_inertia(slice(3, 6), self.robot.model.createData())

    def _operational_inertia(self, rows: slice, d) -> float:
        """Mean over the hands of trace(Λ) / 3, Λ = (J M⁻¹ Jᵀ)⁻¹ with J the ``rows`` (linear 0:3 or
        angular 3:6) of the hand's LOCAL_WORLD_ALIGNED frame Jacobian, at the default posture, computed
        in the pinocchio data ``d``."""
        m = self.robot.model
        q = self.robot.q_default
        pin.computeJointJacobians(m, d, q)
        pin.framesForwardKinematics(m, d, q)
        M = pin.crba(m, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        out = []
        for h in self.hands:
            J = pin.getFrameJacobian(m, d, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[rows]
            out.append(np.trace(np.linalg.inv(J @ np.linalg.solve(M, J.T))) / 3.0)
        return float(np.mean(out))

    def hand_pose_state(self) -> np.ndarray:
        """``[q_1..q_H, ω_1..ω_H]`` (7H,): the hands' orientations (unit quaternions x, y, z, w) and
        angular velocities [rad/s] (world) at the state of the last :meth:`hand_state`."""
        m, d = self.robot.model, self.data
        out = np.empty(7 * self.H)
        for i, h in enumerate(self.hands):
            out[4 * i : 4 * i + 4] = pin.Quaternion(self._hand_rotations[i]).coeffs()
            out[4 * self.H + 3 * i : 4 * self.H + 3 * i + 3] = pin.getFrameVelocity(m, d, h.tool_frame_id, _LWA).angular
        return out

    def set_frames(self, frames: Mapping[str, Any] | Sequence[Any], orientations: Mapping[str, Any] | None = None) -> None:
        """The scene's frames: a mapping name → pose (``pin.SE3``, (R, p) or 4 x 4) or a sequence in order.
        ``orientations``: name → rotation (3, 3), the grip by which that frame acts on a pose model's
        orientations (:class:`.pose.GripFrame`; a valve's handle grip, the scene's task parameter) where
        its pose's rotation would; at most one frame.

        A change larger than 1 mm (or 1e-3 in a rotation entry) is taken into account at the next replan.
        Each pose must be rigid and in reach (:func:`_rigid_pose`), else :class:`InputError` naming the frame.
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
        poses = [_rigid_pose(p, n) for p, n in zip(poses, self.model.frame_names)]
        new = [Frame.from_pose(*p, layout=layout, name=n) for p, n in zip(poses, self.model.frame_names)]
        key = np.concatenate([np.concatenate([f.A.ravel(), f.b]) for f in new])
        if orientations:
            from .pose import GripFrame

            unknown = [n for n in orientations if n not in self.model.frame_names]
            if unknown:
                raise InputError(f"orientations: unknown frames {unknown}; the model has {list(self.model.frame_names)}")
            new = [GripFrame(f.A, f.b, orientations[f.name], name=f.name) if f.name in orientations else f for f in new]
            key = np.concatenate([key] + [np.asarray(f.orientation, float).ravel() for f in new if hasattr(f, "orientation")])
        if not np.all(np.isfinite(key)):
            raise InputError("frames: NaN or inf in a frame pose")
        if self._frame_key is not None and self._frame_key.shape == key.shape and np.max(np.abs(key - self._frame_key)) < 1e-3:
            return
        self.frames = new
        self._frame_key = key
        self._phase.set_frames(new)
        if self.options is not None:
            self.options.set_frames(new)
        self._nominal_stale = True  # the displayed whole-task plan is redone at the next replan

    # -- kinematics -----------------------------------------------------------------------------

    def hand_state(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """ζ = [x_1..x_H, ẋ_1..ẋ_H] of the model's hands [m, m/s] (world)."""
        m, d = self.robot.model, self.data
        pin.forwardKinematics(m, d, q, v)
        zeta = np.empty(2 * self.D)
        D = self.D
        translations = self._hand_translations
        for i, h in enumerate(self.hands):
            fid = h.tool_frame_id
            pin.updateFramePlacement(m, d, fid)  # into data.oMf[fid]: its live view below
            zeta[3 * i : 3 * i + 3] = translations[i]
            zeta[D + 3 * i : D + 3 * i + 3] = pin.getFrameVelocity(m, d, fid, _LWA).linear
        return zeta

    # -- where the hands are with respect to the demonstrations ---------------------------------

    def _components_in_world(self) -> tuple[np.ndarray, np.ndarray]:
        return self._phase.components_in_world()

    def progress_distance(self, x: np.ndarray, phase: float) -> float:
        """RMS Mahalanobis distance per dimension [σ] of the hands' positions ``x`` [m] to the
        components active at ``phase`` (:meth:`Phase.distance`)."""
        return self._phase.distance(self._phase.active(x, phase))

    def grip_state(self, x: np.ndarray, phase: float) -> float:
        """Expected gripper state [0, 1] given the phase *and* where the hands are
        (:meth:`Phase.grip`): a hand that lags at the end of a turn keeps holding until it is there."""
        return self._phase.grip(self._phase.active(x, phase))

    # -- slow rate: planning --------------------------------------------------------------------

    def replan(self, t: float, zeta: np.ndarray) -> None:
        """Advance the phase to ``t`` [s] and replan from the measured ζ."""
        if self.frames is None:
            raise InputError("set_frames(...) must be called before the first step")
        planner = self.planner.for_option(self._option)
        if self._nominal is None or self._nominal_stale:
            self._nominal = planner.nominal(self.frames, zeta, self.phase)
            self._nominal_stale = False
        limit = self._phase_limit()
        rate = self._phase.advance(t, zeta[: self.D], limit)
        if self.pose:
            self._install_plan(planner.plan(t, self.frames, zeta, self.phase, rate, limit, self._pose_now))
        else:
            self._install_plan(planner.plan(t, self.frames, zeta, self.phase, rate, limit))

    def _phase_limit(self) -> float:
        """The phase the task may reach now: the gripper's (a change awaited), or the current one
        once the model has yielded to the operator with the object held (the valve turns on past
        the demonstrated range: the phase stays until the operator lets go of the object)."""
        if self.yielded or self._release_held or (self.disagreement.yielding and self.gripper.closed):
            return self.phase
        if self._option_holding():
            return min(self.gripper.phase_limit, self.options.split)
        return self.gripper.phase_limit

    def _option_holding(self) -> bool:
        """Shared mode with ``option_hold`` > 0: the task waits where the options part until one is
        decided (p ≥ 0.9) or it has waited ``option_hold`` [s] there (then the active option goes on)."""
        return (
            self.options is not None and self.mode == "shared" and self.model.option_hold > 0
            and not self.options.decided and self._option_waited < self.model.option_hold
        )

    def _pull_fade(self, e_I: np.ndarray) -> np.ndarray:
        """The gripper drops its integral pull at once when the hands pass the hold (no push past
        it); that drop, ``K e_I`` in the command, used to coincide with the release (masked by the
        grasp's 50 ms), but with the release waiting for the operator it is a torque step of its
        own (up to 13.5 N·m in one tick, valve nominal seeds 4, 5, 7). A drop (a change larger than
        the pull's own bleed, 2 ‖e_I‖ dt / T_i + 0.1 mm) is faded out linearly over the arbiter's
        clutch ramp time (0.1 s). [m]"""
        e_I = np.asarray(e_I, float)
        last = self._e_I_last
        # the very array of last tick (the gripper keeps its e_I while no pull is under way, and
        # replaces it, never writes into it): last equals it, the jump is 0 and no drop (the test
        # below is 0 > a bound ≥ 1e-4 whenever dt / T_i ≥ 0)
        same = e_I is self._e_I_in and self.control_dt / self.gripper.integral_time >= 0.0
        self._e_I_in = e_I
        if last is not None and not same:
            jump = last - e_I
            if _norm(jump) > 2.0 * _norm(last) * self.control_dt / self.gripper.integral_time + 1e-4:
                n = max(1, int(round(self.arbiter.clutch_ramp_time / self.control_dt)))
                pending = self._e_I_fade[0] * (self._e_I_fade[1] / self._e_I_fade[2]) if self._e_I_fade is not None else 0.0
                self._e_I_fade = (jump + pending, n, n)
        out = e_I
        if self._e_I_fade is not None:
            jump, left, n = self._e_I_fade
            out = e_I + jump * (left / n)
            self._e_I_fade = (jump, left - 1, n) if left > 1 else None
        self._e_I_last = e_I.copy()
        return out

    def _release_wait(self, t: float, wanted: bool | None, hand_speed: float, m2_hold: float, op_grasp) -> bool | None:
        """Shared mode with the yield on: the model's own release of the object it holds waits for
        the operator. Letting go cannot be undone, and a person who supervises with the clutch let
        go corrects a robot that stops short only after it has seemed not to progress for a while
        (ReactingOperator's ``patience``, 1 s, plus its 0.2 s visual delay, plus the start of its
        submovement), by which time the model had let go (the valve left at ~87° while the person
        wanted 120°: other_intent 5 of 20, session 4). So from the first tick at which the model
        would let go (``wanted`` False, the object held, the hands slow and at the hold), it holds
        the object and the phase for ``release_window`` [s], and on while the operator is engaged
        with the disagreement test's statistic above 0 (C > 0: evidence of a push is accumulating).
        It lets go at once when the operator asks for the release (engaged, grasp False: consent).
        Returns the ``wanted`` the gripper gets (None: keep the state)."""
        s = self.disagreement.s
        would = wanted is False and self.gripper.closed and hand_speed <= self.model.grasp_speed and self.gripper.at_hold(m2_hold)
        if not would:
            self._release_since, self._release_held = None, False
            return wanted
        if self._release_since is None:
            self._release_since = t
        consent = op_grasp is not None and any(v is False for v in op_grasp.values())
        objecting = op_grasp is not None and self.disagreement.cusum > 0.0
        self._release_held = not consent and (t - self._release_since < s.release_window or objecting)
        return None if self._release_held else wanted

    def _start_fade(self, jump: np.ndarray) -> tuple:
        """A linear fade of ``jump`` [m/s²] over the arbiter's clutch ramp time (see :func:`_faded`)."""
        n = max(1, int(round(self.arbiter.clutch_ramp_time / self.control_dt)))
        return (jump, n, n)

    def _mode_fade(self, u: np.ndarray) -> np.ndarray:
        """A mode switch (:meth:`set_mode`) changes the command in one tick: teleop's spring to the
        operator's (or to the held pose), the shared or autonomous plan's, from where the phase was
        re-localised (a 108-139 N peak on the grasped handle, valve_turn teleop -> shared mid-turn,
        root seed 7). The jump ``u_last − u`` is added back and faded out linearly over the
        arbiter's clutch ramp time (0.1 s), as for the end of the operator's input. [m/s²]"""
        if self._mode_switched:
            self._mode_switched = False
            if self._u_executed is not None:
                self._mode_bump = self._start_fade(self._u_executed - u)
        u, self._mode_bump = _faded(u, self._mode_bump)
        self._u_executed = u.copy()
        return u

    def _grasp_brake(self, t: float, u: np.ndarray, x: np.ndarray, xd: np.ndarray, op_grasp, holding) -> np.ndarray:
        """Teleoperation: a close request holds its hand where the request found it, with the
        teleoperation spring and no feed-forward (K_op (x_c − x) − D_op ẋ [m/s²]), until the grasp is
        held, the operator opens, or ``grasp_brake`` [s] have passed (then the operator's command
        again, logged). The close itself waits for the hand at rest (≤ grasp_speed); a noisy,
        tremoring operator who closes and moves on at once (a script) gave a hand that never was:
        its speed oscillated at 0.03–0.13 m/s and the close was never carried out (valve_turn
        teleop scripted_noisy_delayed, session 7's final, 2 of 10 without a grasp). Once per request.

        A fresh grasp (the hand holds, it did not at the last tick) is then held at its grasp point
        x_g, K_op (x_g − x) − D_op ẋ, and the operator's command is faded in over T_in =
        ``GRASP_FADE_IN`` [s]: u_h = (1 − w) u_hold + w u_op, w = (t − t_g) / T_in (the spring's
        target moves linearly from x_g to the operator's, its velocity from 0 to the operator's).
        Why: through a rigid hold the handle's force follows the commanded acceleration within a
        tick (~11 N per m/s² at the valve's handle), while the fresh grasp's limit (_limit_push)
        reads the wrist through 20 ms and _limit_axial ramps in over 0.1 s; the operator's command
        at the weld came in whole, faded only from its value at the close. A 4 mm, 10 Hz tremor is
        ±2–3 m/s² in u_op (its velocity through D_op), so within 15–35 ms of the close the command
        swung by 2–3 m/s² on top of the brake's residual ≤ GRASP_ACCEL (10 N at the weld): 20.1 N
        and 18.1 N within 0.3 s of the grasp (valve_turn teleop scripted_noisy_delayed, seeds
        6158759891282046906 and 4027697302990605364 of session 12's evaluation), where the rest of
        the hold stays ≤ 15.5 N until the limit rises. Any fresh teleoperated grasp, braked or not;
        not a grasp held across a mode switch.

        Where the brake or the hold starts or ends, the jump in the command is faded out over the
        arbiter's clutch ramp time (0.1 s), as at the end of the operator's input (_bumpless): the
        brake's residual K_op (x_c − x_g) at the weld is faded out so. Not where the fade-in ends
        (w = 1, no jump): that fade, from the command before _limit_axial to the one after it,
        pushed the hand along the valve's axis with −(n̂·u_op) n̂ for 0.1 s (12.7 N at +225 ms)."""
        braking, fading, done = set(), set(), set()
        u_in = u
        for i, h in enumerate(self.model.hands):
            req = bool((op_grasp or {}).get(h, False))
            held = self._holds(h, holding)
            sl = slice(3 * i, 3 * i + 3)
            was_held = self._was_held.get(h, held)
            self._was_held[h] = held
            if not held:
                self._grasp_from.pop(h, None)
            elif not was_held:
                self._grasp_from[h] = (t, x[sl].copy())
            if held and h in self._grasp_from:
                t_g, x_g = self._grasp_from[h]
                w = (t - t_g) / self.GRASP_FADE_IN
                if w < 1.0:
                    hold = x.copy()
                    hold[sl] = x_g
                    u_hold = operator_acceleration(hold, np.zeros(self.D), x, xd, self.K_op, self.D_op)
                    u = u.copy()
                    u[sl] = (1.0 - w) * u_hold[sl] + w * u[sl]
                    fading.add(h)
                else:
                    del self._grasp_from[h]
                    done.add(h)
            if not req or held:
                self._brake_from.pop(h, None)
                continue
            if h not in self._brake_from:
                self._brake_from[h] = (t, x[sl].copy(), False)
            t0, x_c, gave_up = self._brake_from[h]
            if t - t0 <= self.grasp_brake:
                hold = x.copy()
                hold[sl] = x_c
                u_hold = operator_acceleration(hold, np.zeros(self.D), x, xd, self.K_op, self.D_op)
                u = u.copy()
                u[sl] = u_hold[sl]
                braking.add(h)
            elif not gave_up:
                self._brake_from[h] = (t0, x_c, True)
                _log.info("t=%.3f s: teleop: hand %r held for its close %.1f s without a grasp: the operator's command again", t, h, self.grasp_brake)
        # a hold that ends with its fade-in done (w = 1: u_h is the operator's already) is no jump
        broken = (self._fading - fading) - done
        if (braking != self._braking or fading - self._fading or broken) and self._last_u is not None:
            self._bump = self._start_fade(self._last_u - u)
        self._braking = braking
        self._fading = fading
        return u if (braking or fading) else u_in

    def _holds(self, h: str, holding: Mapping[str, bool] | None) -> bool:
        """Whether hand ``h`` holds its object: the gripper's report ``holding`` (hand name →
        bool) when there is one, else the last gripper request (:attr:`_last_grasp`)."""
        return holding.get(h, False) if holding is not None else self._last_grasp.get(h, False)

    def _close_attempt(self, h: str, t: float, ready: bool) -> bool:
        """An operator's close of hand ``h`` whose gripper holds nothing (teleop, shared): sent at
        time ``t`` [s] if the hand is ``ready`` and its last attempt is ``grasp_retry`` old, else not."""
        if ready and t >= self._grasp_retry_at.get(h, -math.inf):
            self._grasp_retry_at[h] = t + self.grasp_retry
            return True
        return False

    def _bumpless(self, u: np.ndarray, has_input: bool, on_start: bool = False) -> np.ndarray:
        """Shared mode: when the operator's input ends (clutch released, link down) its share of the
        command (Λ (u_op − û), large while the model yields to it) would vanish in one tick; the jump
        ``u_last − u`` is added back and faded out linearly over the arbiter's clutch ramp time
        (0.1 s: the command moves by a hundredth of it per tick). [m/s²]

        ``on_start`` (teleoperation): also when the input starts again. Without input the hand is
        held by the teleoperation spring at the last commanded pose; a hand holding the valve cannot
        reach it and presses with K_op (x_hold − x) (31 N, 9.5 m/s²); the indexed device, engaged
        again, commands from where the hand is, so that push vanished in one tick: a 31 N·m torque
        step (valve_turn teleop nominal seed 8732833583936592079; 13–28 N·m on three others)."""
        if self._had_input != has_input and (on_start or not has_input) and self._last_u is not None:
            self._bump = self._start_fade(self._last_u - u)
        u, self._bump = _faded(u, self._bump)
        self._had_input = has_input
        self._last_u = u.copy()
        return u

    def _install_plan(self, plan: Plan) -> None:
        """Make ``plan`` the newest; the command it replaces is cross-faded out (plan_command)."""
        self._previous_plan = self.plan
        self._plan_tick = self.tick
        self._replan_time = float(getattr(self, "_step_time", plan.t0))
        # the cross-fade starts from what was commanded last tick, which is the previous plan's own
        # command unless a cross-fade was still under way (then the blend: a replan 3 ticks after a
        # forced one used to restart from the newer plan's raw first step, -32 m/s², in one tick)
        self._fade_from = None
        if self.plan is not None and self._commanded is not None:
            zc, uc, Sc = self._commanded
            z_prev = self._plan_reference_at(self.plan, self._replan_time - self.control_dt)
            self._fade_from = (zc - z_prev, uc, Sc)
        self._fade_ticks = max(self.replan_ticks, self._switch_fade_until - self.tick)
        self.plan = plan

    def _plan_at(self, plan: Plan, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """A plan read at time ``t`` [s]: the reference ζ̂ (2D,) [m, m/s] (interpolated between its
        steps), the feedforward û (D,) [m/s²], its covariance Σ̂_u (D, D) and the gains' index."""
        k, a = _plan_step(plan, t, self.model.dt)
        zeta_ref = (1 - a) * plan.zeta[k] + a * plan.zeta[min(k + 1, plan.zeta.shape[0] - 1)]
        if k == 0:
            return zeta_ref, plan.u[0], plan.Sigma_u[0], 0
        # within a plan, step k's feedforward ramps in from step k−1's over the step (the same
        # ramp as after a replan, see plan_command): no step every dt, the same push on average
        u_ff = (1 - a) * plan.u[k - 1] + a * plan.u[k]
        Sigma_u = (1 - a) * plan.Sigma_u[k - 1] + a * plan.Sigma_u[k]
        return zeta_ref, u_ff, Sigma_u, min(k, plan.K.shape[0] - 1)

    def _plan_reference_at(self, plan: Plan, t: float) -> np.ndarray:
        """The reference ζ̂ (2D,) of ``plan`` at ``t`` [s]: :meth:`_plan_at`'s first value alone (the
        same expressions; the previous plan's during a cross-fade, whose û and Σ̂_u are not used)."""
        k, a = _plan_step(plan, t, self.model.dt)
        return (1 - a) * plan.zeta[k] + a * plan.zeta[min(k + 1, plan.zeta.shape[0] - 1)]

    def plan_command(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The model's reference ζ̂, feedforward û, Σ̂_u and the plan's stiffness and damping at
        ``t`` [s].

        A replan from a new measured state steps the first feedforward and Σ̂_u (the plan's own
        correction); over the ``replan_every`` ticks after it, the command the previous plan was
        giving when it was replaced (its û and Σ̂_u then, its reference now) is cross-faded into
        the new plan's, weight ``j / replan_every`` at the j-th tick: the command moves by a tenth
        of the step per tick, the average push over a replan period is kept. The cross-fade starts
        from the command given the tick before (the previous plan's, or the blend when a replan
        came inside a cross-fade); after an option switch the cross-fades last until ``OPTION_SWITCH_FADE`` (0.2 s) after it.

        The run's feedforward is faded in from the command before it, none (the robot at rest, its
        weight held), over the first two replan periods (``start_fade_ticks``; the same weight on
        whichever plan, or cross-fade of two, is tracked then, so a replan inside it does not step
        the command): the first plan from
        rest opens with one step of large acceleration (the LQT reaching its velocity targets in one
        step of dt; 10 m/s² for a box out of the demonstrated range), which, held for dt and then
        ramped out over the next one, stepped the torso's torque by 4.7 N·m per tick
        (bimanual_reach out_of_range seed 9; 3.9 N·m faded over one period, the kick being as long
        as that). Faded over two, a quarter of that kick is given and the stiffness, following the
        plan's reference, moves the hands on smoothly.

        With numba, once the moving average's buffers exist, the same numbers come from one
        compiled call (:mod:`teleassist.assistant._kernels`, bit for bit)."""
        plan = self.plan
        if _kernels.HAVE_KERNEL and self._ff_u is not None:
            out = self._plan_command_compiled(plan, t)
            if out is not None:
                return out
        zeta_ref, u_ff, Sigma_u, kk = self._plan_at(plan, t)
        prev = self._previous_plan
        if prev is not None and self._fade_from is not None:
            beta = (self.tick - self._plan_tick) / self._fade_ticks
            if beta < 1.0:
                dz0, uf0, S0 = self._fade_from
                zr0 = self._plan_reference_at(prev, t) + dz0
                zeta_ref = beta * zeta_ref + (1 - beta) * zr0
                u_ff = beta * u_ff + (1 - beta) * uf0
                Sigma_u = beta * Sigma_u + (1 - beta) * S0
        self._commanded = (zeta_ref, u_ff, Sigma_u)
        if self.tick < self.start_fade_ticks:  # the run's start (tick counts from 1 at the first step)
            u_ff = (self.tick / self.start_fade_ticks) * u_ff
        u_ff, Sigma_u = self._replan_average(u_ff, Sigma_u)
        self._K_source = (plan, kk)
        return zeta_ref, u_ff, Sigma_u, plan.K[kk], plan.Dm[kk]

    def _plan_command_compiled(self, plan: Plan, t: float) -> tuple | None:
        """:meth:`plan_command` through :func:`teleassist.assistant._kernels.plan_command` (the same
        step, fraction and weights computed here as there), or ``None`` when its arrays are not all
        float64 C-contiguous or do not fit (then the numpy path, with its errors)."""
        prev, fade_from = self._previous_plan, self._fade_from
        fit = self._plan_fit
        if fit is None or fit[0] is not plan or fit[1] is not prev or fit[2] is not fade_from or fit[3] is not self._ff_u:
            arrays = [plan.zeta, plan.u, plan.Sigma_u, self._ff_u, self._ff_S]
            if prev is not None and fade_from is not None:
                arrays += [prev.zeta, *fade_from]
            fit = self._plan_fit = (plan, prev, fade_from, self._ff_u, all(_f64c(x) for x in arrays))
        if not fit[4]:
            return None
        k, a = _plan_step(plan, t, self.model.dt)
        fade = prev is not None and fade_from is not None and (self.tick - self._plan_tick) / self._fade_ticks < 1.0
        if fade:
            beta = (self.tick - self._plan_tick) / self._fade_ticks
            pk, pa = _plan_step(prev, t, self.model.dt)
            PZ, (dz0, uf0, S0) = prev.zeta, fade_from
        else:
            beta, pk, pa = 1.0, 0, 0.0
            PZ, dz0, uf0, S0 = _kernels.NO_PLAN, _kernels.NO_VECTOR, _kernels.NO_VECTOR, _kernels.NO_MATRIX
        scaled = self.tick < self.start_fade_ticks
        scale = self.tick / self.start_fade_ticks if scaled else 1.0
        n = self.replan_ticks
        ok, zeta_ref, u_c, S_c, u_ff, Sigma_u = _kernels.plan_command(
            plan.zeta, plan.u, plan.Sigma_u, k, a, fade, PZ, pk, pa, dz0, uf0, S0, beta, scaled, scale,
            self._ff_u, self._ff_S, self.tick % n)
        if not ok:
            return None
        self._commanded = (zeta_ref, u_c, S_c)
        kk = 0 if k == 0 else min(k, plan.K.shape[0] - 1)
        self._K_source = (plan, kk)
        return zeta_ref, u_ff, Sigma_u, plan.K[kk], plan.Dm[kk]

    def _replan_average(self, u_ff: np.ndarray, Sigma_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """û [m/s²] and Σ̂_u [(m/s²)²] averaged over the last ``replan_every`` ticks (a moving
        average over one replan period T_r; before the run's first tick: none, the robot at rest).

        Each plan is solved from the measured state, and its first step û_0 carries the LQT's own
        correction of the hands' deviation from the last plan at the raw gain (velocity targets
        reached in one step of dt: ~1/dt = 100 1/s, against the clamped damping's ~28 1/s that
        the tick feeds back with). Where the hands do not follow the plan, that correction is
        given again at every replan: a pulse of the feedforward repeated with period T_r, with no
        information of the plan in it (the plan is a sample every T_r, Nyquist at 1/(2 T_r)).
        bimanual_reach shared noisy_delayed seed 1794922045167220530 (session 7's final): the
        person holds the lifted box lower than the model's lift, the hands rise at 0.11 m/s
        against the plan's 0.33 m/s, every plan opens with û_0 = 23 m/s² in z and û_1 ≈ 0, and
        the cross-fade made it a 50 Hz sawtooth of u_model 9 ↔ 21 m/s² that stepped the torso
        pitch by 5.5 N·m per tick. The average over T_r has its zeros at 1/T_r and its
        harmonics (that periodic part goes to 0 whatever its shape), −3 dB at ≈ 0.44/T_r
        (22 Hz for T_r = 20 ms) and a delay of T_r/2 (10 ms): the demonstrated motion (segments
        of 0.4–2.2 s) and the hands' impedance (√k_max ≈ 20 rad/s, 3 Hz) are far below it.
        Σ̂_u, which sets the model's share in the product of Gaussians, has the same pulse and is
        averaged with û (a mean of covariances stays one). The reference ζ̂ and the gains are not
        averaged: they follow the plan as before."""
        n = self.replan_ticks
        if n <= 1:
            return u_ff, Sigma_u
        if self._ff_u is None:
            self._ff_u = np.zeros((n,) + u_ff.shape)
            self._ff_S = np.repeat(Sigma_u[None], n, axis=0)  # at rest: no feedforward, the first plan's Σ̂_u
        j = self.tick % n
        self._ff_u[j] = u_ff
        self._ff_S[j] = Sigma_u
        # np.add.reduce(·, axis=0) / n is exactly what ndarray.mean computes (the same sum in the
        # same order, the same division: bit-identical), without its Python wrapper (~10 µs a tick).
        # A running sum would be cheaper still but rounds differently (the trials would change).
        return _add_reduce(self._ff_u, 0) / n, _add_reduce(self._ff_S, 0) / n

    def executed_impedance(self, K_plan: np.ndarray, D_plan: np.ndarray, source: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The stiffness [1/s²] and damping [1/s] this tick executes: the plan's, rate-limited
        (:func:`~teleassist.control.impedance.rate_limited_stiffness`, at most
        ``model.stiffness_rate`` relative change per tick in any direction) with the damping
        recomputed from the limited stiffness while the limit acts.

        ``source``: (plan, gain index) the two were read from (plan_command's); while it is the one
        the executed stiffness was last set equal to, they are that stiffness and damping (a plan
        is immutable) and nothing is compared (~4 in 5 ticks; the comparison's ~3-15 µs)."""
        settled = self._K_settled
        if source is not None and settled is not None and settled[0] is source[0] and settled[1] == source[1]:
            return self._K_exec, self._D_exec
        if self._K_exec is None or K_plan.shape != self._K_exec.shape or not (K_plan == self._K_exec).all():
            K = K_plan if self._K_exec is None else rate_limited_stiffness(self._K_exec, K_plan, self.model.stiffness_rate)
            if K is K_plan:
                self._K_exec, self._D_exec = K_plan.copy(), D_plan.copy()
                self._K_settled = source
            else:
                self._K_settled = None
                # between two clamped stiffnesses the limited one may leave the safe range by
                # round-off-sized amounts: clamp again (never beyond the robot's range)
                K = clamp_stiffness(K, *self.k_range)[0]
                self._K_exec, self._D_exec = K, damping_from_stiffness(K)
        else:  # equal: kept as it is, as long as this source is read
            self._K_settled = source
        return self._K_exec, self._D_exec

    def _request_plan(self, t: float, zeta: np.ndarray) -> None:
        """Advance the phase to ``t`` [s] and hand the planner the job of replanning from ζ."""
        nominal_phase = self.phase if (self._nominal is None or self._nominal_stale) else None
        self._nominal_stale = False
        limit = self._phase_limit()
        ph = self._phase
        if self.planner_worker == "sync":  # the simulator's: the phase advanced here, as always (bit for bit)
            rate = ph.advance(t, zeta[: self.D], limit)
            job = PlanJob(t, self.frames, zeta.copy(), ph.phase, rate, nominal_phase, limit, self._option,
                          pose=None if not self.pose else self._pose_now.copy())
        else:
            # a worker: it advances the phase too (the lag search, ~200 µs, off the tick); the
            # advanced phase comes back with the plan made from it (_install)
            job = PlanJob(t, self.frames, zeta.copy(), ph.phase, ph.rate, nominal_phase, limit, self._option, True, ph.t_last,
                          pose=None if not self.pose else self._pose_now.copy())
            self._advance_from = (ph.phase, ph.t_last, self._option)
        # (sent here, in the tick's first part: sent at the tick's end instead, after its QP step, the
        # request ticks' wall time went from a median of 1.0 to 6.8 ms with the second core busy at a
        # load of ~5, benchmarks/assist_tick.py, session 23: the tick descheduled after its send)
        self._handover.submit(job)
        self._force_replan = False

    def _switch_option(self, i: int) -> None:
        """Plan with option ``i`` from now on: its model takes over the phase (same φ), the gripper
        (same state) and the planner; a plan is requested at the next tick."""
        m = self.task_model.option_model(i)
        _log.info("option: %s (p = %.2f)", self.task_model.options[i], float(self.options.p[i]))
        self._option = i
        self.model = m
        self._phase.model = m
        self._phase.set_frames(self._phase.frames)
        old = self.gripper
        self.gripper = ModelGripper(m)
        self.gripper.closed, self.gripper.next, self.gripper.e_I, self.gripper.waited = old.closed, min(old.next, len(self.gripper.changes)), old.e_I, old.waited
        self._nominal_stale = True
        self._force_replan = True
        # the other option's plan is another motion (its first step: up to 37 m/s² the other way,
        # valve_options seed 8835529699773735067 mid-turn; the replans after it stepped the torque
        # by up to 20 N·m per tick, want_close seed 0 with option_hold = 0): the cross-fades into it
        # last OPTION_SWITCH_FADE (0.2 s; 0.1 s left 4.5 N·m there) instead of one replan period
        self._switch_fade_until = self.tick + max(self.replan_ticks, int(round(OPTION_SWITCH_FADE / self.control_dt)))

    def _install(self, result: PlanResult) -> None:
        if result.phase_state is not None:
            ph = self._phase
            # the worker's phase advance, unless the phase was moved meanwhile (relocalise, an
            # option switch, a reset): then it is dropped (the next advance covers the time)
            if self._advance_from == (ph.phase, ph.t_last, self._option):
                ph.restore(result.phase_state)
        self._install_plan(result.plan)
        if result.nominal is not None:
            self._nominal = result.nominal
        self.last_plan_compute_time = result.compute_time

    def _plan_state(self, age: float, past_end: bool) -> int:
        state = PLAN_FRESH if age <= self.max_plan_age else (PLAN_HOLD if past_end else PLAN_TAIL)
        if state != self.plan_state:
            why = "" if self._handover.alive else f" (planner down: {self._handover.error})"
            names = ("fresh", "tail of the last plan", "holding the hands")
            log = _log.info if state == PLAN_FRESH else _log.warning
            log("plan %.0f ms old: %s%s", 1e3 * age, names[state], why)
            self.plan_state = state
        return state

    def _plan_summary(self, plan: Plan) -> tuple[np.ndarray, np.ndarray]:
        """What the log shows of ``plan`` (computed once per plan, not every tick): ten points of
        its reference path (10, H, 3) [m] and the standard deviation of its first feedforward
        (D,) [m/s²]."""
        cached = self._summary
        if cached is not None and cached[0] is plan:
            return cached[1], cached[2]
        path = (
            plan.zeta[:: max(1, plan.zeta.shape[0] // 10), : self.D][:10].reshape(-1, self.H, 3)
            if plan.zeta.shape[0] >= 10
            else np.repeat(plan.zeta[-1:, : self.D], 10, 0).reshape(-1, self.H, 3)
        )
        sigma = np.sqrt(np.maximum(np.einsum("kii->ki", plan.Sigma_u[:1]), 0))[0]
        self._summary = (plan, path, sigma)
        return path, sigma

    def _logged_stiffness(self, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What the log shows of the executed stiffness ``K`` (D, D) [1/s²]: the hands' own 3 × 3
        blocks of its diagonal (H, 3, 3) and the whole of it, in N/m (× m_eff); computed once per
        stiffness array (the tick replaces K, never writes into it: the plan's, the rate limit's,
        K + k_op A, K_op) and read-only (the same arrays may be logged at many ticks)."""
        cached = self._stiffness_logged
        if cached is not None and cached[0] is K:
            return cached[1], cached[2]
        blocks = self.m_eff * K.reshape(self.H, 3, self.H, 3).diagonal(axis1=0, axis2=2).transpose(2, 0, 1)
        full = self.m_eff * K
        blocks.flags.writeable = False
        full.flags.writeable = False
        self._stiffness_logged = (K, blocks, full)
        return blocks, full

    def _nominal_at(self, phase: float) -> tuple[np.ndarray, np.ndarray]:
        nominal, c = self._nominal, self._nominal_read
        if c is not None and c[0] == phase and c[1] is nominal:  # asked 1-3 times a tick, φ moves once per replan
            return c[2], c[3]
        phases, mean, std = nominal
        i = min(max(int(phases.searchsorted(phase)), 0), len(phases) - 1)
        out = mean[i].reshape(self.H, 3), std[i].reshape(self.H, 3)
        self._nominal_read = (phase, nominal) + out
        return out

    # -- fast rate --------------------------------------------------------------------------------

    def _rotation_quaternions(self) -> np.ndarray:
        """(H, 4) the orientation targets as quaternions (x, y, z, w); the default ones cached."""
        if getattr(self, "_ref_quaternions", None) is None:
            self._ref_quaternions = np.stack([pin.Quaternion(R).coeffs() for R in self.rotation_ref])
        out = self._ref_quaternions.copy()
        for i in range(self.H):
            if not self._rotation_at_ref[i]:
                out[i] = pin.Quaternion(self.rotation_target[i]).coeffs()
        return out

    def _turn_hands(self, op) -> None:
        """Move each hand's orientation target towards its goal by at most ``max_angular_speed``
        × dt along the geodesic: the operator's commanded orientation when the operator is engaged
        and gives one (teleop, shared), else the default posture's (shared, autonomous) or the last
        target (teleop: the hand holds)."""
        step = self.max_angular_speed * self.control_dt
        for i in range(self.H):
            R_op = None
            if self.mode != "autonomous" and op.engaged and op.u is not None and op.rotation is not None:
                R_op = op.rotation[i]
            if R_op is None:
                if self.mode == "teleop" or self._rotation_at_ref[i]:
                    continue  # holds (teleop) / already at the default orientation
                R_goal = self.rotation_ref[i]
            else:
                R_goal = R_op
            R = self.rotation_target[i]
            w = pin.log3(R.T @ R_goal)
            angle = _norm(w)
            if not math.isfinite(angle):
                continue  # never turn towards a non-rotation
            if angle <= step:
                self.rotation_target[i] = np.array(R_goal, dtype=float)
                self._rotation_at_ref[i] = R_op is None
            else:
                self.rotation_target[i] = R @ pin.exp3(w * (step / angle))
                self._rotation_at_ref[i] = False

    def _pinned_hands(self, means: np.ndarray) -> list[bool]:
        """Per hand, does it hold an object with a constrained direction n̂ (:meth:`_held_axes`: a
        valve's handle; its gripper closed at the last tick)? Such a hand cannot go where a command
        leaves the object's path (the teleop hold, :meth:`_bound_rotation_lead`; shared mode's
        yielded hold, :meth:`_yielded_hold`)."""
        axes = self._held_axes(means)
        return [bool(self._last_grasp.get(h.name, False)) and axes[i, 0] == axes[i, 0] for i, h in enumerate(self.hands)]

    @property
    def rotation_lead_bound(self) -> float:
        """θ_max = (d_o / k_o) ω_max [rad]: the largest lead of the orientation target over a hand
        that follows it. The teleop orientation law α = k_o log(R_ref Rᵀ) − d_o ω (the orientation
        gains, :class:`~teleassist.robot.HandTarget`) is critically damped (d_o² = 4 k_o at the
        defaults 100 / 20), and the target moves at most ω_max = ``max_angular_speed``
        (:meth:`_turn_hands`): a hand that follows settles at the lead e = (d_o / k_o) ω_t ≤ θ_max
        (α = 0 at ω = ω_t) and reaches it without overshoot (0.4 rad = 23° at 100 / 20 / 2 rad/s).
        A lead beyond θ_max is a hand that cannot follow; what is beyond it only adds
        k_o (e − θ_max) of angular acceleration (I_eff k_o (e − θ_max) of torque) against what stops
        the hand. The bound caps the law's torque at I_eff d_o ω_max, the damping's own at full
        speed."""
        k_o, d_o = self.orientation_gains
        return d_o / k_o * self.max_angular_speed if k_o > 0.0 else math.inf

    def _bound_rotation_lead(self, pinned: Sequence[bool], bound: float) -> None:
        """Teleoperation, a pose model: each ``pinned`` hand's orientation target R_ref at most
        ``bound`` [rad] ahead of the hand's rotation R along the geodesic, R_ref ← Exp(e θ / ‖e‖) R
        with e = log(R_ref Rᵀ) (the QP's error, world), θ = ``bound``; 0: R_ref = R (a copy).
        Why: a welded hand stalled against joint stops (the arm's range, the wrist at a limit)
        cannot follow a target far ahead (the reacting person's device 45–61° ahead of the hand
        when it re-indexes): the QP's compromise between that rotation and the stops turned the
        welded wheel *back* (session 19's trace, valve_turn_pose teleop other_intent plain seed 3:
        30° → 9° in 0.6 s with the clutch released, 30.8° → 26.9° engaged). As the position hold
        holds a pinned hand where it is when the input ends (``_held_hold``), its orientation target
        is set where the hand is then (bound 0); engaged, the lead is saturated at
        :attr:`rotation_lead_bound`. The target is replaced, never written to (the QP target's
        check, ``_rotation_checked``)."""
        for i in range(self.H):
            if not pinned[i]:
                continue
            R = self._hand_rotations[i]
            if bound <= 0.0:
                self.rotation_target[i] = np.array(R, dtype=float)
                self._rotation_at_ref[i] = False
                continue
            e = pin.log3(self.rotation_target[i] @ R.T)
            angle = _norm(e)
            if math.isfinite(angle) and angle > bound:
                self.rotation_target[i] = pin.exp3(e * (bound / angle)) @ R
                self._rotation_at_ref[i] = False

    #: a pose model's gripper closes with each hand's orientation within this many σ (per dimension) of
    #: the hold's (_hold_rotation_m2), or once the gripper's wait for the hold times out
    HOLD_ROTATION_SIGMA = 2.0

    def _hold_rotation_m2(self) -> float:
        """A pose model's hands' orientation against the next gripper change's hold component (its
        world Gaussian, the product over the frames on the manifold): the largest over the hands of
        the squared Mahalanobis distance per dimension, eᵀ Σ_rot⁻¹ e / 3, e = Log_μ(q) [rad] (0: no
        hold; :func:`~teleassist.assistant.held.rotation_errors`). The close waits for it ≤
        ``HOLD_ROTATION_SIGMA``² as for the positions' m2_hold ≤ 1: a
        hand welded to the handle keeps the orientation it closes with (session 15, valve_turn_pose
        autonomous seed 2: closed 18° from the grip while the approach still turned the hand)."""
        comp = self._hold_component()
        if comp is None:
            return 0.0
        q_hold = self._close_hold_orientation() if self.mode != "teleop" and self._rolled_grip() else None
        if q_hold is not None:  # the grip frame's orientation, the product's covariance (the model's own close: not teleop's)
            mean = comp.mean.copy()
            for i in range(self.H):
                mean[7 * i + 3 : 7 * i + 7] = q_hold[4 * i : 4 * i + 4]
            comp = SimpleNamespace(mean=mean, cov=comp.cov)
        return rotation_errors(comp, self._pose_now, self.H)[0]

    def _rolled_grip(self) -> bool:
        """A frame carries a grip other than its own rotation (:func:`~.pose.grip_pose_model`'s case: a scene
        away from the demonstrations' grips); False for every in-range scene, whose numbers stay as before."""
        return any(getattr(f, "orientation", None) is not None and not np.array_equal(np.asarray(f.orientation, float), np.asarray(f.A, float)[:3, :3]) for f in self.frames)

    def _close_hold_orientation(self) -> np.ndarray | None:
        """The orientation (4H,) (unit quaternions x, y, z, w) the next close's hold asks of the hands: the grip
        frame's own world Gaussian of the hold component (its demonstrations' grip relative to the handle, turned by
        the scene's grip), where a frame carries one; else the product's mean. None: no close awaited.

        Why not the product's: out of range the other frames' orientation opinions pull the held component's
        product 3.6-4.7 deg off the scene's grip, all of it in swing (the handle's axis tilted; the robot base's
        frame alone 24-33 deg off in swing, the grip frame's 1.7 deg), which grip_pose_model's freed roll about
        the handle's axis does not reach; the hands held there welded the handle 4 deg tilted and the turn stalled
        at 35-39 deg (valve_turn_pose autonomous out_of_range plain seeds 1, 2, session 23)."""
        comp = self._hold_component()
        if comp is None:
            return None
        g = [j for j, f in enumerate(self.frames) if getattr(f, "orientation", None) is not None]
        if not g:
            return np.concatenate([comp.mean[7 * i + 3 : 7 * i + 7] for i in range(self.H)])
        cached = getattr(self, "_hold_grip_world", None)
        k = int(self.gripper.holds[self.gripper.next])
        if cached is None or cached[0] is not self.frames or cached[1] != k:
            from ..manifold.mixture import ManifoldGaussian
            from .pose import pose_frames

            tp = self.model.pose_tpgmm
            fr = pose_frames(tp.manifold, self.frames)[g[0]]
            m = fr.gaussian_to_world(ManifoldGaussian(tp.manifold, tp.means[g[0], k], tp.covariances[g[0], k])).mean
            cached = self._hold_grip_world = (self.frames, k, np.concatenate([m[7 * i + 3 : 7 * i + 7] for i in range(self.H)]))
        return cached[2]

    def _close_wait_at_hold(self, m2_hold: float) -> None:
        """A pose model's close not made for the gripper's ``wait_timeout`` [s] in all with the phase at the
        close's limit, whatever held it (the hands off the hold's position, m2_hold > 1, or at it and held by
        the orientation test, ``HOLD_ROTATION_SIGMA``, or by the phase's grip at the hands, or their speed):
        its wait timed out (``gripper.waited``), the close is made on the positions (``ModelGripper.at_hold``)
        and the phase may go on past it. The positions' own wait (``ModelGripper.pull``) runs only while the
        hands are *not* at the hold and restarts at m2_hold ≤ 1, and this one, counting only at the hold,
        restarted at m2_hold > 1 (783e133). Why one wait over both: before, hands at the hold's position that
        another test held waited for ever (session 21's out-of-range evaluation with the grip frames: 3 of 20
        never grasped, the phase at 0.372); and hands that hover on the hold's 1-σ boundary (m2_hold
        0.78–1.0 and back above 1 every few hundred ms, the orientation test at 1.15 of its bound) restarted
        both waits in turn for ever (session 22's evaluation, autonomous out of range: no grasp in 14 s).
        The wait restarts only when the phase leaves the limit or the close is made. A close made within
        ``wait_timeout`` of the phase reaching its limit: the same numbers as before."""
        g = self.gripper
        if self._close_awaited_at_limit():
            self._close_wait += self.control_dt
            if self._close_wait >= g.wait_timeout and g.waited < g.wait_timeout:
                g.waited = g.wait_timeout
        else:
            self._close_wait = 0.0

    def _close_awaited_at_limit(self) -> bool:
        """The model's gripper is open, its next change is a close, and the phase waits at that close's limit."""
        g = self.gripper
        return not g.closed and g.next < len(g.changes) and bool(g.after[g.next]) and g.waiting(self.phase)

    def _hold_component(self):
        """A pose model's world Gaussian (on the manifold) of the next gripper change's hold
        component, for the current frames (cached per frames); ``None``: no change awaited or no hold."""
        g = self.gripper
        if g.next >= len(g.changes) or g.holds[g.next] < 0:
            return None
        cached = getattr(self, "_hold_world", None)
        if cached is None or cached[0] is not self.frames:
            from .pose import grip_pose_model, pose_frames

            tp = self.model.pose_tpgmm
            cached = self._hold_world = (self.frames, grip_pose_model(tp, self.frames, self.model.grip).in_world(pose_frames(tp.manifold, self.frames)))
        return cached[1][int(g.holds[g.next])]

    def _turns_held_object(self, means: np.ndarray) -> bool:
        """A pose model whose every hand holds its object on a planar path (a normal n̂,
        :meth:`_held_axes`): a valve's handle, whose orientation through the weld is the wheel's angle.
        Only then does the release's orientation decide the release (:meth:`_release_orientation`,
        :meth:`_pose_wanted`) and the hand keep the plan's orientation while its release waits
        (:meth:`_pose_command`); a lift (held positions on a line, no n̂: bimanual_reach_pose) is
        released where its positions say, as before."""
        return bool(np.all(np.isfinite(self._held_axes(means))))

    def _pose_wanted(self, wanted: bool | None) -> bool | None:
        """A pose model's gripper state wanted from the phase and the hands' positions (``wanted``; None:
        far from the demonstrations), with the welded hands' orientation: once the hands are at the
        awaited release's orientation (:meth:`_release_orientation`) with the phase at its limit, the
        release is due (False), though the position marginal's components near the hands may still grip
        or be far (in scenes away from the demonstrations they lie 10-15 deg further along the rim:
        valve_turn_pose autonomous out_of_range 9 held on to the end, 4 closed on the handle again
        after the release); and the model's gripper makes only the task's next change (None
        otherwise: no second close on the handle after the release, no release before the close)."""
        g = self.gripper
        if g.orientation_at_hold and g.waiting(self.phase) and wanted is not False:
            wanted = False
        elif wanted is not False and g.release_timed_out():
            # the welded hands could not reach the release's hold within the wait (a wrist on its stop,
            # the wheel stalled short of it): released where they are, not carried on holding into the
            # retract, whose plan drags the welded wheel back (valve_turn_pose shared scripted_nominal
            # plain seed 4: stalled at 86.8 deg, dragged back to 46.7 deg; nominal 4: 88.9 -> 86.0 deg)
            wanted = False
        if wanted is not None and (g.next >= len(g.changes) or bool(g.after[g.next]) != wanted):
            wanted = None
        return wanted

    def _release_orientation(self) -> bool:
        """A pose model's gripper holds and awaits a release: have the hands reached the release's
        orientation (:class:`~teleassist.assistant.held.ReleaseOrientation`)? Set on the gripper
        (:attr:`ModelGripper.orientation_at_hold`) before its pull, every tick."""
        g = self.gripper
        comp = None
        if g.closed and g.next < len(g.changes) and not bool(g.after[g.next]):
            comp = self._hold_component()
        reached = self._release_rot.clear() if comp is None else self._release_rot.update(g.next, comp, self._pose_now, self.H)
        g.orientation_at_hold = reached
        return reached

    #: [s] a pose model's posture reference moves to a new one linearly over this (_pose_posture)
    POSTURE_RAMP = 0.5

    def _pose_posture(self, t: float, q: np.ndarray) -> None:
        """A pose model's posture (the QP's null-space reference, fixed-base QP only): while the next
        gripper change is a close, a configuration that holds the hands at that close's hold pose (the
        hold component's world mean, :func:`~teleassist.assistant.pose.pose_ik` from the default
        posture), kept while the hands hold (a release awaited), the default posture after the last
        change; a new reference is reached linearly over ``POSTURE_RAMP``. (Tried: the release's hold
        pose as the reference while the valve turns: seed 5 turned 24°, arm_right_7_joint on its
        limit; the default posture from the close on: peak forces on the welded handle up to 180 N.) Why: with the default posture as the null space's pull, the approach that
        turns the wrist by ~110° to the grip drove arm_right_2_joint onto its limit and the arm
        stalled there (a local minimum of the QP, not of the kinematics: the grip pose is reachable
        within the limits); the gripper then closed at its 3 s timeout up to 32° off the grip
        (session 15, valve_turn_pose autonomous seeds 0-9: 4-32°; with this reference seeds 0, 2:
        2.8°, 2.4°, closed at 3.0 s)."""
        if self._floating or not hasattr(self.qp, "q_default"):
            return
        g = self.gripper
        cur = self._posture
        closing = g.next < len(g.changes) and bool(g.after[g.next])
        if closing or g.next >= len(g.changes) or cur is None:
            key = (id(self.frames), g.next if g.next < len(g.changes) else -1)
        else:  # holding, a release awaited: the grasp's reference is kept (the arm is welded to the handle)
            key = cur[0]
        if cur is None or cur[0] != key:
            target = np.array(self.robot.q_default, dtype=float)
            if key[1] >= 0 and g.holds[key[1]] >= 0 and bool(g.after[key[1]]):  # the next change is a close
                from .pose import grip_pose_model, pose_frames, pose_ik

                tp = self.model.pose_tpgmm
                cached = getattr(self, "_hold_world", None)
                if cached is None or cached[0] is not self.frames:
                    cached = self._hold_world = (self.frames, grip_pose_model(tp, self.frames, self.model.grip).in_world(pose_frames(tp.manifold, self.frames)))
                mean = cached[1][int(g.holds[key[1]])].mean
                poses = [(mean[7 * i : 7 * i + 3], pin.Quaternion(mean[7 * i + 6], *mean[7 * i + 3 : 7 * i + 6]).toRotationMatrix())
                         for i in range(self.H)]
                q_ik, ep, eo = pose_ik(self.robot, [h.tool_frame_id for h in self.hands], poses, self.robot.q_default)
                if ep <= 0.01 and eo <= 0.05:  # else the hold is out of reach: the default posture
                    target = q_ik
            start = np.array(self.qp.q_default, dtype=float)
            cur = self._posture = (key, start, target, t)
        w = min(1.0, max(0.0, (t - cur[3]) / self.POSTURE_RAMP))
        self.qp.q_default = cur[2] if w >= 1.0 else cur[1] + w * (cur[2] - cur[1])

    def _replan_average_rot(self, a: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """α̂ [rad/s²] and Σ̂_α averaged over the last ``replan_every`` ticks (:meth:`_replan_average`'s
        moving average, for the plan's angular feedforward)."""
        n = self.replan_ticks
        if n <= 1:
            return a, S
        if self._ff_a is None:
            self._ff_a = np.zeros((n,) + a.shape)
            self._ff_Sa = np.repeat(S[None], n, axis=0)
        j = self.tick % n
        self._ff_a[j] = a
        self._ff_Sa[j] = S
        return _add_reduce(self._ff_a, 0) / n, _add_reduce(self._ff_Sa, 0) / n

    #: [m] shared mode weighs the operator's angular acceleration α [rad/s²] as the linear one, ℓα, of a
    #: point this far from the wrist (the handle's lever): its variance is Σ_op's (hand block, mean
    #: diagonal) / ℓ². With ℓ = 1 (the variance taken in rad/s² as it is in m/s²) the person had about
    #: half the say on the rotations (trace Λ_r / 3 ≈ 0.5 against 0.02 on the positions) and their
    #: delayed rotation held the welded turn back (valve_turn_pose shared seed 1: stalled at 49°)
    ROTATION_LEVER = 0.1

    def _held_centres(self, means: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """:func:`~teleassist.assistant.held.held_centres` for the current frames' ``means`` (cached
        with :meth:`_held_axes`'s key)."""
        c = getattr(self, "_centres", None)
        if c is None or c[0] is not self._axes:
            c = self._centres = (self._axes, held_centres(means, np.asarray(self.model.grip) > 0.5, axes))
        return c[1]

    def _pose_command(self, t: float, state: int, op, Sigma_op, held_motion=None) -> np.ndarray:
        """A pose model's angular accelerations α (3H,) [rad/s²] at ``t`` [s] (autonomous, shared;
        the class docstring): the plan's orientation target, feedforward and rotational impedance
        (rate-limited), fused in shared mode with the operator's rotation. ``held_motion`` = (x (D,) [m],
        ẋ (D,) [m/s], u (D,) [m/s²], the components' world means (K, D) [m]): the hands and this tick's
        linear command, for a yielded hand welded to an object turning about an axis
        (:func:`~teleassist.assistant.held.turn_with_held`). Sets :attr:`_pose_log`."""
        plan, H, D = self.plan, self.H, self.D
        tau_k = (t - plan.t0) / self.model.dt
        k = int(min(max(tau_k, 0.0), plan.alpha.shape[0] - 1))
        a = min(max(tau_k - k, 0.0), 1.0)
        T = plan.orientations.shape[0]
        q0, q1 = plan.orientations[k], plan.orientations[min(k + 1, T - 1)]
        q1 = np.where((np.einsum("hi,hi->h", q0, q1) < 0)[:, None], -q1, q1)
        q_ref = (1 - a) * q0 + a * q1
        q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
        w_ref = ((1 - a) * plan.angular_velocities[k] + a * plan.angular_velocities[min(k + 1, T - 1)]).reshape(D)
        if k == 0:
            a_ff, S_ff = plan.alpha[0], plan.Sigma_alpha[0]
        else:
            a_ff = (1 - a) * plan.alpha[k - 1] + a * plan.alpha[k]
            S_ff = (1 - a) * plan.Sigma_alpha[k - 1] + a * plan.Sigma_alpha[k]
        kk = min(k, plan.K_rot.shape[0] - 1)
        if state == PLAN_HOLD:
            q_ref, w_ref, a_ff = plan.orientations[-1].copy(), np.zeros(D), np.zeros(D)
        if self._close_awaited_at_limit() and self._rolled_grip():
            # the close waits at its phase limit with a rolled grip: the hands are held at the close's
            # hold orientation (_close_hold_orientation), the one its test measures them against
            # (_hold_rotation_m2), not at the plan's: there the plan's orientation drifted 4.6-5.7 deg off
            # the hold's product mean while the last centimetres were made (the hands had been within 1 deg
            # of it), and the close was let through at 0.7-1.0 of the test's bound (2 sigma per dimension,
            # up to 8.2 deg about its widest axis): grasps 4.4-5.8 deg from the scene's grip
            # (valve_turn_pose out_of_range plain seeds 0-9, session 23)
            q_hold = self._close_hold_orientation()
            if q_hold is not None:
                q_ref = q_hold.reshape(H, 4).copy()
                w_ref, a_ff = np.zeros(D), np.zeros(D)
        free = self.yielded or self.disagreement.yielding
        if self._release_held and not free:
            free = not self._turns_held_object(self._phase.components_in_world()[0])
        if self.gripper.closed and free:
            # the model yields with the object held (shared, intent.py): its rotations too. Its plan, held
            # at the phase past the turn, would turn the held handle back to the retract's orientation
            # (valve_turn_pose shared seed 1: the valve back from 85° to −10°, 126 N); the hand's
            # orientation is left to what it holds and to the operator, damped (target: where it is).
            # Not while the model's own release merely waits for the operator (_release_held: the phase
            # held at the release's limit, the plan's orientation there the release's): left to what it
            # holds then, the held valve turned on under the position plan's pull along the rim, to
            # 105-110 deg (valve_turn_pose shared out_of_range plain seeds 0-6, session 17)
            q_ref = self._pose_now[: 4 * H].reshape(H, 4).copy()
            w_ref, a_ff = np.zeros(D), np.zeros(D)
            if held_motion is not None and (self.yielded or self.disagreement.yielding):
                # yielded with an object turning about an axis: the target turns with it as the hands'
                # positions move (held.turn_with_held), not held against the turn (which stalled the
                # welded valve at 84-98 deg on a wrist stop: other_intent, session 17)
                x, xd, u, means = held_motion
                axes = self._held_axes(means)
                if np.all(np.isfinite(axes)):
                    w_ref, a_ff = turn_with_held(x, xd, u, self._held_centres(means, axes), axes)
        if self.tick < self.start_fade_ticks:
            a_ff = (self.tick / self.start_fade_ticks) * a_ff
        a_ff, S_ff = self._replan_average_rot(a_ff, S_ff)
        # the executed rotational stiffness: the plan's, rate-limited as the stiffness (executed_impedance)
        K_plan, D_plan = plan.K_rot[kk], plan.D_rot[kk]
        if self._Kr_exec is None:
            self._Kr_exec, self._Dr_exec = K_plan.copy(), D_plan.copy()
        elif not np.array_equal(K_plan, self._Kr_exec):
            Kr = rate_limited_stiffness(self._Kr_exec, K_plan, self.model.stiffness_rate)
            if Kr is K_plan:
                self._Kr_exec, self._Dr_exec = K_plan.copy(), D_plan.copy()
            else:
                Kr = clamp_stiffness(Kr, *self.k_rot_range)[0]
                self._Kr_exec, self._Dr_exec = Kr, damping_from_stiffness(Kr)
        Kr, Dr = self._Kr_exec, self._Dr_exec
        w = self._pose_now[4 * H :]
        e = np.empty(D)
        R_ref = []
        for i in range(H):
            R_i = pin.Quaternion(q_ref[i, 3], q_ref[i, 0], q_ref[i, 1], q_ref[i, 2]).toRotationMatrix()
            R_ref.append(R_i)
            e[3 * i : 3 * i + 3] = pin.log3(R_i @ self._hand_rotations[i].T)
        spring = Kr @ e
        a_max = float(getattr(self.qp, "_alpha_max", math.inf))
        for i in range(H):  # the spring saturated per hand, as the QP's orientation law does
            n = _norm(spring[3 * i : 3 * i + 3])
            if n > a_max:
                spring[3 * i : 3 * i + 3] *= a_max / n
        alpha_model = a_ff + spring + Dr @ (w_ref - w)
        a_op, S_op = None, None
        if self.mode == "shared" and op.engaged and op.u is not None and op.rotation is not None and Sigma_op is not None:
            k_o, d_o = self.orientation_gains
            a_op = alpha_model.copy()
            s_op = np.full(D, 1e12)  # a hand without a commanded rotation: the model's
            for i in range(H):
                R_op = op.rotation[i]
                if R_op is None:
                    continue
                a_op[3 * i : 3 * i + 3] = k_o * pin.log3(np.asarray(R_op, float) @ self._hand_rotations[i].T) - d_o * w[3 * i : 3 * i + 3]
                s_op[3 * i : 3 * i + 3] = float(np.trace(Sigma_op[3 * i : 3 * i + 3, 3 * i : 3 * i + 3])) / 3.0 / self.ROTATION_LEVER**2
            S_op = np.diag(s_op)
        fusion = self.arbiter_rot.command(alpha_model, S_ff, a_op, S_op, released=op.link_up and not op.engaged)
        alpha = fusion.u
        has = a_op is not None
        if self._had_rot_input and not has and self._last_alpha is not None:  # the operator's share ends: faded out
            self._rot_bump = self._start_fade(self._last_alpha - alpha)
        alpha, self._rot_bump = _faded(alpha, self._rot_bump)
        self._had_rot_input, self._last_alpha = has, alpha.copy()
        err = np.array([math.degrees(_norm(e[3 * i : 3 * i + 3])) for i in range(H)])
        self._pose_log = (q_ref, Kr, alpha, err, fusion.authority_level)
        return alpha

    def step(
        self,
        t: float,
        q: np.ndarray,
        v: np.ndarray,
        command: Any = None,
        wrist_forces: Mapping[str, np.ndarray] | None = None,
        holding: Mapping[str, bool] | None = None,
    ) -> AssistantOutput:
        """One control tick at time ``t`` [s] from the measured (q, q̇) and the operator's command.

        ``wrist_forces``: hand name → (3,) force [N, world] that the held object exerts on the
        hand (the wrist force/torque sensor), for the load feed-forward
        (:class:`~teleassist.assistant.loads.LoadCompensation`).

        ``holding``: hand name → the gripper reports it holds an object (``None``: no report; the
        last request is taken for the state). Teleop and shared read it to tell an operator's close
        that took from one that did not (an attempt, tried again after ``grasp_retry``).

        CPython's cyclic garbage collector is kept out of the tick (:attr:`collector`, a
        :class:`~teleassist.assistant.collector.TickCollector`): a collection the tick's
        allocations call for runs after it.
        """
        with self.collector:
            return self._step(t, q, v, command, wrist_forces, holding)

    def _step(self, t: float, q: np.ndarray, v: np.ndarray, command: Any, wrist_forces, holding) -> AssistantOutput:
        """:meth:`step`'s tick, with the collector off."""
        HandTarget = _HandTarget or _hand_target_class()

        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        zeta = self.hand_state(q, v)
        if self.pose:
            self._pose_now = self.hand_pose_state()
        self._step_time = t
        handover = self._handover
        # the planner plans in the model's coordinates: with the goal offset e_Y (yielded), the hands
        # are at x − e_Y there, and the plan's reference is shifted back by e_Y below
        zeta_plan = zeta
        if any(self.disagreement.offset.tolist()):  # (ndarray.any() without its Python wrapper)
            zeta_plan = zeta.copy()
            zeta_plan[: self.D] -= self.disagreement.offset
        asked = False
        polled = self._polled
        if polled is not None:  # a worker's plan, read in the last tick: installed now, before any request
            self._polled = None
            self._install(polled)
        if self.plan is None:
            self.replan(t, zeta_plan)  # the first plan: nothing to track before it
        elif (self.tick % self.replan_ticks == 0 or self._force_replan) and not handover.busy and handover.alive:
            self._request_plan(t, zeta_plan)
            # a worker's plan is read at the earliest in the tick after the one that asked for it:
            # the request's send and the plan's install are the tick's two dearest extras, kept in
            # two ticks (on a loaded machine a third of the plans were there already, the sender
            # descheduled after its send: those ticks were 143 of the 187 slowest in 10 s)
            asked = self.planner_worker != "sync"
        result = None if (asked or polled is not None) else handover.poll(t)
        if result is not None:
            if self.planner_worker == "sync" or (self.tick + 1) % self.replan_ticks == 0:
                self._install(result)  # (a worker's: at once when the next tick sends a job, as before)
            else:
                # a worker's plan is read in one tick and installed at the start of the next: the
                # read (poll(2), the pipe, the unpickled notice, the copy out of the shared buffer,
                # ~75-90 µs thread CPU in situ) and the install (the phase restored, the new gains'
                # rate limit, the active components at the new phase, the plan's log summary) were
                # the slowest 1 % of the ticks together (talos_upper, process worker); not when the
                # next tick sends a job: the install would join the request's send there
                self._polled = result
        self.tick += 1
        plan = self.plan
        tau_k = (t - plan.t0) / self.model.dt
        state = self._plan_state(t - plan.t0, tau_k >= plan.u.shape[0] - 1)
        zeta_ref, u_ff, Sigma_u, K_plan, D_plan = self.plan_command(t)
        K, Dm = self.executed_impedance(K_plan, D_plan, self._K_source)
        x, xd = zeta[: self.D], zeta[self.D :]
        if state == PLAN_HOLD:
            # the planner is gone past the plan's end: hold its last point, last stiffness, no feed-forward
            zeta_ref = np.concatenate([plan.zeta[-1, : self.D], np.zeros(self.D)])
            u_ff = np.zeros(self.D)
        means, precisions = self._phase.components_in_world()
        # each hand's speed [m/s] (what np.linalg.norm(·, axis=1) computes, without its wrapper)
        xd3 = xd.reshape(self.H, 3)
        speeds = np.sqrt(_add_reduce(xd3 * xd3, 1))
        hand_speed = float(_max_reduce(speeds))
        yielding = self.yielded or self.disagreement.yielding
        turning = self.pose and self.mode != "teleop" and self._turns_held_object(means)
        if turning:  # (teleop: the operator's gripper; the model's changes nothing)
            self._release_orientation()
        e_I, m2_hold = self.gripper.pull(x, self.phase, means, precisions, self.control_dt, hand_speed, not yielding, velocity=xd)
        if self.mode == "shared" and self.model.yield_to_operator:
            e_I = self._pull_fade(e_I)
        hand_rotations = self._hand_rotations  # live views of data.oMf, set by hand_state above
        op = self.reader.read(command, zeta, self.K_op, self.D_op, self.model.operator_variance, hand_rotations)
        self._turn_hands(op)
        u_op, Sigma_op, op_grasp = op.u, op.Sigma, op.grasp
        yield_on = self.mode == "shared" and self.model.yield_to_operator
        # a pose model's gripper closed on its object (a 6-D weld) and the operator commanding away
        # from it (_leaving_weld): no evidence for the yield, no authority over the object, the goal
        # offset kept, and the operator's leave is its release (open first, then the hand moves)
        commanding = bool(yield_on and self.pose and self.gripper.closed and op.position is not None and op.engaged and u_op is not None)
        leaving = bool(commanding and self._leaving_weld(op.position, x, means, precisions))
        # once the command has left the weld in this engagement (clutch held, object held), what it
        # commands until the clutch is released or the object let go is no evidence for the yield
        # and does not move the yielded goal (the goal offset kept), as while it leaves. Why: the
        # leave is seen only while the command is weld_leave_distance off the object's plane; a
        # person going for the pre-grasp moves there in submovements and at rest the index follows
        # the hand back (reindex_time), so between them the command lies 1.8-4 cm off the plane and
        # 20-60 deg back along the rim: on 2c62f45, valve_turn_pose shared out_of_range plain seed
        # 1, that counted as a disagreement (CUSUM 0 -> 5.5 in 0.6 s after each leave's reset), the
        # model yielded at 10.14 s and the yielded goal, following that command, turned the wheel
        # back from 82 to 12 deg (the simulated person, which never saw its 12-mm grasp goal reached,
        # still wanted the hand open at the pre-grasp). A person who wants another angle pushes along
        # the rim, near the plane, and never leaves (other_intent): its evidence is as before.
        self._weld_left = commanding and (self._weld_left or leaving)
        left = leaving or self._weld_left
        if yield_on:
            # the model's goal follows the operator once it has yielded (intent.Disagreement.goal_offset)
            # (where the operator commands the hands; after a release of the clutch, where it last did)
            # minus where the model expects the hands at this phase: the model's goal becomes the operator's
            target = op.position if (op.position is not None and op.engaged and u_op is not None) else self.last_op_position
            if self.yielded and u_op is None:
                target = self._yielded_hold(x, means, target)
            else:
                self._yield_hold = None
            err = None if (target is None or left) else target - self._nominal_at(self.phase)[0].reshape(self.D)
            e_Y = self.disagreement.goal_offset(err, self.yielded)
        else:
            e_Y = np.zeros(self.D)
        u_model = u_ff + K @ (zeta_ref[: self.D] - x + e_I + e_Y) + Dm @ (zeta_ref[self.D :] - xd)
        if yield_on and self.disagreement.yielding:
            # and the model takes the hands to that goal, g = μ_φ + e_Y, in the yielded directions
            # with the teleoperation stiffness, weighted by the widening: A = W / λ_max (PSD, ρ n nᵀ
            # once W has reached n; continuous whatever n does since W is rate-limited),
            # + k_op A (g − x) − 2ξ (k_op A)^½ ẋ, ξ = 1/√2 (the plan alone, from the demonstrations'
            # spread at the end of the turn, is soft and slow exactly there); logged stiffness K + k_op A
            A = self.disagreement.W / self.disagreement.s.lambda_max
            w, V = np.linalg.eigh(0.5 * (A + A.T))
            sqrtA = (V * np.sqrt(np.maximum(w, 0.0))) @ V.T
            k_op = float(self.K_op[0, 0])
            goal = self._nominal_at(self.phase)[0].reshape(self.D) + e_Y
            u_model = u_model + k_op * A @ (goal - x) - 2.0 / math.sqrt(2.0) * math.sqrt(k_op) * sqrtA @ xd
            K = K + k_op * A
        if Sigma_op is not None and leaving:
            Sigma_op = Sigma_op * self.weld_leave.trust
        if Sigma_op is not None:
            # the operator's trust may change at once (a device coming to rest multiplies Σ_op by up
            # to 1e4 within 0.2 s; a new variance): its *precision* Σ_op⁻¹, the quantity the product
            # of Gaussians adds, is low-passed over operator_trust_time, so the authority changes by
            # at most ~control_dt / operator_trust_time of itself per tick (a low-pass of Σ_op itself
            # let a 51× step halve the authority in one tick: a 9.7 N·m torque step). The first
            # tick of an input takes it whole: the arbiter's clutch / link ramp brings it in.
            # (each inverse computed again only when its matrix's bits changed: teleassist._kept)
            P_op = self._inv_Sigma_op(Sigma_op)
            if self._P_op is None:
                self._P_op = P_op.copy()
            else:
                self._P_op += self._trust_alpha * (P_op - self._P_op)
            Sigma_op = self._inv_P_op(self._P_op)
        else:
            self._P_op = None
        if op.position is not None:
            self.last_op_position = op.position
        if self.options is not None:
            # goal inference: the operator's commanded positions, when it commands (link up, clutch held)
            x_cmd = op.position if (op.link_up and op.engaged and op.position is not None) else None
            self.options.update(x_cmd, self.phase, 1.0 - float(op.rest), velocity=op.velocity, hands=x)
            if self._option_holding() and self.phase >= self.options.split - 1e-6:
                self._option_waited += self.control_dt

        if self.mode == "teleop" and u_op is None:
            # link down or clutch released in pure teleoperation: hold the last commanded pose,
            # except a hand that holds an object: it is held where it was when the input ended.
            # The last commanded pose of a hand on a valve's handle is where the handle cannot go
            # (the person's target 1.6–4.4 cm along the valve's axis): held there, the spring kept
            # pulling the handle with ~27 N for a whole 2 s dropout (session 9's final, valve
            # teleop dropout seed 7845857183768146937: the valve slid back to −5.9°, then stuck).
            # (Tried: the last commanded pose without its part along n̂, _limit_axial: plain seeds
            # 0–4 noisy_delayed 3/5 against 4/5 this way.)
            # Only a hand whose held object has a constrained direction n̂ (_held_axes: a valve's
            # handle); a hand that carries a free object (a lift: no n̂) keeps the last commanded
            # pose: held where it was, it would be held where the load's weight has let it sag, and
            # each clutch release of a lift would lower the box (session 11's final, bimanual_reach
            # teleop noisy_delayed seed 7148364069257352841: lifted 4.0 cm before, -0.6 cm).
            hold = x if self.last_op_position is None else self.last_op_position
            pinned = self._pinned_hands(means)
            if any(pinned):
                if self._held_hold is None:
                    self._held_hold = np.array(hold, dtype=float)
                    for i in range(self.H):
                        if pinned[i]:
                            self._held_hold[3 * i : 3 * i + 3] = x[3 * i : 3 * i + 3]
                    if self.pose:  # a welded hand is held in orientation where it is, too (_bound_rotation_lead)
                        self._bound_rotation_lead(pinned, 0.0)
                hold = self._held_hold
            u_op_hold = operator_acceleration(hold, np.zeros(self.D), x, xd, self.K_op, self.D_op)
            fusion = self.arbiter.command(u_op_hold, Sigma_u, None, None)
            u = u_op_hold
            K_exec = self.K_op
            authority = 0.0
            u = self._bumpless(u, False, on_start=True)
        else:
            self._held_hold = None
            if yield_on:
                # evidence of a persistent disagreement widens the model's covariance along it
                z2 = None
                if op.position is not None and op.engaged and u_op is not None and self.gripper.closed and not left:
                    lo, hi = self.phase - self.disagreement.s.behind, self.phase + self.disagreement.s.ahead
                    cand = np.flatnonzero((self.model.time_mean >= lo) & (self.model.time_mean <= hi))
                    z2 = self.disagreement.position_z2(
                        op.position, operator_position_covariance(command, self.model.hands, self.D), means, self._phase.component_covariances(), cand
                    )
                if leaving and (self.disagreement.cusum > 0.0 or self.disagreement.fired):
                    self.disagreement.release()  # the evidence was about the object; the operator leaves it
                Sigma_u = self.disagreement.update(u_model, Sigma_u, u_op, z2)
                if self.disagreement.fired and self.gripper.closed and not self.yielded:
                    self.yielded = True
                    _log.info("t=%.3f s: yielding to the operator (CUSUM %.2f s >= h = %.2f s)", t, self.disagreement.cusum, self.disagreement.threshold)
            fusion = self.arbiter.command(u_model, Sigma_u, u_op, Sigma_op, released=op.link_up and not op.engaged)
            u = fusion.u
            K_exec = self.K_op if self.mode == "teleop" else K
            authority = fusion.authority_level
            if self.mode == "shared":
                u = self._bumpless(u, u_op is not None)
            elif self.mode == "teleop":
                u = self._grasp_brake(t, u, x, xd, op_grasp, holding)
                if self.pose:  # a welded hand's orientation target at most a tracking lag ahead of it
                    pinned = self._pinned_hands(means)
                    if any(pinned):
                        self._bound_rotation_lead(pinned, self.rotation_lead_bound)
                held = [bool(self._holds(h.name, holding)) for h in self.hands]
                u = self._limit_axial(u, held, means)
                u = self._bumpless(u, True, on_start=True)  # between the hold and the operator's command

        # gripper: the model's phase in autonomous mode; the operator's flags where it gives them
        # the gripper changes only where the demonstrations were (within progress_tolerance[1]);
        # far from them it keeps its state: never closes in the air, never drops what it holds
        if leaving:  # the operator leaves the welded object: its release request (consent to the model's release)
            op_grasp = {h: False for h in self.model.hands}
        act = self._phase.active(x)  # once for both (distance, grip)
        wanted = self._phase.grip(act) > 0.5 if self._phase.distance(act) <= self.model.progress_tolerance[1] else None
        if turning:
            wanted = self._pose_wanted(wanted)
        if yield_on and not self.yielded:
            wanted = self._release_wait(t, wanted, hand_speed, m2_hold, op_grasp if u_op is not None else None)
        if self.mode == "shared" and self._gripper_handed and u_op is not None and op_grasp.get(self.model.hands[0]):
            self._gripper_handed = False  # the person closes again: a new grasp, the model's gripper is back
        if self.mode == "shared" and self.yielded:
            # yielded with the object held: the model's gripper changes only on the operator's
            # request (it is turning the valve on; no release of the model's own while it does)
            req0 = op_grasp.get(self.model.hands[0]) if u_op is not None else None
            if leaving and hand_speed > self.model.grasp_speed:
                req0 = None  # the release on a leave waits for the hand at rest (open first, then the hand moves)
            model_grip = self.gripper.follow(bool(req0)) if req0 is not None else self.gripper.closed
        elif self.mode == "shared" and self._gripper_handed:
            # the person let go of what the model had yielded to them: the model does not grasp it
            # again on its own (its phase still says "grip": it held while yielded) while the person
            # pulls away; session 8, valve shared noisy_delayed seed 8658557041578716436: opened for
            # one tick, re-closed at once, 27 N on the handle
            model_grip = self.gripper.closed
        else:
            if self._follow_undo is not None and holding is not None and not holding.get(self.model.hands[0], False):
                self.gripper.restore(self._follow_undo)  # the operator's close, followed last tick, did not take
            m2_grip = m2_hold
            if self.pose and not self.gripper.closed:  # a pose model's close also waits for the hand's orientation
                if self.mode != "teleop":
                    self._close_wait_at_hold(m2_hold)
                m2_grip = max(m2_hold, self._hold_rotation_m2() / self.HOLD_ROTATION_SIGMA**2)
            model_grip = self.gripper.update(wanted, hand_speed, m2_grip)
        self._follow_undo = None
        slow = hand_speed <= self.model.grasp_speed
        # each hand's own speed [m/s]: teleop's close of a hand waits for that hand at rest, not for
        # every hand at once (a 2 mm tremor at 10 Hz moves each hand at up to ~0.055 m/s about a still
        # point; each hand's speed falls below grasp_speed twice a period, the fastest hand's never)
        grasp = {}
        for i_h, h in enumerate(self.model.hands):
            if self.mode == "autonomous":
                grasp[h] = model_grip
            elif self.mode == "teleop":
                # link down: keep the gripper as the operator last left it. The operator's close is
                # carried out on a hand at rest (its own speed ≤ grasp_speed, as the model's own):
                # held until they are, not sent to the gripper at every tick while the hand still
                # travels (closing at up to the gripper's own 0.1 m/s, after up to 110 refusals).
                # A close that did not take (the gripper reports it holds nothing: the hand was
                # not at the handle) is one attempt; the next waits grasp_retry [s], the time a
                # gripper takes to close on nothing and open again, and a hand at rest again
                # While the brake holds the hand for its close (_grasp_brake), the close also waits
                # for the hand's commanded acceleration ‖u_h‖ ≤ GRASP_ACCEL: a weld made while the
                # arm is driven to decelerate hands that drive to the handle (its effective mass
                # ~8 kg at the handle: 2.5 m/s² is ~20 N at once, faster than _limit_push's 20 ms
                # reading; session 11's scripted teleop grasps, 20 of 50 above 18 N within 0.3 s).
                # The brake's critically damped hold settles within its 0.3 s; while it holds, the
                # close also waits for the hand near rest (≤ GRASP_SETTLE_SPEED: a weld at 13.5 mm/s
                # put 18.5 N on the handle at its own tick, ~1 400 N per m/s there); once it gives
                # up, the speed alone (a close must still be possible for a hand that never settles).
                req = bool(op_grasp.get(h, False) if u_op is not None else self._last_grasp.get(h, False))
                held = self._holds(h, holding)
                if req and not held:
                    braked = h in self._braking
                    settled = not braked or _norm(u[3 * i_h : 3 * i_h + 3]) <= self.GRASP_ACCEL
                    v_close = min(self.model.grasp_speed, self.GRASP_SETTLE_SPEED) if braked else self.model.grasp_speed
                    req = self._close_attempt(h, t, bool(speeds[i_h] <= v_close) and settled)
                grasp[h] = req
            else:
                # shared: close when either asks (the world checks the hand is at the handle),
                # the operator's request on a hand at rest (held until it is); open only when
                # both agree: nothing is dropped on a late or mistaken request. As in teleop, a
                # close is kept while the gripper *holds* (its report), and one that did not take
                # (the hand not at the handle) is an attempt, tried again after grasp_retry: not
                # sent at every tick while the hands travel on (session 12's evaluation: 1 560
                # refusals in one trial, then a close at 0.10 m/s).
                req = op_grasp.get(h) if u_op is not None else None
                if req:
                    held = self._holds(h, holding)
                    if not held:
                        req = self._close_attempt(h, t, slow)
                grasp[h] = model_grip if req is None else (req or model_grip)
        if self.mode == "shared" and grasp and self.model.hands and grasp[self.model.hands[0]] != self.gripper.closed:
            # the operator's close was honoured: the model's gripper is the executed one (its phase
            # does not wait for a grasp that was made). With a gripper that reports, whether it was
            # made is known at the next tick: if it did not take, the model's gripper goes back
            # to where it was (above), not closed on nothing (and re-sent at every tick)
            if holding is not None and grasp[self.model.hands[0]]:
                self._follow_undo = self.gripper.state()
            self.gripper.follow(grasp[self.model.hands[0]])
        if (
            self.mode == "shared"
            and grasp
            and self._last_grasp.get(self.model.hands[0], False)
            and not grasp[self.model.hands[0]]
            and (holding is None or holding.get(self.model.hands[0], False))
        ):
            # the object is let go: the evidence about this grasp is over
            self.disagreement.release()
            self._gripper_handed = self.yielded  # let go after a yield: the person's gripper until they close it
            self.yielded = False
        if self.model.hands:
            h0 = self.model.hands[0]
            if self.mode != "teleop":
                self._changes_made = self.gripper.next
            elif grasp.get(h0, False) != self._last_grasp.get(h0, False):
                self._count_change(bool(grasp.get(h0, False)), x)
        self._last_grasp = grasp
        self._last_x = x.copy()

        u = self._mode_fade(u)
        wrist = self.wrist.read(wrist_forces)  # parsed, guarded, filtered once (assistant.wrist)
        closed = {h.name: bool(self._holds(h.name, holding)) for h in self.hands}  # (_last_grasp is this tick's grasp now)
        u = self._limit_push(u, wrist.raw, wrist.filtered, self._grasp_limits(t, closed, self._held_axes(means) if self.mode == "teleop" else None))
        alpha = None
        if self.pose and self.mode != "teleop":
            alpha = self._pose_command(t, state, op, Sigma_op, (x, xd, u, means))
            self._pose_posture(t, q)
        targets = {}
        for i, h in enumerate(self.hands):
            if alpha is not None:  # the plan's orientation (_pose_command): its angular acceleration
                targets[h.name] = HandTarget(acceleration=u[3 * i : 3 * i + 3], angular_acceleration=alpha[3 * i : 3 * i + 3])
                continue
            # a hand holding the object keeps held_orientation_gain of its orientation law (a
            # point-grasped box leaves the hands free to turn: the full law, kept, would make the
            # QP trade the hands' positions for their orientation); changed over 0.2 s, no step
            goal = self.model.held_orientation_gain if grasp.get(h.name, False) else 1.0
            self._orientation_scale[i] += min(1.0, self.control_dt / 0.2) * (goal - self._orientation_scale[i])
            g = float(self._orientation_scale[i])
            # the orientation target is replaced, never written to (_turn_hands): the same array as
            # last tick was checked then
            R_i = self.rotation_target[i]
            targets[h.name] = HandTarget.oriented(
                u[3 * i : 3 * i + 3], R_i, g * self.orientation_gains[0], g * self.orientation_gains[1],
                rotation_checked=R_i is self._rotation_checked[i],
            )
            self._rotation_checked[i] = R_i
        if self._floating:
            result = self.qp.step(q, v, targets)
        else:  # the held object's force enters the joint-limit bounds (issue 17)
            # low-passed: the raw reading closes a 1 kHz loop through the bounds (assistant.wrist)
            result = self.qp.step(q, v, targets, hand_forces=wrist.filtered if self.limit_forces else None)
        tau = np.asarray(result.tau, dtype=float)
        tau = self.loads(q, tau, wrist.raw)
        option = self._option
        if self.options is not None and self.options.active != self._option:
            self._switch_option(self.options.active)  # from the next tick on
        nominal_mean, nominal_std = self._nominal_at(self.phase)
        plan_path, plan_sigma = self._plan_summary(plan)
        stiffness, stiffness_full = self._logged_stiffness(K_exec)
        internals = {
            "phase": np.array(self.phase),
            "authority": np.array(authority),
            # the hands' own 3 × 3 blocks of the diagonal (H, 3, 3)
            "stiffness": stiffness,
            "stiffness_full": stiffness_full,
            "u_model": u_model,
            "hold_pull": e_I.copy(),
            "push_limit": self._push_scale.copy(),
            "intent_z2": np.array(self.disagreement.z2),
            "intent_cusum": np.array(self.disagreement.cusum),
            "intent_fired": np.array(float(self.disagreement.fired)),
            "intent_lambda": np.array(self.disagreement.lam),
            "intent_disagree": np.array(float(self.disagreement.disagrees)),
            "intent_evidence": np.array(float(self.disagreement.evidence)),
            "intent_yielded": np.array(float(self.yielded)),
            "intent_release_held": np.array(float(self._release_held)),
            "intent_offset": e_Y.copy(),
            "u_command": u,
            "u_operator": self._nan_D.copy() if u_op is None else u_op,
            # the operator's share of the executed acceleration, Λ u_op [m/s²] (0 when link down)
            "operator_share": np.zeros(self.D) if u_op is None else fusion.authority @ u_op,
            # where the operator's command sends the hands (after indexing / rate integration) [m]
            "operator_target": self._nan_D.copy() if op.position is None else op.position,
            "operator_rest": np.array(op.rest),
            "plan_target": zeta_ref[: self.D].reshape(self.H, 3),
            "plan_mean": nominal_mean,
            "plan_std": nominal_std,
            "phase_rate": np.array(self.rate),
            "progress_sigma": np.array(self.progress_sigma),
            "phase_lag": np.array([self._phase.lag, self._phase.across]),  # [s] behind the plan, [m] off its path
            "plan_path": plan_path,
            "plan_sigma": plan_sigma,
            "grip_model": np.array(float(model_grip)),
            "qp_ok": np.array(float(result.status == "ok")),
            "load": self.loads.load.copy(),
            # the hands' orientation targets as unit quaternions (H, 4) in Pinocchio's order x, y, z, w
            "rotation_target": self._rotation_quaternions() if alpha is None else self._pose_log[0],
            "plan_age": np.array(t - plan.t0),
            "plan_state": np.array(float(state)),
        }
        if self.pose:
            if alpha is None:  # teleop: the operator's orientation law (the orientation gains)
                Kr = self.orientation_gains[0] * np.eye(self.D)
                R_t = self.rotation_target
                err = np.array([math.degrees(_norm(pin.log3(R_t[i] @ self._hand_rotations[i].T))) for i in range(self.H)])
                internals["u_angular"] = self._nan_D.copy()
                internals["authority_rotation"] = np.array(1.0)
            else:
                _, Kr, a_cmd, err, auth_r = self._pose_log
                internals["u_angular"] = a_cmd
                internals["authority_rotation"] = np.array(auth_r)  # trace(Λ_r) / 3H: the operator's share of the rotations
            internals["rotational_stiffness"] = self.I_eff * split_hands(Kr, self.H)  # [N·m/rad]
            internals["rotation_error"] = err  # [deg]
        if self.options is not None:
            internals["option"] = np.array(float(option))  # the option planned with this tick
            internals["option_p"] = self.options.p  # (n,) the posterior over the options
            internals["option_evidence"] = self.options.loglik.copy()  # (n,) ℓ(o) − max ℓ [nats], 0 without input
            # (n, D) [m, world] where each option takes the hands next (OptionPosterior.goals): the
            # metric's "motion towards an option" reads the device against these, not the posterior
            internals["option_goals"] = self.options.goals(self.phase)
            # (n, D) [m, world] where each option had the hands before (OptionPosterior.backs, from
            # the measured hands): a motion faster back there than towards an option is not towards it
            internals["option_backs"] = self.options.backs(self.phase, x)
        return AssistantOutput(tau, grasp, internals, result)
