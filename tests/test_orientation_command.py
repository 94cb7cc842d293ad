"""The operator's orientation (issue 14 item 4): a ``rotation`` in the UDP JSON (a unit quaternion in
Pinocchio's order x, y, z, w) and in every :class:`HandCommand`; the hand turns to it, indexed from the
clutch press, at a bounded angular speed, within the wrist's joint limits."""

import json

import numpy as np
import pinocchio as pin
import pytest

from teleassist.assistant.operator_input import OperatorReader
from teleassist.sim.operators import HandCommand, OperatorCommand, UDPOperator

DT = 1e-3
K = 400.0 * np.eye(3)
DM = 40.0 * np.eye(3)


def _rz(a: float) -> np.ndarray:
    return pin.exp3(np.array([0.0, 0.0, a]))


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(Ra.T @ Rb)))


def _line(seq: int, rotation) -> bytes:
    return json.dumps({"t": 1.0, "seq": seq, "hands": {"left": {"position": [0.1, 0.2, 0.3], "rotation": rotation}}}).encode()


def test_udp_rotation_is_a_unit_quaternion_in_pinocchios_order_and_bad_ones_are_counted():
    with UDPOperator(port=0, hands=("left",), clock=lambda: 1.0) as op:
        a = 0.4  # [rad] about z: (x, y, z, w) = (0, 0, sin a/2, cos a/2)
        op.receive(_line(1, [0.0, 0.0, np.sin(a / 2), np.cos(a / 2)]), 1.0)
        R = op.command(1.0, None).hands["left"].rotation
        assert _angle(R, _rz(a)) < 1e-12
        bad = [([0, 0, 1], "malformed"), ("up", "malformed"), ([0, 0, 0, 1.5], "out_of_range"), ([0, 0, 0, 0], "out_of_range")]
        for k, (rot, _) in enumerate(bad):
            op.receive(_line(2 + k, rot), 1.0)
        op.receive(b'{"t": 1.0, "seq": 9, "hands": {"left": {"position": [0, 0, 0], "rotation": [0, NaN, 0, 1]}}}', 1.0)
        assert op.rejected["malformed"] == 2 and op.rejected["out_of_range"] == 2 and op.rejected["nonfinite"] == 1
        assert _angle(op.command(1.0, None).hands["left"].rotation, _rz(a)) < 1e-12  # still the last good one


def _cmd(R, mode="indexed", engaged=True):
    return OperatorCommand.with_variance(0.0, {"right": HandCommand((0, 0, 0), rotation=R, mode=mode)}, 1e-4, engaged=engaged)


def test_an_indexed_orientation_turns_the_hand_by_the_device_rotation_since_clutch_press():
    r = OperatorReader(["right"], DT)
    zeta = np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    hand = pin.exp3(np.array([0.3, -0.2, 0.1]))
    dev0 = pin.exp3(np.array([1.0, 0.5, 0.0]))  # the device's own orientation at press: irrelevant
    r.read(_cmd(dev0), zeta, K, DM, 4.0, [hand])
    turn = _rz(0.5)  # the device turns by 0.5 rad about the world's z
    op = r.read(_cmd(turn @ dev0), zeta, K, DM, 4.0, [hand])
    assert _angle(op.rotation[0], turn @ hand) < 1e-12
    absolute = r.read(_cmd(turn, mode="absolute"), zeta, K, DM, 4.0, [hand])
    assert _angle(absolute.rotation[0], turn) < 1e-12
    assert r.read(_cmd(None), zeta, K, DM, 4.0, [hand]).rotation is None  # no rotation given: none asked


class _TurningDevice:
    """Holds the hand where the clutch was pressed and turns the device by ``angle`` about the
    world's z from t = 0.2 s on (a step: the assistant's rate limit has to smooth it)."""

    def __init__(self, angle: float) -> None:
        self.angle = angle

    def command(self, t, observation):
        R = _rz(self.angle if t >= 0.2 else 0.0)
        return OperatorCommand.with_variance(t, {"right": HandCommand((0, 0, 0), rotation=R, mode="indexed")}, 1e-4)


@pytest.mark.parametrize("mode", ["teleop", "shared"])
def test_the_hand_turns_to_the_operators_orientation_at_a_bounded_rate_within_joint_limits(mode, valve, talos, valve_model):
    from teleassist.scenarios.runner import run_trial

    angle = 0.5  # [rad], 29°
    tr = run_trial(valve, mode, 0, robot=talos, model=valve_model, duration=1.5, operator=_TurningDevice(angle), early_stop=False)
    log = tr.log
    quats = np.asarray(log["rotation_target"])[:, 0]  # (N, 4) x, y, z, w
    R = [pin.Quaternion(qv).toRotationMatrix() for qv in quats]
    steps = np.array([_angle(R[k], R[k + 1]) for k in range(len(R) - 1)])
    assert steps.max() <= 2.0 * DT + 1e-9  # max_angular_speed 2 rad/s: the device's step is no torque step
    assert _angle(R[0], R[-1]) == pytest.approx(angle, abs=1e-6)  # the target turned by the device's turn
    # the hand itself got there (the orientation law, 100 /s², through the QP) and never passed a joint limit
    data = talos.model.createData()
    q_end = np.asarray(log["q"])[-1]
    pin.forwardKinematics(talos.model, data, q_end)
    hand_R = talos.hand_placement(data, "right").rotation
    assert _angle(hand_R, R[-1]) < np.deg2rad(3.0)
    q = np.asarray(log["q"])
    lo, hi = talos.model.lowerPositionLimit, talos.model.upperPositionLimit
    assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    assert np.all(np.isfinite(np.asarray(log["tau"])))
