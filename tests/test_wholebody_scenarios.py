"""Both scenarios with ``talos`` standing (StandingWorld + WholeBodyQP through run_standing_trial)."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.scenarios.runner import run_standing_trial


@pytest.mark.parametrize("task", ["valve_turn", "bimanual_reach"])
def test_autonomous_trial_succeeds_standing_without_qp_fallback(task):
    """Seed 0, autonomous: the task's own success criterion holds, no QP step fell back, the robot
    stays on its feet (pelvis height within 5 cm of the start, pelvis within 10 cm horizontally), and
    no joint's torque steps by more than 5 N·m in one tick outside the 50 ms around a grasp or release
    (issue 12's bound; without the QP's torque-rate term: 7.4 N·m valve, 14.6 N·m box, the feet's
    internal yaw couple; with it 1.2 and 4.5 N·m, the box's a torso joint arriving on its stop)."""
    trial = run_standing_trial(task, "autonomous", 0)
    assert trial.metrics["success"], trial.metrics["reason"]
    assert trial.metrics["qp_fallbacks"] == 0
    assert trial.metrics["max_torque_step"] <= 5.0
    base = np.asarray(trial.log["q"])[:, :3]
    assert np.ptp(base[:, 2]) < 0.05
    assert np.max(np.linalg.norm(base[:, :2] - base[0, :2], axis=1)) < 0.10
