"""Benchmark of the QP inverse-dynamics layer: time and accuracy of one control step, per solver.

    python3 benchmarks/qpid.py            # 3000 closed-loop steps per robot and solver
    python3 benchmarks/qpid.py --quick    # 1000 steps

For `talos_upper` and `baxter` and each solver, a closed loop with the plain 1 kHz simulation (all
solvers advanced round robin in turns of 50 steps, so the machine's load hits every row alike):
half of the steps track 5 cm circles with both hands (no bound active), the other half pull the left
hand towards a target 2 m away (torque and joint-limit bounds active). Per step we record the whole
`QPInverseDynamics.step` (Pinocchio terms + assembly + solve + checks) and the solve alone, the
dynamics residual max|M q̈ + h − τ| after the final clip, the solver's torque-bound violation before
it, and |q̈ − q̈*| against the exact active-set solution q̈* of the same QP (quadprog, offline).

Baselines measured in the same run: a bare `pinocchio.computeAllTerms`; the QP assembly in numpy
instead of the numba kernels (row "daqp (numpy assembly)"); the generic path
`qpsolvers.solve_problem` (rows "qpsolvers:<name>"); and the alternative formulation with
variables [q̈, τ] and the equality M q̈ − τ = −h (DAQP native, solve time only, on the same QPs).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import platform
import sys
import time

import numpy as np
import pinocchio as pin

from teleassist.robot import HandTarget, QPInverseDynamics, available_solvers, load_robot
from teleassist.sim import World


@contextlib.contextmanager
def _quiet_c_stdout():
    """Silence C-level stdout (OSQP 1.1 prints "Polishing not needed" even with verbose off)."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _targets_factory(robot, n_steps):
    sim = World(robot)
    p0 = {h.name: sim.gripper_placement(h.name).translation.copy() for h in robot.hands}
    radius, w = 0.05, 2 * np.pi * 0.5
    goal = p0["left"] + 2.0 * np.array([0.0, -1.0, 0.0]) if robot.name == "baxter" else p0["left"] + 2.0 * np.array([1.0, 1.0, 0.5]) / 1.5
    half = n_steps // 2

    def targets(k, t):
        out = {}
        if k < half:
            for hand in p0:
                s = 1.0 if hand == "left" else -1.0
                c, sn = np.cos(w * t), np.sin(w * t)
                p = p0[hand] + radius * np.array([0.0, s * (c - 1.0), sn])
                v = radius * w * np.array([0.0, -s * sn, c])
                a = -radius * w * w * np.array([0.0, s * c, sn])
                out[hand] = HandTarget(acceleration=a, position=p, velocity=v, stiffness=400.0, damping=40.0)
        else:
            out["left"] = HandTarget(position=goal, stiffness=100.0, damping=20.0)
            out["right"] = HandTarget(position=p0["right"], stiffness=100.0, damping=20.0)
        return out

    return targets


class _Recorder:
    """Wraps a back-end's solve to keep copies of the QPs it was given (for the offline reference)."""

    def __init__(self, backend):
        self.backend, self.problems = backend, []
        self._solve = backend.solve
        backend.solve = self

    def __call__(self, P, c, lb, ub, M, lo, hi):
        self.problems.append(tuple(np.array(a) for a in (P, c, lb, ub, M, lo, hi)))
        return self._solve(P, c, lb, ub, M, lo, hi)


def _reference_solution(problem):
    import quadprog

    P, c, lb, ub, M, lo, hi = problem
    n = len(c)
    C = np.hstack([np.eye(n), -np.eye(n), M, -M])
    b = np.concatenate([lb, -ub, lo, -hi])
    return quadprog.solve_qp(P, -c, C, b, 0)[0]


def _full_formulation_daqp(problems, repeats=1):
    """Solve time [s] and residual of the [q̈, τ] formulation (DAQP native, equality rows)."""
    import daqp

    times, residuals = [], []
    for P, c, lb, ub, M, lo, hi in problems:
        n = len(c)
        h = -(lo + hi) / 2.0  # lo = −τmax − h, hi = τmax − h
        tau_max = (hi - lo) / 2.0
        H = np.zeros((2 * n, 2 * n))
        H[:n, :n] = P
        H[n:, n:] = 1e-10 * np.eye(n)  # τ is fixed by the equality; keep H positive definite
        f = np.concatenate([c, np.zeros(n)])
        A = np.hstack([M, -np.eye(n)])
        bu = np.concatenate([ub, tau_max, -h])
        bl = np.concatenate([lb, -tau_max, -h])
        sense = np.concatenate([np.zeros(2 * n, dtype=np.int32), np.full(n, 5, dtype=np.int32)])
        t = time.perf_counter()
        x, _, flag, _ = daqp.solve(H, f, A, bu, bl, sense)
        times.append(time.perf_counter() - t)
        if flag == 1:
            residuals.append(np.abs(M @ x[:n] + h - x[n:]).max())
    return np.array(times), np.array(residuals)


