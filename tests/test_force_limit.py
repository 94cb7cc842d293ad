"""The hand's push on what it holds is limited (``[stiffness] force_limit``): below half the limit the
command is untouched, at the limit its pushing part is gone, beyond it the hand gives way; continuous
in the force; a bad sensor reading is ignored. A robot without the setting is never changed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleassist.assistant import Assistant
from teleassist.robot import load_robot


@pytest.fixture(scope="module")
def _limited(talos, valve_model):
    robot = dataclasses.replace(talos, hand_force_limit=40.0)
    return Assistant(valve_model, robot, mode="shared", warm_up=False)


@pytest.fixture
def limited(_limited):
    _limited._push_scale[:] = 0.0  # the limit's factor s is held from tick to tick: start each test from none
    _limited.wrist.reset()  # and so is the wrist reading's low-pass
    return _limited


def _push(a, u, f):
    return a._limit_push(np.array(u, float), a.wrist.read({a.hands[0].name: np.array(f, float)}).raw)


def test_below_half_the_limit_the_command_is_untouched(limited):
    u = np.array([1.0, -2.0, 0.5])
    assert np.array_equal(_push(limited, u, [-19.9, 0.0, 0.0]), u)
    assert limited._push_scale[0] == 0.0


def test_at_the_limit_the_push_is_removed_and_the_rest_kept(limited):
    # the object pushes the hand along −x (the hand pushes it along +x): the +x command is removed
    u = _push(limited, [3.0, -2.0, 0.5], [-40.0, 0.0, 0.0])
    assert abs(u[0]) < 1e-12 and u[1] == -2.0 and u[2] == 0.5
    assert limited._push_scale[0] == pytest.approx(1.0)
    # a command that pulls away from the object (along the object's force) is left alone
    u = _push(limited, [-3.0, 0.0, 0.0], [-40.0, 0.0, 0.0])
    assert u[0] == pytest.approx(-3.0, abs=1e-12)


def test_beyond_the_limit_the_hand_gives_way_along_the_force(limited):
    u = _push(limited, [0.0, 0.0, 0.0], [0.0, 0.0, 60.0])
    expect = 0.2 * 20.0 / limited.m_eff
    assert u[2] == pytest.approx(expect, rel=1e-12) and u[0] == 0.0 and u[1] == 0.0


def test_the_command_is_continuous_in_the_force(limited):
    forces = np.linspace(0.0, 80.0, 801)
    out = np.array([_push(limited, [2.0, 0.0, 0.0], [-f, 0.0, 0.0])[0] for f in forces])
    # 0.1 N apart: the command changes by at most 2 m/s² × 0.1 N / 20 N (the ramp) plus the give-way's slope
    slope = 2.0 / 20.0 + 0.2 / limited.m_eff
    assert np.max(np.abs(np.diff(out))) <= slope * 0.1 * (1 + 1e-9)
    assert out[0] == 2.0 and abs(out[400]) < 1e-12  # 0 N: untouched; 40 N: the push is gone


def test_a_non_finite_reading_is_ignored(limited):
    u = np.array([1.0, 2.0, 3.0])
    assert np.array_equal(_push(limited, u, [np.nan, 0.0, 0.0]), u)
    assert np.array_equal(_push(limited, u, [np.inf, 0.0, 0.0]), u)


def test_a_robot_without_a_limit_is_never_changed(talos, valve_model):
    a = Assistant(valve_model, dataclasses.replace(talos, hand_force_limit=np.inf), mode="shared", warm_up=False)
    u = np.array([1.0, 2.0, 3.0] * a.H)
    assert np.array_equal(_push(a, u, [-500.0, 0.0, 0.0]), u)
    assert load_robot("talos").hand_force_limit == 40.0 and talos.hand_force_limit == 40.0


def test_a_rigid_hold_settles_instead_of_oscillating_tick_by_tick(limited):
    """A rigid hold answers the command of the last tick in force: ‖f‖ = 10 N + m_eff u_x. With the
    hand asking 40 N worth of push (loop gain m_eff p / (½ f_lim) = 2), a factor s that followed the
    raw reading both ways alternated every tick between s = 0 (50 N) and 1 (8 N), the whole push
    stepping in and out (standing Talos valve, shared passive: torso yaw τ stepping 11.3 N·m). s
    falls by at most Δt/τ_r a tick: it settles near the fixed point ‖f‖ = 30 N, s = ½."""
    p = 40.0 / limited.m_eff  # [m/s²]
    u_x, forces, commands = p, [], []
    for _ in range(500):  # 0.5 s at 1 kHz
        n = 10.0 + limited.m_eff * u_x
        u_x = _push(limited, [p, 0.0, 0.0], [-n, 0.0, 0.0])[0]
        forces.append(n)
        commands.append(u_x)
    last = slice(-200, None)
    assert np.max(np.abs(np.diff(commands)[last])) <= 0.05 * p
    assert 25.0 <= min(forces[last]) and max(forces[last]) <= 35.0


def test_a_large_push_through_a_lagging_hold_settles_instead_of_cycling(limited):
    """The hold answers the command over ~2 ticks (‖f‖ = 10 N + m_eff y, y ← y + ½ (u_x − y)) and
    the hand asks 200 N worth of push (loop gain K = 10). With s read from the raw force it jumped
    up at once, cut the push, the force fell and s crept back at Δt/τ_r: a relaxation cycle,
    force 27 ↔ 39 N, the command stepping 0.09 p in one tick (standing Talos, valve teleop
    noisy_delayed seed 2524374817027161662: torso yaw 5.97 N·m). Read from the 20 ms low-passed
    force (the tick's ``filtered``), s settles: steps ≤ 0.01 p, the force within 1 N."""
    a, h = limited, limited.hands[0].name
    p = 200.0 / a.m_eff  # [m/s²]
    u_x = y = p
    forces, commands = [], []
    for _ in range(600):  # 0.6 s at 1 kHz
        y += 0.5 * (u_x - y)
        n = 10.0 + a.m_eff * y
        reading = a.wrist.read({h: np.array([-n, 0.0, 0.0])})
        u_x = a._limit_push(np.array([p, 0.0, 0.0] * a.H), reading.raw, reading.filtered)[0]
        forces.append(n)
        commands.append(u_x)
    last = slice(-300, None)
    assert np.max(np.abs(np.diff(commands)[last])) <= 0.01 * p
    assert max(forces[last]) - min(forces[last]) <= 1.0 and max(forces[last]) <= 40.0


def test_a_fresh_grasp_has_the_lower_limit_then_rises_back_without_a_step(limited):
    """For GRASP_GENTLE [s] after a hand's grasp closes its limit is the robot's grasp_force_limit,
    then it rises linearly to hand_force_limit over GRASP_GENTLE_RAMP [s]; an open hand and a grasp
    held longer have the robot's limit (None: nothing to change)."""
    a, name = limited, limited.hands[0].name
    f_g, f_lim = a.robot.grasp_force_limit, a.robot.hand_force_limit
    assert f_g == 14.0 and f_lim == 40.0  # robots/talos_upper.toml
    a._closed_at[:] = np.nan
    assert a._grasp_limits(0.0, {name: False}) is None
    t_g, t_r = a.GRASP_GENTLE, a.GRASP_GENTLE_RAMP
    ts = np.arange(0.0, t_g + t_r + 0.1, 1e-3) + 2.0  # closes at t = 2.0 s
    lim = [a._grasp_limits(t, {name: True}) for t in ts]
    first = np.array([np.inf if x is None else x[0] for x in lim])
    assert np.all(first[ts - 2.0 <= t_g] == f_g)
    ramp = (ts - 2.0 > t_g) & (ts - 2.0 < t_g + t_r)
    assert np.max(np.diff(first[ramp])) <= (f_lim - f_g) * 1e-3 / t_r * (1 + 1e-9)  # [N per tick]
    assert lim[-1] is None  # held longer: the robot's limit again
    # the push is limited at the fresh grasp's limit: at f_g the pushing part is gone
    u = a._limit_push(np.array([3.0, -2.0, 0.5]), a.wrist.read({name: np.array([-f_g, 0.0, 0.0])}).raw, None, np.array([f_g]))
    assert abs(u[0]) < 1e-12 and u[1] == -2.0
    a._closed_at[:] = np.nan


def test_a_teleoperated_hand_holding_the_valve_loses_its_command_along_the_axis(valve, talos, valve_model):
    """Teleop: the held handle's constrained direction n̂ is the plane normal of the demonstrations'
    grip positions (the valve's axis, the valve frame's z, within 5°); once the hand holds, the
    command's part along n̂ is removed over HELD_AXIS_RAMP without a step (≤ |n̂·u| Δt/ramp per
    tick), the rest kept; it comes back the same way once the hand opens."""
    scene = valve.sample_scene(np.random.default_rng(3))
    a = Assistant(valve_model, talos, mode="teleop", warm_up=False)
    a.set_frames(scene.frames)
    means = a._phase.components_in_world()[0]
    n = a._held_axes(means)[0]
    axis = scene.frames["valve"].rotation[:, 2]
    assert np.degrees(np.arccos(min(1.0, abs(float(n @ axis))))) <= 5.0
    u = np.array([1.0, -2.0, 0.5])
    ticks = int(round(a.HELD_AXIS_RAMP / a.control_dt))
    outs = np.array([a._limit_axial(u, [k < 2 * ticks], means) for k in range(4 * ticks)])
    along = outs @ n
    assert abs(along[2 * ticks - 1]) <= 1e-9  # held for 2 ramps: none of it along n̂
    kept = outs[2 * ticks - 1] - along[2 * ticks - 1] * n
    assert np.allclose(kept, u - float(u @ n) * n, atol=1e-12)  # the rest untouched
    assert np.max(np.abs(np.diff(outs, axis=0))) <= abs(float(u @ n)) * a.control_dt / a.HELD_AXIS_RAMP * (1 + 1e-9) + 1e-12
    assert np.allclose(outs[-1], u, atol=1e-12)  # open again: the whole command


def test_a_teleoperated_hold_of_a_free_object_keeps_a_lower_limit_a_valves_handle_does_not(valve, bimanual, talos, valve_model):
    """Teleop, after the fresh grasp's ramp: a hand on a free object (the box of bimanual_reach: no
    constrained direction n̂) keeps f_h = max(f_g, TELEOP_HOLD_LIMIT · f_lim) = 20 N for the whole hold,
    reached without a step; a hand on the valve's handle (n̂ = its axis) rises back to f_lim (None);
    shared mode rises back to f_lim for either."""
    from teleassist.scenarios.runner import fit_model

    rng = np.random.default_rng(5)
    box = Assistant(fit_model(bimanual), talos, mode="teleop", warm_up=False)
    box.set_frames(bimanual.sample_scene(rng).frames)
    wheel = Assistant(valve_model, talos, mode="teleop", warm_up=False)
    wheel.set_frames(valve.sample_scene(rng).frames)
    f_g, f_lim = talos.grasp_force_limit, talos.hand_force_limit
    f_h = max(f_g, box.TELEOP_HOLD_LIMIT * f_lim)
    assert f_g < f_h < f_lim
    ts = np.arange(0.0, box.GRASP_GENTLE + box.GRASP_GENTLE_RAMP + 2.0, 1e-3)
    for a, free in ((box, True), (wheel, False)):
        axes = a._held_axes(a._phase.components_in_world()[0])
        assert bool(np.isnan(axes[0, 0])) == free  # a lift has no n̂; the valve's handle has one
        closed = {h.name: True for h in a.hands}
        a._closed_at[:] = np.nan
        lim = [a._grasp_limits(t, closed, axes) for t in ts]
        first = np.array([f_lim if x is None else x[0] for x in lim])
        assert first[0] == f_g
        assert np.max(np.abs(np.diff(first))) <= (f_lim - f_g) * 1e-3 / a.GRASP_GENTLE_RAMP * (1 + 1e-9)  # no step [N per tick]
        if free:
            assert np.all(first[ts > a.GRASP_GENTLE + a.GRASP_GENTLE_RAMP] == f_h)  # held on: f_h
        else:
            assert lim[-1] is None  # the robot's limit again
        a.mode = "shared"
        a._closed_at[:] = np.nan
        assert [a._grasp_limits(t, closed, axes) for t in ts][-1] is None  # shared: back to f_lim
        a.mode = "teleop"


@pytest.mark.slow
def test_a_teleoperated_valve_grasp_is_gentle(valve):
    """valve_turn teleop nominal, plain seed 5: the person closes on the handle at t ≈ 1.9 s and
    starts the turn with a pull across the rim. Old code (the 40 N limit only): 31.6 N on the handle
    within 0.3 s of the grasp. With the fresh grasp's 14 N limit: ≤ 18 N (3 × the ~6 N the turn
    needs; measured 14.8 N), torque steps outside the grasp window ≤ 5 N·m (measured 0.57)."""
    from teleassist.scenarios.runner import run_trial

    m = run_trial(valve, "teleop", 5, condition="nominal", duration=2.5).metrics
    assert np.isfinite(m["grasp_force"]), m  # the grasp was made
    assert m["grasp_force"] <= 18.0, m
    assert m["max_torque_step"] <= 5.0, m


@pytest.mark.slow
def test_a_teleoperated_hold_through_a_dropout_does_not_pull_the_handle_along_its_axis(valve):
    """valve_turn teleop dropout seed 2561564972324415082 (session 9's final, failed there at −10.9°):
    the person grasps at ~2.1 s, the link is down 3.0–5.0 s with the handle held. The held hand is
    held where it was, not pulled towards the last commanded pose (off the handle along the valve's
    axis): peak handle force while the link is down ≤ 10 N (main before: 15.2 N under the 20 N hold
    limit), the valve not dragged back past −4° (before −5.6°); the grasp ≤ 18 N."""
    from teleassist.scenarios.runner import run_trial

    trial = run_trial(valve, "teleop", 2561564972324415082, condition="dropout", duration=5.2)
    log, m = trial.log, trial.metrics
    t = np.asarray(log["t"])
    held = np.asarray(log["grasped"]).reshape(len(t), -1).any(axis=1)
    down = held & ~np.asarray(log["link_up"], bool)
    assert down.sum() >= 1500, down.sum()  # the dropout came while the handle was held
    f = np.nan_to_num(np.linalg.norm(np.asarray(log["constraint_force"], float), axis=-1)).reshape(len(t), -1).max(axis=1)
    assert f[down].max() <= 10.0, f[down].max()
    assert np.degrees(np.asarray(log["valve_angle"], float)).min() >= -4.0
    assert m["grasp_force"] <= 18.0, m
