"""Simulator speed: wall time per simulated second, a Talos holding the valve and turning it.

The closed loop of ``teleassist.sim.run`` at 1 kHz: the world (robot + valve, a 3-D grasp constraint,
stiction solved in the step) and the QP inverse-dynamics layer (``QPInverseDynamics``, hand impedance
along the rim) in the loop. The rim reference (minimum jerk) is tabulated on the control grid before
the timed runs (:func:`tabulated`), so "control" is the controller's work alone (until session 10 the
reference was computed inside the timed controller step, ≈ 0.1 ms a tick); so are the QP layer's
``HandTarget`` s (session 13: built and validated inside the timed step, ≈ 15–30 µs a tick, the
benchmark's own input preparation; :func:`tabulated_targets`). The time is split into simulation (``World.step`` and ``World.observe``),
control (the controller's ``step``) and the rest of the loop (logging, operator). Baselines measured in
the same run: the same loop with a Cartesian-impedance controller (J^T, no QP), and a bare
``pinocchio.aba`` + ``integrate`` step of the robot alone (the cheapest possible simulator step).
Two robots: ``talos_upper`` (fixed base, ``World``) and ``talos`` standing on its feet
(``StandingWorld``: the soles as unilateral contacts with friction, the whole-body QP
``WholeBodyQP`` in the loop). Medians of repeated runs; the machine is shared, so compare ratios.

Each table twice: quiet, then with the second core kept busy by a spinning process the benchmark
starts (``--no-busy`` skips it). ``sim.run`` pins BLAS / LAPACK to one thread (``teleassist.threads``).

    python3 benchmarks/sim.py            # 5 runs of 4 s per row
    python3 benchmarks/sim.py --quick    # 3 runs of 1 s
    python3 benchmarks/sim.py --cpu      # times are the loop thread's CPU time (time.thread_time),
                                         # not wall time: on a machine others load, the work itself
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import sys

import numpy as np
import pinocchio as pin

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _load import busy_core, load_line  # noqa: E402

from teleassist.minjerk import minimum_jerk
from teleassist.robot import load_robot
from teleassist.sim import ControlOutput, Valve, World, run
from teleassist.sim.controllers import HandImpedanceController

from teleassist.robot.qpid import HandTarget, QPInverseDynamics
from teleassist.robot.wholebody import WholeBodyQP
from teleassist.sim.feet import StandingWorld


CLOCK = time.perf_counter  # --cpu: time.thread_time


class Timer:
    def __init__(self) -> None:
        self.total = 0.0

    def wrap(self, fn):
        def timed(*args, **kwargs):
            t0 = CLOCK()
            out = fn(*args, **kwargs)
            self.total += CLOCK() - t0
            return out

        return timed


def turn_reference(valve: Valve, turn: float, period: float):
    """Hand reference on the rim: back and forth by ``turn`` [rad], minimum jerk, ``period`` [s] per way."""

    def ref(t: float):
        k, tau = divmod(t, period)
        a0, a1 = (0.0, turn) if int(k) % 2 == 0 else (turn, 0.0)
        phi, dphi = (x[0, 0] for x in minimum_jerk(np.full(1, a0), np.full(1, a1), period, np.array([tau])))
        p = valve.handle_point(phi)
        return p, (valve.handle_point(phi + 1e-6) - p) / 1e-6 * dphi

    return ref


def tabulated(ref, duration: float, dt: float = 1e-3):
    """``ref`` evaluated once on the control grid (t = k dt, k = 0 … duration / dt + 1), looked up
    per tick: the benchmark's own minimum-jerk reference (≈ 0.1 ms a call) is then not timed as the
    controller's work."""
    n = int(round(duration / dt)) + 2
    table = [ref(k * dt) for k in range(n)]

    def lookup(t: float):
        k = int(round(t / dt))
        return table[k] if 0 <= k < n else ref(t)

    return lookup


def tabulated_targets(ref, duration: float, stiffness: float = 1500.0, damping: float = 80.0):
    """The right hand's ``HandTarget`` on the rim reference ``ref`` (a force-level impedance, K [N/m],
    D [N·s/m]), built once per control tick of the grid (as :func:`tabulated`): constructing and
    validating a HandTarget is the benchmark's input preparation, not the QP layer's work."""
    return tabulated(lambda t: {"right": HandTarget(position=ref(t)[0], velocity=ref(t)[1], stiffness=stiffness,
                                                    damping=damping, impedance="force")}, duration)


class QPTurner:
    """The QP layer tracking the rim: ``targets(t)`` the hand targets (:func:`tabulated_targets`);
    ``layer`` is QPInverseDynamics (fixed base) or WholeBodyQP (floating base, feet in contact)."""

    def __init__(self, robot, targets, layer=QPInverseDynamics) -> None:
        self.qp = layer(robot)
        self.targets = targets
        self.fallbacks = 0

    def step(self, t, obs, cmd) -> ControlOutput:
        res = self.qp.step(obs.q, obs.v, self.targets(t))
        self.fallbacks += res.status != "ok"
        return ControlOutput(res.tau)


