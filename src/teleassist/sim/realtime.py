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
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..errors import InputError

__all__ = ["Pacer"]


class Pacer:
    """Absolute-deadline pacing at period ``dt`` [s] on ``clock`` (default ``time.perf_counter``,
    monotonic); ``spin`` [s] of busy wait before each release (0: sleep only; ``None``: ``SPIN``, or
    ``FIFO_SPIN`` with a ``priority``, the module docstring); ``sleep`` (default
    ``time.sleep``) for a simulated clock in tests. ``priority`` (1–99, Linux, needs CAP_SYS_NICE):
    run the calling thread under ``SCHED_FIFO`` from :meth:`start` to :meth:`stop`, as a robot's
    control loop does (children it starts meanwhile get the normal policy back); ``None``: the
    normal time-sharing scheduler."""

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
        if end > self.r0 + (k + 1) * self.dt:
            self.misses += 1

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
            "jitter_ms": {"median": float(np.median(j)), "p99": float(np.percentile(j, 99)), "max": float(j.max())},
            "work_ms": {"median": float(np.median(w)), "p99": float(np.percentile(w, 99)), "max": float(w.max())},
        }
