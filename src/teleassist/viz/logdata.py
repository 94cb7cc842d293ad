"""Reading a run's log for the viewer and the plots: arrays by name, header, which hands are which.

A log is a ``teleassist.sim.log.Log`` (``log[name]``, ``log.keys()``, ``log.header``) or a plain
mapping of arrays (with an optional ``"header"`` entry). The simulator logs the robot's hands
(``hand_pos (N, H, 3)``, ``cmd_pos``) for every hand in ``header["hands"]``; the controller's internals
(``stiffness``, ``plan_target``...) cover only the hands the task controls, named by
``header["controlled_hands"]`` or, failing that, by the task file's ``hands``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from teleassist.errors import InputError

__all__ = ["get", "get_any", "header_of", "keys_of", "hand_names", "controlled_hands", "ALIASES"]

# Names the viewer and the plots look for, first present wins.
ALIASES = {
    "command_pos": ("cmd_pos", "command_pos"),
    "plan_mean": ("plan_mean", "plan_target"),
    "plan_std": ("plan_std",),
    "plan_cov": ("plan_cov",),
}


def get(log: Any, name: str) -> np.ndarray | None:
    """Array ``name`` of the log, or None when it has none."""
    if isinstance(log, Mapping):
        value = log.get(name)
    else:
        try:
            value = log[name]
        except (KeyError, TypeError, IndexError):
            value = getattr(log, name, None) if not hasattr(log, "keys") else None
    if value is None or isinstance(value, Mapping):
        return None
    return np.asarray(value)


def get_any(log: Any, key: str) -> np.ndarray | None:
    for name in ALIASES.get(key, (key,)):
        value = get(log, name)
        if value is not None:
            return value
    return None


def header_of(log: Any) -> dict:
    header = getattr(log, "header", None)
    if header is None and isinstance(log, Mapping):
        header = log.get("header")
    return dict(header) if isinstance(header, Mapping) else {}


def keys_of(log: Any) -> list[str]:
    try:
        return [k for k in log.keys() if k != "header"]
    except AttributeError:
        return []


def hand_names(log: Any, n: int, robot: Any = None) -> tuple[str, ...]:
    """Names of the ``n`` hands of ``hand_pos``: the header's ``hands``, the robot's, or ``hand_i``."""
    header = header_of(log)
    names = header.get("hands")
    if isinstance(names, Sequence) and not isinstance(names, str) and len(names) == n:
        return tuple(str(x) for x in names)
    robot_hands = tuple(getattr(h, "name", str(h)) for h in getattr(robot, "hands", ()))
    if len(robot_hands) == n:
        return robot_hands
    return tuple(f"hand_{i}" for i in range(n))


def controlled_hands(log: Any, all_hands: Sequence[str], n: int, array: str = "stiffness") -> list[int]:
    """Indices into ``all_hands`` of the ``n`` hands a controller array (``array``) covers."""
    all_hands = list(all_hands)
    if n == len(all_hands):
        return list(range(n))
    header = header_of(log)
    names = header.get("controlled_hands")
    if names is None and (header.get("task_source") or header.get("task")):
        try:
            from teleassist.scenarios.task import load_task

            names = list(load_task(header.get("task_source") or header["task"]).hands)
        except Exception:  # a log from elsewhere: the task file may not be here
            names = None
    if names is not None and len(names) == n and all(x in all_hands for x in names):
        return [all_hands.index(x) for x in names]
    raise InputError(
        f"log array '{array}' covers {n} hand(s) but the log has {len(all_hands)} ({all_hands}) and its header "
        "names no 'controlled_hands' (nor a task whose 'hands' say which)"
    )


def expand_to_hands(value: np.ndarray, index: Sequence[int], n_hands: int) -> np.ndarray:
    """``value (N, n, ...)`` placed at hands ``index`` of an ``(N, n_hands, ...)`` array, NaN elsewhere."""
    out = np.full((value.shape[0], n_hands) + value.shape[2:], np.nan)
    out[:, list(index)] = value
    return out
