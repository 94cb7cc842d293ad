"""The assistant's control tick: wall time of one ``Assistant.step`` (1 kHz loop) in a closed-loop trial.

Runs one seeded trial per robot (valve_turn, shared mode, scripted operator, headless simulator) and
times every ``Assistant.step`` call: the ticks that replan (every ``replan_every`` ticks: the MPC over
the receding horizon, synchronous in this implementation) and the others (operator fusion, impedance,
gripper logic, the QP layer). Baseline in the same run: the QP layer's own ``step`` inside those ticks.
Medians and percentiles over all ticks of the trial (the first, which compiles and plans from
scratch, is left out). A tick has 1 ms at 1 kHz.

    python3 benchmarks/assist_tick.py [--robots talos_upper,talos] [--task valve_turn] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from teleassist.assistant import Assistant
from teleassist.robot import load_robot
from teleassist.scenarios.runner import run_trial


def measure(robot_name: str, task: str, seed: int, duration: float | None) -> dict:
    robot = load_robot(robot_name)
    ticks, qp_times, replanned = [], [], []
    orig_step, orig_replan = Assistant.step, Assistant.replan

    def step(self, *a, **k):
        t0 = time.perf_counter()
        out = orig_step(self, *a, **k)
        ticks.append(time.perf_counter() - t0)
        qp_times.append(out.qp.timings.get("total", np.nan) if out.qp is not None else np.nan)
        return out

    def replan(self, *a, **k):
        replanned.append(len(ticks))  # the index of the tick being run
        return orig_replan(self, *a, **k)

    Assistant.step, Assistant.replan = step, replan
    try:
        run_trial(task, "shared", seed, robot=robot, duration=duration)
    finally:
        Assistant.step, Assistant.replan = orig_step, orig_replan
    t = 1e6 * np.array(ticks[1:])
    q = 1e6 * np.array(qp_times[1:])
    is_replan = np.zeros(len(ticks), bool)
    is_replan[[i for i in replanned if i < len(ticks)]] = True
    is_replan = is_replan[1:]
    return {"t": t, "qp": q, "replan": is_replan}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Assistant.step wall time per tick in a closed-loop trial")
    ap.add_argument("--robots", default="talos_upper,talos")
    ap.add_argument("--task", default="valve_turn")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="3 s of the trial only")
    args = ap.parse_args(argv)
    print(f"{args.task}, shared mode, seed {args.seed}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; µs per tick\n")
    print("| robot | ticks | median | p90 | p99 | replan ticks: median | other ticks: median | other ticks: p99 | "
          "QP step inside (median) | other ticks / QP step | ticks over 1 ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.robots.split(","):
        r = measure(name, args.task, args.seed, 3.0 if args.quick else None)
        t, rp = r["t"], r["replan"]
        other = t[~rp]
        print(f"| {name} | {len(t)} | {np.median(t):.0f} | {np.percentile(t, 90):.0f} | {np.percentile(t, 99):.0f} | "
              f"{np.median(t[rp]):.0f} | {np.median(other):.0f} | {np.percentile(other, 99):.0f} | "
              f"{np.nanmedian(r['qp']):.0f} | {np.median(other) / np.nanmedian(r['qp']):.1f} | {100.0 * np.mean(t > 1000.0):.1f} % |")


if __name__ == "__main__":
    main()
