"""How a trial's thread CPU depends on what shares its core (the mechanism behind benchmarks/trial_cpu.py).

    python3 benchmarks/trial_cpu_corunner.py [--rounds 4] [--duration 1]

This process pins itself to core 0 and runs the same trial (valve_turn, shared, ``--duration``
simulated seconds) alone, with a pure-Python spin loop pinned to the same core (``spin``: only the
context switches) and with a loop copying 64 MB arrays there (``mem``: it also evicts the caches
and takes memory bandwidth), interleaved over ``--rounds`` (order reversed every other round).
Printed: the trial thread's CPU time [s] (``time.thread_time``, which leaves out the time the
thread waits for the core, but not the cache refills after each switch) and wall time [s],
medians. On a shared machine the other users' processes are co-runners too: the trial's CPU time
moves with the machine's load, over time, whichever process or executor runs it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

HOGS = {"alone": None, "spin": "while True: pass",
        "mem": "import numpy as np\na = np.ones(8 << 20); b = np.empty_like(a)\nwhile True: np.copyto(b, a)"}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per trial")
    args = p.parse_args(argv)
    os.sched_setaffinity(0, {0})
    from teleassist.scenarios.evaluation import Sweep, _warm_up, execute

    spec = Sweep("valve_turn", modes=["shared"], seeds=1, duration=args.duration, log_every=0).trials()[0]
    _warm_up()
    execute(spec)  # the per-process set-up, untimed
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    res = {k: [] for k in HOGS}
    for r in range(args.rounds):
        for k, code in list(HOGS.items())[:: 1 if r % 2 == 0 else -1]:
            hog = subprocess.Popen(["taskset", "-c", "0", sys.executable, "-c", code]) if code else None
            try:
                time.sleep(0.3 if hog else 0.0)  # the co-runner is running before the trial starts
                c0, w0 = time.thread_time(), time.perf_counter()
                execute(spec)
                res[k].append((time.thread_time() - c0, time.perf_counter() - w0))
            finally:
                if hog:
                    hog.kill()
                    hog.wait()
    base = statistics.median(c for c, _ in res["alone"])
    print("\n| on core 0 with | trial thread CPU [s] (median) | vs alone | per round | wall [s] (median) |\n|---|---:|---:|---|---:|")
    for k, v in res.items():
        c = statistics.median(x for x, _ in v)
        print(f"| {k} | {c:.3f} | {100 * (c / base - 1):+.0f} % | {' '.join(f'{x:.2f}' for x, _ in v)} | {statistics.median(w for _, w in v):.2f} |")
    print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
