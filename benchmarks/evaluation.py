"""The evaluation engine's executors: Dask's overhead per trial against in-process, 2 workers' speed-up.

    python3 benchmarks/evaluation.py [--trials 12] [--duration 2] [--rounds 5] [--quick] [--dask-trials child|thread]

The same sweep (valve_turn, teleop and shared, ``--trials`` closed-loop trials of ``--duration``
simulated seconds) runs ``--rounds`` times on each executor: in this process, on a 1-worker and on
a 2-worker Dask ``LocalCluster`` (made by the engine's own :func:`make_executor`, so with its
configuration; the trials in each worker's trial child, or with ``--dask-trials thread`` in its thread), and in a fresh 1-process pool (:data:`FRESH`: the like-for-like baseline, since
every Dask run is a fresh worker process; Dask's overhead is also given against it). The executors are **interleaved** (round r runs them in a rotated order), so a
change of the machine's load falls on all of them. Each cluster is started for its own run and
closed after it (start-up shown apart, median): an idle cluster's scheduler and nannies live in
this process, and their event loops would slow the in-process trials. Every executor runs one
untimed trial first (the per-process set-up: task, robot, model fit).

Per run: the makespan (first submission to the last result, dataset writes included), the
trials' own time (``wall_time``, measured inside the trial; its thread's ``cpu_time`` too, which
moves less with the machine's load), the CPU the trials' processes spent outside the trial's
thread (in-process: this process, the engine's bookkeeping and the idle clusters' schedulers; on
Dask: the workers, their event loops) and their minor page faults, per trial, and the **cost per trial** = makespan ×
workers / trials (worker-seconds a trial occupies). Dask's overhead per trial = its cost per trial
− in-process's cost per trial **in the same round**, as a fraction of in-process's trial time;
split into the part inside the trial (Dask's mean ``wall_time`` − in-process's) and the bookkeeping
(the rest: scheduling, serialization, the result's trip, the tail where a worker waits for the
last trial). Medians over rounds; the target is ≤ 2 %. In-process's own bookkeeping (cost −
trial time) is shown too. Every metric of every trial must be identical on every executor.
The machine's load average is printed: the machine may be shared, the numbers move with it.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import statistics
import sys
import tempfile
import time

#: the like-for-like baseline: the in-process engine's code in a fresh process (a 1-process pool
#: started for each round, as each round's Dask cluster is). Session 8 read the 25-35 % between two
#: plain processes minutes apart as a per-process draw; measured side by side (benchmarks/trial_cpu.py,
#: session 9) the processes' factors spread no more than the trial-to-trial noise: it is the machine's
#: speed changing over time (round medians 1.13-1.56 s in one run), which falls on whichever executor
#: runs then. So read the per-round ranges here as that, and the in-trial part with trial_cpu.py.
FRESH = "in-process code, fresh process (process:1)"


def _usage() -> tuple[float, int]:
    """This process's CPU time [s] (user + system, every thread) and minor page faults so far, its
    trial children's included (a Dask worker's, ``dask_trials="child"``: the trials run there)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    cpu, faults = r.ru_utime + r.ru_stime, r.ru_minflt
    mod = sys.modules.get("teleassist.scenarios.trial_child")
    for pid in mod.child_pids() if mod else []:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        cpu += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        faults += int(fields[7])
    return cpu, faults


