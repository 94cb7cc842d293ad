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
* :class:`ProcessPlanning` — a child process (its own interpreter, no shared GIL) fed through a
  pipe; a plan costs one pickle round trip.

A job is submitted only when the hand-over is idle, so the planner always starts from the newest
state the tick has (not from a queue of old ones).

The worker process pins its BLAS / LAPACK pools as the tick's process does (:mod:`teleassist.threads`).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from ..errors import InputError, WorkerError
from ..frames import Frame
from ..threads import pin_blas_threads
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


@dataclass(frozen=True)
class PlanResult:
    """A finished plan, the nominal whole-task plan if the job asked for it (else ``None``) and the
    wall time the planner took [s]."""

    plan: Plan
    nominal: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    compute_time: float


def run_job(planner: Planner, job: PlanJob) -> PlanResult:
    """The planner's work for one job (the nominal first, from the phase before the advance)."""
    c0 = time.perf_counter()
    planner = planner.for_option(job.option)
    nominal = None if job.nominal_phase is None else planner.nominal(job.frames, job.zeta, job.nominal_phase)
    plan = planner.plan(job.t, job.frames, job.zeta, job.phase, job.rate, job.limit)
    return PlanResult(plan, nominal, time.perf_counter() - c0)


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
        self._pending: tuple[float, PlanResult] | None = None
        self.error: str | None = None

    @property
    def busy(self) -> bool:
        return self._pending is not None

    @property
    def alive(self) -> bool:
        return True

    def submit(self, job: PlanJob) -> None:
        self._pending = (job.t + self.latency, run_job(self.planner, job))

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
                result = run_job(self.planner, job)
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


def _process_main(conn, blas_threads: int) -> None:
    pin_blas_threads(blas_threads)
    try:
        planner = conn.recv()  # the planner comes over the pipe, not as an argument: see ProcessPlanning
    except (EOFError, OSError):
        return
    frames = None
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        if job.frames is None:  # the scene's frames as in the last job (ProcessPlanning.submit)
            job = replace(job, frames=frames)
        else:
            frames = job.frames
        try:
            conn.send(run_job(planner, job))
        except BaseException as exc:
            conn.send(f"{type(exc).__name__}: {exc}")
            return


class ProcessPlanning:
    """The planner in a child process (``spawn``: its own interpreter and GIL), jobs and results
    pickled through a pipe. A dead or failing child sets ``error``; the tick then degrades."""

    def __init__(self, planner: Planner, blas_threads: int = 1) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        # The planner (the model and its frames, larger than a pipe's buffer) is sent over the pipe
        # once the child runs, not passed as the Process's argument: multiprocessing writes the
        # arguments while it still holds the child's end of that pipe open, so a child that dies at
        # start-up (a script without ``if __name__ == "__main__":`` re-running itself under
        # ``spawn``) would leave this constructor blocked for ever. Here its death closes the pipe
        # and the send below fails with a clear error.
        self.process = ctx.Process(target=_process_main, args=(child, blas_threads), name="teleassist-planner", daemon=True)
        self.process.start()
        child.close()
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
        if sent is not None and len(sent) == len(job.frames) and all(a is b for a, b in zip(sent, job.frames)):
            job = replace(job, frames=None)
        else:
            self._sent_frames = list(job.frames)
        try:
            self._conn.send(job)
            self._busy = True
        except (OSError, EOFError, ValueError) as exc:
            self.error = f"planner process: {type(exc).__name__}: {exc}"

    def poll(self, t: float) -> PlanResult | None:
        if not self._busy or self.error is not None:
            return None
        try:
            if not self._conn.poll(0):
                if not self.process.is_alive():
                    self.error = f"planner process exited with code {self.process.exitcode}"
                return None
            msg = self._conn.recv()
        except (OSError, EOFError) as exc:
            self.error = f"planner process: {type(exc).__name__}: {exc}"
            return None
        self._busy = False
        if isinstance(msg, str):
            self.error = msg
            return None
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
