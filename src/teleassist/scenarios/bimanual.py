"""Bimanual reaching: both hands take the two handles of a box and lift it.

The box frame (the scene's second frame) has its origin at the box's centre, x forward, y towards
the left handle. The two hands are one D = 6 state ``[x_left, x_right]`` so the model learns their
coordination. Every number comes from the task file.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .task import Keyframes, Scene, Task

FRAME = "box"
#: both hands' orientations along the keyframe segments of a task with orientation (the oriented
#: demonstrator, :func:`teleassist.scenarios.oriented.oriented_box_demonstrations`): approach and reach the
#: handles turning to the grips, hold, lift and hold with the grips kept relative to the box
ORIENTATION_SEGMENTS = ("approach", "approach", "grasp", "held", "held")


def base_rotation() -> np.ndarray:
    return np.eye(3)

#: this kind's keys of the task file (beside teleassist.scenarios.task.KEYS)
KEYS = {
    "object": ("size", "handle_offset", "mass", "grasp"),
    "demonstrations": ("lift", "shift", "shift_axes"),
    "success": ("lift", "max_force", "place_tolerance"),
}


def validate(task: "Task") -> None:
    r = task.reader
    if task.frame_names != ["robot", FRAME]:
        raise ConfigError(task.source, "frames", f"a bimanual task has frames ['robot', '{FRAME}'], got {task.frame_names}")
    if task.hands != ["left", "right"]:
        raise ConfigError(task.source, "hands", f"a bimanual task uses ['left', 'right'], got {task.hands}")
    size = r.vector("object", "size", 3)
    if np.any(size <= 0):
        raise ConfigError(task.source, "object.size", "sizes must be positive")
    off = r.number("object", "handle_offset", positive=True)
    if off < 0.5 * size[1]:
        raise ConfigError(task.source, "object.handle_offset", f"must be at least half the box's y size ({0.5 * size[1]})")
    r.number("object", "mass", positive=True)
    seg = r.vector("demonstrations", "segments", 5)
    if np.any(seg <= 0):
        raise ConfigError(task.source, "demonstrations.segments", "durations must be positive")
    for key in ("standoff", "lift", "start_noise", "via_noise"):
        r.number("demonstrations", key, nonneg=True)
    shift = r.vector("demonstrations", "shift", 2, [0.0, 0.0])
    if np.hypot(*shift) > 0.3:
        raise ConfigError(task.source, "demonstrations.shift", f"expected a horizontal shift of at most 0.3 m, got {shift.tolist()}")
    if task.demo.get("shift_axes", "world") not in ("world", "box"):
        raise ConfigError(task.source, "demonstrations.shift_axes", f"expected 'world' or 'box', got {task.demo['shift_axes']!r}")
    if "place_tolerance" in task.success_settings:
        r.number("success", "place_tolerance", positive=True)
    r.number("success", "lift", positive=True)
    r.number("success", "max_force", positive=True)
    if task.object.get("grasp", "weld") not in ("point", "weld"):
        raise ConfigError(task.source, "object.grasp", f"expected 'point' or 'weld', got {task.object['grasp']!r}")


def scene_params(task: "Task", rng: np.random.Generator) -> dict:
    return {}


def demo_params(task: "Task", rng: np.random.Generator) -> dict:
    return {}


def make_box(task: "Task", scene: "Scene"):
    from ..sim.objects import BimanualBox

    o = task.object
    size = tuple(float(s) for s in o["size"])
    return BimanualBox(
        pose=scene.pose(FRAME),
        size=size,
        mass=float(o["mass"]),
        handle_offset=float(o["handle_offset"]) - 0.5 * size[1],
        grasp=str(o.get("grasp", "weld")),
    )


def objects(task: "Task", scene: "Scene") -> list:
    return [make_box(task, scene)]


def handle_positions(task: "Task", scene: "Scene") -> np.ndarray:
    """World positions (2, 3) of the left and right handles at rest [m]."""
    box = make_box(task, scene)
    return np.stack([(box.pose * h.placement).translation for h in box.handles])


def place_shift(task: "Task", scene: "Scene") -> np.ndarray:
    """Where the box goes once held, horizontally, relative to where it stood: (2,) [m, world x, y].
    ``demonstrations.shift`` [dx, dy] is along the world's x, y (``shift_axes = "world"``, the
    default) or along the box's own x, y (``"box"``: y towards its left handle, so a place "10 cm
    to the left" turns with the box's yaw; the box frame of the TP-GMM then sees the same end point
    in every scene, where a world shift spreads it by ±shift·sin(yaw) across scenes)."""
    shift = np.asarray(task.demo.get("shift", [0.0, 0.0]), dtype=float)
    if task.demo.get("shift_axes", "world") == "box":
        R = scene.pose(FRAME).rotation
        shift = (R[:, 0] * shift[0] + R[:, 1] * shift[1])[:2]
    return shift


def keyframes(task: "Task", scene: "Scene", rest: np.ndarray, rng: np.random.Generator, speed: float) -> "Keyframes":
    from .task import Keyframes

    d = task.demo
    pose = scene.pose(FRAME)
    y = pose.rotation[:, 1]
    handles = handle_positions(task, scene)
    outward = np.stack([y, -y])  # left handle is at +y
    standoff = float(d["standoff"])
    # where the box goes once held: up by `lift` and across by `shift` (world x, y) [m]
    shift = place_shift(task, scene)
    lift = np.array([shift[0], shift[1], float(d["lift"])])
    start = rest + rng.normal(0.0, float(d["start_noise"]), rest.shape)
    pre = handles + standoff * outward + rng.normal(0.0, float(d["via_noise"]), (2, 3)) * np.array([1.0, 0.3, 1.0])
    pts = np.stack([start, pre, handles, handles, handles + lift, handles + lift])
    seg = np.asarray(d["segments"], dtype=float) * speed * rng.uniform(0.9, 1.1, 5)
    grip = np.array([0, 0, 1, 1, 1], dtype=float)
    return Keyframes(pts, seg, grip)


def keyframe_rotations(task: "Task", scene: "Scene") -> tuple[np.ndarray, dict]:
    """Both hands' orientations along :func:`keyframes` for a task with orientation: (rotations
    (6, 2, 3, 3) at the key points, {} (no arcs)). Each hand's rest orientation (the robot's default
    posture) at the start, its grip on its handle (:func:`teleassist.scenarios.oriented.box_grip_rotations`
    of the scene's box) from the pre-grasp point on (the gripper oriented before its last approach),
    kept through the lift (the box translates: the grip turns with the box, which does not turn)."""
    from .oriented import _hand_rest_rotation, box_grip_rotations

    rest = np.stack([_hand_rest_rotation(task, h) for h in task.hands])
    g = box_grip_rotations(task, scene.pose(FRAME).rotation)
    return np.stack([rest, g, g, g, g, g]), {}


def orientation_metrics(task: "Task", log: Any, scene: "Scene | None") -> dict:
    """A box task with orientation (``[model] orientation = true``): how the hands were turned, per hand
    and the worst over the hands.

    * ``grasp_orientation_error_<hand>`` [deg]: the largest, over the closes of the hand's gripper, of
      the angle between the hand's orientation at the close and its grip on its handle at the box's
      orientation then (:func:`teleassist.scenarios.oriented.box_grip_rotations` of the logged box
      quaternion); ``grasp_orientation_error``: the largest over the hands (NaN when no hand closed);
      ``grasp_orientation_error_first``: the worst hand's at its first close;
    * ``grasp_swing_error`` (``_<hand>``) [deg]: the same with its twist about the handle's bar (the
      box's x axis, the bar's axis of symmetry) left out (:func:`teleassist.scenarios.metrics.swing_angle`);
    * ``wrist_margin`` [rad]: both wrists' (the three joints nearest each hand,
      :func:`teleassist.scenarios.metrics.wrist_joints`) closest approach to their position limits,
      ``wrist_margin_<joint>`` per joint; ``wrist_stop_ticks``: steps at which a wrist end stop acted;
    * ``peak_torque`` [N·m]: the largest interaction torque at a wrist (the weld passes the box's moment).
    """
    from ..robot import load_robot
    from .metrics import grasp_orientation_errors, grasp_swing_errors, wrist_joints, wrist_metrics
    from .oriented import box_grip_rotations

    header = log.header
    name = (header.get("robot") or {}).get("name") or task.robot
    robot = _ROBOTS.get(name)
    if robot is None:
        robot = _ROBOTS[name] = load_robot(name)
    hands = list(header.get("hands", task.hands))
    quat = np.asarray(log["box_quaternion"], dtype=float)  # (N, 4) x, y, z, w

    def box_rotation(k: int) -> np.ndarray:
        x, y, z, w = quat[k]
        return np.array(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())

    out: dict = {}
    worst, worst_first, worst_swing = math.nan, math.nan, math.nan
    joints: list[int] = []
    for hi, h in enumerate(task.hands):
        i = hands.index(h) if h in hands else hi
        errors = grasp_orientation_errors(log, lambda k: box_grip_rotations(task, box_rotation(k))[hi], i)
        swing = grasp_swing_errors(log, lambda k: box_grip_rotations(task, box_rotation(k))[hi], lambda k: box_rotation(k)[:, 0], i)
        e = float(errors.max()) if errors.size else math.nan
        s = float(swing.max()) if swing.size else math.nan
        out[f"grasp_orientation_error_{h}"] = e
        out[f"grasp_swing_error_{h}"] = s
        if errors.size and not (e <= worst):
            worst, worst_first = e, float(errors[0])
        if swing.size and not (s <= worst_swing):
            worst_swing = s
        joints += wrist_joints(robot.model, robot.hand(h).frame_id)
    out.update(grasp_orientation_error=worst, grasp_orientation_error_first=worst_first, grasp_swing_error=worst_swing)
    out.update(wrist_metrics(log, header, robot, joints))
    return out


_ROBOTS: dict = {}


def operator(task: "Task", scene: "Scene", rng: np.random.Generator, condition: dict, rest: Any):
    from .operator_factory import make_operator

    return make_operator(task, scene, rng, condition, rest)


def success(task: "Task", log: Any, scene: "Scene | None") -> dict:
    """Both hands hold the box and it rose by the task's ``success.lift`` at the end."""
    from .metrics import common_metrics

    m = common_metrics(log)
    pose = np.asarray(log["box_position"])
    rise = pose[:, 2] - pose[0, 2]
    grasped = np.asarray(log["grasped"]).astype(bool)
    both = grasped.all(axis=1)
    need = task.reader.number("success", "lift")
    ok_lift = bool(both[-1] and rise[-1] >= need)
    place_error = math.nan
    if "shift" in task.demo:  # a place beside the start: the box must end there (horizontally)
        shift = np.asarray(task.demo["shift"], dtype=float) if scene is None else place_shift(task, scene)
        place_error = float(np.linalg.norm(pose[-1, :2] - pose[0, :2] - shift))
        tol = task.reader.number("success", "place_tolerance", 0.04)
        ok_lift = ok_lift and place_error <= tol
    ok_force = m["peak_force"] <= task.reader.number("success", "max_force")
    t = np.asarray(log["t"])
    done = np.nonzero(both & (rise >= need))[0]
    m.update(
        success=bool(ok_lift and ok_force),
        reason="ok" if ok_lift and ok_force else ("lift" if not ok_lift else "force"),
        final_error=float(max(0.0, need - rise[-1])),
        lift=float(rise[-1]),
        place_error=place_error,
        completion_time=float(t[done[0]]) if done.size and ok_lift else math.nan,
    )
    if getattr(task, "orientation", False):
        m.update(orientation_metrics(task, log, scene))
    return m
