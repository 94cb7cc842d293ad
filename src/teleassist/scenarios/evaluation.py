"""The evaluation engine: many seeded trials on an executor, written to a dataset as they finish.

A sweep is a list of :class:`TrialSpec` (task, robot, mode, condition, overridden task-file keys,
replicate index). Each trial's seed comes from the sweep's root seed through
``numpy.random.SeedSequence`` spawned by the trial's *identity* (a hash of everything above but
the order), so a trial gets the same seed, and the same metrics bit for bit, whatever runs it:

- ``executor="inprocess"`` (the default): one after the other in this process;
- ``executor="process:N"``: a local ``concurrent.futures`` process pool of N workers;
- ``executor="dask"``: a Dask.distributed cluster, ``cluster="local:N"`` (a ``LocalCluster`` of N
  single-threaded worker processes started here) or ``scheduler="tcp://host:port"`` (an existing
  cluster). Dask does the distribution and the worker loss: a trial whose worker dies is run again
  elsewhere (up to ``distributed.scheduler.allowed-failures`` times). Each worker runs its trials
  in a persistent child process of its own (:mod:`.trial_child`; ``dask_trials="thread"``: in the
  worker's thread, beside its event loop), see :data:`DASK_TRIALS`.

Results (:class:`ResultStore`) are one record per trial: identity, seed, every metric the trial
returned (generic columns: whatever ``run_trial`` puts in ``metrics``), code version, task file
hash, wall time. They are Parquet files in ``<out>/trials/`` written atomically (temporary file,
then rename) every few seconds as trials finish, so a killed client leaves only whole records; a
rerun reads them and skips every trial already there (a trial that raised is not a record: it is
retried). Trial logs (``.npz``) are kept in ``<out>/logs/`` for every unsuccessful trial and for
one replicate in ``log_every`` of the others; a trial that raised leaves its traceback in
``<out>/errors/``. Read the dataset with :func:`load_results` (pandas; deduplicated), or with
``pandas.read_parquet(out / "trials")`` / ``polars.read_parquet(out / "trials/*.parquet")``.

Why Parquet: columnar, typed (bool/int/float/str survive, NaN stays NaN), compressed, read
natively by pandas, polars, pyarrow, DuckDB and Spark; a directory of part files is a dataset to
all of them, which is what appending while trials finish needs (a Parquet file cannot be appended
to, a new part can be added atomically). CSV loses types and NaN; JSON lines are slow and untyped;
HDF5/netCDF are not append-safe under a kill and are not read by polars.

Dask is imported only when the Dask executor is used.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib
import io
import itertools
import json
import math
import os
import socket
import subprocess
import sys
import time
import traceback
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from ..errors import ConfigError, InputError

__all__ = [
    "ResultStore",
    "Sweep",
    "TrialSpec",
    "code_version",
    "load_results",
    "parse_sets",
    "run_trials",
    "trial_seed",
    "wilson_interval",
]

MODES = ("teleop", "autonomous", "shared")
OPERATOR_CONDITIONS = ("noisy_delayed", "dropout", "other_intent")
DEFAULT_TRIAL = "teleassist.scenarios.evaluation:teleassist_trial"
PARAM_PREFIX = "set."  # column prefix of the swept task-file keys


# -- trials and their seeds -------------------------------------------------------------------------


def _canonical(value: Any) -> Any:
    """A value for the identity hash: numbers as floats (0 and 0.0 are the same setting)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    return str(value)


def _digest(obj: Any) -> bytes:
    return hashlib.sha256(json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":")).encode()).digest()


def trial_seed(root_seed: int, identity: Mapping[str, Any], replicate: int) -> int:
    """The seed (int in [0, 2⁶³)) of one trial: ``SeedSequence(root_seed)`` spawned by its identity.

    ``identity`` is the cell (task, robot, mode, condition, overridden keys); the spawn key is the
    cell's sha256 (as four 32-bit words) followed by the replicate index, so trials get
    independent streams and the seed depends on nothing but the identity and the root seed.
    """
    words = np.frombuffer(_digest(identity)[:16], dtype="<u4").tolist()
    ss = np.random.SeedSequence(int(root_seed), spawn_key=(*words, int(replicate)))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


