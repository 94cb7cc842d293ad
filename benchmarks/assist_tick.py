"""The assistant's control tick: wall time of one ``Assistant.step`` (1 kHz loop) in closed-loop trials.

Runs seeded trials (valve_turn, shared mode, scripted operator, headless simulator; seeds 0, 1, …
until ``--seconds`` of ticks) per robot and planner worker, and times every ``Assistant.step`` call.
Workers (:mod:`teleassist.assistant.worker`): ``sync`` = the plan made inside the tick that asks
for it (the in-run baseline: what the simulator does by default), ``thread`` and ``process`` = the
planner off the tick. Baseline in the same run: the QP layer's own ``step`` inside those ticks. The
first tick (the first plan, from scratch) is left out. Each table twice: quiet, then with the second
core kept busy by a spinning child process. A tick has 1 ms at 1 kHz. The "CPU" columns are
the tick's thread CPU time (``time.thread_time``): what the tick itself costs, without the time the
scheduler gave the core to other processes (on a loaded machine the wall times are mostly that).
"Plan install ticks" are those that take a finished plan from a worker (not the ones that ask for
it). The last two columns count CPython's cyclic-collector runs (:data:`gc.callbacks`) inside the
timed ticks and between them (``Assistant.collector`` keeps them out of the tick;
``--collector-in-ticks`` turns that off: the baseline).

    python3 benchmarks/assist_tick.py [--robots talos_upper,talos] [--workers sync,process] [--seconds 20]
    python3 benchmarks/assist_tick.py --first-ticks     # the first 100 ticks of fresh processes
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _load import busy_core, load_line  # noqa: E402

from teleassist.assistant import Assistant  # noqa: E402
from teleassist.robot import load_robot  # noqa: E402
from teleassist.scenarios import load_task  # noqa: E402
from teleassist.scenarios.runner import fit_model, run_trial  # noqa: E402


def measure(robot, model, task: str, worker: str, seconds: float, max_trial: float | None = None, collector: bool = True) -> dict:
    ticks, cpu, qp_times, asked, installed = [], [], [], [], []
    gc_in, gc_out = [], []  # the cyclic collector's runs [s] inside a tick / outside (gc.callbacks)
    inside, gc_start = [False], [0.0]
    orig_step, orig_replan, orig_request, orig_install = Assistant.step, Assistant.replan, Assistant._request_plan, Assistant._install

    def step(self, *a, **k):
        if not collector and hasattr(self, "collector"):
            self.collector.enabled = False
        inside[0] = True
        c0, t0 = time.thread_time(), time.perf_counter()
        out = orig_step(self, *a, **k)
        t1, c1 = time.perf_counter(), time.thread_time()
        inside[0] = False
        ticks.append(t1 - t0)
        cpu.append(c1 - c0)
        qp_times.append(out.qp.timings.get("total", np.nan) if out.qp is not None else np.nan)
        return out

    def replan(self, *a, **k):
        asked.append(len(ticks))
        return orig_replan(self, *a, **k)

    def request(self, *a, **k):
        asked.append(len(ticks))
        return orig_request(self, *a, **k)

    def install(self, *a, **k):
        installed.append(len(ticks))
        return orig_install(self, *a, **k)

    def on_gc(phase, info):
        if phase == "start":
            gc_start[0] = time.perf_counter()
        else:
            (gc_in if inside[0] else gc_out).append((info["generation"], time.perf_counter() - gc_start[0]))

    Assistant.step, Assistant.replan, Assistant._request_plan, Assistant._install = step, replan, request, install
    gc.callbacks.append(on_gc)
    starts = []
    try:
        seed = 0
        while len(ticks) < seconds * 1000:
            starts.append(len(ticks))
            run_trial(task, "shared", seed, robot=robot, model=model, planner_worker=worker, duration=max_trial)
            seed += 1
    finally:
        Assistant.step, Assistant.replan, Assistant._request_plan, Assistant._install = orig_step, orig_replan, orig_request, orig_install
        gc.callbacks.remove(on_gc)
    keep = np.ones(len(ticks), bool)
    keep[starts] = False  # each trial's first tick: its first plan from scratch
    is_ask = np.zeros(len(ticks), bool)
    is_ask[[i for i in asked if i < len(ticks)]] = True
    is_install = np.zeros(len(ticks), bool)
    is_install[[i for i in installed if i < len(ticks)]] = True
    return {"t": 1e6 * np.array(ticks)[keep], "cpu": 1e6 * np.array(cpu)[keep], "qp": 1e6 * np.array(qp_times)[keep],
            "ask": is_ask[keep], "install": is_install[keep], "trials": len(starts),
            "gc_in": [(g, 1e6 * d) for g, d in gc_in], "gc_out": [(g, 1e6 * d) for g, d in gc_out]}


def _gc_cell(events) -> str:
    """'n (generation 0 / 1 / 2), longest [µs]' of the collector's runs."""
    if not events:
        return "0"
    n = [sum(1 for g, _ in events if g == gen) for gen in (0, 1, 2)]
    return f"{len(events)} ({n[0]} / {n[1]} / {n[2]}), {max(d for _, d in events):.0f}"


