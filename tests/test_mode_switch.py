"""A teleop -> shared switch: the assistant carries on from where the person left the task.

The simulated person drives valve_turn in pure teleoperation, then lets go of the device (no
command) and the mode is switched to shared (what the console's key 2 does). The phase did not
drive the hands in teleop (it lagged); on the switch it is re-localised from the measured state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleassist.assistant import Assistant
from teleassist.robot import load_robot
from teleassist.scenarios import load_task
from teleassist.scenarios.runner import AssistantController, fit_model
from teleassist.sim import World, run

pytestmark = pytest.mark.slow


def _teleop_then_shared(seed: int, t_switch: float, duration: float, after_release: bool = False):
    """Teleop until ``t_switch`` [s] (and, with ``after_release``, until the person has let go of
    the handle it held: when that is depends on the closed loop), then shared with nobody."""
    task = load_task("valve_turn")
    robot = load_robot(task.robot)
    rng = np.random.default_rng(seed)
    scene = task.sample_scene(rng, "in")
    world = World(robot, task.objects(scene), control_dt=1e-3)
    assistant = Assistant(fit_model(task), robot, mode="teleop", control_dt=1e-3)
    person = task.operator(scene, rng, "nominal")
    person.expect_assistance(False)
    seen = {}

    class PersonThenNobody:
        def command(self, t, observation):
            if assistant.mode == "teleop" and observation.grasped["right"] is not None:
                seen["gripped"] = True
            if t < t_switch or (after_release and assistant.mode == "teleop" and not (seen.get("gripped") and observation.grasped["right"] is None)):
                return person.command(t, observation)
            if assistant.mode == "teleop":
                seen.update(t=t, phase_before=assistant.phase, angle=observation.objects["valve"].angle, held=observation.grasped["right"] is not None)
                assistant.set_mode("shared")
                seen["phase_after"] = assistant.phase
            return None

    try:
        log = run(world, AssistantController(assistant, scene), PersonThenNobody(), duration, seed=seed)
    finally:
        assistant.close()
    return task, scene, log, assistant, seen


def test_switched_to_shared_mid_turn_the_assistant_turns_on_without_letting_go():
    task, scene, log, assistant, seen = _teleop_then_shared(seed=0, t_switch=3.0, duration=7.0)
    assert seen["held"] and 10.0 < math.degrees(seen["angle"]) < 60.0  # the person left it mid-turn
    grasp_change = assistant.gripper.changes[0]
    assert seen["phase_after"] > max(seen["phase_before"], grasp_change)  # in the turn, not the approach
    after = log["t"] >= 3.0
    target = task.success(log, scene)["target_deg"]
    angle = np.degrees(log["valve_angle"][after])
    reached = np.flatnonzero(angle >= target - 5.0)
    assert reached.size, f"the valve stopped at {angle.max():.1f} deg of {target:.1f}"
    held = log["grasped"][after][: reached[0] + 1, log.header["hands"].index("right")]
    assert held.all(), "the gripper let go of the handle before the turn was done (the task restarted)"
    assert abs(angle[-1] - target) <= 15.0


def test_switched_to_shared_after_the_persons_release_the_assistant_does_not_start_again():
    task, scene, log, assistant, seen = _teleop_then_shared(seed=4, t_switch=5.0, duration=11.0, after_release=True)
    assert not seen["held"] and math.degrees(seen["angle"]) > 60.0  # the person turned it and let go
    assert seen["t"] <= 9.0  # and 2 s of shared mode follow
    assert seen["phase_after"] >= assistant.gripper.changes[-1]  # the retract, not the rest pose at the start
    after = log["t"] >= seen["t"]
    right = log.header["hands"].index("right")
    assert not log["grasped"][after][:, right].any()  # no second grasp
    assert np.degrees(np.ptp(log["valve_angle"][after])) < 1.0  # the valve is left as the person left it