@dataclass(frozen=True)
class TrialSpec:
    """One trial of a sweep (picklable; what a worker needs to run it).

    Attributes:
        task: task name or TOML path, as given; ``task_name`` its ``name``.
        robot: robot name or TOML path (the task's own when the sweep gave none).
        mode, condition: as ``run_trial`` takes them.
        params: the overridden task-file keys, sorted ``((dotted key, value), ...)``.
        replicate: index of the trial in its cell (0, 1, ...).
        seed: the seed passed to ``run_trial`` (:func:`trial_seed`).
        trial_id: 16 hex digits naming the trial in the dataset (identity, replicate, root seed,
            duration override and seed scheme).
        duration: time limit override [s] (None: the task's).
        keep_log: keep the log even if the trial succeeds (the sample of the others).
        trial_fn: ``"module:function"`` that runs it (:func:`teleassist_trial`).
    """

    task: str
    task_name: str
    robot: str
    mode: str
    condition: str
    params: tuple
    replicate: int
    seed: int
    trial_id: str
    duration: float | None = None
    keep_log: bool = False
    trial_fn: str = DEFAULT_TRIAL

    @property
    def overrides(self) -> dict:
        return dict(self.params)

    def identity(self) -> dict:
        return dict(task=self.task_name, robot=self.robot, mode=self.mode, condition=self.condition, params=dict(self.params))

    def label(self) -> str:
        sets = "".join(f" {k}={v}" for k, v in self.params)
        return f"{self.task_name} {self.mode} {self.condition}{sets} #{self.replicate}"


@dataclass
class Sweep:
    """A grid of trials of one task: modes × conditions × every combination of ``sets`` × seeds.

    ``sets`` maps dotted task-file keys to lists of values (:meth:`Task.with_overrides`), or
    :data:`RUN_KEYS` (``run.planner_worker`` ...) to run settings; grids multiply. ``seeds`` is the number of replicates per cell (or the list of replicate indices). Autonomous mode is not crossed with
    the conditions that only change the operator (it has none) unless ``operatorless=True``.
    ``plain_seeds=True`` uses the replicate index itself as the seed (the seeds of the tables
    measured before this engine); otherwise :func:`trial_seed`.
    """

    task: str
    modes: Sequence[str] = MODES
    conditions: Sequence[str] | None = ("nominal",)
    seeds: int | Sequence[int] = 20
    sets: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    robot: str | None = None
    root_seed: int = 0
    duration: float | None = None
    plain_seeds: bool = False
    log_every: int = 10
    operatorless: bool = False
    trial_fn: str = DEFAULT_TRIAL

    def trials(self) -> list[TrialSpec]:
        """Every trial of the sweep, in a fixed order; validates the task variants first."""
        from .runner import runs_autonomous
        from .task import load_task

        task = load_task(self.task)
        for m in self.modes:
            if m not in MODES:
                raise InputError(f"--modes: unknown mode {m!r}; expected some of {', '.join(MODES)}")
        conditions = list(task.conditions) if self.conditions is None else list(self.conditions)
        for c in conditions:
            if c not in task.conditions:
                raise ConfigError(task.source, "conditions", f"no condition {c!r}; the file has {sorted(task.conditions)}")
        reps = list(range(int(self.seeds))) if isinstance(self.seeds, (int, np.integer)) else [int(x) for x in self.seeds]
        if not reps:
            raise InputError(f"--seeds: expected a positive number, got {self.seeds}")
        keys = list(self.sets)
        combos = [dict(zip(keys, vals)) for vals in itertools.product(*(list(self.sets[k]) for k in keys))]
        for combo in combos:
            _validate_variant(task, split_run_params(combo)[0], conditions)
        robot = self.robot or task.robot
        alternate = {c: bool(task.options) and task.conditions.get(c, {}).get("option", "alternate") == "alternate" for c in conditions}
        specs = []
        for combo in combos:
            params = tuple(sorted(combo.items()))
            for cond in conditions:
                for mode in self.modes:
                    if mode == "autonomous" and not runs_autonomous(task, cond) and not self.operatorless:
                        continue
                    ident = dict(task=task.name, robot=robot, mode=mode, condition=cond, params=dict(params))
                    for rep in reps:
                        seed = rep if self.plain_seeds else trial_seed(self.root_seed, ident, rep)
                        if alternate.get(cond) and not self.plain_seeds:
                            # the wanted option is the seed's parity (Task.wanted_option): the hashed
                            # seed's lowest bit set to the replicate's, so each option is wanted in
                            # exactly half the replicates (a hash gives half only on average: 7 of 20
                            # is as likely as not at some cell) and `teleassist run --seed` still
                            # reproduces the trial
                            n_opt = len(task.options)
                            seed = seed - seed % n_opt + rep % n_opt
                        tid = _digest([ident, rep, int(self.root_seed), self.duration, bool(self.plain_seeds), self.trial_fn]).hex()[:16]
                        keep = self.log_every > 0 and rep % self.log_every == 0
                        specs.append(
                            TrialSpec(str(self.task), task.name, robot, mode, cond, params, rep, seed, tid, self.duration, keep, self.trial_fn)
                        )
        return specs


#: ``--set`` keys that are not task-file keys but settings of the trial's run
#: (:func:`~teleassist.scenarios.runner.run_trial`'s keyword of the same name): the planner's
#: hand-over (``sync`` in the tick, ``thread`` / ``process`` the asynchronous workers), its latency in
#: sync mode [s], and pacing to the wall clock. Swept like any key; recorded as parameters.
RUN_KEYS = ("run.planner_worker", "run.planner_latency", "run.realtime")


