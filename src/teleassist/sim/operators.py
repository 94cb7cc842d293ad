"""Operators: the human at the master device, simulated, recorded or live over the network.

One interface: ``op.command(t, observation) -> OperatorCommand | None`` is called at every control
tick (``t`` [s] the simulation time, ``observation`` what the operator sees: the robot's hands and the
scene, a :class:`teleassist.sim.world.Observation`). It returns a command per hand (desired position
[m] and velocity [m/s] of the gripper point in the world frame, optionally a rotation and a grasp
request) with how much it should be trusted: the covariance ``Sigma_op`` (3, 3) [m²] of the operator's
position command per hand (the paper's operator Gaussian N(u_op, Σ_op)). ``None`` means the link is down.

Device semantics (as real masters have them): ``OperatorCommand.engaged`` is the clutch / dead-man
switch: ``False`` means *no input* (the assistant's model alone), which is not "hold here" and not
"link down" (``None``); the log keeps ``link_up`` and ``engaged`` apart. ``HandCommand.mode`` says how
the assistant reads a hand's command: ``"absolute"`` (a world position), ``"indexed"`` (a device
position: its displacement since the clutch was pressed is added to the hand's pose at that moment)
or ``"rate"`` (``velocity`` is a rate command, integrated into a target from the hand's pose at clutch
press; for 6-DoF mice). See :class:`teleassist.assistant.operator_input.OperatorReader`.

* :class:`ScriptedOperator`: an intent (waypoints per hand, possibly not the model's goal), human-like
  minimum-jerk motion between them, white noise, tremor, latency, bias, link dropouts.
* :class:`RecordedOperator`: replays the operator arrays of a :class:`teleassist.sim.log.Log`.
* :class:`UDPOperator`: JSON lines over UDP on loopback from another process (a 3-D mouse, a haptic
  master, a VR controller; see ``examples/udp_operator_client.py``).
* :class:`teleassist.sim.person.ReactingOperator` (``sim/person.py``): a simulated person in closed
  loop with what it sees (visual delay, submovements, clutch); also passive and absent operators.
"""

from __future__ import annotations

import bisect
import collections
import json
import math
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
import pinocchio as pin

from ..errors import InputError, NotPositiveDefiniteError
from ..minjerk import minimum_jerk

__all__ = [
    "HAND_MODES",
    "HandCommand",
    "OperatorCommand",
    "Operator",
    "Waypoint",
    "ScriptedOperator",
    "RecordedOperator",
    "UDPOperator",
]


HAND_MODES = ("absolute", "indexed", "rate")


#: bounds of an operator's trust variance [m²]: beyond them K_op Σ_op K_opᵀ and its inverse overflow
_VARIANCE_RANGE = (1e-12, 1e6)


def _vec3(x, name: str) -> np.ndarray:
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected 3 numbers, got {x!r}") from None
    if arr.shape != (3,):
        raise InputError(f"{name}: expected shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf: {arr}")
    return arr


def _covariance(x, name: str) -> np.ndarray:
    """A (3, 3) symmetric positive definite covariance [m²] from a scalar variance or a matrix."""
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{name}: expected a scalar variance or a (3, 3) covariance [m²], got {x!r}") from None
    if arr.ndim == 0:
        if not (math.isfinite(float(arr)) and _VARIANCE_RANGE[0] <= float(arr) <= _VARIANCE_RANGE[1]):
            raise NotPositiveDefiniteError(f"{name}: a variance must lie in {list(_VARIANCE_RANGE)} m², got {x!r}")
        return float(arr) * np.eye(3)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected a scalar variance or a finite (3, 3) covariance, got shape {arr.shape}")
    if np.abs(arr - arr.T).max() > 1e-9 * max(1.0, np.abs(arr).max()):
        raise NotPositiveDefiniteError(f"{name}: covariance is not symmetric")
    eig = np.linalg.eigvalsh(arr)
    if eig.min() <= 0:
        raise NotPositiveDefiniteError(f"{name}: covariance is not positive definite")
    if eig.min() < _VARIANCE_RANGE[0] or eig.max() > _VARIANCE_RANGE[1]:
        raise NotPositiveDefiniteError(f"{name}: covariance eigenvalues must lie in {list(_VARIANCE_RANGE)} m²")
    return arr


