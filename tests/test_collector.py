"""CPython's cyclic garbage collector kept out of the tick (teleassist.assistant.collector)."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from teleassist.assistant import Assistant
from teleassist.assistant.collector import TickCollector


@pytest.fixture(scope="module")
def assistant(valve, talos, valve_model):
    a = Assistant(valve_model, talos, mode="autonomous")
    a.set_frames(valve.sample_scene(np.random.default_rng(0)).frames)
    return a


def _collections_in_ticks(a, talos, ticks: int) -> tuple[int, int]:
    """(collections inside the ticks, outside them) over the assistant's next ``ticks`` ticks with
    the young generation's threshold at 1 (a collection at nearly every allocation of a container)."""
    inside, counts = [False], [0, 0]

    def on_gc(phase, info):
        if phase == "start":
            counts[0 if inside[0] else 1] += 1

    tick = a._step

    def timed(*args):
        inside[0] = True
        try:
            return tick(*args)
        finally:
            inside[0] = False

    a._step = timed  # (called inside step's collector context, whatever allocates on the way in)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    threshold = gc.get_threshold()
    gc.callbacks.append(on_gc)
    gc.set_threshold(1, threshold[1], threshold[2])
    try:
        for k in range(a.tick, a.tick + ticks):
            a.step(k * 1e-3, q, v)
            _ = [[], []]  # an allocation between ticks: where the pending collection runs
    finally:
        gc.set_threshold(*threshold)
        gc.callbacks.remove(on_gc)
        del a._step
    return counts[0], counts[1]


def test_no_collection_runs_inside_a_tick_the_ones_it_calls_for_run_after_it(assistant, talos):
    inside, outside = _collections_in_ticks(assistant, talos, 30)
    assert inside == 0 and outside >= 25  # one after (nearly) every tick instead


def test_without_it_the_collector_runs_inside_the_ticks(assistant, talos):
    """The baseline the test above is against: the same ticks with the collector left on."""
    assistant.collector.enabled = False
    try:
        inside, _ = _collections_in_ticks(assistant, talos, 30)
    finally:
        assistant.collector.enabled = True
    assert inside >= 30  # several per tick at threshold 1


def test_the_collector_is_on_again_after_a_tick_that_raised_and_a_callers_off_stays_off():
    c = TickCollector()
    assert gc.isenabled()
    with pytest.raises(RuntimeError):
        with c:
            assert not gc.isenabled()
            raise RuntimeError("a failing tick")
    assert gc.isenabled()
    gc.disable()
    try:
        with c:
            pass
        assert not gc.isenabled()  # the caller's choice is kept
    finally:
        gc.enable()
    with c:
        with c:  # nested: the inner one leaves it to the outer
            pass
        assert not gc.isenabled()
    assert gc.isenabled()
