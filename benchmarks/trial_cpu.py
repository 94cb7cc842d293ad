"""A trial's CPU in different processes, measured side by side: is a process's speed a per-process draw?

    python3 benchmarks/trial_cpu.py [--fresh 4] [--dask 2] [--dask-child 2] [--rounds 8] [--duration 1] [--variants thread,norand] [--no-inprocess]

Session 8 saw the same trials cost 25-35 % more thread CPU in one fresh process than in another
(two runs each, minutes apart) and read it as a per-process draw that lasts the process's life;
session 8's benchmark (``benchmarks/evaluation.py``) compares executors whose trials run ~25 s
apart, so a change of the machine's speed over time falls on one executor and not the other.

Here every process is alive **at once** and they take turns, **one trial at a time** (round r
starts at a rotated place), so every round's trials see the same machine: this process
(``in-process``), ``--fresh`` fresh interpreters (``multiprocessing`` spawn, the in-process code),
``--dask`` workers of one engine ``LocalCluster`` (:func:`make_executor`, so with the engine's
settings; each task pinned to its worker; the trial in the worker's thread, Dask's usual way and the
engine's ``dask_trials="thread"``), ``--dask-child`` more workers of the same cluster that run the
trial in their **trial child** (the engine's default ``dask_trials="child"``: the Dask task sends the
trial to a persistent child process of the worker, :mod:`teleassist.scenarios.trial_child`, and
waits; the thread CPU is the child's trial thread's), and per ``--variants`` name two more fresh processes:
``thread`` (the trial in a non-main thread, as Dask runs it), ``norand`` (address-space layout
randomisation off: ``setarch -R``), ``arena1`` (``MALLOC_ARENA_MAX=1``), ``nothp`` (transparent huge
pages off for the process: ``prctl(PR_SET_THP_DISABLE)``). Measured: the trial thread's CPU
(``time.thread_time``; excludes the time it waits for a core). Each trial is divided by its round's
median: a process's **factor** is the median of those ratios over rounds. If processes had their own
speed, the factors would spread more than the ratios' own noise allows (sd of the ratios within a
process / √rounds): both are printed. A kind's slowdown = (median of its ratios) / (the fresh
processes' median) − 1, with the range of its processes' factors.

The last table is **Dask's overhead per trial**, with 95 % bootstrap intervals over rounds: per
round, each kind's mean against the fresh processes' mean, for the trial thread's CPU and for the
**round trip** the caller sees (spec sent → the trial's record and log received: the pipe of a plain
process against Dask's scheduling, serialization and the result's trip). Every trial ships its full
result back, as the engine's executors do. With both Dask kinds, the trial child is also compared with
the worker's thread directly (the engine's change, in the same rounds). Also printed: the trial
thread's context switches per trial (voluntary: it waited, e.g. for the GIL another thread of its
process held; involuntary: preempted, e.g. by a thread of its own process woken on its core).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time

VARIANTS = ("thread", "norand", "arena1", "nothp")


def _switches() -> tuple[int, int]:
    """This thread's (voluntary, involuntary) context switches so far (Linux; (0, 0) elsewhere)."""
    try:
        with open("/proc/thread-self/status") as f:
            d = dict(line.split(":", 1) for line in f if "ctxt_switches" in line)
        return int(d["voluntary_ctxt_switches"]), int(d["nonvoluntary_ctxt_switches"])
    except OSError:  # pragma: no cover
        return 0, 0


def measured(spec) -> tuple[float, dict, tuple[int, int]]:
    """One trial: its thread's CPU time [s], the engine's result (record and log, shipped back
    to the caller as every executor ships it) and its thread's context switches (voluntary: it
    waited, e.g. for the GIL another thread of its process held; involuntary: preempted)."""
    from teleassist.scenarios.evaluation import execute

    s0 = _switches()
    c0 = time.thread_time()
    res = execute(spec)
    cpu = time.thread_time() - c0
    s1 = _switches()
    return cpu, res, (s1[0] - s0[0], s1[1] - s0[1])


def _child(conn, variant: str) -> None:
    if variant == "nothp":
        import ctypes

        ctypes.CDLL(None).prctl(41, 1, 0, 0, 0)  # PR_SET_THP_DISABLE: this process's new mappings
    from teleassist.scenarios.evaluation import _warm_up

    _warm_up()

    def serve():
        while (spec := conn.recv()) is not None:
            conn.send(measured(spec))  # the result pickled through the pipe, as a process pool does

    if variant == "thread":
        import threading

        t = threading.Thread(target=serve)
        t.start()
        t.join()
    else:
        serve()


