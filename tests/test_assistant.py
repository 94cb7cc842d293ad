"""The assistant end to end: learning, planning, impedance, sharing, in the headless simulator.

Closed-loop trials are short (a few seeds, one trial per behaviour) to keep CI fast; the
evaluation with 20 seeds per cell is ``teleassist evaluate`` / ``benchmarks/assist.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleassist.assistant import Assistant, TaskModel
from teleassist.errors import InputError
from teleassist.robot import load_robot
from teleassist.scenarios import load_task
from teleassist.scenarios.demofile import demonstrations_from_log, load_demonstrations, save_demonstrations
from teleassist.scenarios.runner import fit_model, run_trial


def _torques_within_limits(log, robot):
    tau = np.asarray(log["tau"])
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= robot.tau_max[None, :] * (1 + 1e-9))


@pytest.fixture(scope="module")
def valve_autonomous(valve, talos, valve_model):
    return run_trial(valve, "autonomous", 0, robot=talos, model=valve_model)


def test_autonomous_valve_turn_reaches_the_target_angle_of_the_valve_joint(valve_autonomous, valve, talos):
    m = valve_autonomous.metrics
    log = valve_autonomous.log
    angle = np.degrees(np.asarray(log["valve_angle"]))
    # the valve's own joint angle decides (not the hand's path): within the task's 15° tolerance
    assert m["success"], m
    assert abs(angle[-1] - m["target_deg"]) <= valve.reader.number("success", "turn_tolerance_deg")
    assert angle[-1] > 60.0  # it really turned
    _torques_within_limits(log, talos)
    assert m["qp_fallbacks"] == 0


def test_valve_is_grasped_then_released_and_the_wrist_force_stays_bounded(valve_autonomous, valve):
    log = valve_autonomous.log
    right = log.header["hands"].index("right")
    held = np.asarray(log["grasped"])[:, right]
    assert held.any() and not held[-1]  # grasped during the turn, released at the end
    first, last = np.flatnonzero(held)[[0, -1]]
    angle = np.asarray(log["valve_angle"])
    assert abs(angle[first]) < 1e-3 and abs(angle[last] - angle[-1]) < 1e-3  # turns only while held
    assert valve_autonomous.metrics["peak_force"] <= valve.reader.number("success", "max_force")


def test_commands_are_smooth_and_the_grasp_gentle_in_closed_loop(valve_autonomous, valve):
    """Issue 12, items 3-4, on the autonomous trial: stiffness changes ≤ 5 % per tick, torque steps
    ≤ 5 N·m per tick outside 50 ms of a grasp or release, the grasp closes on a hand slower than
    0.02 m/s without being refused, and the force at the grasp stays within 3× what the turn needs
    (stiction / radius = 6 N)."""
    m = valve_autonomous.metrics
    assert m["max_stiffness_change"] <= 0.05, m
    assert m["max_torque_step"] <= 5.0, m
    assert m["grasp_speed"] <= 0.02, m
    assert m["grasp_refusals"] == 0, m
    turn_force = valve.object["stiction"] / valve.object["radius"]
    assert m["grasp_force"] <= 3.0 * turn_force, m


def test_stiffness_from_the_lqt_is_compliant_along_the_demonstrations_variance():
    """Riccati gains of the multi-frame LQT for an anisotropic covariance (minimal intervention):
    the impedance's eigenvectors are the covariance's, in reversed order."""
    from teleassist.control.impedance import impedance_from_gains
    from teleassist.control.lifted import double_integrator
    from teleassist.control.lqt import solve_lqt

    rng = np.random.default_rng(4)
    V, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Sigma_x = (V * np.array([1e-4, 1e-3, 1e-2])) @ V.T  # std 1 cm, 3 cm, 10 cm
    T, dt = 200, 0.01
    Q = np.zeros((T, 6, 6))
    Q[:, :3, :3] = np.linalg.inv(Sigma_x)
    Q[:, 3:, 3:] = np.eye(3) * 1e-2
    A, B = double_integrator(3, dt)
    plan = solve_lqt(np.zeros((T, 6)), Q, 0.05, np.zeros(6), A, B)
    imp = impedance_from_gains(plan.gains[0], 1.0, 1e5)
    w, U = np.linalg.eigh(imp.stiffness)
    for i in range(3):
        assert abs(U[:, 2 - i] @ V[:, i]) > 0.99
    assert w[2] > 2 * w[1] > 4 * w[0]


def test_closed_loop_stiffness_stays_in_the_robot_safe_range(valve_autonomous, talos):
    K = np.asarray(valve_autonomous.log["stiffness"])[:, 0]  # (N, 3, 3) [N/m]
    k_min, k_max = talos.stiffness_range
    eig = np.linalg.eigvalsh(K)
    assert eig.min() >= k_min * (1 - 1e-6) and eig.max() <= k_max * (1 + 1e-6)
    assert eig.max() - eig.min() > 0.3 * (k_max - k_min)  # it does vary along the task


def test_shared_mode_succeeds_with_a_noisy_delayed_operator(valve, talos, valve_model):
    trial = run_trial(valve, "shared", 1, "scripted_noisy_delayed", robot=talos, model=valve_model)
    assert trial.metrics["success"], trial.metrics
    log = trial.log
    assert np.nanmax(np.asarray(log["authority"])) > 0.05  # the operator did share authority
    _torques_within_limits(log, talos)


def test_dropout_goes_autonomous_and_authority_returns_without_a_jump(valve, talos, valve_model):
    trial = run_trial(valve, "shared", 2, "scripted_dropout", robot=talos, model=valve_model)
    log = trial.log
    t = np.asarray(log["t"])
    up = np.asarray(log["link_up"], dtype=bool)
    auth = np.asarray(log["authority"])
    down = ~up
    assert down.any() and up.any()
    assert np.all(auth[down] == 0.0)  # link down → autonomous
    # after the link returns, authority ramps in over ramp_time: the tick-to-tick change of the
    # operator's share of the command is bounded by (dt / ramp) · ‖Λ‖ · ‖u_op − u_model‖ + model change
    back = np.flatnonzero(up[1:] & down[:-1]) + 1
    assert back.size == 1
    k = back[0]
    ramp = valve.sharing.ramp_time
    dt = float(np.median(np.diff(t)))
    share = np.asarray(log["operator_share"])
    gap = np.asarray(log["u_operator"]) - np.asarray(log["u_model"])
    window = slice(k, k + int(ramp / dt))
    jumps = np.linalg.norm(np.diff(share[k - 1 : window.stop], axis=0), axis=1)
    bound = dt / ramp * np.nanmax(np.linalg.norm(gap[window], axis=1)) + np.nanmax(
        np.linalg.norm(np.diff(np.asarray(log["u_operator"])[window], axis=0), axis=1)
    )
    assert jumps.max() <= bound + 1e-9
    assert auth[k] < 0.05 and auth[min(k + int(ramp / dt), len(t) - 1)] > auth[k]
    assert trial.metrics["success"], trial.metrics


def test_bimanual_autonomous_takes_both_handles_and_lifts_the_box(bimanual, talos):
    trial = run_trial(bimanual, "autonomous", 1, robot=talos)
    m = trial.metrics
    assert m["success"], m
    log = trial.log
    assert np.asarray(log["grasped"])[-1].all()
    # the torso takes part (whole body): its joints move by more than a degree
    q = np.asarray(log["q"])
    torso = [talos.joint_names.index(n) for n in ("torso_1_joint", "torso_2_joint")]
    assert np.max(np.abs(q[:, torso] - q[0, torso])) > math.radians(1.0)
    _torques_within_limits(log, talos)


def test_phase_waits_for_a_held_up_hand(valve, talos, valve_model):
    """A hand that cannot move (the robot is held at its start) does not make the plan run away:
    the loose approach may go by at full speed, then the phase creeps on at min_rate, and the
    gripper never closes away from the handle."""
    scene = valve.sample_scene(np.random.default_rng(0))
    a = Assistant(valve_model, talos, mode="autonomous")
    a.set_frames(scene.frames)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    seconds = 6.0
    for k in range(int(seconds / 1e-3)):
        out = a.step(k * 1e-3, q, v)
        assert not out.grasp["right"]  # never closes the gripper away from the handle
    clock_phase = seconds / valve_model.duration  # where the clock alone would be (0.76)
    assert a.phase < 0.6 * clock_phase
    assert a.rate <= valve_model.min_rate + 1e-12


def test_a_teleop_close_holds_the_hand_still_until_it_is_at_rest_for_at_most_grasp_brake(valve, talos, valve_model):
    """Teleop: a close request while the operator's command moves on at 0.1 m/s (a script that closes
    and turns at once; with tremor the hand never came to rest and the close was never carried out)
    holds the hand where the request found it: the command fades to the spring at that point (0 for
    a hand at rest there) within the 0.1 s clutch ramp, and is the operator's again after
    grasp_brake (0.3 s) without a grasp."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    scene = valve.sample_scene(np.random.default_rng(0))
    a = Assistant(valve_model, talos, mode="teleop", warm_up=False)
    a.set_frames(scene.frames)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    x = a.hand_state(q, v)[:3].copy()
    vel = np.array([0.0, 0.1, 0.0])  # [m/s]

    def cmd(t, close):
        return OperatorCommand.with_variance(t, {"right": HandCommand(position=x + vel * t, velocity=vel, grasp=close)}, 1e-4)

    for k in range(200):  # 0.2 s of the operator's motion, open
        out = a.step(k * 1e-3, q, v, cmd(k * 1e-3, False), holding={"right": False})
    u_free = float(np.linalg.norm(out.internals["u_command"]))
    assert u_free > 1.0  # [m/s²] the spring pulls the (frozen) hand after the command
    u = []
    for k in range(200, 800):
        out = a.step(k * 1e-3, q, v, cmd(k * 1e-3, True), holding={"right": False})
        u.append(float(np.linalg.norm(out.internals["u_command"])))
    u = np.array(u)  # index j: t = 0.2 s + j ms, the close requested from 0.2 s
    assert u[110:290].max() < 1e-6  # held at the request's point: nothing to do for a hand there
    assert u[450:].min() > u_free  # the operator's command again, further away by now


