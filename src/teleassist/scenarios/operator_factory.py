"""Scripted operators for a task's scene and an evaluation condition (from the task file)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .task import Scene, Task

__all__ = ["scripted_operator"]

_ARC_PIECES = 4  # a curved segment of the intent is given to the operator as this many via points


def scripted_operator(task: "Task", intent: "Scene", rng: np.random.Generator, condition: dict, rest: Any):
    """A :class:`~teleassist.sim.operators.ScriptedOperator` whose intent is the task's scripted
    motion for ``intent`` (the scene as the operator wants it done), with the task's ``[operator]``
    settings overridden by the ``condition``'s (noise, tremor, latency, dropouts)."""
    from ..sim.operators import ScriptedOperator, Waypoint

    settings = dict(task.operator_settings)
    settings.update({k: v for k, v in condition.items() if k in ("noise", "tremor", "latency", "dropouts", "speed", "bias")})
    speed = settings.get("speed", [1.0, 1.0])
    try:
        lo, hi = (float(s) for s in speed) if isinstance(speed, list) else (float(speed), float(speed))
    except (TypeError, ValueError):
        raise ConfigError(task.source, "operator.speed", f"expected [low, high], got {speed!r}") from None
    rest = task.rest_positions() if rest is None else np.asarray(rest, dtype=float)
    kf = task.keyframes(intent, rest, rng, speed=rng.uniform(lo, hi))
    n = kf.points.shape[0]
    intent_wps: dict[str, list] = {h: [] for h in task.hands}
    for i in range(n - 1):
        # on reaching point i+1 the operator asks for the gripper state of the segment it has just
        # done: a grasp hold (gripper closed, hand still at the handle) ends with the gripper closed,
        # a release hold with it open. So the hand has settled before the gripper changes.
        grasp = bool(kf.grip[i] > 0.5)
        if i in kf.arcs:
            pieces = [kf.arcs[i]((k + 1) / _ARC_PIECES).reshape(len(task.hands), 3) for k in range(_ARC_PIECES)]
            for k, p in enumerate(pieces):
                for hi_, h in enumerate(task.hands):
                    intent_wps[h].append(Waypoint(p[hi_], kf.durations[i] / _ARC_PIECES, grasp=grasp if k == _ARC_PIECES - 1 else None))
            continue
        for hi_, h in enumerate(task.hands):
            intent_wps[h].append(Waypoint(kf.points[i + 1, hi_], kf.durations[i], grasp=grasp))
    dropouts = [tuple(d) for d in settings.get("dropouts", [])]
    return ScriptedOperator(
        intent_wps,
        rng=rng,
        noise=float(settings.get("noise", 0.0)),
        tremor=float(settings.get("tremor", 0.0)),
        latency=float(settings.get("latency", 0.0)),
        dropouts=dropouts,
        variance=float(settings.get("variance", 1e-4)),
        start={h: kf.points[0, i] for i, h in enumerate(task.hands)},
    )