@dataclass(frozen=True)
class HandCommand:
    """Desired state of one hand's gripper point, world frame.

    ``position`` (3,) [m], ``velocity`` (3,) [m/s], ``rotation`` (3, 3) or ``None`` (orientation left
    to the controller), ``grasp``: ``True`` close, ``False`` open, ``None`` no request.
    ``mode``: ``"absolute"`` (``position`` is the desired world position, ``rotation`` the desired
    world orientation), ``"indexed"`` (``position`` is the device's position [m, axes of the world]:
    the hand is sent to its pose at clutch press plus the device's displacement since then; likewise
    ``rotation`` is the device's orientation, and the hand turns by the device's rotation since clutch
    press, in world axes) or ``"rate"`` (``velocity`` [m/s] is integrated into a target from the
    hand's pose at clutch press; ``position`` is ignored; no angular rate: ``rotation`` is ignored).
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray | None = None
    grasp: bool | None = None
    mode: str = "absolute"

    def __post_init__(self) -> None:
        if self.mode not in HAND_MODES:
            raise InputError(f"HandCommand.mode: expected one of {HAND_MODES}, got {self.mode!r}")
        object.__setattr__(self, "position", _vec3(self.position, "HandCommand.position"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "HandCommand.velocity"))
        if self.rotation is not None:
            R = np.array(self.rotation, dtype=float)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
                raise InputError("HandCommand.rotation: expected a finite (3, 3) rotation matrix")
            object.__setattr__(self, "rotation", R)
        if self.grasp is not None and not isinstance(self.grasp, (bool, np.bool_)):
            raise InputError(f"HandCommand.grasp: expected True, False or None, got {self.grasp!r}")

    @classmethod
    def _checked(cls, position: np.ndarray, velocity: np.ndarray, rotation: np.ndarray | None, grasp: bool | None, mode: str) -> "HandCommand":
        """A command from fields its caller has already checked (:class:`UDPOperator`'s parser:
        float64 (3,) arrays it owns, finite; a rotation from a unit quaternion; grasp a bool or
        None; a known mode), without :meth:`__post_init__`'s copies and tests again."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "__dict__", {"position": position, "velocity": velocity, "rotation": rotation, "grasp": grasp, "mode": mode})
        return obj


@dataclass(frozen=True)
class OperatorCommand:
    """The operator's command at time stamp ``t`` [s] (simulation time the command refers to; with
    latency it is older than the tick it arrives at).

    ``hands`` maps hand names to :class:`HandCommand`; ``covariance`` maps the same names to the trust
    ``Sigma_op`` (3, 3) [m²]; build it from a scalar variance with :meth:`with_variance`.
    ``engaged``: the clutch / dead-man switch is held (default). ``False``: no input, the positions
    are still reported (the device is still read) but the assistant ignores them.
    """

    t: float
    hands: Mapping[str, HandCommand]
    covariance: Mapping[str, np.ndarray]
    engaged: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.engaged, (bool, np.bool_)):
            raise InputError(f"OperatorCommand.engaged: expected True or False, got {self.engaged!r}")
        object.__setattr__(self, "engaged", bool(self.engaged))
        if not math.isfinite(float(self.t)):
            raise InputError(f"OperatorCommand.t: expected a finite time [s], got {self.t!r}")
        if set(self.hands) != set(self.covariance):
            raise InputError(
                f"OperatorCommand.covariance: expected one per hand {sorted(self.hands)}, got {sorted(self.covariance)}"
            )
        object.__setattr__(
            self, "covariance", {h: _covariance(c, f"OperatorCommand.covariance[{h!r}]") for h, c in self.covariance.items()}
        )

    def _at(self, t: float) -> "OperatorCommand":
        """This command with the time stamp ``t`` [s] (finite: a tick's time minus an age), its
        hands and checked covariances shared (a live device's message is used at ~10 ticks)."""
        obj = object.__new__(type(self))
        object.__setattr__(obj, "__dict__", {**self.__dict__, "t": t})
        return obj

    @classmethod
    def with_variance(cls, t: float, hands: Mapping[str, HandCommand], variance, engaged: bool = True) -> "OperatorCommand":
        """``variance`` [m²]: a scalar for every hand, or a mapping hand -> scalar or (3, 3)."""
        if isinstance(variance, Mapping):
            return cls(t, hands, dict(variance), engaged)
        return cls(t, hands, {h: variance for h in hands}, engaged)


class Operator:
    """Interface: ``command(t, observation) -> OperatorCommand | None`` (``None``: link down)."""

    def command(self, t: float, observation) -> OperatorCommand | None:  # pragma: no cover - interface
        raise NotImplementedError

    def spec(self) -> dict:
        """JSON-able description for a log header."""
        return {"kind": type(self).__name__}


