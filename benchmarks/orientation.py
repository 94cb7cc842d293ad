"""Orientation reproduction on the valve task: Riemannian TP-GMM + pose LQT vs the quaternion as a
Euclidean 4-vector (issue 14's target: the manifold's orientation error >= 30 % below, same run).

Run: ``python3 benchmarks/orientation.py [--seeds 0 1] [--signs continuous|canonical|random]
[--rates recomputed|fine|fine-both]``.

Data: :func:`teleassist.scenarios.oriented.oriented_valve_demonstrations` (8 demos per seed: 4 to train,
4 to test), subsampled to ``--step`` x 0.01 s. Both models have the task file's K, reg and R = r I, the
same frames (robot, valve), the same time-based state sequence over each test demo's duration and start
from the test demo's first state:

- *manifold*: :class:`~teleassist.manifold.ManifoldTPGMM` on ``R^3 x S^3 x R^6`` ([p, q, v, omega]) and
  :class:`~teleassist.control.PoseLQT` (3 linearisation passes);
- *euclidean*: :class:`~teleassist.learn.TPGMM` on ``[p, q, v, dq/dt]`` (14-D) with frames
  ``A = blockdiag(R, L(o), R, L(o))`` (``L(o)`` the quaternion's left-multiplication matrix) and the
  14-D double-integrator LQT; its quaternions renormalised.

``--signs continuous``: quaternions sign-continuous along each demo (the best case for the Euclidean
model); ``canonical``: ``w >= 0`` at every sample, as a rotation-matrix-to-quaternion conversion gives;
``random``: each sample's sign drawn at random (a robustness check, not the target's comparison).
Errors: mean geodesic angle [deg] between the reproduced and the test demo's orientation, over the whole
demo and over the grasp (gripper closed).

``--scenes wide`` (session 7): the wheel also turned about its own axis by U(-90, 90) deg (where the handle
starts on the rim) and the yaw U(-40, 40) deg: the grasp orientation then varies with the valve frame by
large angles (> 100 deg apart in the world over 6 demos, the same grip within 12 deg in the valve frame:
``tests/test_oriented_demos.py``), which is what frames on S^3 are for; the task file's scenes vary the
valve by +-15 / +-10 deg only. Signs: ``canonical`` is the realistic input (a sensor's or a rotation-matrix
conversion's ``w >= 0``, the frames' quaternions too); ``continuous`` is the best case for the Euclidean
model (each demo sign-continuous, every demo on the first demo's hemisphere, the frames' quaternions on the
unrotated frame's: its local quaternions then keep one sign across scenes).

Measured (2026-12-16, session 7; mean geodesic error over the 4 test demos, seeds 0-5 (tuned on none) and
7, 11; ``--seeds 0 1 2 3 4 5 7 11 [--scenes wide] [--signs canonical]``), manifold vs Euclidean, mean
over the 8 seeds, and the per-seed reduction range:

| scenes | signs | manifold [deg] | Euclidean [deg] | reduction | seeds >= 30 % |
|---|---|---:|---:|---:|---:|
| task | continuous (best case) | 9.12 | 8.68 | -5 % (-12..-3) | 0 / 8 |
| task | canonical (realistic) | 9.12 | 10.17 | +10 % (-10..+48) | 1 / 8 |
| wide | continuous (best case) | 18.63 | 19.66 | +5 % (-20..+36) | 1 / 8 |
| wide | canonical (realistic) | 18.63 | 24.52 | +24 % (+3..+56) | 3 / 8 |
| wide, 8 train (not the target's 4) | continuous | 8.30 | 8.85 | +6 % (seeds 0-2) | 0 / 3 |
| wide, 8 train (not the target's 4) | canonical | 8.30 | 15.32 | +46 % (seeds 0-2) | 2 / 3 |

The target (>= 30 %, 4 train / 4 test) is not met in any case as a mean. The realistic case comes closest
(+24 %); with 4 demonstrations over a +-90 deg roll neither model generalises to every test scene (both
about 20-28 deg on seeds 1, 2, 4, 5, 11: the training scenes do not span the test ones); with 8 it does
(about 8 deg) and the realistic case then meets it (+46 %). In the best case the two are equal (within
-5..+6 %): every orientation variation the frames explain is a left multiplication, exactly linear on the
4-vector, so the Euclidean model with consistent signs is a first-order-exact chart of the manifold one.
The manifold model does not depend on the signs at all (the same numbers in every row pair).

Session 15 (``--task valve_turn_pose``: the closed loop's task, its own demonstrations with the grip the operators,
the weld and the metric use, ``GRIP_ROTVEC_DEG`` (-30, 30, -90): the approach turns the hand by ~100 deg; seeds 0-15,
none tuned on; ``--task valve_turn_pose --seeds $(seq 0 15) --signs canonical|continuous``), mean over the 16 seeds:

| task | signs | manifold [deg] | Euclidean [deg] | reduction | reduction over the grasp | seeds >= 30 % |
|---|---|---:|---:|---:|---:|---:|
| valve_turn_pose | canonical (realistic) | 9.61 | 12.15 | +21 % (-27..+55) | +42 % | 4 / 16 |
| valve_turn_pose | continuous (best case) | 9.61 | 8.90 | -8 % | -6 % | 0 / 16 |

Session 7's 8 seeds alone give +30 % in the realistic case (29.9 %, below the target by round-off); the 16 give +21 %: the
target is not met as a mean over the whole demonstration; over the grasp (gripper closed, where the orientation
matters to the weld) the realistic case is 42 % below (9.00 vs 15.42 deg), the best case 6 % above.

Session 6's note (task scenes, continuous signs): seed 0: manifold 8.70 vs Euclidean 8.27 deg, -5 %; seed 1:
10.48 vs 10.15, -3 % (the same numbers today: the default data are unchanged).
The earlier -14..-21 % (9.44 vs 8.27, 12.25 vs 10.15) was a defect of this benchmark, not of the model:
it subsampled the 0.01 s angular velocities (differenced over 0.02 s from 0.2 deg-noisy quaternions,
about 0.25 rad/s rms noise) while the Euclidean model's dq/dt was differentiated on the subsampled grid;
:meth:`~teleassist.scenarios.oriented.OrientedDemonstration.subsampled` now recomputes the rates, so both
models see the same data. ``--rates fine`` reproduces the defect (9.44 vs 8.27, 11.96 vs 10.15);
``--rates fine-both`` gives both models those noisy rates (Euclidean dq/dt = 1/2 [omega; 0] (x) q): 9.44 vs
9.45, 11.96 vs 11.40 -- equal within a few per cent again. With each sample's sign drawn at random
(``--signs random``, a robustness check) the Euclidean model breaks.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def euclidean_demo(d, rates: str = "recomputed", frame_signs: str = "aligned"):
    """The 14-D Euclidean demonstration of ``d``. ``frame_signs``: the sign of each frame's quaternion
    ``o``: ``"aligned"`` to the unrotated valve's (or the identity's) hemisphere, the same for every scene
    (the best case: local quaternions ``o^-1 (x) q`` then keep one sign across scenes whatever the valve's
    rotation); ``"canonical"``: ``w >= 0`` as a rotation-matrix conversion gives."""
    from teleassist.frames import Frame, StateLayout
    from teleassist.learn import Demonstration
    from teleassist.manifold import quat_from_matrix, quat_multiply
    from teleassist.scenarios.valve import base_rotation as valve_base_rotation

    if rates == "fine-both":  # dq/dt = 1/2 [omega; 0] (x) q from the manifold model's rates: the same numbers in both charts
        dq = 0.5 * quat_multiply(np.hstack([d.angular_velocities, np.zeros((d.t.size, 1))]), d.quaternions)
    else:
        dq = np.gradient(d.quaternions, d.t, axis=0)
    states = np.hstack([d.positions, d.quaternions, d.velocities, dq])
    frames = []
    for name, pose in zip(("robot", "valve"), d.poses):
        R = pose.rotation
        o = quat_from_matrix(R)
        if frame_signs == "aligned":
            ref = quat_from_matrix(valve_base_rotation() if name == "valve" else np.eye(3))
            o = o if o @ ref >= 0 else -o
        L = np.column_stack([quat_multiply(o, e) for e in np.eye(4)])
        A = np.zeros((14, 14))
        A[:3, :3], A[3:7, 3:7], A[7:10, 7:10], A[10:, 10:] = R, L, R, L
        b = np.zeros(14)
        b[:3] = pose.translation
        frames.append(Frame(A, b, name=name))
    return Demonstration(d.t, states, frames, layout=StateLayout(1, 7, 2))


#: scene sets: the task file's valve poses (yaw +-15, pitch +-10 deg), or ``wide``: the wheel also turned
#: about its own axis by U(-90, 90) deg (where the handle starts on the rim) and yaw U(-40, 40) deg
SCENES = {"task": {}, "wide": dict(roll_deg=(-90.0, 90.0), yaw_deg=(-40.0, 40.0))}


def run(seed: int, signs: str = "continuous", step: int = 4, n_iter: int = 3, n_train: int = 4,
        rates: str = "recomputed", scenes: str = "task", task_name: str = "valve_turn") -> dict:
    from teleassist.control import PoseLQT, double_integrator, solve_lqt
    from teleassist.learn import TPGMM, time_based
    from teleassist.manifold import ManifoldTPGMM, pose_manifold
    from teleassist.manifold.geometry import S3
    from teleassist.scenarios import load_task
    from teleassist.scenarios.oriented import oriented_valve_demonstrations

    task = load_task(task_name)
    if task.orientation:  # the task's own demonstrations: its nominal grip (the closed loop's, the metric's)
        if scenes != "task":
            raise SystemExit("--scenes wide: only with the valve_turn task's data (a task with orientation has its own)")
        demos = task.oriented_demonstrations(n_train + 4, np.random.default_rng(seed))
    else:
        demos = oriented_valve_demonstrations(task, n_train + 4, np.random.default_rng(seed), **SCENES[scenes])
    q_ref = demos[0].quaternions[0]  # one hemisphere for every demo in the best case

    def sub(d):
        # angular velocities recomputed on the subsampled grid, as the Euclidean model's dq/dt is: both
        # models see the same data (subsampling the 0.01 s rates gave the manifold model 4x noisier ones)
        if rates in ("fine", "fine-both"):  # the defect, for the record: the 0.01 s rates kept, only subsampled
            kw = {f.name: getattr(d, f.name)[::step] if f.name in ("t", "positions", "velocities", "quaternions",
                  "angular_velocities", "grip") else getattr(d, f.name) for f in dataclasses.fields(d)}
            d = type(d)(**kw)
        else:
            d = d.subsampled(step)
        kw = {f.name: getattr(d, f.name) for f in dataclasses.fields(d)}
        if signs == "continuous" and kw["quaternions"][0] @ q_ref < 0:  # continuous in time, one hemisphere across demos
            kw["quaternions"] = -kw["quaternions"]
        if signs == "canonical":
            kw["quaternions"] = kw["quaternions"] * np.where(kw["quaternions"][:, 3:] < 0, -1.0, 1.0)
        elif signs == "random":
            flip = np.random.default_rng(seed + 1000).random(kw["quaternions"].shape[0]) < 0.5
            kw["quaternions"] = kw["quaternions"] * np.where(flip[:, None], -1.0, 1.0)
        return type(d)(**kw)

    demos = [sub(d) for d in demos]
    fs = "aligned" if signs == "continuous" else "canonical"  # frames' quaternions as the data's
    train, test = demos[:n_train], demos[n_train:]
    K, reg, r, dt = task.model.n_components, task.model.reg, task.model.control_weight, task.model.dt * step
    S = S3()
    tpe_tol = TPGMM(K).tol  # the same EM settings for both models (pbdlib's 1e-5 on the mean log-likelihood)
    t0 = time.process_time()
    tpm = ManifoldTPGMM(pose_manifold(1, velocities=True), K, reg=reg, tol=tpe_tol).fit([d.manifold_demonstration() for d in train])
    t_fit_m = time.process_time() - t0
    t0 = time.process_time()
    tpe = TPGMM(K, reg=reg).fit([euclidean_demo(d, rates, fs) for d in train])
    t_fit_e = time.process_time() - t0
    rows = []
    for d in test:
        T = d.t.size
        md, ed = d.manifold_demonstration(), euclidean_demo(d, rates, fs)
        mu, cov = tpm.targets(md.frames, time_based(tpm, T))
        Q = np.linalg.inv(cov)
        plan = PoseLQT(1, dt, T).solve(mu, 0.5 * (Q + np.swapaxes(Q, -1, -2)), r, np.r_[d.positions[0], d.quaternions[0]],
                                       np.r_[d.velocities[0], d.angular_velocities[0]], n_iter=n_iter)
        e_m = np.degrees(S.distance(plan.orientations[:, 0], d.quaternions))
        mu2, Q2 = tpe.targets(ed.frames, time_based(tpe, T))
        p2 = solve_lqt(mu2, Q2, r, ed.states[0], *double_integrator(7, dt))
        qe = p2.zeta[:, 3:7] / np.linalg.norm(p2.zeta[:, 3:7], axis=1, keepdims=True)
        e_e = np.degrees(S.distance(qe, d.quaternions))
        g = d.grip > 0.5
        rows.append((e_m.mean(), e_e.mean(), e_m[g].mean(), e_e[g].mean()))
    m = np.mean(rows, axis=0)
    return dict(seed=seed, manifold=m[0], euclidean=m[1], manifold_grasp=m[2], euclidean_grasp=m[3],
                fit_manifold_s=t_fit_m, fit_euclidean_s=t_fit_e, em_iter=tpm.n_iter)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--signs", choices=("continuous", "canonical", "random"), default="continuous")
    ap.add_argument("--step", type=int, default=4, help="subsampling of the 0.01 s demonstrations")
    ap.add_argument("--train", type=int, default=4, help="training demonstrations (4 test demonstrations)")
    ap.add_argument("--rates", choices=("recomputed", "fine", "fine-both"), default="recomputed",
                    help="angular velocities: recomputed on the subsampled grid (both models, default); fine: the "
                         "0.01 s rates subsampled for the manifold model (the old defect); fine-both: those rates for "
                         "both models (Euclidean dq/dt = 1/2 [omega; 0] q)")
    ap.add_argument("--scenes", choices=tuple(SCENES), default="task",
                    help="task: the task file's valve poses; wide: the wheel turned about its axis U(-90, 90) deg, "
                         "yaw U(-40, 40) deg (large frame rotations)")
    ap.add_argument("--task", default="valve_turn",
                    help="valve_turn (session 7's data: GRASP_TILT_DEG's grip) or a valve task with orientation, e.g. "
                         "valve_turn_pose (Task.oriented_demonstrations: the closed loop's grip)")
    args = ap.parse_args(argv)
    print(f"task: {args.task}; scenes: {args.scenes}; signs: {args.signs}; rates: {args.rates}; step {args.step} x 0.01 s; {args.train} train / 4 test demos per seed\n")
    print("| seed | manifold [deg] | euclidean [deg] | reduction | manifold, grasp | euclidean, grasp | reduction, grasp |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    out = []
    for seed in args.seeds:
        r = run(seed, args.signs, args.step, n_train=args.train, rates=args.rates, scenes=args.scenes, task_name=args.task)
        out.append(r)
        print(f"| {seed} | {r['manifold']:.2f} | {r['euclidean']:.2f} | {1 - r['manifold'] / r['euclidean']:+.0%} "
              f"| {r['manifold_grasp']:.2f} | {r['euclidean_grasp']:.2f} | {1 - r['manifold_grasp'] / r['euclidean_grasp']:+.0%} |",
              flush=True)
    red = 1 - np.mean([r["manifold"] for r in out]) / np.mean([r["euclidean"] for r in out])
    if args.signs == "random":
        print(f"\nrobustness check (random signs; not the target's comparison): manifold {red:+.0%} vs Euclidean")
    else:
        print(f"\ntarget: manifold orientation error >= 30 % below the Euclidean one: {red:+.0%} "
              f"({'met' if red >= 0.30 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
