"""The planner off the 1 kHz path: how a finished :class:`~teleassist.assistant.planner.Plan` reaches the tick.

The tick (:class:`~teleassist.assistant.tick.Assistant`) advances the phase and hands a
:class:`PlanJob` (time, frames, measured hand state ζ, phase, phase rate) to a *hand-over*; at every
tick it asks the hand-over for the newest finished :class:`PlanResult` and never waits for one. A
plan is immutable and replaced as a whole (one reference assignment), so the tick never sees a
half-written plan: the old one stays in use until the new one is complete (double buffering).

Three hand-overs, one interface (``submit``, ``poll``, ``busy``, ``alive``, ``error``, ``close``):

* :class:`SyncPlanning` — computes the plan in the calling thread at the request and hands it over
  at the first tick at or after ``t_request + latency`` [s]: the tick-for-tick image of an
  asynchronous planner that needs ``latency`` to plan, reproducible bit for bit for a seed. With
  ``latency = 0`` it is the controller as it always was (plan computed and used in the tick that
  asks for it): the simulator's default.
* :class:`ThreadPlanning` — a daemon thread. The LQT's numba kernels release the GIL
  (``nogil=True``) but the TP-GMM products and the gains' eigen-decompositions are numpy calls on
  small matrices that hold it.
* :class:`ProcessPlanning` — a child process (its own interpreter, no shared GIL). A job goes
  through a pipe as a tuple of plain floats (no array to pickle); the plan comes back through a
  shared-memory buffer the child writes before it sends a short notice down the pipe, and the tick
  copies it out (~30 kB: a few µs) instead of unpickling it (the hand-over tick paid ~150 µs of
  CPU for that, in situ, and ~100 µs for pickling the job as a dataclass holding an array).

A job is submitted only when the hand-over is idle, so the planner always starts from the newest
state the tick has (not from a queue of old ones).

The worker process pins its BLAS / LAPACK pools as the tick's process does (:mod:`teleassist.threads`).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import pickle
import select
import signal
import struct
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import InputError, WorkerError
from ..frames import Frame
from ..threads import pin_blas_threads
from .phase import Phase
from .planner import Plan, Planner

__all__ = [
    "HANDOVERS",
    "PlanJob",
    "PlanResult",
    "ProcessPlanning",
    "SyncPlanning",
    "ThreadPlanning",
    "make_handover",
]

HANDOVERS = ("sync", "thread", "process")

@dataclass(frozen=True)
class PlanJob:
    """What the planner needs, captured at the tick that asks: time ``t`` [s] of the measured hand
    state ``zeta`` (2D,) [m, m/s], the scene's ``frames``, the phase after its advance and its
    ``rate``; ``nominal_phase`` is the phase before the advance when the displayed whole-task plan
    must be redone (``None`` otherwise)."""

    t: float
    frames: Sequence[Frame]
    zeta: np.ndarray
    phase: float
    rate: float
    nominal_phase: float | None = None
    limit: float = 1.0  # the phase the plan's sequence is held at (a gripper change awaited)
    option: int = 0  # the option planned with (teleassist.assistant.options; 0 without options)
    # the worker advances the phase itself (Phase.advance, ~200 µs of lag search: off the tick);
    # then ``phase``, ``rate`` are the phase's state *before* the advance and ``t_last`` [s] its
    # last advance's time; the result carries the advanced state (PlanResult.phase_state)
    advance: bool = False
    t_last: float | None = None
    # a pose model's: the hands' orientations and angular velocities (7H,) [q_1..q_H, ω_1..ω_H] (Planner.plan)
    pose: np.ndarray | None = None


@dataclass(frozen=True)
class PlanResult:
    """A finished plan, the nominal whole-task plan if the job asked for it (else ``None``) and the
    wall time the planner took [s]."""

    plan: Plan
    nominal: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    compute_time: float
    # a job with ``advance``: the phase after it, ``Phase.state()`` (Phase.restore sets it); ``None`` otherwise
    phase_state: tuple | None = None


def _advance(phases: dict, planner: Planner, job: PlanJob) -> tuple:
    """The phase advance of a job with ``advance`` (:meth:`Phase.advance` from the state the job
    carries, on the worker's own :class:`Phase` per option, its frames' components cached while
    the frames are the same objects). Returns :attr:`PlanResult.phase_state`."""
    ph = phases.get(job.option)
    if ph is None or ph.model is not planner.model:
        ph = phases[job.option] = Phase(planner.model)
    if ph.frames is not job.frames:
        ph.set_frames(job.frames)
    ph.phase, ph.rate, ph.t_last = job.phase, job.rate, job.t_last
    ph.advance(job.t, job.zeta[: planner.D], job.limit)
    return ph.state()


def run_job(planner: Planner, job: PlanJob, phases: dict | None = None) -> PlanResult:
    """The planner's work for one job (the nominal first, from the phase before the advance; a job
    with ``advance``: the phase advance first, on ``phases``, the worker's :class:`Phase` objects)."""
    c0 = time.perf_counter()
    planner = planner.for_option(job.option)
    nominal = None if job.nominal_phase is None else planner.nominal(job.frames, job.zeta, job.nominal_phase)
    state, phase, rate = None, job.phase, job.rate
    if job.advance:
        state = _advance({} if phases is None else phases, planner, job)
        phase, rate = state[0], state[1]
    if job.pose is not None:
        plan = planner.plan(job.t, job.frames, job.zeta, phase, rate, job.limit, job.pose)
    else:
        plan = planner.plan(job.t, job.frames, job.zeta, phase, rate, job.limit)
    return PlanResult(plan, nominal, time.perf_counter() - c0, state)


