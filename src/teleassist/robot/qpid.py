"""QP inverse dynamics for a fixed-base robot: hand accelerations (+ impedance) -> joint torques.

One control step (:meth:`QPInverseDynamics.step`) from the measured state (q, q̇) and per-hand
targets solves, with τ eliminated through the dynamics τ = M(q) q̈ + h(q, q̇)::

    minimize_q̈   Σ_hands ‖W½ (J q̈ + J̇ q̇ − ẍ_des)‖²            hand tasks (linear, optional angular)
               + w_p (q̈ − q̈_p)ᵀ N (q̈ − q̈_p)                 posture, in the hands' null space
               + ε ‖q̈‖²                                      regularization
               + w_Δτ ‖M q̈ + h − τ⁻‖²                          torque rate (τ⁻ the last step's)
    subject to  −τ_max ≤ M q̈ + h ≤ τ_max                     torque limits
                q̈_lo(q, q̇) ≤ q̈ ≤ q̈_hi(q, q̇)                 position/velocity limits over a horizon

* J: the hand's frame Jacobian at its controlled point (frame placement * tool offset), expressed
  LOCAL_WORLD_ALIGNED (world axes, origin at the point); J̇ q̇ is the point's classical acceleration
  at q̈ = 0. ẍ_des [m/s², rad/s²] in the world frame.
* q̈_p = K_p (q_default − q) − K_d q̇ (posture PD, [rad/s²]); N = I − J̃ᵀ(J̃J̃ᵀ + λ²I)⁻¹J̃ the damped
  projector onto the null space of the weighted hand Jacobian J̃, so the posture does not pull
  the hands off their targets (λ = 1e-6: hand errors ~1e-7 m/s²). Near a singularity (σ_min of J̃
  below ``singular_threshold``) λ grows towards ``singular_damping`` (damped least squares): the
  posture takes over the singular directions, so a stretched-out arm comes to rest instead of
  spinning in its self-motion.
* A reference's spring part K (p_ref − p) is saturated to ``max_hand_acceleration`` (its damping
  part is not): a target far outside the workspace pulls with a bounded, still damped, command.
* Torque rate (``torque_rate_weight`` w_Δτ [1/(N·m)²], 0: off): pulls τ towards the last step's
  command τ⁻, so a change of the active set (a wrist joint leaving its torque limit or its
  acceleration bound while a held valve keeps the hand from following the command) is spread over
  a few steps instead of handed to the rest of the chain within 3 ms (the torso's torque stepped
  7.8 N·m per step so, valve_turn teleop nominal seed 7858312209457358635). It is a cost, not a
  bound: the hard limits below are kept exactly and the QP's solution stays the constrained optimum
  of a cost it knows. w_Δτ = 0.02 makes a 5 N·m step cost as much as a 0.7 m/s² hand-acceleration
  error (the whole-body QP's term, ``wholebody.py``).
* Joint-limit avoidance (``limit_avoidance_margin`` δ [rad], ``limit_avoidance_stiffness`` K_l [1/s²];
  0: off), while a hand target commands a rotation (6-D rows): the posture's acceleration gets
  K_l (δ − d)⁺ away from each limit a joint is closer to than δ (d its distance [rad]), i.e.
  q̈_p = K_p (q_ref − q) − K_d q̇ with q_ref = q_default + (K_l/K_p) push(q). The posture alone pulls
  every joint back with the same K_p: a welded 6-D hold then spends the arm's redundancy (torso yaw,
  shoulder, elbow swivel) on keeping those joints at their defaults and leaves the wrist on its
  stop (valve_turn_pose: arm_right_7_joint at +0.70 rad while IK finds the same hand pose with the
  wrist 0.16-0.22 rad inside, torso_1 −0.5 rad and arm_right_1 +1.2 rad away from the closed loop's).
  In the null space only (the hands' targets are not traded for it); off for 3-D targets, and the
  assistant turns it off for a point model and in teleop (``assistant/tick.py``: the point tasks and
  every teleop run stay as they were, bit for bit). talos_upper: δ = 0.2 rad, K_l = 500 1/s².
* Joints clamped on a position limit (``clamped_posture``, 1: on; off by default, see model.py): N is the null space of all the
  joints' J̃, so a joint pinned at its limit leaves the posture free to cancel the very motion of
  the other joints that replaces its share of the hand's: the posture then fights the hand task
  (valve_turn_pose teleop noisy_delayed plain seed 4: arm_right_2 on its upper limit, the hand
  stalls 2–3 cm short of a reachable grip, notes/s21/nograsp21.md). So, when the solution puts a
  joint j on a bound that its position-limit row sets (q̈_j = q̈_hi,j with (q_max − q)/T² − 2q̇/T ≤
  (v_max − q̇)/T, or the same below: by KKT the task and posture push it there), the step is solved
  again with the posture built SNS-style on the remaining joints: N_f = I − J̃_fᵀ(J̃_fJ̃_fᵀ + λ²I)⁻¹J̃_f,
  J̃_f = J̃ with the clamped columns zeroed, and the clamped joints' posture acceleration set to
  their bound (q̈_p,j ← q̈_hi,j), so the posture keeps them pinned where they are instead of pulling
  them off their limit against the task. λ is widened on J̃_f's own σ_min (as above on J̃'s): without
  that an arm pulled to a target out of reach, its shoulder pinned, kept moving in the directions
  J̃_f nearly loses (tests/test_qpid_closed_loop.py). The hand rows, the bounds and the torque rows are the
  same. Continuously (``clamped_posture_band`` β [rad/s²]): switched in one tick as a joint landed on or left
  its bound, the projector stepped τ by 11.7 N·m (valve_turn teleop, tests/test_teleop_smooth.py); so the
  joint's column of J̃_f is weighted by s_j = S(g_j/β) (S(t) = t²(3 − 2t), C¹) and q̈_p,j' = s_j q̈_p,j +
  (1 − s_j) q̈_hi,j, g_j = q̈_hi,j − q̈_j + (position row − velocity row)⁺ the first solution's slack
  to the position row: 1 (free) at β and beyond, 0 (pinned, as above) on the bound, the QP's cost a
  continuous function of the state. A step where no joint is within β of a position-limit bound is the one
  without this, bit for bit.
* Limits over a horizon T (``robot.qp["limit_horizon"]``): a critically damped approach to each
  position limit, q̈ ≤ (q_max − q)/T² − 2 q̇/T (and symmetrically below), which never overshoots in
  continuous time, and q̈ ≤ (v_max − q̇)/T for the velocity. A one-step bound (T = dt) was seen to
  demand accelerations the torque limits cannot give (infeasible QP).

Why q̈ only (τ eliminated): nv variables instead of 2 nv and no equality rows; τ = M q̈ + h is then
exact by construction and the torque limits become the double-sided rows τ_lo − h ≤ M q̈ ≤ τ_hi − h.
Measured (benchmarks/qpid.py, talos_upper, DAQP, same QPs): 15 µs median solve for q̈ only against
20 µs for [q̈, τ] with the equality M q̈ − τ = −h.

Implementation: the Pinocchio terms are computed once per step (:class:`DynamicsTerms`); the QP data
(rows, projector, P, c, bounds) and the checks run in two numba kernels (:mod:`._kernels`) when
numba imports, else in vectorized numpy (``assembly="numpy"``, the reference the tests compare
against); the solver is called through its native API with a persistent, warm-started workspace.

Solver default: DAQP (dual active set, native ``daqp.Model`` with update): fastest of the four in
the benchmark and exact (|q̈ − q̈*| ~ 1e-13 against quadprog); ProxQP and OSQP (eps 1e-8, polished)
are slower and less exact (1e-4 / 1e-7 rad/s²); quadprog is exact but ~1.6× slower.

Safety: after the solve the torque bounds, the acceleration bounds and finiteness are checked; a
violation beyond tolerance, a solver failure or infeasibility returns the safe command
τ = g(q) − D q̇ clipped to ±τ_max (gravity compensation plus joint damping) with
``status = "fallback"`` and the reason. Within tolerance, τ is clipped to the limits. Non-finite
q, q̇ or targets are rejected with :class:`~teleassist.errors.InputError` (they never reach the QP);
finite but huge targets go to the QP, whose torque limits saturate them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dpotrf as _dpotrf, dtrtrs as _dtrtrs

from ..errors import InputError
from . import _kernels
from .model import Robot
from .solvers import make_backend

__all__ = ["HandTarget", "StepResult", "QPInverseDynamics", "DynamicsTerms", "DEFAULT_SOLVER"]

#: Default solver, chosen from benchmarks/qpid.py (fastest with residuals at machine precision).
DEFAULT_SOLVER = "daqp"

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_EYE3 = np.eye(3)
_max, _min = np.maximum.reduce, np.minimum.reduce  # the ufunc reductions, without ndarray.max()'s Python wrapper
_EYE3.flags.writeable = False
_F64 = np.dtype(np.float64)
try:  # the LAPACK gufunc np.linalg.solve calls for a vector right-hand side, without its wrapper
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:
    _solve1 = None


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(A, b)`` for float64 (n, n) and (n,): the same numbers (the same LAPACK
    call); a singular A goes to numpy's function and its error."""
    if _solve1 is not None:
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            x = _solve1(A, b)
        if math.isfinite(x @ x):
            return x
    return np.linalg.solve(A, b)


