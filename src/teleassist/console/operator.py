"""The console's operator: what the page (and the devices) say, as one ``OperatorCommand`` a tick.

The page, a 6-DoF mouse and the server's link watchdog *submit* events from their own threads; the
simulation thread drains them at the start of a tick (:meth:`ConsoleOperator.command`), so the run
is a function of the sequence of (tick, event) pairs: :attr:`ConsoleOperator.events` keeps the events
that were applied with their tick, and ``ConsoleOperator(script=...)`` replays them tick for tick
(bit-identical logs, see ``tests/test_console.py``).

The keys, sticks and the 6-DoF mouse are *rate* devices: while the clutch is held the commanded
hand target moves at ``speed · axes`` [m/s] (``axes`` (3,), world frame, norm ≤ 1), starting from
the hand's measured position at the tick the clutch was pressed (indexing: no jump on engaging).
Released clutch = no input (``OperatorCommand.engaged = False`` where the command type has it,
else no command at all), which is different from the link being down (the controlling page gone or
silent): both are logged.

Events (``dict``; what :mod:`teleassist.console.protocol` produces from the page's messages):

=================================================  ==================================================
``{"type": "input", "clutch": b, "axes": [3]}``    device state (clutch held, rate direction)
``{"type": "grasp", "close": b}``                  close (True) / open (False) the gripper
``{"type": "mode", "mode": m}``                    teleop | shared | autonomous, from the next tick
``{"type": "reset", "seed": s or None}``           end this trial, start a new seeded scene
``{"type": "link", "up": b}``                      the controlling client came / went (watchdog)
``{"type": "quit"}``                               end the trial and the session
=================================================  ==================================================
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..errors import InputError
from ..sim.operators import HandCommand, Operator, OperatorCommand

__all__ = ["ConsoleOperator", "ENGAGED_SUPPORTED"]

# The clutch travels in OperatorCommand.engaged once it exists (issue 11); before that a released
# clutch sends no command (the assistant then runs on its model alone, as for a dropped link).
ENGAGED_SUPPORTED = "engaged" in {f.name for f in dataclasses.fields(OperatorCommand)}


class ConsoleOperator(Operator):
    """Rate-controlled hand targets from submitted events.

    Args:
        hands: the hands the operator drives (the task's); they all move by the same displacement.
        speed: target speed at full deflection [m/s].
        variance: the trust Σ_op sent along [m²] (scalar).
        workspace: (lo (3,), hi (3,)) box [m, world] the target is kept in.
        on_mode: called with the new mode when a mode event is applied (in the simulation thread).
        script: tick -> list of events to apply at that tick (a replay of :attr:`events`).
        bridge: an operator (e.g. a :class:`~teleassist.sim.operators.UDPOperator`) whose commands
            are passed on while the page's clutch is released (the UDP JSON bridge).
    """

    def __init__(
        self,
        hands: Sequence[str],
        *,
        speed: float = 0.2,
        variance: float = 1e-4,
        workspace: tuple[Sequence[float], Sequence[float]] = ((-0.2, -1.0, -0.2), (1.2, 1.0, 1.6)),
        on_mode: Callable[[str], None] | None = None,
        script: Mapping[int, Sequence[dict]] | None = None,
        bridge: Any = None,
        control_dt: float = 1e-3,
    ) -> None:
        if not hands:
            raise InputError("hands: the console needs at least one hand to drive")
        if not (np.isfinite(speed) and speed > 0):
            raise InputError(f"speed: expected a finite speed > 0 m/s, got {speed!r}")
        self.hands = tuple(hands)
        self.speed = float(speed)
        self.variance = float(variance)
        lo, hi = (np.asarray(w, float) for w in workspace)
        self.workspace = (lo, hi)
        self.on_mode = on_mode
        self.script = {int(k): list(v) for k, v in (script or {}).items()}
        self.bridge = bridge
        self.control_dt = float(control_dt)
        self._inbox: collections.deque = collections.deque()
        self.new_trial()

    # -- any thread ---------------------------------------------------------------------------

    def submit(self, event: dict, seq: int | None = None, stamp_ms: float | None = None) -> None:
        """Queue an event (thread-safe). ``seq``/``stamp_ms`` (the page's wall-clock time of the key
        press [ms since the epoch]) only serve the latency measurement."""
        self._inbox.append((event, seq, stamp_ms, time.monotonic()))

    # -- simulation thread --------------------------------------------------------------------

    def new_trial(self) -> None:
        """State at the start of a trial: clutch released, link down until the page says otherwise
        (the link and the clutch carry over from the previous trial through ``carry``)."""
        carry = getattr(self, "link", False)
        self.tick = 0
        self.events: list[tuple[int, dict]] = []
        self.clutch = False
        self.axes = np.zeros(3)
        self.link = carry if not self.script else False
        self.grasp: bool | None = None
        self.target: np.ndarray | None = None  # (H, 3) [m] while engaged
        self.end_request: dict | None = None  # reset / quit event that ends the trial
        self.applied: list[tuple[int | None, float | None, float]] = []  # this tick's (seq, stamp, arrival)

    def _apply(self, ev: dict, observation) -> None:
        kind = ev["type"]
        if kind == "input":
            clutch, axes = bool(ev["clutch"]), np.asarray(ev["axes"], float)
            if clutch == self.clutch and np.array_equal(axes, self.axes):
                return  # a heartbeat: nothing changes, nothing to record
            if clutch and not self.clutch:
                self.target = self._hands_now(observation)
            self.clutch, self.axes = clutch, axes
        elif kind == "grasp":
            self.grasp = bool(ev["close"])
        elif kind == "mode":
            if self.on_mode is not None:
                self.on_mode(ev["mode"])
        elif kind == "link":
            if bool(ev["up"]) == self.link:
                return
            self.link = bool(ev["up"])
            if not self.link:  # a page that went away holds no clutch
                self.clutch, self.axes, self.target = False, np.zeros(3), None
        elif kind in ("reset", "quit"):
            if self.end_request is None or kind == "quit":
                self.end_request = dict(ev)
        else:  # pragma: no cover - protocol.py only produces the kinds above
            raise InputError(f"event: unknown type {kind!r}")
        self.events.append((self.tick, dict(ev)))

    def _hands_now(self, observation) -> np.ndarray:
        return np.stack([observation.hand_pos[observation.hand_index(h)] for h in self.hands]).astype(float)

    def command(self, t: float, observation) -> OperatorCommand | None:
        self.applied = []
        for ev in self.script.get(self.tick, ()):
            self._apply(ev, observation)
        while self._inbox:
            ev, seq, stamp, arrival = self._inbox.popleft()
            n = len(self.events)
            self._apply(ev, observation)
            if len(self.events) > n and ev["type"] in ("input", "grasp"):
                self.applied.append((seq, stamp, arrival))
        self.tick += 1
        dt = self.control_dt
        if not self.link:
            return self._bridge(t, observation)
        if not self.clutch:
            if self.bridge is not None:
                return self._bridge(t, observation)
            return self._released(t, observation)
        if self.target is None:
            self.target = self._hands_now(observation)
        proposed = self.target + self.speed * self.axes * dt
        moved = np.clip(proposed, *self.workspace)
        velocity = np.where(moved == proposed, self.speed * self.axes, 0.0)  # (H, 3): 0 along a wall
        self.target = moved
        hands = {h: HandCommand(self.target[i], velocity[i], None, self.grasp) for i, h in enumerate(self.hands)}
        return OperatorCommand.with_variance(t, hands, self.variance)

    def _released(self, t: float, observation) -> OperatorCommand | None:
        if not ENGAGED_SUPPORTED:
            return None
        here = self._hands_now(observation)
        hands = {h: HandCommand(here[i], np.zeros(3), None, self.grasp) for i, h in enumerate(self.hands)}
        return OperatorCommand.with_variance(t, hands, self.variance, engaged=False)

    def _bridge(self, t: float, observation) -> OperatorCommand | None:
        if self.bridge is None:
            return None
        return self.bridge.command(t, observation)

    @property
    def engaged(self) -> bool:
        """The page's link is up and its clutch held: the operator is steering."""
        return self.link and self.clutch

    def spec(self) -> dict:
        out = {
            "kind": "ConsoleOperator",
            "hands": list(self.hands),
            "speed": self.speed,
            "variance": self.variance,
            "workspace": [w.tolist() for w in self.workspace],
            "engaged_in_command": ENGAGED_SUPPORTED,
        }
        if self.bridge is not None and hasattr(self.bridge, "spec"):
            out["bridge"] = self.bridge.spec()
        return out
