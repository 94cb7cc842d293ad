"""Evaluation of the assistant: N seeded trials per (scenario × mode × condition), markdown table.

    python3 benchmarks/assist.py [--seeds 20] [--tasks valve_turn,bimanual_reach] [--jobs 2 | --cluster local:2]
                                 [--results DIR] [--plain-seeds]

The trials run on the evaluation engine (teleassist.scenarios.evaluation): in this process, a local
process pool (``--jobs N``) or Dask (``--cluster local:N``, ``--scheduler tcp://HOST:PORT``); with
``--results DIR`` they are kept as a dataset there (resumable: a rerun skips what is done).
Seeds are spawned from ``--root-seed`` by each trial's identity; ``--plain-seeds`` uses the
replicate index (0..N-1) as the seed, as the tables measured before the engine did.

Two tables: the reacting operator (a simulated person in closed loop; also passive and absent) and
the scripted one (open loop: what a recorded script does); each condition of a task file's
[conditions] names its operator kind. Rows: success rate with its Wilson 95 % interval, median
completion time [s], median final error (valve: degrees from the target angle of the valve's own
joint; box: metres short of the required lift), the operator's workload (median device path [m],
engaged time [s], submovements counted from the device signal), median authority share ∫‖Λ u_op‖ dt
[m/s] (the operator's share of the executed hand acceleration), median peak interaction force at the
wrists [N], the largest |τ|/τ_max over all trials, QP fallbacks, the median disagreement time [s],
the fraction of trials where the yielding test fired, and the median override latency [s]. Autonomous mode has no
operator, so it runs only in the conditions that change the scene (and nominal).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--tasks", default="valve_turn,bimanual_reach")
    p.add_argument("--modes", default="teleop,autonomous,shared")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="local process pool (1: in this process)")
    p.add_argument("--cluster", help="local:N: a Dask LocalCluster")
    p.add_argument("--scheduler", help="tcp://HOST:PORT: an existing Dask cluster")
    p.add_argument("--dask-trials", choices=("child", "thread"), default="child", help="a Dask worker runs a trial in its child process or its thread")
    p.add_argument("--results", help="keep the trials as a dataset in this directory (resumable)")
    p.add_argument("--root-seed", type=int, default=0)
    p.add_argument("--plain-seeds", action="store_true", help="seed = replicate index")
    p.add_argument("--out", help="also write the table to this file")
    p.add_argument("--quick", action="store_true", help="2 seeds, nominal only (a smoke run)")
    p.add_argument("--robot", default=None, help="robot for every task (default: each task's own), e.g. talos")
    p.add_argument("--conditions", default=None, help="comma-separated subset of the tasks' conditions")
    args = p.parse_args(argv)

    from teleassist.scenarios import load_task
    from teleassist.scenarios.evaluation import Sweep, evaluation_rows, run_trials
    from teleassist.scenarios.runner import format_table, split_rows

    specs = []
    for name in args.tasks.split(","):
        conds = ["nominal"] if args.quick else list(load_task(name).conditions)
        if args.conditions:
            conds = [c for c in conds if c in args.conditions.split(",")]
        sweep = Sweep(
            name, modes=args.modes.split(","), conditions=conds, seeds=2 if args.quick else args.seeds, robot=args.robot,
            root_seed=args.root_seed, plain_seeds=args.plain_seeds, log_every=10 if args.results else 0,
        )  # fmt: skip
        specs += sweep.trials()
    if args.cluster or args.scheduler:
        executor, workers = "dask", args.cluster or args.scheduler
    else:
        executor, workers = ("inprocess" if args.jobs <= 1 else f"process:{args.jobs}"), f"{args.jobs} processes"
    t0 = time.perf_counter()
    result = run_trials(specs, out=args.results, executor=executor, cluster=args.cluster, scheduler=args.scheduler, progress=True,
                         dask_trials=args.dask_trials)
    label = f" ({args.robot})" if args.robot else ""
    reacting, scripted = split_rows(evaluation_rows(result.records, label))
    parts = []
    if reacting:
        parts.append("Reacting operator (simulated person in closed loop), passive and absent:\n\n" + format_table(reacting))
    if scripted:
        parts.append("Scripted operator (open loop):\n\n" + format_table(scripted))
    table = "\n\n".join(parts)
    print(table)
    print(f"\n{len(specs)} trials ({result.ran} run, {result.skipped} from {args.results}) in {time.perf_counter() - t0:.0f} s on {workers}")
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
    return 1 if result.errors else 0


if __name__ == "__main__":
    sys.exit(main())
