"""Valve turning: approach, grasp the handle, turn the valve, release, retract.

The valve frame (the scene's second frame) has its origin at the wheel's centre, z along the
axis towards the robot and x towards the handle at angle 0 (the robot's right when the scene is
not rotated), so turning by +θ lifts the handle. Every number comes from the task file.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .task import Keyframes, Scene, Task

FRAME = "valve"
#: the hand's orientation along the keyframe segments of a task with orientation (the oriented
#: demonstrator, :func:`teleassist.scenarios.oriented.oriented_valve_demonstrations`): approach and reach
#: the handle turning to the grip, hold, turn with the wheel, held through the release and the retract,
#: back to rest on the way home
ORIENTATION_SEGMENTS = ("approach", "approach", "grasp", "turn", "held", "held", "home")
#: [°] past the largest demonstrated angle: the valve there means the robot follows the operator
FOLLOW_MARGIN_DEG = 5.0
#: this kind's keys of the task file (beside teleassist.scenarios.task.KEYS)
KEYS = {
    "object": ("radius", "mass", "damping", "coulomb", "stiction", "inertia", "handle_length", "grasp"),
    "demonstrations": ("turn_deg",),
    "conditions.*": ("turn_deg",),
    "success": ("turn_tolerance_deg", "max_force"),
}


def base_rotation() -> np.ndarray:
    """Valve frame in the world for zero yaw/pitch: x = −y_w, y = z_w, z = −x_w (faces the robot)."""
    return np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def validate(task: "Task") -> None:
    r = task.reader
    if task.frame_names != ["robot", FRAME]:
        raise ConfigError(task.source, "frames", f"a valve task has frames ['robot', '{FRAME}'], got {task.frame_names}")
    if len(task.hands) != 1:
        raise ConfigError(task.source, "hands", f"a valve task uses one hand, got {task.hands}")
    for key in ("radius", "mass", "damping", "coulomb", "stiction"):
        r.number("object", key, positive=key in ("radius", "mass"), nonneg=True)
    if not r.number("object", "radius") <= 2.0:  # (1e300 overflowed in the scene's geometry on ecad187: an internal error)
        raise ConfigError(r.path, "object.radius", f"expected a valve's radius of at most 2 m, got {r.number('object', 'radius')!r}")
    if r.number("object", "stiction") < r.number("object", "coulomb"):
        raise ConfigError(task.source, "object.stiction", "must be >= object.coulomb")
    lo, hi = r.interval("demonstrations", "turn_deg")
    if not (0 < lo <= hi < 360 or -360 < lo <= hi < 0):  # negative: the other way (closing)
        raise ConfigError(task.source, "demonstrations.turn_deg", f"expected 0 < low <= high < 360 or -360 < low <= high < 0, got {[lo, hi]}")
    seg = r.vector("demonstrations", "segments", 7)
    if np.any(seg <= 0):
        raise ConfigError(task.source, "demonstrations.segments", "durations must be positive")
    for key in ("standoff", "start_noise", "via_noise"):
        r.number("demonstrations", key, nonneg=True)
    r.number("success", "turn_tolerance_deg", positive=True)
    r.number("success", "max_force", positive=True)
    for name, cond in task.conditions.items():
        if "turn_deg" in cond:
            v = cond["turn_deg"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < abs(v) < 360):
                raise ConfigError(task.source, f"conditions.{name}.turn_deg", f"expected a non-zero angle in (-360, 360) degrees, got {v!r}")
    for key in ("inertia", "handle_length"):
        if key in task.object:
            r.number("object", key, positive=True)
    grasp = task.object.get("grasp", "point")
    if grasp not in ("point", "weld"):
        raise ConfigError(task.source, "object.grasp", f"expected \"point\" (3-D, the hand turns freely about the handle) or \"weld\" (6-D), got {grasp!r}")


def scene_params(task: "Task", rng: np.random.Generator) -> dict:
    """Nominal parameters of an evaluation scene: the target turn is the demonstrated mean [rad]."""
    lo, hi = task.reader.interval("demonstrations", "turn_deg")
    return {"turn": math.radians(0.5 * (lo + hi))}


def demo_params(task: "Task", rng: np.random.Generator) -> dict:
    """Parameters of one demonstration: its turning angle is drawn from the task's interval [rad]."""
    lo, hi = task.reader.interval("demonstrations", "turn_deg")
    return {"turn": math.radians(rng.uniform(lo, hi))}


def make_valve(task: "Task", scene: "Scene"):
    from ..sim.objects import Valve

    o = task.object
    radius = float(o["radius"])
    mass = float(o["mass"])
    return Valve(
        pose=scene.pose(FRAME),
        radius=radius,
        mass=mass,
        inertia=float(o.get("inertia", mass * radius**2)),
        damping=float(o["damping"]),
        friction_dynamic=float(o["coulomb"]),
        friction_static=float(o["stiction"]),
        handle_length=float(o.get("handle_length", 0.1)),
        grasp=str(o.get("grasp", "point")),
    )


