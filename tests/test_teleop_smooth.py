"""Issue 12, items 3-4, in teleoperation: the wrist forces are read once per tick (guarded, low-passed
for the QP's joint-limit bounds), the command is bumpless when the clutch is pressed or released,
and the operator's grasp closes on a hand at rest."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.assistant import Assistant
from teleassist.assistant.wrist import WristForces
from teleassist.scenarios.runner import run_trial


def _teleop_at_rest(valve, valve_model, talos):
    """A teleop assistant in scene 0, the robot at rest at its default posture: (assistant, q0, v0,
    the first hand, its position x0 [m], the joint j that moves it most, its speed [m/s] per rad/s of j)."""
    a = Assistant(valve_model, talos, mode="teleop", warm_up=False)
    a.set_frames(valve.sample_scene(np.random.default_rng(0)).frames)
    q0, v0 = talos.q_default.copy(), np.zeros(talos.model.nv)
    h = valve_model.hands[0]
    x0 = a.hand_state(q0, v0)[:3]
    moves = []
    for j in range(talos.model.nv):
        q = q0.copy()
        q[j] += 1e-4
        moves.append(np.linalg.norm(a.hand_state(q, v0)[:3] - x0) / 1e-4)
    j = int(np.argmax(moves))
    return a, q0, v0, h, x0, j, moves[j]


def test_the_bounds_force_follows_a_step_over_its_time_constant_and_holds_over_a_bad_reading():
    w = WristForces(["right"], control_dt=1e-3, time_constant=0.02)
    w.read({"right": np.zeros(3)})
    for _ in range(20):  # one time constant after a 10 N step: 1 − (1 − 0.05)^20 = 64 % of it
        r = w.read({"right": np.array([10.0, 0.0, 0.0])})
    assert r.filtered["right"][0] == pytest.approx(10.0 * (1 - 0.95**20), rel=1e-9)
    assert 6.0 < r.filtered["right"][0] < 6.6  # ≈ 1 − e⁻¹ of the step
    held = r.filtered["right"].copy()
    bad = w.read({"right": np.array([np.nan, 0.0, 0.0])})
    assert "right" not in bad.raw  # never acted on
    assert np.array_equal(bad.filtered["right"], held) and w.bad_readings == 1
    assert w.read(None).filtered == {}  # no reading: nothing acts on the bounds


def test_pressing_the_clutch_again_does_not_step_the_teleop_command(valve, valve_model, talos):
    """Released, the hand is held at the last commanded pose; a hand that cannot get there (it holds
    the valve) is pushed by K_op (x_hold − x). Engaged again, the indexed device commands from where
    the hand is: that push is faded out over 0.1 s, at most ~1/100 of it per tick (old code: all of
    it in one tick, 9.5 m/s² → 31 N·m in a closed-loop trial)."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a = Assistant(valve_model, talos, mode="teleop", warm_up=False)
    a.set_frames(valve.sample_scene(np.random.default_rng(0)).frames)
    q, v = talos.q_default.copy(), np.zeros(talos.model.nv)  # the hand stays where it is
    device = np.array([0.3, 0.0, 0.0])  # [m], the device's own coordinates
    hands = valve_model.hands

    def cmd(k, engaged, d):
        return OperatorCommand.with_variance(k * 1e-3, {h: HandCommand(d, np.zeros(3), None, None, "indexed") for h in hands}, 1e-4, engaged)

    # pressed, then moved 5 cm (held 0.2 s: the command filter's 8 Hz has let it through by then)
    script = [(True, device)] * 10 + [(True, device + [0.05, 0, 0])] * 200
    script += [(False, device + [0.05, 0, 0])] * 20 + [(True, device + [0.05, 0, 0])] * 30  # released, pressed
    u = np.array([a.step(k * 1e-3, q, v, cmd(k, e, d)).internals["u_command"] for k, (e, d) in enumerate(script)])
    last = 10 + 200 + 20 - 1  # the last released tick
    push = float(np.linalg.norm(u[last]))
    assert push > 1.0  # released, the hold's spring pushes the hand towards the last command [m/s²]
    steps = np.linalg.norm(np.diff(u[last:], axis=0), axis=1)
    assert steps.max() <= 0.02 * push, (steps.max(), push)


