"""A loop paced to the wall clock: absolute deadlines on a monotonic clock, misses and jitter counted.

Tick k is released at ``r_k = r_0 + k·dt`` (absolute: a late tick does not shift the ones after it,
they start at once until the loop is back on time); its deadline is ``r_{k+1}``. The pacer sleeps
until ``spin`` [s] before the release and spins the rest (Linux wakes a sleeper late; the spin takes
that out of the jitter at the cost of that much CPU a tick). The default spin follows the policy: a
normal thread's sleep has the kernel's 50 µs timer slack and wakes 66 µs late (median; p99 205 µs,
this 2-core machine at a load of 3.5), a ``SCHED_FIFO`` thread's has none and wakes 14 µs late (p99
36 µs): 300 µs and 50 µs. The smaller spin matters under ``SCHED_FIFO``: a loop whose work and spin
fill the period never sleeps, and the kernel's real-time throttling (``sched_rt_runtime_us``, 950 ms
of each second) then stops it for 50 ms, after which it is 50 ticks behind.

Per tick it records the release jitter ``start − r_k`` [s] and the work time ``end − start`` [s]; a
*deadline miss* is a tick whose work ended after ``r_{k+1}``. :func:`teleassist.sim.run` with
``realtime=True`` uses one, logs its arrays (``tick_jitter``, ``tick_work``) and puts its
:meth:`Pacer.summary` in the header (``realtime``). A console or any live front end can drive its
own loop with it::

    pacer = Pacer(1e-3)
    pacer.start()
    for k in range(n):
        pacer.wait()          # returns at tick k's release
        ...                   # read the device, compute torques, send them
        pacer.done()

Inside a paced loop CPython's cyclic garbage collector is :class:`LoopCollector`'s: the automatic
collector is off from :meth:`LoopCollector.start` to :meth:`LoopCollector.stop` and the young
generations are collected in the slack a tick leaves before the next release, never a full one
(measured, session 22, at a load of 3.5–5: a full collection takes 52–138 ms, and one that fell in
a tick made ~180 deadline misses as the loop caught up; a young one takes 0.04–0.3 ms).
"""

from __future__ import annotations

import gc
import time
from typing import Callable

import numpy as np

from ..errors import InputError

__all__ = ["LoopCollector", "Pacer"]


