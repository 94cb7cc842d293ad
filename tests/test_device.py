"""Device semantics: clutch (engaged), indexing, rate mode, a resting device, the UDP fields.

The readers here have the command filter off (``filter_hz=0``): these tests are about what a command
means; the filter, a separate stage after it, is tested in test_command_filter.py."""

import json

import numpy as np
import pytest

from teleassist.assistant.operator_input import OperatorReader
from teleassist.errors import InputError
from teleassist.sim.operators import HandCommand, OperatorCommand, UDPOperator

DT = 1e-3
K = 400.0 * np.eye(3)
DM = 40.0 * np.eye(3)


def _cmd(pos=(0, 0, 0), vel=(0, 0, 0), mode="absolute", engaged=True):
    return OperatorCommand.with_variance(0.0, {"right": HandCommand(pos, vel, mode=mode)}, 1e-4, engaged=engaged)


def _zeta(x):
    return np.concatenate([np.asarray(x, float), np.zeros(3)])


def test_a_released_clutch_is_no_input_and_is_told_apart_from_a_link_down():
    r = OperatorReader(["right"], DT, filter_hz=0.0)
    released = r.read(_cmd(engaged=False), _zeta([0.4, 0, 0]), K, DM, 4.0)
    down = r.read(None, _zeta([0.4, 0, 0]), K, DM, 4.0)
    assert released.u is None and released.link_up and not released.engaged
    assert down.u is None and not down.link_up and not down.engaged
    held = r.read(_cmd(), _zeta([0.4, 0, 0]), K, DM, 4.0)
    assert held.u is not None and held.link_up and held.engaged


def test_indexed_commands_add_the_device_displacement_to_the_hand_pose_at_clutch_press():
    r = OperatorReader(["right"], DT, filter_hz=0.0)
    hand = np.array([0.45, -0.2, -0.1])
    r.read(_cmd((1.0, 2.0, 3.0), mode="indexed"), _zeta(hand), K, DM, 4.0)  # press: device at (1, 2, 3)
    op = r.read(_cmd((1.05, 2.0, 2.98), mode="indexed"), _zeta(hand + 0.01), K, DM, 4.0)
    np.testing.assert_allclose(op.position, hand + [0.05, 0.0, -0.02], atol=1e-12)
    # release, move the device (repositioning it), press again: the motion while released is not applied
    r.read(_cmd((1.05, 2.0, 2.98), mode="indexed", engaged=False), _zeta(hand), K, DM, 4.0)
    r.read(_cmd((0.0, 0.0, 0.0), mode="indexed"), _zeta(hand), K, DM, 4.0)
    op = r.read(_cmd((0.0, 0.1, 0.0), mode="indexed"), _zeta(hand), K, DM, 4.0)
    np.testing.assert_allclose(op.position, hand + [0.0, 0.1, 0.0], atol=1e-12)


def test_rate_mode_integrates_the_velocity_into_a_target_from_the_pose_at_clutch_press():
    r = OperatorReader(["right"], DT, filter_hz=0.0)
    hand = np.array([0.45, -0.2, -0.1])
    v = np.array([0.1, 0.0, -0.05])  # [m/s]
    r.read(_cmd(vel=v, mode="rate"), _zeta(hand), K, DM, 4.0)  # press
    for _ in range(500):  # 0.5 s
        op = r.read(_cmd(vel=v, mode="rate"), _zeta(hand), K, DM, 4.0)
    np.testing.assert_allclose(op.position, hand + 0.5 * v, atol=1e-9)
    np.testing.assert_allclose(op.u, K @ (0.5 * v) + DM @ v, atol=1e-6)


def test_a_still_device_becomes_a_weak_vote_and_a_moving_one_a_whole_vote_again():
    r = OperatorReader(["right"], DT, filter_hz=0.0, rest_time=0.3, rest_ramp=0.2, rest_gain=1e4)
    hand = _zeta([0.45, -0.2, -0.1])
    sig = [r.read(_cmd((0.4, 0, 0)), hand, K, DM, 4.0).Sigma[0, 0] for _ in range(600)]
    assert sig[250] == pytest.approx(sig[0], rel=1e-12)  # still for less than rest_time: a whole vote
    assert sig[-1] == pytest.approx(1e4 * sig[0], rel=1e-9)  # at rest: Σ_op × rest_gain
    moved = r.read(_cmd((0.43, 0, 0)), hand, K, DM, 4.0)  # 3 cm > rest_radius
    for _ in range(60):  # rest_release = 50 ms
        moved = r.read(_cmd((0.43 + 0.0005 * _, 0, 0)), hand, K, DM, 4.0)
    assert moved.rest == 0.0 and moved.Sigma[0, 0] == pytest.approx(sig[0], rel=1e-12)


def test_in_shared_mode_a_resting_indexed_device_is_reindexed_onto_the_hand():
    r = OperatorReader(["right"], DT, filter_hz=0.0, reindex=True)
    r.read(_cmd((0, 0, 0), mode="indexed"), _zeta([0.4, 0, 0]), K, DM, 4.0)  # press at the hand
    for _ in range(2000):  # the robot moves the hand by 10 cm on its own while the device rests
        op = r.read(_cmd((0, 0, 0), mode="indexed"), _zeta([0.5, 0, 0]), K, DM, 4.0)
    np.testing.assert_allclose(op.position, [0.5, 0, 0], atol=1e-3)
    op = r.read(_cmd((0.0, 0.02, 0), mode="indexed"), _zeta([0.5, 0, 0]), K, DM, 4.0)
    np.testing.assert_allclose(op.position, [0.5, 0.02, 0], atol=1e-3)  # read from where the hand is now


def test_hand_command_mode_is_checked():
    with pytest.raises(InputError, match="HandCommand.mode"):
        HandCommand((0, 0, 0), mode="joystick")
    with pytest.raises(InputError, match="OperatorCommand.engaged"):
        OperatorCommand.with_variance(0.0, {"right": HandCommand((0, 0, 0))}, 1e-4, engaged="yes")


def test_udp_json_carries_engaged_and_mode():
    clock = [100.0]
    with UDPOperator(hands=("right",), clock=lambda: clock[0]) as op:
        base = {"t": 1.0, "hands": {"right": {"position": [0.4, 0, 0]}}}
        assert op._parse(json.dumps({**base, "seq": 1}), 100.0) is None
        assert op.command(0.0, None).engaged is True  # default
        assert op._parse(json.dumps({**base, "seq": 2, "engaged": False}), 100.0) is None
        assert op.command(0.0, None).engaged is False
        rate = {"t": 1.0, "seq": 3, "hands": {"right": {"velocity": [0.1, 0, 0], "mode": "rate"}}}
        assert op._parse(json.dumps(rate), 100.0) is None
        assert op.command(0.0, None).hands["right"].mode == "rate"
        assert op._parse(json.dumps({**base, "seq": 4, "engaged": "yes"}), 100.0) == "malformed"
        bad_mode = {"t": 1.0, "seq": 5, "hands": {"right": {"position": [0.4, 0, 0], "mode": "x"}}}
        assert op._parse(json.dumps(bad_mode), 100.0) == "malformed"
