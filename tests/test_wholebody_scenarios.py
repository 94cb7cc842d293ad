"""Both scenarios with ``talos`` standing (StandingWorld + WholeBodyQP through run_standing_trial)."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.robot import load_robot
from teleassist.scenarios.runner import run_standing_trial


def _fastest_arrival_on_a_limit(trial) -> float:
    """The largest |q̇| [rad/s] of an actuated joint in the tick before it came onto its position limit."""
    talos = load_robot("talos")
    lo, hi = np.asarray(talos.q_min[7:]), np.asarray(talos.q_max[7:])
    q, v = np.asarray(trial.log["q"])[:, 7:], np.asarray(trial.log["v"])[:, 6:]
    at = (q < lo + 1e-6) | (q > hi - 1e-6)
    k, j = np.nonzero(at[1:] & ~at[:-1])
    return float(np.abs(v[k, j]).max()) if k.size else 0.0


@pytest.mark.parametrize("task", ["valve_turn", "bimanual_reach"])
def test_autonomous_trial_succeeds_standing_without_qp_fallback(task):
    """Seed 0, autonomous: the task's own success criterion holds, no QP step fell back, the robot
    stays on its feet (pelvis height within 5 cm of the start, pelvis within 10 cm horizontally), and
    no joint's torque steps by more than 5 N·m in one tick outside the 50 ms around a grasp or release
    (issue 12's bound; without the QP's torque-rate term: 7.4 N·m valve, 14.6 N·m box, the feet's
    internal yaw couple; with it 1.2 and 4.5 N·m, the box's a torso joint arriving on its stop).
    No joint arrives on its position limit faster than 0.05 rad/s: the limits' bounds are met in
    the accelerations the robot makes, not only in the QP's (holding the box, the torso pitch made
    1.3 of the 4.8 rad/s² its bound asked and hit its stop at 0.24-0.28 rad/s)."""
    trial = run_standing_trial(task, "autonomous", 0)
    assert trial.metrics["success"], trial.metrics["reason"]
    assert trial.metrics["qp_fallbacks"] == 0
    assert trial.metrics["max_torque_step"] <= 5.0
    assert _fastest_arrival_on_a_limit(trial) <= 0.05
    base = np.asarray(trial.log["q"])[:, :3]
    assert np.ptp(base[:, 2]) < 0.05
    assert np.max(np.linalg.norm(base[:, :2] - base[0, :2], axis=1)) < 0.10