def prime(handover, job: PlanJob, timeout: float = 60.0) -> float:
    """Run one throw-away ``job`` through a worker hand-over and wait for it (at most ``timeout``
    [s]): the child process's imports and the numba kernels' loading happen here, before a paced
    loop starts, not in its first replans. Returns the wall time it took [s]; a worker that fails
    or does not answer in time is left as it is (``alive`` / ``error`` say so; the tick degrades)."""
    c0 = time.perf_counter()
    handover.submit(job)
    while time.perf_counter() - c0 < timeout:
        if handover.poll(float("inf")) is not None:
            handover.primed = True
            break
        if not handover.alive:
            break
        time.sleep(0.002)
    return time.perf_counter() - c0


class SyncPlanning:
    """Plan in the caller at ``submit``; hand it over at the first ``poll(t)`` with
    ``t ≥ t_job + latency`` [s] (deterministic: the simulator's hand-over)."""

    def __init__(self, planner: Planner, latency: float = 0.0) -> None:
        latency = float(latency)
        if not (latency >= 0.0 and np.isfinite(latency)):
            raise InputError(f"planner_latency: expected a finite latency >= 0 s, got {latency!r}")
        self.planner, self.latency = planner, latency
        self._phases: dict = {}
        self._pending: tuple[float, PlanResult] | None = None
        self.error: str | None = None

    @property
    def busy(self) -> bool:
        return self._pending is not None

    @property
    def alive(self) -> bool:
        return True

    def submit(self, job: PlanJob) -> None:
        self._pending = (job.t + self.latency, run_job(self.planner, job, self._phases))

    def poll(self, t: float) -> PlanResult | None:
        if self._pending is not None and t >= self._pending[0] - 1e-9:
            result, self._pending = self._pending[1], None
            return result
        return None

    def close(self) -> None:
        self._pending = None