def split_run_params(params: Mapping[str, Any] | Iterable[tuple[str, Any]]) -> tuple[dict, dict]:
    """``(task-file overrides, run_trial keyword arguments)`` from a trial's parameters; the run
    settings are checked (``--set run.KEY: problem`` errors)."""
    from ..assistant.worker import HANDOVERS

    items = params.items() if isinstance(params, Mapping) else params
    task, run = {}, {}
    for key, value in items:
        if not key.startswith("run."):
            task[key] = value
            continue
        if key not in RUN_KEYS:
            raise InputError(f"--set {key}: unknown run setting; expected one of {', '.join(RUN_KEYS)}")
        name = key[4:]
        if name == "planner_worker" and value not in HANDOVERS:
            raise InputError(f"--set {key}: expected one of {', '.join(HANDOVERS)}, got {value!r}")
        if name == "planner_latency" and (isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1.0):
            raise InputError(f"--set {key}: expected a latency in [0, 1] s, got {value!r}")
        if name == "realtime" and not isinstance(value, bool):
            raise InputError(f"--set {key}: expected true or false, got {value!r}")
        run[name] = float(value) if name == "planner_latency" else value
    return task, run


def _validate_variant(task: Any, combo: Mapping[str, Any], conditions: Sequence[str]) -> None:
    """Build the overridden task (file checks) and its scripted operators (operator checks)."""
    variant = task.with_overrides(combo) if combo else task
    if task.kind in ("valve", "bimanual") and combo:
        rng = np.random.default_rng(0)
        for cond in conditions:
            try:
                scene = variant.sample_scene(rng, variant.conditions[cond].get("scene", "in"))
                variant.operator(scene, rng, cond)
            except ConfigError:
                raise
            except (InputError, ValueError, TypeError) as err:
                sets = ", ".join(f"{k}={v!r}" for k, v in combo.items())
                raise ConfigError(task.source, f"--set {sets}", f"condition {cond}: {err}") from None