class Pacer:
    """Absolute-deadline pacing at period ``dt`` [s] on ``clock`` (default ``time.perf_counter``,
    monotonic); ``spin`` [s] of busy wait before each release (0: sleep only; ``None``: ``SPIN``, or
    ``FIFO_SPIN`` with a ``priority``, the module docstring); ``sleep`` (default
    ``time.sleep``) for a simulated clock in tests. ``priority`` (1–99, Linux, needs CAP_SYS_NICE):
    run the calling thread under ``SCHED_FIFO`` from :meth:`start` to :meth:`stop`, as a robot's
    control loop does (children it starts meanwhile get the normal policy back); ``None``: the
    normal time-sharing scheduler. ``startup_tick``: tick 0 is the loop's start-up tick (its first
    device read drains what queued while the controller was built, the log's buffers are
    allocated, the first plan is taken: 16.6 ms measured live, session 22): its deadline is not
    counted and the grid starts at its end (``r_1`` = its end); its work is ``first_tick_ms``."""

    SPIN = 3e-4  # [s] default spin of a normal thread (its sleeps wake ~66 µs late, p99 ~205 µs)
    FIFO_SPIN = 5e-5  # [s] default spin under SCHED_FIFO (no timer slack: ~14 µs late, p99 ~36 µs)

    def __init__(
        self,
        dt: float = 1e-3,
        *,
        spin: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        priority: int | None = None,
        startup_tick: bool = False,
    ) -> None:
        if not (dt > 0 and np.isfinite(dt)):
            raise InputError(f"dt: expected a period > 0 s, got {dt!r}")
        if priority is not None and not (1 <= int(priority) <= 99):
            raise InputError(f"priority: expected a SCHED_FIFO priority 1..99, got {priority!r}")
        if spin is None:
            spin = min(self.SPIN if priority is None else self.FIFO_SPIN, 0.5 * dt)
        if not (0 <= spin < dt):
            raise InputError(f"spin: expected 0 <= spin < dt, got {spin!r}")
        self.dt, self.spin, self.clock, self.sleep = float(dt), float(spin), clock, sleep
        self.priority = None if priority is None else int(priority)
        self._saved_policy: tuple[int, int] | None = None
        self.jitter: list[float] = []
        self.work: list[float] = []
        self.misses = 0
        self.r0: float | None = None
        self._start = 0.0
        self.startup_tick = bool(startup_tick)

    def start(self) -> float:
        """Set tick 0's release to now (and take the real-time priority); returns it (clock seconds)."""
        if self.priority is not None and self._saved_policy is None:
            import os

            self._saved_policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(self.priority))
            except PermissionError:
                raise InputError("priority: SCHED_FIFO needs CAP_SYS_NICE (root or a realtime group)") from None
        self.r0 = self.clock()
        self.jitter.clear()
        self.work.clear()
        self.misses = 0
        return self.r0

    def stop(self) -> None:
        """Back to the scheduling policy the thread had before :meth:`start`."""
        if self._saved_policy is not None:
            import os

            policy, prio = self._saved_policy
            os.sched_setscheduler(0, policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(prio))
            self._saved_policy = None

    def release(self, k: int) -> float:
        """Tick ``k``'s release time (clock seconds)."""
        return self.r0 + k * self.dt

    def wait(self) -> float:
        """Block until the next tick's release (at once if it is past); returns the tick's jitter [s]."""
        if self.r0 is None:
            self.start()
        k = len(self.jitter)
        r = self.r0 + k * self.dt
        clock = self.clock
        now = clock()
        if r - now > self.spin:
            self.sleep(r - now - self.spin)
        while clock() < r:
            pass
        self._start = clock()
        j = self._start - r
        self.jitter.append(j)
        return j

    def done(self) -> None:
        """The tick's work is over: record its duration and whether it missed its deadline."""
        end = self.clock()
        self.work.append(end - self._start)
        k = len(self.jitter) - 1
        if k == 0 and self.startup_tick:
            self.r0 = end - self.dt  # the grid starts at the end of the start-up tick: r_1 = end
            return
        if end > self.r0 + (k + 1) * self.dt:
            self.misses += 1

    def time_left(self) -> float:
        """After :meth:`done`: the time [s] from now to the next tick's release (< 0: late)."""
        return self.r0 + len(self.jitter) * self.dt - self.clock()

    def summary(self) -> dict:
        """Ticks, deadline misses, jitter and work time percentiles [ms] (JSON-able)."""
        j = 1e3 * np.asarray(self.jitter)
        w = 1e3 * np.asarray(self.work[: len(j)])
        if len(j) == 0:
            return {"ticks": 0, "deadline_misses": 0}
        return {
            "ticks": int(len(j)),
            "deadline_misses": int(self.misses),
            "period_ms": 1e3 * self.dt,
            "priority": self.priority,
            "first_tick_ms": float(w[0]) if len(w) else None,
            "startup_tick": self.startup_tick,
            "jitter_ms": {"median": float(np.median(j)), "p99": float(np.percentile(j, 99)), "max": float(j.max())},
            "work_ms": {"median": float(np.median(w)), "p99": float(np.percentile(w, 99)), "max": float(w.max())},
        }


