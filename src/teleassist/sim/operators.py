"""Operators: the human at the master device, simulated, recorded or live over the network.

One interface: ``op.command(t, observation) -> OperatorCommand | None`` is called at every control
tick (``t`` [s] the simulation time, ``observation`` what the operator sees: the robot's hands and the
scene, a :class:`teleassist.sim.world.Observation`). It returns a command per hand (desired position
[m] and velocity [m/s] of the gripper point in the world frame, optionally a rotation and a grasp
request) with how much it should be trusted: the covariance ``Sigma_op`` (3, 3) [m²] of the operator's
position command per hand (the paper's operator Gaussian N(u_op, Σ_op)). ``None`` means the link is down.

* :class:`ScriptedOperator`: an intent (waypoints per hand, possibly not the model's goal), human-like
  minimum-jerk motion between them, white noise, tremor, latency, bias, link dropouts.
* :class:`RecordedOperator`: replays the operator arrays of a :class:`teleassist.sim.log.Log`.
* :class:`UDPOperator`: JSON lines over UDP on loopback from another process (a 3-D mouse, a haptic
  master, a VR controller; see ``examples/udp_operator_client.py``).
"""

from __future__ import annotations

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
    "HandCommand",
    "OperatorCommand",
    "Operator",
    "Waypoint",
    "ScriptedOperator",
    "RecordedOperator",
    "UDPOperator",
]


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
    arr = np.array(x, dtype=float)
    if arr.ndim == 0:
        if not (math.isfinite(float(arr)) and float(arr) > 0):
            raise NotPositiveDefiniteError(f"{name}: a variance must be finite and > 0, got {x!r}")
        return float(arr) * np.eye(3)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected a scalar variance or a finite (3, 3) covariance, got shape {arr.shape}")
    if np.abs(arr - arr.T).max() > 1e-9 * max(1.0, np.abs(arr).max()):
        raise NotPositiveDefiniteError(f"{name}: covariance is not symmetric")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise NotPositiveDefiniteError(f"{name}: covariance is not positive definite")
    return arr


@dataclass(frozen=True)
class HandCommand:
    """Desired state of one hand's gripper point, world frame.

    ``position`` (3,) [m], ``velocity`` (3,) [m/s], ``rotation`` (3, 3) or ``None`` (orientation left
    to the controller), ``grasp``: ``True`` close, ``False`` open, ``None`` no request.
    """

    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray | None = None
    grasp: bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "HandCommand.position"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "HandCommand.velocity"))
        if self.rotation is not None:
            R = np.array(self.rotation, dtype=float)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
                raise InputError("HandCommand.rotation: expected a finite (3, 3) rotation matrix")
            object.__setattr__(self, "rotation", R)
        if self.grasp is not None and not isinstance(self.grasp, (bool, np.bool_)):
            raise InputError(f"HandCommand.grasp: expected True, False or None, got {self.grasp!r}")


