"""Whole-body QP inverse dynamics on a floating base: a humanoid standing on its feet while its hands work.

One control step (:meth:`WholeBodyQP.step`, same interface as
:meth:`teleassist.robot.qpid.QPInverseDynamics.step`) solves, for the state (q, q̇) of a robot with a
free-flyer root (nv = 6 + n_a) and the feet in contact with flat ground, over x = [q̈ (nv), f (6 n_c)]::

    minimize   Σ_hands ‖W½ (J q̈ + J̇ q̇ − ẍ_des)‖²                hand tasks (as in qpid.py)
             + ‖W_c½ (J_com q̈ + J̇_com q̇ − c̈_des)‖²             CoM over the support polygon
             + w_b ‖J_b,ω q̈ + J̇_b,ω q̇ − ω̇_des‖²                 base (pelvis) kept upright
             + w_p ‖q̈_a − q̈_p‖²                                  posture of the actuated joints
             + ε ‖q̈‖² + ε_f ‖f‖²                                 regularization
             + w_Δτ ‖M_a q̈ + h_a − J_c,aᵀ f − τ⁻‖²               torque rate (τ⁻ the last command)
    subject to M_u q̈ + h_u = J_c,uᵀ f                            floating-base rows (unactuated, 6)
               J_c q̈ + J̇_c q̇ = −K_p e_c − K_d J_c q̇              feet do not move (6 per foot, Baumgarte)
               τ_lo ≤ M_a q̈ + h_a − J_c,aᵀ f ≤ τ_hi              torque limits, τ = S(M q̈ + h − J_cᵀ f)
               |f_x|, |f_y| ≤ μ' f_z,  |τ_z| ≤ μ_z f_z             linearized friction (inner pyramid μ' = μ/√2)
               −l_x⁻ f_z ≤ −τ_y ≤ l_x⁺ f_z,  |τ_x| ≤ l_y f_z       centre of pressure inside the sole
               s f_min ≤ f_z ≤ s f_max                             unilateral, with a ramp s ∈ [0, 1]
               q̈_lo(q, q̇) ≤ q̈_a ≤ q̈_hi(q, q̇)                      position/velocity limits over a horizon

* f = (f_x, f_y, f_z, τ_x, τ_y, τ_z) [N, N·m] is the wrench the ground exerts on a foot, in the sole
  frame (LOCAL: origin at the sole's centre, z along the sole's normal); J_c its LOCAL 6-D frame
  Jacobian, J̇_c q̇ the spatial acceleration at q̈ = 0 (what ``pinocchio.constraintDynamics`` uses for a
  ``CONTACT_6D``). e_c = log6(oMc_ref⁻¹ oMc), the sole's drift from where it touched down.
* CoM: c̈_des = K_com (c_ref − c) − D_com ċ with c_ref above the centre of the support polygon (the
  mid-point of the feet in contact, ramp-weighted) at the reference height; ``com_weight`` (3,) per
  world axis [1/(m/s²)²] (the height is soft so the legs can bend when the hands reach down).
* Hands: exactly the acceleration law of qpid.py (``commanded_acceleration``, saturated spring,
  full 3×3 stiffness/damping, ``impedance="force"``), the Jacobians at the controlled point in
  LOCAL_WORLD_ALIGNED.
* A foot out of contact follows a 6-D pose task (``set_foot_target``; by default it is held where it
  stood when its contact was removed), in the same weighted sum.
* Torque rate: w_Δτ (``torque_rate_weight`` [1/(N·m)²]) pulls τ towards the previous step's command
  τ⁻. Without it the QP's optimum moves with an active set: once the feet's yaw torque |τ_z| reaches
  μ_z f_z (the torso turning, the hands on the valve), the remaining yaw moment is made by an
  internal couple, opposite f_x of up to 100 N on the two soles, built at ~15 N per step, which steps
  the hip and knee torques by 10–14 N·m per step (Talos, valve and box, autonomous and shared). The
  cost of such a couple is ε_f ‖f‖² alone (≈ 0.01 for 100 N), nothing against the tasks; w_Δτ = 0.01
  makes a 5 N·m step cost as much as a 0.5 m/s² hand-acceleration error, so the change is spread
  over a few ms. 0 turns it off (the earlier behaviour).
* Joint limits against what is realised: the bounds q̈_lo(q, q̇) ≤ q̈_a ≤ q̈_hi(q, q̇) (a critically damped
  approach over ``limit_horizon``) assume the q̈_a the QP gives is the one the robot makes. With an
  object held in both hands (a closed chain through it, and the load feed-forward added after the
  QP) it is not: standing Talos holding the box, the torso pitch made 1.3 rad/s² of the 4.8 its
  bound asked (d = −3.5 rad/s² for the whole hold, 0 to 1e-3 before the grasp) and hit its end stop
  at 0.24 rad/s, the stop stepping τ by 5.1 N·m. Both bounds are shifted by d̂ (n_a,) [rad/s²], the
  measured q̈_a − commanded q̈_a of the last step ((q̇ − q̇⁻)/Δt − q̈⁻), low-passed over
  ``limit_disturbance_filter`` τ_d [s], each step's sample clipped to ±``limit_disturbance_max``: the window keeps its
  width and bounds the acceleration the robot makes. Nothing else in the QP sees d̂ (logged as
  :attr:`WholeBodyQP.limit_disturbance`); 0 turns it off.
* Adding/removing a contact is ramped: :meth:`WholeBodyQP.remove_contact` lowers s (thus the largest
  normal force, and the smallest) linearly to 0 over ``duration`` [s] and then drops the contact's
  rows; :meth:`add_contact` enters it with s rising from 0, so the force never jumps.

Safety (same rules as the fixed-base layer): non-finite q, q̇ → :class:`~teleassist.errors.InputError`;
after the solve every equality, the torque bounds, friction/CoP rows and finiteness are checked; a
solver failure or a violation beyond tolerance returns the safe command (quasi-static gravity
compensation through the feet, f = argmin ‖J_c,uᵀ f − g_u‖, τ = S(g − J_cᵀ f) − D q̇_a, clipped to
±τ_max) with ``status = "fallback"`` and the reason. τ is zero on the six free-flyer rows, always.

Sizes for Talos (``robots/talos.toml``, two feet): 46 variables, 18 equalities, 50 inequality rows
(2 × 11 contact + 28 torque), 28 bounds.

Speed (``benchmarks/wholebody.py``): the torque rows come last and are left out of the first solve
(``lazy_torque_rows``): when its solution keeps every torque within its limit it is the optimum of
the whole QP too (adding constraints that the optimum satisfies does not move it); otherwise the
QP is solved again with them, and they stay in while a torque is within 1 % of its limit
(``torque_rows_hold`` steps). DAQP eliminates the equalities itself (``eq_reduction``). The task
rows, the projector, the cost, the constraint matrix and the bounds are filled by one numba kernel
(:func:`teleassist.robot._kernels.wb_assemble`; ``assembly="numpy"`` runs the same source in numpy,
the reference the tests compare it with), the residual checks by another (``wb_check``).
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

from ..errors import ConfigError, InputError
from . import _kernels
from .model import Robot
from .qpid import DynamicsTerms, HandTarget, QPInverseDynamics, StepResult

__all__ = ["FootContact", "load_feet", "WholeBodyQP", "WholeBodyStepResult", "WholeBodyTerms", "contact_rows"]

_LOCAL = pin.ReferenceFrame.LOCAL
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_BIG = 1e9  # stands in for an infinite bound (DAQP)
_SQRT2 = math.sqrt(2.0)
_max, _min = np.maximum.reduce, np.minimum.reduce


@dataclass(frozen=True)
class FootContact:
    """A flat foot: a sole frame and its rectangle, with the contact's friction and force limits.

    ``frame``: the sole frame (z along the sole normal, origin inside the rectangle);
    ``lx_front``, ``lx_back``, ``ly`` [m]: the rectangle is x ∈ [−lx_back, lx_front], y ∈ [−ly, ly]
    in that frame; ``mu`` Coulomb friction coefficient; ``mu_torsion`` [m] the yaw torque limit per
    unit normal force (|τ_z| ≤ mu_torsion f_z); ``f_min``, ``f_max`` [N] the normal force range.
    """

    name: str
    frame: str
    lx_front: float = 0.10
    lx_back: float = 0.11
    ly: float = 0.069
    mu: float = 0.3
    mu_torsion: float = 0.01
    f_min: float = 5.0
    f_max: float = 1500.0

    @property
    def centre(self) -> np.ndarray:
        """Centre of the sole rectangle in the sole frame [m]."""
        return np.array([0.5 * (self.lx_front - self.lx_back), 0.0, 0.0])


_FOOT_FIELDS = ("frame", "lx_front", "lx_back", "ly", "mu", "mu_torsion", "f_min", "f_max")


def load_feet(robot: Robot) -> tuple[FootContact, ...]:
    """The feet of ``robot`` from the ``[feet.<name>]`` tables of its TOML file (``robot.source``).

    Each table needs ``frame`` and may set the other :class:`FootContact` fields. Errors name the
    file and the field. A robot without a floating base or without feet gets a ConfigError.
    """
    path = robot.source
    if not robot.floating_base:
        raise ConfigError(path, "model.floating_base", "a whole-body robot with feet needs floating_base = true")
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    table = raw.get("feet")
    if not isinstance(table, dict) or not table:
        raise ConfigError(path, "feet", "expected [feet.<name>] tables (frame, lx_front, lx_back, ly, mu, ...)")
    feet = []
    for name, sec in table.items():
        if not isinstance(sec, dict):
            raise ConfigError(path, f"feet.{name}", "expected a table")
        for key in sec:
            if key not in _FOOT_FIELDS:
                raise ConfigError(path, f"feet.{name}.{key}", f"unknown field; known: {list(_FOOT_FIELDS)}")
        frame = sec.get("frame")
        if not isinstance(frame, str) or not robot.model.existFrame(frame):
            raise ConfigError(path, f"feet.{name}.frame", f"expected a frame of the model, got {frame!r}")
        kw = {}
        for key in _FOOT_FIELDS[1:]:
            if key in sec:
                val = sec[key]
                if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val < 0:
                    raise ConfigError(path, f"feet.{name}.{key}", f"expected a finite number >= 0, got {val!r}")
                kw[key] = float(val)
        foot = FootContact(name, frame, **kw)
        if foot.f_max <= foot.f_min:
            raise ConfigError(path, f"feet.{name}.f_max", f"must be above f_min = {foot.f_min} N")
        if foot.mu <= 0:
            raise ConfigError(path, f"feet.{name}.mu", "must be positive")
        feet.append(foot)
    return tuple(feet)


def contact_rows(foot: FootContact, cop_margin: float = 0.0, torsion_factor: float = 1.0) -> np.ndarray:
    """The (10, 6) rows C with C f ≤ 0 for the sole wrench f = (f_x, f_y, f_z, τ_x, τ_y, τ_z) [N, N·m]
    (sole frame): inner friction pyramid (μ/√2), yaw torque, centre of pressure inside the rectangle
    shrunk by ``cop_margin`` [m] on every side, yaw torque limit times ``torsion_factor``. The normal force bounds (f_min ≤ f_z ≤ f_max) come
    separately."""
    mu = foot.mu / _SQRT2
    lx_front, lx_back, ly = foot.lx_front - cop_margin, foot.lx_back - cop_margin, foot.ly - cop_margin
    if min(lx_front, lx_back, ly) <= 0:
        raise InputError(f"cop_margin: {cop_margin} m leaves nothing of foot {foot.name!r}")
    C = np.zeros((10, 6))
    C[0, [0, 2]] = 1.0, -mu  # f_x ≤ μ' f_z
    C[1, [0, 2]] = -1.0, -mu
    C[2, [1, 2]] = 1.0, -mu
    C[3, [1, 2]] = -1.0, -mu
    mu_z = foot.mu_torsion * torsion_factor
    C[4, [5, 2]] = 1.0, -mu_z  # |τ_z| ≤ μ_z f_z
    C[5, [5, 2]] = -1.0, -mu_z
    C[6, [4, 2]] = -1.0, -lx_front  # CoP x = −τ_y / f_z ≤ lx_front
    C[7, [4, 2]] = 1.0, -lx_back  # CoP x ≥ −lx_back
    C[8, [3, 2]] = 1.0, -ly  # CoP y = τ_x / f_z ≤ ly
    C[9, [3, 2]] = -1.0, -ly
    return C


@dataclass
class WholeBodyStepResult(StepResult):
    """:class:`StepResult` plus the contact quantities of the step.

    ``contact_wrenches`` foot name -> (6,) ground wrench on the foot in its sole frame [N, N·m];
    ``cop`` foot name -> (2,) centre of pressure in the sole frame [m] (NaN if unloaded); ``com``
    (3,) [m] and ``com_ref`` (3,) [m] in the world frame; ``contact_ramp`` foot name -> s ∈ [0, 1].
    """

    contact_wrenches: dict[str, np.ndarray] = field(default_factory=dict)
    cop: dict[str, np.ndarray] = field(default_factory=dict)
    com: np.ndarray | None = None
    com_ref: np.ndarray | None = None
    contact_ramp: dict[str, float] = field(default_factory=dict)


assert not hasattr(WholeBodyStepResult, "__post_init__") and "__slots__" not in vars(WholeBodyStepResult)  # what _ok_result relies on


def _ok_result(tau, qdd, residual, violation, accel_violation, commanded, timings, wrenches, cop, com, com_ref, ramp):
    """``WholeBodyStepResult(tau, qdd, "ok", "", residual, violation, accel_violation, commanded, timings,
    contact_wrenches=wrenches, cop=cop, com=com, com_ref=com_ref, contact_ramp=ramp)``: the dataclass's
    generated ``__init__`` (no ``__post_init__``, no slots) only stores each field in the instance
    ``__dict__``; this stores the same fields at once (as ``qpid._ok_result``)."""
    res = object.__new__(WholeBodyStepResult)
    res.__dict__.update(tau=tau, qdd=qdd, status="ok", reason="", residual=residual, bound_violation=violation,
                        accel_bound_violation=accel_violation, commanded=commanded, timings=timings,
                        contact_wrenches=wrenches, cop=cop, com=com, com_ref=com_ref, contact_ramp=ramp)
    return res


class WholeBodyTerms(DynamicsTerms):
    """:class:`DynamicsTerms` plus the feet and the centre of mass (computed once per step).

    After :meth:`update`: per foot ``Jc[k]`` (6, nv) LOCAL sole Jacobian, ``Jc_drift[k]`` (6,) spatial
    acceleration at q̈ = 0 (LOCAL), ``foot_placement[k]``; ``com`` (3,) [m], ``vcom`` (3,) [m/s],
    ``acom_drift`` (3,) [m/s²], ``Jcom`` (3, nv); ``base_rotation`` (3,3), ``base_omega`` (3,) [rad/s]
    world angular velocity of the pelvis; ``g`` is not computed here (only by the fallback).
    """

    def __init__(self, robot: Robot, feet: tuple[FootContact, ...]):
        super().__init__(robot)
        m = self.model
        self.foot_ids = [m.getFrameId(f.frame) for f in feet]
        nf, nv = len(feet), m.nv
        self.Jc_all = np.zeros((6 * nf, nv))  # the feet's Jacobians stacked (rows 6k..6k+5: foot k)
        self.Jc = self.Jc_all.reshape(nf, 6, nv)  # a view
        self.Jc_drift = np.zeros((nf, 6))
        self.Jc_drift_flat = self.Jc_drift.reshape(-1)  # a view (6 nf,)
        self.foot_placement: list[pin.SE3] = [pin.SE3.Identity() for _ in feet]
        self.com = np.zeros(3)
        self.vcom = np.zeros(3)
        self.acom_drift = np.zeros(3)
        self.Jcom = np.zeros((3, nv))
        self.base_rotation = np.eye(3)
        self.base_omega = np.zeros(3)
        self.hand_pos = np.zeros((len(robot.hands), 3))  # world position of each hand's controlled point [m]
        self.hand_rot = np.zeros((len(robot.hands), 3, 3))  # and its rotation
        self._J_flat = self.J.reshape(-1, nv)  # views for one 2-D matmul
        self._velocity_flat = self.velocity.reshape(-1)
        self._data_Jcom = self.data.Jcom  # a numpy view of pinocchio's (3, nv) buffer, as data.M / data.nle
        # the same for the CoM, its velocity and drift acceleration and the pelvis rotation (each read of
        # data.com[0] or data.oMi[1].rotation builds a new view of the same memory, ~2–4 µs)
        d = self.data
        self._data_com, self._data_vcom, self._data_acom = d.com[0], d.vcom[0], d.acom[0]
        self._data_base_rotation = d.oMi[1].rotation

    def update(self, q: np.ndarray, v: np.ndarray) -> None:
        """Same quantities as :meth:`DynamicsTerms.update` (one ``computeAllTerms`` instead of crba +
        nonLinearEffects + computeJointJacobians: measured 41 -> 25 µs for Talos), plus feet and CoM."""
        m, d = self.model, self.data
        # M (symmetric in pin 4.1's binding), nle, joint Jacobians, com, vcom, Jcom, and the joints'
        # spatial accelerations at q̈ = 0 (data.a: the J̇ q̇ terms, checked against forwardKinematics)
        pin.computeAllTerms(m, d, q, v)
        np.copyto(self.M, self._data_M)  # the live views of data.M, data.nle, data.Jcom (see __init__)
        if not self._crba_symmetric:
            self.M[self._lower] = self.M.T[self._lower]
        np.copyto(self.h, self._data_nle)
        np.copyto(self.Jcom, self._data_Jcom)
        self.com[:] = self._data_com
        self.vcom[:] = self._data_vcom
        for i, fid in enumerate(self.frame_ids):  # hands (2), not joints
            self.placement[i] = oMf = pin.updateFramePlacement(m, d, fid)
            self.hand_pos[i] = oMf.translation
            self.hand_rot[i] = oMf.rotation
            self.J[i] = pin.getFrameJacobian(m, d, fid, _LWA)
            self.Jdqd[i] = pin.getFrameClassicalAcceleration(m, d, fid, _LWA).vector
        np.matmul(self._J_flat, v, out=self._velocity_flat)
        self._chol = None
        self._factored = False
        for k, fid in enumerate(self.foot_ids):  # feet (2), not joints
            self.foot_placement[k] = pin.updateFramePlacement(m, d, fid)
            self.Jc[k] = pin.getFrameJacobian(m, d, fid, _LOCAL)
            self.Jc_drift[k] = pin.getFrameAcceleration(m, d, fid, _LOCAL).vector
        pin.centerOfMass(m, d, pin.KinematicLevel.ACCELERATION, False)  # subtree CoMs: from computeAllTerms
        self.acom_drift[:] = self._data_acom
        R = self._data_base_rotation  # a live view of data.oMi[1].rotation, as a fresh read gives
        self.base_rotation = R
        np.matmul(R, v[3:6], out=self.base_omega)  # the free-flyer's v[3:6] is ω in the pelvis frame


class WholeBodyQP:
    """Whole-body QP inverse dynamics for a floating-base ``robot`` with feet in contact.

    ``solver``: "daqp" (default: native workspace, equalities as DAQP's immutable rows) or
    "qpsolvers:<name>" (generic path through ``qpsolvers.solve_problem``, e.g. "qpsolvers:proxqp").
    ``feet``: the contacts (default :func:`load_feet` from the robot's TOML); every foot starts in
    contact with its sole where it is at the first step (or at ``q_default``). ``control_dt`` [s] is
    the step used by the contact ramps. ``assembly``: "auto" (the numba kernels when numba imports),
    "numba" or "numpy" (the kernels' source run by numpy). ``settings`` override the defaults in
    :attr:`DEFAULT_SETTINGS` and the robot's weights/QP settings (hand_linear, hand_angular,
    posture_stiffness, posture_damping, limit_horizon, max_hand_acceleration, ...).
    """

    DEFAULT_SETTINGS: Mapping[str, float] = {
        "posture": 1.0,  # w_p [1/(rad/s²)²], in the null space of the hand, CoM and base tasks
        "nullspace_damping": 1e-3,  # λ of the damped projector N
        "nullspace_refresh": 4,  # steps between two computations of N (see step)
        "regularization": 1e-6,  # ε on q̈
        "force_regularization": 1e-6,  # ε_f on f [1/N²]: spreads the load between the feet
        "com_weight_xy": 100.0,
        "com_weight_z": 1.0,  # soft: the height gives way to the hands (they may need a squat)
        "com_stiffness_z": 10.0,  # [1/s²]
        "com_damping_z": 6.0,  # [1/s]
        "com_stiffness": 100.0,  # K_com [1/s²]
        "com_damping": 20.0,  # D_com [1/s]
        "com_filter": 0.5,  # [s] time constant of c_ref moving to the support centre
        "base_weight": 1.0,  # w_b, pelvis orientation
        "base_stiffness": 100.0,  # [1/s²]
        "base_damping": 20.0,  # [1/s]
        "contact_stiffness": 0.0,  # Baumgarte K_p of the contact rows [1/s²]
        "contact_damping": 20.0,  # Baumgarte K_d [1/s] (kills a residual sole velocity)
        "swing_weight": 10.0,  # a free foot's pose task (LOCAL twist rows)
        "swing_stiffness": 100.0,  # [1/s²]
        "swing_damping": 20.0,  # [1/s]
        "cop_margin": 0.01,  # [m] the CoP is kept this far inside the sole's edges
        "torsion_factor": 0.5,  # the yaw torque is kept within this fraction of μ_z f_z
        "torque_tolerance": 1e-5,  # [N·m] QP solution beyond the torque bound → fallback
        "equality_tolerance": 1e-6,  # floating-base/contact rows, relative to 1 + max|rhs| of each block
        "friction_tolerance": 1e-5,  # [N] friction/CoP rows
        "fallback_damping": 2.0,  # joint damping of the safe command, per unit of tau_max [s/rad]
        "torque_rows_hold": 50,  # steps the torque rows stay in the QP after a torque came within 1 % of its limit
        "lazy_torque_rows": 1.0,  # 1: solve without the torque rows first (see step); 0: always with them
        "torque_rate_weight": 2e-2,  # w_Δτ [1/(N·m)²] on ‖τ − τ⁻‖² (see the module docstring); 0: off
        "limit_disturbance_filter": 0.02,  # τ_d [s] of d̂, the q̈_a the limits' bounds expect and do not get (module docstring); 0: off
        "limit_disturbance_max": 10.0,  # |d̂| ≤ this [rad/s²] per joint
    }

    def __init__(self, robot: Robot, solver: str = "daqp", *, feet: tuple[FootContact, ...] | None = None,
                 control_dt: float = 1e-3, solver_settings: Mapping[str, Any] | None = None,
                 assembly: str = "auto", **settings: float):
        if not isinstance(robot, Robot):
            raise InputError(f"robot: expected a teleassist.robot.Robot, got {type(robot).__name__}")
        if not robot.floating_base:
            raise InputError(f"robot {robot.name!r}: WholeBodyQP needs a floating base (use QPInverseDynamics for a fixed one)")
        if not (isinstance(control_dt, (int, float)) and math.isfinite(control_dt) and control_dt > 0):
            raise InputError(f"control_dt: expected a positive step [s], got {control_dt!r}")
        self.robot = robot
        self.control_dt = float(control_dt)
        self.feet = tuple(load_feet(robot) if feet is None else feet)
        self.foot_names = tuple(f.name for f in self.feet)
        cfg = dict(robot.weights)
        cfg.update(robot.qp)
        cfg.update(self.DEFAULT_SETTINGS)
        for k, val in settings.items():
            if k not in cfg:
                raise InputError(f"WholeBodyQP: unknown setting {k!r}; known: {sorted(cfg)}")
            val = float(val)
            if not math.isfinite(val) or val < 0:
                raise InputError(f"WholeBodyQP: setting {k} must be a non-negative number, got {val}")
            cfg[k] = val
        self.settings = cfg
        self._K_com = np.array([cfg["com_stiffness"], cfg["com_stiffness"], cfg["com_stiffness_z"]])
        self._D_com = np.array([cfg["com_damping"], cfg["com_damping"], cfg["com_damping_z"]])
        self.solver_name = solver
        self.solver_settings = dict(solver_settings or {})
        if assembly not in ("auto", "numba", "numpy"):
            raise InputError(f"assembly: expected 'auto', 'numba' or 'numpy', got {assembly!r}")
        if assembly == "numba" and not _kernels.HAVE_NUMBA:
            raise InputError("assembly='numba' but numba is not importable")
        compiled = assembly != "numpy" and _kernels.HAVE_NUMBA
        self.assembly = "numba" if compiled else "numpy"
        self._assemble = _kernels.wb_assemble if compiled else getattr(_kernels.wb_assemble, "py_func", _kernels.wb_assemble)
        self._check = _kernels.wb_check if compiled else getattr(_kernels.wb_check, "py_func", _kernels.wb_check)
        # the torque-rate term's and the limit disturbance's elementwise arithmetic (compiled only; the
        # numpy lines in step otherwise)
        self._torque_rate = _kernels.wb_torque_rate if compiled else None
        self._limit_kernel = _kernels.wb_limit_disturbance if compiled else None
        # the torque-rate term's products too, as the BLAS calls numpy's matmul makes (numpy's OpenBLAS)
        self._rate_kernel = compiled and _kernels.HAVE_NUMPY_BLAS
        if solver != "daqp" and not solver.startswith("qpsolvers:"):
            raise InputError(f"solver: expected 'daqp' or 'qpsolvers:<name>', got {solver!r}")
        m = robot.model
        self.nv, self.na = m.nv, m.nv - 6
        self._q_shape, self._v_shape = (m.nq,), (m.nv,)  # what _check_state compares (read once)
        self.terms = WholeBodyTerms(robot, self.feet)
        self.tau_max = np.array(robot.tau_max, dtype=float)
        self.tau_max_a = self.tau_max[6:].copy()
        self.q_default = np.array(robot.q_default, dtype=float)
        self.fallback_damping = cfg["fallback_damping"] * self.tau_max_a
        # the acceleration law of the hands is qpid's: borrow its method and the attributes it reads
        self._a_max, self._alpha_max = cfg["max_hand_acceleration"], cfg["max_hand_angular_acceleration"]
        self._a_max2, self._alpha_max2 = self._a_max**2, self._alpha_max**2
        self._force_kernel = compiled and _kernels.HAVE_NUMPY_BLAS  # the compiled force-level law (as qpid's)
        self._force_work = np.zeros((7, 3))
        self._sqrt_w_lin, self._sqrt_w_ang = math.sqrt(cfg["hand_linear"]), math.sqrt(cfg["hand_angular"])
        # acceleration bounds of the actuated joints over the horizon T (as qpid.py)
        Th = cfg["limit_horizon"]
        self._Th = Th
        self._q_min_a = np.array(robot.q_min[7:], dtype=float)
        self._q_max_a = np.array(robot.q_max[7:], dtype=float)
        self._v_max_a = np.array(robot.v_max[6:], dtype=float)
        self._bounds4_const = np.vstack([self._q_max_a / Th**2, self._q_min_a / Th**2, self._v_max_a / Th, -self._v_max_a / Th])
        self._alpha4 = np.array([1.0 / Th**2, 1.0 / Th**2, 0.0, 0.0])
        self._beta4 = np.array([2.0 / Th, 2.0 / Th, 1.0 / Th, 1.0 / Th])
        self._C = {f.name: contact_rows(f, cfg["cop_margin"], cfg["torsion_factor"]) for f in self.feet}
        # contacts: name -> [ramp s, ramp rate per step (+/−), reference placement or None]
        self._contacts: dict[str, list] = {f.name: [1.0, 0.0, None] for f in self.feet}
        self._workspaces: dict[tuple, dict] = {}
        self._centre, self._centre_key = np.zeros(3), None
        n_rows = 6 * len(robot.hands) + 6 + 6 * len(self.feet)
        self._bt = np.zeros(n_rows)
        self._swing: dict[str, pin.SE3] = {}  # foot name -> target placement of a free foot (world)
        self._sqrt_wf = math.sqrt(cfg["swing_weight"])
        self._sqrt_wc = np.sqrt([cfg["com_weight_xy"], cfg["com_weight_xy"], cfg["com_weight_z"]])
        self._sqrt_wb = math.sqrt(cfg["base_weight"])
        self._lambda2 = cfg["nullspace_damping"] ** 2
        self._proj = np.zeros((self.nv, self.nv))  # A_nᵀ(A_nA_nᵀ + λ²I)⁻¹A_n = I − N, cached
        self._proj_key, self._proj_age = None, 0
        self._tau = np.zeros(self.nv)
        self._tau_prev: np.ndarray | None = None  # τ⁻ (n_a,) [N·m], the last step's command (torque rate term)
        self._limit_prev: tuple[np.ndarray, np.ndarray] | None = None  # (q̇_a, q̈_a) of the last step (limits' d̂)
        self.limit_disturbance = np.zeros(self.na)  # d̂ (n_a,) [rad/s²], see the module docstring
        self._fz = np.zeros((2, len(self.feet)))  # normal-force bounds of the active feet (ramped)
        self._inv_tau_max_a = 1.0 / self.tau_max_a
        nh = len(robot.hands)
        self._k_cmd = np.zeros((nh, 6))  # per hand slot: commanded acceleration, row weights, hand index, rows
        self._k_law = np.zeros((nh, 6, 9))  # the law's gains and references (see _kernels.wb_assemble)
        self._k_law_on = np.zeros(nh, dtype=np.int64)  # 0: command given, 1: law, 2: law with a reference rotation
        self._k_Rref = np.zeros((nh, 3, 3))
        self._com_gains = np.vstack([self._K_com, self._D_com])
        self._k_w = np.zeros((nh, 6))
        self._k_index = np.zeros(nh, dtype=np.int64)
        self._k_rows = np.zeros(nh, dtype=np.int64)
        self._no_rows, self._no_rhs = np.zeros((0, self.nv)), np.zeros(0)
        self._steady: list | None = None  # the active contacts while none ramps (see step)
        self._steady_key: tuple = ()  # their feet's indices (the workspace's key)
        self._torque_rows_hold = 0  # steps left during which the torque rows stay in the QP
        self.com_ref: np.ndarray | None = None
        self.base_rotation_ref = np.eye(3)

    # ------------------------------------------------------------------------------------------
    # contacts

    @property
    def active_contacts(self) -> tuple[str, ...]:
        """Feet currently in the QP (ramping ones included)."""
        return tuple(n for n in self.foot_names if n in self._contacts)

    def remove_contact(self, name: str, duration: float = 0.2) -> None:
        """Ramp foot ``name``'s normal force down to 0 over ``duration`` [s], then drop its rows."""
        if name not in self._contacts:
            raise InputError(f"remove_contact: {name!r} is not in contact (active: {self.active_contacts})")
        if len(self._contacts) == 1:
            raise InputError("remove_contact: cannot remove the last contact (nothing would hold the robot)")
        self._contacts[name][1] = -self.control_dt / max(float(duration), self.control_dt)
        self._steady = None

    def add_contact(self, name: str, duration: float = 0.2) -> None:
        """Make foot ``name`` a contact where its sole is now, its force ramping up over ``duration`` [s]."""
        if name not in self.foot_names:
            raise InputError(f"add_contact: expected one of {self.foot_names}, got {name!r}")
        if name in self._contacts and self._contacts[name][1] >= 0.0:
            raise InputError(f"add_contact: {name!r} is already in contact")
        self._contacts[name] = [0.0, self.control_dt / max(float(duration), self.control_dt), None]
        self._swing.pop(name, None)
        self._steady = None

    def set_foot_target(self, name: str, placement: pin.SE3) -> None:
        """Where the free foot ``name`` should be (world placement of its sole frame, e.g. lifted 5 cm)."""
        if name not in self.foot_names:
            raise InputError(f"set_foot_target: expected one of {self.foot_names}, got {name!r}")
        if not isinstance(placement, pin.SE3) or not np.all(np.isfinite(placement.homogeneous)):
            raise InputError("set_foot_target: placement must be a finite pinocchio.SE3")
        self._swing[name] = pin.SE3(placement)

    def forget_last_command(self) -> None:
        """Forget τ⁻, the last step's torques [N·m]: the next step's torque-rate term (``torque_rate_weight``)
        is off, as on the first step (a new run, a reset robot)."""
        self._tau_prev = None

    def reset_references(self) -> None:
        """Forget the sole, CoM and base references (taken again at the next step)."""
        for c in self._contacts.values():
            c[2] = None
        self._steady = None
        self.com_ref = None
        self._centre_key = None
        self._proj_key = None
        self._limit_prev = None
        self.limit_disturbance[:] = 0.0

    # ------------------------------------------------------------------------------------------
    _check_state = QPInverseDynamics._check_state  # same checks: shapes, finiteness
    checked_hand_targets = QPInverseDynamics.checked_hand_targets  # same checks: known hand, a HandTarget
    commanded_acceleration = QPInverseDynamics.commanded_acceleration  # same law, reads self.terms

    def _support_centre(self, active) -> np.ndarray:
        """Ramp-weighted mean of the sole centres of the contacts [m] (world), from their references
        (fixed while in contact: cached until a ramp or the contact set changes)."""
        key = tuple((k, c[0]) for k, _, c in active)
        if key != self._centre_key:
            total, centre = 0.0, np.zeros(3)
            for k, f, c in active:
                w = max(c[0], 1e-3)
                centre += w * c[2].act(f.centre)
                total += w
            self._centre, self._centre_key = centre / total, key
        return self._centre

    def step(self, q, v, hand_targets: Mapping[str, HandTarget] | None = None) -> WholeBodyStepResult:
        """One control step: torques (nv,) [N·m] (zeros on the free-flyer) for state (q, v)."""
        t0 = time.perf_counter()
        q, v = self._check_state(q, v)
        hand_targets = hand_targets or {}
        T = self.terms
        T.update(q, v)
        t1 = time.perf_counter()
        s = self.settings
        nv = self.nv

        # --- contact bookkeeping (ramps, references); cached while no contact ramps or changes ------------
        active = self._steady
        cached = active is not None
        if not cached:
            active = []
            for k, f in enumerate(self.feet):
                c = self._contacts.get(f.name)
                if c is None:
                    continue
                if c[2] is None:
                    c[2] = pin.SE3(T.foot_placement[k])
                if c[1] != 0.0:
                    c[0] = min(1.0, max(0.0, c[0] + c[1]))
                    if c[0] >= 1.0:
                        c[1] = 0.0
                    elif c[0] <= 0.0 and c[1] < 0.0:
                        del self._contacts[f.name]
                        self._swing.setdefault(f.name, c[2])  # the free foot is held where it stood
                        continue
                active.append((k, f, c))
            fz = self._fz[:, : len(active)]
            for j, (k, f, ramp) in enumerate(active):
                fz[0, j] = ramp[0] * f.f_min
                fz[1, j] = ramp[0] * f.f_max
            if all(c[1] == 0.0 for _, _, c in active):
                self._steady = active
                self._steady_key = tuple(k for k, _, _ in active)
        nc = len(active)
        if self.com_ref is None:
            self.com_ref = np.array(T.com)
            self.base_rotation_ref = T.base_rotation.copy()
        # c_ref follows the support centre through a first-order filter (time constant com_filter):
        # no force jump at start-up or when a contact comes or goes
        centre = self._centre if cached else self._support_centre(active)  # fixed while cached
        alpha = min(1.0, self.control_dt / max(s["com_filter"], 1e-9))
        com_ref = self.com_ref
        com_ref[0] += alpha * (centre[0] - com_ref[0])
        com_ref[1] += alpha * (centre[1] - com_ref[1])
        com_ref = com_ref.copy()

        # --- workspace of this contact set (rows: 6 floating-base equalities, 6 contact equalities and
        # 11 contact rows per foot, then the n_a torque rows; see _workspace)
        key = self._steady_key if cached else tuple(k for k, _, _ in active)
        ws = self._workspaces.get(key)
        if ws is None:
            ws = self._workspaces[key] = self._workspace(active)
        P, A = ws["P"], ws["A"]
        if nc == len(self.feet):
            Jc, Jc_drift = T.Jc_all, T.Jc_drift_flat
        else:  # a contiguous copy of the active feet's rows
            Jc = np.ascontiguousarray(T.Jc[list(key)].reshape(6 * nc, nv))
            Jc_drift = np.ascontiguousarray(T.Jc_drift[list(key)].reshape(-1))

        # --- task rows A_t q̈ ≈ b_t (weighted): hands, CoM, base orientation, free feet; A_n = [J_c; A_t] --
        # a hand target in acceleration units (the assistant's) has its law evaluated in the kernel; a
        # force-level one here (QPInverseDynamics.commanded_acceleration, the same law)
        slot = 0
        rows, names = self._k_rows, []
        index = T.index
        for name, target in hand_targets.items():  # hands (≤ 2), not joints: checked_hand_targets, inlined
            i = index.get(name)
            if i is None or not isinstance(target, HandTarget):
                next(iter(self.checked_hand_targets({name: target})))  # its InputError
            w = self._k_w[slot]
            np.multiply(self._sqrt_w_lin, target._sqrt_weight, out=w[:3])
            k = 6 if target._has_angular else 3
            if k == 6:
                w[3:] = self._sqrt_w_ang * target._sqrt_angular_weight
            if target.impedance == "acceleration":
                L = self._k_law[slot]
                if target.position is None:
                    L[:3, :8] = 0.0
                else:
                    L[:3, :3] = target.stiffness
                    L[:3, 3:6] = 0.0 if target.damping is None else target.damping
                    L[:3, 6] = target.position
                    L[:3, 7] = 0.0 if target.velocity is None else target.velocity
                L[:3, 8] = 0.0 if target.acceleration is None else target.acceleration
                law = 1
                if k == 6:
                    L[3:, 7] = 0.0 if target.angular_acceleration is None else target.angular_acceleration
                    if target.rotation is not None:
                        law = 2
                        L[3:, :3] = target.angular_stiffness
                        L[3:, 3:6] = 0.0 if target.angular_damping is None else target.angular_damping
                        L[3:, 6] = 0.0 if target.angular_velocity is None else target.angular_velocity
                        self._k_Rref[slot] = target.rotation
                self._k_law_on[slot] = law
            else:
                self._k_cmd[slot, :k] = self.commanded_acceleration(i, target)
                self._k_law_on[slot] = 0
            self._k_index[slot] = i
            rows[slot] = k
            names.append(name)
            slot += 1
        omega_dot = s["base_stiffness"] * pin.log3(self.base_rotation_ref @ T.base_rotation.T)
        omega_dot -= s["base_damping"] * T.base_omega
        J_extra, b_extra = self._no_rows, self._no_rhs
        if len(self._contacts) < len(self.feet):  # free feet (≤ 2): a 6-D pose task (swing foot)
            extra = []
            for k, f in enumerate(self.feet):
                ref = self._swing.get(f.name) if f.name not in self._contacts else None
                if ref is not None:
                    Jf = T.Jc[k]
                    a_f = s["swing_stiffness"] * pin.log6(T.foot_placement[k].actInv(ref)).vector - s["swing_damping"] * (Jf @ v)
                    extra.append((self._sqrt_wf * Jf, self._sqrt_wf * (a_f - T.Jc_drift[k])))
            if extra:
                J_extra = np.ascontiguousarray(np.vstack([e[0] for e in extra]))
                b_extra = np.concatenate([e[1] for e in extra])

        # --- cost: P = A_tᵀA_t + w_p N + εI, c = −A_tᵀb_t − w_p N q̈_p, N = I − A_nᵀ(A_nA_nᵀ + λ²I)⁻¹A_n
        # (posture in the null space of the tasks and of the feet: a posture direction that moves a foot
        # is not free, the contact rows couple it to the base and the tasks; seen to cancel the hands).
        # A_nᵀ(A_nA_nᵀ + λ²I)⁻¹A_n is refreshed every ``nullspace_refresh`` steps (and whenever the rows
        # change): A_n moves with q, by < 1e-3 of its norm in a few ms; measured 30 µs of the step.
        dq_p = pin.difference(self.robot.model, q, self.q_default)
        rows_key = (key, tuple(rows[:slot].tolist()), J_extra.shape[0], tuple(hand_targets))  # (Python ints: equal keys as before, cheaper)
        self._proj_age += 1
        refresh = rows_key != self._proj_key or self._proj_age >= s["nullspace_refresh"]

        # --- rows, projector, constraints, cost and bounds in one call (numba, or the same source in numpy)
        fz = self._fz[:, :nc]
        if not q.flags.writeable:  # one compiled signature (numba specialises on read-only arrays)
            q = q.copy()
        if not v.flags.writeable:
            v = v.copy()
        singular = None
        try:
            self._assemble(T.J, T.Jdqd, T.hand_pos, T.hand_rot, T.velocity, slot, self._k_index, rows, self._k_law_on,
                           self._k_law, self._k_Rref, self._a_max, self._alpha_max, self._k_w, self._k_cmd, T.Jcom, self._com_gains, com_ref, T.com, T.vcom, T.acom_drift,
                           self._sqrt_wc, T.base_rotation, omega_dot, self._sqrt_wb, J_extra, b_extra, refresh, self._lambda2,
                           ws["An"], self._bt, self._proj, dq_p, s["posture_stiffness"], s["posture_damping"], s["posture"],
                           s["regularization"], T.M, T.h, Jc, Jc_drift, v, s["contact_damping"], fz[0], fz[1], self.tau_max_a,
                           self._bounds4_const, self._alpha4, self._beta4, q[7:], v[6:], P, ws["c"], A, ws["bl"], ws["bu"])
        except np.linalg.LinAlgError as e:
            singular = e
        commanded = {name: self._k_cmd[j, : rows[j]].copy() for j, name in enumerate(names)}
        if singular is not None:
            self._proj_key = None
            return self._fallback(q, v, f"task Jacobian system singular ({singular})", commanded,
                                  {"terms": t1 - t0}, t0, time.perf_counter(), {"active": active, "com_ref": com_ref})
        if refresh:
            self._proj_key, self._proj_age = rows_key, 0
        w_dtau = s["torque_rate_weight"]
        if w_dtau > 0 and self._tau_prev is not None:  # + w_Δτ ‖B x + h_a − τ⁻‖², B = [M_a, −J_c,aᵀ]
            n = ws["n"]
            BtB = ws.get("BtB")
            if BtB is None:
                BtB = ws["BtB"] = np.empty((n, n))
            # B = [M_a, −J_c,aᵀ] is the torque rows of A, which the kernel filled with these very values:
            # a view of them (C-contiguous (n_a, n), the strides of the copy it replaces)
            B = A[6 + 17 * nc :]
            c = ws["c"]  # the kernel wrote c[:nv] only
            if self._rate_kernel:  # the lines below in one compiled call making numpy's very BLAS calls
                work = ws.get("rate_work")
                if work is None:
                    work = ws["rate_work"] = (np.empty(self.na), np.empty(n))  # h_a − τ⁻, g
                _kernels.wb_torque_rate_terms(B, T.h[6:], self._tau_prev, w_dtau, s["force_regularization"], nv, P, c, BtB, *work)
            else:
                # BtB = w_Δτ (Bᵀ B): the same product (matmul into a buffer) and the same multiplications
                np.matmul(B.T, B, out=BtB)
                g = B.T @ (T.h[6:] - self._tau_prev)
                if self._torque_rate is not None:  # the elementwise rest in one compiled call, the same operations
                    self._torque_rate(BtB, g, w_dtau, s["force_regularization"], nv, P, c)
                else:
                    BtB *= w_dtau
                    P[:nv, :nv] += BtB[:nv, :nv]
                    P[:nv, nv:] = BtB[:nv, nv:]
                    P[nv:, :nv] = BtB[nv:, :nv]
                    P[nv:, nv:] = BtB[nv:, nv:]
                    P.flat[nv * (n + 1) :: n + 1] += s["force_regularization"]
                    c[nv:] = 0.0
                    c += w_dtau * g
        tau_d = s["limit_disturbance_filter"]
        if tau_d > 0 and self._limit_prev is not None:  # the limits bound the q̈_a realised: shift by d̂
            v_prev, qdd_prev = self._limit_prev
            d_hat = self.limit_disturbance
            d_max = s["limit_disturbance_max"]  # an end stop's impact (q̇ → 0 in a step) is not a disturbance to learn
            if d_max > 0.0 and self._limit_kernel is not None:  # the lines below in one compiled call, the same operations
                self._limit_kernel(v[6:], v_prev, qdd_prev, self.control_dt, d_max, min(1.0, self.control_dt / tau_d),
                                   d_hat, ws["bl"], ws["bu"], 6)
            else:
                e = (v[6:] - v_prev) / self.control_dt - qdd_prev
                if d_max > 0.0:  # np.clip(e, −d_max, d_max) as min(max(e, −d_max), d_max): the same selections
                    # (no signed-zero bound; NaN propagates through both), without np.clip's Python wrappers
                    np.maximum(e, -d_max, out=e)
                    np.minimum(e, d_max, out=e)
                else:
                    e = np.clip(e, -d_max, d_max)
                d_hat += min(1.0, self.control_dt / tau_d) * (e - d_hat)
                ws["bl"][6:nv] -= d_hat
                ws["bu"][6:nv] -= d_hat
        if nc and s["contact_stiffness"] > 0:  # Baumgarte position term (off by default)
            n = ws["n"]
            for j, (k, f, ramp) in enumerate(active):
                e = s["contact_stiffness"] * pin.log6(ramp[2].actInv(T.foot_placement[k])).vector
                ws["bl"][n + 6 + 6 * j : n + 12 + 6 * j] -= e
                ws["bu"][n + 6 + 6 * j : n + 12 + 6 * j] -= e
        t2 = time.perf_counter()

        # --- solve: first without the torque rows (rarely active; same optimum when the solution keeps
        # within the limits), then, if a limit is exceeded, with them (kept for ``torque_rows_hold`` steps)
        full = self._torque_rows_hold > 0 or not s["lazy_torque_rows"]
        tau = self._tau
        for full in (True,) if full else (False, True):
            try:
                x, ok, message = self._solve(ws, full)
            except Exception as e:  # a solver must never take the robot down
                x, ok, message = None, False, f"{self.solver_name} raised {type(e).__name__}: {e}"
            if not ok:
                break
            checked = self._check(A, x, ws["bl"], ws["bu"], T.h, self.tau_max_a, nv, nc, tau)
            if checked[3] <= s["torque_tolerance"]:  # torques within their limits: this is the optimum
                break
        if full:  # hold the torque rows while a torque is within 1 % of its limit, then release them
            near = ok and float(_max(np.abs(tau[6:]) * self._inv_tau_max_a)) > 0.99
            self._torque_rows_hold = int(s["torque_rows_hold"]) if near else self._torque_rows_hold - 1
        t3 = time.perf_counter()
        timings = {"terms": t1 - t0, "assembly": t2 - t1, "solve": t3 - t2}
        extra = {"active": active, "com_ref": com_ref}
        if not ok:
            return self._fallback(q, v, f"solver failed: {message}", commanded, timings, t0, t3, extra)
        finite, eq_err, residual, violation, fr_violation, accel_violation = checked
        if not finite:
            return self._fallback(q, v, "solver returned non-finite values", commanded, timings, t0, t3, extra)

        # --- checks ----------------------------------------------------------------------------------
        reason = ""
        if eq_err > s["equality_tolerance"]:
            reason = f"dynamics/contact equality residual {eq_err:.3g}"
        elif violation > s["torque_tolerance"]:
            reason = f"torque bound violated by {violation:.3g} N·m"
        elif fr_violation > s["friction_tolerance"]:
            reason = f"friction/CoP/normal-force row violated by {fr_violation:.3g}"
        elif accel_violation > 1e-5:
            reason = f"acceleration bound violated by {accel_violation:.3g} rad/s²"
        if reason:
            return self._fallback(q, v, reason, commanded, timings, t0, t3, extra, violation, accel_violation)
        qdd = x[:nv]  # x is this step's own array: views are safe
        tau = tau.copy()
        W = x[nv:].reshape(nc, 6)
        wrenches, cop = {}, {}
        for j, w in enumerate(W.tolist()):  # feet (≤ 2)
            name = active[j][1].name
            wrenches[name] = W[j]
            cop[name] = np.array([-w[4] / w[2], w[3] / w[2]]) if w[2] > 1e-9 else np.full(2, np.nan)
        self._tau_prev = tau[6:].copy()
        self._limit_prev = (v[6:].copy(), qdd[6:].copy())
        t4 = time.perf_counter()
        timings["checks"] = t4 - t3
        timings["total"] = t4 - t0
        return _ok_result(tau, qdd, residual, violation, accel_violation, commanded, timings, wrenches, cop, T.com.copy(), com_ref,
                          {f.name: ramp[0] for _, f, ramp in active})

    # ------------------------------------------------------------------------------------------
    def _workspace(self, active) -> dict:
        """Preallocated QP arrays of one contact set (constant blocks filled once). Rows of A: floating
        base (6), contact equalities (6 n_c), contact rows (11 n_c), torque rows (n_a, last: the relaxed
        problem without them is the leading block ``A[:m_rel]``, a view)."""
        nv, nc = self.nv, len(active)
        n = nv + 6 * nc
        m_rel = 6 + 17 * nc
        m = m_rel + self.na
        A = np.zeros((m, n))
        bu = np.full(n + m, _BIG)
        bl = np.full(n + m, -_BIG)
        bu[n + 6 + 6 * nc : n + m_rel] = 0.0  # contact rows C f ≤ 0 (the normal-force rows are set every step)
        for j, (_, f, _) in enumerate(active):
            col, row = nv + 6 * j, 6 + 6 * nc + 11 * j
            A[row : row + 10, col : col + 6] = self._C[f.name]
            A[row + 10, col + 2] = 1.0
        P = np.zeros((n, n))
        P.flat[nv * (n + 1) :: n + 1] = self.settings["force_regularization"]
        eq = np.zeros(m, dtype=bool)
        eq[: 6 + 6 * nc] = True
        sense = np.zeros(n + m, dtype=np.int32)
        sense[n:][eq] = 5  # DAQP: active + immutable = an equality row
        n_rows_max = 6 * nc + 6 * len(self.robot.hands) + 6 + 6 * len(self.feet)
        return {
            "n": n, "m": m, "m_rel": m_rel, "A": A, "P": P, "c": np.zeros(n), "bu": bu, "bl": bl,
            "lb": bl[:n], "ub": bu[:n], "lo": bl[n:], "hi": bu[n:], "eq": eq, "sense": sense,
            "An": np.zeros((n_rows_max, nv)), "daqp": {},
            # the QP handed to the solver: the relaxed leading block (False) or all rows (True), as views
            "blocks": {False: (A[:m_rel], bu[: n + m_rel], bl[: n + m_rel], sense[: n + m_rel]), True: (A, bu, bl, sense)},
        }

    def _solve(self, ws, full: bool):
        """Solve the workspace's QP (``full``: with the torque rows, else the relaxed leading block);
        returns (x, ok, message)."""
        P, c = ws["P"], ws["c"]
        A, bu, bl, sense = ws["blocks"][full]
        if self.solver_name == "daqp":
            model = ws["daqp"].get(full)
            if model is None:
                import daqp

                model = daqp.Model()
                model.setup(P, c, A, bu, bl, sense)
                st = model.settings
                st["eq_reduction"] = 1  # DAQP eliminates the 6 + 6 n_c equalities: measured 56 -> 47 µs a solve
                for k, val in self.solver_settings.items():
                    st[k] = val
                model.settings = st
                ws["daqp"][full] = model
            else:
                model.update(P, c, A, bu, bl)  # (H, f, A, bupper, blower): positional, no keyword parsing
            x, _, exitflag, _ = model.solve()
            if exitflag < 1:
                ws["daqp"].pop(full, None)  # rebuild next time: a failed workspace is not reused
                return None, False, f"daqp exitflag {exitflag}"
            return x, True, ""  # a new array from every solve
        import qpsolvers

        name = self.solver_name.split(":", 1)[1]
        n = ws["n"]
        eq, lo, hi = ws["eq"][: A.shape[0]], bl[n:], bu[n:]
        Ai, loi, hii = A[~eq], lo[~eq], hi[~eq]
        G = np.vstack([Ai, -Ai])
        hG = np.concatenate([hii, -loi])
        keep = hG < _BIG
        prob = qpsolvers.Problem(P, c, G[keep], hG[keep], A[eq], hi[eq], ws["lb"], ws["ub"])
        sol = qpsolvers.solve_problem(prob, solver=name, **self.solver_settings)
        if not sol.found:
            return None, False, f"{name} found no solution"
        return np.array(sol.x), True, ""

    def _fallback(self, q, v, reason, commanded, timings, t0, t3, extra, violation=float("nan"), accel_violation=float("nan")):
        """Safe command: quasi-static gravity compensation through the feet plus joint damping, clipped.

        f = argmin ‖J_c,uᵀ f − g_u‖ (least squares over the active feet), τ = S(g − J_cᵀ f) − D q̇_a."""
        T = self.terms
        m = self.robot.model
        g = pin.computeGeneralizedGravity(m, T.data, q).copy()
        active = extra["active"]
        tau = np.zeros(self.nv)
        wrenches = {}
        if active:
            Jc = np.vstack([T.Jc[k] for k, _, _ in active])
            f = np.linalg.lstsq(Jc[:, :6].T, g[:6], rcond=None)[0]
            tau[6:] = g[6:] - Jc[:, 6:].T @ f
            wrenches = {fc.name: f[6 * j : 6 * j + 6] for j, (_, fc, _) in enumerate(active)}
        else:
            tau[6:] = g[6:]
        tau[6:] -= self.fallback_damping * v[6:]
        if not np.all(np.isfinite(tau)):
            tau[:] = 0.0
        tau[6:] = np.clip(tau[6:], -self.tau_max_a, self.tau_max_a)
        # the accelerations this command gives with the feet held: [M −J_cᵀ; J_c 0][q̈; f] = [τ − h; −J̇_c q̇]
        qdd = np.zeros(self.nv)
        try:
            nv, r = self.nv, 6 * len(active)
            K = np.zeros((nv + r, nv + r))
            K[:nv, :nv] = T.M
            rhs = np.zeros(nv + r)
            rhs[:nv] = tau - T.h
            if r:
                Jc = np.vstack([T.Jc[k] for k, _, _ in active])
                K[:nv, nv:] = -Jc.T
                K[nv:, :nv] = Jc
                rhs[nv:] = -np.concatenate([T.Jc_drift[k] for k, _, _ in active])
            sol = np.linalg.solve(K, rhs)
            if np.all(np.isfinite(sol)):
                qdd = sol[:nv]
        except np.linalg.LinAlgError:
            pass  # qdd stays 0: reported, the torque is what matters
        self._tau_prev = tau[6:].copy()
        self._limit_prev = None
        t4 = time.perf_counter()
        timings["checks"] = t4 - t3
        timings["total"] = t4 - t0
        return WholeBodyStepResult(
            tau, qdd, "fallback", reason, 0.0, violation, accel_violation, commanded, timings,
            contact_wrenches=wrenches, cop={k: _cop(w) for k, w in wrenches.items()}, com=T.com.copy(), com_ref=extra["com_ref"],
            contact_ramp={fc.name: r[0] for _, fc, r in active},
        )


def _cop(w: np.ndarray) -> np.ndarray:
    """Centre of pressure (2,) [m] in the sole frame of the wrench w (NaN when f_z ≤ 0)."""
    if w[2] <= 1e-9:
        return np.full(2, np.nan)
    return np.array([-w[4] / w[2], w[3] / w[2]])
