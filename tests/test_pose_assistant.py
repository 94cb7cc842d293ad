"""The assistant with the hands as poses (issue 14): the pose model (Riemannian TP-GMM), its file, the
pose plans (PoseLQT) through the planner and its workers, the rotational stiffness, and a short closed
loop. One model of the valve task's 8 oriented demonstrations (rng 0) is fitted once for the file."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from teleassist.assistant.model import TaskModel
from teleassist.assistant.planner import Planner
from teleassist.assistant.worker import PlanJob, ProcessPlanning, run_job
from teleassist.errors import InputError
from teleassist.frames import Frame
from teleassist.manifold.geometry import S3
from teleassist.scenarios import list_tasks, load_task
from teleassist.scenarios.oriented import oriented_valve_demonstrations

_S3 = S3()
#: the scenario's task with the hands as poses once it exists (weld15), else valve_turn (a point grasp)
TASK = "valve_turn_pose" if "valve_turn_pose" in list_tasks() else "valve_turn"


def _demos(task, n, seed):
    if hasattr(task, "oriented_demonstrations"):
        return task.oriented_demonstrations(n, np.random.default_rng(seed))
    return oriented_valve_demonstrations(task, n, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def task():
    return load_task(TASK)


@pytest.fixture(scope="module")
def model(task):
    return TaskModel.fit(task, _demos(task, 8, 0))


@pytest.fixture(scope="module")
def tests(task):
    """Three demonstrations in new scenes (rng 100: none of the training scenes)."""
    return _demos(task, 3, 100)


@pytest.fixture(scope="module")
def ranges(model):
    """(k_range, k_rot_range, I_eff) of talos_upper as the assistant computes them [1/s², kg·m²]."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    a = Assistant(model, load_robot("talos_upper"), mode="autonomous", warm_up=False)
    return a.k_range, a.k_rot_range, a.I_eff


def _frames(model, d):
    return [Frame.from_pose(p, layout=model.layout, name=n) for p, n in zip(d.poses, model.frame_names)]


def _state(d, k):
    return np.r_[d.positions[k], d.velocities[k]], np.r_[d.quaternions[k], d.angular_velocities[k]]


