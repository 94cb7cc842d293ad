"""Robot configurations: a TOML file -> a reduced Pinocchio model with hands, limits and QP weights.

A configuration (``robots/<name>.toml``) names an ``example_robot_data`` model, the joints to lock
and at which posture (the SRDF's reference configuration, e.g. ``half_sitting``, or explicit values),
the hand frames with a tool offset, the default posture, per-joint limit overrides, the QP weights
and the safe Cartesian stiffness range. :func:`load_robot` reads and validates it; every problem is
a :class:`~teleassist.errors.ConfigError` naming the file and the field.

Units: joint positions [rad] (or [m] for prismatic joints), velocities [rad/s], torques [N·m],
Cartesian stiffness [N/m], lengths [m], angles of the tool offset [rad] (roll-pitch-yaw, as
``pinocchio.rpy.rpyToMatrix``). World frame: the URDF's root link, z up.
"""

from __future__ import annotations

import difflib
import fnmatch
import math
import os
import tomllib
from dataclasses import dataclass, field
from os.path import join
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

from ..errors import ConfigError, InputError

__all__ = [
    "Hand",
    "Robot",
    "load_robot",
    "list_robots",
    "robots_dir",
    "DEFAULT_WEIGHTS",
    "DEFAULT_QP",
]

#: QP weights (dimensionless relative weights of the least-squares terms) used when a config omits them.
#: Safe rotational stiffness range of a hand [N·m/rad] when the robot file has no [rotational_stiffness].
DEFAULT_ROTATIONAL_STIFFNESS = (1.0, 30.0)

DEFAULT_WEIGHTS: Mapping[str, float] = MappingProxyType(
    {
        "hand_linear": 1.0,  # weight of ||J_p q̈ + J̇_p q̇ − ẍ_des||² [1/(m/s²)²]
        "hand_angular": 0.1,  # weight of the angular part when a hand target gives one
        "posture": 1.0,  # weight of the posture task (acts in the null space of the hand tasks)
        "regularization": 1e-8,  # weight of ||q̈||² (keeps the QP strictly convex at singularities)
    }
)

#: Upper bounds of the QP-layer settings that are gains or saturations (a robot file is input: on
#: ecad187 max_hand_acceleration = 1e308 overflowed mid-run, an internal error, and posture_stiffness =
#: 1e300 made every tick fall back): 100 to 1000 times the shipped values.
MAX_QP: Mapping[str, float] = MappingProxyType(
    {
        "posture_stiffness": 1e4,  # [1/s²]
        "posture_damping": 1e4,  # [1/s]
        "max_hand_acceleration": 1e4,  # [m/s²]
        "max_hand_angular_acceleration": 1e5,  # [rad/s²]
        "limit_avoidance_stiffness": 1e5,  # [1/s²]
    }
)