def _spawn(ctx, variant: str, tmp: str):
    """A fresh interpreter running :func:`_child`; returns (its pipe, its process)."""
    saved = dict(os.environ)
    if variant == "arena1":
        os.environ["MALLOC_ARENA_MAX"] = "1"
    if variant == "norand":
        wrapper = os.path.join(tmp, "python-norand")
        with open(wrapper, "w") as f:
            f.write(f'#!/bin/sh\nexec setarch -R "{sys.executable}" "$@"\n')
        os.chmod(wrapper, 0o755)
        ctx.set_executable(wrapper)
    a, b = ctx.Pipe()
    p = ctx.Process(target=_child, args=(b, variant), daemon=True)
    try:
        p.start()
    finally:
        os.environ.clear()
        os.environ.update(saved)
        ctx.set_executable(sys.executable)
    return a, p


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fresh", type=int, default=4, help="fresh plain processes")
    p.add_argument("--dask", type=int, default=2, help="workers of one LocalCluster running the trial in their thread (0: none)")
    p.add_argument("--dask-child", type=int, default=2, help="workers of the same cluster running the trial in their trial child (0: none)")
    p.add_argument("--no-inprocess", action="store_true", help="leave out this process (it hosts the scheduler and the nannies)")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per trial")
    p.add_argument("--variants", default="", help=f"comma-separated, two processes each: {', '.join(VARIANTS)}")
    args = p.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            p.error(f"--variants: {v!r}: expected one of {', '.join(VARIANTS)}")

    from teleassist.scenarios.evaluation import Sweep, _warm_up, make_executor

    spec = Sweep("valve_turn", modes=["shared"], seeds=1, duration=args.duration, log_every=0).trials()[0]
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    ctx = mp.get_context("spawn")
    units, procs = [], []  # (name, kind, run one trial -> thread CPU [s])
    with tempfile.TemporaryDirectory() as tmp:
        for kind, n in [("fresh", args.fresh)] + [(v, 2) for v in variants]:
            for i in range(n):
                a, pr = _spawn(ctx, "plain" if kind == "fresh" else kind, tmp)
                procs.append((a, pr))
                units.append((f"{kind}{i}", kind, lambda s, a=a: (a.send(s), a.recv())[1]))
        if not args.no_inprocess:
            _warm_up()
            units.append(("in-process", "in-process", measured))
        ex = None
        if args.dask or args.dask_child:
            from teleassist.scenarios import trial_child
            from teleassist.scenarios.evaluation import _warm_up_child

            ex = make_executor(cluster=f"local:{args.dask + args.dask_child}", dask_trials="thread")  # warm-up: every worker
            ws = sorted(ex.client.scheduler_info()["workers"])
            for i, w in enumerate(ws[: args.dask]):
                units.append((f"dask{i}", "Dask worker", lambda s, w=w: ex.client.submit(measured, s, pure=False, workers=[w]).result()))
            if args.dask_child:
                ex.client.run(_warm_up_child, workers=ws[args.dask :])  # as the engine's child mode warms up
            for i, w in enumerate(ws[args.dask :]):
                units.append((f"child{i}", "Dask worker, trial child",
                              lambda s, w=w: ex.client.submit(trial_child.call, measured, s, pure=False, workers=[w]).result()))  # fmt: skip
        try:
            for _, _, run in units:  # one untimed trial each: the per-process set-up
                run(spec)
            t = {name: [] for name, _, _ in units}
            w = {name: [] for name, _, _ in units}  # round trip: the spec sent -> the result back [s]
            sw = {name: [] for name, _, _ in units}  # the trial thread's context switches
            for r in range(args.rounds):
                k = r % len(units)
                for name, _, run in units[k:] + units[:k]:
                    w0 = time.perf_counter()
                    cpu, _, switches = run(spec)
                    w[name].append(time.perf_counter() - w0)
                    t[name].append(cpu)
                    sw[name].append(switches)
                print(f"round {r + 1}/{args.rounds}, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
        finally:
            for a, pr in procs:
                a.send(None)
                pr.join(10)
            if ex is not None:
                ex.close()
    med = statistics.median
    rmed = [med(t[n][r] for n in t) for r in range(args.rounds)]
    rel = {n: [x / m for x, m in zip(xs, rmed)] for n, xs in t.items()}
    print(f"\nround medians of the trial's thread CPU [s]: {' '.join(f'{m:.3f}' for m in rmed)}")
    print("\n| process | kind | trial CPU [s] (median) | factor (median ratio to the round) | ratios per round |")
    print("|---|---|---:|---:|---|")
    for name, kind, _ in units:
        print(f"| {name} | {kind} | {med(t[name]):.3f} | {med(rel[name]):.3f} | {' '.join(f'{x:.2f}' for x in rel[name])} |")
    factors = [med(rel[n]) for n in rel]
    noise = med(statistics.stdev(r) for r in rel.values()) / args.rounds**0.5
    print(f"\nspread of the processes' factors (sd): {statistics.stdev(factors):.3f}; "
          f"expected from the ratios' noise alone (median sd within a process / sqrt(rounds)): {noise:.3f}")  # fmt: skip
    kinds = dict.fromkeys(k for _, k, _ in units)
    base = med([x for (n, k, _) in units if k == "fresh" for x in rel[n]])
    print("\n| kind | processes | slowdown vs fresh processes (pooled median ratio) | processes' factors |")
    print("|---|---:|---:|---|")
    for kind in kinds:
        names = [n for n, k, _ in units if k == kind]
        pooled = med([x for n in names for x in rel[n]])
        fs = sorted(med(rel[n]) for n in names)
        print(f"| {kind} | {len(names)} | {100 * (pooled / base - 1):+.1f} % | {fs[0]:.3f} … {fs[-1]:.3f} |")
    print("\n| kind | the trial thread's context switches per trial, voluntary / involuntary (median) |\n|---|---:|")
    for kind in kinds:
        v = [x for n, k, _ in units if k == kind for x in sw[n]]
        print(f"| {kind} | {med(a for a, _ in v):.0f} / {med(b for _, b in v):.0f} |")
    _per_trial_cost(units, t, w, args.rounds)
    print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


def _per_trial_cost(units, t, w, rounds: int, boots: int = 5000) -> None:
    """Each kind against the fresh processes, per round (the same machine), with a bootstrap over rounds.

    Two measures: the trial thread's CPU (inside the trial) and the round trip seen by the caller
    (spec sent -> result received: serialization, scheduling, the result's trip, and the trial's
    wall time, waits for a core included). Per round, a kind's value is the mean of its processes'
    (so every round weighs the same); the slowdown is the median over rounds of kind / fresh − 1
    and the ratio of the means over rounds, each with a 95 % bootstrap interval (rounds resampled).
    """
    import numpy as np

    kinds = list(dict.fromkeys(k for _, k, _ in units))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, rounds, (boots, rounds))
    print("\n| kind | measure | median of per-round ratios − 1 [95 % CI] | ratio of means − 1 [95 % CI] |")
    print("|---|---|---:|---:|")
    pairs = [(k, "fresh") for k in kinds if k != "fresh"]
    if {"Dask worker", "Dask worker, trial child"} <= set(kinds):  # the change itself, in the same rounds
        pairs.append(("Dask worker, trial child", "Dask worker"))
    for label, d in (("trial thread CPU", t), ("round trip (wall)", w)):
        per = {k: np.mean([d[n] for n, kk, _ in units if kk == k], axis=0) for k in kinds}
        for k, b in pairs:
            r = per[k] / per[b]
            med_b = np.median(r[idx], axis=1)
            mean_b = per[k][idx].mean(1) / per[b][idx].mean(1)
            lo, hi = np.percentile(med_b, [2.5, 97.5])
            mlo, mhi = np.percentile(mean_b, [2.5, 97.5])
            m = per[k].mean() / per[b].mean()
            name = k if b == "fresh" else f"{k} vs {b} (in its thread)"
            print(f"| {name} | {label} | {100 * (np.median(r) - 1):+.1f} % [{100 * (lo - 1):+.1f}, {100 * (hi - 1):+.1f}] "
                  f"| {100 * (m - 1):+.1f} % [{100 * (mlo - 1):+.1f}, {100 * (mhi - 1):+.1f}] |")  # fmt: skip
    print("\nround trip medians [s]: " + ", ".join(f"{n} {statistics.median(w[n]):.3f}" for n, _, _ in units))


if __name__ == "__main__":
    sys.exit(main())