def test_a_shared_close_that_did_not_take_is_tried_again_after_grasp_retry_not_at_every_tick(valve, talos, valve_model):
    """Shared: an operator's close with the hand away from the handle (the gripper reports it holds
    nothing) is one attempt, tried again every ``grasp_retry`` (0.2 s) while the hand is at rest, and
    the model's gripper is not left closed on nothing (session 12's evaluation: a refused close sent
    at every tick, 1 860 refusals, then taken at 0.10 m/s). A close that takes is kept at every tick."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    scene = valve.sample_scene(np.random.default_rng(0))
    a = Assistant(valve_model, talos, mode="shared", warm_up=False)
    a.set_frames(scene.frames)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    x = a.hand_state(q, v)[:3].copy()

    def cmd(t, close):
        return OperatorCommand.with_variance(t, {"right": HandCommand(position=x, velocity=np.zeros(3), grasp=close)}, 1e-4)

    for k in range(100):  # engaged, at rest, open
        a.step(k * 1e-3, q, v, cmd(k * 1e-3, False), holding={"right": False})
    sent = []
    for k in range(100, 1100):  # 1 s of a close request the gripper never makes
        out = a.step(k * 1e-3, q, v, cmd(k * 1e-3, True), holding={"right": False})
        sent.append(bool(out.grasp["right"]))
    sent = np.array(sent)
    attempts = np.flatnonzero(sent)
    assert 4 <= len(attempts) <= 6, attempts  # one per 0.2 s (old code: 1 000)
    assert np.all(np.diff(attempts) >= round(a.grasp_retry / 1e-3) - 1)
    assert not a.gripper.closed  # the model's gripper is back open after each attempt
    # the gripper now makes it: kept closed at every tick from the next attempt on
    held = False
    kept = []
    for k in range(1100, 1600):
        out = a.step(k * 1e-3, q, v, cmd(k * 1e-3, True), holding={"right": held})
        held = held or bool(out.grasp["right"])
        kept.append(bool(out.grasp["right"]))
    first = kept.index(True)
    assert first <= round(a.grasp_retry / 1e-3) and all(kept[first:])
    assert a.gripper.closed


def test_bad_inputs_are_rejected_or_handled(valve, talos, valve_model):
    a = Assistant(valve_model, talos, mode="shared")
    with pytest.raises(InputError):
        a.step(0.0, talos.q_default, np.zeros(talos.nv))  # no frames yet
    with pytest.raises(InputError):
        a.set_frames({"robot": np.eye(4)})  # the valve frame is missing
    with pytest.raises(InputError):
        Assistant(valve_model, talos, mode="boss")
    scene = valve.sample_scene(np.random.default_rng(0))
    a.set_frames(scene.frames)

    class Cmd:  # a NaN operator command: never passed on (treated as link down)
        hands = {"right": type("H", (), {"position": np.array([np.nan, 0, 0]), "velocity": np.zeros(3), "grasp": None})()}
        covariance = None

    out = a.step(0.0, talos.q_default, np.zeros(talos.nv), Cmd())
    assert np.all(np.isfinite(out.tau))
    assert out.internals["authority"] == 0.0


def test_model_saves_and_loads_to_the_same_plan(tmp_path, valve, talos, valve_model):
    path = valve_model.save(tmp_path / "valve_model.npz")
    loaded = TaskModel.load(path)
    scene = valve.sample_scene(np.random.default_rng(3))
    outs = []
    for m in (valve_model, loaded):
        a = Assistant(m, talos, mode="autonomous")
        a.set_frames(scene.frames)
        outs.append(a.step(0.0, talos.q_default, np.zeros(talos.nv)).tau)
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-10, atol=1e-10)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError):
        TaskModel.load(bad)


def test_learning_from_a_teleoperated_run(tmp_path, valve, talos):
    """A teleoperated run's log becomes a demonstration; a model learned from such runs plans."""
    demos = []
    for seed in (0, 1, 2):
        trial = run_trial(valve, "teleop", seed, robot=talos, duration=3.0, early_stop=False)
        assert trial.log.header["controlled_hands"] == ["right"]
        path = trial.log.save(tmp_path / f"teleop_{seed}.npz")
        demos += demonstrations_from_log(valve, path)
    d = demos[0]
    assert d.states.shape[1] == 6 and abs(d.dt - valve.model.dt) < 1e-9
    right = trial.log.header["hands"].index("right")
    np.testing.assert_allclose(demos[-1].positions[-1], np.asarray(trial.log["hand_pos"])[-10, right], atol=0.01)
    model = TaskModel.fit(valve, demos)
    assert model.tpgmm.n_components == valve.model.n_components
    save_demonstrations(demos, tmp_path / "demos.npz")
    back = load_demonstrations(tmp_path / "demos.npz", valve)
    np.testing.assert_array_equal(back[1].states, demos[1].states)


