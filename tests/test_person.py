"""The reacting operator (teleassist.sim.person): closed loop on what it sees, rests when the robot
does what it wants; passive and absent operators; shared mode finishes with a released clutch or a
resting device, and the log tells a dropped link from a released clutch."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from teleassist.sim.person import AbsentOperator, Goal, PassiveOperator, ReactingOperator

DT = 1e-3


@dataclass
class _Obs:
    t: float
    hand_pos: np.ndarray
    hand_vel: np.ndarray
    grasped: dict = field(default_factory=lambda: {"right": None})
    hand_names: tuple = ("right",)

    def hand_index(self, h):
        return self.hand_names.index(h)


def _teleop(op, goal, T=6.0, start=(0.4, -0.2, 0.0)):
    """A kinematic robot hand that follows the indexed device exactly (ideal teleoperation): returns
    the time the hand gets within 1.5 cm of ``goal`` for good (NaN if never) and the hand path."""
    x = np.array(start, float)
    anchor = None
    reached = np.nan
    for k in range(int(T / DT)):
        t = k * DT
        cmd = op.command(t, _Obs(t, x[None].copy(), np.zeros((1, 3))))
        if cmd is not None and cmd.engaged:
            d = cmd.hands["right"].position
            if anchor is None:
                anchor = (d.copy(), x.copy())
            x_new = anchor[1] + d - anchor[0]
            x = x_new
        else:
            anchor = None
        if np.linalg.norm(x - goal) < 0.015:
            reached = t if np.isnan(reached) else reached
        else:
            reached = np.nan
    return reached, x


GOAL = np.array([0.55, -0.1, 0.1])


def _person(delay, seed=0, **kw):
    return ReactingOperator([Goal({"right": GOAL}, None, 0.01)], rng=np.random.default_rng(seed), delay=delay, **kw)


def test_the_reacting_operator_reaches_its_intent_in_teleop_and_takes_longer_with_more_delay():
    times = {}
    for delay in (0.1, 0.2, 0.4):
        ts = []
        for seed in range(3):
            op = _person(delay, seed)
            op.expect_assistance(False)
            t, x = _teleop(op, GOAL)
            assert np.isfinite(t) and np.linalg.norm(x - GOAL) < 0.015, (delay, seed)
            assert 2 <= op.submovements <= 25
            ts.append(t)
        times[delay] = np.mean(ts)
    assert times[0.1] < times[0.2] < times[0.4]  # each correction waits for its outcome to be seen


def test_the_reacting_operator_is_deterministic_for_a_seed():
    runs = []
    for _ in range(2):
        op = _person(0.2, seed=7)
        op.expect_assistance(False)
        runs.append(_teleop(op, GOAL, T=2.0)[1])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_the_reacting_operator_rests_and_lets_go_when_the_robot_does_what_it_wants():
    op = _person(0.2, engagement="clutch")
    op.expect_assistance(True)
    start = np.array([0.4, -0.2, 0.0])
    engaged = []
    for k in range(int(3.0 / DT)):  # the robot moves the hand to the goal on its own in 2 s
        t = k * DT
        s = min(t / 2.0, 1.0)
        shape, dshape = 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / 2.0
        x = start + shape * (GOAL - start)
        v = dshape * (GOAL - start) if t < 2.0 else np.zeros(3)
        cmd = op.command(t, _Obs(t, x[None], v[None]))
        engaged.append(cmd.engaged)
    assert not any(engaged) and op.submovements == 0 and op.finished(3.0)


def test_a_clutch_person_takes_over_when_the_robot_does_not_move():
    op = _person(0.2, engagement="clutch", patience=1.0)
    op.expect_assistance(True)
    x = np.array([0.4, -0.2, 0.0])
    first = None
    for k in range(int(2.0 / DT)):
        t = k * DT
        cmd = op.command(t, _Obs(t, x[None], np.zeros((1, 3))))
        if cmd.engaged and first is None:
            first = t
    assert first == pytest.approx(0.2 + 1.0, abs=0.01)  # seen after the delay, then patience
    assert op.takeovers == 1 and op.submovements >= 1


def test_passive_and_absent_operators_hold_the_device_still():
    x = np.array([[0.4, -0.2, 0.0]])
    for cls, engaged in ((PassiveOperator, True), (AbsentOperator, False)):
        op = cls(["right"], dropouts=[(0.5, 0.6)])
        cmds = [op.command(k * 0.01, _Obs(k * 0.01, x + 0.01 * k, np.zeros((1, 3)))) for k in range(100)]
        assert cmds[55] is None  # link down
        live = [c for c in cmds if c is not None]
        assert all(c.engaged is engaged for c in live)
        assert all(np.array_equal(c.hands["right"].position, x[0]) for c in live)  # never moves


def test_shared_mode_finishes_with_a_released_clutch_and_the_log_tells_a_dropped_link_apart(valve, talos, valve_model):
    from teleassist.scenarios.runner import run_trial

    op = AbsentOperator(["right"], dropouts=[(1.0, 2.0)])
    trial = run_trial(valve, "shared", seed=2, model=valve_model, robot=talos, operator=op)
    log = trial.log
    assert trial.metrics["success"], trial.metrics
    t, up, engaged = log["t"], log["link_up"], log["engaged"]
    down = (t >= 1.0) & (t < 2.0)
    assert not up[down].any() and up[~down].all()  # the dropout is a link down
    assert not engaged.any()  # the clutch is released the whole time: no input, link up or not
    assert np.nanmax(log["authority"]) == 0.0
    assert trial.metrics["engaged_time"] == 0.0 and trial.metrics["device_path"] < 1e-9  # [m] (round-off)


def test_shared_mode_finishes_with_a_resting_engaged_device(valve, talos, valve_model):
    from teleassist.scenarios.runner import run_trial

    trial = run_trial(valve, "shared", seed=2, model=valve_model, robot=talos, operator=PassiveOperator(["right"]))
    assert trial.metrics["success"], trial.metrics
    assert trial.log["engaged"].all()
    rest = trial.log["operator_rest"]
    assert np.mean(rest > 0.99) > 0.8  # read as a weak vote most of the run


def test_a_person_who_took_over_gives_the_robot_its_patience_at_the_next_goal():
    """Episodic intervention: the robot does not move towards goal A, the person takes over and
    drives it there; then the robot moves on to goal B by itself 0.5 s later (within the 1 s
    patience): the person launches no movement of its own towards B and lets go of the clutch."""
    A, B = np.array([0.45, -0.2, 0.0]), np.array([0.45, -0.1, 0.0])
    op = ReactingOperator(
        [Goal({"right": A}, None, 0.01), Goal({"right": B}, None, 0.01)], rng=np.random.default_rng(0), delay=0.2, patience=1.0
    )
    op.expect_assistance(True)
    start = np.array([0.4, -0.2, 0.0])
    x, own, offset, anchor, t_A = start.copy(), start.copy(), np.zeros(3), None, None
    engaged = []
    for k in range(int(6.0 / DT)):
        t = k * DT
        v = np.zeros(3)
        if t_A is None and op.goal_index >= 1:
            t_A, base = t, x.copy()  # goal A seen reached: 0.5 s later the robot moves on to B in 1 s
        if t_A is not None:
            s = min(max((t - t_A - 0.5) / 1.0, 0.0), 1.0)
            own = base - offset + (10 * s**3 - 15 * s**4 + 6 * s**5) * (B - base)
            v = (30 * s**2 - 60 * s**3 + 30 * s**4) * (B - base) if 0.0 < s < 1.0 else np.zeros(3)
        cmd = op.command(t, _Obs(t, x[None].copy(), v[None]))
        d = cmd.hands["right"].position
        if cmd.engaged and anchor is None:
            anchor = d.copy()
        if not cmd.engaged and anchor is not None:
            offset, anchor = offset + d - anchor, None  # indexed device: the offset stays where it was
        x = own + offset + (d - anchor if anchor is not None else 0.0)
        engaged.append(cmd.engaged)
    assert op.takeovers == 1  # it did take over for A
    towards_B = [e for e in op.events if e[1].startswith("submovement") and e[2] == 1]
    assert towards_B == []  # and made no movement of its own towards B
    assert op.finished(6.0) and not engaged[-1]  # B reached by the robot, clutch released
    assert np.linalg.norm(x - B) < 0.01


def test_the_patience_for_a_goal_starts_when_the_previous_one_is_done():
    """The hand waits at A for its grasp (made at 0.9 s, seen at 1.1 s: within the 1 s patience),
    then the robot moves on to B at 1.5 s (seen at 1.7 s). The person was unhappy about the grasp,
    not about B: its patience for B starts at 1.1 s, so it never takes over (it took over at 1.2 s
    when the wait for the grasp was charged to B)."""
    A, B = np.array([0.45, -0.2, 0.0]), np.array([0.45, -0.1, 0.0])
    op = ReactingOperator(
        [Goal({"right": A}, True, 0.01), Goal({"right": B}, None, 0.01)], rng=np.random.default_rng(0), delay=0.2, patience=1.0,
        perception_noise=0.0, depth_noise=0.0,
    )
    op.expect_assistance(True)
    for k in range(int(4.0 / DT)):
        t = k * DT
        s = min(max((t - 1.5) / 1.0, 0.0), 1.0)
        x = A + (10 * s**3 - 15 * s**4 + 6 * s**5) * (B - A)
        v = (30 * s**2 - 60 * s**3 + 30 * s**4) * (B - A) if 0.0 < s < 1.0 else np.zeros(3)
        op.command(t, _Obs(t, x[None], v[None], {"right": "valve" if t >= 0.9 else None}))
    assert op.takeovers == 0 and op.submovements == 0 and op.finished(4.0)


def test_a_robot_still_converging_on_a_passed_via_is_progressing():
    """The via V (3 cm tolerance) is seen reached while the robot still converges on it for 1.2 s
    (the demonstrations stop at each key point), then goes on to the goal G: the person, watching,
    never takes over (it did at delay + patience, judging only motion towards G)."""
    S, V, G = np.array([0.40, -0.30, 0.0]), np.array([0.40, -0.20, 0.0]), np.array([0.50, -0.20, 0.0])
    op = ReactingOperator(
        [Goal({"right": V}, None, 0.03, via=True), Goal({"right": G}, None, 0.01)], rng=np.random.default_rng(0), delay=0.2,
        patience=1.0, perception_noise=0.0, depth_noise=0.0,
    )
    op.expect_assistance(True)

    def mj(a, b, t0, T, t):
        s = min(max((t - t0) / T, 0.0), 1.0)
        return a + (10 * s**3 - 15 * s**4 + 6 * s**5) * (b - a), (30 * s**2 - 60 * s**3 + 30 * s**4) / T * (b - a) if 0 < s < 1 else np.zeros(3)

    for k in range(int(5.0 / DT)):
        t = k * DT
        x, v = mj(S, V, 0.0, 2.5, t) if t < 2.5 else mj(V, G, 2.5, 1.5, t)
        op.command(t, _Obs(t, x[None], v[None]))
    assert op.takeovers == 0 and op.submovements == 0 and op.finished(5.0)


@dataclass
class _Obs6(_Obs):
    hand_rot: np.ndarray = field(default_factory=lambda: np.eye(3)[None])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_a_person_with_an_orientation_goal_turns_the_hand_there_and_one_without_sends_no_rotation():
    """Ideal 6-D teleoperation (the hand follows the indexed device in position and rotation): a goal 0.8 rad
    away about z and 10 cm away is reached within its tolerances (1 cm, 0.1 rad) by a few submovements,
    the same for a seed; a position-only intent sends no rotation and draws the same numbers as before."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    goal_R = _rz(0.8) @ R0
    finals = []
    for _ in range(2):
        op = ReactingOperator([Goal({"right": GOAL}, None, 0.01, rotations={"right": goal_R})], rng=np.random.default_rng(3), delay=0.2)
        op.expect_assistance(False)
        x, R = np.array([0.45, -0.1, 0.1]), R0.copy()
        anchor = None
        for k in range(int(5.0 / DT)):
            t = k * DT
            cmd = op.command(t, _Obs6(t, x[None].copy(), np.zeros((1, 3)), hand_rot=R[None].copy()))
            hc = cmd.hands["right"]
            assert hc.rotation is not None and hc.mode == "indexed"
            if cmd.engaged:
                if anchor is None:
                    anchor = (hc.position.copy(), x.copy(), hc.rotation.copy(), R.copy())
                x = anchor[1] + hc.position - anchor[0]
                R = hc.rotation @ anchor[2].T @ anchor[3]
            else:
                anchor = None
        ang = np.arccos(np.clip(0.5 * (np.trace(goal_R @ R.T) - 1.0), -1.0, 1.0))
        assert op.finished(t) and np.linalg.norm(x - GOAL) < 0.015 and ang < 0.1 + 3 * 0.035, (x, ang)
        assert 1 <= op.submovements <= 15
        finals.append(R)
    np.testing.assert_array_equal(finals[0], finals[1])
    op = _person(0.2, seed=7)
    op.expect_assistance(False)
    cmd = op.command(0.0, _Obs(0.0, GOAL[None].copy(), np.zeros((1, 3))))  # no hand_rot needed without rotations
    assert cmd.hands["right"].rotation is None
    with pytest.raises(Exception, match="Goal.rotations"):
        Goal({"right": GOAL}, rotations={"right": np.ones((3, 3))})


