"""Bimanual reaching: both hands take the two handles of a box and lift it.

The box frame (the scene's second frame) has its origin at the box's centre, x forward, y towards
the left handle. The two hands are one D = 6 state ``[x_left, x_right]`` so the model learns their
coordination. Every number comes from the task file.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .task import Keyframes, Scene, Task

FRAME = "box"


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
    return m
