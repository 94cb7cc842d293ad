"""A pose model's hands on a held object (teleassist.assistant.held): the release's orientation reached
(within 1 σ per dimension, or past it along the way the object turns) and the weld-leaving thresholds as
task-file keys. Constructed inputs: no closed loop."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from teleassist.assistant.held import ReleaseOrientation, WeldLeave, rotation_errors
from teleassist.errors import ConfigError, InputError
from teleassist.scenarios import load_task
from teleassist.scenarios.task import tasks_dir


def _quat_z(deg: float) -> np.ndarray:
    """A rotation about the world z axis by ``deg`` as a quaternion (x, y, z, w)."""
    h = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(h), math.cos(h)])


def _component(deg: float, sigma_deg: float):
    """A one-hand pose component (13 values, 12 × 12 covariance) whose orientation is z by ``deg``,
    σ ``sigma_deg`` per rotational dimension."""
    mean = np.zeros(13)
    mean[3:7] = _quat_z(deg)
    cov = np.eye(12) * 1e-4
    cov[3:6, 3:6] = np.eye(3) * math.radians(sigma_deg) ** 2
    return SimpleNamespace(mean=mean, cov=cov)


def test_rotation_errors_are_the_per_dimension_mahalanobis_distance_to_the_components_orientation():
    comp = _component(90.0, 5.0)
    m2, e = rotation_errors(comp, _quat_z(80.0), 1)
    assert np.allclose(e[0], [0.0, 0.0, math.radians(-10.0)], atol=1e-12)  # from the component to the hand
    assert m2 == pytest.approx((10.0 / 5.0) ** 2 / 3.0, rel=1e-9)


def test_the_release_orientation_is_reached_within_one_sigma_or_once_past_it_along_the_turn():
    """The hold 90° from the grasp, σ 5°: a hand turning from 0° has not reached it at 80° (2 σ), has at
    88° (0.4 σ) and at 110° (4 σ past it: its error has turned against the one it had at 0°); a wait for
    another change (a new key) starts afresh from where the hand then is."""
    comp = _component(90.0, 5.0)
    r = ReleaseOrientation()
    assert not r.update(1, comp, _quat_z(0.0), 1)
    assert not r.update(1, comp, _quat_z(80.0), 1)
    assert r.update(1, comp, _quat_z(88.0), 1)
    assert r.update(1, comp, _quat_z(110.0), 1)
    assert not r.clear() and not r.reached
    # a new wait starts afresh from where the hand then is; a quaternion's sign does not matter
    assert not r.update(3, comp, -_quat_z(60.0), 1)  # the hand at 60°, 6 σ short
    assert r.update(3, comp, -_quat_z(120.0), 1)  # past the hold: reached


def test_the_gripper_stops_pulling_a_welded_object_once_its_orientation_is_at_the_release():
    """ModelGripper.pull at the phase limit of a release with the hands 3 cm short of the hold (m² > 1)
    winds up a pull; with ``orientation_at_hold`` the pull is dropped at once, the hold counts as reached
    (``at_hold``) and nothing winds up while it stays set."""
    from teleassist.assistant.gripper import ModelGripper

    model = SimpleNamespace(grip=np.array([0.0, 1.0, 1.0, 0.0]), time_mean=np.array([0.1, 0.4, 0.6, 0.9]),
                            grip_wait=0.15, duration=10.0, n_components=4, grasp_speed=0.02,
                            grip_changes=lambda: (np.array([0.3, 0.7]), np.array([1.0, 0.0])))
    g = ModelGripper(model)
    g.closed, g.next = True, 1  # holding, the release awaited
    means = np.zeros((4, 3))
    precisions = np.repeat(np.eye(3)[None] / 0.01**2, 4, axis=0)  # σ 1 cm
    x = np.array([0.0, -0.03, 0.0])  # 3 cm short of the hold (component 3 at the origin)
    phase = float(g.phase_limit)
    for _ in range(50):
        e_I, m2 = g.pull(x, phase, means, precisions, 1e-3)
    assert m2 > 1.0 and np.linalg.norm(e_I) > 1e-3 and not g.at_hold(m2)
    g.orientation_at_hold = True
    for _ in range(5):
        e_I, m2 = g.pull(x, phase, means, precisions, 1e-3)
        assert np.linalg.norm(e_I) == 0.0
    assert g.at_hold(m2)
    assert g.update(False, 0.0, m2) is False  # the release is made


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(distance=0.0), "weld_leave_distance"),
        (dict(distance=float("nan")), "weld_leave_distance"),
        (dict(on_plane=0.05), "weld_on_plane"),
        (dict(on_plane=-0.01), "weld_on_plane"),
        (dict(trust=0.5), "weld_leave_trust"),
    ],
)
def test_weld_leave_thresholds_out_of_their_range_are_input_errors_naming_the_key(kw, words):
    with pytest.raises(InputError, match=words):
        WeldLeave(**kw)


def _variant(tmp_path, old, new):
    text = (tasks_dir() / "valve_turn_pose.toml").read_text()
    assert old in text
    p = tmp_path / "pose.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_the_weld_leave_thresholds_are_task_file_keys_with_todays_values_as_defaults(tmp_path):
    """``[sharing] weld_leave_distance / weld_on_plane / weld_leave_trust`` reach the task (the shipped
    file's values are the defaults: a task without them, e.g. valve_turn, gets the same); out of range
    is a ConfigError naming the key."""
    pose, plain = load_task("valve_turn_pose"), load_task("valve_turn")
    for t in (pose, plain):
        assert (t.sharing.weld_leave_distance, t.sharing.weld_on_plane, t.sharing.weld_leave_trust) == (0.04, 0.02, 1e4)
    t = load_task(_variant(tmp_path, "weld_leave_distance = 0.04", "weld_leave_distance = 0.07"))
    assert t.sharing.weld_leave_distance == 0.07
    for old, new, field in [
        ("weld_leave_distance = 0.04", "weld_leave_distance = -0.04", "sharing.weld_leave_distance"),
        ("weld_on_plane = 0.02", "weld_on_plane = 0.05", "sharing.weld_on_plane"),
        ("weld_leave_trust = 1e4", "weld_leave_trust = 0.5", "sharing.weld_leave_trust"),
        ("weld_leave_trust = 1e4", 'weld_leave_trust = "high"', "sharing.weld_leave_trust"),
    ]:
        with pytest.raises(ConfigError) as err:
            load_task(_variant(tmp_path, old, new))
        assert err.value.field == field