_ZERO33, _ZERO3 = np.zeros((3, 3)), np.zeros(3)  # stand in for an absent gain or vector in the compiled force law (never read)
_ONES3 = np.ones(3)  # unit weights (read-only: shared by the targets HandTarget.oriented builds)
_ORIENTED_GAINS: list = [None]  # (k, d, k I, d I) HandTarget.oriented built last (the tick's gains change rarely)
_ONES3.flags.writeable = False
_ON_BOUND = 1e-7  # [rad/s²] a solution this close to a q̈ bound is on it (clamped_posture)


def _fade(t: np.ndarray) -> np.ndarray:
    """1 − S(t), S(t) = t²(3 − 2t) on [0, 1] (0 below, 1 above; NaN: 0): a joint's pinned share at
    slack t (in bands) to its position-limit bound, C¹ in t."""
    t = np.clip(t, 0.0, 1.0)
    out = 1.0 - t * t * (3.0 - 2.0 * t)
    out[~(out > 0.0)] = 0.0
    return out


def _vec3(value: Any, name: str) -> np.ndarray | None:
    if value is None:
        return None
    a = np.array(value, dtype=float)
    if a.shape != (3,):
        raise InputError(f"HandTarget.{name}: expected shape (3,), got {a.shape}")
    if not math.isfinite(a @ a):  # one reduction catches NaN, inf (and |a| > 1e154)
        raise InputError(f"HandTarget.{name}: non-finite (or absurdly large) values {a}")
    return a


def _mat3(value: Any, name: str) -> np.ndarray | None:
    """A 3×3 positive semi-definite gain (a scalar means scalar·I, a (3,) vector a diagonal)."""
    if value is None:
        return None
    if isinstance(value, (int, float)):
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"HandTarget.{name}: expected a finite non-negative gain, got {value} (positive semi-definite)")
        return float(value) * _EYE3
    a = np.array(value, dtype=float)
    if a.ndim == 0 or a.shape == (3,):
        if not (np.all(np.isfinite(a)) and np.all(a >= 0)):
            raise InputError(f"HandTarget.{name}: expected finite non-negative gains, got {a} (positive semi-definite)")
        return np.diag(np.broadcast_to(a, (3,))).astype(float)
    if a.shape != (3, 3):
        raise InputError(f"HandTarget.{name}: expected a scalar, (3,) or (3, 3), got shape {a.shape}")
    if not math.isfinite(float(np.sum(a * a))):
        raise InputError(f"HandTarget.{name}: non-finite values")
    sym = 0.5 * (a + a.T)
    scale = max(1.0, float(np.abs(sym).max()))
    try:  # PSD test by Cholesky of the symmetric part, with a relative tolerance of 1e-9
        np.linalg.cholesky(sym + 1e-9 * scale * _EYE3)
    except np.linalg.LinAlgError:
        raise InputError(
            f"HandTarget.{name}: its symmetric part must be positive semi-definite (a negative stiffness or damping is unstable)"
        ) from None
    return a


@dataclass(frozen=True)
class HandTarget:
    """What one hand should do during this control step (world frame, SI units).

    Either a plain acceleration, or a reference with impedance:

    * ``acceleration`` ẍ_ff (3,) [m/s²], ``angular_acceleration`` (3,) [rad/s²]: feed-forward (the
      whole command when no reference is given).
    * ``position`` p_ref (3,) [m], ``velocity`` v_ref (3,) [m/s] (default 0), ``stiffness`` K and
      ``damping`` D: full 3×3 (a scalar or a (3,) diagonal is accepted). The commanded linear
      acceleration is ``ẍ_ff + K (p_ref − p) + D (v_ref − ṗ)``.
      With ``impedance="acceleration"`` (default) K is in [1/s²] and D in [1/s] (gains per unit of
      mass, e.g. the LQT's K^P, K^V). With ``impedance="force"`` K is in [N/m] and D in [N·s/m] and
      the layer commands ``ẍ_ff + Λ⁻¹ (K (p_ref − p) + D (v_ref − ṗ))`` with Λ⁻¹ = J M⁻¹ Jᵀ the hand's
      inverse operational-space inertia: the hand then behaves as a spring of stiffness K [N/m]
      against an external force.
    * ``rotation`` R_ref (3,3), ``angular_velocity`` ω_ref (3,) [rad/s], ``angular_stiffness`` [1/s²],
      ``angular_damping`` [1/s]: α = α_ff + K_r log3(R_ref Rᵀ) + D_r (ω_ref − ω) (acceleration units).
    * ``weight``: multiplies the robot's ``hand_linear`` weight (scalar or (3,) per world axis);
      ``angular_weight`` multiplies ``hand_angular``.
    """

    acceleration: Any = None
    angular_acceleration: Any = None
    position: Any = None
    velocity: Any = None
    stiffness: Any = None
    damping: Any = None
    rotation: Any = None
    angular_velocity: Any = None
    angular_stiffness: Any = None
    angular_damping: Any = None
    impedance: str = "acceleration"
    weight: Any = 1.0
    angular_weight: Any = 1.0

    def __post_init__(self):
        put = object.__setattr__
        # scalar orientation gains k I, d I with no angular feed-forward: commanded_acceleration
        # multiplies by k, d instead of the 3 × 3 matrices (the same numbers, see there)
        ks, ds = self.angular_stiffness, self.angular_damping
        scalar = isinstance(ks, (int, float)) and (ds is None or isinstance(ds, (int, float)))
        gains = (float(ks), None if ds is None else float(ds)) if scalar and self.angular_acceleration is None else None
        for name in ("acceleration", "angular_acceleration", "position", "velocity", "angular_velocity"):
            put(self, name, _vec3(getattr(self, name), name))
        for name in ("stiffness", "damping", "angular_stiffness", "angular_damping"):
            put(self, name, _mat3(getattr(self, name), name))
        if self.rotation is not None:
            R = np.asarray(self.rotation, dtype=float)
            # (a NaN or inf makes R Rᵀ − I non-finite, and the comparison below False: caught by isfinite)
            if R.shape != (3, 3) or not math.isfinite((e := np.abs(R @ R.T - _EYE3).max())) or e > 1e-6:
                raise InputError("HandTarget.rotation: expected a finite 3×3 rotation matrix")
            put(self, "rotation", R)
        if self.impedance not in ("acceleration", "force"):
            raise InputError(f"HandTarget.impedance: expected 'acceleration' or 'force', got {self.impedance!r}")
        if self.position is None and (self.stiffness is not None or self.velocity is not None):
            raise InputError("HandTarget: stiffness/velocity need a reference position")
        if self.position is not None and self.stiffness is None:
            raise InputError("HandTarget: a reference position needs a stiffness")
        if self.rotation is None and self.angular_stiffness is not None:
            raise InputError("HandTarget: angular_stiffness needs a reference rotation")
        if self.rotation is not None and self.angular_stiffness is None:
            raise InputError("HandTarget: a reference rotation needs an angular_stiffness")
        if self.acceleration is None and self.position is None:
            raise InputError("HandTarget: give an acceleration or a reference position")
        if isinstance(self.weight, (int, float)) and math.isfinite(self.weight) and self.weight >= 0:
            w = np.full(3, float(self.weight))
        else:
            w = np.array(self.weight, dtype=float)
            if w.shape not in ((), (3,)) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise InputError(f"HandTarget.weight: expected a non-negative scalar or (3,), got {self.weight!r}")
            w = np.broadcast_to(w, (3,)).copy()
        put(self, "weight", w)
        wa = float(self.angular_weight)
        if not math.isfinite(wa) or wa < 0:
            raise InputError(f"HandTarget.angular_weight: expected a non-negative number, got {self.angular_weight!r}")
        put(self, "angular_weight", wa)
        put(self, "_sqrt_weight", np.sqrt(w))
        put(self, "_uniform_weight", bool(w[0] == w[1] == w[2]))
        put(self, "_sqrt_angular_weight", math.sqrt(wa))
        put(self, "_has_angular", self.angular_acceleration is not None or self.rotation is not None)
        put(self, "_angular_gains", gains if self.rotation is not None else None)  # (k, d) of the gains k I, d I

    @property
    def has_angular(self) -> bool:
        """Whether the target constrains the hand's rotation too (6 task rows instead of 3)."""
        return self._has_angular

    @classmethod
    def oriented(cls, acceleration: np.ndarray, rotation: np.ndarray, angular_stiffness: float, angular_damping: float,
                 rotation_checked: bool = False) -> "HandTarget":
        """``HandTarget(acceleration=…, rotation=…, angular_stiffness=…, angular_damping=…)``: the
        1 kHz tick's own target (a commanded linear acceleration ẍ (3,) [m/s²], an orientation
        R_ref (3, 3) with scalar gains [1/s², 1/s], unit weights), checked as the constructor checks
        it and equal to what it builds, in about half the time (24.6 → 11.6 µs measured on the loaded
        machine: without the frozen dataclass's 13 field assignments and the general checks of every
        field). ``rotation_checked``: the caller passes the very array a previous call checked, not
        changed since (the tick's orientation target between two turns): its check is not redone."""
        a = np.array(acceleration, dtype=float)
        if a.shape != (3,) or not math.isfinite(a @ a):
            return cls(acceleration=acceleration, rotation=rotation, angular_stiffness=angular_stiffness, angular_damping=angular_damping)
        R = np.asarray(rotation, dtype=float)
        if not (rotation_checked and R is rotation and R.shape == (3, 3)) and (
            R.shape != (3, 3) or not math.isfinite((e := _max(np.abs(R @ R.T - _EYE3), None))) or e > 1e-6
        ):
            raise InputError("HandTarget.rotation: expected a finite 3×3 rotation matrix")
        k, d = angular_stiffness, angular_damping
        if not (isinstance(k, float) and isinstance(d, float) and math.isfinite(k) and math.isfinite(d) and k >= 0 and d >= 0):
            return cls(acceleration=a, rotation=R, angular_stiffness=k, angular_damping=d)  # its checks and errors
        eyes = _ORIENTED_GAINS[0]
        if eyes is not None and eyes[0] == k and eyes[1] == d and k > 0.0 and d > 0.0:  # (±0: built anew)
            K, Dm = eyes[2], eyes[3]  # the last gains' matrices (read-only, shared): the same k I, d I
        else:
            K, Dm = k * _EYE3, d * _EYE3
            K.flags.writeable = Dm.flags.writeable = False
            _ORIENTED_GAINS[0] = (k, d, K, Dm)
        t = object.__new__(cls)
        t.__dict__.update(
            acceleration=a, angular_acceleration=None, position=None, velocity=None, stiffness=None, damping=None,
            rotation=R, angular_velocity=None, angular_stiffness=K, angular_damping=Dm,
            impedance="acceleration", weight=_ONES3, angular_weight=1.0, _sqrt_weight=_ONES3,
            _uniform_weight=True, _sqrt_angular_weight=1.0, _has_angular=True, _angular_gains=(k, d),
        )
        return t