def _autonomous_first_tick(model, d):
    """An autonomous assistant on talos_upper in demonstration ``d``'s scene, after its first tick at rest."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="autonomous", warm_up=False)
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    return a


def test_pose_model_fit_save_load(model, tests, ranges, tmp_path):
    assert model.orientation and model.pose_tpgmm.n_components == model.n_components
    # the position marginal is the pose model's positions and linear velocities (same components)
    assert np.array_equal(model.tpgmm.means, model.pose_tpgmm.means[..., [0, 1, 2, 7, 8, 9]])
    assert model.grip.shape == (model.n_components,) and model.grip.max() > 0.9 and model.grip.min() < 0.1
    path = model.save(tmp_path / "pose.npz")
    loaded = TaskModel.load(path)
    assert loaded.orientation
    for a, b in ((loaded.pose_tpgmm.means, model.pose_tpgmm.means), (loaded.pose_tpgmm.covariances, model.pose_tpgmm.covariances),
                 (loaded.pose_tpgmm.priors, model.pose_tpgmm.priors), (loaded.tpgmm.means, model.tpgmm.means),
                 (loaded.time_mean, model.time_mean), (loaded.grip, model.grip)):
        assert np.array_equal(a, b)
    # the loaded model plans the same plan, bit for bit
    d = tests[0]
    zeta, pose = _state(d, 0)
    p1 = Planner(model, ranges[0], 4, ranges[1]).plan(0.0, _frames(model, d), zeta, 0.0, 1.0, 1.0, pose)
    p2 = Planner(loaded, ranges[0], 4, ranges[1]).plan(0.0, _frames(loaded, d), zeta, 0.0, 1.0, 1.0, pose)
    for f in dataclasses.fields(p1):
        assert np.array_equal(getattr(p1, f.name), getattr(p2, f.name)), f.name
    # malformed files: a clear InputError
    z = dict(np.load(path))
    bad = dict(z, pose_means=2.0 * z["pose_means"])
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(InputError, match="unit quaternions"):
        TaskModel.load(tmp_path / "bad.npz")
    missing = {k: v for k, v in z.items() if k != "pose_covariances"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(InputError, match="pose_covariances"):
        TaskModel.load(tmp_path / "missing.npz")
    header = json.loads(str(z["header"]))
    assert header["orientation"] is True


def test_pose_plan_follows_the_rim_in_new_scenes(model, tests, ranges):
    """The whole task planned at once from each new scene's start (the phase rate set to that
    demonstration's pace; open loop: the closed loop's phase and replans do better). Measured on
    valve_turn_pose (its grip turns the wrist by ~90-110 deg on the approach), mean geodesic error over
    the task / at the close / the planned rotation over the grasp against the demonstration's (88-97
    deg): 10.0-10.3 / 5.7-7.2 / within 8.8 deg (valve_turn's old 35 deg grip: 5.7-7.2 / 2.3-5.0 / 6.1)."""
    for d in tests:
        T = d.t.size
        zeta, pose = _state(d, 0)
        rate = model.duration / (d.t[-1] - d.t[0])
        pl = Planner(dataclasses.replace(model, horizon=T), ranges[0], 4, ranges[1])
        p = pl.plan(0.0, _frames(model, d), zeta, 0.0, rate, 1.0, pose)
        assert p.is_pose and p.orientations.shape == (T, 1, 4) and p.alpha.shape == (T - 1, 3)
        err = np.degrees(_S3.distance(p.orientations[:, 0], d.quaternions))
        idx = np.flatnonzero(d.grip > 0.5)
        assert err.mean() <= 13.0
        assert err[idx[0]] <= 10.0  # where the gripper closes
        turn_demo = np.degrees(_S3.distance(d.quaternions[idx[0]], d.quaternions[idx[-1]]))
        turn_plan = np.degrees(_S3.distance(p.orientations[idx[0], 0], p.orientations[idx[-1], 0]))
        assert turn_demo > 70.0 and abs(turn_plan - turn_demo) <= 12.0


def test_rotational_stiffness_from_the_demonstrations(model, tests, ranges):
    """Stiffer in rotation where the demonstrations agree (the grip on the handle: 2 deg of grip noise)
    than where they vary (the way home: 6 deg per demonstration). Measured on valve_turn_pose, trace of
    the plan's first rotational stiffness: 457, 337 1/s² at phases 0.4, 0.5 against 278, 228 at 0.9,
    0.95 (ratio of the means 1.57); every clamped eigenvalue within talos_upper's
    rotational_stiffness_range / I_eff."""
    k_lo, k_hi = ranges[1]
    d = tests[0]
    T = d.t.size
    rate = model.duration / (d.t[-1] - d.t[0])
    pl = Planner(model, ranges[0], 4, ranges[1])
    tr = {}
    for ph in (0.4, 0.5, 0.9, 0.95):
        k = int(ph * (T - 1))
        zeta, pose = _state(d, k)
        pl.forget()
        p = pl.plan(0.0, _frames(model, d), zeta, ph, rate, 1.0, pose)
        eig = np.linalg.eigvalsh(p.K_rot)
        assert eig.min() >= k_lo * (1 - 1e-9) and eig.max() <= k_hi * (1 + 1e-9)
        tr[ph] = float(np.trace(p.K_rot[0]))
    assert (tr[0.4] + tr[0.5]) > 1.3 * (tr[0.9] + tr[0.95])


def test_process_worker_delivers_the_sync_pose_plan(model, tests, ranges):
    """Two jobs (the second re-linearised around the first plan) through the process worker's shared
    buffer and in the caller: the same pose plans, bit for bit."""
    d = tests[1]
    frames = _frames(model, d)
    jobs = []
    for i, k in enumerate((40, 42)):
        zeta, pose = _state(d, k)
        jobs.append(PlanJob(0.02 * i, frames, zeta, 0.1 + 0.002 * i, 1.0, None, 1.0, 0, pose=pose))
    sync = Planner(model, ranges[0], 4, ranges[1])
    expected = [run_job(sync, j).plan for j in jobs]
    worker = ProcessPlanning(Planner(model, ranges[0], 4, ranges[1]))
    try:
        for j, want in zip(jobs, expected):
            worker.submit(j)
            t0, got = time.perf_counter(), None
            while got is None and time.perf_counter() - t0 < 120.0 and worker.alive:
                r = worker.poll(0.0)
                got = None if r is None else r.plan
                time.sleep(0.002)
            assert got is not None, worker.error
            assert got.is_pose
            for f in dataclasses.fields(want):
                assert np.array_equal(np.asarray(getattr(got, f.name)), np.asarray(getattr(want, f.name))), f.name
    finally:
        worker.close()


def test_closed_loop_autonomous_pose(task, model, ranges):
    """A short autonomous run: the hand's orientation follows the plan's (within 1 deg every tick:
    measured <= 0.06 deg), turns from its rest orientation as the demonstrations' approach does, with
    the rotational stiffness within the robot's range; logged per tick."""
    from teleassist.scenarios.runner import run_trial

    trial = run_trial(task, "autonomous", 0, "nominal", model=model, duration=2.5)
    A = trial.log.arrays
    n = A["t"].shape[0]
    assert A["rotation_target"].shape == (n, 1, 4) and A["rotational_stiffness"].shape == (n, 1, 3, 3)
    assert A["u_angular"].shape == (n, 3) and A["rotation_error"].shape == (n, 1)
    assert np.all(A["qp_ok"] == 1.0)
    assert np.max(A["rotation_error"]) <= 1.0
    eig = np.linalg.eigvalsh(A["rotational_stiffness"][:, 0]) / ranges[2]
    assert eig.min() >= ranges[1][0] * (1 - 1e-9) and eig.max() <= ranges[1][1] * (1 + 1e-9)
    q = A["rotation_target"][:, 0]
    assert np.degrees(_S3.distance(q[0], q[-1])) > 10.0  # the approach turns the hand towards the grip


def test_shared_mode_fuses_the_operators_rotation(model, tests):
    """Shared mode: each hand's angular acceleration is the product of the model's N(α_model, Σ̂_α) and
    the operator's N(α_op, σ²/ℓ² I), α_op = k_o log(R_op Rᵀ) − d_o ω, ℓ = ROTATION_LEVER (sharing.fuse's
    formula, once the authority ramp is in); without the operator's rotation, the model's alone."""
    from teleassist.assistant.operator_input import OperatorInput
    from teleassist.assistant.tick import PLAN_FRESH, Assistant
    from teleassist.control.sharing import fuse
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="shared", warm_up=False)
    d = tests[0]
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    t = 0.0
    none = OperatorInput(np.zeros(3), np.eye(3), np.zeros(3), {}, True, True, rotation=None)
    for _ in range(2 * a.replan_ticks):
        alpha_model = a._pose_command(t, PLAN_FRESH, none, np.eye(3)).copy()
    S_model = a._ff_Sa.mean(axis=0)
    R_op = a._hand_rotations[0] @ pin_exp3(np.array([0.0, 0.0, 0.3]))  # the operator turns the hand by 0.3 rad
    for var in (1e-6, 1e6, 4.0):
        op = OperatorInput(np.zeros(3), var * np.eye(3), np.zeros(3), {}, True, True, rotation=(R_op,))
        for _ in range(int(a.model.ramp_time / a.control_dt) + 2):  # the authority ramp in
            alpha = a._pose_command(t, PLAN_FRESH, op, var * np.eye(3))
        k_o, d_o = a.orientation_gains
        a_op = k_o * pin_log3(R_op @ a._hand_rotations[0].T) - d_o * a._pose_now[4:7]
        want = fuse(alpha_model, S_model, a_op, var / a.ROTATION_LEVER**2 * np.eye(3)).u
        assert np.allclose(alpha, want, rtol=1e-9, atol=1e-9)
        if var < 1:
            assert np.allclose(alpha, a_op, atol=1e-3)
        elif var > 1e5:
            assert np.allclose(alpha, alpha_model, atol=1e-3)
        # the next variance starts from no rotation input (its share faded out, the ramp from 0)
        for _ in range(int(0.2 / a.control_dt)):
            a._pose_command(t, PLAN_FRESH, none, np.eye(3))


