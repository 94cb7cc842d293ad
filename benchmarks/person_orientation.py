"""Closed loop with a reacting person who also wants the hands turned (issue 14): each goal of the task's
own intent (``scenarios.operator_factory.person_intent``) gets ``rotations`` = the hands' orientation at the
start turned by ``--angle`` [rad] about the world z axis; prints success, the final orientation error per
hand [deg], the person's submovements, whether the torques stayed finite, the joints' worst excursion past
their limits [rad] and the joints that spent > 5 % of the trial within 0.02 rad of a limit.

Run: ``python3 benchmarks/person_orientation.py bimanual_reach teleop 0 --angle 0.3``.

Measured 2026-12-16 (session 7), ``--angle 0.3``: bimanual_reach teleop seed 0: success, 2.5 / 6.5 deg left,
7 submovements; seed 1: success, 3.0 / 5.7 deg; shared seed 0: success, 2.1 / 4.4 deg; valve_turn teleop
seed 0: the hand does not get there (16-25 deg over the trial; -0.3: 11-21 deg), the person never finishes
(no success), no joint past its limits, ``arm_right_7_joint`` (wrist) within 0.02 rad of its limit 17 % of the
trial and ``torso_2_joint`` 66 % (bimanual_reach teleop seed 0: ``arm_left_2_joint`` 51 %).
"""

from __future__ import annotations

import argparse

import numpy as np
import pinocchio as pin


def main(argv=None) -> int:
    from teleassist.robot import load_robot
    from teleassist.scenarios import load_task
    from teleassist.scenarios import task as task_mod
    from teleassist.scenarios.runner import run_trial
    from teleassist.sim.person import Goal

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("mode", choices=("teleop", "shared"))
    ap.add_argument("seed", type=int)
    ap.add_argument("--angle", type=float, default=0.3, help="[rad] about the world z axis")
    args = ap.parse_args(argv)
    task = load_task(args.task)
    robot = load_robot(task.robot)

    def arrays(log):
        return log.arrays() if callable(log.arrays) else log.arrays

    start = arrays(run_trial(task, args.mode, args.seed, robot=robot, duration=0.002, early_stop=False).log)
    Rz = pin.utils.rotate("z", args.angle)
    goal_R = {h: Rz @ start["hand_rot"][0, i] for i, h in enumerate(task.hands)}
    made = []
    original = task_mod.Task.operator

    def operator(self, scene, rng, condition="nominal", *a, **kw):  # the task's person, with rotations in every goal
        op = original(self, scene, rng, condition, *a, **kw)
        op.intent = tuple(Goal(g.positions, g.grasp, g.tolerance, g.via, rotations=goal_R) for g in op.intent)
        op.turns = True
        op.reset()
        made.append(op)
        return op

    task_mod.Task.operator = operator
    try:
        tr = run_trial(task, args.mode, args.seed, robot=robot)
    finally:
        task_mod.Task.operator = original
    log = arrays(tr.log)
    err = [np.degrees(np.linalg.norm(pin.log3(goal_R[h] @ log["hand_rot"][-1, i].T))) for i, h in enumerate(task.hands)]
    q = log["q"]
    nq = q.shape[1]
    lo, hi = robot.model.lowerPositionLimit[-nq:], robot.model.upperPositionLimit[-nq:]
    beyond = max(0.0, float(np.max(q - hi)), float(np.max(lo - q)))
    near = (np.minimum(q - lo, hi - q) < 0.02).mean(axis=0)
    names = list(robot.model.names[1:])[-nq:]
    print(f"{args.task} {args.mode} seed {args.seed}, angle {args.angle} rad: success {tr.metrics['success']}; final "
          f"orientation error {np.round(err, 2).tolist()} deg; submovements {made[0].submovements}; finite torques "
          f"{bool(np.all(np.isfinite(log['tau'])))}; worst excursion past a joint limit {beyond:.2e} rad; near a limit "
          f"(> 5 % of the trial): {({names[j]: round(float(near[j]), 2) for j in np.flatnonzero(near > 0.05)})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
