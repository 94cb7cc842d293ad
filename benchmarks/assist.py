"""Evaluation of the assistant: N seeded trials per (scenario × mode × condition), markdown table.

    python3 benchmarks/assist.py [--seeds 20] [--tasks valve_turn,bimanual_reach] [--jobs 2]
                                 [--planner sync|thread|process] [--planner-latency 0.003]

Rows: success rate, median completion time [s], median final error (valve: degrees from the
target angle of the valve's own joint; box: metres short of the required lift), median peak
interaction force at the wrists [N], median operator effort ∫‖Λ u_op‖ dt [m/s] (the operator's
share of the executed hand acceleration), the largest |τ|/τ_max over all trials, and QP fallbacks.
Autonomous mode has no operator, so the operator conditions are not repeated for it.
Conditions come from each task file's [conditions] table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

OPERATOR_CONDITIONS = ("noisy_delayed", "dropout", "other_intent")


def _one(job):
    task_name, mode, cond, seed, robot_name, worker, latency = job
    from teleassist.robot import load_robot
    from teleassist.scenarios.runner import run_trial

    robot = load_robot(robot_name) if robot_name else None
    m = run_trial(task_name, mode, seed, cond, robot=robot, planner_worker=worker, planner_latency=latency).metrics
    return task_name, mode, cond, seed, m


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--tasks", default="valve_turn,bimanual_reach")
    p.add_argument("--modes", default="teleop,autonomous,shared")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--out", help="also write the table to this file")
    p.add_argument("--quick", action="store_true", help="2 seeds, nominal only (a smoke run)")
    p.add_argument("--robot", default=None, help="robot for every task (default: each task's own), e.g. talos")
    p.add_argument("--conditions", default=None, help="comma-separated subset of the tasks' conditions")
    p.add_argument("--planner", default="sync", choices=["sync", "thread", "process"],
                   help="the assistant's planner worker (default sync: the plan used in the tick that asks for it)")
    p.add_argument("--planner-latency", type=float, default=0.0, help="with --planner sync: hand-over latency [s]")
    args = p.parse_args(argv)

    from teleassist.scenarios import load_task
    from teleassist.scenarios.runner import _aggregate, format_table

    seeds = range(2 if args.quick else args.seeds)
    jobs = []
    for name in args.tasks.split(","):
        task = load_task(name)
        conds = ["nominal"] if args.quick else list(task.conditions)
        if args.conditions:
            conds = [c for c in conds if c in args.conditions.split(",")]
        for cond in conds:
            for mode in args.modes.split(","):
                if mode == "autonomous" and cond in OPERATOR_CONDITIONS:
                    continue
                jobs += [(name, mode, cond, s, args.robot, args.planner, args.planner_latency) for s in seeds]
    t0 = time.perf_counter()
    results: dict[tuple, list] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for k, (task_name, mode, cond, seed, m) in enumerate(pool.map(_one, jobs, chunksize=1)):
            results.setdefault((task_name, cond, mode), []).append(m)
            print(f"[{k + 1}/{len(jobs)}] {task_name} {cond} {mode} seed {seed}: "
                  f"{'ok' if m['success'] else m['reason']}", file=sys.stderr, flush=True)
    label = f" ({args.robot})" if args.robot else ""
    rows = [_aggregate(t + label, mode, c, ms) for (t, c, mode), ms in results.items()]
    table = format_table(rows)
    print(table)
    print(f"\n{len(jobs)} trials in {time.perf_counter() - t0:.0f} s with {args.jobs} processes; planner {args.planner}"
          + (f" at {1e3 * args.planner_latency:g} ms" if args.planner == "sync" else ""))
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