#: Other QP-layer settings (gains, look-ahead, fallback) used when a config omits them.
DEFAULT_QP: Mapping[str, float] = MappingProxyType(
    {
        "posture_stiffness": 25.0,  # posture PD: q̈_post = Kp (q_default − q) − Kd q̇  [1/s²]
        "posture_damping": 10.0,  # [1/s]
        "limit_horizon": 0.1,  # look-ahead [s] turning position/velocity limits into q̈ bounds
        "fallback_damping": 2.0,  # joint damping of the safe command, per unit of tau_max [s/rad]
        "nullspace_damping": 1e-6,  # λ of the damped projector onto the hand tasks' null space
        "singular_threshold": 0.05,  # σ₀: below this singular value of the weighted hand Jacobian...
        "singular_damping": 0.1,  # ...λ grows towards this (damped least squares near singularities)
        "max_hand_acceleration": 20.0,  # the spring part K (p_ref − p) is saturated to this norm [m/s²]
        "max_hand_angular_acceleration": 200.0,  # and the angular one to this [rad/s²]
        "torque_rate_weight": 0.0,  # w_Δτ on ½‖τ − τ⁻‖², τ⁻ the last step's torques [1/(N·m)²]; 0: off
        # joint-limit avoidance in the hands' null space while a hand's rotation is commanded (qpid.py):
        "limit_avoidance_margin": 0.0,  # δ [rad]: a joint closer than this to a limit is pushed away; 0: off
        "limit_avoidance_stiffness": 0.0,  # K_l [1/s²]: the push K_l (δ − d) [rad/s²] at distance d < δ
        # 1: a joint the QP pins on a position-limit bound leaves the posture's null-space Jacobian (qpid.py); 0: off.
        # Off by default: switched as a joint landed on or left its bound the projector stepped the torque (11.7 N·m
        # in a tick of valve_turn teleop, session 21); faded over the band below it does not, but on plain seeds the
        # teleop trials' largest torque steps still grow (0.3 -> 4.6, 5.3 -> 12.4 N·m; notes/s22/smooth22.md)
        "clamped_posture": 0.0,
        # the band [rad/s²] of a joint's slack to its position-limit bound over which the clamped posture
        # fades the joint out of the projector (1 at the band's edge, 0 on the bound: no switch in one tick)
        "clamped_posture_band": 5.0,
    }
)

_MAX_WEIGHT = 1e6  # relative QP weights beyond this ruin the QP's conditioning (1e300: every solve fails)
_ABSURD_EFFORT = 1e4  # N·m: an URDF effort limit above this (e.g. 1e308) must be overridden


@dataclass(frozen=True)
class Hand:
    """A controlled hand: a model frame and a tool offset.

    The controlled point is ``data.oMf[frame_id] * tool`` (world frame). ``tool_frame_id`` is an
    operational frame added to the reduced model at exactly that placement, so Jacobians of the
    controlled point are plain frame Jacobians.
    """

    name: str
    frame: str
    frame_id: int
    tool: pin.SE3
    tool_frame_id: int = -1