def pin_exp3(w):
    import pinocchio as pin

    return pin.exp3(w)


def pin_log3(R):
    import pinocchio as pin

    return pin.log3(R)


def test_posture_reference_holds_the_hand_at_the_next_hold(model, tests):
    """Autonomous / shared with a pose model: the QP's posture reference ramps (over POSTURE_RAMP) from
    the default posture to a configuration within the joint limits whose hand is at the next gripper
    change's hold pose (the close's, before the grasp): within 1 cm and 3 deg."""
    import pinocchio as pin

    from teleassist.assistant.pose import pose_frames
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="autonomous", warm_up=False)
    d = tests[0]
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    q, v = robot.q_default, np.zeros(robot.model.nv)
    a.step(0.0, q, v)
    half = a.qp.q_default.copy()
    a.step(a.POSTURE_RAMP, q, v)
    target = a.qp.q_default.copy()
    assert not np.array_equal(target, robot.q_default)
    assert np.all(target >= robot.q_min - 1e-9) and np.all(target <= robot.q_max + 1e-9)
    assert np.allclose(half, robot.q_default)  # the ramp starts from the default posture
    tp = model.pose_tpgmm
    hold = tp.in_world(pose_frames(tp.manifold, a.frames))[int(a.gripper.holds[0])].mean
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, target)
    M = data.oMf[a.hands[0].tool_frame_id]
    assert np.linalg.norm(M.translation - hold[:3]) <= 0.01
    R_hold = pin.Quaternion(hold[6], *hold[3:6]).toRotationMatrix()
    assert np.degrees(np.linalg.norm(pin.log3(R_hold @ M.rotation.T))) <= 3.0