@dataclass(frozen=True)
class OperatorCommand:
    """The operator's command at time stamp ``t`` [s] (simulation time the command refers to; with
    latency it is older than the tick it arrives at).

    ``hands`` maps hand names to :class:`HandCommand`; ``covariance`` maps the same names to the trust
    ``Sigma_op`` (3, 3) [m²]; build it from a scalar variance with :meth:`with_variance`.
    """

    t: float
    hands: Mapping[str, HandCommand]
    covariance: Mapping[str, np.ndarray]

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.t)):
            raise InputError(f"OperatorCommand.t: expected a finite time [s], got {self.t!r}")
        if set(self.hands) != set(self.covariance):
            raise InputError(
                f"OperatorCommand.covariance: expected one per hand {sorted(self.hands)}, got {sorted(self.covariance)}"
            )
        object.__setattr__(
            self, "covariance", {h: _covariance(c, f"OperatorCommand.covariance[{h!r}]") for h, c in self.covariance.items()}
        )

    @classmethod
    def with_variance(cls, t: float, hands: Mapping[str, HandCommand], variance) -> "OperatorCommand":
        """``variance`` [m²]: a scalar for every hand, or a mapping hand -> scalar or (3, 3)."""
        if isinstance(variance, Mapping):
            return cls(t, hands, dict(variance))
        return cls(t, hands, {h: variance for h in hands})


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
    ``cmd_t`` (N,) are used when present."""

    def __init__(self, log) -> None:
        for key in ("t", "cmd_pos", "cmd_vel", "cmd_cov", "link_up"):
            if key not in log:
                raise InputError(f"log: missing array {key!r} (not a run log with operator commands?)")
        self.t = np.asarray(log["t"], dtype=float)
        self.pos, self.vel, self.cov = log["cmd_pos"], log["cmd_vel"], log["cmd_cov"]
        self.link = np.asarray(log["link_up"], dtype=bool)
        self.grasp = log["cmd_grasp"] if "cmd_grasp" in log else np.full(self.pos.shape[:2], np.nan)
        self.cmd_t = log["cmd_t"] if "cmd_t" in log else self.t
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
            hands[h] = HandCommand(self.pos[k, i], self.vel[k, i], None, None if np.isnan(g) else bool(g))
            cov[h] = self.cov[k, i]
        if not hands:
            return None
        return OperatorCommand(float(self.cmd_t[k]), hands, cov)


# -------------------------------------------------------------------------------------------------------
# network operator


class UDPOperator(Operator):
    """Commands as JSON lines over UDP from another process.

    Binds ``host:port`` (``port=0``: an ephemeral port, read it from ``.port``); non-blocking: each
    ``command`` call drains the datagrams waiting (a datagram may hold several lines). A line reads::

        {"t": 12.5, "seq": 42, "hands": {"left": {"position": [x, y, z], "velocity": [vx, vy, vz],
         "grasp": true}}, "variance": 1e-4}

    ``t`` [s] is the sender's clock, ``seq`` an increasing integer, positions [m] and velocities [m/s]
    in the robot's world frame, ``velocity``/``grasp``/``variance`` optional (``variance`` [m²] a
    positive scalar, default ``variance``). Rejected, counted by reason in ``.rejected`` and never
    passed on: ``malformed`` (not JSON, missing/ill-typed fields, unknown hand), ``nonfinite`` (NaN/inf),
    ``out_of_range`` (a position outside the ``workspace`` box (lo (3,), hi (3,)) [m], a speed above
    ``max_speed`` [m/s], a non-positive variance, a time stamp more than ``max_age`` ahead), ``stale`` (older than ``max_age`` [s] on arrival, with the sender's clock offset
    estimated as the smallest arrival-minus-send time seen), ``out_of_order`` (``seq`` not above the last
    accepted). With no accepted message for ``timeout`` [s] the link is down (``None``).

    Arrival times come from ``clock`` (default ``time.monotonic``, wall time: a live device runs in real
    time, so run the simulation with ``run(..., realtime=True)``), read when the datagrams are drained:
    a message's age includes its wait in the socket buffer, i.e. how old it is when it is used. The returned command's ``t`` is the
    simulation time of the tick minus the message's age.
    """

    REASONS = ("malformed", "nonfinite", "out_of_range", "stale", "out_of_order")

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
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.hands = tuple(hands)
        lo, hi = (_vec3(w, f"workspace[{k}]") for k, w in enumerate(workspace))
        if np.any(lo >= hi):
            raise InputError(f"workspace: expected lo < hi in every axis, got {lo} and {hi}")
        self.workspace = (lo, hi)
        for name, val in (("max_speed", max_speed), ("max_age", max_age), ("timeout", timeout), ("variance", variance)):
            if not (math.isfinite(float(val)) and float(val) > 0):
                raise InputError(f"{name}: expected a finite number > 0, got {val!r}")
        self.max_speed, self.max_age, self.timeout = float(max_speed), float(max_age), float(timeout)
        self.variance = float(variance)
        self.clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.rejected: collections.Counter = collections.Counter({r: 0 for r in self.REASONS})
        self.accepted = 0
        self._last_seq: int | None = None
        self._offset: float | None = None
        self._latest: tuple[float, float, dict[str, HandCommand], float] | None = None  # (arrival, age, hands, var)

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
        """Accept one JSON line; return the reason of a rejection (None when accepted)."""
        try:
            msg = json.loads(line)
        except ValueError:
            return "malformed"
        if not isinstance(msg, dict) or not isinstance(msg.get("hands"), dict) or not msg["hands"]:
            return "malformed"
        t_msg, seq = msg.get("t"), msg.get("seq")
        if not isinstance(t_msg, (int, float)) or isinstance(t_msg, bool) or not isinstance(seq, int) or isinstance(seq, bool):
            return "malformed"
        if not math.isfinite(t_msg):
            return "nonfinite"
        variance = msg.get("variance", self.variance)
        if not isinstance(variance, (int, float)) or isinstance(variance, bool):
            return "malformed"
        if not math.isfinite(variance):
            return "nonfinite"
        if variance <= 0:
            return "out_of_range"
        hands = {}
        for h, hm in msg["hands"].items():
            if h not in self.hands or not isinstance(hm, dict) or "position" not in hm:
                return "malformed"
            try:
                p = np.array(hm["position"], dtype=float)
                v = np.array(hm.get("velocity", [0.0, 0.0, 0.0]), dtype=float)
            except (TypeError, ValueError):
                return "malformed"
            if p.shape != (3,) or v.shape != (3,):
                return "malformed"
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
                return "nonfinite"
            if np.any(p < self.workspace[0]) or np.any(p > self.workspace[1]) or np.linalg.norm(v) > self.max_speed:
                return "out_of_range"
            grasp = hm.get("grasp")
            if grasp is not None and not isinstance(grasp, bool):
                return "malformed"
            hands[h] = HandCommand(p, v, None, grasp)
        offset = arrival - t_msg
        if self._offset is not None and offset < self._offset - self.max_age:
            return "out_of_range"  # a time stamp from the future would make every later message stale
        if self._offset is None or offset < self._offset:
            self._offset = offset
        age = offset - self._offset
        if age > self.max_age:
            return "stale"
        if self._last_seq is not None and seq <= self._last_seq:
            return "out_of_order"
        self._last_seq = seq
        self._latest = (arrival, age, hands, float(variance))
        self.accepted += 1
        return None

    def poll(self) -> None:
        """Read every datagram waiting on the socket."""
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            arrival = self.clock()
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                self.rejected["malformed"] += 1
                continue
            for line in text.splitlines():
                if not line.strip():
                    continue
                reason = self._parse(line, arrival)
                if reason is not None:
                    self.rejected[reason] += 1

    def command(self, t: float, observation) -> OperatorCommand | None:
        self.poll()
        if self._latest is None:
            return None
        arrival, age, hands, variance = self._latest
        now = self.clock()
        if now - arrival > self.timeout:
            return None
        return OperatorCommand.with_variance(t - age - (now - arrival), hands, variance)