def test_a_braked_hands_close_waits_for_its_commanded_acceleration_to_settle(valve, valve_model, talos):
    """Teleop: the operator asks to close; the brake holds the hand where the request found it
    (x_c). The hand, moving when asked, drifts 1 cm on at 0.1 m/s (above grasp_speed: no close) and stops:
    at rest, but driven back at K_op · 1 cm ≈ 2 m/s² > GRASP_ACCEL (K_op = 1000 N/m / m_eff), so no close (the old rule,
    speed alone, closed here: a weld made then puts m_eff × that on the handle at once). Back at
    x_c, the commanded acceleration settles and the close is carried out, within the brake's 0.3 s."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, q0, v0, h, x0, j, gain = _teleop_at_rest(valve, valve_model, talos)

    def cmd(k, grasp):
        return OperatorCommand.with_variance(k * 1e-3, {h: HandCommand(x0, np.zeros(3), None, grasp)}, 1e-4, True)

    # the joint that moves the hand most, and the change of it that moves the hand by 1 cm
    dq = np.zeros(talos.model.nv)
    dq[j] = 0.01 / gain
    ramp = 100  # ticks: 1 cm in 0.1 s
    k = 0
    outs = []

    def run(n, q_of, v):
        nonlocal k
        for i in range(n):
            outs.append(a.step(k * 1e-3, q_of(i), v, cmd(k, True if k >= 5 else None)))
            k += 1
        return outs[-n:]

    run(5, lambda i: q0, v0)
    # the request (from tick 5 on) finds the hand moving: x_c ≈ x0; the hand goes on ...
    away = run(ramp, lambda i: q0 + dq * i / ramp, dq / (ramp * 1e-3))
    still = run(50, lambda i: q0 + dq, v0)  # ... at rest 1 cm from it
    assert np.linalg.norm(a.hand_state(q0 + dq, v0)[:3] - x0) == pytest.approx(0.01, rel=0.05)
    assert not any(o.grasp[h] for o in away + still)
    assert min(np.linalg.norm(o.internals["u_command"][:3]) for o in still) > Assistant.GRASP_ACCEL
    run(ramp, lambda i: q0 + dq * (1 - (i + 1) / ramp), -dq / (ramp * 1e-3))
    back = run(40, lambda i: q0, v0)  # back at x_c, at rest
    closed = [i for i, o in enumerate(back) if o.grasp[h]]
    assert closed, "never closed at x_c"
    assert np.linalg.norm(back[closed[0]].internals["u_command"][:3]) <= Assistant.GRASP_ACCEL
    assert k * 1e-3 - 5e-3 <= a.grasp_brake  # all within the brake's time



def test_a_fresh_teleoperated_grasp_fades_the_operator_s_command_in_from_the_grasp_point(valve, valve_model, talos):
    """Teleop: a tremoring device (5 mm at 10 Hz along a fixed direction, about a still hand) asks
    to close; the hand at rest is closed at once and the gripper reports it holds from the next
    tick. Through a rigid hold the handle's force follows the commanded acceleration within a tick
    (~11 N per m/s² at the valve's handle), faster than the fresh grasp's 20 ms limit: the
    operator's command is faded in from the grasp point over GRASP_FADE_IN (T_in), so at
    w = (t − t_g) / T_in the hand's command is at most w times the operator's largest (+ 0.02 m/s²);
    from T_in on it is the operator's again (less its part along the valve's axis,
    _limit_axial), within 1e-9. Old code: the operator's whole command within a few ticks of the
    weld (session 12's evaluation, scripted_noisy_delayed: 20.1 N 16 ms after the close)."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, q0, v0, h, x0, j, gain = _teleop_at_rest(valve, valve_model, talos)
    d = np.array([0.6, 0.0, 0.8])
    w_t = 2 * np.pi * 10.0

    def cmd(k):
        t = k * 1e-3
        p = x0 + 0.005 * np.sin(w_t * t) * d
        return OperatorCommand.with_variance(t, {h: HandCommand(p, 0.005 * w_t * np.cos(w_t * t) * d, None, True if k >= 200 else None)}, 1e-4, True)

    n_fade = int(round(Assistant.GRASP_FADE_IN / 1e-3))
    outs, held, k, k_g = [], False, 0, None
    while k_g is None or k < k_g + n_fade + 150:
        o = a.step(k * 1e-3, q0, v0, cmd(k), holding={h: held})
        outs.append(o)
        if o.grasp[h] and not held:
            held, k_g = True, k + 1  # the gripper reports it holds from the next tick on
        k += 1
        assert k < 200 + 1000, "never closed"
    u = np.array([o.internals["u_command"][:3] for o in outs])
    u_op = np.array([o.internals["u_operator"][:3] for o in outs])
    op_max = np.linalg.norm(u_op[k_g : k_g + n_fade], axis=1).max()
    assert op_max > 1.0  # the tremor's command is worth > 11 N on a held handle [m/s²]
    # at the weld the brake's residual (≤ GRASP_ACCEL) is faded out over 0.1 s; the operator's share is w
    residual = np.linalg.norm(u[k_g])
    assert residual <= Assistant.GRASP_ACCEL + 0.05  # the close waited for ≤ GRASP_ACCEL (before _limit_axial)
    for j in range(n_fade):
        bound = residual * max(0.0, 1.0 - j / 100) + (j / n_fade) * op_max + 0.02
        assert np.linalg.norm(u[k_g + j]) <= bound, (j, u[k_g + j], bound)
    n = a._axes[0]
    assert n[0] == n[0]  # the valve's handle has an axis
    for k in range(k_g + n_fade, len(outs)):
        expected = u_op[k] - float(n @ u_op[k]) * n
        assert np.allclose(u[k], expected, atol=1e-9), (k, u[k], expected)


@pytest.mark.slow
def test_a_braked_hands_close_waits_for_it_near_rest_not_just_below_grasp_speed(valve, valve_model, talos):
    """Teleop: while the brake holds a hand for its close, the close also waits for the hand's speed
    ≤ GRASP_SETTLE_SPEED (7 mm/s), not only ≤ grasp_speed (0.02 m/s): session 13's evaluation had a
    close at 13.5 mm/s put 18.5 N on the valve's handle at the weld's own tick (valve_turn teleop
    scripted_nominal seed 8952881550389589706; ~1 400 N per m/s there). A hand at the request's point
    moving at 12 mm/s (commanded acceleration ≤ GRASP_ACCEL) is not closed; at rest, it is."""
    from teleassist.sim.operators import HandCommand, OperatorCommand

    a, q0, v0, h, x0, j, gain = _teleop_at_rest(valve, valve_model, talos)
    v_mov = np.zeros(talos.model.nv)
    v_mov[j] = 0.012 / gain  # the hand at 12 mm/s: below grasp_speed, above GRASP_SETTLE_SPEED
    assert np.linalg.norm(a.hand_state(q0, v_mov)[3:6]) == pytest.approx(0.012, rel=0.05)
    outs = []
    for k in range(60):
        grasp = True if k >= 5 else None
        cmd = OperatorCommand.with_variance(k * 1e-3, {h: HandCommand(x0, np.zeros(3), None, grasp)}, 1e-4, True)
        outs.append(a.step(k * 1e-3, q0, v_mov if k < 50 else v0, cmd, holding={h: False}))
    moving, resting = outs[5:50], outs[50:]
    assert all(np.linalg.norm(o.internals["u_command"][:3]) <= Assistant.GRASP_ACCEL for o in moving[20:])
    assert not any(o.grasp[h] for o in moving)  # the old rule (speed ≤ 0.02 m/s) closed here
    assert any(o.grasp[h] for o in resting)


def test_a_teleoperated_valve_is_smooth_and_its_grasp_gentle_in_closed_loop(valve):
    """The reacting person turns the valve by teleoperation (nominal scene, seed 2479739405193902315
    of session 5's evaluation; old code: a 6.6 N·m torque step at a clutch press, the grasp refused
    40 times and closed at 0.099 m/s): torque steps ≤ 5 N·m per tick outside 50 ms of a grasp or
    release, stiffness changes ≤ 5 % per tick, the grasp closes at ≤ 0.02 m/s, never refused."""
    m = run_trial(valve, "teleop", 2479739405193902315, condition="nominal").metrics
    assert m["success"], m
    assert m["max_torque_step"] <= 5.0, m
    assert m["max_stiffness_change"] <= 0.05, m
    assert m["grasp_speed"] <= 0.02, m
    assert m["grasp_refusals"] == 0, m


@pytest.mark.slow
def test_a_tremoring_script_s_close_is_carried_out_on_each_hand_at_rest(bimanual):
    """The open-loop script asks both hands to close on the box while its 2 mm, 10 Hz tremor moves
    each hand at up to ~0.055 m/s about a still point, the two out of phase (bimanual_reach
    scripted_nominal seed 4706112004663096307 of session 6's S; old code, which waited for *every*
    hand at ≤ 0.02 m/s at once: never grasped, the box not lifted): each hand closes when it is
    itself at rest, at ≤ 0.02 m/s, never refused, and the box is lifted."""
    m = run_trial(bimanual, "teleop", 4706112004663096307, condition="scripted_nominal").metrics
    assert m["success"], m
    assert m["grasp_speed"] <= 0.02, m
    assert m["grasp_refusals"] == 0, m


@pytest.mark.slow
def test_a_saturated_wrist_on_the_valve_does_not_step_the_torso(valve):
    """The reacting person over-turns the valve by teleoperation (nominal, seed 7858312209457358635
    of session 6's A): the held wrist is at its torque limits and its roll's position limit, and
    when one of them lets go the QP without a torque-rate cost moved the torso by 7.8 N·m a tick
    (t = 10.05 s): torque steps ≤ 5 N·m per tick outside 50 ms of a grasp or release."""
    m = run_trial(valve, "teleop", 7858312209457358635, condition="nominal", duration=10.5).metrics
    assert m["max_torque_step"] <= 5.0, m


@pytest.mark.slow
def test_a_noisy_tremoring_script_s_teleoperated_valve_is_smooth_and_its_grasp_gentle(valve):
    """The open-loop script with 1 cm of white noise at every tick, a 4 mm tremor at 10 Hz and
    150 ms of latency turns the valve by teleoperation (scripted_noisy_delayed, plain seed 0).
    Without the command filter (session 11) the noise went straight into the teleoperation spring
    (1000 N/m: 10 N per cm): torque steps of 10–12 N·m in every such trial, and the close, made
    while the arm was driven to brake the hand, put 22–32 N on the handle at once (session 11's S:
    9 of 10 above 18 N). Now: torque steps ≤ 5 N·m outside 50 ms of a grasp or release, the peak
    wrist force within 0.3 s of the grasp ≤ 18 N (3 × the 6 N the turn needs), and the turn done."""
    m = run_trial(valve, "teleop", 0, condition="scripted_noisy_delayed").metrics
    assert m["success"], m
    assert m["max_torque_step"] <= 5.0, m
    assert m["grasp_force"] <= 18.0, m
    assert m["grasp_speed"] <= 0.02, m


@pytest.mark.slow
def test_a_tremoring_script_s_fresh_grasp_fades_its_command_in_from_the_grasp_point(valve):
    """Bug reproduction (session 12's evaluation, valve_turn teleop scripted_noisy_delayed seed
    6158759891282046906): the close is made at 0.003 m/s with the brake's residual command
    (≤ GRASP_ACCEL: ~10 N at the weld), then the operator's command came in whole, faded only from
    its value at the close; its 4 mm, 10 Hz tremor swung it by ~2.3 m/s² within 15 ms, before the
    fresh grasp's limit (20 ms reading) and _limit_axial (0.1 s ramp) acted: 20.1 N on the handle
    16 ms after the close. Now the fresh grasp is held at its grasp point and the operator's command
    faded in over GRASP_FADE_IN: the peak wrist force within 0.3 s of the grasp ≤ 14 N (measured
    10.8 N, at the weld itself: the brake's residual 0.97 m/s²), the close at ≤ 0.02 m/s. The run
    ends 0.4 s after the close (t ≈ 3.44 s)."""
    m = run_trial(valve, "teleop", 6158759891282046906, condition="scripted_noisy_delayed", duration=3.85).metrics
    assert np.isfinite(m["grasp_force"]), m  # the grasp was made
    assert m["grasp_force"] <= 14.0, m
    assert m["grasp_speed"] <= 0.02, m