def test_a_moved_valve_moves_the_plan(valve, talos, valve_model):
    """The scene's frames may move during a run: the next replan uses them (the grasp target follows)."""
    import pinocchio as pin

    scene = valve.sample_scene(np.random.default_rng(5))
    a = Assistant(valve_model, talos, mode="autonomous")
    a.set_frames(scene.frames)
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    a.step(0.0, q, v)
    grasp_k = int(np.argmax(valve_model.grip))  # a component where the demonstrations hold the handle
    before = a._components_in_world()[0][grasp_k].copy()
    shift = np.array([0.0, 0.05, 0.03])
    pose = scene.frames["valve"]
    a.set_frames({"robot": scene.frames["robot"], "valve": pin.SE3(pose.rotation, pose.translation + shift)})
    for k in range(1, a.replan_ticks + 1):
        a.step(k * 1e-3, q, v)
    after = a._components_in_world()[0][grasp_k]
    moved = after - before
    # the handle target follows the valve (the valve frame dominates while grasping): ≥ 80 % of the shift
    assert moved @ shift / (shift @ shift) > 0.8
    assert np.linalg.norm(moved - shift) < 0.3 * np.linalg.norm(shift)


def test_the_torque_rate_weight_is_a_setting_and_a_reset_forgets_the_last_torques(valve, talos, valve_model):
    """The fixed-base QP's torque-rate cost: 0.1 by default, ``torque_rate_weight=0`` turns it off,
    a negative weight is refused; after ``reset`` the first step is a fresh assistant's first step
    (the cost does not pull towards the old run's torques)."""
    assert Assistant(valve_model, talos, mode="shared", warm_up=False).qp.settings["torque_rate_weight"] == pytest.approx(0.1)
    assert Assistant(valve_model, talos, mode="shared", warm_up=False, torque_rate_weight=0).qp.settings["torque_rate_weight"] == 0.0
    with pytest.raises(InputError):
        Assistant(valve_model, talos, mode="shared", warm_up=False, torque_rate_weight=-1.0)
    scene = valve.sample_scene(np.random.default_rng(0))
    q, v = talos.q_default.copy(), np.zeros(talos.nv)
    fresh = Assistant(valve_model, talos, mode="autonomous", warm_up=False)
    fresh.set_frames(scene.frames)
    tau_fresh = fresh.step(0.0, q, v).tau
    used = Assistant(valve_model, talos, mode="autonomous", warm_up=False)
    used.set_frames(scene.frames)
    rng = np.random.default_rng(3)
    for i in range(5):
        used.step(i * 1e-3, q + 0.05 * rng.standard_normal(talos.nq), 0.3 * rng.standard_normal(talos.nv))
    used.reset()
    used.set_frames(scene.frames)
    np.testing.assert_allclose(used.step(0.0, q, v).tau, tau_fresh, rtol=0, atol=1e-9)
