"""Issue 12 in shared mode: where the hands do not follow the plan, every replan (from the measured
state) opens with the LQT's one-step correction of the same velocity gap; the feedforward is
averaged over one replan period so that repeated pulse does not reach the torques."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.assistant import Assistant
from teleassist.scenarios.runner import fit_model, run_trial


@pytest.fixture(scope="module")
def bimanual_model(bimanual):
    return fit_model(bimanual)


def test_hands_that_do_not_follow_the_plan_get_no_replan_period_sawtooth(bimanual, bimanual_model, talos):
    """The hands held at rest mid-approach (phase 0.3, the demonstrations moving): each plan from
    the same measured state asks for the same one-step velocity correction û_0. Old code: u_model
    a 50 Hz sawtooth of 6 ↔ 14 m/s² (norm), up to 1.54 m/s² per tick; averaged over the replan
    period: ≤ 0.3 m/s² per tick (measured 0.19: the phase still advances), the push still there."""
    a = Assistant(bimanual_model, talos, mode="autonomous", warm_up=False)
    a.reset(phase=0.3)
    a.set_frames(bimanual.sample_scene(np.random.default_rng(0)).frames)
    q, v = talos.q_default.copy(), np.zeros(talos.model.nv)
    u = np.array([a.step(k * 1e-3, q, v).internals["u_model"] for k in range(300)])
    steps = np.linalg.norm(np.diff(u[100:], axis=0), axis=1)  # after the start fade [m/s²]
    assert steps.max() <= 0.3, steps.max()
    assert np.linalg.norm(u[100:], axis=1).min() > 5.0  # the model still pushes towards the plan [m/s²]


@pytest.mark.slow
def test_a_person_holding_the_lifted_box_lower_does_not_shake_the_torso(bimanual):
    """bimanual_reach shared noisy + delayed, seed 1794922045167220530 of session 7's final A: the
    person pushes the lifted box down (u_op ≈ −10 m/s²) while the model lifts; old code: a 50 Hz
    oscillation of the torso pitch's torque (−20 ↔ +8 N·m), 5.50 N·m per tick at t = 3.8 s. Torque
    steps ≤ 2 N·m per tick outside 50 ms of a grasp or release, and the box is lifted."""
    m = run_trial(bimanual, "shared", 1794922045167220530, condition="noisy_delayed", duration=4.0).metrics
    assert m["max_torque_step"] <= 2.0, m
    assert m["lift"] >= 0.03, m  # [m] on its way up (the task's 8 cm at its end)
