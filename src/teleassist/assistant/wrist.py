"""The wrist force/torque sensors, read once per control tick.

Every tick the wrist forces f_h [N, world] (the force the held object exerts on hand h) are
parsed and guarded here, once, and the result serves every user in the tick:

* ``raw``: the finite readings of this tick (a hand whose reading is missing, not 3 numbers or not
  finite is left out: a bad sensor reading is never acted on; the first one is logged). Read by the
  hand-force limit's give-way above the limit (:meth:`Assistant._limit_push`: the immediate safety,
  not delayed; a loop gain of 0.2 by design, stable at the tick rate) and by the load feed-forward
  (:class:`~teleassist.assistant.loads.LoadCompensation`, which low-passes the weight over 0.2 s
  itself).
* ``filtered``: f̄_h ← f̄_h + (dt / T_f) (f_h − f̄_h), a first-order low-pass with time constant
  ``T_f`` [s] (20 ms), held over a bad reading and reset to zero when the hand's reading is absent.
  Read by the hand-force limit's factor s and direction (its loop through a rigid hold has a gain
  above 1: on the raw reading it made a relaxation cycle) and by the QP's joint-limit bounds
  (:meth:`QPInverseDynamics.step` ``hand_forces``). Those bounds
  assume the force persists over the step; fed the raw reading they close a loop at the tick rate
  (force → bound → torque → force) that, with a joint at its limit while a person pushes the held
  handle, is a 1 kHz limit cycle (valve_turn teleop out_of_range seed 6821323092808422836: torso
  ±67 N·m per tick, wrist force 26 ↔ 61 N). What persists is the force's slow part; 20 ms keeps the
  bounds within a few ticks of a real change (a grasp's load) and removes the alternation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

_log = logging.getLogger("teleassist.assistant")

__all__ = ["WristForces", "WristReading"]


@dataclass
class WristReading:
    """One tick's wrist forces: hand name → (3,) [N, world], ``raw`` (finite readings of this tick)
    and ``filtered`` (low-passed over ``T_f``)."""

    raw: dict[str, np.ndarray]
    filtered: dict[str, np.ndarray]


class WristForces:
    """Parse, guard and low-pass the wrist forces of ``hands`` (names), one tick of ``control_dt``
    [s] per :meth:`read`; ``time_constant`` T_f [s] of the filter."""

    def __init__(self, hands: Sequence[str], control_dt: float, time_constant: float = 0.02) -> None:
        self.hands = list(hands)
        self.time_constant = float(time_constant)
        self.alpha = min(1.0, float(control_dt) / self.time_constant) if self.time_constant > 0 else 1.0
        self.reset()

    def reset(self) -> None:
        self._filtered: dict[str, np.ndarray] = {}
        self.bad_readings = 0  # ticks × hands whose reading was not 3 finite numbers

    def read(self, wrist_forces: Mapping[str, np.ndarray] | None) -> WristReading:
        raw: dict[str, np.ndarray] = {}
        for h in self.hands:
            f = None if wrist_forces is None else wrist_forces.get(h)
            if f is None:
                self._filtered.pop(h, None)  # no sensor reading for this hand: nothing acts on it
                continue
            f = np.asarray(f, dtype=float).reshape(-1)
            if f.shape != (3,) or not math.isfinite(float(f @ f)):
                if self.bad_readings == 0:
                    _log.warning("wrist force of hand %r: expected 3 finite numbers [N], got %r; ignored (the last good reading is held)", h, f)
                self.bad_readings += 1
                continue
            raw[h] = f
            last = self._filtered.get(h)
            self._filtered[h] = f.copy() if last is None else last + self.alpha * (f - last)
        return WristReading(raw, {h: f.copy() for h, f in self._filtered.items()})