def _split_values(text: str) -> list[str]:
    """Split ``a,b,[c,d],"e,f"`` at the commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [s.strip() for s in out]


def _parse_value(text: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def parse_sets(items: Iterable[str]) -> dict[str, list]:
    """``["operator.latency=0,0.1,0.2", ...]`` → ``{"operator.latency": [0.0, 0.1, 0.2]}``.

    Values are TOML values (numbers, ``true``, ``"text"``, ``[1, 2]``) or bare words (strings);
    a list of numbers with any float in it is all floats (one column type in the dataset).
    """
    sets: dict[str, list] = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--set: expected key=value[,value...], got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        vals = [_parse_value(v) for v in _split_values(text)]
        if any(v == "" for v in vals):
            raise InputError(f"--set {key}: empty value in {text!r}")
        nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(nums) == len(vals) and any(isinstance(v, float) for v in vals):
            vals = [float(v) for v in vals]
        if key in sets:
            raise InputError(f"--set: {key} given twice")
        sets[key] = vals
    return sets


# -- running one trial (in a worker) ----------------------------------------------------------------

_TASKS: dict[tuple, Any] = {}
_ROBOTS: dict[str, Any] = {}


def _task_variant(source: str, params: tuple) -> Any:
    from .task import load_task

    key = (source, _digest(list(params)).hex())
    if key not in _TASKS:
        task = load_task(source)
        _TASKS[key] = task.with_overrides(dict(params)) if params else task
        if len(_TASKS) > 32:
            _TASKS.pop(next(iter(_TASKS)))
    return _TASKS[key]


def _robot(name: str) -> Any:
    from ..robot import load_robot

    if name not in _ROBOTS:
        _ROBOTS[name] = load_robot(name)
    return _ROBOTS[name]


def teleassist_trial(spec: TrialSpec) -> tuple[dict, Any, dict]:
    """Run one closed-loop trial with :func:`~teleassist.scenarios.runner.run_trial`.

    Returns ``(metrics, log, info)``; ``info`` has the task file hash and the setup wall / CPU time [s]
    (loading the task and robot, fitting the model: cached per process, so ~0 after the first).
    """
    from .runner import fit_model, run_trial

    t0, c0 = time.perf_counter(), time.thread_time()
    overrides, run = split_run_params(spec.params)
    task = _task_variant(spec.task, tuple(sorted(overrides.items())))
    robot = _robot(spec.robot)
    model = fit_model(task)
    setup, setup_cpu = time.perf_counter() - t0, time.thread_time() - c0
    trial = run_trial(task, spec.mode, spec.seed, spec.condition, robot=robot, model=model, duration=spec.duration, **run)
    return trial.metrics, trial.log, dict(task_file_hash=task.file_hash(), setup_time=setup, setup_cpu_time=setup_cpu)


def synthetic_trial(spec: TrialSpec) -> tuple[dict, Any, dict]:
    """A stand-in trial for testing the engine: sleeps ``duration`` s (default 0.2), metrics from the seed.

    ``metrics``: ``success`` (p = 0.7), ``final_error`` (≥ 0), ``peak_force`` [N], ``count`` (int),
    ``reason``; a swept ``operator.latency`` shifts ``final_error`` so the report has a curve.
    """
    rng = np.random.default_rng(spec.seed)
    time.sleep(0.2 if spec.duration is None else float(spec.duration))
    lat = float(dict(spec.params).get("operator.latency", 0.0))
    ok = bool(rng.random() < 0.7 - lat)
    m = dict(
        success=ok,
        reason="ok" if ok else "angle",
        final_error=float(abs(rng.normal(5.0 + 40 * lat, 3.0))),
        peak_force=float(rng.uniform(20, 60)),
        count=int(rng.integers(0, 5)),
        completion_time=float(rng.uniform(4, 6)) if ok else math.nan,
    )
    return m, None, dict(task_file_hash="", setup_time=0.0)


def _resolve(name: str) -> Callable:
    mod, _, fn = name.partition(":")
    return getattr(importlib.import_module(mod), fn)


_VERSION: dict | None = None


def code_version() -> dict:
    """``{"code_version": git describe --always --dirty or the package version, "code_dirty": bool}``."""
    global _VERSION
    if _VERSION is None:
        root = Path(__file__).resolve().parents[3]
        version, dirty = None, False
        if (root / ".git").exists():
            try:
                out = subprocess.run(
                    ["git", "-C", str(root), "describe", "--always", "--dirty", "--tags"], capture_output=True, text=True, timeout=10
                )
                if out.returncode == 0 and out.stdout.strip():
                    version = out.stdout.strip()
                    dirty = version.endswith("-dirty")
            except (OSError, subprocess.SubprocessError):
                pass
        if version is None:
            from importlib.metadata import PackageNotFoundError, version as pkg_version

            try:
                version = pkg_version("teleassist")
            except PackageNotFoundError:
                version = "unknown"
        _VERSION = dict(code_version=version, code_dirty=dirty)
    return dict(_VERSION)


def _scalar(v: Any) -> Any:
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, np.ndarray) and v.ndim == 0:
        return _scalar(v.item())
    try:
        return json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else v, default=str)
    except (TypeError, ValueError):
        return str(v)


def execute(spec: TrialSpec) -> dict:
    """Run one trial in this process and return its result (never raises for the trial's errors).

    ``{"record": {...} | None, "log": bytes | None, "error": str | None}``: the record has the
    identity, seed, every metric (numpy scalars as Python ones, anything else as JSON text), code
    version, task file hash, wall time [s] and CPU time [s] (of the thread running it) of the trial
    itself, setup time [s], worker host:pid.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        threadpool_limits = None
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        fn = _resolve(spec.trial_fn)
        if threadpool_limits is not None:  # the same BLAS threading in every executor
            with threadpool_limits(1):
                metrics, log, info = fn(spec)
        else:  # pragma: no cover
            metrics, log, info = fn(spec)
    except Exception:  # a trial that raises is reported, not retried by Dask (it would raise again)
        return dict(record=None, log=None, error=traceback.format_exc(), trial_id=spec.trial_id)
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    setup = float(info.get("setup_time", 0.0))
    rec: dict[str, Any] = dict(
        trial_id=spec.trial_id,
        task=spec.task_name,
        robot=spec.robot,
        mode=spec.mode,
        condition=spec.condition,
        replicate=spec.replicate,
        seed=spec.seed,
    )
    for k, v in spec.params:
        rec[PARAM_PREFIX + k] = _scalar(v)
    for k, v in metrics.items():
        if k in ("task", "mode", "condition", "seed", "robot", "replicate", "trial_id"):
            continue
        rec[str(k)] = _scalar(v)
    rec.update(code_version())
    rec.update(
        task_file_hash=str(info.get("task_file_hash", "")),
        duration_override=spec.duration,
        wall_time=wall - setup,
        cpu_time=max(0.0, cpu - float(info.get("setup_cpu_time", 0.0))),
        setup_time=setup,
        worker=f"{socket.gethostname()}:{os.getpid()}",
        finished_at=time.time(),
    )
    blob = None
    if log is not None and (spec.keep_log or not bool(metrics.get("success", True))):
        blob = _log_bytes(log)
    return dict(record=rec, log=blob, error=None, trial_id=spec.trial_id)


def _log_bytes(log: Any, level: int = 1) -> bytes:
    """A trial log as the bytes of the ``.npz`` :meth:`Log.save` writes (``Log.load`` reads it), built
    in memory and deflated at zlib level ``level``: level 1 makes a 3 s valve_turn log (5.7 MB raw)
    2.24 MB against 2.21 MB at numpy's default level 6, in about half the time (the in-process
    engine's own cost per unsuccessful trial; ``benchmarks/evaluation.py``)."""
    import zipfile

    from ..sim.log import HEADER_KEY

    payload = dict(log.arrays)
    payload[HEADER_KEY] = np.array(json.dumps(log.header, sort_keys=True))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for k, a in payload.items():
            with zf.open(f"{k}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
    return buf.getvalue()


# -- the dataset -------------------------------------------------------------------------------------


class ResultStore:
    """A sweep's results directory (see the module docstring). ``out=None``: in memory only.

    Holds an exclusive lock on ``<out>/.lock`` while open, so two sweeps never write the same
    dataset at once (a killed process releases it).
    """

    def __init__(self, out: str | os.PathLike | None, flush_every: float = 5.0) -> None:
        self.out = None if out is None else Path(out)
        self.flush_every = float(flush_every)
        self.records: list[dict] = []  # every record of this session
        self._buffer: list[dict] = []
        self._last_flush = time.monotonic()
        self._lock = None
        self.done_ids: set[str] = set()
        if self.out is not None:
            for sub in ("trials", "logs", "errors"):
                (self.out / sub).mkdir(parents=True, exist_ok=True)
            self._lock = open(self.out / ".lock", "w")
            try:
                fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self._lock.close()
                raise InputError(f"{self.out}: another sweep is writing these results") from None
            df = load_results(self.out)
            if len(df):
                self.done_ids = set(df["trial_id"])

    def add(self, result: dict) -> None:
        rec = result["record"]
        if self.out is not None:
            if result.get("log") is not None:
                path = self.out / "logs" / f"{rec['trial_id']}.npz"
                _atomic_write(path, result["log"])
                rec["log"] = f"logs/{path.name}"
            (self.out / "errors" / f"{rec['trial_id']}.txt").unlink(missing_ok=True)
        rec.setdefault("log", "")
        self.records.append(rec)
        self._buffer.append(rec)
        self.done_ids.add(rec["trial_id"])
        if time.monotonic() - self._last_flush >= self.flush_every:
            self.flush()

    def add_error(self, spec: TrialSpec, text: str) -> None:
        if self.out is not None:
            _atomic_write(self.out / "errors" / f"{spec.trial_id}.txt", f"{spec.label()}\n{text}".encode())

    def flush(self) -> None:
        """Write the buffered records as a new part file (atomically)."""
        self._last_flush = time.monotonic()
        if self.out is None or not self._buffer:
            self._buffer = []
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist(self._buffer)
        name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}.parquet"
        tmp = self.out / "trials" / f".{name}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.out / "trials" / name)  # atomic: a killed process leaves the part whole or absent
        self._buffer = []

    def compact(self) -> None:
        """Merge the part files into one (the duplicates a kill here could leave are dropped on read)."""
        if self.out is None:
            return
        self.flush()
        parts = sorted((self.out / "trials").glob("part-*.parquet"))
        if len(parts) <= 1:
            return
        df = load_results(self.out)
        import pyarrow as pa
        import pyarrow.parquet as pq

        name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}-all.parquet"
        tmp = self.out / "trials" / f".{name}.tmp"
        pq.write_table(pa.Table.from_pandas(df, preserve_index=False), tmp)
        os.replace(tmp, self.out / "trials" / name)
        for p in parts:
            p.unlink()

    def close(self) -> None:
        self.flush()
        if self._lock is not None:
            self._lock.close()
            self._lock = None


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:6]}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def load_results(out: str | os.PathLike):
    """The dataset of a results directory as a pandas DataFrame (one row per trial, deduplicated)."""
    import pandas as pd
    import pyarrow.parquet as pq

    d = Path(out)
    d = d / "trials" if (d / "trials").is_dir() else d
    parts = sorted(d.glob("part-*.parquet"))
    frames = [pq.read_table(p).to_pandas() for p in parts]
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame({"trial_id": pd.Series(dtype=str)})
    df = pd.concat(frames, ignore_index=True)
    return df.drop_duplicates("trial_id", keep="first").reset_index(drop=True)


