"""The assistant's control tick: wall time of one ``Assistant.step`` (1 kHz loop) in closed-loop trials.

Runs seeded trials (valve_turn, shared mode, scripted operator, headless simulator; seeds 0, 1, …
until ``--seconds`` of ticks) per robot and planner worker, and times every ``Assistant.step`` call.
Workers (:mod:`teleassist.assistant.worker`): ``sync`` = the plan made inside the tick that asks
for it (the in-run baseline: what the simulator does by default), ``thread`` and ``process`` = the
planner off the tick. Baseline in the same run: the QP layer's own ``step`` inside those ticks. The
first tick (the first plan, from scratch) is left out. Each table twice: quiet, then with the second
core kept busy by a spinning child process. A tick has 1 ms at 1 kHz. The last three columns are
the tick's thread CPU time (``time.thread_time``): what the tick itself costs, without the time the
scheduler gave the core to other processes (on a loaded machine the wall times are mostly that).

    python3 benchmarks/assist_tick.py [--robots talos_upper,talos] [--workers sync,process] [--seconds 20]
    python3 benchmarks/assist_tick.py --first-ticks     # the first 100 ticks of fresh processes
"""

from __future__ import annotations

import argparse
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


def measure(robot, model, task: str, worker: str, seconds: float, max_trial: float | None = None) -> dict:
    ticks, cpu, qp_times, asked = [], [], [], []
    orig_step, orig_replan, orig_request = Assistant.step, Assistant.replan, Assistant._request_plan

    def step(self, *a, **k):
        c0, t0 = time.thread_time(), time.perf_counter()
        out = orig_step(self, *a, **k)
        ticks.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        qp_times.append(out.qp.timings.get("total", np.nan) if out.qp is not None else np.nan)
        return out

    def replan(self, *a, **k):
        asked.append(len(ticks))
        return orig_replan(self, *a, **k)

    def request(self, *a, **k):
        asked.append(len(ticks))
        return orig_request(self, *a, **k)

    Assistant.step, Assistant.replan, Assistant._request_plan = step, replan, request
    starts = []
    try:
        seed = 0
        while len(ticks) < seconds * 1000:
            starts.append(len(ticks))
            run_trial(task, "shared", seed, robot=robot, model=model, planner_worker=worker, duration=max_trial)
            seed += 1
    finally:
        Assistant.step, Assistant.replan, Assistant._request_plan = orig_step, orig_replan, orig_request
    keep = np.ones(len(ticks), bool)
    keep[starts] = False  # each trial's first tick: its first plan from scratch
    is_ask = np.zeros(len(ticks), bool)
    is_ask[[i for i in asked if i < len(ticks)]] = True
    return {"t": 1e6 * np.array(ticks)[keep], "cpu": 1e6 * np.array(cpu)[keep], "qp": 1e6 * np.array(qp_times)[keep],
            "ask": is_ask[keep], "trials": len(starts)}


def table(robots, models, task, workers, seconds, quick):
    print("| robot | worker | ticks | median | p99 | max | replan ticks: median | other ticks: median | other: p99 | "
          "QP step inside (median) | ticks over 1 ms | thread CPU: median | CPU p99 | CPU other: p99 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in robots:
        for worker in workers:
            r = measure(robots[name], models, task, worker, seconds, 3.0 if quick else None)
            t, ask, c = r["t"], r["ask"], r["cpu"]
            other = t[~ask]
            print(f"| {name} | {worker} | {len(t)} | {np.median(t):.0f} | {np.percentile(t, 99):.0f} | {t.max():.0f} | "
                  f"{np.median(t[ask]):.0f} | {np.median(other):.0f} | {np.percentile(other, 99):.0f} | "
                  f"{np.nanmedian(r['qp']):.0f} | {int(np.sum(t > 1000.0))} ({100.0 * np.mean(t > 1000.0):.2f} %) | "
                  f"{np.median(c):.0f} | {np.percentile(c, 99):.0f} | {np.percentile(c[~ask], 99):.0f} |", flush=True)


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
            table(robots, model, args.task, workers, seconds, args.quick)
            print()


if __name__ == "__main__":
    main()