def objects(task: "Task", scene: "Scene") -> list:
    return [make_valve(task, scene)]


def handle_position(task: "Task", scene: "Scene", angle: float) -> np.ndarray:
    """World position of the handle's grasp point when the valve is at ``angle`` [rad] → [m]."""
    valve = make_valve(task, scene)
    h = valve.handles[0].placement
    return (valve.pose * pin.SE3(pin.utils.rotate("z", angle), np.zeros(3)) * h).translation


def keyframes(task: "Task", scene: "Scene", rest: np.ndarray, rng: np.random.Generator, speed: float) -> "Keyframes":
    from .task import Keyframes

    d = task.demo
    pose = scene.pose(FRAME)
    axis = pose.rotation[:, 2]
    theta = float(scene.params["turn"])
    standoff = float(d["standoff"])
    start_noise = float(d["start_noise"])
    via_noise = float(d["via_noise"])
    # the rim as a function of the angle (pure kinematics of the valve, no object built per point)
    valve = make_valve(task, scene)
    h = valve.handles[0].placement.translation
    r_h, z_h = float(np.hypot(h[0], h[1])), float(h[2])

    def handle(a: float) -> np.ndarray:
        return pose.act(np.array([r_h * math.cos(a), r_h * math.sin(a), z_h]))

    across = pose.rotation[:, :2] @ rng.normal(0.0, via_noise, 2)  # vary the approach across the axis
    start = rest[0] + rng.normal(0.0, start_noise, 3)
    home = rest[0] + rng.normal(0.0, start_noise, 3)
    pts = [
        start,
        handle(0.0) + standoff * axis + across,
        handle(0.0),
        handle(0.0),
        handle(theta),
        handle(theta),
        handle(theta) + standoff * axis,
        home,
    ]
    seg = np.asarray(d["segments"], dtype=float) * speed * rng.uniform(0.9, 1.1, 7)
    grip = np.array([0, 0, 1, 1, 0, 0, 0], dtype=float)
    arcs = {3: lambda s: handle(theta * s)}
    return Keyframes(np.array(pts)[:, None, :], seg, grip, arcs)


def keyframe_rotations(task: "Task", scene: "Scene") -> tuple[np.ndarray, dict]:
    """The hand's orientation along :func:`keyframes` for a task with orientation: (rotations
    (n, H, 3, 3) at the n key points, {segment: callable(s) -> (H, 3, 3)} on the turn's arc, s its
    minimum-jerk phase). The rest orientation (the robot's default posture) at the start and home,
    the scene's grip (:func:`teleassist.scenarios.oriented.grip_rotation` of
    :func:`~teleassist.scenarios.oriented.scene_grip`: rolled about the handle's axis as the wrist
    needs for the turn in this scene) from the pre-grasp
    point on (the gripper oriented before its last approach), turning with the handle along the rim
    (``R_v Rz(θ s) R_grip``), held at ``θ`` through the release and the retract."""
    from .oriented import grip_rotation, rest_rotation

    theta = float(scene.params["turn"])
    rest = rest_rotation(task)
    g0, g1 = grip_rotation(task, scene, 0.0), grip_rotation(task, scene, theta)
    rots = np.stack([rest, g0, g0, g0, g1, g1, g1, rest])[:, None]
    arcs = {3: lambda s: grip_rotation(task, scene, theta * float(s))[None]}
    return rots, arcs


def operator(task: "Task", scene: "Scene", rng: np.random.Generator, condition: dict, rest: Any):
    from .operator_factory import make_operator

    params = dict(scene.params)
    if "turn_deg" in condition:
        params["turn"] = math.radians(float(condition["turn_deg"]))
    intent = type(scene)(scene.frames, params, scene.range)
    return make_operator(task, intent, rng, condition, rest)


def target_turn(task: "Task", scene: "Scene", condition: dict | None = None) -> float:
    """The angle the trial must reach [rad]: the operator's if the condition changes it."""
    if condition and "turn_deg" in condition:
        return math.radians(float(condition["turn_deg"]))
    return float(scene.params["turn"])