# -- executors ---------------------------------------------------------------------------------------


class _Executor:
    workers = 1

    def run(self, specs: Sequence[TrialSpec]) -> Iterator[tuple[TrialSpec, dict]]:  # pragma: no cover
        raise NotImplementedError

    def running(self, pending: int) -> int:
        return min(pending, self.workers)

    def close(self) -> None:
        pass


class _InProcess(_Executor):
    def run(self, specs):
        for s in specs:
            yield s, execute(s)


class _Pool(_Executor):
    def __init__(self, n: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = n
        self.pool = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"))

    def run(self, specs):
        from concurrent.futures import as_completed

        futs = {self.pool.submit(execute, s): s for s in specs}
        for f in as_completed(futs):
            s = futs[f]
            try:
                yield s, f.result()
            except Exception:  # a dead pool process: the pool is broken (no retry there; Dask has it)
                yield s, dict(record=None, log=None, error=traceback.format_exc(), trial_id=s.trial_id)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


#: Dask settings of the ``LocalCluster`` the engine starts (``cluster="local:N"``); a cluster started
#: elsewhere (``scheduler=``) keeps its own: set the same with ``DASK_DISTRIBUTED__...`` variables.
#: - ``MALLOC_TRIM_THRESHOLD_`` not set in the workers' environment (Dask sets it to 65536 before
#:   spawning a worker, to hand freed memory back to the OS at once): a fixed trim threshold also
#:   turns off glibc's adaptive mmap threshold, so every large numpy temporary of a trial is a fresh
#:   ``mmap`` and its pages fault again: ~4400 minor page faults per simulated second of a
#:   valve_turn trial against 5 without (``benchmarks/evaluation.py``). Trials hold no data between
#:   tasks, so the memory it would return is a few MB. A variable set in the user's own environment
#:   is still inherited.
#: - the statistical profiler off (``distributed.worker.profile``: every 10 ms the worker's event
#:   loop takes the GIL and walks the stack of the thread running the trial): nobody reads the
#:   profile of a trial (there is no dashboard), and it costs the trial's thread the GIL.
#: - the periodic callbacks slower: the event loop's tick (20 ms → 1 s; it only detects a loop
#:   blocked for > 3 s), the memory monitor (100 ms → 1 s; a worker past 95 % of its memory is
#:   still restarted, within 1 s) and the system monitor (500 ms → 2 s; the dashboard's plots).
#: Measured on one worker, CPU of the worker's other threads while a 1 s valve_turn trial runs
#: (medians of 2 interleaved rounds of 6 trials, load ~10 from other users; /work/notes/s8/dask.md):
#: Dask's defaults 0.07-0.32 s, profiler off + no trim 0.06-0.07 s, all of the above 0.009-0.013 s,
#: against the trial's own 1.2 s (thread CPU).
LOCAL_CLUSTER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}


