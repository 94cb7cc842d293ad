"""The simulated world: a robot and the objects it handles in one Pinocchio model.

``World(robot, objects)`` appends every object's sub-model to the robot's model
(``pinocchio.appendModel``; the robot first, so its configuration and velocity are the leading
``robot.model.nq`` / ``robot.model.nv`` entries of the world's ``q`` and ``v``), and steps it at
``control_dt`` with semi-implicit (symplectic) Euler::

    v_{k+1} = v_k + control_dt * a(q_k, v_k, τ_k)
    q_{k+1} = q_k ⊕ control_dt * v_{k+1}          (pinocchio.integrate)

where ``a`` comes from ``pinocchio.aba`` when no constraint is active and from
``pinocchio.constraintDynamics`` (rigid constraint models with a Baumgarte corrector) otherwise.

Constraints:

* a *grasp* between a hand's gripper frame (the robot's hand frame times its tool offset) and the point
  of an object's handle where the gripper is when the grasp engages: ``CONTACT_3D`` ("point": the hand
  may turn about the handle) or ``CONTACT_6D`` ("weld"). A grasp engages only when the gripper is within
  ``grasp_distance`` of the handle and moves slower than ``grasp_speed`` relative to it;
* the *support* of a :class:`~teleassist.sim.objects.BimanualBox` (a 6-D weld to the world while fewer
  than two hands hold it; see the objects module).

Forces: ``constraint_force[h]`` / ``constraint_torque[h]`` are the force [N] and torque [N·m] (about the
gripper point) that the grasped object exerts on hand ``h``, in the world frame: what a wrist
force/torque sensor would read, gravity of the hand aside. They are computed by the step that led to
the current state.

Passive torques on the robot's joints (settings): viscous ``-joint_damping * v`` [N·m·s/rad] and a
regularized Coulomb friction ``-joint_friction * tanh(v / friction_velocity)`` [N·m]. Valve friction
(viscous, Coulomb with stiction) is solved inside the step from the constrained dynamics: the friction
torque is the one that would stop the wheel within the step, clipped to the static limit while at rest
and to the dynamic limit while moving, so a torque below the static limit does not move it. The
dynamics are affine in the torque, so this costs one extra dynamics solve per valve that is held and
at rest or stopping (none while it slides, none for a free valve).

Joint stops (``joint_stops=True``, the default), as a real robot's mechanical end stops: a one-dof
robot joint that would pass its position limit within a step is stopped on it (its velocity into
the stop is removed: an inelastic impact), and ``stop_ticks[joint]`` counts the steps at which a
stop acted. Limits of the model: no collisions; an explicit step, so a run whose velocities blow up (e.g. an unactuated arm spinning
at hundreds of rad/s) raises :class:`SimulationDiverged` instead of integrating NaN. Frame indices of
``World.model`` differ from ``robot.model``'s (``appendModel`` re-orders frames): look frames up by
name; each hand's gripper point is the frame ``"<hand>/gripper"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import pinocchio as pin

from ..errors import InputError, TeleassistError
from . import _kernels
from .objects import BimanualBox, SimObject, Valve

__all__ = ["World", "Observation", "ObjectState", "SimulationDiverged", "RobotFell", "GraspRecord"]


class SimulationDiverged(TeleassistError, RuntimeError):
    """The simulated state became non-finite (never integrated further)."""


class RobotFell(SimulationDiverged):
    """A robot standing on its feet fell (its base tilted or dropped past the world's bounds): the
    run ends there, as when the state diverges (a fallen robot's simulation is not a result)."""


@dataclass(frozen=True)
class ObjectState:
    """State of one object at an observation.

    Valve: ``angle`` [rad], ``velocity`` [rad/s]. Box: ``position`` (3,) [m], ``rotation`` (3, 3),
    ``quaternion`` (4,) (x, y, z, w), ``linear_velocity`` (3,) [m/s] in the world frame,
    ``supported`` (resting on its support). Unused fields are ``None``.
    """

    kind: str
    angle: float | None = None
    velocity: float | None = None
    position: np.ndarray | None = None
    rotation: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    linear_velocity: np.ndarray | None = None
    supported: bool | None = None


@dataclass(frozen=True)
class Observation:
    """What the sensors (and the operator, through the cameras) see at time ``t`` [s].

    Arrays are copies. ``q`` (nq,), ``v`` (nv,) are the robot's (the leading slices of the world's).
    Per hand, in ``hand_names`` order, world frame: ``hand_pos`` (H, 3) [m] of the gripper point,
    ``hand_rot`` (H, 3, 3), ``hand_vel`` (H, 3) [m/s] linear velocity of the gripper point,
    ``constraint_force`` (H, 3) [N] and ``constraint_torque`` (H, 3) [N·m] exerted by the object on the
    hand (zero when free), ``grasped`` the handle each hand holds (``None`` when free), ``grasp_error``
    (H,) [m] distance between the gripper point and its anchor on the object (NaN when free).
    ``objects`` maps object names to :class:`ObjectState`; ``handles`` maps handle names
    (``"valve/handle"``) to their world pose (position (3,), rotation (3, 3)).
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    hand_names: tuple[str, ...]
    hand_pos: np.ndarray
    hand_rot: np.ndarray
    hand_vel: np.ndarray
    constraint_force: np.ndarray
    constraint_torque: np.ndarray
    grasped: dict[str, str | None]
    grasp_error: np.ndarray
    objects: dict[str, ObjectState]
    handles: dict[str, tuple[np.ndarray, np.ndarray]]

    def hand_index(self, hand: str) -> int:
        try:
            return self.hand_names.index(hand)
        except ValueError:
            raise InputError(f"hand: expected one of {self.hand_names}, got {hand!r}") from None


for _cls in (ObjectState, Observation):  # what _record relies on
    assert not hasattr(_cls, "__post_init__") and "__slots__" not in vars(_cls), _cls
_VALVE_STATE = {f: None for f in ObjectState.__dataclass_fields__} | {"kind": "valve"}


@dataclass
class GraspRecord:
    """An active grasp: which hand holds which handle, with what constraint."""

    hand: str
    handle: str
    kind: str  # "point" | "weld"
    constraint: pin.RigidConstraintModel = field(repr=False)


@dataclass
class _ObjectSlot:
    obj: SimObject
    joint_id: int
    idx_q: int
    idx_v: int
    nq: int
    nv: int
    body_frame: int
    handle_frames: dict[str, int]  # full handle name -> frame id
    handle_kinds: dict[str, str]
    inv_inertia: float = 0.0  # valve: 1 / M_vv when not part of any constraint [1/(kg·m²)]
    supported: bool = False
    support: pin.RigidConstraintModel | None = None


#: joints whose configuration space is R (pinocchio's VectorSpaceOperationTpl<1>): integrate is q + v
_F64 = np.dtype(np.float64)
_VECTOR_SPACE_JOINTS = frozenset(("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelPX", "JointModelPY", "JointModelPZ"))


def _record(cls, fields: dict):
    """``cls(**fields)`` for the frozen dataclasses below, which have neither ``__post_init__`` nor
    ``__slots__``: their generated ``__init__`` only stores every field in the instance ``__dict__``
    (one ``object.__setattr__`` each); ``fields`` must name every field. Half the cost, the same object."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


def _any(b: np.ndarray) -> bool:
    """``b.any()`` for a 1-D bool array: Python's ``any`` of its list (the same truth values; a ufunc
    reduction costs ~1–2 µs of set-up for the ~20 entries here, the list ~0.3 µs)."""
    return any(b.tolist())


def _finite(x: np.ndarray) -> bool:
    """``np.isfinite(x).all()`` for a 1-D float array, as ``all`` of the element tests' list (see :func:`_any`)."""
    return all(np.isfinite(x).tolist())


def _as_per_joint(value, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InputError(f"{name}: expected a finite number >= 0 or an array of {n} such numbers, got {value!r}")
    return arr


class World:
    """A robot and objects in one Pinocchio model, stepped at ``control_dt`` [s].

    Parameters
    ----------
    robot : teleassist.robot.Robot
        Needs ``name``, ``model`` (fixed base), ``hands`` (``Hand(name, frame, frame_id, tool)``) and
        ``q_default``.
    objects : sequence of :class:`~teleassist.sim.objects.Valve` / ``BimanualBox`` (unique names).
    control_dt : step [s].
    joint_damping : viscous damping of the robot joints [N·m·s/rad], scalar or (nv_robot,).
    joint_friction : Coulomb friction of the robot joints [N·m], scalar or (nv_robot,).
    friction_velocity : regularization velocity of the robot's Coulomb friction [rad/s].
    baumgarte : (Kp [1/s²], Kd [1/s]) of the constraints' drift correction.
    grasp_distance : [m] largest gripper-to-handle distance at which a grasp engages.
    grasp_speed : [m/s] largest gripper speed relative to the handle at which a grasp engages.
    q0 : initial robot configuration (default ``robot.q_default``).
    """

    def __init__(
        self,
        robot,
        objects: Sequence[SimObject] = (),
        *,
        control_dt: float = 1e-3,
        joint_damping=0.0,
        joint_friction=0.0,
        friction_velocity: float = 0.01,
        baumgarte: tuple[float, float] = (400.0, 40.0),
        grasp_distance: float = 0.03,
        grasp_speed: float = 0.1,
        proximal_mu: float = 0.0,
        q0: np.ndarray | None = None,
        joint_stops: bool = True,
    ) -> None:
        self.robot = robot
        try:
            dt = float(control_dt)
        except (TypeError, ValueError):
            raise InputError(f"control_dt: expected a time step [s], got {control_dt!r}") from None
        if not (math.isfinite(dt) and 0.0 < dt <= 0.05):
            raise InputError(f"control_dt: expected 0 < control_dt <= 0.05 s, got {control_dt!r}")
        self.control_dt = dt
        rmodel: pin.Model = robot.model
        self.nq_robot, self.nv_robot = rmodel.nq, rmodel.nv
        self.joint_damping = _as_per_joint(joint_damping, self.nv_robot, "joint_damping")
        self.joint_friction = _as_per_joint(joint_friction, self.nv_robot, "joint_friction")
        if not (math.isfinite(friction_velocity) and friction_velocity > 0):
            raise InputError(f"friction_velocity: expected > 0 rad/s, got {friction_velocity!r}")
        self.friction_velocity = float(friction_velocity)
        self._has_damping = bool(np.any(self.joint_damping > 0))
        self._has_friction = bool(np.any(self.joint_friction > 0))
        try:
            kp, kd = (float(x) for x in baumgarte)
        except (TypeError, ValueError):
            raise InputError(f"baumgarte: expected (Kp, Kd), got {baumgarte!r}") from None
        if not (math.isfinite(kp) and math.isfinite(kd) and kp >= 0 and kd >= 0):
            raise InputError(f"baumgarte: expected finite (Kp >= 0, Kd >= 0), got {baumgarte!r}")
        self.baumgarte = (kp, kd)
        self.grasp_distance = float(grasp_distance)
        self.grasp_speed = float(grasp_speed)
        if not (self.grasp_distance > 0 and self.grasp_speed > 0):
            raise InputError(f"grasp_distance, grasp_speed: expected > 0, got {grasp_distance!r}, {grasp_speed!r}")

        objects = tuple(objects)
        names = [o.name for o in objects]
        for o in objects:
            if not isinstance(o, SimObject):
                raise InputError(f"objects: expected Valve/BimanualBox instances, got {type(o).__name__}")
        if len(set(names)) != len(names):
            raise InputError(f"objects: names must be unique, got {names}")
        self.objects = objects

        # one model: the robot first, then every object hung from the world frame
        model = pin.Model(rmodel)
        geom = pin.GeometryModel()
        for o in objects:
            om, og = o.build()
            model, geom = pin.appendModel(model, om, geom, og, 0, pin.SE3.Identity())
        for j in range(1, rmodel.njoints):  # the robot's joints keep their indices
            assert model.names[j] == rmodel.names[j] and model.joints[j].idx_v == rmodel.joints[j].idx_v
        if objects:
            # appendModel (pin 4.1) drops the per-dof armature (rotor inertia × gear ratio²), friction
            # and damping of the first model: put the robot's back, or the simulated arm would be
            # lighter than the one the controller models (seen: hand accelerations off by ~10 m/s²).
            nv = self.nv_robot
            for attr in ("armature", "friction", "damping", "rotorInertia", "rotorGearRatio"):
                if hasattr(rmodel, attr) and hasattr(model, attr):
                    arr = np.array(getattr(model, attr), dtype=float).reshape(-1)
                    src = np.asarray(getattr(rmodel, attr), dtype=float).reshape(-1)
                    if arr.shape[0] >= nv and src.shape[0] == nv:
                        arr[:nv] = src
                        setattr(model, attr, arr)

        self.hand_names = tuple(h.name for h in robot.hands)
        self._grip_frames: list[int] = []
        for h in robot.hands:
            fid = model.getFrameId(h.frame)
            if fid >= model.nframes:
                raise InputError(f"robot.hands: frame {h.frame!r} of hand {h.name!r} is not in the model")
            frame = model.frames[fid]
            tool = h.tool if h.tool is not None else pin.SE3.Identity()
            self._grip_frames.append(
                model.addFrame(pin.Frame(f"{h.name}/gripper", frame.parentJoint, fid, frame.placement * tool, pin.FrameType.OP_FRAME))
            )
        self.model = model
        self.geometry_model = geom  # the objects' shapes (parent joints in self.model)
        self.data = model.createData()

        self._slots: dict[str, _ObjectSlot] = {}
        self._handles: dict[str, tuple[str, int]] = {}  # full handle name -> (object name, frame id)
        for o in objects:
            jid = model.getJointId(f"{o.name}/joint")
            jm = model.joints[jid]
            body_name = f"{o.name}/wheel" if isinstance(o, Valve) else f"{o.name}/body"
            slot = _ObjectSlot(
                o, jid, jm.idx_q, jm.idx_v, jm.nq, jm.nv, model.getFrameId(body_name),
                {f"{o.name}/{h.name}": model.getFrameId(f"{o.name}/{h.name}") for h in o.handles},
                {f"{o.name}/{h.name}": h.constraint for h in o.handles},
            )
            if isinstance(o, Valve):
                ow = model.inertias[jid]
                lever = ow.lever
                slot.inv_inertia = 1.0 / (ow.inertia[2, 2] + ow.mass * (lever[0] ** 2 + lever[1] ** 2))
            if isinstance(o, BimanualBox):
                slot.support = self._make_constraint(pin.ContactType.CONTACT_6D, jid, pin.SE3.Identity(), 0, o.pose)
            self._slots[o.name] = slot
            for hname, fid in slot.handle_frames.items():
                self._handles[hname] = (o.name, fid)

        # mechanical end stops at the position limits of the robot's one-dof joints
        stops = [
            (rmodel.names[j], rmodel.joints[j].idx_q, rmodel.joints[j].idx_v)
            for j in range(1, rmodel.njoints)
            if rmodel.joints[j].nq == 1 and rmodel.joints[j].nv == 1
            and math.isfinite(rmodel.lowerPositionLimit[rmodel.joints[j].idx_q])
            and math.isfinite(rmodel.upperPositionLimit[rmodel.joints[j].idx_q])
        ] if joint_stops else []
        self._stop_names = tuple(n for n, _, _ in stops)
        self._stop_iq = np.array([iq for _, iq, _ in stops], dtype=int)
        self._stop_iv = np.array([iv for _, _, iv in stops], dtype=int)
        self._stop_lo = rmodel.lowerPositionLimit[self._stop_iq].copy()
        self._stop_hi = rmodel.upperPositionLimit[self._stop_iq].copy()
        self.stop_ticks: dict[str, int] = {}

        self.prox = pin.ProximalSettings(1e-12, float(proximal_mu), 1 if proximal_mu == 0 else 20)
        self._step_caches()
        if q0 is None:
            q0 = robot.q_default
        self._q0_robot = self._check_vector(q0, self.nq_robot, "q0")
        self.reset()
        self._warm_up_kernels()

    def _warm_up_kernels(self) -> None:
        """Call each compiled kernel of :meth:`step` once, at construction, with arguments of the
        very numba types the step hands it, so that a run's first step compiles nothing (or, with
        the numba cache on disk, loads nothing): with no cache, the first step of a fresh process
        took ~2.9 s compiling ``generalized_forces`` and ``advance_velocity`` (with the QP's
        torque-rate kernel; valve_turn shared, talos_upper). Nothing of the world is changed: the
        world's own arrays are only read (as the step reads them), the written ones are scratch
        arrays of the step's kind (fresh C-contiguous float64, as the step's ``np.empty``, the
        controller's τ and the solver's ``a.copy()`` are). tests/test_fast_paths.py checks that a
        trial's steps and ticks then add no signature to any kernel."""
        if not self._compiled:
            return
        nv, nq = self._nv, self.model.nq
        _kernels.generalized_forces(np.zeros(self.nv_robot), self.v, self.joint_damping, self._has_damping, self._valve_v,
                                    self._valve_damping, np.empty(nv))
        add_q = self._vector_space
        q_next = np.empty(nq) if add_q else self._no_q
        _kernels.advance_velocity(self.v, np.zeros(nv), self.control_dt, self._stopped, 0, self.q, self._stop_iq, self._stop_iv,
                                  self._stop_lo, self._stop_hi, np.empty(nv), np.empty(nv), q_next, add_q)

    def _step_caches(self) -> None:
        """What step/observe look up at every tick, found once (the model and the data are never
        replaced): the valves' slots, live views of the gripper and handle placements in
        ``data.oMf`` (numpy views of pinocchio's memory, refreshed by every ``updateFramePlacements``),
        contiguous index ranges of the end stops as slices."""
        self._nv = self.model.nv
        self._tau_shape = (self.nv_robot,)
        self._valve_slots = tuple(s for s in self._slots.values() if isinstance(s.obj, Valve))
        self._has_supports = any(s.support is not None for s in self._slots.values())
        oMf = self.data.oMf
        self._grip_views = tuple((oMf[f].translation, oMf[f].rotation) for f in self._grip_frames)
        self._handle_views = tuple((name, oMf[fid].translation, oMf[fid].rotation) for name, (_, fid) in self._handles.items())
        self._object_slots = tuple((name, s, isinstance(s.obj, Valve)) for name, s in self._slots.items())
        self._nan_hands = np.full(len(self.hand_names), np.nan)
        # the step's elementwise arithmetic in compiled kernels (sim/_kernels.py): the valves' dofs and
        # damping as arrays, a buffer for the dofs held by stiction
        self._compiled = _kernels.HAVE_NUMBA
        self._valve_v = np.array([s.idx_v for s in self._valve_slots], dtype=np.int64)
        self._valve_damping = np.array([float(s.obj.damping) for s in self._valve_slots])
        self._stopped = np.zeros(len(self._valve_slots), dtype=np.int64)
        self._no_q = np.empty(0)
        # every joint a revolute or prismatic one about a fixed axis: their configuration space is a
        # vector space, on which pinocchio.integrate(q, dq) is q + dq (one IEEE addition per entry;
        # pinocchio's VectorSpaceOperation), so the kernel adds them itself
        model = self.model
        self._vector_space = model.nq == model.nv and all(
            model.joints[j].shortname() in _VECTOR_SPACE_JOINTS for j in range(1, model.njoints))

        def as_index(idx: np.ndarray):
            n = idx.size
            if n and np.array_equal(idx, np.arange(idx[0], idx[0] + n)):
                return slice(int(idx[0]), int(idx[0]) + n)  # the same elements, a view instead of a copy
            return idx

        self._stop_q, self._stop_v = as_index(self._stop_iq), as_index(self._stop_iv)

    # ------------------------------------------------------------------------------------------------
    # state

    def reset(self, q: np.ndarray | None = None, v: np.ndarray | None = None) -> None:
        """Back to t = 0: robot at ``q`` (default the initial one) with velocity ``v`` (default 0),
        objects at their initial state, no grasp, boxes on their supports."""
        qr = self._q0_robot if q is None else self._check_vector(q, self.nq_robot, "q")
        vr = np.zeros(self.nv_robot) if v is None else self._check_vector(v, self.nv_robot, "v")
        self.q = pin.neutral(self.model)
        self.q[: self.nq_robot] = qr
        self.v = np.zeros(self.model.nv)
        self.v[: self.nv_robot] = vr
        for slot in self._slots.values():
            self.q[slot.idx_q : slot.idx_q + slot.nq] = slot.obj.q0()
            slot.supported = slot.support is not None
        self.t = 0.0
        self.step_count = 0
        self.stop_ticks = {}
        self.tau = np.zeros(self.model.nv)  # generalized forces of the last step, passive ones included
        self._grasps: dict[str, GraspRecord] = {}
        self.last_grasp_refusal: str | None = None
        self._forces = np.zeros((len(self.hand_names), 6))
        self._rebuild_constraints()
        self._kinematics()

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    def object_slices(self, name: str) -> tuple[slice, slice]:
        """(q slice, v slice) of object ``name`` in the world's ``q`` and ``v``."""
        slot = self._slot(name)
        return slice(slot.idx_q, slot.idx_q + slot.nq), slice(slot.idx_v, slot.idx_v + slot.nv)

    @property
    def handle_names(self) -> tuple[str, ...]:
        return tuple(self._handles)

    @property
    def grasps(self) -> dict[str, str]:
        """hand name -> handle name of the active grasps."""
        return {h: g.handle for h, g in self._grasps.items()}

    def _slot(self, name: str) -> _ObjectSlot:
        try:
            return self._slots[name]
        except KeyError:
            raise InputError(f"object: expected one of {sorted(self._slots)}, got {name!r}") from None

    @staticmethod
    def _check_vector(x, n: int, name: str) -> np.ndarray:
        try:
            arr = np.array(x, dtype=float).ravel()
        except (TypeError, ValueError):
            raise InputError(f"{name}: expected {n} numbers, got {type(x).__name__}") from None
        if arr.shape != (n,):
            raise InputError(f"{name}: expected shape ({n},), got {np.shape(x)}")
        if not _finite(arr):
            raise InputError(f"{name}: contains NaN or inf at index {int(np.flatnonzero(~np.isfinite(arr))[0])}")
        return arr

    def _hand_index(self, hand: str) -> int:
        try:
            return self.hand_names.index(hand)
        except ValueError:
            raise InputError(f"hand: expected one of {self.hand_names}, got {hand!r}") from None

    def _kinematics(self) -> None:
        pin.forwardKinematics(self.model, self.data, self.q, self.v)
        pin.updateFramePlacements(self.model, self.data)

    # ------------------------------------------------------------------------------------------------
    # constraints

    def _make_constraint(self, kind, joint1: int, placement1: pin.SE3, joint2: int, placement2: pin.SE3):
        cm = pin.RigidConstraintModel(kind, self.model, joint1, placement1, joint2, placement2, pin.ReferenceFrame.LOCAL)
        bp = cm.m_baumgarte_parameters  # a copy; set it back
        bp.Kp, bp.Kd = self.baumgarte
        cm.setBaumgarteCorrectorParameters(bp)
        return cm

    def _rebuild_constraints(self) -> None:
        self._cms = pin.StdVec_RigidConstraintModel()
        self._constraint_hand: list[int | None] = []
        for h, g in self._grasps.items():
            self._cms.append(g.constraint)
            self._constraint_hand.append(self.hand_names.index(h))
        for slot in self._slots.values():
            if slot.support is not None and slot.supported:
                self._cms.append(slot.support)
                self._constraint_hand.append(None)
        self._cds = pin.StdVec_RigidConstraintData()
        self._force_rows: list[tuple[int, int, int]] = []  # (hand, first row of λ, size)
        k = 0
        for cm, hand in zip(self._cms, self._constraint_hand):
            self._cds.append(cm.createData())
            n = 3 if cm.type == pin.ContactType.CONTACT_3D else 6
            if hand is not None:
                self._force_rows.append((hand, k, n))
            k += n
        if len(self._cms):
            pin.initConstraintDynamics(self.model, self.data, self._cms, self._cds)
        # observe's grasp errors: (hand index, live data.oMi[joint2], joint2_placement.translation) per grasp
        oMi = self.data.oMi
        self._grasp_anchors = tuple(
            (self.hand_names.index(h), oMi[g.constraint.joint2_id], g.constraint.joint2_placement.translation.copy())
            for h, g in self._grasps.items()
        )
        # valves whose joint is part of a constraint (friction then needs the constrained response)
        held_joints = set()
        for g in self._grasps.values():
            held_joints.add(g.constraint.joint2_id)
        self._valve_coupled = {
            name: (slot.joint_id in held_joints) for name, slot in self._slots.items() if isinstance(slot.obj, Valve)
        }

    def grasp(self, hand: str, handle: str | None = None, kind: str | None = None) -> bool:
        """Close ``hand`` on ``handle`` (full name ``"valve/handle"``, or an object's name when it has
        one handle, or ``None`` for the nearest handle). ``kind``: ``"point"`` or ``"weld"`` (default:
        the handle's). Engages only if the gripper is within ``grasp_distance`` [m] of the handle and
        slower than ``grasp_speed`` [m/s] relative to it; returns whether it engaged, with the reason of
        a refusal in ``last_grasp_refusal``."""
        i = self._hand_index(hand)
        if kind not in (None, "point", "weld"):
            raise InputError(f"kind: expected 'point', 'weld' or None, got {kind!r}")
        self.last_grasp_refusal = None
        if hand in self._grasps:
            return self._refuse(f"hand {hand!r} already holds {self._grasps[hand].handle!r}")
        if not self._handles:
            return self._refuse("there is no handle in the world")
        p_hand = self.data.oMf[self._grip_frames[i]].translation
        if handle is None:
            free = [n for n in self._handles if n not in self.grasps.values()]
            if not free:
                return self._refuse("every handle is already held")
            handle = min(free, key=lambda n: np.linalg.norm(self.data.oMf[self._handles[n][1]].translation - p_hand))
        elif handle not in self._handles:
            if handle in self._slots and len(self._slots[handle].handle_frames) == 1:
                handle = next(iter(self._slots[handle].handle_frames))
            else:
                raise InputError(f"handle: expected one of {list(self._handles)}, got {handle!r}")
        if handle in self.grasps.values():
            return self._refuse(f"handle {handle!r} is already held")
        obj_name, hfid = self._handles[handle]
        slot = self._slots[obj_name]
        distance = float(np.linalg.norm(self.data.oMf[hfid].translation - p_hand))
        if distance > self.grasp_distance:
            return self._refuse(f"hand {hand!r} is {distance:.3f} m from {handle!r} (> grasp_distance {self.grasp_distance} m)")
        v_hand = pin.getFrameVelocity(self.model, self.data, self._grip_frames[i], pin.LOCAL_WORLD_ALIGNED).linear
        v_handle = pin.getFrameVelocity(self.model, self.data, hfid, pin.LOCAL_WORLD_ALIGNED).linear
        speed = float(np.linalg.norm(v_hand - v_handle))
        if speed > self.grasp_speed:
            return self._refuse(f"hand {hand!r} moves at {speed:.3f} m/s relative to {handle!r} (> grasp_speed {self.grasp_speed} m/s)")
        kind = kind or slot.handle_kinds[handle]
        gframe = self.model.frames[self._grip_frames[i]]
        # anchor the gripper where it is on the object: no jump, no impulse at engagement
        oMg = self.data.oMf[self._grip_frames[i]]
        anchor = self.data.oMi[slot.joint_id].actInv(oMg)
        ctype = pin.ContactType.CONTACT_3D if kind == "point" else pin.ContactType.CONTACT_6D
        cm = self._make_constraint(ctype, gframe.parentJoint, gframe.placement, slot.joint_id, anchor)
        self._grasps[hand] = GraspRecord(hand, handle, kind, cm)
        self._update_supports()
        self._rebuild_constraints()
        return True

    def _refuse(self, reason: str) -> bool:
        self.last_grasp_refusal = reason
        return False

    def release(self, hand: str) -> bool:
        """Open ``hand``; returns whether it held something."""
        self._hand_index(hand)
        if hand not in self._grasps:
            return False
        del self._grasps[hand]
        self._forces[self.hand_names.index(hand)] = 0.0
        self._update_supports()
        self._rebuild_constraints()
        return True

    def _update_supports(self) -> bool:
        """Engage/disengage boxes' supports; returns whether anything changed."""
        changed = False
        held = {}
        for g in self._grasps.values():
            obj = self._handles[g.handle][0]
            held[obj] = held.get(obj, 0) + 1
        for name, slot in self._slots.items():
            if slot.support is None:
                continue
            box: BimanualBox = slot.obj  # type: ignore[assignment]
            if slot.supported and held.get(name, 0) >= 2:
                slot.supported, changed = False, True
            elif not slot.supported and held.get(name, 0) < 2:
                pose = self.data.oMi[slot.joint_id]
                offset = box.pose.actInv(pose)
                near = np.linalg.norm(offset.translation) <= box.support_tolerance
                if near and np.linalg.norm(pin.log3(offset.rotation)) <= box.support_angle_tolerance:
                    slot.supported, changed = True, True
                    self.v[slot.idx_v : slot.idx_v + slot.nv] = 0.0
        return changed

    # ------------------------------------------------------------------------------------------------
    # stepping

    def _solve(self, tau: np.ndarray, again: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(acceleration, constraint forces λ) of the world at (q, v) under ``tau``. ``again``: the
        world's q, v and constraints are those of the last solve, only the torque differs (the valve
        friction's probe): then only the last stage of ``constraintDynamics`` is repeated on its
        factorisation (same numbers, same operations, see :meth:`_resolve`)."""
        if len(self._cms):
            if again and self.prox.mu == 0.0:
                return self._resolve(tau)
            a = pin.constraintDynamics(self.model, self.data, self.q, self.v, tau, self._cms, self._cds, self.prox)
            return a.copy(), self.data.lambda_c.copy()
        return pin.aba(self.model, self.data, self.q, self.v, tau).copy(), np.zeros(0)

    def _resolve(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``constraintDynamics(q, v, tau)`` at the (q, v, constraints) of the last call, without
        redoing its kinematics, mass matrix and Cholesky factorisation: its final solve (pinocchio 4.1,
        ``constrained-dynamics.hxx``, proximal μ = 0: one iteration, λ_prox = 0) on the kept
        factorisation, rhs = [primal_rhs_contact + 0·μ; τ − nle], a = x[nc:], λ = −x[:nc] — bit for
        bit what the full call returns (checked on whole trials, see tests/test_sim_world.py)."""
        d = self.data
        chol = d.constraint_chol
        nc = chol.constraintDim()
        rhs = np.empty(nc + self.model.nv)
        rhs[:nc] = d.primal_rhs_contact[:nc] + 0.0
        rhs[nc:] = tau - d.nle
        x = np.asarray(chol.solve(rhs)).reshape(-1)
        return x[nc:].copy(), -x[:nc]

    def step(self, tau: np.ndarray, object_tau: Mapping[str, np.ndarray] | None = None) -> None:
        """Advance by ``control_dt`` with robot joint torques ``tau`` (nv_robot,) [N·m].

        ``object_tau`` optionally maps object names to generalized forces on their joints (a
        disturbance or a test torque: (1,) [N·m] about a valve's axis, (6,) [N, N·m] on a box in its
        body frame). Raises :class:`~teleassist.errors.InputError` on a non-finite or misshapen ``tau``
        (never integrated) and :class:`SimulationDiverged` if the state became non-finite.
        """
        self._step(self._checked_tau(tau), object_tau)

    def _checked_tau(self, tau) -> np.ndarray:
        """``tau`` checked as :meth:`_check_vector` checks it; a finite float64 vector of the right
        shape (what a controller hands over) is used as it is instead of copied (the step only reads it)."""
        if type(tau) is np.ndarray and tau.dtype is _F64 and tau.shape == self._tau_shape and _finite(tau):
            return tau
        return self._check_vector(tau, self.nv_robot, "tau")

    def _step(self, tau_r: np.ndarray, object_tau: Mapping[str, np.ndarray] | None) -> None:
        """:meth:`step` with ``tau_r`` already checked (a float array of shape (nv_robot,))."""
        nvr = self.nv_robot
        v = self.v
        valves = self._valve_slots
        compiled = self._compiled
        if compiled and not (self._has_friction or object_tau):
            # the same operations as below, in one compiled call (sim/_kernels.py)
            tau_full = np.empty(self._nv)
            _kernels.generalized_forces(tau_r, v, self.joint_damping, self._has_damping, self._valve_v, self._valve_damping, tau_full)
        else:
            tau_full = np.zeros(self._nv)
            vr = v[:nvr]
            tau_full[:nvr] = tau_r
            if self._has_damping:
                tau_full[:nvr] -= self.joint_damping * vr
            if self._has_friction:
                tau_full[:nvr] -= self.joint_friction * np.tanh(vr / self.friction_velocity)
            if object_tau:
                for name, f in object_tau.items():
                    slot = self._slot(name)
                    tau_full[slot.idx_v : slot.idx_v + slot.nv] += self._check_vector(f, slot.nv, f"object_tau[{name!r}]")
            for slot in valves:
                tau_full[slot.idx_v] -= slot.obj.damping * v[slot.idx_v]

        dt = self.control_dt
        # Coulomb friction of the valves: guess "keeps sliding" (-F_dyn sign(v)) for moving wheels,
        # nothing for wheels at rest; one solve settles it unless a wheel stops or is at rest
        friction = []
        for slot in valves:
            valve = slot.obj
            iv = slot.idx_v
            vi = float(v[iv])  # the same double as v[iv]: every operation below is the same IEEE one
            at_rest = abs(vi) < valve.stick_velocity
            limit = valve.friction_static if at_rest else valve.friction_dynamic
            guess = 0.0 if at_rest else -limit * math.copysign(1.0, vi)
            tau_full[iv] += guess
            friction.append((slot, iv, vi, at_rest, limit, guess))
        a, lam = self._solve(tau_full)
        stopped: list[int] = []
        for slot, iv, vi, at_rest, limit, guess in friction:
            if limit <= 0.0:
                continue
            v_free = vi + dt * float(a[iv])
            if not at_rest and v_free * vi > 0.0:
                continue  # still sliding the same way: the guess was right
            if self._valve_coupled[slot.obj.name]:
                probe = tau_full.copy()
                probe[iv] += 1.0
                a_probe, lam_probe = self._solve(probe, again=True)
                da, dlam = a_probe - a, lam_probe - lam
            else:
                da = np.zeros_like(a)
                da[iv] = slot.inv_inertia
                dlam = np.zeros_like(lam)
            if da[iv] <= 1e-12 * slot.inv_inertia:
                continue  # the constraints lock the wheel: its own torque, friction included, moves nothing
            # the friction torque that stops the wheel within this step, limited by the friction cone
            f_stop = guess - v_free / (dt * da[iv])
            f = min(max(f_stop, -limit), limit)
            a = a + (f - guess) * da
            lam = lam + (f - guess) * dlam
            tau_full[iv] += f - guess
            if abs(f_stop) <= limit:
                stopped.append(iv)

        if compiled and type(a) is np.ndarray and a.flags.c_contiguous:
            # v + dt a, the stiction zeros, v_next dt and the end stops' test in one compiled call (the
            # same operations); the stops themselves, when one acts (rare), as below
            n = len(stopped)
            for k in range(n):  # valves (≤ 2)
                self._stopped[k] = stopped[k]
            v_next, dq = np.empty(self._nv), np.empty(self._nv)
            add_q = self._vector_space
            q_next = np.empty(self.model.nq) if add_q else self._no_q  # (an empty array: the kernel's signature)
            finite, finite_q, hits = _kernels.advance_velocity(v, a, dt, self._stopped, n, self.q, self._stop_iq, self._stop_iv,
                                                               self._stop_lo, self._stop_hi, v_next, dq, q_next, add_q)
            if hits:
                self._joint_stops(v_next)
                dq = v_next * dt
                finite = _finite(v_next)
                if add_q:
                    q_next = self.q + dq
                    finite_q = _finite(q_next)
            if not add_q:
                q_next = pin.integrate(self.model, self.q, dq)
                finite_q = _finite(q_next)
        else:
            v_next = v + dt * a
            if stopped:
                v_next[stopped] = 0.0  # held by stiction: exactly at rest, no creep from rounding
            if self._stop_iq.size:
                self._joint_stops(v_next)
            dq = v_next * dt
            finite = _finite(v_next)
            q_next = pin.integrate(self.model, self.q, dq)
            finite_q = _finite(q_next)
        if not (finite and finite_q):
            raise SimulationDiverged(f"state became non-finite at t = {self.t:.4f} s (step {self.step_count})")
        self._store_forces(lam)
        self.tau = tau_full
        self.v, self.q = v_next, q_next
        self.t = (self.step_count + 1) * dt
        self.step_count += 1
        self._kinematics()
        if self._has_supports and self._update_supports():
            self._rebuild_constraints()

    def _joint_stops(self, v_next: np.ndarray) -> None:
        """End stops: a joint that would pass a position limit in this step gets the velocity that
        lands it on the limit (never one that moves it further out); counted in ``stop_ticks``."""
        q = self.q[self._stop_q]
        v = v_next[self._stop_v]
        q_free = q + self.control_dt * v
        over, under = q_free > self._stop_hi, q_free < self._stop_lo
        if not (_any(over) or _any(under)):
            return
        v_hi = np.maximum(self._stop_hi - q, 0.0) / self.control_dt
        v_lo = np.minimum(self._stop_lo - q, 0.0) / self.control_dt
        v = np.where(over, np.minimum(v, v_hi), np.where(under, np.maximum(v, v_lo), v))
        v_next[self._stop_v] = v
        for k in np.flatnonzero(over | under):
            name = self._stop_names[k]
            self.stop_ticks[name] = self.stop_ticks.get(name, 0) + 1

    def _store_forces(self, lam: np.ndarray) -> None:
        # called before the kinematics move on: data.oMf still holds the gripper frames of the solve
        forces = self._forces
        forces.fill(0.0)
        for hand, k, n in self._force_rows:
            R = self._grip_views[hand][1]  # data.oMf[gripper].rotation; λ is in the gripper's frame (LOCAL)
            np.matmul(R, lam[k : k + 3], out=forces[hand, :3])  # R @ λ into the row: the same gemv
            if n == 6:
                np.matmul(R, lam[k + 3 : k + 6], out=forces[hand, 3:])

    # ------------------------------------------------------------------------------------------------
    # reading

    def energy(self) -> float:
        """Kinetic plus potential energy of the whole world [J] (potential: gravity, world z up)."""
        return float(
            pin.computeKineticEnergy(self.model, self.data, self.q, self.v)
            + pin.computePotentialEnergy(self.model, self.data, self.q)
        )

    def gripper_placement(self, hand: str) -> pin.SE3:
        """World pose of ``hand``'s gripper frame (hand frame times its tool offset)."""
        return pin.SE3(self.data.oMf[self._grip_frames[self._hand_index(hand)]])

    def handle_placement(self, handle: str) -> pin.SE3:
        if handle not in self._handles:
            raise InputError(f"handle: expected one of {list(self._handles)}, got {handle!r}")
        return pin.SE3(self.data.oMf[self._handles[handle][1]])

    def observe(self) -> Observation:
        """The current :class:`Observation` (copies)."""
        H = len(self.hand_names)
        model, data = self.model, self.data
        hand_pos, hand_rot, hand_vel = np.zeros((H, 3)), np.zeros((H, 3, 3)), np.zeros((H, 3))
        grasp_error = self._nan_hands.copy()  # np.full(H, nan)
        for i, fid in enumerate(self._grip_frames):
            p, R = self._grip_views[i]  # data.oMf[fid].translation, .rotation
            hand_pos[i], hand_rot[i] = p, R
            hand_vel[i] = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        for i, oMi, anchor in self._grasp_anchors:
            e = oMi.act(anchor) - hand_pos[i]  # (data.oMi[joint2] * joint2_placement).translation
            grasp_error[i] = math.sqrt(e.dot(e))  # np.linalg.norm of a 1-D float array, the same double
        q, v = self.q, self.v
        objects = {}
        for name, slot, is_valve in self._object_slots:
            if is_valve:
                objects[name] = _record(ObjectState, {**_VALVE_STATE, "angle": float(q[slot.idx_q]), "velocity": float(v[slot.idx_v])})
            else:
                M = data.oMi[slot.joint_id]
                vel = pin.getFrameVelocity(model, data, slot.body_frame, pin.LOCAL_WORLD_ALIGNED).linear
                objects[name] = ObjectState(
                    "box", position=M.translation.copy(), rotation=M.rotation.copy(),
                    quaternion=q[slot.idx_q + 3 : slot.idx_q + 7].copy(), linear_velocity=vel.copy(), supported=slot.supported,
                )
        handles = {n: (p.copy(), R.copy()) for n, p, R in self._handle_views}
        grasps = self._grasps
        return _record(Observation, {
            "t": self.t,
            "q": q[: self.nq_robot].copy(),
            "v": v[: self.nv_robot].copy(),
            "hand_names": self.hand_names,
            "hand_pos": hand_pos,
            "hand_rot": hand_rot,
            "hand_vel": hand_vel,
            "constraint_force": self._forces[:, :3].copy(),
            "constraint_torque": self._forces[:, 3:].copy(),
            "grasped": {h: (grasps[h].handle if h in grasps else None) for h in self.hand_names},
            "grasp_error": grasp_error,
            "objects": objects,
            "handles": handles,
        })

    @property
    def state(self) -> Observation:
        return self.observe()

    def visual_model(self, include_robot: bool = True) -> pin.GeometryModel:
        """Geometry for drawing: the objects' shapes, plus the robot's visuals when ``include_robot``
        and the robot offers ``visual_model()`` (its parent joints are valid in ``self.model`` since the
        robot comes first)."""
        geom = pin.GeometryModel()
        if include_robot and hasattr(self.robot, "visual_model"):
            for g in self.robot.visual_model().geometryObjects:
                geom.addGeometryObject(g)
        for g in self.geometry_model.geometryObjects:
            geom.addGeometryObject(g)
        return geom

    def spec(self) -> dict:
        """JSON-able settings of the world (for a log header)."""
        return {
            "control_dt": self.control_dt,
            "joint_damping": self.joint_damping.tolist(),
            "joint_friction": self.joint_friction.tolist(),
            "friction_velocity": self.friction_velocity,
            "baumgarte": list(self.baumgarte),
            "grasp_distance": self.grasp_distance,
            "grasp_speed": self.grasp_speed,
            "objects": [o.spec() for o in self.objects],
            "hands": list(self.hand_names),
            "q0": self._q0_robot.tolist(),
            "joint_stops": bool(self._stop_iq.size),
        }