@dataclass
class StepResult:
    """Outcome of one control step.

    ``tau`` (nv,) [N·m] the command (always finite, within ±tau_max); ``qdd`` (nv,) [rad/s²] the joint
    accelerations it produces on the model; ``status`` "ok" or "fallback"; ``reason`` why a fallback
    was used ("" when ok); ``residual`` max |M q̈ + h − τ| [N·m] (non-zero only by the final clip);
    ``bound_violation`` max excess of the QP solution over its torque limits [N·m] before clipping;
    ``accel_bound_violation`` the same for the q̈ bounds [rad/s²]; ``commanded`` the commanded hand
    accelerations per hand ((3,) or (6,), world); ``timings`` [s] of "terms", "assembly", "solve",
    "checks", "total".
    """

    tau: np.ndarray
    qdd: np.ndarray
    status: str
    reason: str
    residual: float
    bound_violation: float
    accel_bound_violation: float = 0.0
    commanded: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


assert not hasattr(StepResult, "__post_init__") and "__slots__" not in vars(StepResult)  # what _ok_result relies on


def _ok_result(tau, qdd, violation, accel_violation, commanded, timings) -> StepResult:
    """``StepResult(tau, qdd, "ok", "", violation, violation, accel_violation, commanded, timings)``:
    the dataclass's generated ``__init__`` (no ``__post_init__``, no slots) only stores each field in
    the instance ``__dict__``; this stores the same fields at once (the same object, a third of the cost)."""
    res = object.__new__(StepResult)
    res.__dict__.update(tau=tau, qdd=qdd, status="ok", reason="", residual=violation, bound_violation=violation,
                        accel_bound_violation=accel_violation, commanded=commanded, timings=timings)
    return res