def test_a_person_who_sees_the_hand_holding_does_not_insist_on_the_grasp_goals_orientation():
    """The hand at a grasp goal, seen holding, 0.3 rad (17 deg) off the goal's orientation (tolerance 0.1 rad):
    the grasp is done (the hand's orientation is the held object's), the person goes on to the next goal
    and never takes over to drive the hand back to the grasp; a goal where it lets go is still judged in
    orientation (through a weld it shows how far the wheel turned): no release request 0.3 rad off."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    handle, turned = np.array([0.45, -0.2, 0.0]), np.array([0.45, -0.1, 0.1])
    intent = [Goal({"right": handle}, True, 0.01, rotations={"right": R0}),
              Goal({"right": turned}, True, 0.01, rotations={"right": R0})]
    op = ReactingOperator(intent, rng=np.random.default_rng(1), delay=0.2, engagement="clutch")
    op.expect_assistance(True)
    R = _rz(0.3) @ R0
    for k in range(int(2.0 / DT)):  # the robot holds the handle, turned 0.3 rad, for 2 s
        t = k * DT
        op.command(t, _Obs6(t, handle[None].copy(), np.zeros((1, 3)), grasped={"right": "handle"}, hand_rot=R[None].copy()))
    assert op.goal_index == 1, op.events  # (old code: 0)
    assert not any(e[1] == "take over" and e[2] == 0 for e in op.events), op.events
    # without assistance (teleoperation) nobody else turns the wrist: the person keeps judging the orientation of
    # the goals that keep holding (the grasp itself is done at its contact, "Contact"), and turns the wrist there
    alone = ReactingOperator(intent, rng=np.random.default_rng(1), delay=0.2, engagement="clutch")
    alone.expect_assistance(False)
    for k in range(int(2.0 / DT)):
        t = k * DT
        alone.command(t, _Obs6(t, handle[None].copy(), np.zeros((1, 3)), grasped={"right": "handle"}, hand_rot=R[None].copy()))
    assert alone.goal_index == 1 and any(e[2] == 1 and " rad in " in e[1] for e in alone.events), alone.events
    release = ReactingOperator([Goal({"right": handle}, False, 0.05, rotations={"right": R0})], rng=np.random.default_rng(1), delay=0.2)
    release.expect_assistance(False)
    for k in range(int(0.5 / DT)):
        t = k * DT
        release.command(t, _Obs6(t, handle[None].copy(), np.zeros((1, 3)), grasped={"right": "handle"}, hand_rot=R[None].copy()))
    assert release._grip.get("right") is not False and release.submovements >= 1, release.events


def test_two_hands_holding_one_object_are_judged_by_the_objects_orientation():
    """Teleoperation: two hands seen holding the same box at the lift goal, each wrist 0.15 rad off its own goal
    orientation about z but in opposite directions (the grip was made so; the box itself is as the person wants
    it): the goal is reached (the box's seen error, the hands' mean, is ~0; old code: each wrist 0.15 > 0.1 rad,
    not reached, the person kept turning the wrists of a rigid box). Both turned the same 0.3 rad (the box
    turned): not reached, and the correction turns both wrists by the same rotation."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    pos = {"left": np.array([0.45, 0.15, 0.1]), "right": np.array([0.45, -0.15, 0.1])}
    lift = {h: p + [0.0, 0.0, 0.1] for h, p in pos.items()}
    intent = [Goal(pos, True, 0.01, rotations={"left": R0, "right": R0}),
              Goal(lift, True, 0.01, rotations={"left": R0, "right": R0})]
    hands = ("left", "right")
    P = np.stack([lift[h] for h in hands])
    for offs, reached in (((0.15, -0.15), True), ((0.3, 0.3), False)):
        op = ReactingOperator(intent, hands, rng=np.random.default_rng(4), delay=0.2, engagement="clutch", rotation_noise=0.0)
        op.expect_assistance(False)
        R = np.stack([_rz(a) @ R0 for a in offs])
        first = None
        for k in range(int(0.6 / DT)):
            t = k * DT
            cmd = op.command(t, _Obs6(t, P.copy(), np.zeros((2, 3)), grasped={"left": "box/left", "right": "box/right"},
                                      hand_names=hands, hand_rot=R.copy()))
            if first is None and op._move is not None:
                first = op._move.turn.copy()
        assert (op.goal_index == 2) == reached, (offs, op.events)
        if not reached:
            np.testing.assert_allclose(first[0], first[1], atol=0.1)  # motor noise only (0.07 x 0.3 rad per axis and hand)
            assert first[0][2] == pytest.approx(-0.3, abs=0.1)