# -------------------------------------------------------------------------------------------------------
# scripted operator


@dataclass(frozen=True)
class Waypoint:
    """A goal of the operator's intent for one hand: reach ``position`` (3,) [m, world] in
    ``duration`` [s] from the previous waypoint (minimum jerk), optionally with ``rotation`` (3, 3),
    then ``hold`` [s] there. ``grasp`` (True close / False open / None) is requested once it is reached
    and stays requested until a later waypoint changes it."""

    position: np.ndarray
    duration: float
    rotation: np.ndarray | None = None
    grasp: bool | None = None
    hold: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "Waypoint.position"))
        for attr in ("duration", "hold"):
            x = float(getattr(self, attr))
            if not (math.isfinite(x) and x >= 0):
                raise InputError(f"Waypoint.{attr}: expected a finite time >= 0 s, got {getattr(self, attr)!r}")
            object.__setattr__(self, attr, x)
        if self.rotation is not None:
            R = np.array(self.rotation, dtype=float)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
                raise InputError("Waypoint.rotation: expected a finite (3, 3) rotation matrix")
            object.__setattr__(self, "rotation", R)


def _intervals(x, name: str) -> tuple[tuple[float, float], ...]:
    out = []
    for k, iv in enumerate(x or ()):
        try:
            a, b = (float(v) for v in iv)
        except (TypeError, ValueError):
            raise InputError(f"{name}[{k}]: expected (start, end) [s], got {iv!r}") from None
        if not (math.isfinite(a) and math.isfinite(b) and b > a):
            raise InputError(f"{name}[{k}]: expected finite start < end [s], got {iv!r}")
        out.append((a, b))
    return tuple(out)


