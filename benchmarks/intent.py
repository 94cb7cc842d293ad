"""Issue 12's per-trial metrics, per cell: smoothness, grasp, yielding (disagreement test).

``python3 benchmarks/intent.py --task valve_turn --modes shared --conditions nominal,other_intent --seeds 5``
prints one row per (task, condition, mode): success (Wilson 95 %), median final error, max stiffness
change per tick, max torque step outside grasp windows [N·m], max grasp speed [m/s], grasp refusals,
median grasp force [N], yield fired (fraction of trials: the false-alarm rate on nominal runs),
median disagreement time [s] and override latency [s].
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from teleassist.scenarios.runner import run_trial
from teleassist.scenarios.task import load_task


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--task", default="valve_turn")
    ap.add_argument("--modes", default="autonomous,shared")
    ap.add_argument("--conditions", default="nominal")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args()
    task = load_task(args.task)
    print("| task | condition | mode | n | success [95 % CI] | final error | max ΔK/K per tick | max τ step [N·m] | max grasp speed [m/s] | refusals | grasp force [N] | yield fired | disagreement [s] | override latency [s] |")
    print("|" + "---|" * 14)
    for cond in args.conditions.split(","):
        for mode in args.modes.split(","):
            ms = [run_trial(task, mode, s, cond).metrics for s in range(args.first_seed, args.first_seed + args.seeds)]
            n = len(ms)
            k = sum(bool(m["success"]) for m in ms)
            lo, hi = wilson(k, n)

            def med(key):
                v = np.array([m.get(key, math.nan) for m in ms], float)
                v = v[np.isfinite(v)]
                return float(np.median(v)) if v.size else math.nan

            def mx(key):
                v = np.array([m.get(key, math.nan) for m in ms], float)
                v = v[np.isfinite(v)]
                return float(np.max(v)) if v.size else math.nan

            fired = np.mean([bool(m.get("yield_fired", False)) for m in ms])
            print(
                f"| {task.name} | {cond} | {mode} | {n} | {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | {med('final_error'):.3g} | "
                f"{mx('max_stiffness_change'):.3f} | {mx('max_torque_step'):.2f} | {mx('grasp_speed'):.3f} | {int(sum(m.get('grasp_refusals', 0) for m in ms))} | "
                f"{med('grasp_force'):.1f} | {100 * fired:.0f} % | {med('disagreement_time'):.2f} | {med('override_latency'):.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
