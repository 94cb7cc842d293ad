"""CPython's cyclic garbage collector kept out of the 1 kHz tick.

CPython frees most objects by reference counting; its *cyclic* collector runs on top, inside
whatever code allocates the container object that takes the count of allocations (net of
deallocations) since the last collection over a threshold (700 by default): a young collection
(generation 0), every tenth of them a middle one (generation 1), and a full one (generation 2)
when enough objects have survived into the old generation. Where it runs is an accident of
allocation: in a closed-loop trial (valve_turn shared, talos_upper, the process worker; session
17, timed with :data:`gc.callbacks` over 10 s of ticks on a machine at load ~3) a young
collection took ~110 µs, a middle one ~1.0 ms and a full one 57–98 ms (~146 000 tracked
objects: the robot, the model, numba's and Pinocchio's modules), and the ones that fell inside
``Assistant.step`` made its longest ticks (1.9–2.3 ms against a p99 of ~1 ms).

:class:`TickCollector` disables the automatic collector for the duration of one tick and enables
it again after (only if it was enabled: a caller that disabled it keeps it so). The count of
allocations the tick made stays; the collection it would have triggered runs at the first
allocation after the tick, outside it (in a live loop: after the torque is computed, in the
time left before the next deadline). Nothing the tick computes depends on when the collector
runs (it frees unreachable cycles only): the torques and logs are the same bits.

:meth:`TickCollector.freeze` moves every object tracked so far into the collector's permanent
generation (:func:`gc.freeze`): the full collections of a long live run then traverse only what
was made after it. It is for a process that builds its controller once and runs it (a live loop),
not for one that builds and drops many (an evaluation): frozen objects are never collected,
garbage or not, until :func:`gc.unfreeze`.
"""

from __future__ import annotations

import gc
import time

__all__ = ["TickCollector"]

_disable, _enable, _isenabled = gc.disable, gc.enable, gc.isenabled


class TickCollector:
    """A context for one control tick with CPython's automatic cyclic collector off.

    ``with collector: ...`` disables the collector if it is enabled and enables it again at the
    end (also on an exception); nested use, or a collector disabled by the caller, is left alone.
    ``enabled=False``: the context does nothing (the collector runs where it falls, as without it).
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = bool(enabled)
        self._depth = 0  # contexts entered and not left (a nested one leaves the collector to the outer)
        self._paused = False  # the outermost one disabled the collector
        self.frozen = 0  # objects moved to the permanent generation by freeze()

    def __enter__(self) -> "TickCollector":
        self._depth += 1
        if self._depth == 1 and self.enabled and _isenabled():
            _disable()
            self._paused = True
        return self

    def __exit__(self, *exc) -> bool:
        self._depth -= 1
        if self._depth == 0 and self._paused:
            self._paused = False
            _enable()
        return False

    def freeze(self) -> float:
        """Collect once, then move every tracked object into the permanent generation
        (:func:`gc.freeze`); returns the wall time it took [s]. For a process that keeps its
        controller for the whole run (see the module's docstring)."""
        t0 = time.perf_counter()
        gc.collect()
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        return time.perf_counter() - t0