def table(robots, models, task, workers, seconds, quick, collector=True):
    print("| robot | worker | ticks | median | p99 | max | replan ticks: median | other ticks: median | other: p99 | "
          "plan install ticks: median | install: p99 | QP step inside (median) | ticks over 1 ms | thread CPU: median | "
          "CPU p99 | CPU other: p99 | CPU over 1 ms | collector runs in ticks (gen 0 / 1 / 2), longest µs | outside ticks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in robots:
        for worker in workers:
            r = measure(robots[name], models, task, worker, seconds, 3.0 if quick else None, collector)
            t, ask, c, ins = r["t"], r["ask"], r["cpu"], r["install"]
            other = t[~ask]
            # (sync: the install is the replan tick itself; a worker's arrives at a later tick)
            t_ins = t[ins & ~ask] if worker != "sync" else t[ins]
            ins_med = f"{np.median(t_ins):.0f}" if t_ins.size else "–"
            ins_p99 = f"{np.percentile(t_ins, 99):.0f}" if t_ins.size else "–"
            print(f"| {name} | {worker} | {len(t)} | {np.median(t):.0f} | {np.percentile(t, 99):.0f} | {t.max():.0f} | "
                  f"{np.median(t[ask]):.0f} | {np.median(other):.0f} | {np.percentile(other, 99):.0f} | {ins_med} | {ins_p99} | "
                  f"{np.nanmedian(r['qp']):.0f} | {int(np.sum(t > 1000.0))} ({100.0 * np.mean(t > 1000.0):.2f} %) | "
                  f"{np.median(c):.0f} | {np.percentile(c, 99):.0f} | {np.percentile(c[~ask], 99):.0f} | "
                  f"{int(np.sum(c > 1000.0))} ({100.0 * np.mean(c > 1000.0):.2f} %) | {_gc_cell(r['gc_in'])} | {_gc_cell(r['gc_out'])} |", flush=True)


def first_ticks_child(robot_name: str, warm_up: bool) -> None:
    """In a fresh process: the wall time of the first ticks of a trial [µs] as JSON on stdout."""
    robot = load_robot(robot_name)
    model = fit_model(load_task("valve_turn"))  # (not timed)
    ticks = []
    orig = Assistant.step
    orig_init = Assistant.__init__

    def init(self, *a, **k):
        k["warm_up"] = warm_up
        c0 = time.perf_counter()
        orig_init(self, *a, **k)
        ticks.append(-(time.perf_counter() - c0))  # construction time, negative marker

    def step(self, *a, **k):
        t0 = time.perf_counter()
        out = orig(self, *a, **k)
        ticks.append(time.perf_counter() - t0)
        return out

    Assistant.step, Assistant.__init__ = step, init
    run_trial("valve_turn", "shared", 0, robot=robot, model=model, duration=1.0)
    print(json.dumps([1e6 * x for x in ticks]))


def first_ticks(robots) -> None:
    print("First ticks of a fresh process (valve_turn shared seed 0; numba caches warm on disk; µs):\n")
    print("| robot | warm-up at construction | construction [ms] | tick 0 (first plan) | ticks 1-99: median | max | "
          "ticks 100-999: median | max of ticks 1-99 / median of 100-999 |")
    print("|---|---|---|---|---|---|---|---|")
    for name in robots:
        for warm in (False, True):
            out = subprocess.run([sys.executable, __file__, "--child", name, str(int(warm))], capture_output=True, text=True, check=True)
            v = np.array(json.loads(out.stdout.strip().splitlines()[-1]))
            construction, t = -v[0], v[1:]
            print(f"| {name} | {'yes' if warm else 'no'} | {construction / 1e3:.0f} | {t[0]:.0f} | {np.median(t[1:100]):.0f} | "
                  f"{t[1:100].max():.0f} | {np.median(t[100:1000]):.0f} | {t[1:100].max() / np.median(t[100:1000]):.1f} |", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Assistant.step wall time per tick in closed-loop trials")
    ap.add_argument("--robots", default="talos_upper,talos")
    ap.add_argument("--workers", default="sync,thread,process")
    ap.add_argument("--task", default="valve_turn")
    ap.add_argument("--seconds", type=float, default=20.0, help="ticks per row [s of control]")
    ap.add_argument("--quick", action="store_true", help="3 s per row, quiet only")
    ap.add_argument("--no-busy", action="store_true", help="skip the table with the second core busy")
    ap.add_argument("--first-ticks", action="store_true")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N",
                    help="run the ticks under SCHED_FIFO priority N (a planner process started meanwhile keeps the normal policy)")
    ap.add_argument("--collector-in-ticks", action="store_true",
                    help="let CPython's cyclic collector run inside the ticks (Assistant.collector disabled: the baseline)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        first_ticks_child(args.child[0], bool(int(args.child[1])))
        return
    names = args.robots.split(",")
    if args.first_ticks:
        print(load_line("quiet"))
        first_ticks(names)
        return
    robots = {n: load_robot(n) for n in names}
    model = fit_model(load_task(args.task))
    seconds = 3.0 if args.quick else args.seconds
    workers = args.workers.split(",")
    if args.rt_priority:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(args.rt_priority))
    sched = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "the normal scheduler"
    print(f"{args.task}, shared mode, seeds 0, 1, … until {seconds:g} s of ticks per row, {sched}; µs per Assistant.step\n")
    for busy in (False,) if (args.quick or args.no_busy) else (False, True):
        with busy_core(busy):
            print(load_line("second core busy (a spinning process)" if busy else "quiet") + "\n")
            table(robots, model, args.task, workers, seconds, args.quick, not args.collector_in_ticks)
            print()


if __name__ == "__main__":
    main()