def test_an_unassisted_6d_person_takes_a_grasp_as_done_where_it_was_made():
    """Teleoperation, 6-D intent: the hand seen holding the handle 1.8 cm from the spot the person aimed at (the
    grasp goal's tolerance 1.2 cm; a weld keeps it there): the grasp goal is reached and the person goes on
    to the next goal instead of pushing the held hand (old code: goal 0, corrections towards the grasp spot)."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    handle = np.array([0.45, -0.2, 0.0])
    intent = [Goal({"right": handle}, True, 0.012, rotations={"right": R0}),
              Goal({"right": handle + [0.0, 0.05, 0.05]}, True, 0.025, rotations={"right": _rz(0.4) @ R0})]
    op = ReactingOperator(intent, rng=np.random.default_rng(5), delay=0.2, engagement="clutch", perception_noise=0.0,
                          depth_noise=0.0, rotation_noise=0.0)
    op.expect_assistance(False)
    x = handle + [0.0, 0.018, 0.0]
    for k in range(int(0.5 / DT)):
        t = k * DT
        op.command(t, _Obs6(t, x[None].copy(), np.zeros((1, 3)), grasped={"right": "valve/handle"}, hand_rot=R0[None].copy()))
    assert op.goal_index == 1, op.events
    assert not any(e[1].startswith("submovement") and e[2] == 0 for e in op.events), op.events


def _lagging_teleop(op, x, R, T, tau=0.5, stop=None):
    """6-D teleoperation with a hand that lags the indexed device (first order, time constant ``tau`` [s], in
    position and rotation) and holds where it is while the clutch is released; with ``stop`` [rad] the hand's
    turn about z from its start stops there (a wrist at its joint limit). Returns the final hand pose, the
    fraction of the time engaged and the largest angle [rad] between the commanded and the hand's orientation."""
    from teleassist.sim.person import _exp3, _log3

    R_start = R.copy()
    anchor, target, target_R = None, x.copy(), R.copy()
    engaged, worst = 0, 0.0
    for k in range(int(T / DT)):
        t = k * DT
        v = (target - x) / tau
        cmd = op.command(t, _Obs6(t, x[None].copy(), v[None].copy(), hand_rot=R[None].copy()))
        hc = cmd.hands["right"]
        if cmd.engaged:
            engaged += 1
            if anchor is None:
                anchor = (hc.position.copy(), x.copy(), hc.rotation.copy(), R.copy())
            target, target_R = anchor[1] + hc.position - anchor[0], hc.rotation @ anchor[2].T @ anchor[3]
        else:
            anchor, target, target_R = None, x.copy(), R.copy()  # released: the robot holds the hand
        x = x + DT / tau * (target - x)
        R = _exp3(DT / tau * _log3(target_R @ R.T)) @ R
        if stop is not None:
            w = _log3(R @ R_start.T)
            if w[2] > stop:
                R = _rz(stop) @ R_start
        worst = max(worst, float(np.linalg.norm(_log3(target_R @ R.T))))
    return x, R, engaged * DT / T, worst