#: How a Dask worker runs a trial (``make_executor(dask_trials=...)``, ``--dask-trials``):
#: - ``"child"`` (the default): in a persistent child process of the worker (:mod:`.trial_child`,
#:   started at the warm-up and reused); the Dask task's thread only waits for it. The trial then
#:   runs in a process as plain as a fresh interpreter, not beside the worker's event loop (its
#:   heartbeats and periodic callbacks take the GIL and the caches from the trial's thread: +4.6 %
#:   [+1.6, +8.6] thread CPU, session 13). A child that dies mid-trial is replaced and the trial
#:   rerun, up to ``distributed.scheduler.allowed-failures`` times (then the trial is reported as
#:   failed and the next run retries it); a worker that dies takes its child with it (the lifeline)
#:   and Dask reruns the trial elsewhere. The nanny's memory limit watches the worker, not the child.
#: - ``"thread"``: in the worker's own thread (Dask's usual way; sessions 7-13).
DASK_TRIALS = ("child", "thread")


class _Dask(_Executor):
    def __init__(self, cluster: str | None, scheduler: str | None, trials: str = "child") -> None:
        from distributed import Client, LocalCluster

        if trials not in DASK_TRIALS:
            raise InputError(f"dask_trials: expected one of {', '.join(DASK_TRIALS)}, got {trials!r}")
        self.trials = trials
        self.cluster = None
        if scheduler:
            self.client = Client(scheduler)
        else:
            n = int(str(cluster or "local:2").split(":", 1)[1]) if cluster and ":" in str(cluster) else 2
            if not str(cluster or "local").startswith("local"):
                raise InputError(f"--cluster: expected local:N, got {cluster!r}")
            import dask

            with dask.config.set(LOCAL_CLUSTER_CONFIG):  # read by the nannies and passed to their workers
                self.cluster = LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
                )
            self.client = Client(self.cluster)
        # imports in every worker (or its trial child) now, not inside the first trial
        self.client.run(_warm_up_child if trials == "child" else _warm_up)

    @property
    def workers(self) -> int:
        try:
            return max(1, len(self.client.scheduler_info()["workers"]))
        except Exception:  # pragma: no cover
            return 1

    def run(self, specs):
        from distributed import as_completed

        fn = execute_in_child if self.trials == "child" else execute
        futs = {}
        for s in specs:
            f = self.client.submit(fn, s, key=f"trial-{s.trial_id}", pure=False)
            futs[f.key] = (f, s)
        for f in as_completed([f for f, _ in futs.values()]):
            s = futs[f.key][1]
            try:
                res = f.result()
            except Exception:  # KilledWorker (the trial took down too many workers) or lost data
                res = dict(record=None, log=None, error=traceback.format_exc(), trial_id=s.trial_id)
            f.release()
            yield s, res

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _child_retries() -> int:
    try:
        import dask

        return int(dask.config.get("distributed.scheduler.allowed-failures", 3))
    except Exception:  # pragma: no cover
        return 3


