"""Tasks from TOML: scene sampling, scripted demonstrations, objects, operators, success.

A task file (``tasks/<name>.toml``) is the one place a user changes a scenario: which robot and
hands, the frames, how a scene is sampled (in the demonstrated range and outside it), the object's
physical parameters, how many demonstrations and how they vary, the model's settings (K, horizon,
R), the sharing settings (Σ_op), the operator's behaviour per evaluation condition and the
success criteria. What differs between kinds of task (where the handles are, what the scripted
demonstrator does, what success means) lives in one module per kind (``valve.py``,
``bimanual.py``), selected by the file's ``kind``; those modules read every number from the file.

Units: metres, seconds, radians (keys ending in ``_deg`` are degrees). Frames: the world is the
robot's base frame, z up.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

from ..errors import ConfigError, InputError
from ..frames import Frame, StateLayout
from ..learn.demos import Demonstration
from ..minjerk import MinJerkPath

__all__ = [
    "Scene",
    "Task",
    "TaskDemonstration",
    "Keyframes",
    "list_tasks",
    "load_task",
    "tasks_dir",
]


def tasks_dir() -> Path:
    """Directory of the shipped tasks: ``$TELEASSIST_TASKS`` or ``<repo>/tasks``."""
    env = os.environ.get("TELEASSIST_TASKS")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "tasks"


def list_tasks() -> list[str]:
    """Names of the shipped tasks."""
    d = tasks_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


@dataclass(frozen=True)
class Scene:
    """One situation: the frames' poses (world = robot base) and the task's parameters for it.

    Attributes:
        frames: frame name → ``pin.SE3`` pose in the world.
        params: e.g. the valve's target turning angle ``turn`` [rad].
        range: ``"in"`` or ``"out"`` (of the demonstrated range).
    """

    frames: Mapping[str, pin.SE3]
    params: Mapping[str, float] = field(default_factory=dict)
    range: str = "in"

    def pose(self, name: str) -> pin.SE3:
        return self.frames[name]

    def to_dict(self) -> dict:
        return {
            "frames": {k: {"rotation": v.rotation.tolist(), "translation": v.translation.tolist()} for k, v in self.frames.items()},
            "params": dict(self.params),
            "range": self.range,
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "Scene":
        frames = {k: pin.SE3(np.array(v["rotation"]), np.array(v["translation"])) for k, v in d["frames"].items()}
        return cls(frames, dict(d.get("params", {})), d.get("range", "in"))


@dataclass(frozen=True)
class Keyframes:
    """A scripted motion: via points per hand, segment durations, holds and a grip schedule.

    Attributes:
        points: (n, H, 3) via points [m] (world).
        durations: (n - 1,) segment durations [s].
        arcs: optional per segment index → callable(s in [0,1]) → (H, 3) positions, for segments
            that follow a curve (the valve's rim) instead of a straight line; s is the
            minimum-jerk phase of the segment.
        grip: (n - 1,) gripper state during each segment (1 closed, 0 open).
    """

    points: np.ndarray
    durations: np.ndarray
    grip: np.ndarray
    arcs: Mapping[int, Any] = field(default_factory=dict)

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Times (T,), positions (T, H*3), velocities (T, H*3) and grip (T,) every ``dt``."""
        n, H, _ = self.points.shape
        T_total = float(np.sum(self.durations))
        t = np.arange(0.0, T_total + 0.5 * dt, dt)
        flat = self.points.reshape(n, H * 3)
        path = MinJerkPath(flat, self.durations)
        x, xd = path(t)
        grip = np.zeros(t.shape[0])
        for i in range(n - 1):
            t0 = path.starts[i]
            m = (t >= t0) & (t <= t0 + self.durations[i] + 1e-12)
            grip[m] = self.grip[i]
            if i in self.arcs:
                s = np.clip((t[m] - t0) / self.durations[i], 0, 1)
                shape = 10 * s**3 - 15 * s**4 + 6 * s**5
                pts = np.stack([self.arcs[i](si).reshape(-1) for si in shape])
                x[m] = pts
        # velocities of curved segments by central differences of the sampled positions
        if self.arcs:
            xd = np.gradient(x, t, axis=0)
            xd[0] = 0.0
            xd[-1] = 0.0
        return t, x, xd, grip


class TaskDemonstration(Demonstration):
    """A demonstration with the gripper's state (T,) (1 closed, 0 open) and the scene it was made in."""

    def __init__(self, *args: Any, grip: np.ndarray, scene: Scene, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.grip = np.asarray(grip, dtype=float).reshape(-1)
        if self.grip.shape[0] != self.n_steps:
            raise InputError(f"{self.name}: grip: expected {self.n_steps} samples, got {self.grip.shape[0]}")
        self.scene = scene


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    return pin.rpy.rpyToMatrix(0.0, pitch, yaw)


#: The keys a task file may have, per table ("conditions.*" is every condition's table); a kind
#: module adds its own with ``KEYS`` (same form). A key not listed is rejected with the closest valid
#: name: a misspelt key must not be silently ignored. Add a key here when the code starts reading it.
_OPERATOR_KEYS = ("speed", "noise", "tremor", "latency", "dropouts", "bias", "variance")
#: the reacting operator's settings ([person] and per condition; teleassist.sim.person.ReactingOperator)
_PERSON_KEYS = ("delay", "perception_noise", "depth_noise", "fixation", "threshold", "motor_cv", "fitts_a", "fitts_b", "min_duration",
                "max_duration", "max_speed", "refractory", "engagement", "patience", "progress_speed", "variance", "dropouts",
                "max_angular_speed", "rotation_noise", "progress_rate")
#: a pose model's covariance structure ([model] pose_coupling; ModelSettings.pose_coupling)
POSE_COUPLINGS = ("full", "separate")
#: which operator a condition runs with ("operator" key of a condition; default "reacting")
OPERATOR_KINDS = ("reacting", "scripted", "passive", "absent")
KEYS: dict[str, tuple[str, ...]] = {
    "": ("name", "kind", "description", "robot", "hands", "frames", "duration", "scene", "object", "demonstrations",
         "model", "sharing", "operator", "person", "conditions", "success", "options"),
    "scene": ("in", "out"),
    "scene.in": ("position_min", "position_max", "yaw_deg", "pitch_deg"),
    "scene.out": ("position_min", "position_max", "yaw_deg", "pitch_deg"),
    "demonstrations": ("count", "dt", "speed", "noise", "segments", "standoff", "start_noise", "via_noise"),
    "model": ("n_components", "init", "reg", "horizon", "replan_every", "control_weight", "progress_tolerance",
              "min_rate", "max_rate", "load_compensation", "grasp_speed", "grip_wait", "stiffness_rate", "option_evidence",
              "held_orientation_gain", "option_hold", "orientation", "pose_coupling"),
    "sharing": ("operator_variance", "ramp_time", "yield_to_operator", "command_filter_hz", "weld_leave_distance", "weld_on_plane",
                "weld_leave_trust"),
    "operator": _OPERATOR_KEYS,
    "person": _PERSON_KEYS,
    "conditions.*": tuple(dict.fromkeys(_OPERATOR_KEYS + _PERSON_KEYS + ("scene", "operator", "option"))),
    "object": (),
    "success": (),
}


def _check_keys(path: Path, raw: Mapping, extra: Mapping[str, tuple[str, ...]]) -> None:
    """ConfigError for a key that no table of the task (or of its kind) has, naming the closest one."""
    import difflib

    def check(prefix: str, schema_key: str, table: Any) -> None:
        allowed = KEYS.get(schema_key, ()) + tuple(extra.get(schema_key, ()))
        if not isinstance(table, Mapping):
            return  # the typed readers report a table of the wrong type
        for key in table:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.5)
                hint = f"did you mean {close[0]!r}?" if close else f"valid: {sorted(allowed)}"
                raise ConfigError(path, f"{prefix}{key}", f"unknown field; {hint}")

    check("", "", raw)
    for name in KEYS[""]:
        sub = raw.get(name)
        if name == "conditions" and isinstance(sub, Mapping):
            for cname, cond in sub.items():
                check(f"conditions.{cname}.", "conditions.*", cond)
        elif name == "scene" and isinstance(sub, Mapping):
            check("scene.", "scene", sub)
            for r in ("in", "out"):
                check(f"scene.{r}.", f"scene.{r}", sub.get(r, {}))
        elif isinstance(sub, Mapping) and name in KEYS:
            check(f"{name}.", name, sub)


class _Reader:
    """Typed access to the TOML tables with ConfigError(path, field, problem)."""

    def __init__(self, path: Path, raw: Mapping):
        self.path = path
        self.raw = raw

    def table(self, name: str, required: bool = True) -> Mapping:
        node: Any = self.raw
        for part in name.split("."):
            if not isinstance(node, Mapping) or part not in node:
                if required:
                    raise ConfigError(self.path, name, "missing table")
                return {}
            node = node[part]
        if not isinstance(node, Mapping):
            raise ConfigError(self.path, name, f"expected a table, got {node!r}")
        return node

    def number(self, table: str, key: str, default: Any = ..., positive: bool = False, nonneg: bool = False) -> float:
        tab = self.table(table) if table else self.raw
        if key not in tab:
            if default is ...:
                raise ConfigError(self.path, f"{table}.{key}" if table else key, "missing field")
            return default
        v = tab[key]
        name = f"{table}.{key}" if table else key
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.path, name, f"expected a finite number, got {v!r}")
        if positive and not v > 0:
            raise ConfigError(self.path, name, f"expected a positive number, got {v!r}")
        if nonneg and v < 0:
            raise ConfigError(self.path, name, f"expected a non-negative number, got {v!r}")
        return float(v)

    def integer(self, table: str, key: str, minimum: int = 1, maximum: int | None = None) -> int:
        """An integer >= ``minimum`` (2.9 is an error, not 2) and <= ``maximum``: a bound where a size
        is allocated from it (model.horizon 1e8 was killed for memory, demonstrations.count 1e8 ran
        for ever on ecad187)."""
        v = self.number(table, key)
        if v != int(v) or v < minimum:
            raise ConfigError(self.path, f"{table}.{key}", f"expected an integer >= {minimum}, got {self.table(table)[key]!r}")
        if maximum is not None and v > maximum:
            raise ConfigError(self.path, f"{table}.{key}", f"expected an integer <= {maximum}, got {self.table(table)[key]!r}")
        return int(v)

    def vector(self, table: str, key: str, n: int | None = None, default: Any = ...) -> np.ndarray:
        tab = self.table(table)
        name = f"{table}.{key}"
        if key not in tab:
            if default is ...:
                raise ConfigError(self.path, name, "missing field")
            return np.asarray(default, dtype=float)
        v = tab[key]
        if not isinstance(v, list) or (n is not None and len(v) != n) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
        ):
            raise ConfigError(self.path, name, f"expected a list of {n if n else 'some'} finite numbers, got {v!r}")
        return np.asarray(v, dtype=float)

    def interval(self, table: str, key: str, default: Any = ...) -> tuple[float, float]:
        v = self.vector(table, key, 2, default)
        if v[0] > v[1]:
            raise ConfigError(self.path, f"{table}.{key}", f"expected [low, high] with low <= high, got {v.tolist()}")
        return float(v[0]), float(v[1])

    def string(self, table: str, key: str, default: Any = ...) -> str:
        tab = self.table(table) if table else self.raw
        name = f"{table}.{key}" if table else key
        if key not in tab:
            if default is ...:
                raise ConfigError(self.path, name, "missing field")
            return default
        v = tab[key]
        if not isinstance(v, str):
            raise ConfigError(self.path, name, f"expected a string, got {v!r}")
        return v

    def strings(self, table: str, key: str) -> list[str]:
        tab = self.table(table) if table else self.raw
        name = f"{table}.{key}" if table else key
        v = tab.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise ConfigError(self.path, name, f"expected a non-empty list of strings, got {v!r}")
        return v


