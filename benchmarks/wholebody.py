"""Benchmark of the whole-body QP (robot ``talos``, floating base, both feet in contact).

Closed loop at 1 kHz in :class:`teleassist.sim.feet.StandingWorld`, both hands tracking circles
(5 cm, 0.5 Hz) with stiffness 100 1/s²; per control step the time of the whole
:meth:`WholeBodyQP.step` and its parts (Pinocchio terms, assembly, solve, checks). Baseline in the
same run and rotation: ``pinocchio.computeAllTerms`` at the same states. Prints a markdown table.

    python3 benchmarks/wholebody.py [--steps 2000] [--solver daqp] [--solver qpsolvers:proxqp ...]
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


def bench(robot, solver, steps):
    world = StandingWorld(robot)
    qp = WholeBodyQP(robot, solver=solver)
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
    ap.add_argument("--quick", action="store_true", help="500 steps per solver")
    ap.add_argument("--solver", action="append")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps = 500
    robot = load_robot("talos")
    solvers = args.solver or ["daqp", "qpsolvers:proxqp"]
    print(f"load average {os.getloadavg()[0]:.2f}; {args.steps} closed-loop steps per solver, talos standing, hands on circles")
    print("QP: 46 variables, 18 equalities, 50 inequality rows (28 torque + 2 × 11 contact), 28 bounds\n")
    print("| solver | step median [µs] | step p99 [µs] | terms | assembly | solve | checks | computeAllTerms | step / computeAllTerms | max floating-base residual [N·m] | max torque excess [N·m] | statuses |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    sim_rows = []
    for s in solvers:
        rec, status, residual, viol, n_var, world = bench(robot, s, args.steps)
        sim_rows.append((s, float(np.sum(rec["wall"])), float(np.sum(rec["sim"])), len(rec["sim"]) * world.control_dt))
        med = {k: 1e6 * float(np.median(v)) for k, v in rec.items()}
        p99 = 1e6 * float(np.percentile(rec["total"], 99))
        print(f"| {s} | {med['total']:.0f} | {p99:.0f} | {med['terms']:.0f} | {med['assembly']:.0f} | {med['solve']:.0f} | {med['checks']:.0f} | "
              f"{med['baseline']:.0f} | {med['total'] / med['baseline']:.1f} | {residual:.1e} | {viol:.1e} | {status} |")
    print("\nWall time per simulated second (StandingWorld.step with two 6-D foot contacts + the QP step; the loop's")
    print("observation and target building excluded):\n")
    print("| solver | control [s/s] | simulation [s/s] | total [s/s] | faster than real time |")
    print("|---|---|---|---|---|")
    for s, ctrl, sim, simulated in sim_rows:
        print(f"| {s} | {ctrl / simulated:.2f} | {sim / simulated:.2f} | {(ctrl + sim) / simulated:.2f} | {simulated / (ctrl + sim):.1f}× |")


if __name__ == "__main__":
    main()
