"""The page's WebSocket messages: validated here, before anything reaches the simulation.

Every message from a page is one JSON text frame of at most :data:`MAX_MESSAGE` bytes::

    {"type": "input", "seq": 12, "stamp": 1765870000123.4, "clutch": true, "axes": [0.0, 1.0, 0.0]}
    {"type": "grasp", "seq": 13, "close": true}
    {"type": "mode", "mode": "teleop" | "shared" | "autonomous"}
    {"type": "reset", "seed": 7}            (seed optional: the next one)
    {"type": "take"}                         (a watching page asks for control when it is free)

``seq`` an integer, ``stamp`` the page's wall-clock time of the key press [ms since the epoch]
(optional; only for the latency measurement), ``axes`` the rate direction in the world frame
(norm ≤ 1 + 1e-3, rescaled to 1). Anything else is *rejected*: :func:`parse` raises :class:`Rejected` with one of
:data:`REASONS`, the server counts it and goes on. Nothing here raises anything else, whatever the
bytes (``tests/test_console.py`` throws garbage at it).
"""

from __future__ import annotations

import json
import math

from ..control.sharing import MODES

__all__ = ["MAX_MESSAGE", "REASONS", "Rejected", "parse"]

MAX_MESSAGE = 2048  # [bytes] the largest message a page sends is about 150 bytes
MAX_SEED = 2**31 - 1

# malformed: not JSON, not an object, unknown type, missing or ill-typed field; nonfinite: NaN/inf;
# out_of_range: |axes| > 1, a seed outside [0, 2^31); too_large: more than MAX_MESSAGE bytes;
# binary: a binary frame; not_controller: a control message from a watching page; flood: more
# messages than the server's rate limit.
REASONS = ("malformed", "nonfinite", "out_of_range", "too_large", "binary", "not_controller", "flood")


class Rejected(Exception):
    """A message that is not passed on; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _number(x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise Rejected("malformed")
    x = float(x)
    if not math.isfinite(x):
        raise Rejected("nonfinite")
    return x


def _integer(x) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise Rejected("malformed")
    return x


def _bool(x) -> bool:
    if not isinstance(x, bool):
        raise Rejected("malformed")
    return x


def _constant(name: str):
    raise Rejected("nonfinite")  # json.loads would turn NaN / Infinity into floats


def parse(message) -> tuple[dict, int | None, float | None]:
    """``(event, seq, stamp_ms)`` from one WebSocket message (``str`` or ``bytes``).

    ``event`` is what :class:`~teleassist.console.operator.ConsoleOperator` takes (``"take"`` is
    for the server). Raises :class:`Rejected`.
    """
    if isinstance(message, (bytes, bytearray, memoryview)):
        raise Rejected("binary")
    if not isinstance(message, str):
        raise Rejected("malformed")
    if len(message) > MAX_MESSAGE:
        raise Rejected("too_large")
    try:
        msg = json.loads(message, parse_constant=_constant)
    except Rejected:
        raise
    except Exception:  # ValueError, RecursionError on absurd nesting, ...
        raise Rejected("malformed") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise Rejected("malformed")
    kind = msg["type"]
    seq = _integer(msg["seq"]) if "seq" in msg else None
    stamp = _number(msg["stamp"]) if "stamp" in msg else None
    if kind == "input":
        axes = msg.get("axes")
        if not isinstance(axes, list) or len(axes) != 3:
            raise Rejected("malformed")
        axes = [_number(a) for a in axes]
        norm = math.sqrt(sum(a * a for a in axes))
        if norm > 1.0 + 1e-3:  # the page rounds to 1e-4: a unit direction may come out a hair long
            raise Rejected("out_of_range")
        if norm > 1.0:
            axes = [a / norm for a in axes]
        return {"type": "input", "clutch": _bool(msg.get("clutch")), "axes": axes}, seq, stamp
    if kind == "grasp":
        return {"type": "grasp", "close": _bool(msg.get("close"))}, seq, stamp
    if kind == "mode":
        mode = msg.get("mode")
        if mode not in MODES:
            raise Rejected("malformed")
        return {"type": "mode", "mode": mode}, seq, stamp
    if kind == "reset":
        seed = msg.get("seed")
        if seed is not None:
            seed = _integer(seed)
            if not 0 <= seed <= MAX_SEED:
                raise Rejected("out_of_range")
        return {"type": "reset", "seed": seed}, seq, stamp
    if kind == "take":
        return {"type": "take"}, seq, stamp
    raise Rejected("malformed")