def execute_in_child(spec: TrialSpec) -> dict:
    """:func:`execute` in this process's trial child (:mod:`.trial_child`); the result's ``worker`` is
    this process (the Dask worker), its times the child's. A child that dies mid-trial is replaced
    and the trial run again (up to ``distributed.scheduler.allowed-failures`` times, then it is
    reported like a trial that raised: no record, retried by the next run)."""
    from . import trial_child

    error = None
    for _ in range(1 + _child_retries()):
        try:
            res = trial_child.call(execute, spec)
        except trial_child.ChildDied:
            error = traceback.format_exc()
            continue
        except trial_child.ChildError as e:  # pragma: no cover  (execute does not raise)
            return dict(record=None, log=None, error=str(e), trial_id=spec.trial_id)
        if res.get("record") is not None:
            res["record"]["worker"] = f"{socket.gethostname()}:{os.getpid()}"
        return res
    return dict(record=None, log=None, error=error, trial_id=spec.trial_id)


def _warm_up_child() -> int:
    """:func:`_warm_up` in this process's trial child (started now); returns the child's pid."""
    from . import trial_child

    return trial_child.call(_warm_up)


def _warm_up() -> int:
    from . import runner  # noqa: F401  (the simulator, the assistant, numba's cached kernels)

    return os.getpid()


def make_executor(
    executor: str = "inprocess", cluster: str | None = None, scheduler: str | None = None, dask_trials: str | None = None
) -> _Executor:
    """``"inprocess"``, ``"process:N"`` or ``"dask"`` (with ``cluster="local:N"`` or ``scheduler``);
    ``dask_trials``: how a Dask worker runs a trial, ``"child"`` (default) or ``"thread"`` (:data:`DASK_TRIALS`)."""
    if cluster or scheduler:
        executor = "dask"
    if executor == "inprocess":
        return _InProcess()
    if executor.startswith("process"):
        n = int(executor.split(":", 1)[1]) if ":" in executor else (os.cpu_count() or 1)
        return _Pool(n)
    if executor == "dask":
        return _Dask(cluster, scheduler, dask_trials or "child")
    raise InputError(f"executor: expected inprocess, process:N or dask, got {executor!r}")


# -- progress ---------------------------------------------------------------------------------------


class Progress:
    """One line on stderr: done / running / failed, trials per second, time left (redrawn on a tty)."""

    def __init__(self, total: int, skipped: int, stream: Any = None, every: float = 10.0) -> None:
        self.total, self.skipped = total, skipped
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = every
        self.t0 = time.monotonic()
        self.done = self.failed = self.unsuccessful = 0
        self._last = 0.0

    def update(self, running: int, force: bool = False) -> None:
        now = time.monotonic()
        if not (force or self.tty or now - self._last >= self.every):
            return
        self._last = now
        n = self.done + self.failed
        rate = n / max(now - self.t0, 1e-9)
        left = self.total - self.skipped - n
        eta = left / rate if rate > 0 else math.inf
        width = 24
        frac = (self.skipped + n) / max(self.total, 1)
        bar = "#" * int(width * frac) + "." * (width - int(width * frac))
        line = (
            f"[{bar}] {self.skipped + self.done}/{self.total} done ({self.unsuccessful} unsuccessful"
            f"{f', {self.skipped} from before' if self.skipped else ''}) · {running} running · {self.failed} failed · "
            f"{rate:.2f} trials/s · {_fmt_time(eta)} left"
        )
        end = "" if self.tty and not force else "\n"
        print(("\r" if self.tty else "") + line + ("\x1b[K" if self.tty else ""), end=end, file=self.stream, flush=True)

    def finish(self) -> None:
        self.update(0, force=True)
        if self.tty:
            print(file=self.stream)


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# -- the engine -------------------------------------------------------------------------------------


@dataclass
class SweepResult:
    """What :func:`run_trials` did: the records (this session's and those found), counts, time [s]."""

    records: list[dict]
    ran: int
    skipped: int
    errors: dict
    wall: float