def test_a_command_off_the_welded_handles_plane_towards_the_retract_is_a_leave_not_a_push(model, tests):
    """Assistant._leaving_weld on the learnt pose model in a new scene, the hand at the last gripping
    component (the end of the turn): the retract's component (where the demonstrations go with the
    gripper open, 8 cm along the valve's axis) is a leave; a push along the rim past the demonstrated
    end (the 120-deg person) and one 1 cm off the plane are not (they are the yield's)."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="shared", warm_up=False)
    d = tests[0]
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    means, precisions = a._phase.components_in_world()
    grip = np.asarray(model.grip) > 0.5
    order = np.argsort(model.time_mean)
    held = [k for k in order if grip[k]]
    after = [k for k in order if not grip[k] and model.time_mean[k] > model.time_mean[held[-1]]]
    x = means[held[-1]]
    n = a._held_axes(means)[0]
    assert np.all(np.isfinite(n))
    retract = means[max(after, key=lambda k: abs(n @ (means[k] - x)))]  # (the first is the release hold, on the plane)
    assert abs(n @ (retract - x)) > 0.05  # the retract is off the plane
    assert a._leaving_weld(retract, x, means, precisions)
    past = x + 1.5 * (x - means[held[-2]])
    past = past - n * (n @ (past - x))  # on the plane, along the turn
    assert not a._leaving_weld(past, x, means, precisions)
    assert not a._leaving_weld(x + 0.01 * n, x, means, precisions)
    assert not a._leaving_weld(x + 0.01 * np.sign(n @ (retract - x)) * n, x, means, precisions)
    # the 120-deg person's device 3 cm off the plane on the side away from the retract is still a push
    assert not a._leaving_weld(past - 0.03 * np.sign(n @ (retract - x)) * n, x, means, precisions)
    # ...and 2.5 cm off it on the retract's side (other_intent seed 3's person, 2.4 cm): less than halfway to the retract
    assert not a._leaving_weld(past + 0.025 * np.sign(n @ (retract - x)) * n, x, means, precisions)
    # the way back to the pre-grasp / the retract, 6 cm off the plane there (the pulling person): a leave
    assert a._leaving_weld(x + 0.06 * np.sign(n @ (retract - x)) * n, x, means, precisions)


def test_a_welded_hand_at_the_releases_orientation_has_reached_the_hold_whatever_its_position(model, tests):
    """Assistant._release_orientation (teleassist.assistant.held) on the learnt model in a new scene: the
    gripper closed, the release awaited, the hand's orientation moved from the grasp's (the grasp hold's
    world orientation) to the release hold's and 15° past it along the same turn: not reached at the
    grasp nor a third of the way, reached at the release's orientation and past it, and the gripper's
    ``orientation_at_hold`` follows it; the gripper open, nothing is reached. (Why: in scenes away from
    the demonstrations the position marginal's release hold lies 10–15° further along the rim than the
    pose model's own, and the gripper's pull dragged the welded valve there, past its tolerance.)"""
    a = _autonomous_first_tick(model, tests[0])
    g = a.gripper
    assert list(g.after) == [1.0, 0.0]  # a close, then the release
    g.next = 0
    q_grasp = a._hold_component().mean[3:7].copy()
    g.closed, g.next = True, 1
    q_release = a._hold_component().mean[3:7].copy()
    turn = _S3.log(q_grasp, q_release)  # [rad] world rotation vector from the grasp's orientation to the release's
    assert np.degrees(np.linalg.norm(turn)) > 60.0

    def reached(q):
        a._pose_now = np.concatenate([q, np.zeros(3)])
        return a._release_orientation()

    assert not reached(q_grasp)  # the wait starts at the grasp
    assert not reached(_S3.exp(q_grasp, turn / 3.0))
    assert reached(q_release) and g.orientation_at_hold
    assert reached(_S3.exp(q_release, np.radians(15.0) * turn / np.linalg.norm(turn)))
    g.closed = False
    assert not reached(q_release) and not g.orientation_at_hold


def test_while_the_models_release_waits_for_the_operator_the_held_hand_keeps_the_plans_orientation(model, tests):
    """Shared mode, the gripper closed and the model's own release waiting for the operator
    (``_release_held``, no yield): the orientation reference is the plan's (at the held phase: the
    release's), not the hand's own (which let the position plan drag the welded valve on to 105-110°,
    valve_turn_pose shared out_of_range, session 17); once the model yields, the hand's own (damped)."""
    from teleassist.assistant.operator_input import OperatorInput
    from teleassist.assistant.tick import PLAN_FRESH, Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="shared", warm_up=False)
    d = tests[0]
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    turned = _S3.exp(a.plan.orientations[:, 0], np.array([0.0, 0.0, np.radians(30.0)]))  # the plan 30° away
    a.plan = dataclasses.replace(a.plan, orientations=turned[:, None, :])
    none = OperatorInput(np.zeros(3), np.eye(3), np.zeros(3), {}, True, False, rotation=None)
    a.gripper.closed, a._release_held = True, True
    a._pose_command(0.0, PLAN_FRESH, none, None)
    assert a._pose_log[3][0] == pytest.approx(30.0, abs=2.0)  # [deg] hand to target: the plan's
    a.yielded = True
    a._pose_command(0.0, PLAN_FRESH, none, None)
    assert a._pose_log[3][0] == pytest.approx(0.0, abs=1e-6)  # yielded: where the hand is


