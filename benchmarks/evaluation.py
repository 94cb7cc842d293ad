"""The evaluation engine's executors: throughput of 1 and 2 Dask workers, Dask's overhead per trial.

    python3 benchmarks/evaluation.py [--trials 40] [--duration 3] [--quick]

The same sweep (valve_turn, teleop and shared, ``--trials`` closed-loop trials of ``--duration``
simulated seconds) runs in this process, on a 1-worker and on a 2-worker Dask ``LocalCluster``,
in the same run. Per row: the makespan (first submission to last result, the cluster's start and
its workers' imports excluded and shown apart), the trials' own time (``wall_time`` measured inside
the trial, plus the per-process set-up: task, robot, model fit), throughput, the overhead per trial
= (makespan × workers − the trials' own worker time) / trials, i.e. the worker-seconds a trial
costs beyond itself (scheduling, serialization, the result's trip, the dataset's writes, the
tail where a worker waits for the last trial), and the speed-up of throughput against 1 worker.
Also: whether every metric is identical across the three (it must be). The machine's load
average is printed before and after: the machine is shared, the numbers move with it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time


def _row(name, workers, n, startup, makespan, trial_time, setup_time):
    thr = n / makespan
    over = (makespan * workers - trial_time - setup_time) / n
    return dict(name=name, workers=workers, n=n, startup=startup, makespan=makespan, trial=trial_time / n, setup=setup_time, thr=thr, over=over)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per trial")
    p.add_argument("--quick", action="store_true", help="8 trials of 1 s (a smoke run)")
    args = p.parse_args(argv)
    if args.quick:
        args.trials, args.duration = 8, 1.0

    import pandas  # noqa: F401  (imported once before timing: the dataset's writer and reader)
    import pyarrow.parquet  # noqa: F401

    from teleassist.scenarios.evaluation import Sweep, make_executor, run_trials

    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    specs = Sweep("valve_turn", modes=["teleop", "shared"], seeds=args.trials // 2, duration=args.duration, log_every=0).trials()
    rows, results = [], {}
    configs = [("in-process", "inprocess", None, 1), ("Dask LocalCluster", "dask", "local:1", 1), ("Dask LocalCluster", "dask", "local:2", 2)]
    for name, kind, cluster, workers in configs:
        t0 = time.perf_counter()
        ex = make_executor(kind, cluster=cluster)
        if kind == "inprocess":  # the same warm-up the Dask workers get
            from teleassist.scenarios import runner  # noqa: F401
        startup = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as out:
            t1 = time.perf_counter()
            res = run_trials(specs, out=out, executor=ex)
            makespan = time.perf_counter() - t1
        ex.close()
        assert not res.errors, res.errors
        recs = res.records
        rows.append(_row(f"{name}" + (f" ({cluster})" if cluster else ""), workers, len(recs), startup, makespan,
                         sum(r["wall_time"] for r in recs), sum(r["setup_time"] for r in recs)))  # fmt: skip
        results[rows[-1]["name"]] = {r["trial_id"]: r for r in recs}
        print(f"  {rows[-1]['name']}: {makespan:.1f} s, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)

    volatile = {"worker", "finished_at", "wall_time", "setup_time", "log"}

    def same(a, b):
        return all((a[k] == b[k]) or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k])) for k in a if k not in volatile)

    ref = next(iter(results.values()))
    identical = all(same(ref[k], other[k]) for other in results.values() for k in ref)
    one = next(r for r in rows if r["name"].endswith("(local:1)"))
    inproc = rows[0]
    print(f"\nvalve_turn, teleop + shared, {len(specs)} trials of {args.duration:g} s simulated; load average after: "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}\n")  # fmt: skip
    print("| executor | workers | trials | start-up [s] | makespan [s] | trial time, mean [s] | set-up in trials [s] | throughput [trials/s] | overhead per trial [ms] | overhead / trial time | throughput vs 1 Dask worker |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['name']} | {r['workers']} | {r['n']} | {r['startup']:.1f} | {r['makespan']:.1f} | {r['trial']:.2f} | {r['setup']:.1f} | "
            f"{r['thr']:.3f} | {1e3 * r['over']:.0f} | {100 * r['over'] / r['trial']:.1f} % | {r['thr'] / one['thr']:.2f}× |"
        )
    print(
        f"\nDask (1 worker) against in-process, end to end: {100 * (one['makespan'] - inproc['makespan']) / inproc['makespan']:+.1f} % "
        f"makespan; metrics identical on all three: {'yes' if identical else 'NO'}"
    )
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