@dataclass(frozen=True)
class ModelSettings:
    """The ``[model]`` table: TP-GMM and MPC settings."""

    n_components: int
    init: str
    reg: float | tuple[float, float]
    horizon: int
    replan_every: int
    control_weight: float
    progress_tolerance: tuple[float, float]
    dt: float
    min_rate: float = 0.2
    max_rate: float = 1.0
    load_compensation: float = 0.0
    grasp_speed: float = 0.02
    grip_wait: float = 0.15
    stiffness_rate: float = 0.04
    option_evidence: str = "position"
    held_orientation_gain: float = 1.0
    option_hold: float = 0.0
    #: a pose model's covariances (``[model] pose_coupling``): "full" (as fitted), or "separate": each
    #: component's positions and linear velocities uncorrelated with its orientations and angular
    #: velocities in every frame (:func:`teleassist.assistant.pose.separate_position_orientation`)
    pose_coupling: str = "full"

    def reg_vector(self, n_positions: int) -> float | np.ndarray:
        """The TP-GMM's ``reg`` for a state of ``n_positions`` positions then as many velocities:
        the number itself, or ``[position] * n + [velocity] * n`` [m², (m/s)²]."""
        if np.ndim(self.reg) == 0:
            return float(self.reg)
        return np.repeat(np.asarray(self.reg, float), int(n_positions))