def test_once_yielded_with_a_welded_valve_the_hands_orientation_turns_with_its_position_about_the_axis(model, tests):
    """Shared mode, the model yielded with the handle held (the 120° operator): the orientation command
    turns the hand about the valve's axis (n̂, through the centre the gripping components' circle gives,
    within 1.5 cm of the scene's valve axis) as the commanded linear acceleration moves it along the
    rim, α = n̂ (n̂·(r⊥ × u)) / |r⊥|² (averaged over the replan's ticks as the plan's feedforward is);
    without the hands' motion (before this change) it was 0: the hand's rotation held against the
    turn while the position goal moved along the rim, and the welded valve stalled at 84-98° on a
    wrist stop (valve_turn_pose shared other_intent, session 17)."""
    from teleassist.assistant.held import turn_with_held
    from teleassist.assistant.operator_input import OperatorInput
    from teleassist.assistant.tick import PLAN_FRESH, Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode="shared", warm_up=False)
    d = tests[0]
    a.set_frames(dict(zip(model.frame_names, d.poses)))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    means = a._phase.components_in_world()[0]
    axes = a._held_axes(means)
    centre = a._held_centres(means, axes)[0]
    valve = d.poses[list(model.frame_names).index("valve")]
    n = axes[0]
    assert abs(float(n @ valve.rotation[:, 2])) > 0.99
    off = centre - valve.translation  # across the axis within 1.5 cm (along it: the handle's plane, not the wheel's)
    assert np.linalg.norm(off - float(n @ off) * n) < 0.015
    r = np.cross(n, [1.0, 0.0, 0.0])
    r *= 0.1 / np.linalg.norm(r)
    x, xd = centre + r, np.zeros(3)
    u = 2.0 * np.cross(n, r) / 0.1  # [m/s²] 2 m/s² along the rim
    none = OperatorInput(np.zeros(3), np.eye(3), np.zeros(3), {}, True, False, rotation=None)
    a.gripper.closed, a.yielded = True, True
    a.tick = 10 * a.replan_ticks  # past the first plan's fade-in
    a._ff_a = None  # the feedforward's moving average restarted (its other slots 0)
    a._pose_command(0.0, PLAN_FRESH, none, None)
    assert np.abs(a._pose_log[2]).max() < 1e-9  # the hand's rotation alone: held where it is
    a._ff_a = None
    a._pose_command(0.0, PLAN_FRESH, none, None, (x, xd, u, means))
    alpha = a._pose_log[2]
    expected = turn_with_held(x, xd, u, centre[None], axes)[1] / a.replan_ticks
    assert float(n @ expected) == pytest.approx(20.0 / a.replan_ticks, rel=1e-9)  # 2 m/s² over 0.1 m: 20 rad/s²
    assert alpha == pytest.approx(expected, abs=1e-9)


def test_a_welded_hand_whose_release_wait_timed_out_is_released_where_it_is(model, tests):
    """A pose model holding the valve, the release awaited and its wait at the phase limit timed out
    (the hand could not reach the release's hold: a wrist on its stop): the release is due where the
    hand is, whatever the position marginal says there (grip / far), not carried on holding into the
    retract (whose plan dragged the welded wheel back: valve_turn_pose shared scripted_nominal plain
    seed 4, 86.8° -> 46.7°); before the timeout the positions decide as before."""
    a = _autonomous_first_tick(model, tests[0])
    g = a.gripper
    g.closed, g.next, g.orientation_at_hold = True, 1, False
    g.waited = 0.5 * g.wait_timeout
    assert a._pose_wanted(True) is None and a._pose_wanted(None) is None  # holding on: not the next change
    g.waited = g.wait_timeout
    assert g.release_timed_out()
    assert a._pose_wanted(True) is False and a._pose_wanted(None) is False
    g.closed, g.next = False, 0  # open, a close awaited: a timed-out wait decides nothing here
    assert not g.release_timed_out() and a._pose_wanted(None) is None


def _angle_between(Ra, Rb):
    return float(np.linalg.norm(pin_log3(Ra @ Rb.T)))