class DynamicsTerms:
    """The one place that computes the Pinocchio terms of a control step (cached per (q, q̇)).

    After :meth:`update`: ``M`` (nv,nv) symmetric joint-space inertia (a copy of ``data.M``,
    symmetrized when crba filled only its upper triangle), ``h`` (nv,) = C(q,q̇)q̇ + g(q) [N·m] (a copy of ``data.nle``),
    per hand ``J[i]`` (6,nv) at the controlled point (LOCAL_WORLD_ALIGNED), ``Jdqd[i]`` (6,)
    classical acceleration at q̈ = 0 [m/s², rad/s²], ``placement[i]`` (pin.SE3), ``velocity[i]`` (6,).
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        nv = self.model.nv
        self.M = np.zeros((nv, nv))
        self.h = np.zeros(nv)
        self._zero = np.zeros(nv)
        self._lower = np.tril_indices(nv, -1)
        self.frame_ids = [h.tool_frame_id for h in robot.hands]
        self.index = {h.name: i for i, h in enumerate(robot.hands)}
        self.J = np.zeros((len(robot.hands), 6, nv))
        self.Jdqd = np.zeros((len(robot.hands), 6))
        self.velocity = np.zeros((len(robot.hands), 6))
        self.placement: list[pin.SE3] = [pin.SE3.Identity() for _ in robot.hands]
        self.J_linear = [self.J[i, :3] for i in range(len(robot.hands))]  # views (3,nv)
        self.Jdqd_linear = [self.Jdqd[i, :3] for i in range(len(robot.hands))]  # views (3,)
        self._chol: np.ndarray | None = None
        # inverse_lambda through the compiled LAPACK calls (see _kernels.inverse_lambda_factors):
        # the factor's buffer, Y's, the Fortran arguments' scratch, whether the factor is this step's
        self._lapack = _kernels.HAVE_NUMBA
        self._L_f = np.zeros((nv, nv))
        self._Y_f = np.zeros((3, nv))
        self._ints, self._chars = np.zeros(4, dtype=np.int32), np.zeros(2, dtype=np.uint8)
        self._factored = False
        # C++ crba fills only the upper triangle of data.M; pin 4.1's Python binding returns it
        # symmetrized. Check once which one we have, and symmetrize only if needed.
        pin.crba(self.model, self.data, pin.randomConfiguration(self.model))
        self._crba_symmetric = bool(np.array_equal(self.data.M, self.data.M.T))
        # data.M and data.nle as numpy views of pinocchio's memory (each attribute read builds a new
        # view, ~1 µs; the data is never replaced and its matrices never resized)
        self._data_M, self._data_nle = self.data.M, self.data.nle

    def update(self, q: np.ndarray, v: np.ndarray) -> None:
        m, d = self.model, self.data
        pin.crba(m, d, q)
        pin.nonLinearEffects(m, d, q, v)
        pin.forwardKinematics(m, d, q, v, self._zero)  # data.a = J̇ q̇ terms (no gravity)
        pin.computeJointJacobians(m, d)  # uses data.oMi from forwardKinematics
        np.copyto(self.M, self._data_M)  # a copy: data.M is a view that the next algorithm overwrites
        if not self._crba_symmetric:
            self.M[self._lower] = self.M.T[self._lower]
        np.copyto(self.h, self._data_nle)
        for i, fid in enumerate(self.frame_ids):  # hands (2), not joints
            self.placement[i] = pin.updateFramePlacement(m, d, fid)
            self.J[i] = pin.getFrameJacobian(m, d, fid, _LWA)
            self.Jdqd[i] = pin.getFrameClassicalAcceleration(m, d, fid, _LWA).vector
        np.matmul(self.J, v, out=self.velocity)
        self._chol = None
        self._factored = False

    def cholesky(self) -> np.ndarray:
        """Lower Cholesky factor L of M (M = L Lᵀ; computed on first request in this step, LAPACK
        ``dpotrf``: measured 36 -> 14 µs with the solve below for Talos' nv = 34)."""
        if self._chol is None:
            if self._lapack:  # the factor inverse_lambda computed (or computes now), cleaned
                self._factor()
                self._chol = np.tril(self._L_f.T)
            else:
                L, info = _dpotrf(self.M, lower=1, clean=1)
                if info != 0:
                    raise np.linalg.LinAlgError(f"mass matrix not positive definite (dpotrf info {info})")
                self._chol = L
        return self._chol

    def _factor(self) -> None:
        if not self._factored:
            info = _kernels.inverse_lambda_factors(self.M, self.J[0, :0], self._L_f, self._Y_f, self._ints, self._chars, True)
            if info != 0:
                raise np.linalg.LinAlgError(f"mass matrix not positive definite (dpotrf info {info})")
            self._factored = True

    def inverse_lambda(self, i: int) -> np.ndarray:
        """Λ⁻¹ = J_p M⁻¹ J_pᵀ (3,3) [1/kg] of hand i's linear part.

        Y = L⁻¹ J_pᵀ (LAPACK ``dtrtrs`` on M's factor ``dpotrf``), Λ⁻¹ = YᵀY. With numba both LAPACK
        calls run in one compiled kernel (:func:`._kernels.inverse_lambda_factors`: the same LAPACK
        functions on the same arrays as the f2py wrappers of scipy.linalg.lapack, without their
        argument handling; the same numbers, tests/test_fast_paths.py), and YᵀY is the same numpy
        product of the same strided arrays (Y is (nv, 3) Fortran-ordered either way)."""
        if self._lapack:
            Y = self.lambda_factor(i).T
            return Y.T @ Y
        Y, info = _dtrtrs(self.cholesky(), self.J[i, :3].T, lower=1)
        return Y.T @ Y

    def lambda_factor(self, i: int) -> np.ndarray:
        """Y (3, nv) C-order, with Λ⁻¹ = YᵀY of hand i (the transpose of dtrtrs' Fortran-order (nv, 3)
        solution; a buffer overwritten by the next call). Compiled path only (``self._lapack``)."""
        info = _kernels.inverse_lambda_factors(self.M, self.J[i, :3], self._L_f, self._Y_f, self._ints, self._chars,
                                               not self._factored)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix not positive definite (dpotrf info {info})")
        self._factored = True
        return self._Y_f


class QPInverseDynamics:
    """QP inverse dynamics for ``robot`` (fixed base), solved by ``solver`` (see solvers.py).

    ``solver``: "daqp" (default), "proxqp", "quadprog", "osqp", or "qpsolvers:<name>" (generic
    path through qpsolvers.solve_problem). ``solver_settings`` go to the solver. ``assembly``:
    "numba" (compiled kernels, the default when numba imports), "numpy" (the reference), "auto".
    ``settings``
    override ``robot.weights`` / ``robot.qp`` and the check tolerances ``torque_tolerance`` [N·m]
    (default 1e-5) and ``accel_tolerance`` [rad/s²] (default 1e-5): a QP solution beyond its bounds by
    more than these is rejected (fallback), within them τ is clipped.
    """

    def __init__(
        self,
        robot: Robot,
        solver: str = DEFAULT_SOLVER,
        solver_settings: Mapping[str, Any] | None = None,
        assembly: str = "auto",
        **settings: Any,
    ):
        if robot.floating_base:
            raise InputError(f"QPInverseDynamics: robot {robot.name!r} has a floating base; only fixed-base robots are supported")
        model = robot.model
        if model.nq != model.nv:
            raise InputError(f"QPInverseDynamics: robot {robot.name!r} has joints with nq != nv (continuous joints are not supported)")
        self.robot = robot
        self.solver_name = solver
        nv = self.nv = model.nv
        self._q_shape, self._v_shape = (model.nq,), (nv,)  # what _check_state compares (read once)
        self.terms = DynamicsTerms(robot)
        self.backend = make_backend(solver, nv, solver_settings)
        cfg = {**robot.weights, **robot.qp, "torque_tolerance": 1e-5, "accel_tolerance": 1e-5}
        for k, val in settings.items():
            if k not in cfg:
                raise InputError(f"QPInverseDynamics: unknown setting {k!r}; known: {sorted(cfg)}")
            val = float(val)
            if not np.isfinite(val) or val < 0:
                raise InputError(f"QPInverseDynamics: setting {k} must be a non-negative number, got {val}")
            cfg[k] = val
        if cfg["limit_horizon"] <= 0:
            raise InputError("QPInverseDynamics: limit_horizon must be positive [s]")
        self.settings = cfg
        self.tau_max = np.array(robot.tau_max, dtype=float)
        self.v_max = np.array(robot.v_max, dtype=float)
        self.q_min = np.array(robot.q_min, dtype=float)
        self.q_max = np.array(robot.q_max, dtype=float)
        self.q_default = np.array(robot.q_default, dtype=float)
        self.fallback_damping = cfg["fallback_damping"] * self.tau_max  # [N·m·s/rad]
        # one-dof joints with finite position limits (their q index; fixed base: the v index too)
        self._limited = np.flatnonzero(np.isfinite(self.q_min) & np.isfinite(self.q_max)) if robot.model.nq == robot.model.nv else np.zeros(0, int)
        from scipy.linalg import lapack

        self._dposv = lapack.dposv
        self._dsyevd = lapack.dsyevd
        Th = cfg["limit_horizon"]
        # q̈ bounds as C − α q − β q̇, rows (position upper, position lower, velocity upper, lower):
        # (q_max − q)/T² − 2q̇/T, (q_min − q)/T² − 2q̇/T, (v_max − q̇)/T, (−v_max − q̇)/T
        self._bounds4_const = np.vstack([self.q_max / Th**2, self.q_min / Th**2, self.v_max / Th, -self.v_max / Th])
        self._alpha4 = np.array([[1.0 / Th**2], [1.0 / Th**2], [0.0], [0.0]])
        self._beta4 = np.array([[2.0 / Th], [2.0 / Th], [1.0 / Th], [1.0 / Th]])
        self._bounds4 = np.zeros((4, nv))
        self._bounds4_tmp = np.zeros((4, nv))
        self._neg_tau_max = -self.tau_max
        self._sqrt_w_lin = np.sqrt(cfg["hand_linear"])
        self._sqrt_w_ang = np.sqrt(cfg["hand_angular"])
        self._w_p = cfg["posture"]
        self._kp, self._kd = cfg["posture_stiffness"], cfg["posture_damping"]
        self._lim_margin, self._lim_k = cfg["limit_avoidance_margin"], cfg["limit_avoidance_stiffness"]
        if self._lim_margin > 0 and self._lim_k > 0 and self._kp <= 0:
            raise InputError("QPInverseDynamics: limit_avoidance needs a positive posture_stiffness (its push goes through the posture's reference)")
        self._lambda2 = cfg["nullspace_damping"] ** 2
        self._a_max, self._alpha_max = cfg["max_hand_acceleration"], cfg["max_hand_angular_acceleration"]
        self._a_max2, self._alpha_max2 = self._a_max**2, self._alpha_max**2
        self._sigma0 = cfg["singular_threshold"]
        self._lambda_max2 = cfg["singular_damping"] ** 2
        self._sigma, self._sigma_age, self._sigma_rows = 0.0, 0, None  # cached σ_min of J̃ (and its rows)
        if assembly not in ("auto", "numba", "numpy"):
            raise InputError(f"assembly: expected 'auto', 'numba' or 'numpy', got {assembly!r}")
        if assembly == "numba" and not _kernels.HAVE_NUMBA:
            raise InputError("assembly='numba' but numba is not importable")
        self._compiled = assembly != "numpy" and _kernels.HAVE_NUMBA
        H = len(robot.hands)
        self._k_cmd = np.zeros((H, 6))
        self._k_wlin = np.zeros((H, 3))
        self._k_wang = np.zeros(H)
        self._k_index = np.zeros(H, dtype=np.int64)
        self._k_rows = np.zeros(H, dtype=np.int64)
        self._k_A = np.zeros((6 * H, 6 * H))
        self._alpha4_flat = self._alpha4.ravel().copy()
        self._beta4_flat = self._beta4.ravel().copy()
        self._p_diag = cfg["posture"] + cfg["regularization"]
        self._clamp = cfg["clamped_posture"] > 0  # posture without the joints pinned on a position limit (step)
        self._Th = Th
        self._m, self._lam2_used = 0, self._lambda2  # the last assembly's hand rows and projector damping λ²
        self._band = cfg["clamped_posture_band"]  # β [rad/s²]: the slack over which a joint fades out of the projector
        self._scale = np.ones(nv)  # each joint's weight in the clamped posture's projector (1 free, 0 pinned)
        self._pin = np.zeros(nv)  # and its pinned share of its bound [rad/s²] in q̈_p'
        self._w_dtau = cfg["torque_rate_weight"]  # w_Δτ [1/(N·m)²]
        self._tau_prev: np.ndarray | None = None  # τ⁻ (nv,) [N·m], the last step's command
        self._qdd_p = np.zeros(nv)
        n_rows = 6 * len(robot.hands)
        self._sw = np.zeros(n_rows)
        # preallocated work arrays
        self._Jw = np.zeros((n_rows, nv))
        self._bw = np.zeros(n_rows)
        self._Jw_rows = {m: self._Jw[m : m + 3] for m in range(n_rows - 2)}  # preallocated views
        self._bw_rows = {m: self._bw[m : m + 3] for m in range(n_rows - 2)}
        self._P = np.zeros((nv, nv))
        self._c = np.zeros(nv)
        self._lb = np.zeros(nv)
        self._ub = np.zeros(nv)
        self._lo = np.zeros(nv)
        self._hi = np.zeros(nv)
        self._MM, self._dh, self._Mdh = np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv)  # torque-rate term buffers (step)
        # the compiled linear hand laws (force-level and, in commanded_acceleration's fast path, acceleration-level)
        self._force_kernel = self._compiled and _kernels.HAVE_NUMPY_BLAS and self.terms._lapack
        self._rate_kernel = self._compiled and _kernels.HAVE_NUMPY_BLAS  # the compiled torque-rate term (step)
        self._force_work = np.zeros((7, 3))
        # the compiled bound shift of held objects' forces (_shift_bounds_by_forces): its buffers
        H = len(robot.hands)
        self._shift_kernel = self._compiled and _kernels.HAVE_NUMPY_BLAS
        self._sf_index, self._sf_forces = np.zeros(H, dtype=np.int64), np.zeros((H, 3))
        self._sf_tau, self._sf_r, self._sf_a = np.zeros(self.nv), np.zeros(self.nv), np.zeros(self.nv)
        self._sf_Af, self._sf_ipiv, self._sf_ints = np.zeros((self.nv, self.nv)), np.zeros(self.nv, dtype=np.int64), np.zeros(4, dtype=np.int64)

    # ------------------------------------------------------------------------------------------
    def _check_state(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        if not (isinstance(q, np.ndarray) and q.dtype is _F64):  # the native float64 descriptor (a singleton)
            q = np.asarray(q, dtype=float)
        if not (isinstance(v, np.ndarray) and v.dtype is _F64):
            v = np.asarray(v, dtype=float)
        if q.shape != self._q_shape:
            raise InputError(f"q: expected shape ({self.robot.model.nq},), got {q.shape}")
        if v.shape != self._v_shape:
            raise InputError(f"v: expected shape ({self.nv},), got {v.shape}")
        # one reduction: NaN/inf anywhere makes it non-finite (ndarray.dot of two vectors: the same
        # dot function as q @ q, without the matmul operator's dispatch)
        if not math.isfinite(q.dot(q) + v.dot(v)):
            raise InputError("q, v: non-finite values in the measured state")
        return q, v

    def acceleration_bounds(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """The q̈ bounds (lb, ub) [rad/s²] that the position and velocity limits give at (q, v)."""
        q, v = self._check_state(q, v)
        lb, ub = np.zeros(self.nv), np.zeros(self.nv)
        self._acceleration_bounds(q, v, lb, ub)
        return lb, ub

    def _acceleration_bounds(self, q, v, lb, ub) -> None:
        """Critically damped approach to the position limits, q̈ ≤ (q_max − q)/T² − 2 q̇/T, and the
        velocity limits reached over T, q̈ ≤ (v_max − q̇)/T (and symmetrically from below)."""
        B, tmp = self._bounds4, self._bounds4_tmp  # rows: position upper/lower, velocity upper/lower
        np.multiply(self._alpha4, q, out=B)
        np.multiply(self._beta4, v, out=tmp)
        B += tmp
        np.subtract(self._bounds4_const, B, out=B)  # C − α q − β q̇
        np.minimum(B[0], B[2], out=ub)
        np.maximum(B[1], B[3], out=lb)
        if _min(ub - lb) < 0.0:  # contradictory (state far outside its limits): freeze at the midpoint
            crossed = lb > ub
            mid = 0.5 * (lb + ub)
            lb[crossed] = mid[crossed]
            ub[crossed] = mid[crossed]

    def checked_hand_targets(self, hand_targets: Mapping[str, HandTarget]):
        """Yield ``(name, index, target)`` for each hand target, checked where it enters: an unknown
        hand or a target that is not a :class:`HandTarget` is an InputError."""
        index = self.terms.index
        for name, target in hand_targets.items():
            i = index.get(name)
            if i is None:
                raise InputError(f"hand_targets: robot {self.robot.name!r} has no hand {name!r}")
            if not isinstance(target, HandTarget):
                raise InputError(f"hand_targets[{name!r}]: expected a HandTarget, got {type(target).__name__}")
            yield name, i, target

    def hand_commands(self, hand_targets: Mapping[str, HandTarget]):
        """Yield ``(name, index, target, commanded acceleration)`` for each checked hand target."""
        for name, i, target in self.checked_hand_targets(hand_targets):
            yield name, i, target, self.commanded_acceleration(i, target)

    def commanded_acceleration(self, i: int, target: HandTarget) -> np.ndarray:
        """Commanded acceleration of hand i for ``target`` ((3,) or (6,), world) from the cached terms.

        ẍ = ẍ_ff + sat(K (p_ref − p)) + D (v_ref − ṗ): the spring part is saturated to the norm
        ``max_hand_acceleration`` (a far-away reference pulls with a bounded acceleration) while the
        damping part is not, so the motion stays damped when the spring saturates (without this, a
        target 2 m away made the arm oscillate along its workspace boundary). Same for the angular
        part with ``max_hand_angular_acceleration``.
        """
        T = self.terms
        if not target._has_angular and target.position is not None and target.impedance == "acceleration":
            # fast path of the common linear impedance target (same law as below)
            if self._force_kernel and target.stiffness.flags.c_contiguous and (target.damping is None or target.damping.flags.c_contiguous):
                # the lines below in one compiled call making numpy's very BLAS calls (_kernels.acceleration_impedance)
                a, z = np.empty(3), _ZERO3
                D, vref, acc = target.damping, target.velocity, target.acceleration
                _kernels.acceleration_impedance(target.stiffness, target.position, T.placement[i].translation, _ZERO33 if D is None else D,
                                                D is not None, z if vref is None else vref, vref is not None, T.velocity[i, :3],
                                                z if acc is None else acc, acc is not None, self._a_max, self._a_max2, a, self._force_work)
                return a
            a = target.stiffness @ (target.position - T.placement[i].translation)
            n2 = a.dot(a)  # the same dot function as a @ a
            if n2 > self._a_max2:
                a *= self._a_max / math.sqrt(n2)
            if target.damping is not None:
                vel = -T.velocity[i, :3] if target.velocity is None else target.velocity - T.velocity[i, :3]
                a += target.damping @ vel
            if target.acceleration is not None:
                a += target.acceleration
            return a
        if (self._force_kernel and target.impedance == "force" and not target._has_angular and target.position is not None
                and target.stiffness.flags.c_contiguous and (target.damping is None or target.damping.flags.c_contiguous)):
            # the linear force-level law below in one compiled call making numpy's very BLAS calls
            # (_kernels.force_impedance: the same operations in the same order)
            a, z = np.empty(3), _ZERO3
            D, vref, acc = target.damping, target.velocity, target.acceleration
            _kernels.force_impedance(target.stiffness, target.position, T.placement[i].translation, _ZERO33 if D is None else D,
                                     D is not None, z if vref is None else vref, vref is not None, T.velocity[i, :3],
                                     T.lambda_factor(i), z if acc is None else acc, acc is not None, self._a_max, self._a_max2,
                                     a, self._force_work)
            return a
        a = np.zeros(6) if target._has_angular else np.zeros(3)
        if target.acceleration is not None:
            a[:3] = target.acceleration
        if target.position is not None:
            spring = target.stiffness @ (target.position - T.placement[i].translation)
            damper = None
            if target.damping is not None:
                vel = -T.velocity[i, :3] if target.velocity is None else target.velocity - T.velocity[i, :3]
                damper = target.damping @ vel
            if target.impedance == "force":
                inv_lambda = T.inverse_lambda(i)
                spring = inv_lambda @ spring
                if damper is not None:
                    damper = inv_lambda @ damper
            n2 = spring.dot(spring)  # the same dot function as spring @ spring
            if n2 > self._a_max2:
                spring *= self._a_max / math.sqrt(n2)
            a[:3] += spring
            if damper is not None:
                a[:3] += damper
        if target._has_angular:
            if target.angular_acceleration is not None:
                a[3:] = target.angular_acceleration
            if target.rotation is not None:
                R, w = T.placement[i].rotation, T.velocity[i, 3:]
                # scalar gains (HandTarget.oriented: K_r = k I, D_r = d I, no α_ff): k e instead of
                # (k I) e, the same numbers where it matters: (k I) e's row i sums k e_i and two exact
                # zeros (0 · e_j), which is k e_i rounded once in any order, with or without FMA, but
                # for the sign of a zero; a[3:] starts at +0 here, and +0 + (±0) is +0 either way
                gains = target._angular_gains
                e = pin.log3(target.rotation @ R.T)
                spring = target.angular_stiffness @ e if gains is None else gains[0] * e
                n2 = spring @ spring
                if n2 > self._alpha_max2:
                    spring *= self._alpha_max / math.sqrt(n2)
                a[3:] += spring
                if target.angular_damping is not None:
                    wref = target.angular_velocity if target.angular_velocity is not None else 0.0
                    dw = wref - w
                    a[3:] += target.angular_damping @ dw if gains is None else gains[1] * dw
        return a

    def posture_reference(self, q: np.ndarray, hand_targets: Mapping[str, HandTarget]) -> np.ndarray:
        """The posture's reference q_ref (nq,) [rad] at ``q``: ``q_default``, moved by (K_l/K_p) push(q)
        when joint-limit avoidance is on (``limit_avoidance_margin`` δ, ``limit_avoidance_stiffness``
        K_l), a hand target commands a rotation and a limited joint is within δ of a limit:
        push_j = (δ − (q_j − q_min,j))⁺ − (δ − (q_max,j − q_j))⁺ [rad], so that
        K_p (q_ref − q) = K_p (q_default − q) + K_l push(q). Otherwise ``q_default`` itself (the same
        array: the step is then the one without the term, bit for bit)."""
        if not (self._lim_margin > 0 and self._lim_k > 0 and self._limited.size):
            return self.q_default
        if not any(isinstance(t, HandTarget) and t._has_angular for t in hand_targets.values()):
            return self.q_default
        L = self._limited
        qj = q[L]
        lo = self._lim_margin - (qj - self.q_min[L])
        hi = self._lim_margin - (self.q_max[L] - qj)
        if max(float(_max(lo)), float(_max(hi))) <= 0.0:
            return self.q_default
        ref = self.q_default.copy()
        ref[L] += (self._lim_k / self._kp) * (np.maximum(lo, 0.0) - np.maximum(hi, 0.0))
        return ref

    def forget_last_command(self) -> None:
        """Forget τ⁻, the last step's torques [N·m]: the next step's torque-rate term (``torque_rate_weight``)
        is off, as on the first step (a new run, a reset robot)."""
        self._tau_prev = None

    def step(self, q, v, hand_targets: Mapping[str, HandTarget] | None = None, hand_forces: Mapping[str, np.ndarray] | None = None) -> StepResult:
        """One control step: torques for state (q [rad], v [rad/s]) and the hands' targets.

        ``hand_forces``: hand name → (3,) force [N, world] that a held object exerts on the hand's
        controlled point (the wrist sensor's reading). Its joint torques Jᵀf move the joints too:
        the position/velocity bounds are then put on the acceleration the joints will have with
        it, q̈ + M⁻¹Jᵀf (the force assumed to persist over the step), so a grasp cannot push a joint
        through its limit behind the QP's back."""
        t0 = time.perf_counter()
        q, v = self._check_state(q, v)
        hand_targets = hand_targets or {}
        T = self.terms
        T.update(q, v)
        t1 = time.perf_counter()

        s = self.settings
        M, h = T.M, T.h
        commanded, problem = (self._assemble_compiled if self._compiled else self._assemble_numpy)(q, v, hand_targets)
        t2 = time.perf_counter()
        if problem:
            return self._fallback(q, v, problem, commanded, {"terms": t1 - t0, "assembly": t2 - t1, "solve": 0.0}, t0, t2)
        P, c, lb, ub, lo, hi = self._P, self._c, self._lb, self._ub, self._lo, self._hi
        if self._w_dtau > 0 and self._tau_prev is not None:  # + ½ w_Δτ ‖M q̈ + h − τ⁻‖²
            # P += w (M M), c += w M (h − τ⁻): the same products and multiplications, into buffers
            MM, dh, Mdh = self._MM, self._dh, self._Mdh
            if self._rate_kernel:  # the lines below in one compiled call making numpy's very BLAS calls
                _kernels.torque_rate(M, h, self._tau_prev, self._w_dtau, P, c, MM, dh, Mdh)
            else:
                self._torque_rate_numpy(M, h, P, c)
        if hand_forces:
            self._shift_bounds_by_forces(hand_forces, lb, ub)

        # --- solve -------------------------------------------------------------------------------
        try:
            x, ok, message = self.backend.solve(P, c, lb, ub, M, lo, hi)
        except Exception as e:  # a solver must never take the robot down: fall back and say why
            x, ok, message = None, False, f"{self.solver_name} raised {type(e).__name__}: {e}"
        if ok and self._clamp and self._m and self._clamped(q, v, x, lb, ub):
            # a joint pinned on a position limit: the posture from the other joints (module docstring)
            if not self._clamped_posture(P, c, M, h):
                x, ok, message = None, False, "clamped joints' projector: J̃_fJ̃_fᵀ + λ²I not positive definite"
            else:
                try:
                    x, ok, message = self.backend.solve(P, c, lb, ub, M, lo, hi)
                except Exception as e:
                    x, ok, message = None, False, f"{self.solver_name} raised {type(e).__name__}: {e}"
        t3 = time.perf_counter()

        # --- checks ------------------------------------------------------------------------------
        timings = {"terms": t1 - t0, "assembly": t2 - t1, "solve": t3 - t2}
        if not ok:
            return self._fallback(q, v, f"solver failed: {message}", commanded, timings, t0, t3)
        if self._compiled:
            tau = np.empty(self.nv)
            finite, violation, accel_violation = _kernels.check_and_clip(M, x, h, self.tau_max, lb, ub, tau)
            violation, accel_violation = max(0.0, violation), max(0.0, accel_violation)
        else:
            finite = math.isfinite(x @ x)
            if finite:
                tau = M @ x
                tau += h
                violation = max(0.0, float(_max(np.abs(tau) - self.tau_max)))
                accel_violation = max(0.0, float(_max(lb - x)), float(_max(x - ub)))
        if not finite:
            return self._fallback(q, v, "solver returned non-finite accelerations", commanded, timings, t0, t3)
        if violation > s["torque_tolerance"]:
            return self._fallback(q, v, f"torque bound violated by {violation:.3g} N·m", commanded, timings, t0, t3, violation, accel_violation)
        if accel_violation > s["accel_tolerance"]:
            return self._fallback(
                q, v, f"acceleration bound violated by {accel_violation:.3g} rad/s²", commanded, timings, t0, t3, violation, accel_violation
            )
        if not self._compiled:  # within tolerance: clip (changes τ by ≤ violation); the kernel did it
            np.minimum(tau, self.tau_max, out=tau)
            np.maximum(tau, self._neg_tau_max, out=tau)
        t4 = time.perf_counter()
        timings["checks"] = t4 - t3
        timings["total"] = t4 - t0
        self._tau_prev = tau.copy()
        return _ok_result(tau, x, violation, accel_violation, commanded, timings)

    def warm_clamped_posture(self) -> None:
        """Compile (or load from the cache) the clamped posture's kernel for this QP's very argument
        types, on copies of its buffers (this QP untouched): a tick first reaches it only when a joint
        nears a position limit, which a warm-up's steps at the default posture never do (the
        assistant's warm-up calls this after its throw-away QP's steps)."""
        m = self._m
        if not (self._clamp and self._compiled and m):
            return
        scale, pin = np.ones(self.nv), np.zeros(self.nv)
        scale[0] = 0.5
        _kernels.clamped_posture(self._Jw.copy(), self._bw.copy(), m, self._qdd_p.copy(), scale, pin, self._w_p,
                                 self._p_diag, self._lambda2, self._lambda_max2, self._sigma0, self._P.copy(),
                                 self._c.copy())

    def _clamped(self, q, v, x, lb, ub) -> bool:
        """Whether the solution x puts a joint within the band β (``clamped_posture_band`` [rad/s²]) of
        a bound that its position-limit row sets; then ``self._scale`` (nv) holds each joint's weight
        in the projector, s_j = 1 − a_j − b_j, and ``self._pin`` its pinned share a_j ub_j + b_j lb_j,
        with a_j = 1 − S(g_j/β), S(t) = t²(3 − 2t) on [0, 1] (C¹), g_j = (ub_j − x_j) +
        ((q_max − q)/T² − 2q̇/T − (v_max − q̇)/T)⁺ the slack of x_j to the position row (the hand
        forces' shift moves both rows alike), b_j the same below (a + b ≤ 1). g is a continuous function
        of the state (the QP's solution is), so the re-solved cost is too: a joint enters the
        clamped projector gradually as it lands on its bound, and leaves it the same way (the hard switch
        stepped τ by 11.7 N·m in one tick, README). β = 0: the hard switch (g ≤ ``_ON_BOUND``)."""
        band = self._band
        up = ub - x
        dn = x - lb
        edge = band if band > 0.0 else _ON_BOUND
        if not (float(_min(up)) < edge or float(_min(dn)) < edge):
            return False
        Th = self._Th
        drift = 2.0 * v / Th
        with np.errstate(invalid="ignore"):  # inf − inf (no limit): NaN, a free joint
            up += np.maximum((self.q_max - q) / Th**2 - drift - (self.v_max - v) / Th, 0.0)
            dn += np.maximum((-self.v_max - v) / Th - ((self.q_min - q) / Th**2 - drift), 0.0)
            if band > 0.0:
                a = _fade(up / band)
                b = _fade(dn / band)
            else:
                a = (up <= _ON_BOUND).astype(float)
                b = (dn <= _ON_BOUND).astype(float)
        if not (any(a.tolist()) or any(b.tolist())):
            return False
        total = a + b
        over = total > 1.0
        if any(over.tolist()):
            a[over] /= total[over]
            b[over] /= total[over]
        np.subtract(1.0, a + b, out=self._scale)
        pin = self._pin
        pin.fill(0.0)
        np.add(pin, a * ub, out=pin, where=a > 0.0)
        np.add(pin, b * lb, out=pin, where=b > 0.0)
        return True

    def _clamped_posture(self, P, c, M, h) -> bool:
        """P, c of the same step with the posture's projector N_f from J̃ with each joint's column
        weighted by ``self._scale`` and its posture acceleration moved to ``self._pin`` (module
        docstring), the torque-rate term added again. False: J̃_fJ̃_fᵀ + λ²I not positive definite
        (P, c unusable)."""
        m = self._m
        if self._compiled:
            if not _kernels.clamped_posture(self._Jw, self._bw, m, self._qdd_p, self._scale, self._pin, self._w_p, self._p_diag,
                                            self._lambda2, self._lambda_max2, self._sigma0, P, c):
                return False
        else:
            try:
                clamped_posture_numpy(self._Jw[:m], self._bw[:m], self._qdd_p, self._scale, self._pin, self._w_p, self._p_diag,
                                      self._lambda2, self._lambda_max2, self._sigma0, P, c)
            except np.linalg.LinAlgError:
                return False
        if self._w_dtau > 0 and self._tau_prev is not None:
            if self._rate_kernel:
                _kernels.torque_rate(M, h, self._tau_prev, self._w_dtau, P, c, self._MM, self._dh, self._Mdh)
            else:
                self._torque_rate_numpy(M, h, P, c)
        return True

    def _torque_rate_numpy(self, M, h, P, c) -> None:
        """P += w_Δτ M M, c += w_Δτ M (h − τ⁻) (the torque-rate term; :func:`._kernels.torque_rate` makes
        the same operations)."""
        MM, dh, Mdh = self._MM, self._dh, self._Mdh
        np.matmul(M, M, out=MM)
        MM *= self._w_dtau
        P += MM
        np.subtract(h, self._tau_prev, out=dh)
        np.matmul(M, dh, out=Mdh)
        Mdh *= self._w_dtau
        c += Mdh

    def _usable_forces(self, hand_forces: Mapping[str, np.ndarray]) -> list[tuple[int, np.ndarray]]:
        """The (hand index, force (3,)) pairs of ``hand_forces`` that shift the bounds: a known hand, a
        finite, non-zero 3-vector (the rest ignored); one check for the compiled and the numpy path."""
        out = []
        for name, f in hand_forces.items():
            i = self.terms.index.get(name)
            f = np.asarray(f, dtype=float).reshape(-1)[:3]
            # (any(tolist()): ndarray.any() without its Python wrapper, the same test)
            if i is None or f.shape != (3,) or not math.isfinite(f @ f) or not any(f.tolist()):
                continue
            out.append((i, f))
        return out

    def _shift_bounds_by_forces(self, hand_forces: Mapping[str, np.ndarray], lb: np.ndarray, ub: np.ndarray) -> None:
        """lb, ub −= M⁻¹ Σ J_pᵀ f (see :meth:`step`); a non-finite or unknown entry is ignored."""
        T = self.terms
        if self._shift_kernel:  # the lines below with the sum and the solve in one compiled call (force_bound_shift)
            n = 0
            for i, f in self._usable_forces(hand_forces):
                self._sf_index[n] = i
                self._sf_forces[n] = f
                n += 1
            if n == 0:
                return  # τ_ext = 0: nothing to shift
            tau_ext = self._sf_tau
            done = _kernels.force_bound_shift(T.J, T.M, n, self._sf_index, self._sf_forces, tau_ext, self._sf_r, self._sf_Af,
                                              self._sf_a, self._sf_ipiv, self._sf_ints, lb, ub)
            if done == 2:  # a singular or overflowing solve: numpy's numbers or error
                a_ext = _solve(T.M, tau_ext.copy())
                lb -= a_ext
                ub -= a_ext
            return
        tau_ext = np.zeros(self.nv)
        for i, f in self._usable_forces(hand_forces):
            tau_ext += T.J[i][:3].T @ f
        if not any(tau_ext.tolist()):
            return
        a_ext = _solve(T.M, tau_ext)
        lb -= a_ext
        ub -= a_ext

    def _assemble_compiled(self, q, v, hand_targets) -> tuple[dict[str, np.ndarray], str]:
        """The QP data through the numba kernel (same math as :meth:`_assemble_numpy`)."""
        T = self.terms
        commanded: dict[str, np.ndarray] = {}
        slot = 0
        index = T.index
        for name, target in hand_targets.items():  # hands (≤ 2), not joints: hand_commands, inlined
            i = index.get(name)
            if i is None or not isinstance(target, HandTarget):
                next(iter(self.checked_hand_targets({name: target})))  # its InputError
            a = self.commanded_acceleration(i, target)
            commanded[name] = a
            k = a.shape[0]
            self._k_cmd[slot, :k] = a
            self._k_wlin[slot] = target._sqrt_weight
            self._k_wang[slot] = target._sqrt_angular_weight
            self._k_index[slot] = i
            self._k_rows[slot] = k
            slot += 1
        if not q.flags.writeable:  # one compiled signature (numba specialises on read-only arrays)
            q = q.copy()
        if not v.flags.writeable:
            v = v.copy()
        rows_key = tuple(hand_targets)
        refresh = self._sigma < 2.0 * self._sigma0 or self._sigma_age >= 10 or rows_key != self._sigma_rows
        m, sigma, ok = _kernels.assemble(
            T.J, T.Jdqd, slot, self._k_index, self._k_rows, self._k_wlin, self._k_wang, self._sqrt_w_lin, self._sqrt_w_ang,
            self._k_cmd, q, v, self.posture_reference(q, hand_targets), self._kp, self._kd, self._w_p, self._lambda2, self._lambda_max2,
            self._sigma0, self._sigma, refresh, self._p_diag, self._bounds4_const, self._alpha4_flat, self._beta4_flat,
            self.tau_max, T.h, self._Jw, self._bw, self._k_A, self._qdd_p, self._P, self._c,
            self._lb, self._ub, self._lo, self._hi,
        )
        self._sigma_age += 1
        if refresh:
            self._sigma, self._sigma_age, self._sigma_rows = sigma, 0, rows_key
        self._m = m
        if self._clamp and m:  # the kernel's λ² (for clamped_posture)
            lam2 = self._lambda2
            if self._sigma0 > 0.0 and sigma < self._sigma0:
                lam2 += self._lambda_max2 * (1.0 - (sigma / self._sigma0) ** 2)
            self._lam2_used = lam2
        return commanded, "" if ok else "hand Jacobian system not positive definite"

    def _assemble_numpy(self, q, v, hand_targets) -> tuple[dict[str, np.ndarray], str]:
        """The QP data (P, c, lb, ub, lo, hi into the preallocated arrays) with numpy."""
        T = self.terms
        h = T.h
        # --- hand task rows: J̃ = W½ J, b̃ = W½ (ẍ_des − J̇q̇) -------------------------------------
        Jw, bw, sw = self._Jw, self._bw, self._sw
        m = 0
        commanded: dict[str, np.ndarray] = {}
        for name, i, target, a in self.hand_commands(hand_targets):  # hands (≤ 2), not joints
            commanded[name] = a
            k = a.shape[0]
            if k == 3 and target._uniform_weight:  # common case: 3 rows, one scalar weight
                scale = self._sqrt_w_lin * target._sqrt_weight[0]
                np.multiply(T.J_linear[i], scale, out=self._Jw_rows[m])
                b = self._bw_rows[m]
                np.subtract(a, T.Jdqd_linear[i], out=b)
                b *= scale
                m += 3
                continue
            w = sw[m : m + k]
            np.multiply(self._sqrt_w_lin, target._sqrt_weight, out=w[:3])
            if k == 6:
                w[3:] = self._sqrt_w_ang * target._sqrt_angular_weight
            np.multiply(w[:, None], T.J[i, :k], out=Jw[m : m + k])
            b = bw[m : m + k]
            np.subtract(a, T.Jdqd[i, :k], out=b)
            b *= w
            m += k
        J_, b_ = Jw[:m], bw[:m]
        self._m = m
        # --- cost: P = J̃ᵀJ̃ + w_p N + εI, c = −(J̃ᵀ b̃ + w_p N q̈_p), N = I − J̃ᵀ X, X = (J̃J̃ᵀ+λ²I)⁻¹J̃
        P, c, w_p = self._P, self._c, self._w_p
        qdd_p = self._qdd_p
        np.subtract(self.posture_reference(q, hand_targets), q, out=qdd_p)
        qdd_p *= self._kp
        qdd_p -= self._kd * v
        if m:
            A = J_ @ J_.T
            lambda2 = self._lambda2
            if self._sigma0 > 0:
                # near a singularity (σ_min of J̃ below σ₀) widen λ: the posture then takes over
                # the singular directions and damps the self-motion a stretched arm would otherwise
                # get from huge task accelerations (damped least squares). Far from it (σ > 2σ₀)
                # σ_min is refreshed every 10 steps only: it cannot halve within 10 ms.
                self._sigma_age += 1
                rows_key = (m, tuple(hand_targets))
                if self._sigma < 2.0 * self._sigma0 or self._sigma_age >= 10 or rows_key != self._sigma_rows:
                    self._sigma = math.sqrt(max(self._dsyevd(A, compute_v=0)[0][0], 0.0))
                    self._sigma_age, self._sigma_rows = 0, rows_key
                sigma = self._sigma
                if sigma < self._sigma0:
                    lambda2 += self._lambda_max2 * (1.0 - (sigma / self._sigma0) ** 2)
            A.flat[:: m + 1] += lambda2
            self._lam2_used = lambda2
            _, X, info = self._dposv(A, J_)
            if info != 0:
                return commanded, f"hand Jacobian system not positive definite (info {info})"
            if w_p != 1.0:
                X *= w_p  # X ← w_p (J̃J̃ᵀ+λ²I)⁻¹J̃
            np.matmul(J_.T, J_ - X, out=P)
            Xq = X @ qdd_p
            Xq -= b_
            np.matmul(J_.T, Xq, out=c)  # c = J̃ᵀ(w_p X q̈_p − b̃) − w_p q̈_p
            if w_p == 1.0:
                c -= qdd_p
            else:
                c -= w_p * qdd_p
        else:
            P[:] = 0.0
            np.multiply(-w_p, qdd_p, out=c)
        P.flat[:: self.nv + 1] += self._p_diag
        # --- bounds ------------------------------------------------------------------------------
        lb, ub, lo, hi = self._lb, self._ub, self._lo, self._hi
        self._acceleration_bounds(q, v, lb, ub)
        np.subtract(self._neg_tau_max, h, out=lo)
        np.subtract(self.tau_max, h, out=hi)
        return commanded, ""

    def _fallback(self, q, v, reason, commanded, timings, t0, t3, violation=float("nan"), accel_violation=float("nan")) -> StepResult:
        """Safe command: gravity compensation plus joint damping, plus a spring back inside for a
        joint past a position limit (full torque at 0.1 rad past it), clipped to ±tau_max. Where
        gravity alone needs more than a joint's limit this cannot hold the robot: the reason says so
        (the robot's brakes or end stops must hold it)."""
        T = self.terms
        g = pin.computeGeneralizedGravity(self.robot.model, T.data, q)
        tau = g - self.fallback_damping * v
        if self._limited.size:
            qj = q[self._limited]
            past = qj - np.clip(qj, self.q_min[self._limited], self.q_max[self._limited])  # [rad] beyond a limit
            tau[self._limited] -= self.tau_max[self._limited] * past / 0.1
        short = np.flatnonzero(np.abs(g) > self.tau_max)
        if short.size:
            j = int(short[np.argmax(np.abs(g[short]) - self.tau_max[short])])
            reason += (
                f"; the safe command cannot hold {self.robot.model.names[_joint_of_v(self.robot.model, j)]} "
                f"against gravity (needs {abs(g[j]):.0f} N·m, limit {self.tau_max[j]:g} N·m)"
            )
        tau = np.clip(tau, -self.tau_max, self.tau_max)
        qdd = np.linalg.solve(T.M, tau - T.h)
        self._tau_prev = tau.copy()
        t4 = time.perf_counter()
        timings["checks"] = t4 - t3
        timings["total"] = t4 - t0
        return StepResult(tau, qdd, "fallback", reason, 0.0, violation, accel_violation, commanded, timings)


def clamped_posture_numpy(Jw, bw, qdd_p, scale, pin, w_p, p_diag, lambda2, lambda_max2, sigma0, P, c) -> None:
    """P = J̃ᵀJ̃ + w_p N_f + εI (p_diag = w_p + ε), c = −J̃ᵀb̃ − w_p N_f q̈_p' into ``P``, ``c``, with
    N_f = I − J̃_fᵀ(J̃_fJ̃_fᵀ + λ²I)⁻¹J̃_f, J̃_f = J̃ (m, nv) with column j times ``scale[j]`` (1 free,
    0 pinned) and q̈_p' = scale q̈_p + pin (``pin``: the pinned share of each joint's bound)
    (:func:`._kernels.clamped_posture` is the compiled path)."""
    Jf = Jw * scale
    p = scale * qdd_p + pin
    G = Jf @ Jf.T
    lam2 = lambda2
    if sigma0 > 0.0:  # damped least squares on J̃_f's own σ_min (as the assembly does on J̃'s)
        sigma = math.sqrt(max(np.linalg.eigvalsh(G)[0], 0.0))
        if sigma < sigma0:
            lam2 += lambda_max2 * (1.0 - (sigma / sigma0) ** 2)
    G.flat[:: G.shape[0] + 1] += lam2
    L = np.linalg.cholesky(G)
    Y = np.linalg.solve(L, Jf)  # J̃_fᵀG⁻¹J̃_f = YᵀY
    np.matmul(Jw.T, Jw, out=P)
    P -= w_p * (Y.T @ Y)
    P.flat[:: P.shape[0] + 1] += p_diag
    np.matmul(Y.T, w_p * (Y @ p), out=c)
    c -= Jw.T @ bw
    c -= w_p * p


def _joint_of_v(model: pin.Model, iv: int) -> int:
    """The joint id whose velocity block holds index ``iv``."""
    for j in range(1, model.njoints):
        if model.joints[j].idx_v <= iv < model.joints[j].idx_v + model.joints[j].nv:
            return j
    return 0
