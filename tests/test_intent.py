"""The disagreement test and the bounded yield (teleassist.assistant.intent), and one closed-loop
override by an insistent operator."""

import math

import numpy as np
import pytest

from teleassist.assistant.intent import Disagreement, YieldSettings, cusum_threshold


def _run(z2_of_t, seconds=3.0, dt=1e-3, u_op_of_t=None, settings=None):
    d = Disagreement(3, dt, settings)
    Sigma = 0.01 * np.eye(3)
    fired_at, lams, Ws = None, [], []
    for k in range(int(seconds / dt)):
        t = k * dt
        u_op = np.array([1.0, 0.0, 0.0]) if u_op_of_t is None else u_op_of_t(t)
        S = d.update(np.zeros(3), Sigma, u_op, z2_of_t(t))
        lams.append(d.lam)
        Ws.append(d.W.copy())
        if d.fired and fired_at is None:
            fired_at = t
    return d, fired_at, np.array(lams), S, np.array(Ws)


def test_the_threshold_gives_the_target_false_alarm_rate_under_agreement():
    # H0: z² ~ χ²_3 / 3, held over the correlation time τ_c (1 s: twice the integrated correlation
    # time measured on nominal runs), as the derivation assumes; 20 000 simulated 14 s trials: the
    # false-alarm fraction is below α = 2 % (Lundberg's bound is conservative: a few times below)
    s = YieldSettings()
    h = cusum_threshold(3, s.false_alarm, s.horizon, s.correlation_time, s.drift, s.clip)
    assert 5.0 < h < 5.8  # 5.38 s
    # a longer correlation time needs a larger h (0.5 s: 2.9 s at α = 2 %)
    assert cusum_threshold(3, s.false_alarm, s.horizon, 0.5, s.drift, s.clip) < 0.6 * h
    # a smaller α needs a larger h; two hands (D = 6) average more: a smaller h
    assert cusum_threshold(3, 0.001, s.horizon, s.correlation_time, s.drift, s.clip) > h
    assert cusum_threshold(6, s.false_alarm, s.horizon, s.correlation_time, s.drift, s.clip) < h
    rng = np.random.default_rng(0)
    n, steps = 20000, int(s.horizon / s.correlation_time)
    X = s.correlation_time * (np.minimum(rng.chisquare(3, (n, steps)) / 3, s.clip) - s.drift)
    C = np.zeros(n)
    alarm = np.zeros(n, bool)
    for k in range(steps):  # C is linear between draws: its maximum is at a draw
        C = np.minimum(s.cap, np.maximum(0.0, C + X[:, k]))
        alarm |= C >= h
    assert alarm.mean() <= s.false_alarm


def test_a_slip_shorter_than_the_bound_never_fires_however_large():
    s = YieldSettings()
    h = Disagreement(3, 1e-3).threshold
    shortest = h / (s.clip - s.drift)  # 0.33 s
    d, fired_at, lams, _, _ = _run(lambda t: 1e6 if t < 0.95 * shortest else 1.0)
    assert fired_at is None and lams.max() == 0.0


def test_a_noisy_operator_never_fires_it():
    # agreement-level noise (z² of a 3-D standard normal / 3, redrawn every 0.1 s) with a bad
    # correction (z² = 50, clipped to 12) of 0.25 s every 3 s (each adds 2.5 s to C, the
    # agreement in between takes ~2.75 s off): 20 s without an alarm
    rng = np.random.default_rng(0)
    draws = np.sum(rng.normal(size=(201, 3)) ** 2, axis=1) / 3
    d, fired_at, _, _, _ = _run(lambda t: 50.0 if (t % 3.0) < 0.25 else float(draws[int(t / 0.1)]), seconds=20.0)
    assert fired_at is None


def test_an_insistent_operator_fires_it_within_the_bound_and_the_widening_has_a_bounded_rate():
    s = YieldSettings()
    dt = 1e-3
    # the push starts at 0.5 s (z² = 10); after firing its direction swings to y: the widening
    # keeps the direction frozen at firing (x)
    d, fired_at, lams, S, Ws = _run(
        lambda t: 0.0 if t < 0.5 else 10.0, seconds=3.0, u_op_of_t=lambda t: np.array([1.0, 0.0, 0.0]) if t < 1.5 else np.array([0.0, 1.0, 0.0])
    )
    # fires after h / (z² − κ) = 5.38 / 8 s of the push (± a tick), before the swing at 1.5 s
    assert abs(fired_at - (0.5 + d.threshold / (10.0 - s.drift))) < 2e-3
    # the widening moves by at most lambda_rate · dt per tick (Frobenius), whatever d does
    steps = np.linalg.norm(np.diff(Ws, axis=0), axis=(1, 2))
    assert steps.max() <= s.lambda_rate * dt * (1 + 1e-9)
    assert lams[-1] == pytest.approx(s.lambda_max)
    np.testing.assert_allclose(S, 0.01 * np.eye(3) + s.lambda_max * np.diag([1.0, 0.0, 0.0]), atol=1e-9)
    # the operator's authority along x, Λ = (σ² + λ) / (σ² + λ + σ_op²) with σ_op² = 4: ≥ 0.9 within
    # 1.5 s of the push's start
    lam_at = lams[int(round(2.0 / dt))]
    assert (0.01 + lam_at) / (0.01 + lam_at + 4.0) >= 0.9