def _on_the_valve_scene(model, tests, mode):
    """An Assistant (talos_upper, ``mode``) on the first test scene after one tick at the default
    posture: (assistant, robot, q, v, its hand's name, the components' world means), the valve's
    handle with its axis n̂ (checked)."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    a = Assistant(model, robot, mode=mode, warm_up=False)
    a.set_frames(dict(zip(model.frame_names, tests[0].poses)))
    q, v = robot.q_default, np.zeros(robot.model.nv)
    a.step(0.0, q, v, None)
    means, _ = a._phase.components_in_world()
    assert np.all(np.isfinite(a._held_axes(means)[0]))  # the valve's handle has its axis n̂
    return a, robot, q, v, a.hands[0].name, means


def test_a_teleoperated_welded_hand_is_held_in_orientation_where_it_is_and_its_engaged_lead_is_bounded(model, tests):
    """Teleop with a pose model, the hand welded to the valve's handle (its gripper closed on a held
    object with a constrained direction n̂): with the clutch released (or the link down) its
    orientation target is the hand's rotation (within 1e-9 rad) from the first tick of the hold on,
    not the last command 57° ahead; engaged with the device 57° ahead, the target leads the hand by
    at most θ_max = (d_o / k_o) ω_max (0.4 rad at 100 / 20 / 2 rad/s, Assistant.rotation_lead_bound).
    Why: session 19's trace, valve_turn_pose teleop other_intent plain seed 3, the re-indexing person
    at the arm's stops: a target 51–61° ahead of the stalled hand turned the welded wheel back."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, robot, q, v, h, means = _on_the_valve_scene(model, tests, "teleop")
    R_hand = a._hand_rotations[0].copy()
    ahead = pin_exp3(np.array([0.0, 0.0, 1.0])) @ R_hand  # 57° ahead (world z)
    k_o, d_o = a.orientation_gains
    theta = d_o / k_o * a.max_angular_speed
    assert theta == pytest.approx(20.0 / 100.0 * 2.0, rel=1e-12)
    # released: the welded hand held where it is, in orientation too
    a._last_grasp = {h: True}
    a.rotation_target[0] = ahead.copy()
    a._rotation_at_ref[0] = False
    a._held_hold = None
    x = a.hand_state(q, v)[:3].copy()
    released = OperatorCommand.with_variance(0.001, {h: HandCommand(x, rotation=ahead, grasp=True)}, 1e-4, engaged=False)
    for k in range(3):
        a.step(0.001 * (k + 1), q, v, released, holding={h: True})
        assert _angle_between(a.rotation_target[0], a._hand_rotations[0]) < 1e-9
    # link down: the same hold
    a.rotation_target[0] = ahead.copy()
    a._held_hold = None
    a.step(0.004, q, v, None, holding={h: True})
    assert _angle_between(a.rotation_target[0], a._hand_rotations[0]) < 1e-9
    # engaged, the device 57° ahead of a hand that does not follow: the lead saturated at θ_max
    a.rotation_target[0] = ahead.copy()
    engaged = OperatorCommand.with_variance(0.005, {h: HandCommand(x, rotation=ahead, grasp=True)}, 1e-4, engaged=True)
    for k in range(5):
        a.step(0.005 + 0.001 * k, q, v, engaged, holding={h: True})
        lead = _angle_between(a.rotation_target[0], a._hand_rotations[0])
        assert lead <= theta * (1 + 1e-9), (k, lead)
    assert lead >= theta * (1 - 1e-9)  # saturated, not dropped: the law still turns the hand towards the device
    # ...along the same geodesic: the lead's axis is the device's
    w = pin_log3(a.rotation_target[0] @ a._hand_rotations[0].T)
    assert np.allclose(w / np.linalg.norm(w), [0.0, 0.0, 1.0], atol=1e-6)
    assert a.rotation_lead_bound == theta


