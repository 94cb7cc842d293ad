"""Operators for a task's scene and an evaluation condition (from the task file).

:func:`make_operator` picks the kind the condition names (``operator = "reacting" | "scripted" |
"passive" | "absent"``, default ``"reacting"``): :func:`reacting_operator` (a simulated person in
closed loop, :mod:`teleassist.sim.person`), :func:`scripted_operator` (open-loop waypoints), or a
passive / absent one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .task import Scene, Task

__all__ = ["make_operator", "person_intent", "reacting_operator", "scripted_operator"]

#: goal tolerances of the reacting operator's intent [m]: where the gripper must close (the world
#: engages a grasp within 3 cm), along a turn and where it opens (about the task's 15° at a 0.1 m
#: rim), and at via / final points (a person does not aim a pre-grasp or a rest pose precisely)
_TOL_GRASP, _TOL_ARC, _TOL_VIA, _TOL_END = 0.012, 0.025, 0.03, 0.04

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
    rots, arc_rots = _keyframe_rotations(task, intent, n)
    intent_wps: dict[str, list] = {h: [] for h in task.hands}
    for i in range(n - 1):
        # on reaching point i+1 the operator asks for the gripper state of the segment it has just
        # done: a grasp hold (gripper closed, hand still at the handle) ends with the gripper closed,
        # a release hold with it open. So the hand has settled before the gripper changes.
        grasp = bool(kf.grip[i] > 0.5)
        if i in kf.arcs:
            pieces = [kf.arcs[i]((k + 1) / _ARC_PIECES).reshape(len(task.hands), 3) for k in range(_ARC_PIECES)]
            for k, p in enumerate(pieces):
                R = arc_rots[i]((k + 1) / _ARC_PIECES) if i in arc_rots else None
                for hi_, h in enumerate(task.hands):
                    intent_wps[h].append(Waypoint(p[hi_], kf.durations[i] / _ARC_PIECES, grasp=grasp if k == _ARC_PIECES - 1 else None,
                                                  rotation=None if R is None else R[hi_]))
            continue
        for hi_, h in enumerate(task.hands):
            intent_wps[h].append(Waypoint(kf.points[i + 1, hi_], kf.durations[i], grasp=grasp,
                                          rotation=None if rots is None else rots[i + 1, hi_]))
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


def _keyframe_rotations(task: "Task", intent: "Scene", n: int):
    """(rotations (n, H, 3, 3) at the key points, {segment: callable(s) -> (H, 3, 3)}) of a task with
    orientation (``[model] orientation = true``, its kind's ``keyframe_rotations``); (None, {}) for a
    positions-only task (its operators send no orientation)."""
    if not getattr(task, "orientation", False):
        return None, {}
    if not hasattr(task.impl, "keyframe_rotations"):
        raise ConfigError(task.source, "model.orientation", f"a {task.kind} task has no scripted orientation yet")
    rots, arcs = task.impl.keyframe_rotations(task, intent)
    if rots.shape[0] != n:
        raise ConfigError(task.source, "model.orientation", f"{rots.shape[0]} key orientations for {n} key points")
    return rots, arcs


def make_operator(task: "Task", intent: "Scene", rng: np.random.Generator, condition: dict, rest: Any):
    """The operator of kind ``condition["operator"]`` (default ``"reacting"``) for ``intent`` (the
    scene as the operator wants it done)."""
    kind = condition.get("operator", "reacting")
    if kind == "scripted":
        return scripted_operator(task, intent, rng, condition, rest)
    if kind in ("passive", "absent"):
        from ..sim.person import AbsentOperator, PassiveOperator

        settings = dict(task.person_settings)
        settings.update({k: v for k, v in condition.items() if k in ("variance", "dropouts")})
        cls = PassiveOperator if kind == "passive" else AbsentOperator
        return cls(task.hands, variance=float(settings.get("variance", 1e-4)), dropouts=[tuple(d) for d in settings.get("dropouts", [])])
    if kind == "reacting":
        return reacting_operator(task, intent, rng, condition, rest)
    raise ConfigError(task.source, "conditions.operator", f"unknown operator kind {kind!r}")


def person_intent(task: "Task", intent: "Scene", rng: np.random.Generator, rest: Any = None) -> list:
    """The reacting operator's goals for ``intent``: the task's scripted key points in order (holds
    merged), curved segments (the valve's rim) as ``_ARC_PIECES`` goals, each goal asking for the
    gripper state of the segment that ends there."""
    from ..sim.person import Goal

    rest = task.rest_positions() if rest is None else np.asarray(rest, dtype=float)
    kf = task.keyframes(intent, rest, rng, speed=1.0)
    n = kf.points.shape[0]
    rots, arc_rots = _keyframe_rotations(task, intent, n)
    # (positions (H, 3), grasp, on an arc, rotations (H, 3, 3) or None)
    raw: list[tuple[np.ndarray, bool, bool, np.ndarray | None]] = []
    for i in range(n - 1):
        grasp = bool(kf.grip[i] > 0.5)
        if i in kf.arcs:
            for k in range(_ARC_PIECES):
                s = (k + 1) / _ARC_PIECES
                raw.append((np.asarray(kf.arcs[i](s), float).reshape(len(task.hands), 3), grasp, True,
                            arc_rots[i](s) if i in arc_rots else None))
        else:
            raw.append((kf.points[i + 1].copy(), grasp, False, None if rots is None else rots[i + 1]))
    if len(raw) > 2 and not raw[-1][1] and not raw[-2][1]:
        raw = raw[:-1]  # the way home after the task is done is not part of what the person wants
    merged: list[list] = []
    for pos, grasp, arc, rot in raw:  # a hold (same point) only changes the gripper: one goal
        if merged and np.max(np.abs(merged[-1][0] - pos)) < 1e-4:
            merged[-1][1] = grasp
            continue
        merged.append([pos, grasp, arc, rot])
    goals = []
    prev = False
    for k, (pos, grasp, arc, rot) in enumerate(merged):
        last = k == len(merged) - 1
        if grasp != prev:
            tol, via = (_TOL_GRASP if grasp else _TOL_ARC), False
        elif arc:
            tol, via = _TOL_ARC, False
        else:
            tol, via = (_TOL_END, False) if last else (_TOL_VIA, True)
        if rot is None:
            goals.append(Goal({h: pos[i] for i, h in enumerate(task.hands)}, grasp, tol, via))
        else:  # a task with orientation: the person also turns the wrist (the grip, along the rim)
            goals.append(Goal({h: pos[i] for i, h in enumerate(task.hands)}, grasp, tol, via,
                              rotations={h: rot[i] for i, h in enumerate(task.hands)}))
        prev = grasp
    return goals


#: [m/s] upper bound of the simulated person's device speed: ISO 10218-1 (2011) §5.6 limits an
#: operator-guided robot's tool speed to 250 mm/s in reduced-speed (manual) mode
_ISO_REDUCED_SPEED = 0.25


_SPEEDS: dict = {}  # task file content (or path) -> demonstrated speed [m/s]


def demonstrated_speed(task: "Task") -> float:
    """The reacting operator's peak device speed for ``task`` [m/s]: the median over the task's
    demonstrations of their peak hand speed (how fast the people who demonstrated the task moved
    this robot; a simulated teleoperator faster than its demonstrators would contradict them),
    at most ISO 10218-1's reduced speed, 0.25 m/s."""
    key = task.fingerprint() if hasattr(task, "fingerprint") else str(task.source)
    if key not in _SPEEDS:
        D = 3 * len(task.hands)
        demos = task.demonstrations(task.demo_count, np.random.default_rng(0))
        peaks = [np.linalg.norm(d.states[:, D:].reshape(d.states.shape[0], -1, 3), axis=-1).max() for d in demos]
        _SPEEDS[key] = float(min(np.median(peaks), _ISO_REDUCED_SPEED))
    return _SPEEDS[key]


def reacting_operator(task: "Task", intent: "Scene", rng: np.random.Generator, condition: dict, rest: Any):
    """A :class:`~teleassist.sim.person.ReactingOperator` whose intent is :func:`person_intent` of
    ``intent``, with the task's ``[person]`` settings overridden by the ``condition``'s."""
    from ..sim.person import ReactingOperator
    from .task import _PERSON_KEYS

    settings = dict(task.person_settings)
    settings.update({k: v for k, v in condition.items() if k in _PERSON_KEYS})
    goals = person_intent(task, intent, rng, rest)
    kwargs = {k: (float(v) if k not in ("engagement", "dropouts") else v) for k, v in settings.items()}
    if "max_speed" not in kwargs:
        kwargs["max_speed"] = demonstrated_speed(task)
    kwargs["dropouts"] = [tuple(d) for d in settings.get("dropouts", [])]
    return ReactingOperator(goals, task.hands, rng=rng, **kwargs)