def test_an_unassisted_6d_person_holds_the_clutch_while_the_hand_catches_up():
    """Teleoperation with a hand that lags the device by 0.5 s: the hand still turning after a submovement is the
    person's own command being followed, so a "clutch" person who knows the robot does not assist keeps the clutch
    until its goals are done (no release, no 1 s patience to take it again), and gets there within 5 s; with
    assistance the same person lets go of a hand it sees progressing (old code: it let go in teleoperation too)."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    intent = [Goal({"right": GOAL}, None, 0.01, rotations={"right": _rz(0.8) @ R0}),
              Goal({"right": GOAL + [0.0, 0.1, 0.0]}, None, 0.01, rotations={"right": _rz(0.3) @ R0})]
    for assisted in (False, True):
        op = ReactingOperator(intent, rng=np.random.default_rng(2), delay=0.2, engagement="clutch", max_angular_speed=3.0)
        op.expect_assistance(assisted)
        _lagging_teleop(op, np.array([0.45, -0.1, 0.1]), R0.copy(), 8.0)
        releases = [e for e in op.events if e[1] == "release"]
        if assisted:
            assert releases, op.events
        else:
            assert not releases and op.takeovers == 0 and op.finished(8.0), op.events
            assert op.done_at < 5.0, op.events


def test_an_unassisted_6d_person_re_indexes_a_hand_that_does_not_follow():
    """Teleoperation, the wrist stops 0.5 rad into a 0.8 rad turn (a joint at its limit): the hand does not follow
    the device. A person holding the clutch adds a correction of the seen 0.3 rad at every look, the device
    running ever further ahead of the hand (old code: 3.1 rad ahead by 6 s, 10 corrections); this one sees the
    device asking for more than is left to do and re-indexes (releases, brings the device back over the hand,
    presses again), so the commanded orientation stays within 1 rad of the hand's (0.77 rad: one more push after
    the stop, then a re-index), and it keeps the clutch most of the time (80 %) and keeps trying."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    op = ReactingOperator([Goal({"right": GOAL}, None, 0.01, rotations={"right": _rz(0.8) @ R0})], rng=np.random.default_rng(3),
                          delay=0.2, engagement="clutch", max_angular_speed=3.0)
    op.expect_assistance(False)
    x, R, engaged, worst = _lagging_teleop(op, GOAL.copy(), R0.copy(), 6.0, stop=0.5)
    assert worst < 1.0, worst
    assert any(e[1] == "re-index" for e in op.events) and any(e[1] == "re-engage" for e in op.events), op.events
    assert engaged > 0.75, engaged
    assert op.submovements >= 3 and op.reindexes >= 1  # it keeps trying to turn the hand