@dataclass(frozen=True)
class Robot:
    """A robot configuration loaded from TOML (immutable; use ``model.createData()`` for scratch).

    Arrays are indexed like the reduced model: ``q_*`` by ``idx_q`` (size nq), the others by
    ``idx_v`` (size nv). ``tau_max`` [N·m], ``v_max`` [rad/s], ``q_min``/``q_max`` [rad] are the
    limits after the config's overrides (also written into ``model.effortLimit`` etc.).
    ``weights`` are the QP weights, ``qp`` the QP-layer settings (see :data:`DEFAULT_QP`).
    ``stiffness_range`` is the safe Cartesian stiffness range ``(k_min, k_max)`` [N/m],
    ``teleop_stiffness`` [N/m] the fixed stiffness of the pure teleoperation mode.
    ``rotational_stiffness_range`` is the safe rotational stiffness range of a hand ``(k_min, k_max)``
    [N·m/rad] (``[rotational_stiffness]``; default :data:`DEFAULT_ROTATIONAL_STIFFNESS`).
    ``hand_force_limit`` [N] (``[stiffness] force_limit``, default ∞): the largest force a hand
    may push on what it holds; the assistant makes the hand yield beyond it
    (:meth:`teleassist.assistant.Assistant.step`). ``grasp_force_limit`` [N] (``[stiffness]
    grasp_force_limit``, default ∞, at most ``hand_force_limit``): the same limit, lower, while a grasp
    is fresh (:meth:`teleassist.assistant.Assistant._limit_push`: the contact it has just made is
    protected, whoever commands the hand).
    """

    name: str
    source: Path
    model: pin.Model
    hands: tuple[Hand, ...]
    q_default: np.ndarray
    tau_max: np.ndarray
    v_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    weights: Mapping[str, float]
    stiffness_range: tuple[float, float]
    teleop_stiffness: float
    urdf_path: Path
    package_dirs: tuple[str, ...]
    srdf_path: Path | None = None
    floating_base: bool = False
    qp: Mapping[str, float] = field(default_factory=lambda: DEFAULT_QP)
    locked_joints: tuple[str, ...] = ()
    q_locked: np.ndarray | None = field(default=None, repr=False)  # full-model q used to lock
    full_model: pin.Model | None = field(default=None, repr=False)
    description: str = ""
    rotational_stiffness_range: tuple[float, float] = (1.0, 30.0)
    hand_force_limit: float = math.inf
    grasp_force_limit: float = math.inf

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the (unlocked) joints, universe excluded, in model order."""
        return tuple(self.model.names[1:])

    def hand(self, name: str) -> Hand:
        """The hand called ``name`` ("left"/"right"); InputError if there is none."""
        for h in self.hands:
            if h.name == name:
                return h
        raise InputError(f"robot {self.name!r} has no hand {name!r} (hands: {[h.name for h in self.hands]})")

    def hand_placement(self, data: pin.Data, hand: Hand | str) -> pin.SE3:
        """World placement of the hand's controlled point (frame placement * tool offset).

        Needs the joint placements of ``data`` (``pinocchio.forwardKinematics`` or any algorithm
        that computes them); updates ``data.oMf`` of the hand frame.
        """
        h = self.hand(hand) if isinstance(hand, str) else hand
        return pin.updateFramePlacement(self.model, data, h.frame_id) * h.tool

    def visual_model(self) -> pin.GeometryModel:
        """The visual geometry of the reduced model (meshes resolved through ``package_dirs``)."""
        full = self.full_model if self.full_model is not None else self._build_full()
        geom = pin.buildGeomFromUrdf(full, str(self.urdf_path), pin.GeometryType.VISUAL, package_dirs=list(self.package_dirs))
        if not self.locked_joints:
            return geom
        lock_ids = [full.getJointId(n) for n in self.locked_joints]
        _, geom_reduced = pin.buildReducedModel(full, geom, lock_ids, self.q_locked)
        return geom_reduced

    def _build_full(self) -> pin.Model:
        root = pin.JointModelFreeFlyer() if self.floating_base else None
        return pin.buildModelFromUrdf(str(self.urdf_path), root) if root else pin.buildModelFromUrdf(str(self.urdf_path))


# ----------------------------------------------------------------------------------------------
# locating configurations


def robots_dir() -> Path:
    """Directory of the shipped configurations: ``$TELEASSIST_ROBOTS`` or ``<repo>/robots``."""
    env = os.environ.get("TELEASSIST_ROBOTS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "robots"


def list_robots() -> list[str]:
    """Names of the shipped robot configurations (the ``*.toml`` stems in :func:`robots_dir`)."""
    d = robots_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def _resolve(name_or_path: str | os.PathLike) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or os.sep in str(name_or_path):
        if not p.is_file():
            raise ConfigError(p, "<file>", "no such file")
        return p
    candidate = robots_dir() / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise ConfigError(candidate, "<file>", f"no robot called {str(name_or_path)!r}; shipped: {list_robots()}")
    return candidate


# ----------------------------------------------------------------------------------------------
# validation helpers


class _Section:
    """Reads typed fields of one TOML table, raising ConfigError(path, 'table.key', ...)."""

    def __init__(self, path: Path, prefix: str, table: Any):
        self.path, self.prefix = path, prefix
        if not isinstance(table, dict):
            raise ConfigError(path, prefix or "<root>", f"expected a table, got {type(table).__name__}")
        self.table = table

    def name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def err(self, key: str, problem: str) -> ConfigError:
        return ConfigError(self.path, self.name(key), problem)

    def has(self, key: str) -> bool:
        return key in self.table

    def only(self, *allowed: str) -> "_Section":
        """Reject a key not in ``allowed``, naming the closest valid one (a misspelt key must not be
        silently ignored)."""
        for key in self.table:
            if key not in allowed:
                raise self.err(key, _unknown(key, allowed))
        return self

    def get(self, key: str, default: Any = ..., kind: str = "any") -> Any:
        if key not in self.table:
            if default is ...:
                raise self.err(key, "missing field")
            if kind == "vec3":
                return np.array(default, dtype=float)
            return _Section(self.path, self.name(key), default) if kind == "table" else default
        val = self.table[key]
        if kind == "str" and not isinstance(val, str):
            raise self.err(key, f"expected a string, got {val!r}")
        if kind == "bool" and not isinstance(val, bool):
            raise self.err(key, f"expected true or false, got {val!r}")
        if kind == "number":
            return _number(self, key, val)
        if kind == "table":
            return _Section(self.path, self.name(key), val)
        if kind == "vec3":
            return _vector(self, key, val, 3)
        if kind == "str_list":
            if not isinstance(val, list) or not all(isinstance(v, str) for v in val):
                raise self.err(key, f"expected a list of strings, got {val!r}")
        return val


def _unknown(key: str, allowed) -> str:
    """"unknown field; did you mean 'x'?" (the closest valid name) or the list of valid names."""
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}?" if close else f"valid: {sorted(allowed)}"
    return f"unknown field; {hint}"


def _number(sec: _Section, key: str, val: Any) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise sec.err(key, f"expected a number, got {val!r}")
    if not math.isfinite(val):
        raise sec.err(key, f"expected a finite number, got {val!r}")
    return float(val)


def _vector(sec: _Section, key: str, val: Any, n: int) -> np.ndarray:
    if not isinstance(val, list) or len(val) != n:
        raise sec.err(key, f"expected a list of {n} numbers, got {val!r}")
    return np.array([_number(sec, f"{key}[{i}]", v) for i, v in enumerate(val)])


# ----------------------------------------------------------------------------------------------
# loading


def _erd_paths(cfg: Path, model_name: str) -> tuple[Path, Path | None, list[str], bool, str | None]:
    """URDF, SRDF, package dirs, has-rotor-parameters, reference posture from example_robot_data."""
    from example_robot_data import robots_loader as erd

    loader = erd.ROBOTS.get(model_name)
    if loader is None:
        raise ConfigError(cfg, "model.example_robot_data", f"unknown model {model_name!r}; known: {sorted(erd.ROBOTS)}")
    if not loader.urdf_filename:
        raise ConfigError(cfg, "model.example_robot_data", f"{model_name!r} is not an URDF model")
    rel = join(loader.path, loader.urdf_subpath, loader.urdf_filename)
    model_path = os.path.normpath(loader.model_path or erd.getModelPath(rel))
    urdf = Path(model_path) / rel
    srdf = Path(model_path) / loader.path / loader.srdf_subpath / loader.srdf_filename if loader.srdf_filename else None
    package_dirs = [str(Path(model_path).parent.parent), str(Path(model_path))]
    return urdf, srdf, package_dirs, bool(loader.has_rotor_parameters), loader.ref_posture


def _joint_q(model: pin.Model, path: Path, fieldname: str, joint: str) -> tuple[int, int]:
    """(idx_q, idx_v) of a one-dof joint of ``model``, ConfigError if unknown or multi-dof."""
    if not model.existJointName(joint):
        close = difflib.get_close_matches(joint, list(model.names)[1:], n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(path, fieldname, f"unknown joint {joint!r} (or one locked by lock.joints){hint}")
    j = model.joints[model.getJointId(joint)]
    if j.nq != 1 or j.nv != 1:
        raise ConfigError(path, fieldname, f"joint {joint!r} has nq={j.nq}: only one-dof joints can be set by value")
    return j.idx_q, j.idx_v


def load_robot(name_or_path: str | os.PathLike) -> Robot:
    """Load and validate a robot configuration: a shipped name (see :func:`list_robots`) or a path.

    Raises :class:`ConfigError` ``<file>: <field>: <problem>`` for a malformed file: TOML syntax,
    missing field, unknown model/frame/joint, a limit of the wrong sign, a weight that is not a
    number, a default posture outside the limits, gravity at the default posture beyond tau_max.
    """
    path = _resolve(name_or_path)
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "<toml>", f"not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(path, "<file>", f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ConfigError(path, "<file>", f"cannot be read ({e.strerror or e})") from None
    root = _Section(path, "", raw).only(
        "name", "description", "model", "lock", "hands", "posture", "limits", "weights", "qp", "stiffness", "feet",
        "rotational_stiffness",
    )
    name = root.get("name", kind="str")
    description = root.get("description", "", kind="str")

    # --- model ---------------------------------------------------------------------------------
    msec = root.get("model", kind="table").only("example_robot_data", "floating_base", "reference_posture", "rotor_parameters")
    erd_name = msec.get("example_robot_data", kind="str")
    floating = msec.get("floating_base", False, kind="bool")
    urdf, srdf, package_dirs, has_rotor, ref_default = _erd_paths(path, erd_name)
    full = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer()) if floating else pin.buildModelFromUrdf(str(urdf))
    if srdf is not None and srdf.is_file():
        pin.loadReferenceConfigurations(full, str(srdf), False)
        if msec.get("rotor_parameters", has_rotor, kind="bool"):
            pin.loadRotorParameters(full, str(srdf), False)
            full.armature = np.multiply(full.rotorInertia.flat, np.square(full.rotorGearRatio.flat))
    ref_name = msec.get("reference_posture", ref_default or "", kind="str")
    refs = _references(full)
    if ref_name:
        if ref_name not in refs:
            raise ConfigError(path, "model.reference_posture", f"no reference configuration {ref_name!r} in the SRDF (has {sorted(refs)})")
        q_ref = refs[ref_name].copy()
    else:
        q_ref = pin.neutral(full)
    if floating:
        q_ref[:7] = [0, 0, 0, 0, 0, 0, 1] if not ref_name else q_ref[:7]

    # --- locked joints -------------------------------------------------------------------------
    lsec = root.get("lock", {}, kind="table").only("joints", "posture")
    patterns = lsec.get("joints", [], kind="str_list")
    joint_names = list(full.names)[1:]
    locked: list[str] = []
    for i, pat in enumerate(patterns):
        hits = [n for n in joint_names if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise ConfigError(path, f"lock.joints[{i}]", f"pattern {pat!r} matches no joint of {erd_name!r}")
        locked += [n for n in hits if n not in locked]
    if floating and "root_joint" in locked:
        raise ConfigError(path, "lock.joints", "cannot lock the floating base")
    lpost = lsec.get("posture", {}, kind="table")
    for jn in lpost.table:
        iq, _ = _joint_q(full, path, f"lock.posture.{jn}", jn)
        q_ref[iq] = _number(lpost, jn, lpost.table[jn])

    # --- limit overrides (on the full model, before reduction) --------------------------------
    lim = root.get("limits", {}, kind="table").only("effort", "velocity", "position")
    for key, attr in (("effort", "effortLimit"), ("velocity", "velocityLimit")):
        sec = lim.get(key, {}, kind="table")
        arr = getattr(full, attr).copy()
        for jn, val in sec.table.items():
            _, iv = _joint_q(full, path, sec.name(jn), jn)
            x = _number(sec, jn, val)
            if x <= 0:
                raise sec.err(jn, f"a {key} limit must be positive, got {x}")
            arr[iv] = x
        _set_symmetric_limit(full, key, arr)
    psec = lim.get("position", {}, kind="table")
    lo, hi = full.lowerPositionLimit.copy(), full.upperPositionLimit.copy()
    for jn, val in psec.table.items():
        iq, _ = _joint_q(full, path, psec.name(jn), jn)
        b = _vector(psec, jn, val, 2)
        if not b[0] < b[1]:
            raise psec.err(jn, f"expected [lower, upper] with lower < upper, got {val!r}")
        lo[iq], hi[iq] = b
    full.lowerPositionLimit, full.upperPositionLimit = lo, hi

    # --- reduce --------------------------------------------------------------------------------
    lock_ids = [full.getJointId(n) for n in locked]
    model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full.copy()
    model.name = name
    n_actuated = model.nv - (6 if floating else 0)
    if n_actuated <= 0:
        raise ConfigError(path, "lock.joints", f"locks every joint of {erd_name!r}: nothing is left to control")

    # --- hands ---------------------------------------------------------------------------------
    hsec = root.get("hands", kind="table")
    hands = []
    for hname in hsec.table:
        h = hsec.get(hname, kind="table").only("frame", "tool_xyz", "tool_rpy")
        frame = h.get("frame", kind="str")
        if not model.existFrame(frame):
            raise h.err("frame", f"unknown frame {frame!r} (or it was removed with a locked joint)")
        fid = model.getFrameId(frame)
        chain = [j for j in model.supports[model.frames[fid].parentJoint] if j > (1 if floating else 0)]
        if not chain:
            raise h.err("frame", f"no free joint moves {frame!r}: every joint of its chain is locked (see lock.joints)")
        xyz = h.get("tool_xyz", [0.0, 0.0, 0.0], kind="vec3")
        if not np.linalg.norm(xyz) <= 1.0:  # (ecad187 took a tool point 1000 km from the wrist)
            raise h.err("tool_xyz", f"a tool point at most 1 m from its frame, got {np.asarray(xyz, float).tolist()}")
        rpy = h.get("tool_rpy", [0.0, 0.0, 0.0], kind="vec3")
        tool = pin.SE3(pin.rpy.rpyToMatrix(rpy), xyz)
        fr = model.frames[fid]
        tool_fid = model.addFrame(
            pin.Frame(f"teleassist_{hname}_hand", fr.parentJoint, fid, fr.placement * tool, pin.FrameType.OP_FRAME)
        )
        hands.append(Hand(hname, frame, fid, tool, tool_fid))
    names = [h.name for h in hands]
    if not ({"left", "right"} <= set(names)):
        raise ConfigError(path, "hands", f"need hands named 'left' and 'right', got {names}")

    # --- limits of the reduced model -----------------------------------------------------------
    tau_max = model.effortLimit.copy()
    v_max = model.velocityLimit.copy()
    q_min = model.lowerPositionLimit.copy()
    q_max = model.upperPositionLimit.copy()
    actuated = np.ones(model.nv, bool)
    if floating:
        actuated[:6] = False
        tau_max[:6] = 0.0
    for j in range(1, model.njoints):
        jn, iv, nv = model.names[j], model.joints[j].idx_v, model.joints[j].nv
        for k in range(iv, iv + nv):
            if actuated[k] and not (0 < tau_max[k] <= _ABSURD_EFFORT):
                raise ConfigError(path, f"limits.effort.{jn}", f"URDF effort limit {tau_max[k]:g} N·m is not usable: override it")
            if actuated[k] and not (0 < v_max[k] < 1e4):
                raise ConfigError(path, f"limits.velocity.{jn}", f"URDF velocity limit {v_max[k]:g} is not usable: override it")
    _set_symmetric_limit(model, "effort", tau_max)
    iq_limited = np.isfinite(q_min) & np.isfinite(q_max)
    if np.any(q_min[iq_limited] >= q_max[iq_limited]):
        bad = int(np.flatnonzero(q_min >= q_max)[0])
        raise ConfigError(path, "limits.position", f"lower >= upper at q index {bad}")

    # --- default posture -----------------------------------------------------------------------
    reduced_refs = _references(model)
    q_default = reduced_refs[ref_name].copy() if ref_name in reduced_refs else pin.neutral(model)
    if floating:
        q_default[:7] = q_ref[:7]
    dsec = root.get("posture", {}, kind="table")
    for jn, val in dsec.table.items():
        iq, _ = _joint_q(model, path, dsec.name(jn), jn)
        q_default[iq] = _number(dsec, jn, val)
    outside = iq_limited & ((q_default < q_min) | (q_default > q_max))
    if floating:
        outside[:7] = False
    if np.any(outside):
        iq = int(np.flatnonzero(outside)[0])
        jn = _joint_of_q(model, iq)
        raise ConfigError(path, f"posture.{jn}", f"{q_default[iq]:g} is outside the limits [{q_min[iq]:g}, {q_max[iq]:g}]")
    if not floating:
        g = pin.computeGeneralizedGravity(model, model.createData(), q_default)
        over = np.abs(g) > tau_max
        if np.any(over):
            iv = int(np.flatnonzero(over)[0])
            jn = _joint_of_v(model, iv)
            raise ConfigError(
                path, f"posture.{jn}",
                f"gravity needs {abs(g[iv]):.1f} N·m at the default posture, above the limit {tau_max[iv]:g} N·m: "
                "change the posture or override limits.effort",
            )

    # --- every hand can be placed: its point moves in 3-D at the default posture -------------------
    data = model.createData()
    pin.computeJointJacobians(model, data, q_default)
    for h in hands:
        J = pin.getFrameJacobian(model, data, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:3, (6 if floating else 0):]
        rank = int(np.sum(np.linalg.svd(J, compute_uv=False) > 1e-6))
        if rank < 3:
            raise ConfigError(
                path, f"hands.{h.name}.frame",
                f"the free joints that move {h.frame!r} give its point only {rank} of 3 directions at the default "
                "posture (too many joints of its chain locked, or a singular posture)",
            )

    # --- weights, QP settings, stiffness -------------------------------------------------------
    weights = dict(DEFAULT_WEIGHTS)
    wsec = root.get("weights", {}, kind="table")
    for key, val in wsec.table.items():
        if key not in DEFAULT_WEIGHTS:
            raise wsec.err(key, _unknown(key, DEFAULT_WEIGHTS))
        x = _number(wsec, key, val)
        if x < 0 or (key != "posture" and key != "hand_angular" and x == 0):
            raise wsec.err(key, f"a weight must be positive, got {x}")
        if x > _MAX_WEIGHT:
            raise wsec.err(key, f"a relative weight above {_MAX_WEIGHT:g} makes the QP ill-conditioned (every tick falls back), got {x:g}")
        weights[key] = x
    qp = dict(DEFAULT_QP)
    qsec = root.get("qp", {}, kind="table")
    for key, val in qsec.table.items():
        if key not in DEFAULT_QP:
            raise qsec.err(key, _unknown(key, DEFAULT_QP))
        x = _number(qsec, key, val)
        if x < 0 or (key == "limit_horizon" and x == 0):
            raise qsec.err(key, f"must be positive, got {x}")
        if x > MAX_QP.get(key, math.inf):
            raise qsec.err(key, f"must be at most {MAX_QP[key]:g}, got {x:g}")
        qp[key] = x
    ssec = root.get("stiffness", kind="table").only("k_min", "k_max", "teleop", "force_limit", "grasp_force_limit")
    k_min = ssec.get("k_min", kind="number")
    k_max = ssec.get("k_max", kind="number")
    k_teleop = ssec.get("teleop", kind="number")
    if k_min <= 0:
        raise ssec.err("k_min", f"must be positive [N/m], got {k_min}")
    if k_max <= k_min:
        raise ssec.err("k_max", f"must be above k_min = {k_min} [N/m], got {k_max}")
    if k_max > 1e5:  # (ecad187 took 1e300)
        raise ssec.err("k_max", f"must be at most 1e5 N/m (a hand's translational stiffness), got {k_max:g}")
    if not k_min <= k_teleop <= k_max:
        raise ssec.err("teleop", f"must lie in [k_min, k_max] = [{k_min}, {k_max}] N/m, got {k_teleop}")
    force_limit = math.inf
    if "force_limit" in ssec.table:
        force_limit = ssec.get("force_limit", kind="number")
        if not (math.isfinite(force_limit) and force_limit > 0):
            raise ssec.err("force_limit", f"must be a positive force [N], got {force_limit}")
    grasp_force_limit = math.inf
    if "grasp_force_limit" in ssec.table:
        grasp_force_limit = ssec.get("grasp_force_limit", kind="number")
        if not math.isfinite(force_limit):
            raise ssec.err("grasp_force_limit", "needs force_limit (the limit it rises back to after the grasp)")
        if not (math.isfinite(grasp_force_limit) and 0 < grasp_force_limit <= force_limit):
            raise ssec.err("grasp_force_limit", f"must be a positive force [N] no larger than force_limit = {force_limit}, got {grasp_force_limit}")
    rot_range = DEFAULT_ROTATIONAL_STIFFNESS
    if "rotational_stiffness" in root.table:
        rsec = root.get("rotational_stiffness", kind="table").only("k_min", "k_max")
        r_min = rsec.get("k_min", kind="number")
        r_max = rsec.get("k_max", kind="number")
        if r_min <= 0:
            raise rsec.err("k_min", f"must be positive [N·m/rad], got {r_min}")
        if r_max <= r_min:
            raise rsec.err("k_max", f"must be above k_min = {r_min} [N·m/rad], got {r_max}")
        rot_range = (r_min, r_max)

    for a in (q_default, tau_max, v_max, q_min, q_max):
        a.flags.writeable = False
    return Robot(
        name=name,
        source=path.resolve(),
        model=model,
        hands=tuple(hands),
        q_default=q_default,
        tau_max=tau_max,
        v_max=v_max,
        q_min=q_min,
        q_max=q_max,
        weights=MappingProxyType(weights),
        stiffness_range=(k_min, k_max),
        teleop_stiffness=k_teleop,
        rotational_stiffness_range=rot_range,
        hand_force_limit=float(force_limit),
        grasp_force_limit=float(grasp_force_limit),
        urdf_path=urdf,
        package_dirs=tuple(package_dirs),
        srdf_path=srdf,
        floating_base=floating,
        qp=MappingProxyType(qp),
        locked_joints=tuple(locked),
        q_locked=q_ref,
        full_model=full,
        description=description,
    )


def _set_symmetric_limit(model: pin.Model, kind: str, values: np.ndarray) -> None:
    """Set a symmetric effort or velocity limit, keeping pin 4's lower/upper arrays consistent.

    pin 4.1's URDF parser stores ``lowerEffortLimit = -effort`` but ``lowerVelocityLimit = +velocity``
    (a magnitude); we keep the same conventions.
    """
    values = np.array(values, dtype=float)
    if kind == "effort":
        model.effortLimit = values
        if hasattr(model, "upperEffortLimit"):
            model.upperEffortLimit = values
            model.lowerEffortLimit = -values
    else:
        model.velocityLimit = values
        if hasattr(model, "upperVelocityLimit"):
            model.upperVelocityLimit = values
            model.lowerVelocityLimit = values


def _references(model: pin.Model) -> dict[str, np.ndarray]:
    """The model's reference configurations (from the SRDF) as a plain dict of copies."""
    return {e.key(): np.array(e.data(), dtype=float) for e in model.referenceConfigurations}


def _joint_of_q(model: pin.Model, iq: int) -> str:
    for j in range(1, model.njoints):
        if model.joints[j].idx_q <= iq < model.joints[j].idx_q + model.joints[j].nq:
            return model.names[j]
    return f"q[{iq}]"


def _joint_of_v(model: pin.Model, iv: int) -> str:
    for j in range(1, model.njoints):
        if model.joints[j].idx_v <= iv < model.joints[j].idx_v + model.joints[j].nv:
            return model.names[j]
    return f"v[{iv}]"
