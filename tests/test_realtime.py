"""The live loop: absolute deadlines (on a simulated clock), and a paced run driven over UDP."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np

from teleassist.robot import load_robot
from teleassist.sim import UDPOperator, World, run
from teleassist.sim.controllers import GravityCompensation
from teleassist.sim.realtime import LoopCollector, Pacer


class _Clock:
    """A clock that moves 1 µs per reading and by the slept time (a simulated wall clock)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, d: float) -> None:
        self.now += max(d, 0.0)


def test_a_late_tick_misses_and_the_next_ones_keep_the_absolute_grid():
    """Tick 10 works 2.5 ms at 1 ms: it misses, tick 11 starts 1.5 ms late and misses too, tick 12
    (released at 12 ms, started at ~12.5 ms) makes it, and from tick 13 on the ticks are on the grid
    again (jitter ≤ 10 µs of clock readings): deadlines are absolute, not relative to the last tick."""
    clock = _Clock()
    pacer = Pacer(1e-3, spin=2e-4, clock=clock, sleep=clock.sleep)
    pacer.start()
    for k in range(20):
        pacer.wait()
        if k == 10:
            clock.now += 2.5e-3
        pacer.done()
    j = np.array(pacer.jitter)
    assert pacer.misses == 2
    assert abs(j[11] - 1.5e-3) < 2e-5 and abs(j[12] - 0.5e-3) < 2e-5
    assert np.all(np.abs(j[13:]) < 1e-5) and np.all(np.abs(j[:11]) < 1e-5)
    s = pacer.summary()
    assert s["ticks"] == 20 and s["deadline_misses"] == 2


def test_a_sched_fifo_loop_with_a_long_tick_still_sleeps_every_period(monkeypatch):
    """Work of 0.8 ms a 1 ms tick: a SCHED_FIFO pacer (default spin) sleeps ≥ 0.1 ms of every period,
    so the loop never fills its core (the kernel's real-time throttling would stop it for 50 ms); the
    normal-policy default (spin 0.3 ms) would not sleep at all at that work."""
    import os

    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: None)  # no CAP_SYS_NICE needed: the policy is not the test
    for priority, least_sleep in ((50, 1e-4), (None, 0.0)):
        clock = _Clock()
        slept = []
        pacer = Pacer(1e-3, clock=clock, sleep=lambda d: (slept.append(d), clock.sleep(d)), priority=priority)
        pacer.start()
        for _ in range(50):
            pacer.wait()
            clock.now += 0.8e-3
            pacer.done()
        pacer.stop()
        assert pacer.misses == 0
        per_tick = sum(slept) / 49  # (tick 0 starts at once)
        assert per_tick >= least_sleep and (priority is not None or per_tick == 0.0)


def test_a_paced_run_logs_jitter_work_and_device_to_torque_latency():
    """0.3 s paced at 1 kHz with a sender thread at 100 Hz: every tick's jitter and work are logged,
    and each accepted message gets one device-to-torque latency (≥ 0) at the first tick that used it."""
    robot = load_robot("talos_upper")
    world = World(robot)
    hand = world.gripper_placement("right").translation.copy()
    stop = threading.Event()
    with UDPOperator(port=0, hands=("right",), max_age=1.0) as op:

        def send():
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            seq = 0
            while not stop.is_set():
                msg = {"t": time.monotonic(), "seq": seq, "hands": {"right": {"position": hand.tolist()}}}
                sock.sendto(json.dumps(msg).encode(), ("127.0.0.1", op.port))
                seq += 1
                time.sleep(0.01)
            sock.close()

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        try:
            log = run(world, GravityCompensation(robot), op, 0.3, realtime=True)
        finally:
            stop.set()
            sender.join(1.0)
    n = len(log["t"])
    assert n == 300
    for key in ("tick_jitter", "tick_work", "device_latency"):
        assert log[key].shape == (n,)
    assert np.all(log["tick_work"] > 0)
    lat = log["device_latency"][np.isfinite(log["device_latency"])]
    assert lat.size >= 5 and np.all(lat >= 0)
    rt = log.header["realtime"]
    assert rt["ticks"] == n and rt["device_latency_ms"]["messages"] == lat.size


def test_a_paced_run_ended_by_a_stop_keeps_every_array_one_per_tick():
    """A live run ended by ``stop`` (the console's reset / quit) or by Ctrl-C breaks out of the tick
    before its world step: the paced arrays still have one entry per logged tick (this made the
    console's new-scene reset fail with a Log shape error)."""
    robot = load_robot("talos_upper")
    world = World(robot)
    log = run(world, GravityCompensation(robot), None, 1.0, realtime=True, stop=lambda obs: "reset" if obs.t >= 0.05 else None)
    n = len(log["t"])
    assert 45 <= n <= 55 and log.header["stop_reason"] == "reset"
    for key in ("tick_jitter", "tick_work", "device_latency"):
        assert log[key].shape == (n,)
    assert np.all(log["tick_work"] > 0) and log.header["realtime"]["ticks"] == n