@dataclass(frozen=True)
class SharingSettings:
    """The ``[sharing]`` table."""

    operator_variance: float
    ramp_time: float
    yield_to_operator: bool = False
    command_filter_hz: float = 8.0  # the operator's command filter's corner frequency [Hz] (0: off)
    # shared mode with a welded object (teleassist.assistant.held.WeldLeave): a command this far off the
    # held object's plane [m] may leave it; components this far off it [m] are off its path; the
    # operator's variance × this while it leaves
    weld_leave_distance: float = 0.04
    weld_on_plane: float = 0.02
    weld_leave_trust: float = 1e4


def _option_evidence(path, value: str) -> str:
    """``model.option_evidence``: what the options' posterior reads (teleassist.assistant.options)."""
    if value not in ("position", "direction"):
        raise ConfigError(path, "model.option_evidence", f"expected 'position' or 'direction', got {value!r}")
    return value


def _flag(path, table, key: str, name: str = "sharing") -> bool:
    v = table.get(key, False)
    if not isinstance(v, bool):
        raise ConfigError(path, f"{name}.{key}", f"expected true or false, got {v!r}")
    return v


class Task:
    """A task loaded from TOML (see the module docstring). Use :func:`load_task`."""

    def __init__(self, path: Path, raw: Mapping) -> None:
        from . import bimanual, valve  # kind modules

        r = _Reader(path, raw)
        self._option_tasks: dict[str, "Task"] = {}
        self.source = path
        self.raw = MappingProxyType(dict(raw))
        self.name = r.string("", "name")
        self.kind = r.string("", "kind")
        kinds = {"valve": valve, "bimanual": bimanual}
        if self.kind not in kinds:
            raise ConfigError(path, "kind", f"unknown kind {self.kind!r}; expected one of {sorted(kinds)}")
        self.impl = kinds[self.kind]
        _check_keys(path, raw, getattr(self.impl, "KEYS", {}))
        self.description = r.string("", "description", "")
        self.robot = r.string("", "robot")
        self.hands = r.strings("", "hands")
        for h in self.hands:
            if h not in ("left", "right"):
                raise ConfigError(path, "hands", f"unknown hand {h!r}; expected 'left' or 'right'")
        self.frame_names = r.strings("", "frames")
        if self.frame_names[0] != "robot":
            raise ConfigError(path, "frames", "the first frame must be 'robot' (the robot's base)")
        self.duration = r.number("", "duration", positive=True)
        self.layout = StateLayout(len(self.hands), 3, 2)

        self.scene_ranges = {}
        for rng_name in ("in", "out"):
            t = f"scene.{rng_name}"
            r.table(t)
            lo = r.vector(t, "position_min", 3)
            hi = r.vector(t, "position_max", 3)
            if np.any(lo > hi):
                raise ConfigError(path, f"{t}.position_min", "must be <= position_max componentwise")
            self.scene_ranges[rng_name] = dict(
                position_min=lo,
                position_max=hi,
                yaw=np.radians(_angle_interval(r, t, "yaw_deg")),
                pitch=np.radians(_angle_interval(r, t, "pitch_deg")),
            )

        m = "model"
        r.table(m)
        K = r.integer(m, "n_components", 1, 1000)
        init = r.string(m, "init", "kbins")
        if init not in ("kbins", "kmeans"):
            raise ConfigError(path, "model.init", f"expected 'kbins' or 'kmeans', got {init!r}")
        horizon = r.integer(m, "horizon", 2, 10_000)
        every = r.integer(m, "replan_every")
        tol = r.interval(m, "progress_tolerance", [2.0, 4.0])
        if not 0 < tol[0] < tol[1]:
            raise ConfigError(path, "model.progress_tolerance", "expected 0 < low < high")
        self.model = ModelSettings(
            n_components=int(K),
            init=init,
            reg=_read_reg(r, m),
            horizon=max(2, int(horizon)),
            replan_every=max(1, int(every)),
            control_weight=r.number(m, "control_weight", positive=True),
            progress_tolerance=tol,
            dt=_demo_dt(r),
            min_rate=_fraction(r, m, "min_rate", 0.2),
            max_rate=_max_rate(r, m),
            load_compensation=r.number(m, "load_compensation", 0.0, nonneg=True),
            grasp_speed=r.number(m, "grasp_speed", 0.02, positive=True),
            grip_wait=r.number(m, "grip_wait", 0.15, nonneg=True),
            stiffness_rate=r.number(m, "stiffness_rate", 0.04, positive=True),
            option_evidence=_option_evidence(path, r.string(m, "option_evidence", "position")),
            held_orientation_gain=_fraction(r, m, "held_orientation_gain", 1.0),
            option_hold=r.number(m, "option_hold", 0.0, nonneg=True),
            pose_coupling=r.string(m, "pose_coupling", "full"),
        )
        if self.model.pose_coupling not in POSE_COUPLINGS:
            raise ConfigError(path, "model.pose_coupling", f"expected one of {list(POSE_COUPLINGS)}, got {self.model.pose_coupling!r}")
        #: the task's hands are poses (issue 14): demonstrations with orientation
        #: (:meth:`oriented_demonstrations`), operators that turn the wrist, the grasp's orientation
        #: error in the metrics. ``[model] orientation`` (default false: positions only)
        self.orientation = _flag(path, r.table(m), "orientation", m)
        s = "sharing"
        r.table(s)
        self.sharing = SharingSettings(
            operator_variance=r.number(s, "operator_variance", positive=True),
            ramp_time=r.number(s, "ramp_time", 0.5, nonneg=True),
            yield_to_operator=_flag(path, r.table(s), "yield_to_operator"),
            command_filter_hz=r.number(s, "command_filter_hz", 8.0, nonneg=True),
            weld_leave_distance=r.number(s, "weld_leave_distance", 0.04, positive=True),
            weld_on_plane=r.number(s, "weld_on_plane", 0.02, nonneg=True),
            weld_leave_trust=r.number(s, "weld_leave_trust", 1e4, positive=True),
        )
        sh = self.sharing  # the weld thresholds' own rules (teleassist.assistant.held.WeldLeave)
        if not sh.weld_on_plane < sh.weld_leave_distance:
            raise ConfigError(path, "sharing.weld_on_plane", f"expected below sharing.weld_leave_distance ({sh.weld_leave_distance} m), got {sh.weld_on_plane!r}")
        if not sh.weld_leave_trust >= 1.0:
            raise ConfigError(path, "sharing.weld_leave_trust", f"expected >= 1 (a factor on the operator's variance), got {sh.weld_leave_trust!r}")
        self.demo = dict(r.table("demonstrations"))
        self.demo_count = r.integer("demonstrations", "count", 2, 1000)
        self.speed = r.interval("demonstrations", "speed", [1.0, 1.0])
        if self.speed[0] <= 0:
            raise ConfigError(path, "demonstrations.speed", f"expected 0 < low <= high, got {list(self.speed)}")
        r.number("demonstrations", "noise", 0.0, nonneg=True)
        self.object = dict(r.table("object"))
        self.operator_settings = dict(r.table("operator", required=False))
        self.person_settings = dict(r.table("person", required=False))
        self.conditions = {"nominal": {}}
        for name, cond in r.table("conditions", required=False).items():
            if not isinstance(cond, Mapping):
                raise ConfigError(path, f"conditions.{name}", f"expected a table, got {cond!r}")
            self.conditions[name] = dict(cond)
        self.success_settings = dict(r.table("success"))
        self.reader = r
        _check_operator(r, "operator", self.operator_settings)
        _check_person(r, "person", self.person_settings)
        for name, cond in self.conditions.items():
            _check_operator(r, f"conditions.{name}", cond)
            _check_person(r, f"conditions.{name}", cond)
            kind = cond.get("operator", "reacting")
            if kind not in OPERATOR_KINDS:
                raise ConfigError(path, f"conditions.{name}.operator", f"expected one of {list(OPERATOR_KINDS)}, got {kind!r}")
            if "scene" in cond and cond["scene"] not in self.scene_ranges:
                raise ConfigError(path, f"conditions.{name}.scene", f"expected 'in' or 'out', got {cond['scene']!r}")
        self.impl.validate(self)
        self.options, self.option_prior = _read_options(self, raw)
        for name, cond in self.conditions.items():
            if "option" in cond:
                v = cond["option"]
                if not self.options:
                    raise ConfigError(path, f"conditions.{name}.option", "the task declares no [options]")
                if v not in self.options and v != "alternate":
                    raise ConfigError(path, f"conditions.{name}.option", f"expected one of {list(self.options) + ['alternate']}, got {v!r}")

    def __repr__(self) -> str:
        extra = f", overrides={dict(self.overrides)}" if self.overrides else ""
        return f"Task({self.name!r}, kind={self.kind!r}, robot={self.robot!r}, hands={self.hands}{extra})"

    # -- variants of the file ---------------------------------------------------------------------

    overrides: Mapping[str, Any] = MappingProxyType({})

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Task":
        """This task with some of its file's keys replaced, validated like a file.

        ``overrides`` maps dotted keys of the TOML table (``"operator.latency"``,
        ``"conditions.noisy_delayed.noise"``, ``"model.n_components"``) to new values. A key must
        exist in the file and keep its kind (number, string, boolean, list, table); a leading ``+``
        (``"+model.min_rate"``) adds a key the file does not have (Hydra's convention), its parent
        table must exist. The new table goes through the same checks as a file; errors read
        ``<file>: <field>: <problem>``. The result's ``overrides`` records what was changed.
        """
        raw = _plain(self.raw)
        done = dict(self.overrides)
        for key, value in overrides.items():
            add = key.startswith("+")
            dotted = key[1:] if add else key
            parts = dotted.split(".")
            if not dotted or any(not p for p in parts):
                raise ConfigError(self.source, key, "expected a dotted key such as operator.latency")
            node: Any = raw
            for i, part in enumerate(parts[:-1]):
                if not isinstance(node, dict) or part not in node or not isinstance(node[part], dict):
                    raise ConfigError(self.source, dotted, f"no table [{'.'.join(parts[: i + 1])}] in the task file")
                node = node[part]
            leaf = parts[-1]
            if leaf not in node and not add:
                have = ", ".join(sorted(k for k in node)) if node is not raw else "top-level keys"
                raise ConfigError(self.source, dotted, f"no such key in the task file (there: {have}); write +{dotted} to add it")
            if leaf in node:
                old = node[leaf]
                if _toml_kind(old) != _toml_kind(value):
                    raise ConfigError(self.source, dotted, f"expected a {_toml_kind(old)} like the file's {old!r}, got {value!r}")
            node[leaf] = copy.deepcopy(value)
            done[dotted] = value
        task = Task(self.source, raw)
        task.overrides = MappingProxyType(done)
        return task

    def file_hash(self) -> str:
        """sha256 (hex) of the task file's bytes as it is now on disk ("" if it is gone)."""
        try:
            return hashlib.sha256(Path(self.source).read_bytes()).hexdigest()
        except OSError:
            return ""

    def fingerprint(self, exclude: tuple[str, ...] = ()) -> str:
        """sha256 (hex) of the task's table (file + overrides), without the top-level ``exclude`` keys."""
        raw = {k: v for k, v in _plain(self.raw).items() if k not in exclude}
        return hashlib.sha256(json.dumps([str(self.source), raw], sort_keys=True, default=str).encode()).hexdigest()

    # -- options ----------------------------------------------------------------------------------

    def option_task(self, name: str) -> "Task":
        """The task as it is done with option ``name``: its ``[demonstrations]`` with the option's
        parameters in place of the file's, without ``[options]`` (a plain task: its demonstrations,
        scenes' parameters, the person's intent and success are those of that option)."""
        if name not in self.options:
            raise InputError(f"option: expected one of {list(self.options)}, got {name!r}")
        cached = self._option_tasks.get(name)
        if cached is None:
            cached = self._option_tasks[name] = Task(self.source, _option_raw(self.raw, self.options[name]))
            cached.overrides = self.overrides
        return cached

    def wanted_option(self, condition: str = "nominal", seed: int = 0) -> str | None:
        """The option the operator wants in ``condition``: the condition's ``option``, or (a
        condition without one, or ``option = "alternate"``) option ``seed mod n`` in the file's
        order: each option in half the seeds of an evaluation (the sweep sets a hashed seed's
        residue mod n to the replicate's, :meth:`Sweep.trials`; ``--plain-seeds`` 0, 1, 2, ...
        alternate by themselves). ``None``: no options."""
        if not self.options:
            return None
        v = self.conditions.get(condition, {}).get("option", "alternate")
        names = list(self.options)
        return names[int(seed) % len(names)] if v == "alternate" else str(v)

    # -- scenes -----------------------------------------------------------------------------------

    def sample_scene(self, rng: np.random.Generator, range: str = "in", **params: float) -> Scene:
        """A scene with the object's frame sampled uniformly over the task's ``range`` ("in"/"out")."""
        if range not in self.scene_ranges:
            raise InputError(f"range: expected 'in' or 'out', got {range!r}")
        sr = self.scene_ranges[range]
        p = rng.uniform(sr["position_min"], sr["position_max"])
        yaw = rng.uniform(*sr["yaw"])
        pitch = rng.uniform(*sr["pitch"])
        R = _rotation(yaw, pitch) @ self.impl.base_rotation()
        frames = {"robot": pin.SE3.Identity(), self.frame_names[1]: pin.SE3(R, p)}
        defaults = self.impl.scene_params(self, rng)
        defaults.update(params)
        return Scene(frames, defaults, range)

    def frames_for(self, scene: Scene) -> list[Frame]:
        """The task's frames (in the order of ``frames``) on its state layout for a scene."""
        return [Frame.from_pose(scene.frames[n], layout=self.layout, name=n) for n in self.frame_names]

    # -- demonstrations ---------------------------------------------------------------------------

    def keyframes(self, scene: Scene, rest: np.ndarray, rng: np.random.Generator, speed: float = 1.0) -> Keyframes:
        """The scripted motion for ``scene`` from the hands' rest positions ``rest`` (H, 3) [m]."""
        return self.impl.keyframes(self, scene, np.asarray(rest, dtype=float), rng, speed)

    def demonstrations(
        self, n: int | None = None, rng: np.random.Generator | None = None, rest: np.ndarray | None = None
    ) -> list[TaskDemonstration]:
        """``n`` scripted demonstrations in task space, each in a scene sampled in range.

        Human-like: minimum-jerk segments, start/via points that vary, per-demo speed, noise.
        ``rest`` (H, 3) are the hands' rest positions [m] (default: the robot's default posture).
        """
        n = self.demo_count if n is None else int(n)
        if n < 2:
            raise InputError(f"n: need at least 2 demonstrations, got {n}")
        rng = np.random.default_rng(0) if rng is None else rng
        rest = self.rest_positions() if rest is None else np.asarray(rest, dtype=float)
        dt = self.model.dt
        noise = float(self.demo.get("noise", 0.0))
        demos = []
        for i in range(n):
            scene = self.sample_scene(rng, "in", **self.impl.demo_params(self, rng))
            kf = self.keyframes(scene, rest, rng, speed=rng.uniform(*self.speed))
            t, x, xd, grip = kf.sample(dt)
            if noise > 0:
                x = x + rng.normal(0.0, noise, x.shape)
            states = np.hstack([x, xd])
            demos.append(
                TaskDemonstration(
                    t, states, self.frames_for(scene), layout=self.layout, name=f"{self.name}[{i}]", grip=grip, scene=scene
                )
            )
        return demos

    def oriented_demonstrations(self, n: int | None = None, rng: np.random.Generator | None = None) -> list:
        """``n`` (default the file's ``count``) scripted demonstrations with the hands' orientations,
        each a :class:`teleassist.scenarios.oriented.OrientedDemonstration` (times, positions,
        velocities, unit quaternions x, y, z, w per hand, angular velocities [rad/s], grip, frame poses):
        the scenes and positions of :meth:`demonstrations` drawn the same way, the orientations those of
        the grips the operators and the metrics use -- a valve's scene grip
        (:func:`teleassist.scenarios.oriented.scene_grip`: the habitual grip rolled about the handle's
        axis as the wrist needs for the turn in that scene), a box's grip per hand in the box frame
        (:func:`teleassist.scenarios.oriented.box_grip`, turning with the box). ``rng`` default
        ``numpy.random.default_rng(0)``. Valve and bimanual tasks (InputError otherwise)."""
        from .oriented import oriented_demonstrations

        n = self.demo_count if n is None else int(n)
        if n < 2:
            raise InputError(f"n: need at least 2 demonstrations, got {n}")
        rng = np.random.default_rng(0) if rng is None else rng
        return oriented_demonstrations(self, n, rng)

    def unreachable(self, scene: Scene, robot: Any = None, tolerance: float = 0.02, torque_margin: float = 0.8) -> str | None:
        """Why ``robot`` (default the task's) cannot do the task in ``scene``, or ``None`` when it can.

        Every point the hands must pass through (the scripted motion's via points and its arcs,
        sampled) is solved by damped least-squares inverse kinematics of the hands' positions within
        the joint limits, warm-started from the default posture and then from the previous point; a
        point that stays further than ``tolerance`` [m] away is the reason (which hand, where [m],
        how far, which joints sit on a limit), and so is a posture where gravity alone needs more
        than ``torque_margin`` of a joint's torque limit (nothing would be left to move or to hold).
        """
        from ..robot import load_robot

        robot = load_robot(self.robot) if robot is None else robot
        m, d = robot.model, robot.model.createData()
        hands = [robot.hand(h) for h in self.hands]
        kf = self.keyframes(scene, self.rest_positions(robot), np.random.default_rng(0))
        points = [kf.points[i] for i in range(1, kf.points.shape[0] - 1)]
        for i, arc in kf.arcs.items():
            points += [np.asarray(arc(s), dtype=float).reshape(len(hands), 3) for s in np.linspace(0.0, 1.0, 9)]
        free = slice(6, m.nv) if robot.floating_base else slice(0, m.nv)
        limited = np.isfinite(robot.q_min) & np.isfinite(robot.q_max)
        if robot.floating_base:
            limited[:7] = False
        q = robot.q_default.copy()
        for target in points:
            q, err = _hand_ik(m, d, hands, q, target, free, robot.q_min, robot.q_max, limited, q_rest=robot.q_default)
            k = int(np.argmax(err))
            if err[k] > tolerance:
                at_limit = [
                    _joint_name(m, iq) for iq in np.flatnonzero(limited & ((q <= robot.q_min + 1e-6) | (q >= robot.q_max - 1e-6)))
                ]
                return (
                    f"the {self.hands[k]} hand cannot reach {np.round(target[k], 3).tolist()} m (world): it stays "
                    f"{100 * err[k]:.1f} cm away within the joint limits"
                    + (f" ({', '.join(at_limit)} at a limit)" if at_limit else "")
                )
            if not robot.floating_base:  # (standing: the feet's contact forces share the load)
                g = pin.computeGeneralizedGravity(m, d, q)
                ratio = np.abs(g) / robot.tau_max
                j = int(np.argmax(ratio))
                if ratio[j] > torque_margin:
                    return (
                        f"with the {' and '.join(self.hands)} hand at {np.round(target.reshape(-1), 3).tolist()} m (world) "
                        "the robot would need "
                        f"{abs(g[j]):.0f} N·m at {_joint_name(m, m.joints[_joint_of_v(m, j)].idx_q)} against gravity alone, "
                        f"more than {100 * torque_margin:.0f} % of its {robot.tau_max[j]:g} N·m limit"
                    )
        return None

    def rest_positions(self, robot: Any = None) -> np.ndarray:
        """The hands' positions (H, 3) [m] at the robot's default posture."""
        from ..robot import load_robot

        robot = load_robot(self.robot) if robot is None else robot
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, robot.q_default)
        return np.stack([robot.hand_placement(data, h).translation for h in self.hands])

    # -- simulation pieces ------------------------------------------------------------------------

    def objects(self, scene: Scene) -> list:
        """The simulated objects of a scene (teleassist.sim.objects)."""
        return self.impl.objects(self, scene)

    def operator_kind(self, condition: str = "nominal") -> str:
        """Which operator the ``condition`` runs with: ``"reacting"`` (default; a simulated person in
        closed loop, :mod:`teleassist.sim.person`), ``"scripted"`` (open loop), ``"passive"`` or
        ``"absent"``."""
        if condition not in self.conditions:
            raise InputError(f"condition: unknown {condition!r}; the task has {sorted(self.conditions)}")
        return str(self.conditions[condition].get("operator", "reacting"))

    def operator(
        self, scene: Scene, rng: np.random.Generator, condition: str = "nominal", rest: np.ndarray | None = None, kind: str | None = None
    ):
        """The operator for ``scene`` under an evaluation ``condition`` of the task file (its kind from
        the condition, or ``kind``: one of ``OPERATOR_KINDS``)."""
        kind = self.operator_kind(condition) if kind is None else kind
        if kind not in OPERATOR_KINDS:
            raise InputError(f"kind: expected one of {list(OPERATOR_KINDS)}, got {kind!r}")
        cond = dict(self.conditions[condition])
        cond["operator"] = kind
        return self.impl.operator(self, scene, rng, cond, rest)

    def success(self, log: Any, scene: Scene | None = None) -> dict:
        """Success and metrics of a run's log: ``{"success": bool, "reason": str, ...}``."""
        return self.impl.success(self, log, scene)


