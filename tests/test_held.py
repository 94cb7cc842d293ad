"""A pose model's hands on a held object (teleassist.assistant.held): the release's orientation reached
(within 1 σ per dimension, or past it along the way the object turns) and the weld-leaving thresholds as
task-file keys. Constructed inputs: no closed loop."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from teleassist.assistant.held import ReleaseOrientation, WeldLeave, held_centres, rotation_errors, turn_with_held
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


def test_the_held_objects_centre_is_the_circle_through_the_gripping_components_in_their_plane():
    """held_centres: components on an arc of 100° (radius 0.1 m, centre c, a tilted plane, 2 mm of
    noise) and off-path open-gripper ones: the centre within 1 cm (a tenth of the radius); a hand without a plane (NaN n̂) or
    with collinear held positions (a lift) has none."""
    rng = np.random.default_rng(3)
    c = np.array([0.48, -0.17, -0.08])
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ang = np.radians(np.linspace(0.0, 100.0, 6))
    arc = c + 0.1 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2) + rng.normal(0, 0.002, (6, 3))
    means = np.vstack([arc, c + 0.08 * n + [0.1, 0.0, 0.0], np.zeros(3)])
    grip = np.r_[np.ones(6, bool), False, False]
    got = held_centres(means, grip, n[None])
    assert np.linalg.norm(got[0] - c) < 0.01
    assert np.all(np.isnan(held_centres(means, grip, np.full((1, 3), np.nan))))
    line = np.linspace([0.4, 0.0, 0.0], [0.4, 0.0, 0.2], 6)
    assert np.all(np.isnan(held_centres(np.vstack([line, line[:2]]), grip, np.array([[1.0, 0.0, 0.0]]))))


def test_a_hand_welded_to_a_turning_object_turns_as_its_position_moves_about_the_axis():
    """turn_with_held: a point 0.1 m off the axis n̂ (through c) moving at ẋ = ω n̂ × r with the
    commanded u = α n̂ × r plus a part along r and one along n̂ (no turn): ω n̂ and α n̂ exactly, for
    either sign; a hand without a centre gets zeros."""
    c = np.array([0.5, -0.2, 0.0])
    n = np.array([0.0, 0.6, 0.8])
    r = np.cross(n, [1.0, 0.0, 0.0])
    r *= 0.1 / np.linalg.norm(r)
    x = c + r + 0.03 * n  # the hand's point a little off the plane through c: its part along n̂ does not count
    for w, a in ((1.5, -4.0), (-0.7, 9.0)):
        xd = w * np.cross(n, r)
        u = a * np.cross(n, r) + 2.0 * r + 3.0 * n
        got_w, got_a = turn_with_held(x, xd, u, c[None], n[None])
        assert got_w == pytest.approx(w * n, abs=1e-12)
        assert got_a == pytest.approx(a * n, abs=1e-12)
    zw, za = turn_with_held(x, xd, u, np.full((1, 3), np.nan), n[None])
    assert not zw.any() and not za.any()
