"""The live loop: valve_turn in shared mode paced to the wall clock at 1 kHz, driven over UDP.

The assistant (planner in its worker process) and the simulated robot run in this process under
:class:`teleassist.sim.realtime.Pacer` (absolute 1 ms deadlines); ``examples/udp_operator_client.py``
sends a hand command at 100 Hz from another process. Per row: deadline misses (a tick whose work —
control + world step — ended after the next release), the release jitter, the tick's work time, the
device-to-torque latency (message received by the socket drain → the first torque computed with it)
and the plan's age. Rows: the normal scheduler and ``SCHED_FIFO`` (``--rt-priority``, what a robot's
control computer would use), each quiet and with the second core kept busy by a spinning process this
benchmark starts. Baseline in the same run: the same loop unpaced (as fast as it goes), its tick work.
Per row too: the cyclic collector's collections that started inside a tick's work (``gc.callbacks``,
generation 0 / 1 / 2) and the longest, the ones :class:`teleassist.sim.realtime.LoopCollector` ran in
the slack (young / middle), the log buffers handed to the writer thread, and the resident memory
(``/proc/self/statm``) at tick 1000 and at the end.

    python3 benchmarks/live.py [--seconds 60] [--priorities none,50] [--quick]
"""

from __future__ import annotations

import argparse
import gc
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _load import busy_core, load_line  # noqa: E402

from teleassist.scenarios import load_task  # noqa: E402
from teleassist.scenarios.runner import fit_model, run_trial  # noqa: E402
from teleassist.sim import UDPOperator  # noqa: E402
from teleassist.sim.realtime import Pacer  # noqa: E402

CLIENT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples", "udp_operator_client.py")


def one(task, model, seconds: float, priority: int | None, realtime: bool = True) -> dict:
    with UDPOperator(port=0, hands=tuple(task.hands)) as op:
        client = subprocess.Popen([sys.executable, CLIENT, "--port", str(op.port), "--rate", "100",
                                   "--duration", str(seconds + 15.0)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        in_work, gcs, t_gc, rss = [False, False], [[0, 0, 0], 0.0], [0.0], []

        def on_gc(phase, info):  # collections that start inside a tick's work (Pacer.wait's return → Pacer.done)
            if phase == "start":
                t_gc[0], in_work[1] = time.perf_counter(), in_work[0]
            elif in_work[1]:
                gcs[0][info["generation"]] += 1
                gcs[1] = max(gcs[1], time.perf_counter() - t_gc[0])

        def wait(pacer):
            in_work[0] = False
            j = wait0(pacer)
            in_work[0] = len(pacer.jitter) > 1  # (tick 0, the start-up tick, not counted)
            return j

        def done(pacer):
            done0(pacer)
            in_work[0] = False

        wait0, done0 = Pacer.wait, Pacer.done
        Pacer.wait, Pacer.done = wait, done

        def on_tick(k, obs, out):  # (inside the work, after the torque, before the world step)
            if k == 1000 or k == int(seconds * 1000) - 1:
                rss.append(int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20)

        gc.callbacks.append(on_gc)
        try:
            time.sleep(0.5)
            trial = run_trial(task, "shared", 0, model=model, operator=op, duration=seconds, early_stop=False,
                              realtime=realtime, planner_worker="process", rt_priority=priority,
                              on_tick=on_tick if realtime else None)
        finally:
            gc.callbacks.remove(on_gc)
            Pacer.wait, Pacer.done = wait0, done0
            client.terminate()
            client.wait(5.0)
    log = trial.log
    out = {"ticks": len(log["t"]), "age": 1e3 * np.asarray(log["plan_age"]), "state": np.asarray(log["plan_state"]),
           "gc_in_work": gcs[0], "gc_in_work_ms": 1e3 * gcs[1], "rss": rss}
    if realtime:
        rt = log.header["realtime"]
        out.update(jitter=1e3 * log["tick_jitter"], work=1e3 * log["tick_work"], misses=rt["deadline_misses"],
                   latency=1e3 * log["device_latency"][np.isfinite(log["device_latency"])],
                   collector=rt.get("collector"), handoffs=rt.get("log_handoffs"), startup=rt.get("startup_tick", False))
    else:
        out["wall"] = log.header["wall_time"]
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="the paced live loop with a UDP device at 100 Hz")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--priorities", default="none,50", help="comma list: none (normal scheduler) or SCHED_FIFO priorities")
    ap.add_argument("--quick", action="store_true", help="10 s rows, quiet only")
    ap.add_argument("--no-busy", action="store_true")
    args = ap.parse_args(argv)
    seconds = 10.0 if args.quick else args.seconds
    task = load_task("valve_turn")
    model = fit_model(task)
    prios = [None if p == "none" else int(p) for p in args.priorities.split(",")]
    print(f"valve_turn shared, {seconds:g} s at 1 kHz per row, UDP device at 100 Hz from another process, planner in its process; ms\n")
    base = one(task, model, min(seconds, 5.0), None, realtime=False)
    print(f"baseline, the same loop unpaced (5 s): {base['wall'] / base['ticks'] * 1e3:.3f} ms per tick on average\n")
    print("| scheduler | second core | load (1 min) | ticks | deadline misses | jitter median | jitter p99 | work median | "
          "work p99 | work max | device→torque median | p99 | max | messages | plan age p99 | ticks not fresh | "
          "collections in ticks (gen 0 / 1 / 2), longest ms | in the slack (young / middle), longest ms | log hand-offs | RSS MB at 1 s → end |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for busy in (False,) if (args.quick or args.no_busy) else (False, True):
        with busy_core(busy):
            for prio in prios:
                load = os.getloadavg()[0]
                r = one(task, model, seconds, prio)
                j, w, lat = r["jitter"], r["work"], r["latency"]
                print(f"| {'normal' if prio is None else f'SCHED_FIFO {prio}'} | {'busy' if busy else 'quiet'} | {load:.2f} | "
                      f"{r['ticks']} | {r['misses']} | {np.median(j):.3f} | {np.percentile(j, 99):.3f} | {np.median(w):.3f} | "
                      f"{np.percentile(w, 99):.3f} | {w.max():.3f} | "
                      + (f"{np.median(lat):.3f} | {np.percentile(lat, 99):.3f} | {lat.max():.3f} | {lat.size} | " if lat.size else "– | – | – | 0 | ")
                      + f"{np.percentile(r['age'], 99):.1f} | {100 * np.mean(r['state'] > 0):.1f} % | "
                      + f"{sum(r['gc_in_work'])} ({' / '.join(map(str, r['gc_in_work']))}), {r['gc_in_work_ms']:.2f} | "
                      + (f"{c['young_runs']} / {c['middle_runs']}, {max(c['young_ms_max'], c['middle_ms_max']):.2f} | " if (c := r["collector"]) else "– | ")
                      + f"{r['handoffs'] if r['handoffs'] is not None else '–'} | "
                      + (f"{r['rss'][0]:.0f} → {r['rss'][-1]:.0f} |" if len(r["rss"]) == 2 else "– |"), flush=True)
    print("\n(tick 0 is the start-up tick where the branch has it: its deadline not counted)\n" + load_line("after"))


if __name__ == "__main__":
    main()