class ThreadPlanning:
    """The planner in a daemon thread: ``submit`` stores the job and wakes it; the finished result
    is published by one reference assignment and taken by the next ``poll``. An exception in the
    planner ends the thread (``alive`` False, ``error`` says why): the tick then degrades."""

    def __init__(self, planner: Planner) -> None:
        self.planner = planner
        self._phases: dict = {}  # the thread's own Phase objects (jobs with advance)
        self._wake = threading.Condition()
        self._job: PlanJob | None = None
        self._result: PlanResult | None = None
        self._busy = False
        self._stop = False
        self.error: str | None = None
        self._thread = threading.Thread(target=self._loop, name="teleassist-planner", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            with self._wake:
                while self._job is None and not self._stop:
                    self._wake.wait()
                if self._stop:
                    return
                job, self._job = self._job, None
            try:
                result = run_job(self.planner, job, self._phases)
            except BaseException as exc:  # the tick must hear of it, not die with it
                self.error = f"{type(exc).__name__}: {exc}"
                return
            self._result = result  # one assignment: the tick sees the old plan or the new one
            self._busy = False

    @property
    def busy(self) -> bool:
        return self._busy

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def submit(self, job: PlanJob) -> None:
        with self._wake:
            self._busy = True
            self._job = job
            self._wake.notify()

    def poll(self, t: float) -> PlanResult | None:
        result, self._result = self._result, None
        return result

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()


#: the plan's arrays, in the order they are packed into the shared buffer (ProcessPlanning)
_PLAN_ARRAYS = ("zeta", "u", "Sigma_u", "K", "Dm", "raw_eig")  # Plan's array fields, in its order (after t0)
#: a pose plan's (hands as poses): those, then its pose fields, in Plan's order
_POSE_PLAN_ARRAYS = _PLAN_ARRAYS + ("orientations", "angular_velocities", "alpha", "Sigma_alpha", "K_rot", "D_rot", "raw_rot_eig")


#: a plan's arrays that are read-only when the plan is made in this process (views of the LQT's
#: read-only û, ζ̂, Σ̂_u; the gains are computed per plan, writeable, and read by kernels typed so)
_READ_ONLY_PLAN_ARRAYS = ("zeta", "u", "Sigma_u")


def _read_only(plan: Plan) -> None:
    """Give a plan that came over the pipe the flags of one made in this process: ζ̂, û and Σ̂_u
    read-only (:data:`_READ_ONLY_PLAN_ARRAYS`). The tick's compiled plan read
    (``assistant._kernels.plan_command``) is loaded by the warm-up for read-only ones; writeable
    arrays are another numba type: with no cache on disk (a fresh clone, a changed kernel) two
    compiles of 1.6 s and 1.9 s *inside* ticks 15 and 21 of a process-worker trial (the first plan
    installed, the first cross-fade; a clone of f149fc2, valve_turn shared nominal 0), and with a
    cache two loads in ticks."""
    for name in _READ_ONLY_PLAN_ARRAYS:
        getattr(plan, name).flags.writeable = False


def _job_message(job: PlanJob, frames_changed: bool) -> tuple:
    """A job as the pipe carries it: plain Python floats (pickled in a few µs; a dataclass holding
    an array took ~100 µs in situ), the frames only when they changed (else ``None``)."""
    f = _float_or_none
    return (float(job.t), job.zeta.tolist(), float(job.phase), float(job.rate), f(job.nominal_phase), f(job.limit), job.option,
            list(job.frames) if frames_changed else None, job.advance, f(job.t_last),
            None if job.pose is None else job.pose.tolist())


def _float_or_none(x):
    # a guard: a numpy scalar pickles through its reduce (~5 µs each under load); the tick passes floats
    return None if x is None else float(x)


def _send_framed(fd: int, obj) -> None:
    """What ``Connection.send(obj)`` writes (a 4-byte big-endian length, then the pickle), with
    the plain pickler (``pickle.dumps``: ~1 µs for a job against ~5 µs for multiprocessing's
    ForkingPickler, which a job of floats, lists and frames does not need); the child's
    ``Connection.recv`` reads it as before."""
    buf = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(struct.pack("!i", len(buf)) + buf)
    while view:
        view = view[os.write(fd, view):]


def _recv_framed(fd: int):
    """What ``Connection.recv()`` returns for one message the child's ``Connection.send`` wrote
    (a 4-byte big-endian length, then the pickle), read with one read(2) where it fits (a notice,
    ~150 B; Connection reads the length and the body with two) and unpickled by the plain
    unpickler. Only one message is ever in flight (one job, one answer), so nothing past it is
    read. The child gone (its end closed): EOFError, as Connection.recv raises."""
    data = os.read(fd, 65536)
    if len(data) < 4:
        while 0 < len(data) < 4:
            more = os.read(fd, 4 - len(data))
            if not more:
                break
            data += more
        if len(data) < 4:
            raise EOFError("the planner process closed its pipe")
    (n,) = struct.unpack("!i", data[:4])
    if n < 0:  # Connection's header for a message over 2 GiB: never a plan notice
        raise OSError("planner process: a message too large for the pipe reader")
    parts, have = [data[4:]], len(data) - 4
    while have < n:
        more = os.read(fd, min(n - have, 1 << 20))
        if not more:
            raise EOFError("the planner process closed its pipe mid-message")
        parts.append(more)
        have += len(more)
    return pickle.loads(b"".join(parts) if len(parts) > 1 else parts[0])


def _plan_capacity(planner: Planner) -> int:
    """Floats of the shared buffer: one plan of the longest horizon among the model's options."""
    models = [planner.model.option_model(i) for i in range(max(1, len(planner.model.option_models)))]
    T, D = max(int(m.horizon) for m in models), planner.D
    n = min(T - 1, planner.gain_steps)
    size = T * 2 * D + (T - 1) * (D + D * D) + n * (2 * D * D + D)
    if getattr(planner, "pose", False):  # the pose fields: orientations, angular velocities, α̂, Σ̂_α, K_r, D_r, raw
        H = D // 3
        size += T * H * 7 + (T - 1) * (D + D * D) + n * (2 * D * D + D)
    return size


def _process_main(conn, blas_threads: int, buffer=None) -> None:
    # Ctrl-C at a terminal signals the whole process group: the run (the parent) owns it (it ends the
    # run, saves the log and closes this pipe: EOF or None below). Without this the child died on it
    # with a KeyboardInterrupt traceback on stderr (teleassist run --realtime, ecad187), or a plan in
    # progress came back as an error to the last ticks.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    pin_blas_threads(blas_threads)
    try:
        # SCHED_BATCH: the same share of the CPU, but a job's arrival does not preempt the tick that
        # sent it when both are on one core (a loaded machine: the tick's send took ~2 ms of wall
        # time, the whole plan, for ~0.1 ms of its own CPU)
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass  # not Linux: the normal policy
    try:
        planner = conn.recv()  # the planner comes over the pipe, not as an argument: see ProcessPlanning
    except (EOFError, OSError):
        return
    shared = None if buffer is None else np.frombuffer(buffer, dtype=np.float64)
    frames, phases = None, {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        t, zeta, phase, rate, nominal_phase, limit, option, new_frames, advance, t_last, pose = msg
        if new_frames is not None:  # else the scene's frames as in the last job (ProcessPlanning.submit)
            frames = new_frames
        job = PlanJob(t, frames, np.array(zeta, dtype=np.float64), phase, rate, nominal_phase, limit, option, advance, t_last,
                      None if pose is None else np.array(pose, dtype=np.float64))
        try:
            result = run_job(planner, job, phases)
            names = _POSE_PLAN_ARRAYS if result.plan.orientations is not None else _PLAN_ARRAYS
            arrays = [getattr(result.plan, name) for name in names]
            size = sum(a.size for a in arrays)
            if shared is None or size > shared.size:
                conn.send(result)  # does not fit: pickled whole
                continue
            offset, shapes = 0, []
            for a in arrays:  # written before the notice is sent: the pipe orders the two
                shared[offset : offset + a.size] = a.ravel()
                offset += a.size
                shapes.append(a.shape)
            conn.send(("plan", result.plan.t0, tuple(shapes), result.nominal, result.compute_time, result.phase_state))
        except BaseException as exc:
            conn.send(f"{type(exc).__name__}: {exc}")
            return


class ProcessPlanning:
    """The planner in a child process (``spawn``: its own interpreter and GIL). Jobs go through a
    pipe as plain floats; each plan comes back in a shared buffer (``multiprocessing.RawArray``,
    one plan long) written by the child before its notice, and is copied out at the ``poll`` that
    reads the notice. The child writes it again only after the next ``submit``, which waits for that
    ``poll`` (one job in flight), so a plan is never read half-written. A dead or failing child sets
    ``error``; the tick then degrades."""

    def __init__(self, planner: Planner, blas_threads: int = 1) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._buffer = ctx.RawArray("d", _plan_capacity(planner)) if isinstance(planner, Planner) else None
        self._shared = None if self._buffer is None else np.frombuffer(self._buffer, dtype=np.float64)
        # The planner (the model and its frames, larger than a pipe's buffer) is sent over the pipe
        # once the child runs, not passed as the Process's argument: multiprocessing writes the
        # arguments while it still holds the child's end of that pipe open, so a child that dies at
        # start-up (a script without ``if __name__ == "__main__":`` re-running itself under
        # ``spawn``) would leave this constructor blocked for ever. Here its death closes the pipe
        # and the send below fails with a clear error.
        self.process = ctx.Process(target=_process_main, args=(child, blas_threads, self._buffer), name="teleassist-planner", daemon=True)
        self.process.start()
        child.close()
        # whether the child's notice (or its end: a dead child closes the pipe, POLLHUP) is there:
        # one poll(2) on the pipe's fd, ~0.3 µs, instead of Connection.poll's selector (~3 µs quiet;
        # it is asked at every tick while the child plans)
        self._ready = select.poll()
        self._ready.register(self._conn.fileno(), select.POLLIN | select.POLLHUP | select.POLLERR)
        self._busy = False
        self.error: str | None = None
        self._sent_frames: list | None = None  # the frames the child has (submit)
        try:
            self._conn.send(planner)
        except (OSError, EOFError, ValueError) as exc:
            self.process.join(timeout=5.0)
            self._conn.close()
            raise WorkerError(
                f"planner process: it exited at start-up (code {self.process.exitcode}; {type(exc).__name__}) "
                "before it took the planner. With planner_worker='process' the child is started with "
                "multiprocessing's 'spawn', which imports the main module again: a script must start its "
                "work under `if __name__ == \"__main__\":`. The child's own error is printed above."
            ) from exc

    @property
    def busy(self) -> bool:
        return self._busy

    @property
    def alive(self) -> bool:
        if self.error is None and not self.process.is_alive():
            self.error = f"planner process exited with code {self.process.exitcode}"
        return self.error is None

    def submit(self, job: PlanJob) -> None:
        # the scene's frames go over the pipe only when they are other objects than in the last job
        # (set_frames makes new ones on a change): pickling them was ~40 % of the job's bytes and of
        # the request tick's pickling (1906 -> 354 B); the child keeps the last ones it received
        sent = self._sent_frames
        changed = not (sent is not None and len(sent) == len(job.frames) and all(a is b for a, b in zip(sent, job.frames)))
        if changed:
            self._sent_frames = list(job.frames)
        try:
            _send_framed(self._conn.fileno(), _job_message(job, changed))
            self._busy = True
        except (OSError, EOFError, ValueError) as exc:
            self.error = f"planner process: {type(exc).__name__}: {exc}"

    def poll(self, t: float) -> PlanResult | None:
        if not self._busy or self.error is not None:
            return None
        try:
            # a child that died closes its end of the pipe: poll then reports POLLHUP and recv
            # raises EOFError (no waitpid(2) here every tick while it plans: `alive` asks the process)
            if not self._ready.poll(0):
                return None
            msg = _recv_framed(self._conn.fileno())
        except (OSError, EOFError, pickle.UnpicklingError) as exc:
            self.error = f"planner process: {type(exc).__name__}: {exc}"
            return None
        self._busy = False
        if isinstance(msg, str):
            self.error = msg
            return None
        if isinstance(msg, tuple):  # the plan is in the shared buffer: copied out (the child may reuse it)
            _, t0, shapes, nominal, compute_time, phase_state = msg
            sizes = [math.prod(shape) for shape in shapes]
            # one copy of the plan's part of the buffer (one memcpy instead of six array copies),
            # the arrays views of it (a plan is never written to: the same values as six copies)
            block = self._shared[: sum(sizes)].copy()
            arrays, offset = [], 0
            for shape, n in zip(shapes, sizes):
                arrays.append(block[offset : offset + n].reshape(shape))
                offset += n
            plan = Plan(t0, *arrays)  # _PLAN_ARRAYS is Plan's field order
            _read_only(plan)
            return PlanResult(plan, nominal, compute_time, phase_state)
        if isinstance(msg, PlanResult):  # pickled whole (it did not fit the buffer): unpickled arrays are writeable
            _read_only(msg.plan)
        return msg

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, EOFError, ValueError):
            pass
        self.process.join(timeout=1.0)
        if self.process.is_alive():
            self.process.terminate()
        self._conn.close()


def make_handover(kind: str, planner: Planner, latency: float = 0.0, blas_threads: int = 1):
    """The hand-over named ``kind`` (one of :data:`HANDOVERS`); ``latency`` [s] only for ``"sync"``."""
    if kind == "sync":
        return SyncPlanning(planner, latency)
    if kind == "thread":
        return ThreadPlanning(planner)
    if kind == "process":
        return ProcessPlanning(planner, blas_threads)
    raise InputError(f"planner_worker: expected one of {HANDOVERS}, got {kind!r}")