class _Loop:
    """One solver's closed loop (its own QP layer, simulation and targets) and its records."""

    def __init__(self, robot, solver, n_steps, keep_problems):
        solver, _, assembly = solver.partition(" ")  # "daqp (numpy assembly)" → numpy path
        self.qp = QPInverseDynamics(robot, solver=solver, assembly="numpy" if assembly else "auto")
        self.recorder = _Recorder(self.qp.backend) if keep_problems else None
        self.sim = World(robot)  # the robot alone: aba + semi-implicit Euler
        self.targets = _targets_factory(robot, n_steps)
        self.step_t, self.cpu_t, self.solve_t = [], [], []
        self.residual, self.violation, self.fallbacks = [], [], 0

    def step(self, k):
        sim = self.sim
        tg = self.targets(k, sim.t)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        res = self.qp.step(sim.q, sim.v, tg)
        self.step_t.append(time.perf_counter() - t0)
        self.cpu_t.append(time.thread_time() - c0)
        self.solve_t.append(res.timings["solve"])
        self.residual.append(res.residual)
        self.violation.append(0.0 if np.isnan(res.bound_violation) else res.bound_violation)
        self.fallbacks += res.status != "ok"
        sim.step(res.tau)


BLOCK = 50  # steps per solver and turn


def run_interleaved(robot, solvers, n_steps, reference_solver):
    """All solvers' closed loops advanced in turns of BLOCK steps each (round robin), so that the
    load of this shared machine varies the same way for every row while caches stay warm within a
    turn; the bare computeAllTerms baseline is timed in the same rotation."""
    loops = {s: _Loop(robot, s, n_steps, keep_problems=(s == reference_solver)) for s in solvers}
    data = robot.model.createData()
    cat = []
    gc.disable()  # no collector pauses inside the timed loop
    try:
        with _quiet_c_stdout():
            for k0 in range(0, n_steps, BLOCK):
                for loop in loops.values():
                    for k in range(k0, min(k0 + BLOCK, n_steps)):
                        loop.step(k)
                q, v = loops[reference_solver].sim.q, loops[reference_solver].sim.v
                for _ in range(BLOCK):
                    t0 = time.perf_counter()
                    pin.computeAllTerms(robot.model, data, q, v)
                    cat.append(time.perf_counter() - t0)
    finally:
        gc.enable()
    return loops, np.array(cat)


def _us(x, p):
    return f"{np.percentile(x, p) * 1e6:.1f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1000 steps per robot and solver instead of 3000")
    ap.add_argument("--robots", nargs="*", default=["talos_upper", "baxter", "talos"])
    args = ap.parse_args(argv)
    n_steps = 1000 if args.quick else 3000
    native = available_solvers()
    solvers = native + [f"{native[0]} (numpy assembly)"] + [f"qpsolvers:{s}" for s in native]
    print(f"# QP inverse dynamics benchmark ({n_steps} closed-loop steps per row, rows interleaved in turns of {BLOCK} steps; "
          f"{platform.processor() or platform.machine()}, "
          f"python {sys.version.split()[0]}, pinocchio {pin.__version__})\n")
    for robot_name in args.robots:
        robot = load_robot(robot_name)
        if robot.floating_base:  # the whole-body QP with contacts has its own benchmark
            import importlib.util

            spec = importlib.util.spec_from_file_location("wholebody_bench", os.path.join(os.path.dirname(__file__), "wholebody.py"))
            wb = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(wb)
            print(f"## {robot_name} (floating base, standing; nv = {robot.nv})\n")
            wb.main(["--steps", str(n_steps)])
            print()
            continue
        loops, cat = run_interleaved(robot, solvers, n_steps, native[0])
        ref_problems = loops[native[0]].recorder.problems
        ref_qdd = np.array([_reference_solution(p) for p in ref_problems])
        # accuracy vs the exact solution: re-solve the recorded QPs with each native back-end
        from teleassist.robot.solvers import make_backend

        deviation = {}
        for solver in solvers:
            backend = make_backend(solver.partition(" ")[0], robot.nv)
            dev = []
            with _quiet_c_stdout():
                for prob, x_ref in zip(ref_problems, ref_qdd):
                    x, ok, _ = backend.solve(*prob)
                    dev.append(np.abs(x - x_ref).max() if ok else np.inf)
            deviation[solver] = np.array(dev)
        full_t, full_res = _full_formulation_daqp(ref_problems)

        print(f"## {robot_name} (nv = {robot.nv})\n")
        print("| solver | step median [µs] | step p99 [µs] | step CPU median [µs] | solve median [µs] | solve p99 [µs] | max residual [N·m] | max torque-bound violation [N·m] | max abs(q̈ − q̈*) [rad/s²] | fallbacks |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for solver, r in loops.items():
            print(
                f"| {solver} | {_us(r.step_t, 50)} | {_us(r.step_t, 99)} | {_us(r.cpu_t, 50)} | {_us(r.solve_t, 50)} | {_us(r.solve_t, 99)} "
                f"| {max(r.residual):.1e} | {max(r.violation):.1e} | {deviation[solver].max():.1e} | {r.fallbacks} |"
            )
        print(
            f"| *baseline: pinocchio.computeAllTerms alone* | {_us(cat, 50)} | {_us(cat, 99)} | – | – | – | – | – | – | – |"
        )
        print(
            f"| *baseline: [q̈, τ] formulation, DAQP native (solve only)* | – | – | – | {_us(full_t, 50)} | {_us(full_t, 99)} "
            f"| {full_res.max():.1e} | – | – | – |"
        )
        print()
    print("q̈* = exact active-set solution (quadprog) of the same QPs, recorded along the "
          f"{native[0]} closed loop; residual = max|M q̈ + h − τ| after the final clip. "
          "step CPU = thread CPU time of the step (excludes time the OS gave to other processes; "
          f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores).")


if __name__ == "__main__":
    main()