def _hand_ik(model, data, hands, q, target, free, q_min, q_max, limited, iterations: int = 200, q_rest=None):
    """Damped least-squares IK of the hands' tool points to ``target`` (H, 3) [m], joints clipped
    to their limits after every step; returns (q, per-hand distance left [m])."""
    H = len(hands)
    J = np.zeros((3 * H, model.nv))
    err = np.full(H, np.inf)
    for _ in range(iterations):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        e = np.concatenate([target[i] - data.oMf[h.tool_frame_id].translation for i, h in enumerate(hands)])
        err = np.linalg.norm(e.reshape(H, 3), axis=1)
        if err.max() < 1e-4:
            break
        for i, h in enumerate(hands):
            J[3 * i : 3 * i + 3] = pin.getFrameJacobian(model, data, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:3]
        Jf = J[:, free]
        dq = np.zeros(model.nv)
        A = Jf.T @ np.linalg.inv(Jf @ Jf.T + 1e-4 * np.eye(3 * H))
        dq[free] = A @ e
        if q_rest is not None:  # in the null space of the hands: back towards the rest posture
            back = 0.1 * pin.difference(model, q, q_rest)[free]
            dq[free] += back - A @ (Jf @ back)
        norm = np.linalg.norm(dq)
        if norm > 0.3:
            dq *= 0.3 / norm
        q = pin.integrate(model, q, dq)
        q[limited] = np.clip(q[limited], q_min[limited], q_max[limited])
    return q, err