def run_trials(
    specs: Sequence[TrialSpec],
    out: str | os.PathLike | None = None,
    executor: str | _Executor = "inprocess",
    cluster: str | None = None,
    scheduler: str | None = None,
    progress: bool | Any = False,
    sweep_info: Mapping | None = None,
    flush_every: float | None = None,
    on_result: Callable[[TrialSpec, dict], None] | None = None,
    dask_trials: str | None = None,
) -> SweepResult:
    """Run the trials not yet in ``out`` on the executor; write each record as it arrives.

    ``executor`` may also be one made by :func:`make_executor` (then it is left open); ``dask_trials``
    is :func:`make_executor`'s (a Dask worker runs each trial in its child process, or in its thread).
    Returns every record of the sweep (those already in ``out`` included, in ``specs`` order).
    Records are written every ``flush_every`` seconds (default ``$TELEASSIST_FLUSH_EVERY`` or 5 s):
    a killed client loses at most that much finished work (rerun on restart), never a record.
    """
    if flush_every is None:
        flush_every = float(os.environ.get("TELEASSIST_FLUSH_EVERY", "5"))
    ids = [s.trial_id for s in specs]
    if len(set(ids)) != len(ids):
        raise InputError("the sweep has the same trial twice")
    store = ResultStore(out, flush_every=flush_every)
    t0 = time.perf_counter()
    errors: dict[str, str] = {}
    try:
        if store.out is not None and sweep_info is not None:
            _atomic_write(store.out / "sweep.json", json.dumps(_canonical(dict(sweep_info)), indent=2).encode())
        # replicate-major: a sweep stopped half-way has every cell, with fewer replicates
        order = sorted(range(len(specs)), key=lambda i: (specs[i].replicate, i))
        todo = [specs[i] for i in order if specs[i].trial_id not in store.done_ids]
        skipped = len(specs) - len(todo)
        bar = None
        if progress:
            bar = Progress(len(specs), skipped, stream=None if progress is True else progress)
        own = isinstance(executor, str)
        ex = (make_executor(executor, cluster, scheduler, dask_trials) if todo else _InProcess()) if own else executor
        try:
            if bar:
                bar.update(ex.running(len(todo)), force=True)
            for spec, res in ex.run(todo):
                if res.get("record") is None:
                    errors[spec.trial_id] = res.get("error") or "?"
                    store.add_error(spec, errors[spec.trial_id])
                    if bar:
                        bar.failed += 1
                        print(f"\ntrial failed: {spec.label()}: {errors[spec.trial_id].strip().splitlines()[-1]}", file=bar.stream)
                else:
                    store.add(res)
                    if bar:
                        bar.done += 1
                        bar.unsuccessful += not bool(res["record"].get("success", True))
                if on_result is not None:
                    on_result(spec, res)
                if bar:
                    bar.update(ex.running(len(todo) - bar.done - bar.failed))
        finally:
            if own:
                ex.close()
        if bar:
            bar.finish()
        store.flush()
        if not errors:
            store.compact()
        if store.out is not None:
            df = load_results(store.out)
            by_id = {r["trial_id"]: r for r in df.to_dict("records")}
        else:
            by_id = {r["trial_id"]: r for r in store.records}
        records = [by_id[i] for i in ids if i in by_id]
        return SweepResult(records, len(todo), skipped, errors, time.perf_counter() - t0)
    finally:
        store.close()


# -- aggregation ------------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (95 % by default); (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


IDENTITY_COLUMNS = ("trial_id", "task", "robot", "mode", "condition", "replicate", "seed")
BOOKKEEPING_COLUMNS = (
    "code_version", "code_dirty", "task_file_hash", "duration_override", "wall_time", "cpu_time", "setup_time",
    "worker", "finished_at", "log", "reason",
)  # fmt: skip


def metric_columns(df) -> list[str]:
    """The numeric metric columns of a results frame (generic: whatever the trials returned)."""
    import pandas as pd

    cols = []
    for c in df.columns:
        if c in IDENTITY_COLUMNS or c in BOOKKEEPING_COLUMNS or c.startswith(PARAM_PREFIX):
            continue
        if pd.api.types.is_bool_dtype(df[c]) or pd.api.types.is_numeric_dtype(df[c]):
            cols.append(c)
    return cols


def param_columns(df) -> list[str]:
    return [c for c in df.columns if c.startswith(PARAM_PREFIX)]


def aggregate(df) -> list[dict]:
    """One row per cell (task, robot, condition, swept values, mode): n, success with its Wilson 95 %
    interval, and the median and quartiles (q25, q75) of every other numeric metric (NaN ignored)."""
    keys = ["task", "robot", "condition", *param_columns(df), "mode"]
    metrics = metric_columns(df)
    rows = []
    if not len(df):
        return rows
    for cell, g in df.groupby(keys, sort=True, dropna=False):
        row = dict(zip(keys, cell if isinstance(cell, tuple) else (cell,)))
        row["n"] = len(g)
        for m in metrics:
            vals = g[m].to_numpy(dtype=float)
            if m == "success":
                k = int(np.nansum(vals))
                lo, hi = wilson_interval(k, len(vals))
                row.update(success_rate=k / len(vals), success_lo=lo, success_hi=hi)
                continue
            v = vals[np.isfinite(vals)]
            row[m] = tuple(np.percentile(v, [25, 50, 75]).tolist()) if v.size else (math.nan,) * 3
        rows.append(row)
    return rows


def evaluation_rows(records: Sequence[Mapping], label: str = "") -> list[dict]:
    """The README's evaluation rows: :func:`~teleassist.scenarios.runner._aggregate` per
    (task, condition, swept values, mode) cell, in the order the cells first appear."""
    from .runner import _aggregate

    cells: dict[tuple, list] = {}
    for r in records:
        sets = ", ".join(
            f"{k[len(PARAM_PREFIX):]}={_fmt(r[k])}"
            for k in sorted(r)
            if k.startswith(PARAM_PREFIX) and not (isinstance(r[k], float) and math.isnan(r[k]))
        )
        cond = f"{r['condition']}, {sets}" if sets else r["condition"]
        cells.setdefault((r["task"] + label, cond, r["mode"]), []).append(dict(r))
    return [_aggregate(t, mode, cond, ms) for (t, cond, mode), ms in cells.items()]


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)
