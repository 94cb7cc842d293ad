"""Evaluation of the assistant: N seeded trials per (scenario × mode × condition), markdown table.

    python3 benchmarks/assist.py [--seeds 20] [--tasks valve_turn,bimanual_reach] [--jobs 2]

Two tables: the reacting operator (a simulated person in closed loop; also passive and absent) and
the scripted one (open loop: what a recorded script does); each condition of a task file's
[conditions] names its operator kind. Rows: success rate with its Wilson 95 % interval, median
completion time [s], median final error (valve: degrees from the target angle of the valve's own
joint; box: metres short of the required lift), the operator's workload (median device path [m],
engaged time [s], submovements counted from the device signal), median authority share ∫‖Λ u_op‖ dt
[m/s] (the operator's share of the executed hand acceleration), median peak interaction force at the
wrists [N], the largest |τ|/τ_max over all trials, and QP fallbacks. Autonomous mode has no
operator, so it runs only in the conditions that change the scene (and nominal).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor


def _one(job):
    task_name, mode, cond, seed, robot_name = job
    from teleassist.robot import load_robot
    from teleassist.scenarios.runner import run_trial

    robot = load_robot(robot_name) if robot_name else None
    m = run_trial(task_name, mode, seed, cond, robot=robot).metrics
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
    args = p.parse_args(argv)

    from teleassist.scenarios import load_task
    from teleassist.scenarios.runner import _aggregate, format_table, runs_autonomous, split_rows

    seeds = range(2 if args.quick else args.seeds)
    jobs = []
    for name in args.tasks.split(","):
        task = load_task(name)
        conds = ["nominal"] if args.quick else list(task.conditions)
        if args.conditions:
            conds = [c for c in conds if c in args.conditions.split(",")]
        for cond in conds:
            for mode in args.modes.split(","):
                if mode == "autonomous" and not runs_autonomous(task, cond):
                    continue
                jobs += [(name, mode, cond, s, args.robot) for s in seeds]
    t0 = time.perf_counter()
    results: dict[tuple, list] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for k, (task_name, mode, cond, seed, m) in enumerate(pool.map(_one, jobs, chunksize=1)):
            results.setdefault((task_name, cond, mode), []).append(m)
            print(f"[{k + 1}/{len(jobs)}] {task_name} {cond} {mode} seed {seed}: "
                  f"{'ok' if m['success'] else m['reason']}", file=sys.stderr, flush=True)
    label = f" ({args.robot})" if args.robot else ""
    rows = [_aggregate(t + label, mode, c, ms) for (t, c, mode), ms in results.items()]
    order = {(j[0], j[2], j[1]): k for k, j in enumerate(jobs)}
    rows.sort(key=lambda r: order.get((r["task"].removesuffix(label), r["condition"], r["mode"]), 0))
    reacting, scripted = split_rows(rows)
    table = "Reacting operator (simulated person in closed loop), passive and absent:\n\n" + format_table(reacting)
    if scripted:
        table += "\n\nScripted operator (open loop):\n\n" + format_table(scripted)
    print(table)
    print(f"\n{len(jobs)} trials in {time.perf_counter() - t0:.0f} s with {args.jobs} processes")
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
