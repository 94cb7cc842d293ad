"""Objects the robot handles in simulation: a valve and a bimanual box.

Each object is an immutable description (pose, size, physical parameters) that builds its own
Pinocchio sub-model (``build()`` → ``pinocchio.Model`` + ``pinocchio.GeometryModel`` of simple coal
shapes) for :class:`teleassist.sim.world.World` to append to the robot with ``pinocchio.appendModel``.
Names inside a sub-model are prefixed with the object's name (``"valve/joint"``, ``"valve/handle"``), so
several objects can share one world model.

Every object round-trips through a JSON-able dict: ``object_from_spec(obj.spec()) == obj``; a log's
header stores the specs so a replay can rebuild the scene.

Units: SI (m, kg, kg·m², N·m, rad, s). Poses are ``pinocchio.SE3`` in the world frame (z up).

**Valve.** A wheel on a revolute joint about the z axis of ``pose`` (the scene's valve frame: its
origin is the wheel centre, z the axis). The handle sits on the rim at ``handle_angle`` (rad) from the
frame's x axis when the valve angle is 0, and points along +z (towards a robot standing on the +z side).
The handle frame has the wheel's orientation (the valve frame turned by the valve's angle about z).
``grasp``: the constraint a hand closing on the handle makes, ``"point"`` (3-D, default: the hand may
turn about the grasp point) or ``"weld"`` (6-D: the hand's whole pose is fixed relative to the handle
where it closed, so the wrist turns with the wheel; the wrench, force and torque, is what the wrist
sensor reads, :class:`~teleassist.sim.world.World`).
Friction on the joint (applied by the world at every step, see ``World.step``):

* viscous: ``-damping * θ̇``;
* Coulomb with stiction: while ``|θ̇| < stick_velocity`` the friction torque cancels the rest of the
  joint's generalized force up to ``friction_static``, so a torque below it does not move the wheel;
  once moving the friction is ``-friction_dynamic * sign(θ̇)`` (``friction_static ≥ friction_dynamic``).

**BimanualBox.** A box with two handles at ± (half its width + ``handle_offset``) along its y axis
(``"left"`` at +y, ``"right"`` at −y), on a free-flyer joint. Support model (our choice): the box rests on
a support that holds it fixed at its pose (a 6-D weld to the world) *until both handles are held*; then
the weld is removed and the box is a free 6-DoF body under gravity carried by the hands. When fewer
than two hands hold it again, the support re-engages only if the box is back within
``support_tolerance`` of its resting pose (put back down); otherwise it falls freely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import coal
import numpy as np
import pinocchio as pin

from ..errors import InputError

__all__ = [
    "Handle",
    "Valve",
    "BimanualBox",
    "SimObject",
    "object_from_spec",
    "pose_to_spec",
    "pose_from_spec",
]

_GREY = np.array([0.55, 0.55, 0.6, 1.0])
_RED = np.array([0.8, 0.15, 0.1, 1.0])
_WOOD = np.array([0.7, 0.5, 0.3, 1.0])
_BLACK = np.array([0.1, 0.1, 0.1, 1.0])


@dataclass(frozen=True)
class Handle:
    """A place where a hand can grasp an object.

    ``name`` is local to the object (the world calls it ``"<object>/<name>"``); ``placement`` is the
    handle frame in the object's body (joint) frame; ``constraint`` the grasp it makes by default:
    ``"point"`` (3-D, the hand can rotate about the handle) or ``"weld"`` (6-D).
    """

    name: str
    placement: pin.SE3
    constraint: str = "point"


# ---------------------------------------------------------------------------------------------------------
# validation helpers


def _positive(value: Any, name: str, allow_zero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x) or x < 0.0 or (x == 0.0 and not allow_zero):
        raise InputError(f"{name}: expected a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return x


def _pose(value: Any, name: str) -> pin.SE3:
    if isinstance(value, pin.SE3):
        R, p = np.asarray(value.rotation), np.asarray(value.translation)
    elif isinstance(value, Mapping):
        return pose_from_spec(value, name)
    else:
        raise InputError(f"{name}: expected a pinocchio.SE3 or a pose dict, got {type(value).__name__}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
        raise InputError(f"{name}: pose has non-finite entries")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"{name}: rotation is not a proper rotation matrix")
    return pin.SE3(R.copy(), p.copy())


def pose_to_spec(pose: pin.SE3) -> dict:
    """``{"position": [x, y, z], "quaternion": [x, y, z, w]}`` (Pinocchio's order) of a pose."""
    xyzquat = pin.SE3ToXYZQUAT(pose)
    return {"position": [float(x) for x in xyzquat[:3]], "quaternion": [float(x) for x in xyzquat[3:]]}


def pose_from_spec(spec: Mapping, name: str = "pose") -> pin.SE3:
    """Inverse of :func:`pose_to_spec`; the quaternion is normalized (it must not be zero)."""
    try:
        p = np.asarray(spec["position"], dtype=float)
        quat = np.asarray(spec.get("quaternion", [0.0, 0.0, 0.0, 1.0]), dtype=float)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{name}: expected {{'position': [x,y,z], 'quaternion': [x,y,z,w]}} ({err})") from None
    if p.shape != (3,) or quat.shape != (4,):
        raise InputError(f"{name}: position must have 3 entries and quaternion 4, got {p.shape} and {quat.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat))) or np.linalg.norm(quat) < 1e-9:
        raise InputError(f"{name}: non-finite position/quaternion or zero quaternion")
    return pin.XYZQUATToSE3(np.concatenate([p, quat / np.linalg.norm(quat)]))


def _geom(name: str, joint: int, frame: int, placement: pin.SE3, shape: Any, color: np.ndarray) -> pin.GeometryObject:
    g = pin.GeometryObject(name, joint, frame, placement, shape)
    g.meshColor = color
    return g


class SimObject:
    """Common interface of simulated objects (see :class:`Valve`, :class:`BimanualBox`)."""

    name: str
    pose: pin.SE3
    kind: str

    @property
    def handles(self) -> tuple[Handle, ...]:  # pragma: no cover - overridden
        raise NotImplementedError

    def build(self) -> tuple[pin.Model, pin.GeometryModel]:  # pragma: no cover - overridden
        raise NotImplementedError

    def q0(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def spec(self) -> dict:  # pragma: no cover - overridden
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------------------
# valve


@dataclass(frozen=True, eq=False)
class Valve(SimObject):
    """A hand wheel on a revolute joint (z axis of ``pose``) with friction; see the module docstring.

    Parameters: ``radius`` [m] of the rim where the handle is; ``inertia`` [kg·m²] about the axis;
    ``mass`` [kg] (its centre on the axis, so gravity exerts no torque); ``damping`` [N·m·s/rad];
    ``friction_dynamic``, ``friction_static`` [N·m]; ``stick_velocity`` [rad/s] below which the wheel is
    considered at rest (stiction applies); ``handle_angle`` [rad]; ``handle_length`` [m];
    ``angle0`` [rad] the initial angle; ``grasp`` ``"point"`` or ``"weld"`` (module docstring).
    """

    pose: pin.SE3
    radius: float = 0.2
    inertia: float = 0.08
    mass: float = 3.0
    damping: float = 0.5
    friction_dynamic: float = 1.0
    friction_static: float = 1.5
    stick_velocity: float = 1e-3
    handle_angle: float = 0.0
    handle_length: float = 0.1
    angle0: float = 0.0
    grasp: str = "point"
    name: str = "valve"
    kind: str = field(default="valve", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", _pose(self.pose, f"{self.name}.pose"))
        for attr in ("radius", "inertia", "mass", "handle_length", "stick_velocity"):
            object.__setattr__(self, attr, _positive(getattr(self, attr), f"{self.name}.{attr}"))
        for attr in ("damping", "friction_dynamic", "friction_static"):
            object.__setattr__(self, attr, _positive(getattr(self, attr), f"{self.name}.{attr}", allow_zero=True))
        for attr in ("handle_angle", "angle0"):
            x = float(getattr(self, attr))
            if not math.isfinite(x):
                raise InputError(f"{self.name}.{attr}: expected a finite angle [rad], got {x!r}")
            object.__setattr__(self, attr, x)
        if self.friction_static < self.friction_dynamic:
            raise InputError(
                f"{self.name}.friction_static ({self.friction_static}) must be >= friction_dynamic "
                f"({self.friction_dynamic})"
            )
        if self.grasp not in ("point", "weld"):
            raise InputError(f"{self.name}.grasp: expected 'point' or 'weld', got {self.grasp!r}")
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise InputError(f"name: expected a non-empty string without '/', got {self.name!r}")

    @classmethod
    def with_handle_at(
        cls, point, axis=(-1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), handle_angle: float = math.pi, **kwargs
    ) -> "Valve":
        """A valve whose handle's grasp point is at ``point`` (3,) [m, world] at angle 0, with its axis
        (frame z, pointing out of the wheel towards the robot) along ``axis`` and its frame x along the
        part of ``up`` orthogonal to the axis; ``handle_angle`` [rad] from that x (π: handle at the
        bottom of the wheel). Other keyword arguments as for :class:`Valve`."""
        z = np.asarray(axis, dtype=float)
        u = np.asarray(up, dtype=float)
        if z.shape != (3,) or u.shape != (3,) or not (np.all(np.isfinite(z)) and np.all(np.isfinite(u))):
            raise InputError("axis, up: expected 3 finite numbers each")
        if np.linalg.norm(z) < 1e-9:
            raise InputError("axis: must not be zero")
        z = z / np.linalg.norm(z)
        x = u - (u @ z) * z
        if np.linalg.norm(x) < 1e-6:
            raise InputError("up: must not be parallel to axis")
        x = x / np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        probe = cls(pin.SE3(R, np.zeros(3)), handle_angle=handle_angle, **kwargs)
        offset = R @ probe.handles[0].placement.translation
        return cls(pin.SE3(R, np.asarray(point, dtype=float) - offset), handle_angle=handle_angle, **kwargs)

    def handle_point(self, angle: float) -> np.ndarray:
        """World position [m] of the handle's grasp point when the valve is at ``angle`` [rad]."""
        p = self.handles[0].placement.translation
        return self.pose.act(pin.utils.rotate("z", angle) @ p)

    @property
    def handles(self) -> tuple[Handle, ...]:
        c, s = math.cos(self.handle_angle), math.sin(self.handle_angle)
        # the grasp point is the middle of the handle bar, which sticks out of the rim along +z
        return (Handle("handle", pin.SE3(np.eye(3), np.array([self.radius * c, self.radius * s, 0.5 * self.handle_length])), self.grasp),)

    def q0(self) -> np.ndarray:
        return np.array([self.angle0])

    def build(self) -> tuple[pin.Model, pin.GeometryModel]:
        model = pin.Model()
        model.name = self.name
        jid = model.addJoint(0, pin.JointModelRZ(), self.pose, f"{self.name}/joint")
        # a ring: I_zz = inertia, I_xx = I_yy = inertia / 2, centre of mass on the axis
        inertia = pin.Inertia(self.mass, np.zeros(3), np.diag([0.5 * self.inertia, 0.5 * self.inertia, self.inertia]))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        body = model.addBodyFrame(f"{self.name}/wheel", jid, pin.SE3.Identity(), 0)
        for h in self.handles:
            model.addFrame(pin.Frame(f"{self.name}/{h.name}", jid, body, h.placement, pin.FrameType.OP_FRAME))
        model.lowerPositionLimit[:] = -1e6
        model.upperPositionLimit[:] = 1e6

        geom = pin.GeometryModel()
        rim_thickness = 0.02
        n_rim = 16  # the rim as a polygon of short cylinders
        seg_len = 2.0 * self.radius * math.sin(math.pi / n_rim) * 1.05
        for k in range(n_rim):
            a = 2.0 * math.pi * (k + 0.5) / n_rim
            # a cylinder's axis is its local z: turn it tangent to the rim
            R = pin.utils.rotate("z", a) @ pin.utils.rotate("x", math.pi / 2)
            p = np.array([self.radius * math.cos(a), self.radius * math.sin(a), 0.0]) * math.cos(math.pi / n_rim)
            geom.addGeometryObject(_geom(f"{self.name}/rim_{k}", jid, body, pin.SE3(R, p), coal.Cylinder(rim_thickness, seg_len), _RED))
        for k in range(3):  # spokes
            a = self.handle_angle + 2.0 * math.pi * k / 3 + math.pi / 3
            R = pin.utils.rotate("z", a)
            p = 0.5 * self.radius * np.array([math.cos(a), math.sin(a), 0.0])
            geom.addGeometryObject(_geom(f"{self.name}/spoke_{k}", jid, body, pin.SE3(R, p), coal.Box(self.radius, 0.015, 0.015), _RED))
        geom.addGeometryObject(_geom(f"{self.name}/hub", jid, body, pin.SE3.Identity(), coal.Cylinder(0.03, 0.05), _GREY))
        hp = self.handles[0].placement.translation
        geom.addGeometryObject(
            _geom(f"{self.name}/handle", jid, body, pin.SE3(np.eye(3), hp), coal.Cylinder(0.015, self.handle_length), _BLACK)
        )
        # the fixed stem the wheel turns on (attached to the world)
        geom.addGeometryObject(
            _geom(f"{self.name}/stem", 0, 0, self.pose * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.15])), coal.Cylinder(0.02, 0.25), _GREY)
        )
        return model, geom

    def spec(self) -> dict:
        return {
            "kind": "valve",
            "name": self.name,
            "pose": pose_to_spec(self.pose),
            "radius": self.radius,
            "inertia": self.inertia,
            "mass": self.mass,
            "damping": self.damping,
            "friction_dynamic": self.friction_dynamic,
            "friction_static": self.friction_static,
            "stick_velocity": self.stick_velocity,
            "handle_angle": self.handle_angle,
            "handle_length": self.handle_length,
            "angle0": self.angle0,
            "grasp": self.grasp,
        }


# ---------------------------------------------------------------------------------------------------------
# bimanual box


@dataclass(frozen=True, eq=False)
class BimanualBox(SimObject):
    """A box of ``size`` (x, y, z) [m] and ``mass`` [kg] with two handles; see the module docstring.

    ``pose`` is the box centre and orientation at rest (the scene's object frame). Handles:
    ``"left"`` at ``(0, +(size_y/2 + handle_offset), 0)``, ``"right"`` at the mirror point, both with
    the box's orientation and a 6-D weld by default (``grasp="point"`` makes 3-D point grasps: the
    box can then pivot about the line through the handles, which passes through its centre of mass;
    the hands' orientations are then free) (two point grasps would leave the box free to
    pivot about the line through them). ``support_tolerance`` [m] is how close to the resting pose the
    box must be for the support to take it back.
    """

    pose: pin.SE3
    size: tuple[float, float, float] = (0.3, 0.4, 0.2)
    mass: float = 2.0
    handle_offset: float = 0.04
    support_tolerance: float = 0.01
    support_angle_tolerance: float = 0.05
    grasp: str = "weld"
    name: str = "box"
    kind: str = field(default="box", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", _pose(self.pose, f"{self.name}.pose"))
        try:
            size = tuple(float(s) for s in self.size)
        except (TypeError, ValueError):
            raise InputError(f"{self.name}.size: expected 3 numbers [m], got {self.size!r}") from None
        if len(size) != 3:
            raise InputError(f"{self.name}.size: expected 3 numbers [m], got {self.size!r}")
        for k, s in enumerate(size):
            _positive(s, f"{self.name}.size[{k}]")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "mass", _positive(self.mass, f"{self.name}.mass"))
        if self.grasp not in ("point", "weld"):
            raise InputError(f"{self.name}.grasp: expected 'point' or 'weld', got {self.grasp!r}")
        object.__setattr__(self, "handle_offset", _positive(self.handle_offset, f"{self.name}.handle_offset", allow_zero=True))
        object.__setattr__(self, "support_tolerance", _positive(self.support_tolerance, f"{self.name}.support_tolerance"))
        object.__setattr__(
            self, "support_angle_tolerance", _positive(self.support_angle_tolerance, f"{self.name}.support_angle_tolerance")
        )
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise InputError(f"name: expected a non-empty string without '/', got {self.name!r}")

    @property
    def handles(self) -> tuple[Handle, ...]:
        y = 0.5 * self.size[1] + self.handle_offset
        return (
            Handle("left", pin.SE3(np.eye(3), np.array([0.0, y, 0.0])), self.grasp),
            Handle("right", pin.SE3(np.eye(3), np.array([0.0, -y, 0.0])), self.grasp),
        )

    def q0(self) -> np.ndarray:
        return pin.SE3ToXYZQUAT(self.pose)

    def build(self) -> tuple[pin.Model, pin.GeometryModel]:
        model = pin.Model()
        model.name = self.name
        jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), f"{self.name}/joint")
        sx, sy, sz = self.size
        inertia = pin.Inertia.FromBox(self.mass, sx, sy, sz)
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        body = model.addBodyFrame(f"{self.name}/body", jid, pin.SE3.Identity(), 0)
        for h in self.handles:
            model.addFrame(pin.Frame(f"{self.name}/{h.name}", jid, body, h.placement, pin.FrameType.OP_FRAME))
        model.lowerPositionLimit[:] = -1e6
        model.upperPositionLimit[:] = 1e6

        geom = pin.GeometryModel()
        geom.addGeometryObject(_geom(f"{self.name}/box", jid, body, pin.SE3.Identity(), coal.Box(sx, sy, sz), _WOOD))
        R_bar = pin.utils.rotate("y", math.pi / 2)  # handle bars along the box's x axis
        for h in self.handles:
            geom.addGeometryObject(
                _geom(f"{self.name}/{h.name}", jid, body, pin.SE3(R_bar, h.placement.translation), coal.Cylinder(0.015, 0.8 * sx), _BLACK)
            )
            # a bracket joining the bar to the box side
            p = 0.5 * (h.placement.translation + np.array([0.0, math.copysign(0.5 * sy, h.placement.translation[1]), 0.0]))
            geom.addGeometryObject(
                _geom(f"{self.name}/{h.name}_bracket", jid, body, pin.SE3(np.eye(3), p), coal.Box(0.02, max(self.handle_offset, 1e-3), 0.02), _BLACK)
            )
        return model, geom

    def spec(self) -> dict:
        return {
            "kind": "box",
            "name": self.name,
            "pose": pose_to_spec(self.pose),
            "size": list(self.size),
            "mass": self.mass,
            "handle_offset": self.handle_offset,
            "support_tolerance": self.support_tolerance,
            "support_angle_tolerance": self.support_angle_tolerance,
            "grasp": self.grasp,
        }


_KINDS = {"valve": Valve, "box": BimanualBox}


def object_from_spec(spec: Mapping) -> SimObject:
    """Rebuild an object from its ``spec()`` dict (e.g. read back from a log header)."""
    if not isinstance(spec, Mapping):
        raise InputError(f"spec: expected a dict, got {type(spec).__name__}")
    kind = spec.get("kind")
    if kind not in _KINDS:
        raise InputError(f"spec.kind: expected one of {sorted(_KINDS)}, got {kind!r}")
    cls = _KINDS[kind]
    kwargs = {k: v for k, v in spec.items() if k != "kind"}
    if "pose" not in kwargs:
        raise InputError(f"spec.pose: missing (object {spec.get('name', kind)!r})")
    kwargs["pose"] = pose_from_spec(kwargs["pose"], f"spec.pose ({kwargs.get('name', kind)})")
    allowed = set(cls.__dataclass_fields__) - {"kind"}
    unknown = set(kwargs) - allowed
    if unknown:
        raise InputError(f"spec: unknown field(s) {sorted(unknown)} for a {kind}; allowed: {sorted(allowed)}")
    return cls(**kwargs)