def one_run(robot, valve, controller_factory, duration: float) -> dict:
    world = (StandingWorld if robot.floating_base else World)(robot, [valve], joint_damping=0.1)
    assert world.grasp("right", "valve"), world.last_grasp_refusal
    ctrl = controller_factory()
    sim, control = Timer(), Timer()
    world.step = sim.wrap(world.step)
    world.observe = sim.wrap(world.observe)
    ctrl.step = control.wrap(ctrl.step)
    t0 = CLOCK()
    log = run(world, ctrl, None, duration, progress=False)
    wall = CLOCK() - t0
    return {
        "wall": wall / duration,
        "sim": sim.total / duration,
        "control": control.total / duration,
        "other": (wall - sim.total - control.total) / duration,
        "angle": float(np.ptp(log["valve_angle"])),
        "grasp_error": float(np.nanmax(log["grasp_error"][:, 1])),
        "fallbacks": getattr(ctrl, "fallbacks", 0),
    }


def aba_baseline(robot, duration: float) -> float:
    """Wall time per simulated second of a bare aba + integrate step of the robot alone."""
    model, data = robot.model, robot.model.createData()
    q, v, tau = robot.q_default.copy(), np.zeros(robot.nv), pin.computeGeneralizedGravity(model, data, robot.q_default)
    n = int(round(duration / 1e-3))
    t0 = CLOCK()
    for _ in range(n):
        a = pin.aba(model, data, q, v, tau)
        v = v + 1e-3 * a
        q = pin.integrate(model, q, 1e-3 * v)
    return (CLOCK() - t0) / duration


def main() -> None:
    parser = argparse.ArgumentParser(description="simulator speed (wall time per simulated second)")
    parser.add_argument("--quick", action="store_true", help="3 runs of 1 s instead of 5 runs of 4 s")
    parser.add_argument("--no-busy", action="store_true", help="skip the table with the second core busy")
    parser.add_argument("--cpu", action="store_true", help="time the loop thread's CPU (time.thread_time) instead of the wall clock")
    args = parser.parse_args()
    repeats, duration = (3, 1.0) if args.quick else (5, 4.0)
    global CLOCK
    if args.cpu:
        CLOCK = time.thread_time

    rows = {}  # name -> (robot, valve, controller factory)
    for robot_name in ("talos_upper", "talos"):
        robot = load_robot(robot_name)
        hand = (StandingWorld if robot.floating_base else World)(robot).observe().hand_pos[1]
        valve = Valve.with_handle_at(hand)
        ref = tabulated(turn_reference(valve, 0.8, 1.0), duration)
        targets = tabulated_targets(ref, duration)
        if robot.floating_base:
            rows[f"{robot_name} standing: whole-body QP (WholeBodyQP, daqp)"] = (
                robot, valve, lambda robot=robot, targets=targets: QPTurner(robot, targets, layer=WholeBodyQP))
        else:
            rows[f"{robot_name}: QP layer (QPInverseDynamics, daqp)"] = (robot, valve, lambda robot=robot, targets=targets: QPTurner(robot, targets))

            def jt(robot=robot, ref=ref):
                return HandImpedanceController(robot, stiffness=1500.0, damping=80.0, targets=lambda t, obs: {"right": ref(t)})

            rows[f"{robot_name}: J^T impedance (no QP)"] = (robot, valve, jt)
    walls = {}
    for busy in (False,) if args.no_busy else (False, True):
        with busy_core(busy):
            walls[busy] = table(rows, repeats, duration, "second core busy (a spinning process)" if busy else "quiet")
    if len(walls) == 2:
        print("\nbusy / quiet wall time: " + ", ".join(f"{name.split(':')[0]}: {walls[True][name] / walls[False][name]:.2f}×"
                                                   for name in walls[False]))


def table(rows, repeats, duration, label) -> dict:
    # interleaved, so that load from other processes spreads over every row alike
    results = {name: [] for name in rows}
    robots = {id(r): r for r, _, _ in rows.values()}
    abas = {name: [] for name in ("talos_upper", "talos")}
    for _ in range(repeats):
        for name, (robot, valve, factory) in rows.items():
            results[name].append(one_run(robot, valve, factory, duration))
        for robot in robots.values():
            abas[robot.name].append(aba_baseline(robot, duration))

    def med(rs, key):
        return statistics.median(r[key] for r in rs)

    clock = "thread CPU time" if CLOCK is time.thread_time else "wall time"
    print(f"\nA Talos holding the valve and turning it ±0.8 rad, 1 kHz, median of {repeats} runs of {duration:g} s ({clock}); "
          + load_line(label) + "\n")
    print("| loop | wall / sim s | simulation | control | loop rest | real-time factor | valve swing | max grasp error | QP fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|")
    walls = {}
    for name, rs in results.items():
        wall = walls[name] = med(rs, "wall")
        print(
            f"| {name} | {wall:.3f} s | {med(rs, 'sim'):.3f} s | {med(rs, 'control'):.3f} s | {med(rs, 'other'):.3f} s "
            f"| {1.0 / wall:.2f}× | {med(rs, 'angle'):.2f} rad | {1e3 * med(rs, 'grasp_error'):.3f} mm | {max(r['fallbacks'] for r in rs)} |"
        )
    for name, values in abas.items():
        aba = statistics.median(values)
        print(f"| baseline: bare aba + integrate, {name} alone | {aba:.3f} s | {aba:.3f} s | – | – | {1.0 / aba:.2f}× | – | – | – |")
        walls[f"baseline {name}"] = aba
    return walls


if __name__ == "__main__":
    main()