def _usages(ex) -> list[tuple[float, int]]:
    if hasattr(ex, "client"):  # Dask: every worker
        return list(ex.client.run(_usage).values())
    if hasattr(ex, "pool"):  # a 1-process pool: its process
        return [ex.pool.submit(_usage).result()]
    return [_usage()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds per trial")
    p.add_argument("--rounds", type=int, default=5, help="runs of the sweep per executor, interleaved")
    p.add_argument("--quick", action="store_true", help="4 trials of 1 s, 2 rounds (a smoke run)")
    p.add_argument("--dask-defaults", action="store_true",
                   help="also a 1-worker LocalCluster with Dask's own settings (without the engine's LOCAL_CLUSTER_CONFIG): the before/after")  # fmt: skip
    p.add_argument("--dask-trials", choices=("child", "thread"), default="child", help="how the Dask workers run a trial (the engine's dask_trials)")
    args = p.parse_args(argv)
    if args.quick:
        args.trials, args.duration, args.rounds = 4, 1.0, 2

    import pandas  # noqa: F401  (imported once before timing: the dataset's writer and reader)
    import pyarrow.parquet  # noqa: F401

    from teleassist.scenarios import evaluation
    from teleassist.scenarios.evaluation import Sweep, execute, make_executor, run_trials

    load0 = os.getloadavg()
    print(f"load average before: {', '.join(f'{x:.2f}' for x in load0)}", flush=True)
    specs = Sweep("valve_turn", modes=["teleop", "shared"], seeds=max(1, args.trials // 2), duration=args.duration, log_every=0).trials()
    configs = [("in-process", "inprocess", None, 1), ("Dask (local:1)", "dask", "local:1", 1), ("Dask (local:2)", "dask", "local:2", 2),
               (FRESH, "process:1", None, 1)]
    if args.dask_defaults:  # made last: Dask's nanny writes MALLOC_TRIM_THRESHOLD_ into this process's environment
        configs.append(("Dask (local:1), Dask's defaults", "dask", "local:1", 1))
    startup = {name: [] for name, *_ in configs}
    warm = Sweep("valve_turn", modes=["shared"], seeds=1, duration=0.2, log_every=0).trials()[0]

    def start(name, kind, cluster):
        """An executor, warmed (the per-process set-up: task, robot, model fit, outside the timing)."""
        t0 = time.perf_counter()
        if name.endswith("defaults"):
            mine, env = evaluation.LOCAL_CLUSTER_CONFIG, os.environ.get("MALLOC_TRIM_THRESHOLD_")
            evaluation.LOCAL_CLUSTER_CONFIG = {}
            try:
                ex = make_executor(kind, cluster=cluster, dask_trials=args.dask_trials)
            finally:  # the nanny wrote MALLOC_TRIM_THRESHOLD_ into this process's environment: undo it
                evaluation.LOCAL_CLUSTER_CONFIG = mine
                os.environ.pop("MALLOC_TRIM_THRESHOLD_", None) if env is None else os.environ.__setitem__("MALLOC_TRIM_THRESHOLD_", env)
        else:
            ex = make_executor(kind, cluster=cluster, dask_trials=args.dask_trials)
        startup[name].append(time.perf_counter() - t0)
        if kind == "inprocess":
            execute(warm)
        elif hasattr(ex, "pool"):
            ex.pool.submit(execute, warm).result()
        else:
            ex.client.run(evaluation.execute_in_child if args.dask_trials == "child" else execute, warm)
        return ex

    inprocess = start(*configs[0][:3])
    runs = {name: [] for name, *_ in configs}  # per round: dict(makespan, trial, cost, n)
    results = {}
    names = [c[0] for c in configs]
    by_name = {c[0]: c for c in configs}
    for r in range(args.rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            _, kind, cluster, workers = by_name[name]
            # a cluster lives for its own run only: an idle one's event loops (the scheduler's and
            # the nannies' live in this process) would take the in-process trials' GIL and CPU
            ex = inprocess if kind == "inprocess" else start(name, kind, cluster)
            try:
                last = []
                u0 = _usages(ex)
                with tempfile.TemporaryDirectory() as out:
                    t1 = time.perf_counter()
                    res = run_trials(specs, out=out, executor=ex, on_result=lambda spec, x: last.append(time.perf_counter()))
                makespan = last[-1] - t1
                u1 = _usages(ex)
            finally:
                if ex is not inprocess:
                    ex.close()
            assert not res.errors, res.errors
            recs = res.records
            n = len(recs)
            trial = sum(x["wall_time"] for x in recs) / n
            setup = sum(x["setup_time"] for x in recs) / n
            cpu = sum(x["cpu_time"] for x in recs) / n
            proc_cpu = sum(b[0] - a[0] for a, b in zip(u0, u1)) / n  # every thread of the processes running trials
            faults = sum(b[1] - a[1] for a, b in zip(u0, u1)) / n
            runs[name].append(dict(makespan=makespan, trial=trial, cpu=cpu, outside=proc_cpu - cpu, faults=faults, setup=setup, cost=(makespan * workers) / n - setup, n=n))  # fmt: skip
            if r == 0:
                results[name] = {x["trial_id"]: x for x in recs}
            print(f"  round {r + 1}/{args.rounds} {name}: makespan {makespan:.1f} s, trial {trial:.3f} s, "
                  f"cost/trial {runs[name][-1]['cost']:.3f} s, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)  # fmt: skip

    volatile = {"worker", "finished_at", "wall_time", "cpu_time", "setup_time", "log", "code_version", "code_dirty"}

    def differ(a, b):
        return [k for k in a if k not in volatile and not (a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k])))]

    ref = results[names[0]]
    fresh = runs[FRESH]
    diffs = sorted({k for other in results.values() for t in ref for k in differ(ref[t], other[t])})
    med = statistics.median
    ip = runs[names[0]]
    print(f"\nvalve_turn, teleop + shared, {len(specs)} trials of {args.duration:g} s simulated, {args.rounds} rounds interleaved, "
          f"Dask trials in the worker's {args.dask_trials}; "
          f"load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f} (1 min)\n")  # fmt: skip
    print("| executor | workers | start-up [s] | makespan [s] | trial time [s] | trial CPU [s] | CPU outside the trial [ms] | page faults per trial | cost per trial [s] | bookkeeping per trial [ms] | "
          "overhead vs in-process | of which inside the trial | of which bookkeeping | overhead range over rounds | vs a fresh in-process worker (median; range) | throughput [trials/s] |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    thr = {}
    for name, _, _, workers in configs:
        rr = runs[name]
        over = [(x["cost"] - y["cost"]) / y["trial"] for x, y in zip(rr, ip)]
        inside = [(x["trial"] - y["trial"]) / y["trial"] for x, y in zip(rr, ip)]
        book = [o - i for o, i in zip(over, inside)]
        thr[name] = med([x["n"] / x["makespan"] for x in rr])
        pct = (lambda v: "—") if name == names[0] else (lambda v: f"{100 * v:+.1f} %")
        vf = [(x["cost"] - y["cost"]) / y["trial"] for x, y in zip(rr, fresh)]
        vs_fresh = "—" if name in (names[0], FRESH) else f"{100 * med(vf):+.1f} % ({100 * min(vf):+.1f} … {100 * max(vf):+.1f} %)"
        print(
            f"| {name} | {workers} | {med(startup[name]):.1f} | {med(x['makespan'] for x in rr):.1f} | {med(x['trial'] for x in rr):.3f} | {med(x['cpu'] for x in rr):.3f} | "
            f"{1e3 * med(x['outside'] for x in rr):.0f} | {med(x['faults'] for x in rr):.0f} | {med(x['cost'] for x in rr):.3f} | {1e3 * med(x['cost'] - x['trial'] for x in rr):.0f} | {pct(med(over))} | {pct(med(inside))} | "
            f"{pct(med(book))} | {'—' if name == names[0] else f'{100 * min(over):+.1f} … {100 * max(over):+.1f} %'} | {vs_fresh} | {thr[name]:.3f} |"
        )
    print(f"\n2 workers' throughput: {thr[names[2]] / thr[names[1]]:.2f}× one Dask worker, {thr[names[2]] / thr[names[0]]:.2f}× in-process "
          f"(target ≥ 1.8× one); metrics identical on every executor: {'yes' if not diffs else 'NO: ' + ', '.join(diffs)}")  # fmt: skip
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main())