def _pose_ik(model, data, frame_id: int, q, position, rotation, q_min, q_max, limited, q_rest, iterations: int = 200,
             rest_gain=0.1, avoid: float = 0.3):
    """Damped least-squares IK of frame ``frame_id``'s pose to (``position`` (3,) [m], ``rotation``
    (3, 3)), world frame, within the joint limits: a joint on a limit that the step would push further
    out is left out of that step (an active set, so the others make up for it), every joint clipped
    after each step. In the hand's null space: back towards ``q_rest`` (gain ``rest_gain`` per step,
    a number or one per velocity dof) and away from a limit closer than ``avoid`` [rad] (the
    redundancy spent on margin). Returns (q, position error [m], orientation error [rad])."""
    e = np.full(6, np.inf)
    lim_v = np.zeros(model.nv, bool)  # the limited one-dof joints, by velocity index
    iq_of_v = np.zeros(model.nv, int)
    for j in range(1, model.njoints):
        if model.joints[j].nq == 1 and model.joints[j].nv == 1 and limited[model.joints[j].idx_q]:
            lim_v[model.joints[j].idx_v] = True
            iq_of_v[model.joints[j].idx_v] = model.joints[j].idx_q
    iq = iq_of_v[lim_v]
    for _ in range(iterations):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        M = data.oMf[frame_id]
        e = np.concatenate([position - M.translation, M.rotation @ pin.log3(M.rotation.T @ rotation)])
        back = rest_gain * pin.difference(model, q, q_rest)
        back[lim_v] += np.maximum(0.0, avoid - (q[iq] - q_min[iq])) - np.maximum(0.0, avoid - (q_max[iq] - q[iq]))
        if np.linalg.norm(e[:3]) < 1e-5 and np.linalg.norm(e[3:]) < 1e-4 and np.linalg.norm(back) < 1e-3:
            break
        J = pin.getFrameJacobian(model, data, frame_id, pin.LOCAL_WORLD_ALIGNED)
        free = np.ones(model.nv, bool)
        dq = np.zeros(model.nv)
        for _k in range(4):
            Jf = J[:, free]
            A = Jf.T @ np.linalg.inv(Jf @ Jf.T + 1e-4 * np.eye(6))
            dq = np.zeros(model.nv)
            dq[free] = A @ e + back[free] - A @ (Jf @ back[free])
            at_lo, at_hi = np.zeros(model.nv, bool), np.zeros(model.nv, bool)
            at_lo[lim_v], at_hi[lim_v] = q[iq] <= q_min[iq] + 1e-9, q[iq] >= q_max[iq] - 1e-9
            out = (at_lo & (dq < 0)) | (at_hi & (dq > 0))
            if not out.any():
                break
            free &= ~out
        norm = np.linalg.norm(dq)
        if norm > 0.3:
            dq *= 0.3 / norm
        q = pin.integrate(model, q, dq)
        q[limited] = np.clip(q[limited], q_min[limited], q_max[limited])
    return q, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def _joint_of_v(model, iv: int) -> int:
    for j in range(1, model.njoints):
        if model.joints[j].idx_v <= iv < model.joints[j].idx_v + model.joints[j].nv:
            return j
    return 0