def test_the_release_ends_the_evidence_and_the_widening_decays_at_its_rate():
    d, _, _, _, _ = _run(lambda t: 10.0, seconds=2.0)
    assert d.fired
    d.release()
    assert not d.fired and d.cusum == 0.0
    lam0 = d.lam
    d.update(np.zeros(3), np.eye(3), np.zeros(3), None)
    assert lam0 - d.lam == pytest.approx(d.s.lambda_rate * d.dt)


def test_the_goal_offset_follows_the_operator_at_a_bounded_speed_and_returns_after():
    d = Disagreement(3, 1e-3)
    err = np.array([0.05, 0.0, 0.0])
    offs = [d.goal_offset(err, True).copy() for _ in range(400)]
    v = np.linalg.norm(np.diff(offs, axis=0), axis=1) / 1e-3
    assert v.max() <= d.s.goal_speed * (1 + 1e-9)
    np.testing.assert_allclose(offs[-1], err)  # 5 cm at 0.25 m/s: there within 0.2 s
    assert d.goal_offset(None, True) is d.offset  # no position known: it stays
    for _ in range(400):
        d.goal_offset(err, False)
    np.testing.assert_allclose(d.offset, 0.0, atol=1e-12)


def test_an_operator_who_wants_120_deg_overrides_the_model_in_closed_loop(valve, talos, valve_model):
    """The reacting person who wants 120° (demonstrations 80–100°), shared mode, seed 2: the test
    fires, the robot follows within the issue's 1.5 s of the push's start, the valve ends within
    the task's 15° of 120°, and the yield makes no step (stiffness ≤ 5 %/tick, torque ≤ 5 N·m/tick
    outside grasps). Seed 2 is one where the person, supervising with the clutch let go, took over
    only after the model had let go of the valve at 86° (session 4: failed, 86.1°): the model's
    release now waits for the operator (Assistant._release_wait)."""
    import dataclasses

    from teleassist.scenarios.runner import run_trial

    model = dataclasses.replace(valve_model, yield_to_operator=True)  # off in the task file by default
    trial = run_trial(valve, "shared", 2, "other_intent", robot=talos, model=model)
    m = trial.metrics
    assert m["yield_fired"]
    assert m["success"], m["final_angle_deg"]
    assert m["override_latency"] <= 1.5
    assert m["max_stiffness_change"] <= 0.05
    assert m["max_torque_step"] <= 5.0


def test_a_person_lagging_the_model_after_the_grasp_does_not_fire_it_in_closed_loop(valve, talos, valve_model):
    """The nominal reacting person (wants the demonstrated 90°), shared mode, seed 10: it takes over
    for the grasp and stays engaged, its device still at the handle, while the model turns the
    first 20° (up to 0.14 of phase behind it). Session 4's test (candidates from φ − 0.1, τ_c =
    0.5 s) fired there (C = 3.58 ≥ h = 3.26): a false alarm. Now C stays below half the threshold
    and the trial succeeds with the release waiting for the operator."""
    import dataclasses

    from teleassist.scenarios.runner import run_trial

    model = dataclasses.replace(valve_model, yield_to_operator=True)
    trial = run_trial(valve, "shared", 10, "nominal", robot=talos, model=model)
    m = trial.metrics
    assert not m["yield_fired"]
    assert m["cusum_max"] < 0.5 * Disagreement(3, 1e-3).threshold
    assert m["success"], m["final_angle_deg"]


def test_after_a_yield_the_persons_release_is_not_undone_by_the_models_gripper(valve, talos, valve_model):
    """Valve shared noisy_delayed, the seed of session 8's 27 N re-grasp (8658557041578716436):
    the test fires at 4.46 s (a false alarm: the person lags the model), the person finishes the
    turn and, at 8.17 s, engages with "open". The gripper must stay open while the person pulls
    away: the yield handed the gripper to them until they close it again. Before the fix it opened
    for one tick (the release cleared ``yielded``) and the model's own gripper, its phase held at
    "grip", closed it again at once (opened for 1 ms at 8.168 s, re-grasped at 8.169 s).
    With the command filter off (session 12's filter takes the person's noise out of the command and
    this false alarm with it; the trial is the scenario of the gripper's hand-over, not of the test)."""
    import dataclasses

    from teleassist.scenarios.runner import run_trial

    model = dataclasses.replace(valve_model, command_filter_hz=0.0)
    trial = run_trial(valve, "shared", 8658557041578716436, "noisy_delayed", robot=talos, model=model, duration=8.4)
    assert trial.metrics["yield_fired"]
    g = np.asarray(trial.log["grasped"], bool)[:, 1]  # the right hand holds the handle
    edges = np.diff(g.astype(int))
    assert (edges < 0).sum() == 1, "the person's release after the yield happens in the 8.4 s"
    assert (edges > 0).sum() == 1, "one grasp only: no re-grasp after the person's release"
    assert not g[-1]
