"""Benchmark of the whole-body QP (robot ``talos``, floating base, both feet in contact).

Closed loop at 1 kHz in :class:`teleassist.sim.feet.StandingWorld`, both hands tracking circles
(5 cm, 0.5 Hz) with stiffness 100 1/s²; per control step the time of the whole
:meth:`WholeBodyQP.step` and its parts (Pinocchio terms, assembly, solve, checks). Baseline in the
same run and rotation: ``pinocchio.computeAllTerms`` at the same states. Prints a markdown table.

    python3 benchmarks/wholebody.py [--steps 2000] [--repeats 3] [--solver daqp] [--solver qpsolvers:proxqp ...]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import pinocchio as pin

from teleassist.robot import HandTarget, load_robot
from teleassist.robot.wholebody import WholeBodyQP
from teleassist.sim.feet import StandingWorld


def targets_at(t, centre):
    out = {}
    for h, c in centre.items():
        w = 2 * np.pi * 0.5
        p = c + 0.05 * np.array([0.0, np.cos(w * t) - 1.0, np.sin(w * t)])
        v = 0.05 * w * np.array([0.0, -np.sin(w * t), np.cos(w * t)])
        out[h] = HandTarget(position=p, velocity=v, stiffness=100.0, damping=20.0)
    return out


def bench(robot, solver, steps, lazy=True):
    world = StandingWorld(robot)
    qp = WholeBodyQP(robot, solver=solver, lazy_torque_rows=float(lazy))
    d = robot.model.createData()
    pin.framesForwardKinematics(robot.model, d, robot.q_default)
    centre = {h.name: robot.hand_placement(d, h).translation.copy() for h in robot.hands}
    rec = {k: [] for k in ("total", "terms", "assembly", "solve", "checks", "wall", "baseline", "sim")}
    status = {}
    residual, viol = 0.0, 0.0
    for k in range(steps):
        o = world.observe()
        tg = targets_at(world.t, centre)
        t0 = time.perf_counter()
        res = qp.step(o.q, o.v, tg)
        t1 = time.perf_counter()
        pin.computeAllTerms(robot.model, d, o.q, o.v)
        t2 = time.perf_counter()
        status[res.status] = status.get(res.status, 0) + 1
        if k >= 50:  # warm-up
            rec["wall"].append(t1 - t0)
            rec["baseline"].append(t2 - t1)
            for key in ("total", "terms", "assembly", "solve", "checks"):
                rec[key].append(res.timings.get(key, np.nan))
            residual = max(residual, res.residual)
            viol = max(viol, res.bound_violation if np.isfinite(res.bound_violation) else 0.0)
        t3 = time.perf_counter()
        world.step(res.tau)
        if k >= 50:
            rec["sim"].append(time.perf_counter() - t3)
    n_var = robot.nv + 6 * len(qp.active_contacts)
    return rec, status, residual, viol, n_var, world


def main(argv=None):
    ap = argparse.ArgumentParser(description="Whole-body (floating-base Talos standing) QP step and simulation speed")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3, help="runs per configuration (medians pooled over all)")
    ap.add_argument("--quick", action="store_true", help="500 steps, 1 run per configuration")
    ap.add_argument("--solver", action="append")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = 500, 1
    robot = load_robot("talos")
    solvers = args.solver or ["daqp", "qpsolvers:proxqp"]
    configs = [(s, True) for s in solvers] + [(s, False) for s in solvers if s == "daqp"]
    print(f"load average {os.getloadavg()[0]:.2f}; {args.repeats} × {args.steps} closed-loop steps per configuration, "
          "talos standing, hands on circles")
    print("QP: 46 variables (34 q̈ + 2 × 6 wrench), 18 equalities, 22 contact rows (2 × 11), 28 q̈ bounds; the 28 torque "
          "rows enter when a torque nears its limit (lazy) or always\n")
    print("step = wall time of the whole WholeBodyQP.step call; terms/assembly/solve/checks its parts; computeAllTerms "
          "the baseline at the same states\n")
    print("| solver | torque rows | step median [µs] | step p99 [µs] | terms | assembly | solve | checks | computeAllTerms | "
          "step / computeAllTerms | max floating-base residual [N·m] | max torque excess [N·m] | statuses |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    sim_rows = []
    for s, lazy in configs:
        pooled = {}
        statuses, residual, viol = {}, 0.0, 0.0
        for _ in range(args.repeats):
            rec, status, res_k, viol_k, n_var, world = bench(robot, s, args.steps, lazy)
            for k, v in rec.items():
                pooled.setdefault(k, []).extend(v)
            for k, v in status.items():
                statuses[k] = statuses.get(k, 0) + v
            residual, viol = max(residual, res_k), max(viol, viol_k)
        rec = pooled
        sim_rows.append((s, lazy, float(np.sum(rec["wall"])), float(np.sum(rec["sim"])), len(rec["sim"]) * world.control_dt))
        med = {k: 1e6 * float(np.median(v)) for k, v in rec.items()}
        p99 = 1e6 * float(np.percentile(rec["wall"], 99))
        print(f"| {s} | {'lazy' if lazy else 'always'} | {med['wall']:.0f} | {p99:.0f} | {med['terms']:.0f} | {med['assembly']:.0f} | "
              f"{med['solve']:.0f} | {med['checks']:.0f} | {med['baseline']:.0f} | {med['wall'] / med['baseline']:.1f} | "
              f"{residual:.1e} | {viol:.1e} | {statuses} |")
    print("\nWall time per simulated second (StandingWorld.step with two 6-D foot contacts + the QP step; the loop's")
    print("observation and target building excluded):\n")
    print("| solver | torque rows | control [s/s] | simulation [s/s] | total [s/s] | faster than real time |")
    print("|---|---|---|---|---|---|")
    for s, lazy, ctrl, sim, simulated in sim_rows:
        print(f"| {s} | {'lazy' if lazy else 'always'} | {ctrl / simulated:.2f} | {sim / simulated:.2f} | "
              f"{(ctrl + sim) / simulated:.2f} | {simulated / (ctrl + sim):.1f}× |")


if __name__ == "__main__":
    main()