class ScriptedOperator(Operator):
    """A simulated human driving the hands through waypoints, open loop.

    Parameters
    ----------
    intent : mapping hand name -> sequence of :class:`Waypoint`. The first segment starts from the
        hand's position in the first observation (or ``start[hand]``). Hands without waypoints are not
        commanded.
    rng : numpy.random.Generator, required when ``noise`` or ``tremor`` is set (never global state).
    noise : std [m] of white Gaussian noise added to the commanded position at every tick.
    tremor : amplitude [m] of a physiological tremor (a sinusoid at ``tremor_frequency`` [Hz],
        direction and phase drawn from ``rng`` per hand), added to position and velocity.
    latency : [s] the command arriving at ``t`` is the one produced from the observation at
        ``t - latency`` (buffered); nothing arrives before ``latency`` has elapsed.
    bias : (3,) [m] constant offset of every hand's command, or a mapping hand -> (3,).
    dropouts : ``(start, end)`` intervals [s] of arrival time during which the link is down.
    variance : the trust ``Sigma_op`` sent along: scalar [m²] or (3, 3), or mapping per hand.
    start : optional mapping hand -> (3,) start positions (instead of the first observation).
    """

    def __init__(
        self,
        intent: Mapping[str, Sequence[Waypoint]],
        *,
        rng: np.random.Generator | None = None,
        noise: float = 0.0,
        tremor: float = 0.0,
        tremor_frequency: float = 10.0,
        latency: float = 0.0,
        bias=None,
        dropouts: Sequence[tuple[float, float]] = (),
        variance=1e-4,
        start: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        if not isinstance(intent, Mapping) or not intent:
            raise InputError("intent: expected a non-empty mapping hand name -> list of Waypoint")
        self.intent = {}
        for hand, wps in intent.items():
            wps = tuple(wps)
            if not wps or not all(isinstance(w, Waypoint) for w in wps):
                raise InputError(f"intent[{hand!r}]: expected a non-empty list of Waypoint")
            self.intent[hand] = wps
        for name, val in (("noise", noise), ("tremor", tremor), ("latency", latency)):
            if not (math.isfinite(float(val)) and float(val) >= 0):
                raise InputError(f"{name}: expected a finite number >= 0, got {val!r}")
        if not (math.isfinite(float(tremor_frequency)) and float(tremor_frequency) > 0):
            raise InputError(f"tremor_frequency: expected > 0 Hz, got {tremor_frequency!r}")
        self.noise, self.tremor, self.latency = float(noise), float(tremor), float(latency)
        self.tremor_frequency = float(tremor_frequency)
        if (self.noise > 0 or self.tremor > 0) and not isinstance(rng, np.random.Generator):
            raise InputError("rng: a numpy.random.Generator is required when noise or tremor is set")
        self.rng = rng
        if bias is None:
            self.bias = {h: np.zeros(3) for h in self.intent}
        elif isinstance(bias, Mapping):
            self.bias = {h: _vec3(bias.get(h, np.zeros(3)), f"bias[{h!r}]") for h in self.intent}
        else:
            b = _vec3(bias, "bias")
            self.bias = {h: b for h in self.intent}
        self.dropouts = _intervals(dropouts, "dropouts")
        if isinstance(variance, Mapping):
            self.covariance = {h: _covariance(variance[h], f"variance[{h!r}]") for h in self.intent}
        else:
            c = _covariance(variance, "variance")
            self.covariance = {h: c for h in self.intent}
        self._start_given = None if start is None else {h: _vec3(start[h], f"start[{h!r}]") for h in self.intent}
        self._start = self._start_given
        self._start_rot: dict[str, np.ndarray] | None = None
        self._tremor_dir, self._tremor_phase = {}, {}
        if self.tremor > 0:
            for h in self.intent:  # drawn once, in hand order: deterministic for a seed
                d = self.rng.normal(size=3)
                self._tremor_dir[h] = d / np.linalg.norm(d)
                self._tremor_phase[h] = float(self.rng.uniform(0, 2 * math.pi))
        self._buffer: collections.deque = collections.deque()
        self._last: OperatorCommand | None = None

    def reset(self) -> None:
        """Forget the latency buffer and the start taken from an observation (before a new run; the
        noise generator is not rewound)."""
        self._buffer.clear()
        self._last = None
        self._start = self._start_given
        self._start_rot = None

    def spec(self) -> dict:
        return {
            "kind": "ScriptedOperator",
            "noise": self.noise,
            "tremor": self.tremor,
            "tremor_frequency": self.tremor_frequency,
            "latency": self.latency,
            "bias": {h: b.tolist() for h, b in self.bias.items()},
            "dropouts": [list(d) for d in self.dropouts],
            "intent": {
                h: [{"position": w.position.tolist(), "duration": w.duration, "hold": w.hold, "grasp": w.grasp} for w in wps]
                for h, wps in self.intent.items()
            },
        }

    def reference(self, hand: str, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool | None]:
        """The noiseless intended (position [m], velocity [m/s], rotation, grasp request) of ``hand``
        at script time ``t`` [s]."""
        p = self._start[hand]
        R = self._start_rot.get(hand) if self._start_rot else None
        grasp = None
        t0 = 0.0
        for w in self.intent[hand]:
            R1 = w.rotation if w.rotation is not None else R
            if t < t0 + w.duration:
                pos, vel = (x[0] for x in minimum_jerk(p, w.position, w.duration, np.array([t - t0])))
                sigma = float(minimum_jerk(np.zeros(1), np.ones(1), w.duration, np.array([t - t0]))[0][0, 0])
                rot = R1
                if R is not None and R1 is not None:
                    rot = R @ pin.exp3(sigma * pin.log3(R.T @ R1))
                return pos, vel, rot, grasp
            t0 += w.duration
            p, R = w.position, R1
            if w.grasp is not None:
                grasp = w.grasp
            t0 += w.hold
            if t < t0:
                return p.copy(), np.zeros(3), R, grasp
        return p.copy(), np.zeros(3), R, grasp

    def _fresh(self, t: float, observation) -> OperatorCommand:
        if self._start is None:
            self._start = {h: observation.hand_pos[observation.hand_index(h)].copy() for h in self.intent}
        if self._start_rot is None:
            # an orientation is commanded only for hands whose intent has one (from the start's)
            self._start_rot = {
                h: (np.eye(3) if observation is None else observation.hand_rot[observation.hand_index(h)].copy())
                for h, wps in self.intent.items()
                if any(w.rotation is not None for w in wps)
            }
        hands = {}
        for h in self.intent:
            pos, vel, rot, grasp = self.reference(h, t)
            pos = pos + self.bias[h]
            if self.tremor > 0:
                w = 2 * math.pi * self.tremor_frequency
                ph = w * t + self._tremor_phase[h]
                pos = pos + self.tremor * math.sin(ph) * self._tremor_dir[h]
                vel = vel + self.tremor * w * math.cos(ph) * self._tremor_dir[h]
            if self.noise > 0:
                pos = pos + self.rng.normal(scale=self.noise, size=3)
            hands[h] = HandCommand(pos, vel, rot, grasp)
        return OperatorCommand(t, hands, self.covariance)

    def link_up(self, t: float) -> bool:
        return not any(a <= t < b for a, b in self.dropouts)

    def command(self, t: float, observation) -> OperatorCommand | None:
        # the operator acts on what it sees now; what it sends arrives `latency` later
        self._buffer.append(self._fresh(t, observation))
        cmd = None
        while self._buffer and self._buffer[0].t <= t - self.latency + 1e-9:
            cmd = self._buffer.popleft()
        if cmd is not None:
            self._last = cmd
        else:
            cmd = self._last
        if not self.link_up(t):
            return None
        return cmd


# -------------------------------------------------------------------------------------------------------
# recorded operator


class RecordedOperator(Operator):
    """Replays the operator arrays of a log: at time ``t`` the last command recorded at or before
    ``t`` (``None`` where the link was down). Needs ``t``, ``cmd_pos`` (N, H, 3), ``cmd_vel``,
    ``cmd_cov`` (N, H, 3, 3), ``link_up`` (N,) and the header's ``hands``; ``cmd_grasp`` (N, H) and
    ``cmd_t`` (N,), ``engaged`` (N,) and ``cmd_mode`` (N, H) (0 absolute, 1 indexed, 2 rate) are used
    when present."""

    def __init__(self, log) -> None:
        for key in ("t", "cmd_pos", "cmd_vel", "cmd_cov", "link_up"):
            if key not in log:
                raise InputError(f"log: missing array {key!r} (not a run log with operator commands?)")
        self.t = np.asarray(log["t"], dtype=float)
        self.pos, self.vel, self.cov = log["cmd_pos"], log["cmd_vel"], log["cmd_cov"]
        self.link = np.asarray(log["link_up"], dtype=bool)
        self.grasp = log["cmd_grasp"] if "cmd_grasp" in log else np.full(self.pos.shape[:2], np.nan)
        self.cmd_t = log["cmd_t"] if "cmd_t" in log else self.t
        self.engaged = np.asarray(log["engaged"], dtype=bool) if "engaged" in log else self.link
        self.mode = np.asarray(log["cmd_mode"], dtype=float) if "cmd_mode" in log else np.zeros(self.pos.shape[:2])
        self.hands = tuple(log.header.get("hands", ())) or tuple(f"hand{k}" for k in range(self.pos.shape[1]))
        if len(self.hands) != self.pos.shape[1]:
            raise InputError(f"log: header hands {self.hands} do not match cmd_pos of shape {self.pos.shape}")

    def command(self, t: float, observation) -> OperatorCommand | None:
        k = int(np.searchsorted(self.t, t + 1e-9, side="right")) - 1
        if k < 0 or not self.link[k]:
            return None
        hands, cov = {}, {}
        for i, h in enumerate(self.hands):
            if not np.all(np.isfinite(self.pos[k, i])):
                continue
            g = self.grasp[k, i]
            mode = HAND_MODES[int(self.mode[k, i])] if np.isfinite(self.mode[k, i]) else "absolute"
            hands[h] = HandCommand(self.pos[k, i], self.vel[k, i], None, None if np.isnan(g) else bool(g), mode)
            cov[h] = self.cov[k, i]
        if not hands:
            return None
        return OperatorCommand(float(self.cmd_t[k]), hands, cov, bool(self.engaged[k]))


# -------------------------------------------------------------------------------------------------------
# network operator


def _bounded_int(text: str) -> int | float:
    """JSON integers: exact up to 18 digits, beyond that a float (inf when huge), never a bignum."""
    return int(text) if len(text.lstrip("-")) <= 18 else float(text)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_vec3(x) -> bool:
    return isinstance(x, list) and len(x) == 3 and all(_is_number(v) for v in x)


#: a quaternion whose norm is further than this from 1 is refused (``out_of_range``): a device
#: sends unit quaternions up to round-off; anything else is a wrong field, not an orientation
QUATERNION_NORM_TOLERANCE = 1e-3


def _quaternion_rotation(x) -> np.ndarray | str:
    """The rotation (3, 3) of a JSON quaternion ``[x, y, z, w]`` (Pinocchio's order), renormalised,
    or the reason it is refused: ``malformed`` (not four numbers), ``nonfinite``, ``out_of_range``
    (norm not within :data:`QUATERNION_NORM_TOLERANCE` of 1)."""
    if not (isinstance(x, list) and len(x) == 4 and all(_is_number(c) for c in x)):
        return "malformed"
    qv = np.array(x, dtype=float)
    if not np.all(np.isfinite(qv)):
        return "nonfinite"
    n = float(np.linalg.norm(qv))
    if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
        return "out_of_range"
    return pin.Quaternion(qv / n).toRotationMatrix()


class UDPOperator(Operator):
    """Commands as JSON lines over UDP from another process.

    Binds ``host:port`` (``port=0``: an ephemeral port, read it from ``.port``); non-blocking: each
    ``command`` call drains the datagrams waiting (a datagram may hold several lines). A line reads::

        {"t": 12.5, "seq": 42, "engaged": true, "hands": {"left": {"position": [x, y, z],
         "velocity": [vx, vy, vz], "rotation": [qx, qy, qz, qw], "grasp": true, "mode": "absolute"}},
         "variance": 1e-4}

    ``t`` [s] is the sender's clock, ``seq`` an increasing integer, positions [m] and velocities [m/s]
    in the robot's world frame, ``velocity``/``grasp``/``variance``/``engaged``/``mode`` optional (``variance`` [m²] within
    [``min_variance``, ``max_variance``], default ``variance``; ``engaged`` the clutch, default
    ``true``: ``false`` means no input, not link down; ``mode`` ``"absolute"`` | ``"indexed"`` |
    ``"rate"`` (:class:`HandCommand`), default ``"absolute"``; in rate mode ``position`` may be left
    out; ``rotation`` the gripper's orientation as a unit quaternion in Pinocchio's order x, y, z, w,
    world frame (indexed mode: the device's orientation, applied as a change since clutch press), norm
    within 1e-3 of 1). Rejected, counted by reason in
    ``.rejected`` and never passed on: ``malformed`` (not JSON, nested or longer than a message is,
    missing/ill-typed fields, unknown hand), ``nonfinite`` (NaN/inf, or an integer too large for a
    double), ``out_of_range`` (a position outside the ``workspace`` box (lo (3,), hi (3,)) [m], a speed
    above ``max_speed`` [m/s], a variance out of its bounds, ``|t|`` above 1e12 s, ``seq`` outside
    [0, 2^53], a time stamp more than ``max_age`` ahead), ``stale`` (older than ``max_age`` [s] on
    arrival), ``out_of_order`` (``seq`` not above the last accepted, unless nothing was accepted for
    ``timeout``: the sender restarted). The sender's clock offset is the windowed minimum of
    arrival-minus-send times over the last ``offset_window`` [s] without the future outliers (see
    :meth:`_clock_offset`): one bad stamp neither poisons it nor locks the operator out. With no
    accepted message for ``timeout`` [s] the link is down (``None``). A flood cannot stall the tick
    that drains the socket (parsing costs ~8 µs a line, ~0.2 µs a byte: one 64 KB datagram of short
    lines took 250 ms): a datagram over ``MAX_DATAGRAM`` bytes is ``too_large``; each poll reads at
    most ``MAX_DRAIN`` datagrams and parses only the newest within ``POLL_BYTES`` bytes and
    ``POLL_LINES`` lines, the older ones and a datagram's lines past ``POLL_LINES`` counted as
    ``flood`` unread (a device sends one line of ~100-400 bytes per datagram; only the newest
    accepted message is used anyway).

    Arrival times come from ``clock`` (default ``time.monotonic``, wall time: a live device runs in real
    time, so run the simulation with ``run(..., realtime=True)``), read when the datagrams are drained:
    a message's age includes its wait in the socket buffer, i.e. how old it is when it is used. The returned command's ``t`` is the
    simulation time of the tick minus the message's age.
    """

    REASONS = ("malformed", "nonfinite", "out_of_range", "stale", "out_of_order", "too_large", "flood")
    MAX_LINE = 16384  # [characters] of one JSON line
    MAX_DATAGRAM = 2048  # [bytes] of one datagram (more: too_large, unread; as the console's MAX_MESSAGE)
    POLL_BYTES = 2048  # [bytes] parsed at most per poll (per tick), newest datagrams first
    POLL_LINES = 16  # lines parsed at most per poll (and per datagram)
    MAX_DRAIN = 128  # datagrams read at most per poll (the rest wait in the socket)
    MAX_TIME = 1e12  # [s] bound of a time stamp's magnitude
    MAX_SEQ = 2**53  # largest sequence number (exact in a double)
    OFFSET_SAMPLES = 256  # at most this many offsets in the clock-offset window

    def __init__(
        self,
        port: int = 0,
        *,
        host: str = "127.0.0.1",
        hands: Sequence[str] = ("left", "right"),
        workspace: tuple[Sequence[float], Sequence[float]] = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5)),
        max_speed: float = 5.0,
        max_age: float = 0.1,
        timeout: float = 0.25,
        variance: float = 1e-4,
        min_variance: float = 1e-10,
        max_variance: float = 1e2,
        offset_window: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.hands = tuple(hands)
        lo, hi = (_vec3(w, f"workspace[{k}]") for k, w in enumerate(workspace))
        if np.any(lo >= hi):
            raise InputError(f"workspace: expected lo < hi in every axis, got {lo} and {hi}")
        self.workspace = (lo, hi)
        self._bounds = (lo.tolist(), hi.tolist())  # the same bounds as Python floats (_parse)
        for name, val in (("max_speed", max_speed), ("max_age", max_age), ("timeout", timeout), ("variance", variance),
                          ("min_variance", min_variance), ("max_variance", max_variance), ("offset_window", offset_window)):
            if not (math.isfinite(float(val)) and float(val) > 0):
                raise InputError(f"{name}: expected a finite number > 0, got {val!r}")
        self.max_speed, self.max_age, self.timeout = float(max_speed), float(max_age), float(timeout)
        self.variance, self.min_variance, self.max_variance = float(variance), float(min_variance), float(max_variance)
        if not self.min_variance <= self.variance <= self.max_variance:
            raise InputError(f"variance: expected within [min_variance, max_variance] = [{min_variance}, {max_variance}] m², got {variance!r}")
        self.offset_window = float(offset_window)
        self.clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.rejected: collections.Counter = collections.Counter({r: 0 for r in self.REASONS})
        self.accepted = 0
        self._last_seq: int | None = None
        self._offsets: collections.deque = collections.deque()  # (arrival, arrival − t_msg) [s]
        self._sorted_offsets: list[float] = []  # the window's offsets, sorted (_clock_offset)
        self._latest: tuple | None = None  # (arrival, age, hands, variance, engaged)
        self._command: OperatorCommand | None = None  # the newest message's command, checked once (command)

    def spec(self) -> dict:
        return {
            "kind": "UDPOperator",
            "port": self.port,
            "hands": list(self.hands),
            "workspace": [w.tolist() for w in self.workspace],
            "max_age": self.max_age,
            "timeout": self.timeout,
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
        }

    @property
    def latest_arrival(self) -> float | None:
        """Arrival time (on ``clock``) [s] of the newest accepted message; ``None`` before the first."""
        return None if self._latest is None else self._latest[0]

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "UDPOperator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _parse(self, line: str, arrival: float) -> str | None:
        """Accept one JSON line; return the reason of a rejection (None when accepted).

        Every number is bounded where it enters: integers of more than 18 digits are read as floats
        (so 10^400 is inf, not an OverflowError), nesting deeper than the message's own is malformed
        (not a RecursionError), the variance must lie in [``min_variance``, ``max_variance``].
        """
        if len(line) > self.MAX_LINE:
            return "malformed"
        try:
            msg = json.loads(line, parse_int=_bounded_int, parse_constant=float)
        except (ValueError, RecursionError):
            return "malformed"
        if not isinstance(msg, dict) or not isinstance(msg.get("hands"), dict) or not msg["hands"]:
            return "malformed"
        t_msg, seq = msg.get("t"), msg.get("seq")
        if not _is_number(t_msg) or not isinstance(seq, int) or isinstance(seq, bool):
            return "malformed"
        if not math.isfinite(t_msg):
            return "nonfinite"
        if abs(t_msg) > self.MAX_TIME or not 0 <= seq <= self.MAX_SEQ:
            return "out_of_range"
        variance = msg.get("variance", self.variance)
        if not _is_number(variance):
            return "malformed"
        if not math.isfinite(variance):
            return "nonfinite"
        if not self.min_variance <= variance <= self.max_variance:
            return "out_of_range"
        engaged = msg.get("engaged", True)
        if not isinstance(engaged, bool):
            return "malformed"
        hands = {}
        for h, hm in msg["hands"].items():
            if h not in self.hands or not isinstance(hm, dict):
                return "malformed"
            mode = hm.get("mode", "absolute")
            if mode not in HAND_MODES or ("position" not in hm and mode != "rate"):
                return "malformed"
            p, v = hm.get("position", [0.0, 0.0, 0.0]), hm.get("velocity", [0.0, 0.0, 0.0])
            if not (_is_vec3(p) and _is_vec3(v)):
                return "malformed"
            # the checks on the JSON numbers themselves (Python floats: ~1 µs; as numpy arrays the
            # same tests cost ~40 µs, in a 1 kHz loop's tick); NaN fails every comparison
            p, v = [float(c) for c in p], [float(c) for c in v]
            if not all(map(math.isfinite, p + v)):
                return "nonfinite"
            lo, hi = self._bounds
            if not all(lo[k] <= p[k] <= hi[k] for k in range(3)) or math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) > self.max_speed:
                return "out_of_range"
            grasp = hm.get("grasp")
            if grasp is not None and not isinstance(grasp, bool):
                return "malformed"
            R = None
            if "rotation" in hm:
                R = _quaternion_rotation(hm["rotation"])
                if isinstance(R, str):
                    return R
            hands[h] = HandCommand._checked(np.array(p), np.array(v), R, grasp, mode)
        offset = arrival - t_msg
        estimate = self._clock_offset(arrival, offset)
        if offset < estimate - self.max_age:
            return "out_of_range"  # stamped in the future by more than max_age
        age = offset - estimate
        if age > self.max_age:
            return "stale"
        restarted = self._latest is not None and arrival - self._latest[0] > self.timeout
        if self._last_seq is not None and seq <= self._last_seq and not restarted:
            return "out_of_order"  # (after a silence longer than the timeout a sender may restart at 0)
        self._last_seq = seq
        self._latest = (arrival, age, hands, float(variance), engaged)
        self._command = None
        self.accepted += 1
        return None

    def _clock_offset(self, arrival: float, offset: float) -> float:
        """The sender's clock offset [s] (arrival − send time of an undelayed message): the minimum
        over the last ``offset_window`` [s] of the offsets seen, without the outliers more than
        ``max_age`` below their median (a time stamp from the future). One stale or future stamp
        therefore neither poisons the estimate nor locks the operator out, and a clock that jumps or
        drifts is followed within one window."""
        w, values = self._offsets, self._sorted_offsets  # the window in arrival order, and its offsets sorted
        w.append((arrival, offset))
        bisect.insort(values, offset)
        while len(w) > self.OFFSET_SAMPLES or (len(w) > 1 and w[0][0] < arrival - self.offset_window):
            del values[bisect.bisect_left(values, w.popleft()[1])]
        median = values[(len(values) - 1) // 2]
        return values[bisect.bisect_left(values, median - self.max_age)]  # the smallest offset >= median − max_age

    def receive(self, data: bytes, arrival: float) -> None:
        """Take one datagram (bytes; one or more JSON lines) arrived at ``arrival`` [s, ``clock``]:
        every line is accepted or counted in ``rejected`` by reason (over ``MAX_DATAGRAM`` bytes: one
        ``too_large``; lines past the first ``POLL_LINES``: ``flood``, unparsed)."""
        if len(data) > self.MAX_DATAGRAM:
            self.rejected["too_large"] += 1
            return
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            self.rejected["malformed"] += 1
            return
        parsed = 0
        for line in text.splitlines():
            if not line.strip():
                continue
            if parsed == self.POLL_LINES:
                self.rejected["flood"] += 1
                continue
            parsed += 1
            reason = self._parse(line, arrival)
            if reason is not None:
                self.rejected[reason] += 1

    def poll(self) -> None:
        """Read the datagrams waiting on the socket (at most ``MAX_DRAIN``) and parse the newest within
        ``POLL_BYTES`` and ``POLL_LINES``; the older ones are counted as ``flood``, one per datagram."""
        got = []
        for _ in range(self.MAX_DRAIN):
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            got.append((data, self.clock()))
        if not got:
            return
        first, size, lines = len(got), 0, 0  # got[first:] fit in the budget, newest first
        while first > 0:
            data = got[first - 1][0]
            n = min(len(data), self.MAX_DATAGRAM + 1)  # an oversized one costs nothing to refuse
            k = data.count(b"\n") + 1 if n <= self.MAX_DATAGRAM else 1
            if first < len(got) and (size + n > self.POLL_BYTES or lines + k > self.POLL_LINES):
                break
            first, size, lines = first - 1, size + n, lines + k
        self.rejected["flood"] += first
        for data, arrival in got[first:]:
            self.receive(data, arrival)

    def command(self, t: float, observation) -> OperatorCommand | None:
        self.poll()
        if self._latest is None:
            return None
        arrival, age, hands, variance, engaged = self._latest
        now = self.clock()
        if now - arrival > self.timeout:
            return None
        t_cmd = t - age - (now - arrival)
        if self._command is None:  # the message's first command: checked in full
            self._command = OperatorCommand.with_variance(t_cmd, hands, variance, engaged)
            return self._command
        # the same message at a later tick: the same checked hands and covariances, another time stamp
        return self._command._at(t_cmd)