def test_a_yielded_welded_hand_that_the_operator_lets_go_is_held_where_it_is(model, tests):
    """Shared mode, the model yielded to the operator with the valve's handle held (gripper closed,
    a constrained direction n̂), the goal g = μ_φ + e_Y following the operator; the person's last
    commanded position 10 cm off the hand (off the handle's rim: the reacting person's device lags
    the welded hand). With the clutch released (and with the link down) the yielded goal goes to the
    hand's position at the input's end, at goal_speed (0.25 mm per 1 ms tick), and stays there within
    1e-9 m; not at the last commanded position, towards whose nearest rim point the spring turned the
    welded wheel back with the phase held (grasp20's faster grasp, valve_turn_pose shared out_of_range
    plain seed 3: 110° -> 3° in 5 s). Engaged again, the goal follows the operator as before."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, robot, q, v, h, means = _on_the_valve_scene(model, tests, "shared")
    x = a.hand_state(q, v)[: a.D].copy()
    far = x + np.array([0.0, 0.06, -0.08])  # 10 cm off the hand
    mu = a._nominal_at(a.phase)[0].reshape(a.D)
    a.gripper.closed, a.yielded = True, True
    a._last_grasp = {h: True}
    a.last_op_position = far.copy()
    a.disagreement.offset = far - mu  # the goal had followed the operator there
    dt, speed = a.control_dt, a.disagreement.s.goal_speed
    released = OperatorCommand.with_variance(0.0, {h: HandCommand(far, grasp=True)}, 1e-4, engaged=False)
    t, gaps = 0.0, []
    n = int(math.ceil(0.1 / (speed * dt))) + 20
    for k in range(n):
        t += dt
        a.step(t, q, v, released if k < n // 2 else None, holding={h: True})  # clutch released, then the link down
        g = a._nominal_at(a.phase)[0].reshape(a.D) + a.disagreement.offset
        gaps.append(float(np.linalg.norm(g - x)))
        assert a.yielded and a.gripper.closed
    assert gaps[0] == pytest.approx(0.1 - speed * dt, abs=1e-9)  # moving to the hand at goal_speed
    assert all(b <= a_ + 1e-12 for a_, b in zip(gaps, gaps[1:]))
    assert gaps[-1] < 1e-9  # held where the hand was when the input ended
    # engaged again: the hold is over (the goal follows the operator's command as before)
    engaged = OperatorCommand.with_variance(t, {h: HandCommand(far, grasp=True)}, 1e-4, engaged=True)
    for k in range(5):
        t += dt
        a.step(t, q, v, engaged, holding={h: True})
    assert a._yield_hold is None


def test_out_of_range_the_models_grasp_orientation_is_the_scenes_grip(task, model):
    """The grip as a task parameter (Assistant.set_frames(frames, orientations), assistant.pose.GripFrame,
    grip_pose_model): out of the demonstrated range (plain scenes 0-3 of scene.out: the scene's grip rolled 20
    or 40 deg about the handle's axis, which no demonstrated scene needs), the hold component's world mean (the
    product of the frames' Gaussians at the close) is within 5 deg of the scene's grip, and within 5 deg of
    it about the other axes (the swing; on main 5f3e319: 21-41 deg, the demonstrations' roll 0 held by every
    frame, and the robot frame's regression swinging it 7.5-8.4 deg); the hold's position stays the handle's
    (within 1 cm). In range (roll 0) the grip is the identity: the same model object and the same hold,
    bit for bit, as without orientations."""
    import pinocchio as pin

    from teleassist.assistant.pose import grip_pose_model
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot
    from teleassist.scenarios.metrics import rotation_angle, swing_angle
    from teleassist.scenarios.oriented import grip_orientations, grip_roll, grip_rotation
    from teleassist.scenarios.valve import make_valve

    if TASK != "valve_turn_pose":
        pytest.skip("needs valve_turn_pose")
    robot = load_robot(task.robot)

    def hold(scene, orientations):
        a = Assistant(model, robot, mode="autonomous", warm_up=False)
        a.set_frames(dict(scene.frames), orientations)
        a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
        return a, a._hold_component().mean

    for seed, roll in ((0, 20.0), (1, 40.0), (2, 20.0), (3, 40.0)):
        scene = task.sample_scene(np.random.default_rng(seed), "out")
        assert np.degrees(grip_roll(task, scene)) == pytest.approx(roll)
        _, m = hold(scene, grip_orientations(task, scene))
        R, R_s = pin.Quaternion(m[6], *m[3:6]).toRotationMatrix(), grip_rotation(task, scene, 0.0)
        axis = scene.pose("valve").rotation[:, 2]
        assert np.degrees(rotation_angle(R, R_s)) <= 5.0, seed
        assert np.degrees(swing_angle(R, R_s, axis)) <= 5.0, seed
        assert np.linalg.norm(m[:3] - make_valve(task, scene).handle_point(0.0)) <= 0.01, seed
    for seed in (0, 1):
        scene = task.sample_scene(np.random.default_rng(seed), "in")
        assert grip_roll(task, scene) == 0.0
        a, m = hold(scene, grip_orientations(task, scene))
        assert grip_pose_model(model.pose_tpgmm, a.frames, model.grip) is model.pose_tpgmm
        _, m0 = hold(scene, None)
        assert np.array_equal(m, m0), seed


def test_a_close_not_made_with_the_hands_at_its_hold_times_out_as_the_positions_wait_does(task, model):
    """Assistant._close_wait_at_hold: the positions' wait for a close (ModelGripper.pull) runs and times out
    only while the hands are not at the hold (it restarts at m2_hold <= 1), so before this hands at the
    hold's position whose close another test held (a pose model's orientation test, HOLD_ROTATION_SIGMA)
    waited for ever, the phase held at the close (session 21's out-of-range evaluation with the grip frames:
    3 of 20 never grasped, the phase at 0.372). Now, at the close's phase limit with the hands at the hold
    (m2_hold <= 1), after the gripper's wait_timeout (3 s) the wait has timed out (gripper.waited): the
    gripper is at the hold (at_hold, whatever the orientation) and the phase limit is lifted; a shorter
    hold, or the hands not at the hold, changes nothing."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot

    if TASK != "valve_turn_pose":
        pytest.skip("needs valve_turn_pose")
    robot = load_robot(task.robot)
    scene = task.sample_scene(np.random.default_rng(0), "out")
    a = Assistant(model, robot, mode="autonomous", warm_up=False)
    a.set_frames(dict(scene.frames))
    a.step(0.0, robot.q_default, np.zeros(robot.model.nv))
    g = a.gripper
    assert not g.closed and g.next < len(g.changes) and bool(g.after[g.next])
    limit = g.phase_limit
    a._phase.phase = limit  # the phase at the close's limit
    assert g.waiting(a.phase) and g.waited == 0.0
    n = int(round(g.wait_timeout / a.control_dt))
    for _ in range(n - 1):
        a._close_wait_at_hold(0.5)  # the hands at the hold's position, the close not made
    assert g.waited == 0.0 and g.phase_limit == limit and not g.at_hold(9.0)
    a._phase.phase = limit - 0.01  # the phase leaves the limit: the wait starts again
    a._close_wait_at_hold(0.5)
    a._phase.phase = limit
    # the hands hovering on the hold's 1-sigma boundary (session 22's evaluation: m2_hold 0.78-1.0 and back
    # above 1 every few hundred ms): one wait over both, timed out after 3 s at the limit in all
    ticks = 0
    while g.waited < g.wait_timeout and ticks < 2 * n:
        a._close_wait_at_hold(0.8 if (ticks // 150) % 2 == 0 else 1.2)
        ticks += 1
    assert n - 1 <= ticks <= n + 1  # 3 s at the limit (within a tick's round-off): timed out
    assert g.at_hold(9.0) and g.phase_limit == 1.0


def test_hands_waiting_for_a_close_at_its_phase_limit_are_held_at_the_grip_frame_s_hold_orientation(task, model):
    """Assistant._pose_command / _hold_rotation_m2 with a rolled grip (a scene out of range): while the close waits at
    its phase limit (the gripper open, its next change a close, the phase at that close's limit) the hands'
    orientation reference is the grip frame's own orientation of the close's hold component
    (_close_hold_orientation: within 2 deg of the scene's grip), with no angular velocity or feedforward, and the
    close's orientation test is centred there. Before, the reference was the plan's, which drifted there 4.6-5.7 deg
    off the hold's product mean (itself 3.9-4.7 deg off the grip in swing), and the hands followed: plain seeds 0-9
    grasped 4.4-5.8 deg from the scene's grip (session 23). Off the limit the plan's reference stays."""
    from teleassist.assistant.tick import Assistant
    from teleassist.robot import load_robot
    import pinocchio as pin

    from teleassist.scenarios.oriented import grip_orientations, grip_rotation

    if TASK != "valve_turn_pose":
        pytest.skip("needs valve_turn_pose")
    robot = load_robot(task.robot)
    scene = task.sample_scene(np.random.default_rng(0), "out")
    a = Assistant(model, robot, mode="autonomous", warm_up=False)
    a.set_frames(dict(scene.frames), grip_orientations(task, scene))
    q, v = robot.q_default, np.zeros(robot.model.nv)
    a.step(0.0, q, v)
    g = a.gripper
    assert not g.closed and g.next < len(g.changes) and bool(g.after[g.next])
    R_grip = grip_rotation(task, scene, 0.0)  # the scene's grip, the valve at rest

    def off(qxyzw):  # [deg] from the scene's grip
        R = pin.Quaternion(np.asarray(qxyzw, float)).normalized().toRotationMatrix()
        return math.degrees(np.linalg.norm(pin.log3(R.T @ R_grip)))

    assert off(a._hold_component().mean[3:7]) > 3.0  # the product's hold: the other frames' swing
    assert off(a._pose_log[0][0]) > 10.0  # the phase at 0: the plan's reference, the hand far from the hold
    a._phase.phase = g.phase_limit  # the phase at the close's limit
    a.step(0.001, q, v)
    assert g.waiting(a.phase) and not g.closed
    assert off(a._pose_log[0][0]) < 2.0  # the reference: the grip frame's hold orientation
    # the close's test is centred there: a hand at it passes whatever the product's mean says
    a._pose_now[:4] = a._pose_log[0][0]
    assert a._hold_rotation_m2() < 1e-12


def test_after_a_leave_of_the_weld_the_engagements_commands_are_no_evidence_for_the_yield_nor_move_its_goal(model, tests):
    """Shared mode, the valve's handle welded (gripper closed, n̂), the operator engaged: once a command
    has been a leave of the weld (Assistant._leaving_weld, the person going for the pre-grasp), the
    commands of that engagement that are not themselves a leave (the person's device back between
    1.8 and 4 cm off the plane, at rest with its index following the hand) give the disagreement no
    evidence (z² not counted, CUSUM 0) and do not move a yielded goal (e_Y kept within 1e-12 m);
    after a clutch release the next engagement's commands count again, as before. Why: on 2c62f45,
    valve_turn_pose shared out_of_range plain seed 1, the same commands between the leaves counted
    (CUSUM 0 -> 5.5 in 0.6 s after each leave's reset), the model yielded and the goal following them
    turned the wheel back from 82 to 12 deg. (The leave's own geometry: the test of _leaving_weld above.)"""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, robot, q, v, h, means = _on_the_valve_scene(model, tests, "shared")
    x = a.hand_state(q, v)[: a.D].copy()
    n = a._held_axes(means)[0]
    cmd = x + 0.1 * n + np.array([0.0, 0.05, 0.0])  # far from the model's components at this phase: z² > 0
    leaves = {"now": True}
    a._leaving_weld = lambda *args: leaves["now"]
    a.gripper.closed = True
    a._last_grasp = {h: True}
    dt, t = a.control_dt, 0.0

    def tick(engaged=True):
        nonlocal t
        t += dt
        c = OperatorCommand.with_variance(t, {h: HandCommand(cmd, grasp=True)}, 1e-4, engaged=engaged)
        a.step(t, q, v, c, holding={h: True})

    for _ in range(3):  # the leave
        tick()
    assert a.disagreement.cusum == 0.0 and not a.disagreement.evidence
    leaves["now"] = False  # the same engagement, the command no longer a leave by itself
    for _ in range(50):
        tick()
        assert not a.disagreement.evidence and a.disagreement.cusum == 0.0 and not a.yielded
    # yielded (by an earlier engagement's evidence): the goal offset is kept, not moved towards the command
    a.yielded = True
    e0 = a.disagreement.offset.copy()
    for _ in range(20):
        tick()
        assert np.abs(a.disagreement.offset - e0).max() < 1e-12
    # the clutch released and pressed again: a new engagement, its commands count (and move the goal)
    a.yielded = False
    tick(engaged=False)
    for _ in range(20):
        tick()
    assert a.disagreement.evidence and a.disagreement.cusum > 0.0
    a.yielded = True
    e1 = a.disagreement.offset.copy()
    tick()
    assert np.abs(a.disagreement.offset - e1).max() > 1e-6