def _joint_name(model, iq: int) -> str:
    for j in range(1, model.njoints):
        if model.joints[j].idx_q <= iq < model.joints[j].idx_q + model.joints[j].nq:
            return model.names[j]
    return f"q[{iq}]"


def _plain(node: Any) -> Any:
    """A deep copy of a TOML table as plain dicts and lists."""
    if isinstance(node, Mapping):
        return {k: _plain(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_plain(v) for v in node]
    return node


def _toml_kind(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "list"
    if isinstance(v, Mapping):
        return "table"
    return type(v).__name__


def _max_rate(r: _Reader, table: str) -> float:
    """``[model] max_rate``: the phase's top speed relative to the nominal one, in [1, 2]."""
    v = r.number(table, "max_rate", 1.0, positive=True)
    if not 1.0 <= v <= 2.0:
        raise ConfigError(r.path, f"{table}.max_rate", f"expected a number in [1, 2], got {v!r}")
    return float(v)


def _read_reg(r: _Reader, table: str) -> float | tuple[float, float]:
    """``model.reg``: the TP-GMM's covariance floor, one number for every dimension, or
    ``[position, velocity]`` [m², (m/s)²] (the state's two units need their own floors)."""
    if isinstance(r.table(table).get("reg"), list):
        v = r.vector(table, "reg", 2)
        if np.any(v <= 0):
            raise ConfigError(r.path, f"{table}.reg", f"expected [position m², velocity (m/s)²], both positive, got {v.tolist()}")
        return (float(v[0]), float(v[1]))
    return r.number(table, "reg", 1e-5, positive=True)


def _angle_interval(r: _Reader, table: str, key: str) -> tuple[float, float]:
    """A scene's ``yaw_deg`` / ``pitch_deg`` range, within [-180, 180] degrees (on ecad187 ±1e308 was
    sampled without a word: an orientation drawn from a range no float resolves)."""
    lo, hi = r.interval(table, key, [0.0, 0.0])
    if not -180.0 <= lo <= hi <= 180.0:
        raise ConfigError(r.path, f"{table}.{key}", f"expected [low, high] within [-180, 180] degrees, got {[lo, hi]}")
    return lo, hi


def _demo_dt(r: _Reader) -> float:
    """``demonstrations.dt`` (also the MPC's step) in [1e-3, 1] s: not finer than the 1 kHz control tick
    that runs the plan (on ecad187 1e-300 failed as "Maximum allowed size exceeded", naming nothing)."""
    v = r.number("demonstrations", "dt", positive=True)
    if not 1e-3 <= v <= 1.0:
        raise ConfigError(r.path, "demonstrations.dt", f"expected a step in [0.001, 1] s, got {v!r}")
    return v


def _fraction(r: _Reader, table: str, key: str, default: float) -> float:
    v = r.number(table, key, default)
    if not 0 < v <= 1:
        raise ConfigError(r.path, f"{table}.{key}", f"expected a fraction in (0, 1], got {v!r}")
    return v


def _check_operator(r: _Reader, name: str, settings: Mapping) -> None:
    """The scripted operator's settings (``[operator]`` or a condition overriding them), checked
    where they enter rather than deep in the scenario code."""
    path = r.path
    for key in ("noise", "tremor", "latency"):
        if key in settings:
            v = settings[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ConfigError(path, f"{name}.{key}", f"expected a finite number >= 0, got {v!r}")
    if "variance" in settings:
        v = settings["variance"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 < v <= 1e6):
            raise ConfigError(path, f"{name}.variance", f"expected a variance in (0, 1e6] m², got {v!r}")
    if "speed" in settings:
        v = settings["speed"]
        ok = isinstance(v, list) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
        ) and 0 < v[0] <= v[1]
        if not ok:
            raise ConfigError(path, f"{name}.speed", f"expected [low, high] with 0 < low <= high, got {v!r}")
    if "dropouts" in settings:
        v = settings["dropouts"]
        ok = isinstance(v, list) and all(
            isinstance(d, list) and len(d) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in d)
            and math.isfinite(d[0]) and math.isfinite(d[1]) and 0 <= d[0] < d[1]
            for d in v
        )
        if not ok:
            raise ConfigError(path, f"{name}.dropouts", f"expected a list of [start, end] [s] with 0 <= start < end, got {v!r}")
    if "bias" in settings:
        v = settings["bias"]
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise ConfigError(path, f"{name}.bias", f"expected 3 finite numbers [m], got {v!r}")


def _check_person(r: _Reader, name: str, settings: Mapping) -> None:
    """The reacting operator's settings ([person] or a condition's), checked where they enter."""
    from ..sim.person import ENGAGEMENT_POLICIES

    for key in _PERSON_KEYS:
        if key in ("engagement", "dropouts", "variance") or key not in settings:
            continue
        v = settings[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise ConfigError(r.path, f"{name}.{key}", f"expected a finite number >= 0, got {v!r}")
    if "engagement" in settings and settings["engagement"] not in ENGAGEMENT_POLICIES:
        raise ConfigError(r.path, f"{name}.engagement", f"expected one of {list(ENGAGEMENT_POLICIES)}, got {settings['engagement']!r}")


def _option_raw(raw: Mapping, params: Mapping) -> dict:
    """A task file's table for one option: ``params`` over ``[demonstrations]``, no ``[options]``,
    no condition's ``option`` (the option task has one way to do the task)."""
    sub = _plain(raw)
    sub.pop("options", None)
    sub["demonstrations"].update(copy.deepcopy(dict(params)))
    for cond in sub.get("conditions", {}).values():
        if isinstance(cond, dict):
            cond.pop("option", None)
    return sub


def _read_options(task: "Task", raw: Mapping) -> tuple[dict[str, dict], np.ndarray]:
    """The ``[options]`` table: one sub-table per option (in the file's order; the first wins a tie
    of the prior), each with the ``[demonstrations]`` keys that differ for that option and an
    optional ``prior`` (> 0, normalised over the options; default equal). Each option's task
    (:meth:`Task.option_task`) is validated like a file, so a wrong value reads
    ``<file>: options.<name>.<key>: <problem>``. Returns ({name: params}, prior (n,))."""
    path = task.source
    table = raw.get("options")
    if table is None:
        return {}, np.ones(0)
    if not isinstance(table, Mapping):
        raise ConfigError(path, "options", f"expected a table of options, got {table!r}")
    if len(table) < 2:
        raise ConfigError(path, "options", f"expected at least 2 options, got {list(table)}")
    allowed = KEYS["demonstrations"] + tuple(getattr(task.impl, "KEYS", {}).get("demonstrations", ()))
    options: dict[str, dict] = {}
    prior = []
    for name, params in table.items():
        if name == "alternate":
            raise ConfigError(path, f"options.{name}", "'alternate' is reserved (a condition's option by seed parity)")
        if not isinstance(params, Mapping):
            raise ConfigError(path, f"options.{name}", f"expected a table of demonstration parameters, got {params!r}")
        params = dict(params)
        p = params.pop("prior", 1.0)
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (math.isfinite(p) and p > 0):
            raise ConfigError(path, f"options.{name}.prior", f"expected a positive number, got {p!r}")
        for key in params:
            if key not in allowed:
                raise ConfigError(path, f"options.{name}.{key}", f"not a demonstration parameter; valid: {sorted(allowed)}")
            if key in ("count", "dt", "segments"):
                raise ConfigError(path, f"options.{name}.{key}", "must be the same for every option (set it in [demonstrations])")
        if not params:
            raise ConfigError(path, f"options.{name}", "no demonstration parameter: the option would be the same as the others")
        options[name] = params
        prior.append(float(p))
    for name, params in options.items():
        try:
            Task(path, _option_raw(raw, params))
        except ConfigError as err:
            field = err.field.split(".", 1)[1] if err.field.startswith("demonstrations.") else err.field
            raise ConfigError(path, f"options.{name}.{field}", err.problem) from None
    seen = {json.dumps(v, sort_keys=True) for v in options.values()}
    if len(seen) < len(options):
        raise ConfigError(path, "options", "two options have the same demonstration parameters")
    prior_arr = np.asarray(prior, float)
    return options, prior_arr / prior_arr.sum()


def load_task(name_or_path: str | os.PathLike) -> Task:
    """Load a task: a shipped name (:func:`list_tasks`) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        p = tasks_dir() / f"{name_or_path}.toml"
        if not p.is_file():
            raise ConfigError(p, "<file>", f"no task called {str(name_or_path)!r}; shipped: {list_tasks()}")
    if not p.is_file():
        raise ConfigError(p, "<file>", "no such file")
    try:
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(p, "<toml>", f"not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(p, "<file>", f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ConfigError(p, "<file>", f"cannot be read ({e.strerror or e})") from None
    return Task(p, raw)