class LoopCollector:
    """CPython's cyclic garbage collector taken out of a paced loop's ticks.

    CPython's automatic collector runs inside whatever allocates past its threshold. The live loop
    (valve_turn shared) makes little cyclic garbage (3 young collections a minute), but a loop that
    allocates more (a probe, a console, an operator model) gets them inside its ticks' work, and a
    full one (the robot, the model, numba's and Pinocchio's modules: ~150 000 objects) took 53 ms
    there (session 22, ``SCHED_FIFO`` 50, load 3.5), after which the loop needed ~180 ticks to catch
    up on its absolute grid. :class:`~teleassist.assistant.collector.TickCollector` only moves them
    out of ``Assistant.step``, into the world step or the recorder.

    :meth:`start` (before the loop) collects once, moves every object the construction made into the
    permanent generation (:func:`gc.freeze`: never traversed again) and disables the automatic
    collector. :meth:`idle` (after a tick's work, with the time left before the next release) runs
    the collection the automatic collector would have run — the young generation when its count
    passed its threshold, the middle one every ``threshold[1]`` young ones — only when the time
    left exceeds ``margin`` times the median of the last 8 such collections (``budget`` [s] before
    the first ones); otherwise it waits for a later tick. The oldest generation is never collected in the loop:
    cyclic garbage that survives two collections (none measured in the live loop: the final full
    collection found ``leaked`` objects) waits for :meth:`stop`, which gives the collector back
    (unfreezes what :meth:`start` froze; enables it if it was enabled) and collects once. Memory
    stays bounded: if the young count reaches ``force`` times its threshold (a loop whose ticks
    leave no slack) the collection runs anyway, counted in ``forced``. Nothing the loop computes
    depends on when the collector runs (it frees unreachable cycles only).
    """

    def __init__(self, *, margin: float = 1.5, budget: tuple[float, float] = (1e-4, 1.5e-4), force: int = 20,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.margin, self.force, self.clock = float(margin), int(force), clock
        self.recent = [[float(budget[0])] * 8, [float(budget[1])] * 8]  # [s] the last collections, per generation
        self.runs = [0, 0]  # collections run by idle(), per generation
        self.ms_max = [0.0, 0.0]  # [ms] the longest one run, per generation
        self.postponed = 0  # idle() calls that found a collection due and too little slack
        self.forced = 0  # collections run without the slack (the young count at force × threshold)
        self.frozen = 0  # objects start() moved into the permanent generation
        self.leaked = None  # unreachable objects stop()'s full collection found (cyclic garbage of the loop)
        self.start_s = 0.0  # [s] start()'s collection and freeze
        self._was_enabled: bool | None = None
        self._froze = False

    def start(self) -> None:
        """Collect, freeze what exists, disable the automatic collector (before the loop)."""
        if self._was_enabled is not None:
            return
        t0 = self.clock()
        self._was_enabled = gc.isenabled()
        gc.collect()
        self._froze = gc.get_freeze_count() == 0  # a caller's own freeze is left to the caller
        if self._froze:
            gc.freeze()
        self.frozen = gc.get_freeze_count()
        gc.disable()
        self.start_s = self.clock() - t0

    def idle(self, time_left: float) -> bool:
        """In a tick's slack (``time_left`` [s] before the next release): run the due young or
        middle collection if it fits; returns whether one ran."""
        if self._was_enabled is None:
            return False
        c0, c1, _ = gc.get_count()
        th0, th1, _ = gc.get_threshold()
        if c0 <= th0:
            return False
        gen = 1 if c1 >= th1 else 0
        forced = c0 >= self.force * th0
        if time_left < self.margin * sorted(self.recent[gen])[4] and not forced:
            self.postponed += 1
            return False
        t0 = self.clock()
        gc.collect(gen)
        d = self.clock() - t0
        self.recent[gen][self.runs[gen] % 8] = d
        self.runs[gen] += 1
        self.forced += forced
        self.ms_max[gen] = max(self.ms_max[gen], 1e3 * d)
        return True

    def stop(self) -> None:
        """Give the collector back (after the loop): unfreeze, enable if it was, collect once."""
        if self._was_enabled is None:
            return
        if self._froze:
            gc.unfreeze()
        if self._was_enabled:
            gc.enable()
        self._was_enabled = None
        self.leaked = gc.collect()

    def summary(self) -> dict:
        """JSON-able counts (the run's header)."""
        return {"young_runs": self.runs[0], "middle_runs": self.runs[1], "young_ms_max": self.ms_max[0],
                "middle_ms_max": self.ms_max[1], "postponed": self.postponed, "forced": self.forced,
                "frozen": self.frozen, "leaked": self.leaked, "start_ms": 1e3 * self.start_s}
