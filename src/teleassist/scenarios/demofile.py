"""Demonstrations on disk, and demonstrations from recorded runs (learning from teleoperation).

``save_demonstrations(demos, path)`` / ``load_demonstrations(path, task)``: one ``.npz`` of named
arrays (``t_<i>``, ``states_<i>``, ``grip_<i>``, ``A_<i>`` (P, d, d), ``b_<i>`` (P, d)) plus a JSON
header (task, frames, layout), no pickle. ``demonstrations_from_log(task, log)``: a teleoperated
run's log turned into a demonstration of the task: the task's hands' positions and velocities
(world), the frames from the run's scene, the gripper from the grasp flags, resampled to the task's
``dt``. So a user can demonstrate by teleoperation and then get assistance.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from ..files import load_npz, save_npz
from ..frames import Frame
from .task import Scene, Task, TaskDemonstration

__all__ = ["demonstrations_from_log", "load_demonstrations", "save_demonstrations"]


def save_demonstrations(demos: Sequence[TaskDemonstration], path: str | Path) -> Path:
    """Write demonstrations (static frames) to ``path`` (.npz)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    scenes = []
    for i, d in enumerate(demos):
        if not all(f.is_static for f in d.frames):
            raise InputError(f"{d.name}: only demonstrations with static frames can be saved")
        arrays[f"t_{i}"] = np.asarray(d.t)
        arrays[f"states_{i}"] = np.asarray(d.states)
        arrays[f"grip_{i}"] = np.asarray(getattr(d, "grip", np.zeros(d.n_steps)))
        arrays[f"A_{i}"] = np.stack([f.A for f in d.frames])
        arrays[f"b_{i}"] = np.stack([f.b for f in d.frames])
        scene = getattr(d, "scene", None)
        scenes.append(scene.to_dict() if scene is not None else None)
    header = {
        "n": len(demos),
        "frames": [f.name for f in demos[0].frames] if demos else [],
        "layout": [demos[0].layout.n_hands, demos[0].layout.dim, demos[0].layout.order] if demos else None,
        "scenes": scenes,
    }
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    return save_npz(path, dict(header=np.array(json.dumps(header)), **arrays))


def load_demonstrations(path: str | Path, task: Task) -> list[TaskDemonstration]:
    """Read demonstrations written by :func:`save_demonstrations` for ``task``."""
    path = Path(path)
    z = load_npz(path, "demonstrations file (.npz)")
    try:
        header = json.loads(str(z["header"]))
        n = int(header["n"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: not a demonstrations file ({type(err).__name__}: {err})") from None
    if n < 1:
        raise InputError(f"{path}: holds no demonstration")
    demos = []
    for i in range(n):
        try:
            A, b = z[f"A_{i}"], z[f"b_{i}"]
            t, states, grip = z[f"t_{i}"], z[f"states_{i}"], z[f"grip_{i}"]
        except KeyError as err:
            raise InputError(f"{path}: demonstration {i} is incomplete ({err})") from None
        if states.shape[1] != task.layout.size:
            raise InputError(f"{path}: demonstration {i} has states of size {states.shape[1]}; {task.name} needs {task.layout.size}")
        frames = [Frame(A[j], b[j], name=n) for j, n in enumerate(task.frame_names)]
        sd = header["scenes"][i]
        scene = Scene.from_dict(sd) if sd else Scene({})
        demos.append(TaskDemonstration(t, states, frames, layout=task.layout, name=f"{path.name}[{i}]", grip=grip, scene=scene))
    return demos


def demonstrations_from_log(task: Task, log: Any) -> list[TaskDemonstration]:
    """One demonstration of ``task`` from a run's log (a ``Log`` or a path to one)."""
    from ..sim import Log

    if not hasattr(log, "header"):
        log = Log.load(log)
    header = log.header
    if "scene" not in header:
        raise InputError("log: no 'scene' in its header (not a run of a task?)")
    hands = list(header.get("hands", []))
    try:
        idx = [hands.index(h) for h in task.hands]
    except ValueError:
        raise InputError(f"log: hands {hands} do not include the task's {task.hands}") from None
    t = np.asarray(log["t"], dtype=float)
    step = max(1, int(round(task.model.dt / float(np.median(np.diff(t))))))
    sel = slice(0, None, step)
    x = np.asarray(log["hand_pos"])[sel][:, idx].reshape(-1, 3 * len(idx))
    v = np.asarray(log["hand_vel"])[sel][:, idx].reshape(-1, 3 * len(idx))
    grip = np.asarray(log["grasped"])[sel][:, idx].any(axis=1).astype(float)
    scene = Scene.from_dict(header["scene"])
    tt = t[sel] - t[0]
    return [
        TaskDemonstration(tt, np.hstack([x, v]), task.frames_for(scene), layout=task.layout, name=f"log seed {header.get('seed')}", grip=grip, scene=scene)
    ]