def success(task: "Task", log: Any, scene: "Scene | None") -> dict:
    """The valve's own joint angle decides: |angle_end − target| ≤ tolerance and force below the bound."""
    from .metrics import common_metrics

    header = log.header
    target = float(header.get("target_turn", scene.params["turn"] if scene is not None else math.nan))
    angle = np.asarray(log["valve_angle"]).reshape(-1)
    tol = math.radians(task.reader.number("success", "turn_tolerance_deg"))
    max_force = task.reader.number("success", "max_force")
    m = common_metrics(log)
    final = float(angle[-1])
    reached = np.nonzero(np.abs(angle - target) <= tol)[0]
    ok_angle = abs(final - target) <= tol
    ok_force = m["peak_force"] <= max_force
    reason = "ok" if ok_angle and ok_force else ("angle" if not ok_angle else "force")
    t = np.asarray(log["t"])
    m.update(
        success=bool(ok_angle and ok_force),
        reason=reason,
        final_error=abs(math.degrees(final - target)),
        final_angle_deg=math.degrees(final),
        target_deg=math.degrees(target),
        completion_time=float(t[reached[0]]) if reached.size and ok_angle else math.nan,
    )
    if task.orientation:
        m.update(orientation_metrics(task, log, scene))
    lo, hi = task.reader.interval("demonstrations", "turn_deg")
    if math.degrees(target) > hi + FOLLOW_MARGIN_DEG and "intent_fired" in log and header.get("mode") == "shared":
        # override latency [s]: from the start of the persistent push (the disagreement test's
        # change point, assist_metrics' push_start) to the robot following the operator, the first
        # tick after it at which the valve is turned FOLLOW_MARGIN_DEG past the largest demonstrated
        # angle (where the model alone never takes it). inf: the push never made the robot follow
        # (the test did not fire, or fired and the valve did not get there); a failure, counted in
        # the median as the slowest. NaN: nothing to override (the valve got there without the test
        # firing). Shared mode only (teleoperation has no model to override).
        from .assist_metrics import push_start

        start = push_start(log)
        past = angle >= math.radians(hi + FOLLOW_MARGIN_DEG)
        if math.isfinite(start):
            follow = np.flatnonzero(past & (t >= start))
            m["override_latency"] = float(t[follow[0]] - start) if follow.size else math.inf
        else:
            m["override_latency"] = math.nan if past.any() else math.inf
    return m


_ROBOTS: dict = {}


def orientation_metrics(task: "Task", log: Any, scene: "Scene | None") -> dict:
    """A task with orientation (``[model] orientation = true``): how the hand was turned.

    * ``grasp_orientation_error`` [deg]: the largest, over the closes of the gripper on the handle, of
      the angle between the hand's orientation at the close and the grip the task defines for this
      scene there (:func:`teleassist.scenarios.oriented.grip_rotation` at the valve's angle then, of
      :func:`~teleassist.scenarios.oriented.scene_grip`: the habitual grip rolled about the handle's
      axis by as little as keeps the wrist off its stops over the turn in this scene -- the grip the
      demonstrations hold and the operators aim at); NaN when the hand never closed.
      ``grasp_orientation_error_first``: at the first close;
    * ``grasp_swing_error`` [deg]: the same largest error with its twist about the valve's axis left
      out (:func:`teleassist.scenarios.metrics.swing_angle`): the handle is symmetric about that axis,
      so this part does not depend on which roll the grip has (the scene's, the habitual one's or
      any other); what the roll adds is in ``grasp_orientation_error``;
    * ``wrist_margin`` [rad]: the wrist joints' (the three nearest the hand,
      :func:`teleassist.scenarios.metrics.wrist_joints`) closest approach to their position limits over
      the trial, ``wrist_margin_<joint>`` per joint; ``wrist_stop_ticks``: steps at which a wrist
      joint's end stop acted (the log header's ``joint_stop_ticks``);
    * ``peak_torque`` [N·m]: the largest interaction torque at the wrist (a weld transmits torque,
      a point grasp none).
    """
    from ..robot import load_robot
    from .metrics import grasp_orientation_errors, grasp_swing_errors, wrist_joints, wrist_metrics
    from .oriented import grip_rotation
    from .task import Scene

    header = log.header
    if scene is None:
        scene = Scene.from_dict(header["scene"])
    name = (header.get("robot") or {}).get("name") or task.robot
    if name not in _ROBOTS:
        _ROBOTS[name] = load_robot(name)
    robot = _ROBOTS[name]
    hands = list(header.get("hands", task.hands))
    h = task.hands[0]
    i = hands.index(h) if h in hands else 0
    angle = np.asarray(log["valve_angle"], dtype=float).reshape(-1)
    errors = grasp_orientation_errors(log, lambda k: grip_rotation(task, scene, float(angle[k])), i)
    out = {
        "grasp_orientation_error": float(errors.max()) if errors.size else math.nan,
        "grasp_orientation_error_first": float(errors[0]) if errors.size else math.nan,
    }
    axis = scene.pose(FRAME).rotation[:, 2].copy()
    swing = grasp_swing_errors(log, lambda k: grip_rotation(task, scene, float(angle[k])), lambda k: axis, i)
    out["grasp_swing_error"] = float(swing.max()) if swing.size else math.nan
    joints = wrist_joints(robot.model, robot.hand(h).frame_id)
    out.update(wrist_metrics(log, header, robot, joints))
    return out
