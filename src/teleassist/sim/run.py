"""The closed loop: observe, ask the operator and the controller, step the world, record.

``run(world, controller, operator, duration, seed=...) -> Log``. A controller is any object with
``step(t, observation, command) -> ControlOutput``; ``command`` is the operator's
:class:`~teleassist.sim.operators.OperatorCommand` or ``None`` (no operator or link down).

Arrays of the log (N ticks, H hands in ``header["hands"]`` order; row k is the state at ``t[k]`` and
what was decided there; the world then steps with ``tau[k]``):

=====================  =============  ========================================================
``t``                  (N,)           [s]
``q``, ``v``           (N, nq/nv)     robot configuration [rad], velocity [rad/s]
``tau``                (N, nv)        robot joint torques commanded [N·m]
``hand_pos``           (N, H, 3)      gripper points, world [m]
``hand_rot``           (N, H, 3, 3)   gripper orientations, world
``hand_vel``           (N, H, 3)      gripper linear velocities, world [m/s]
``constraint_force``   (N, H, 3)      force of the held object on each hand, world [N]
``constraint_torque``  (N, H, 3)      torque of it about the gripper point, world [N·m]
``grasped``            (N, H) bool    hand holds a handle
``grasp_error``        (N, H)         gripper-to-anchor distance [m] (NaN when free)
``<valve>_angle``      (N,)           valve angle [rad] (and ``<valve>_velocity`` [rad/s])
``<box>_position``     (N, 3)         box pose: position [m], ``<box>_quaternion`` (N, 4) (x,y,z,w),
                                      ``<box>_supported`` (N,) bool
``cmd_t``              (N,)           time stamp of the operator command [s] (NaN: link down)
``cmd_pos``/``cmd_vel`` (N, H, 3)     operator's desired hand position [m] / velocity [m/s]
``cmd_cov``            (N, H, 3, 3)   operator trust Sigma_op [m²]
``cmd_grasp``          (N, H)         1 close, 0 open, NaN no request
``cmd_mode``           (N, H)         0 absolute, 1 indexed, 2 rate (NaN: no command for the hand)
``link_up``            (N,) bool      an operator command arrived
``engaged``            (N,) bool      ... and its clutch was held (False: released or link down)
``tick_jitter``        (N,)           only ``realtime``: tick start − its absolute release [s]
``tick_work``          (N,)           only ``realtime``: the tick's work (control + world step) [s]
``device_latency``     (N,)           only ``realtime``: device message received → the torque computed
                                      with it [s] (at the first tick that used it; NaN otherwise)
``<internal>``         (N, ...)       every key of the controller's ``internals`` (NaN where absent)
=====================  =============  ========================================================
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import platform
import queue
import tempfile
import threading
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import pinocchio as pin

from ..errors import InputError
from ..threads import pin_blas_threads
from .log import Log
from .objects import Valve
from .operators import HAND_MODES, OperatorCommand
from .realtime import LoopCollector, Pacer
from .world import Observation, RobotFell, SimulationDiverged, World

__all__ = ["ControlOutput", "run", "stop_on_signals", "versions"]

_F64 = np.dtype(np.float64)

_SIGNALLED: list[str] = []  # the names of the signals received inside stop_on_signals


@contextlib.contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)):
    """Within this block, the first SIGINT/SIGTERM ends a :func:`run` in progress after its current
    tick instead of killing the process, so the caller can save the partial log (marked
    interrupted); a second signal raises KeyboardInterrupt. Yields the list of the signals' names
    received. Outside the main thread it does nothing (Python delivers signals to the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield _SIGNALLED
        return

    def handler(signum, frame):
        if _SIGNALLED:
            raise KeyboardInterrupt
        _SIGNALLED.append(signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in signals}
    _SIGNALLED.clear()
    try:
        yield _SIGNALLED
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _SIGNALLED.clear()


@dataclass
class ControlOutput:
    """What a controller decides at one tick: ``tau`` (nv,) robot joint torques [N·m]; ``grasp``
    hand -> True (close on the nearest handle) / False (open); ``internals`` name -> array to log
    (same shape at every tick; e.g. ``stiffness`` (H, 3, 3) [N/m], ``authority``)."""

    tau: np.ndarray
    grasp: dict[str, bool] = field(default_factory=dict)
    internals: dict[str, np.ndarray] = field(default_factory=dict)


def versions() -> dict:
    import teleassist

    return {
        "teleassist": teleassist.__version__,
        "pinocchio": pin.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: float, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.t0 = time.perf_counter()
        self.last = -1.0

    def update(self, t: float, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and now - self.last < 0.2:
            return
        self.last = now
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        elapsed = now - self.t0
        rate = t / elapsed if elapsed > 0 else 0.0
        sys.stderr.write(f"\r[{bar:<30}] {t:6.2f}/{self.total:.2f} s sim  {rate:5.2f}x real time")
        if final:
            sys.stderr.write("\n")
        sys.stderr.flush()


class _Recorder:
    """The log's arrays, filled tick by tick, at most ``chunk`` ticks in memory: when the buffer is
    full it is appended to one raw file per array in ``spill_dir`` (a fresh temporary directory)
    and reused, and :meth:`arrays` then returns read-only memory maps of those files (unlinked at
    once: the mapping keeps them until the log is dropped). A run of ``chunk`` ticks or fewer never
    touches the disk; the arrays are the same either way.

    ``background`` (a paced loop whose run will spill): two buffers of half the chunk each (the same
    memory); when one is full the recording goes on in the other at once and a writer thread appends
    the full one to the files and blanks it. No tick writes a file (a 10 000-tick spill took 11–13.5 ms
    inside a live tick, session 22; a file write can stall for milliseconds on the disk's journal);
    the writes release the GIL. The files, and so the arrays, are the same bytes."""

    CHUNK = 10_000  # ticks in memory (10 s at 1 kHz, about 20 MB for talos_upper)

    def __init__(self, world: World, n: int, chunk: int | None = None, spill_dir: str | None = None,
                 background: bool = False) -> None:
        H = len(world.hand_names)
        nan = np.nan
        n_total = n
        chunk = int(chunk or self.CHUNK)
        self.background = bool(background) and n_total > chunk  # only a run that will spill
        if self.background:
            chunk = max(1, chunk // 2)
        n = max(1, min(n, chunk))
        self.n, self.k = n, 0
        self.n_total, self.spilled = n_total, 0
        self._spill_parent, self._spill_dir = spill_dir, None
        self.a: dict[str, np.ndarray] = {
            "t": np.zeros(n),
            "q": np.zeros((n, world.nq_robot)),
            "v": np.zeros((n, world.nv_robot)),
            "tau": np.zeros((n, world.nv_robot)),
            "hand_pos": np.zeros((n, H, 3)),
            "hand_rot": np.zeros((n, H, 3, 3)),
            "hand_vel": np.zeros((n, H, 3)),
            "constraint_force": np.zeros((n, H, 3)),
            "constraint_torque": np.zeros((n, H, 3)),
            "grasped": np.zeros((n, H), dtype=bool),
            "grasp_error": np.full((n, H), nan),
            "cmd_t": np.full(n, nan),
            "cmd_pos": np.full((n, H, 3), nan),
            "cmd_vel": np.full((n, H, 3), nan),
            "cmd_cov": np.full((n, H, 3, 3), nan),
            "cmd_grasp": np.full((n, H), nan),
            "cmd_mode": np.full((n, H), nan),
            "link_up": np.zeros(n, dtype=bool),
            "engaged": np.zeros(n, dtype=bool),
        }
        self._object_keys = {  # object name -> its arrays' keys (built once, not formatted at every tick)
            o.name: (f"{o.name}_angle", f"{o.name}_velocity") if isinstance(o, Valve)
            else (f"{o.name}_position", f"{o.name}_quaternion", f"{o.name}_supported")
            for o in world.objects
        }
        for o in world.objects:
            if isinstance(o, Valve):
                self.a[f"{o.name}_angle"] = np.zeros(n)
                self.a[f"{o.name}_velocity"] = np.zeros(n)
            else:
                self.a[f"{o.name}_position"] = np.zeros((n, 3))
                self.a[f"{o.name}_quaternion"] = np.zeros((n, 4))
                self.a[f"{o.name}_supported"] = np.zeros(n, dtype=bool)
        self.hands = world.hand_names
        # what an unwritten row holds (NaN, 0, False): restored in the buffer after a spill
        self._blank = {key: arr[0].copy() for key, arr in self.a.items()}
        self.internals: dict[str, np.ndarray] = {}
        self.handoffs = 0  # background: full buffers handed to the writer
        self._files: dict = {}  # the spill files open for appending (the writer's, or a spill's in this thread)
        # a failed spill write (a full disk, ENOSPC): the run ends there and arrays() returns every
        # tick recorded, the rows on disk up to the last complete write and the rest from memory
        self.write_error: OSError | None = None
        self._written = 0  # rows every spill file holds in full (background: counted by the writer)
        if self.background:
            self._other = ({key: arr.copy() for key, arr in self.a.items()}, {})  # the buffer being written / spare
            self._jobs: queue.Queue = queue.Queue()
            self._writer_error: BaseException | None = None
            self._writer = threading.Thread(target=self._writer_loop, name="teleassist-log-writer", daemon=True)
            self._writer.start()  # (before a pacer takes SCHED_FIFO: the writer keeps the normal policy)

    def record(self, obs: Observation, cmd: OperatorCommand | None, out: ControlOutput, tau: np.ndarray) -> None:
        """Record one tick; with the buffer full and the spill failing (``write_error`` set) the tick is
        not recorded (the run stops there)."""
        if self.k == self.n:
            if self.write_error is not None:
                return
            try:
                self._handoff() if self.background else self._spill()
            except OSError as err:
                self.write_error = err
                return
        a, k = self.a, self.k
        a["t"][k] = obs.t
        a["q"][k], a["v"][k], a["tau"][k] = obs.q, obs.v, tau
        a["hand_pos"][k], a["hand_rot"][k], a["hand_vel"][k] = obs.hand_pos, obs.hand_rot, obs.hand_vel
        a["constraint_force"][k], a["constraint_torque"][k] = obs.constraint_force, obs.constraint_torque
        row, grasped = a["grasped"][k], obs.grasped
        for i, h in enumerate(self.hands):  # hands (≤ 2): element stores, no list → array conversion
            row[i] = grasped[h] is not None
        a["grasp_error"][k] = obs.grasp_error
        keys = self._object_keys
        for name, st in obs.objects.items():
            if st.kind == "valve":
                ka, kv = keys[name]
                a[ka][k], a[kv][k] = st.angle, st.velocity
            else:
                kp, kq, ks = keys[name]
                a[kp][k], a[kq][k] = st.position, st.quaternion
                a[ks][k] = st.supported
        if cmd is not None:
            a["link_up"][k] = True
            a["engaged"][k] = bool(getattr(cmd, "engaged", True))
            a["cmd_t"][k] = cmd.t
            for i, h in enumerate(self.hands):
                hc = cmd.hands.get(h)
                if hc is None:
                    continue
                a["cmd_pos"][k, i], a["cmd_vel"][k, i] = hc.position, hc.velocity
                a["cmd_cov"][k, i] = cmd.covariance[h]
                a["cmd_mode"][k, i] = HAND_MODES.index(getattr(hc, "mode", "absolute"))
                if hc.grasp is not None:
                    a["cmd_grasp"][k, i] = float(hc.grasp)
        internals = self.internals
        for key, val in out.internals.items():
            # a float64 array is stored as it is (np.asarray(val, dtype=float) would return that very
            # array); anything else is converted as before: the same stored doubles
            arr = val if type(val) is np.ndarray and val.dtype is _F64 else np.asarray(val, dtype=float)
            store = internals.get(key)
            if store is None:
                if key in self.a:
                    raise InputError(f"ControlOutput.internals[{key!r}]: the name is taken by a logged array")
                store = self.internals[key] = np.full((self.n,) + arr.shape, np.nan)
                if self.background:  # the other buffer gets it now (not at the hand-off, in a tick)
                    self._other[1][key] = np.full((self.n,) + arr.shape, np.nan)
                    if self.spilled:  # appeared after a hand-off: NaN for the ticks handed off, first
                        rows, shape = self.spilled, arr.shape
                        self._jobs.put(lambda: self._append(key, np.full((rows,) + shape, np.nan)))
                elif self.spilled and self.write_error is None:  # appeared after a spill: NaN for the ticks already on disk
                    try:
                        with open(self._file(key), "wb") as f:
                            f.write(np.full((self.spilled,) + arr.shape, np.nan).tobytes())
                    except OSError as err:  # (arrays() fills the rows a file lacks with NaN)
                        self.write_error = err
            if store.shape[1:] != arr.shape:
                raise InputError(
                    f"ControlOutput.internals[{key!r}]: shape {arr.shape} at t = {obs.t:.3f} s differs from "
                    f"the first one {store.shape[1:]}"
                )
            store[k] = arr
        self.k += 1

    def _buffers(self) -> dict[str, np.ndarray]:
        return {**self.a, **self.internals}

    def _file(self, key: str) -> str:
        if self._spill_dir is None:
            self._spill_dir = tempfile.mkdtemp(prefix="teleassist-log-", dir=self._spill_parent)
        return os.path.join(self._spill_dir, f"{len(key)}_{key}.raw")

    def _spill(self) -> None:
        """Append the first ``k`` buffered ticks to the spill files and empty the buffer (in this
        thread: what the writer thread does with a full buffer, ``_write_and_blank``; the files closed
        again after each spill)."""
        try:
            self._write_and_blank(self._buffers(), self.k)
        finally:
            self._close_files()
        self.spilled += self.k
        self.k = 0

    def _writer_loop(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                if self._writer_error is None:
                    job()
            except BaseException as err:  # raised in the loop's thread at the next hand-off or arrays()
                self._writer_error = err
            finally:
                self._jobs.task_done()

    def _append(self, key: str, rows: np.ndarray) -> None:
        """(the writer thread, or a spill in this one) append ``rows`` (C-contiguous) to ``key``'s file: one unbuffered write
        (the GIL released)."""
        f = self._files.get(key)
        if f is None:
            f = self._files[key] = open(self._file(key), "ab", buffering=0)
        view = memoryview(np.ascontiguousarray(rows).reshape(-1).view(np.uint8))
        while view.nbytes:
            view = view[f.write(view):]

    def _write_and_blank(self, buffers: dict, k: int) -> None:
        """(the writer thread, or a spill in this one) the first ``k`` rows of a full buffer's arrays to the files, then blank them
        (a logged array's unwritten row, an internal's NaN)."""
        for key, buf in buffers.items():
            self._append(key, buf[:k])
        self._written += k  # (a failed append leaves the buffer unblanked: arrays() takes its rows)
        for key, buf in buffers.items():
            buf[:k] = self._blank.get(key, np.nan)

    def _handoff(self) -> None:
        """background: the writer takes the ``k`` filled rows, the recording goes on in the other buffer."""
        self._jobs.join()  # the other buffer is written and blank (the writer had half a chunk of ticks)
        if self._writer_error is not None:
            raise self._writer_error  # (an OSError: record() and arrays() keep what was recorded)
        full, k = self._buffers(), self.k  # the arrays as they are now (an internal added later: not in it)
        self._other, (self.a, self.internals) = (self.a, self.internals), self._other
        self._jobs.put(lambda: self._write_and_blank(full, k))
        self.spilled += k
        self.k = 0
        self.handoffs += 1

    def _close_writer(self) -> None:
        self._jobs.put(None)
        self._writer.join()
        self._close_files()
        if self._writer_error is not None:
            raise self._writer_error

    def _close_files(self, quiet: bool = False) -> None:
        """Close the open spill files; ``quiet``: a close that fails (after a failed write) is ignored."""
        for f in self._files.values():
            try:
                f.close()
            except OSError:
                if not quiet:
                    raise
        self._files.clear()

    def arrays(self) -> dict[str, np.ndarray]:
        if self.write_error is not None:
            return self._recovered()
        if not self.spilled:
            if self.background:
                self._close_writer()
            out = {k: v[: self.k] for k, v in self.a.items()}
            out.update({k: v[: self.k] for k, v in self.internals.items()})
            return out
        try:
            if self.background:
                if self.k and self.write_error is None:
                    self._handoff()
                self._close_writer()
            elif self.k and self.write_error is None:
                self._spill()
        except OSError as err:
            self.write_error = self.write_error or err
        if self.write_error is not None:
            return self._recovered()
        out = {}
        for key, buf in self._buffers().items():
            path = self._file(key)
            out[key] = np.memmap(path, dtype=buf.dtype, mode="r", shape=(self.spilled,) + buf.shape[1:])
            os.unlink(path)
        os.rmdir(self._spill_dir)
        return out

    def _recovered(self) -> dict[str, np.ndarray]:
        """After a failed spill write: every recorded tick, in memory: the ``_written`` rows each file
        holds in full (a key whose file is short or missing: its blank, NaN for an internal), then the
        rows no file holds: background, the hand-off the writer failed on (its buffer is not blanked);
        then the buffer being filled. The spill files are removed (a full disk gets its space back)."""
        if self.background:
            self._close_writer_quietly()
        parts = []  # (buffers, rows) in time order after the rows on disk
        unwritten = self.spilled - self._written
        if self.background and unwritten:
            parts.append(({**self._other[0], **self._other[1]}, unwritten))
        parts.append((self._buffers(), self.k))
        out = {}
        for key, buf in self._buffers().items():
            blank = self._blank.get(key, np.nan)
            shape, rows = buf.shape[1:], self._written
            disk = np.full((rows,) + shape, blank, dtype=buf.dtype)
            path = None if self._spill_dir is None else self._file(key)
            if rows and path is not None and os.path.exists(path) and os.path.getsize(path) >= disk.nbytes:
                disk = np.fromfile(path, dtype=buf.dtype, count=disk.size).reshape(disk.shape)
            chunks = [disk] + [b[key][:k] if key in b else np.full((k,) + shape, blank, dtype=buf.dtype) for b, k in parts]
            out[key] = np.concatenate(chunks)
        if self._spill_dir is not None:
            for name in os.listdir(self._spill_dir):
                os.unlink(os.path.join(self._spill_dir, name))
            os.rmdir(self._spill_dir)
        return out

    def _close_writer_quietly(self) -> None:
        if self._writer.is_alive():
            self._jobs.put(None)
            self._writer.join()
        self._close_files(quiet=True)


def run(
    world: World,
    controller,
    operator=None,
    duration: float = 1.0,
    *,
    seed: int | None = None,
    stop: Callable[[Observation], str | None] | None = None,
    progress: bool | None = None,
    header: Mapping | None = None,
    realtime: bool = False,
    on_tick: Callable[[int, Observation, "ControlOutput"], None] | None = None,
    rt_priority: int | None = None,
    spill_dir: str | None = None,
) -> Log:
    """Run the closed loop for ``duration`` [s] of simulated time from the world's current state.

    ``seed`` is recorded in the header (the caller seeds the operator's and scenario's generators
    with it; the world itself is deterministic). ``stop(observation)`` returning a non-empty string
    ends the run after recording that tick; the reason is ``header["stop_reason"]`` (``None`` when the
    run went to ``duration``). ``progress``: a bar on stderr (default: when stderr is a terminal and
    the run lasts more than 2 s of simulated time). ``header``: extra JSON-able entries (task, mode...).
    ``realtime``: pace the loop to the wall clock with absolute deadlines (:class:`~teleassist.sim.realtime.Pacer`;
    for a live operator, e.g. a ``UDPOperator``): the log gets ``tick_jitter``, ``tick_work`` and
    ``device_latency`` and the header ``realtime`` (ticks, deadline misses, percentiles [ms]).
    ``rt_priority``: with ``realtime``, the loop's ``SCHED_FIFO`` priority (``Pacer(priority=...)``).
    ``on_tick(k, observation, output)`` is called after each tick is recorded (a live view, a console).
    BLAS / LAPACK pools are pinned to one thread (:func:`teleassist.threads.pin_blas_threads`).
    Memory is bounded: beyond ``_Recorder.CHUNK`` ticks the arrays go to files in ``spill_dir``
    (default: the system's temporary directory) and the log's arrays are memory maps of them.
    Inside :func:`stop_on_signals` a SIGINT or SIGTERM ends the run after the tick in progress: the
    log so far is returned with ``header["interrupted"]`` the signal's name (``None`` otherwise).
    A world whose state becomes non-finite (:class:`~teleassist.sim.world.SimulationDiverged`: the
    robot fell apart) or whose standing robot fell (:class:`~teleassist.sim.world.RobotFell`)
    ends the run too: the log up to that tick is returned with ``header["diverged"]`` the
    simulator's message (``None`` otherwise) and ``header["fell"]`` True for a fall, never lost.
    """
    try:
        duration = float(duration)
    except (TypeError, ValueError):
        raise InputError(f"duration: expected a time [s], got {duration!r}") from None
    if not (np.isfinite(duration) and duration > 0):
        raise InputError(f"duration: expected a finite time > 0 s, got {duration!r}")
    if not hasattr(controller, "step"):
        raise InputError(f"controller: expected an object with step(t, observation, command), got {type(controller).__name__}")
    if operator is not None and not hasattr(operator, "command"):
        raise InputError(f"operator: expected an object with command(t, observation), got {type(operator).__name__}")
    extras = dict(header or {})
    try:
        json.dumps(extras)
    except (TypeError, ValueError) as err:
        raise InputError(f"header: extra entries must be JSON-able ({err})") from None

    pin_blas_threads(1)
    dt = world.control_dt
    n = int(round(duration / dt))
    if n < 1:
        raise InputError(f"duration: {duration!r} s is shorter than one control tick ({dt} s)")
    rec = _Recorder(world, n, spill_dir=spill_dir, background=realtime)
    if progress is None:
        progress = sys.stderr.isatty() and duration > 2.0
    bar = _Progress(n * dt, bool(progress))
    stop_reason, stop_time = None, None
    late_ticks, max_late = 0, 0.0  # realtime: ticks that started more than one tick late, worst lateness [s]
    interrupted = None  # the signal's name when a SIGINT/SIGTERM ended the run (see stop_on_signals)
    diverged = None  # the simulator's message when its state became non-finite or the robot fell (the run ends there)
    fell = False
    refusals: dict[str, int] = {}  # grasp requests the world refused, per hand
    last_refusal: dict[str, str | None] = {}
    pacer = Pacer(dt, priority=rt_priority, startup_tick=True) if realtime else None
    collector = LoopCollector() if realtime else None  # the cyclic collector in the slack, never a full one
    device_latency = np.full(n, np.nan) if realtime else None
    last_arrival = None
    wall0 = time.perf_counter()
    t_start = world.t
    tau_shape = (world.nv_robot,)
    try:
        if pacer is not None:
            collector.start()  # (before the clock's origin: its one collection takes ~50-150 ms)
            pacer.start()
        for k in range(n):
            if pacer is not None:
                pacer.wait()
            obs = world.observe()
            t = obs.t
            cmd = operator.command(t, obs) if operator is not None else None
            out = controller.step(t, obs, cmd)
            if device_latency is not None and getattr(operator, "latest_arrival", None) is not None:
                arrival = operator.latest_arrival
                if arrival != last_arrival:  # the first torque computed with this message
                    device_latency[k], last_arrival = operator.clock() - arrival, arrival
            if not isinstance(out, ControlOutput):
                raise InputError(f"controller.step: expected a ControlOutput, got {type(out).__name__}")
            tau = np.asarray(out.tau, dtype=float)
            if tau.shape != tau_shape or not all(np.isfinite(tau).tolist()):  # np.all(np.isfinite(tau)), cheaper
                raise InputError(
                    f"controller.step: tau at t = {t:.4f} s must be {world.nv_robot} finite torques [N·m], got "
                    f"shape {tau.shape}{'' if tau.shape != (world.nv_robot,) else ' with NaN/inf'}"
                )
            rec.record(obs, cmd, out, tau)
            if rec.write_error is not None:  # the disk is full: stop, keep what was recorded (in memory)
                stop_reason, stop_time = f"log write failed ({rec.write_error})", t
                break
            if on_tick is not None:
                on_tick(k, obs, out)
            if stop is not None:
                reason = stop(obs)
                if reason:
                    stop_reason, stop_time = str(reason), t
                    break
            if _SIGNALLED:
                interrupted = _SIGNALLED[0]
                stop_reason, stop_time = f"interrupted ({interrupted})", t
                break
            for hand, want in out.grasp.items():
                if hand not in obs.grasped:
                    raise InputError(f"ControlOutput.grasp: unknown hand {hand!r}; hands: {list(world.hand_names)}")
                held = world.grasps.get(hand)
                if want and held is None:
                    if not world.grasp(hand):
                        refusals[hand] = refusals.get(hand, 0) + 1
                        last_refusal[hand] = world.last_grasp_refusal
                elif not want and held is not None:
                    world.release(hand)
            try:
                world.step(tau)
            except SimulationDiverged as err:  # the robot fell (or fell apart): end here, keep the log so far
                diverged = str(err)
                fell = isinstance(err, RobotFell)
                stop_reason, stop_time = f"{'fell' if fell else 'diverged'} ({err})", t
                break
            if pacer is not None:
                pacer.done()
                collector.idle(pacer.time_left())  # the due young collection, in the slack before the next release
            bar.update(world.t - t_start)
    finally:
        if collector is not None:
            collector.stop()
    if pacer is not None:
        if len(pacer.work) < len(pacer.jitter):
            pacer.done()  # a stop or an interrupt ended the last tick before its world step
        pacer.stop()
    bar.update(world.t - t_start, final=True)
    wall = time.perf_counter() - wall0

    robot = world.robot
    hdr = {
        "robot": {"name": getattr(robot, "name", "?"), "source": str(getattr(robot, "source", ""))},
        "objects": [o.spec() for o in world.objects],
        "world": world.spec(),
        "hands": list(world.hand_names),
        "control_dt": dt,
        "duration": duration,
        "seed": seed,
        "versions": versions(),
        "operator": operator.spec() if hasattr(operator, "spec") else (type(operator).__name__ if operator else None),
        "controller": type(controller).__name__,
        "stop_reason": stop_reason,
        "stop_time": stop_time,
        "n_ticks": rec.spilled + rec.k,
        "interrupted": interrupted,
        "diverged": diverged,
        "fell": fell,
        "realtime": {"late_ticks": late_ticks, "max_late": max_late} if realtime else None,
        "grasp_refusals": refusals,
        "joint_stop_ticks": dict(getattr(world, "stop_ticks", {})),  # steps at which an end stop acted, per joint
        "grasp_last_refusal": last_refusal,
        "wall_time": wall,
    }
    for key, val in extras.items():
        hdr[key] = val
    arrays = rec.arrays()
    if rec.write_error is not None:  # (the key only then: a log without the fault is unchanged)
        hdr["log_write_error"] = str(rec.write_error)
        if hdr["stop_reason"] is None:  # the last write, after the loop
            hdr["stop_reason"] = f"log write failed ({rec.write_error})"
            hdr["stop_time"] = float(arrays["t"][-1]) if len(arrays["t"]) else None
    if pacer is not None:
        m = rec.spilled + rec.k
        jitter = np.asarray(pacer.jitter[:m], dtype=float)
        late_ticks, max_late = int(np.sum(jitter > dt)), float(jitter.max(initial=0.0))
        arrays["tick_jitter"] = jitter
        arrays["tick_work"] = np.asarray(pacer.work[:m], dtype=float)
        arrays["device_latency"] = device_latency[:m]
        summary = pacer.summary()
        lat = 1e3 * device_latency[:m][np.isfinite(device_latency[:m])]
        summary["device_latency_ms"] = (
            {"messages": int(lat.size), "median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
            if lat.size else {"messages": 0}
        )
        summary["collector"] = collector.summary()
        summary["log_handoffs"] = rec.handoffs
        hdr["realtime"] = {"late_ticks": late_ticks, "max_late": max_late, **summary}
    return Log(arrays, hdr)