class _Node:
    """A cyclic pair's half, counted while alive (the garbage a controller leaves in every tick)."""

    alive = 0

    def __init__(self) -> None:
        _Node.alive += 1
        self.other = None

    def __del__(self) -> None:
        _Node.alive -= 1


def test_a_paced_loop_runs_no_collection_inside_a_tick_and_no_full_one_yet_frees_its_cycles():
    """Inside a paced run (teleassist.sim.realtime.LoopCollector) CPython's automatic collector never
    starts inside a tick's work although every tick leaves 40 cyclic pairs (a young collection would
    be due every ~9 ticks), no full collection runs in the loop, and the young ones in the slack keep
    the garbage bounded: at the last tick fewer than 100 ticks' worth are alive (4 000 nodes of the
    40 000 made). The collector is given back after the run (enabled, nothing frozen)."""
    import gc

    robot = load_robot("talos_upper")
    world = World(robot)
    gravity = GravityCompensation(robot)
    state = {"in_step": False, "looping": False}
    starts = {"in_step": 0, "full_in_loop": 0, "all": 0}
    alive_at_end = []

    class Littering:
        def step(self, t, obs, cmd):
            state["in_step"] = state["looping"] = True
            try:
                for _ in range(40):
                    a, b = _Node(), _Node()
                    a.other, b.other = b, a
                return gravity.step(t, obs, cmd)
            finally:
                state["in_step"] = False

    def on_gc(phase, info):
        if phase == "start" and state["looping"]:
            starts["all"] += 1
            starts["in_step"] += state["in_step"]
            starts["full_in_loop"] += info["generation"] == 2

    def on_tick(k, obs, out):
        if k == 499:
            alive_at_end.append(_Node.alive)
            state["looping"] = False

    assert gc.isenabled()
    gc.callbacks.append(on_gc)
    try:
        log = run(world, Littering(), None, 0.5, realtime=True, on_tick=on_tick)
    finally:
        gc.callbacks.remove(on_gc)
    assert len(log["t"]) == 500
    assert starts["in_step"] == 0 and starts["full_in_loop"] == 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    c = log.header["realtime"]["collector"]
    assert c["frozen"] > 0
    if c["postponed"] == 0:  # every due collection found its slack: < 100 ticks' worth of garbage alive
        assert starts["all"] >= 10 and c["young_runs"] + c["middle_runs"] >= 10
        assert alive_at_end[0] < 4000
    else:  # a loaded machine left ticks without slack (seen: 8240 alive): the collections wait, at most
        # until the young count reaches LoopCollector's force x threshold, when they run anyway
        assert starts["all"] >= 2 and c["young_runs"] + c["middle_runs"] >= 2
        assert alive_at_end[0] < 1.1 * LoopCollector().force * gc.get_threshold()[0]


def test_a_paced_run_that_spills_writes_the_log_in_a_writer_thread_and_gives_the_same_arrays(tmp_path, monkeypatch, late_internal):
    """A paced run longer than the recorder's chunk hands each full buffer to a writer thread (the
    loop's thread writes no file) and gives the same arrays as the unpaced run, an internal that
    appears after the first hand-off included (NaN before it)."""
    import importlib

    run_module = importlib.import_module("teleassist.sim.run")
    robot = load_robot("talos_upper")
    writers = []
    append = run_module._Recorder._append

    def spy(self, key, rows):
        writers.append(threading.current_thread() is threading.main_thread())
        return append(self, key, rows)

    monkeypatch.setattr(run_module._Recorder, "_append", spy)
    monkeypatch.setattr(run_module._Recorder, "CHUNK", 64)  # paced: two buffers of 32 ticks

    Late = late_internal(robot)

    unpaced = run(World(robot), Late(), None, 0.25, seed=0, spill_dir=str(tmp_path))
    assert writers and all(writers)  # unpaced: the spills write in the loop's own thread, through the same _append
    writers.clear()
    paced = run(World(robot), Late(), None, 0.25, seed=0, spill_dir=str(tmp_path), realtime=True)
    assert len(paced) == 250 and paced.header["realtime"]["log_handoffs"] == 8  # 7 full buffers, the rest at the end
    assert writers and not any(writers)  # every file write in the writer thread
    for key in unpaced.keys():
        assert np.array_equal(paced[key], unpaced[key], equal_nan=True), key
    assert np.all(np.isnan(paced["late"][:150])) and isinstance(paced["q"].base, np.memmap)
    assert list(tmp_path.iterdir()) == []
