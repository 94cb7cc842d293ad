"""The box task (bimanual_reach) on boxes out of the demonstrated range: the model's grasp lands on
both handles (the TP-GMM's position and velocity floors, ``model.reg = [position, velocity]``)."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.assistant.gripper import ModelGripper
from teleassist.errors import ConfigError
from teleassist.scenarios import bimanual as box
from teleassist.scenarios import load_task
from teleassist.scenarios.runner import fit_model


def _hold_errors(task, model, rng_range: str, n: int = 20) -> np.ndarray:
    """The largest distance [m] of a hand's hold (the first component after the grasp, where the
    task waits for the gripper) from its handle, in ``n`` scenes sampled from ``rng_range``."""
    k = int(ModelGripper(model).holds[0])
    rng = np.random.default_rng(4242)  # scenes nobody tuned on
    out = []
    for _ in range(n):
        scene = task.sample_scene(rng, rng_range)
        means, _ = model.tpgmm.in_world(task.frames_for(scene))
        e = means[k, :6].reshape(2, 3) - box.handle_positions(task, scene)
        out.append(np.linalg.norm(e, axis=1).max())
    return np.asarray(out)


def test_the_grasp_hold_lands_on_both_handles_of_a_box_out_of_the_demonstrated_range(bimanual):
    """With one floor of 1e-4 for positions and velocities alike (1 cm), the robot frame kept ~10 % of
    the say at the grasp and the hold missed a handle by up to 2.5 cm in these scenes (1.4 cm in range;
    grasp distance 3 cm: out_of_range seeds 1 and 8 failed); with a 1 mm position floor 0.55 cm
    (0.13 cm in range), asserted within 1 cm (0.5 cm)."""
    model = fit_model(bimanual)
    assert _hold_errors(bimanual, model, "out").max() < 0.010
    assert _hold_errors(bimanual, model, "in").max() < 0.005


def test_the_old_single_floor_misses_the_handles_out_of_range(bimanual):
    """The same check on the old setting: it is what made the hands miss (so the test above tests the fix)."""
    old = bimanual.with_overrides({"model.reg": [1e-4, 1e-4]})  # = the old `reg = 1e-4`
    assert _hold_errors(old, fit_model(old), "out").max() > 0.02


def test_reg_is_one_number_or_a_position_and_a_velocity_floor(bimanual, tmp_path):
    assert bimanual.model.reg == (1e-6, 1e-4)
    np.testing.assert_array_equal(bimanual.model.reg_vector(6), [1e-6] * 6 + [1e-4] * 6)
    assert load_task("valve_turn").model.reg_vector(6) == 1e-5  # one number: every dimension
    for bad in ([1e-6], [1e-6, -1.0]):
        with pytest.raises(ConfigError) as err:
            bimanual.with_overrides({"model.reg": bad})
        assert err.value.field == "model.reg"


def test_the_first_plan_from_rest_is_faded_in_without_a_torque_step(bimanual, talos):
    """A box out of range, from rest: the first plan's opening kick (10 m/s² for one step of dt, then
    ramped out over the next) stepped the torso's torque by 4.7 N·m per tick in the first 20 ms;
    faded in over two replan periods, at most 2.3 N·m (asserted ≤ 3 N·m over the first 0.1 s)."""
    from teleassist.scenarios.runner import run_trial

    trial = run_trial(bimanual, "autonomous", 9, "out_of_range", robot=talos, duration=0.1)
    tau = np.asarray(trial.log["tau"])
    assert tau.shape[0] >= 99
    assert np.abs(np.diff(tau, axis=0)).max() <= 3.0
