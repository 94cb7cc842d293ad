"""Robot configurations: the shipped ones load as specified, malformed ones give ConfigError(file, field)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import ConfigError
from teleassist.robot import list_robots, load_robot, robots_dir

TALOS_TOML = (robots_dir() / "talos_upper.toml").read_text()
TELEOP_LINE = next(line for line in TALOS_TOML.splitlines() if line.startswith("teleop ="))


def test_list_robots_names_the_shipped_configs():
    assert {"talos_upper", "baxter"} <= set(list_robots())


def test_talos_upper_is_fixed_base_torso_and_two_7dof_arms():
    r = load_robot("talos_upper")
    assert r.model.nq == r.model.nv == 16
    assert r.joint_names[:2] == ("torso_1_joint", "torso_2_joint")
    assert all(n.startswith(("torso", "arm_left", "arm_right")) for n in r.joint_names)
    assert [h.name for h in r.hands] == ["left", "right"]
    assert not r.floating_base


def test_talos_upper_locked_joints_sit_at_half_sitting():
    r = load_robot("talos_upper")
    full = r.full_model
    hs = {e.key(): np.array(e.data()) for e in full.referenceConfigurations}["half_sitting"]
    for name in ("leg_left_4_joint", "leg_right_3_joint"):
        iq = full.joints[full.getJointId(name)].idx_q
        assert r.q_locked[iq] == pytest.approx(hs[iq], abs=1e-12)
        assert name in r.locked_joints


def test_baxter_has_two_7dof_arms_and_hands_at_the_gripper_end_points():
    r = load_robot("baxter")
    assert r.model.nv == 14
    d = r.model.createData()
    pin.framesForwardKinematics(r.model, d, r.q_default)
    for h in r.hands:
        np.testing.assert_allclose(r.hand_placement(d, h).translation, d.oMf[r.model.getFrameId(h.frame)].translation, atol=1e-12)


def test_hand_placement_is_frame_placement_times_tool_offset():
    r = load_robot("talos_upper")
    d = r.model.createData()
    pin.framesForwardKinematics(r.model, d, r.q_default)
    for h in r.hands:
        expected = d.oMf[h.frame_id] * h.tool
        assert np.allclose(r.hand_placement(d, h).homogeneous, expected.homogeneous, atol=1e-12)
        assert np.allclose(d.oMf[h.tool_frame_id].homogeneous, expected.homogeneous, atol=1e-12)
        assert np.linalg.norm(h.tool.translation) == pytest.approx(0.10, abs=1e-12)


@pytest.mark.parametrize("name", ["talos_upper", "baxter"])
def test_gravity_at_the_default_posture_is_within_the_torque_limits(name):
    r = load_robot(name)
    g = pin.computeGeneralizedGravity(r.model, r.model.createData(), r.q_default)
    # margin left for motion: gravity uses at most 60 % of any joint's limit
    assert np.max(np.abs(g) / r.tau_max) < 0.6


def test_baxter_neutral_pose_needs_more_than_the_urdf_shoulder_limit():
    """Why baxter.toml overrides s1's limit: the stretched-out arm needs 56 N·m > 50 N·m (URDF)."""
    r = load_robot("baxter")
    q = pin.neutral(r.model)
    g = pin.computeGeneralizedGravity(r.model, r.model.createData(), q)
    s1 = r.model.joints[r.model.getJointId("left_s1")].idx_v
    urdf = pin.buildModelFromUrdf(str(r.urdf_path))
    assert urdf.effortLimit[urdf.joints[urdf.getJointId("left_s1")].idx_v] == 50.0
    assert abs(g[s1]) > 50.0
    assert abs(g[s1]) < r.tau_max[s1] == 80.0


def test_limits_are_arrays_of_the_reduced_model_and_frozen():
    r = load_robot("talos_upper")
    assert r.tau_max.shape == r.v_max.shape == (16,)
    assert np.all(r.q_min < r.q_max)
    assert np.all((r.q_default >= r.q_min) & (r.q_default <= r.q_max))
    np.testing.assert_array_equal(r.model.effortLimit, r.tau_max)
    with pytest.raises(ValueError):
        r.tau_max[0] = 1.0


def test_visual_model_has_meshes_of_the_reduced_model():
    r = load_robot("baxter")
    vis = r.visual_model()
    assert len(vis.geometryObjects) > 10
    assert all(o.parentJoint < r.model.njoints for o in vis.geometryObjects)


def test_teleassist_robots_env_var_points_to_another_directory(tmp_path, monkeypatch):
    (tmp_path / "mine.toml").write_text(TALOS_TOML.replace('name = "talos_upper"', 'name = "mine"'))
    monkeypatch.setenv("TELEASSIST_ROBOTS", str(tmp_path))
    assert list_robots() == ["mine"]
    assert load_robot("mine").name == "mine"


# ---------------------------------------------------------------------------------------------
# malformed configurations


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def _error(tmp_path: Path, text: str) -> ConfigError:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_robot(p)
    assert info.value.path == str(p)
    assert str(info.value).startswith(str(p))
    return info.value


@pytest.mark.parametrize(
    "old, new, field, words",
    [
        ('example_robot_data = "talos"', 'example_robot_data = "talosx"', "model.example_robot_data", "unknown model"),
        ('frame = "gripper_left_base_link"', 'frame = "no_such_link"', "hands.left.frame", "unknown frame"),
        ('"head_*"', '"neck_*"', "lock.joints[1]", "matches no joint"),
        ("arm_left_4_joint = -1.3", "arm_leftx_4_joint = -1.3", "posture.arm_leftx_4_joint", "unknown joint"),
        ("hand_linear = 1.0", 'hand_linear = "high"', "weights.hand_linear", "expected a number"),
        ("posture = 1.0", "posture = -1.0", "weights.posture", "positive"),
        ("k_max = 2000.0", "k_max = 10.0", "stiffness.k_max", "above k_min"),
        (TELEOP_LINE, "teleop = 5000.0", "stiffness.teleop", "[k_min, k_max]"),
        ("force_limit = 40.0", "force_limit = -5.0", "stiffness.force_limit", "positive force"),
        ("grasp_force_limit = 14.0", "grasp_force_limit = 50.0", "stiffness.grasp_force_limit", "no larger than force_limit"),
        ("# effort = { arm_left_5_joint = 3.0 }   [N·m]", "effort = { arm_left_5_joint = -3.0 }", "limits.effort.arm_left_5_joint", "positive"),
        ("# position = { torso_1_joint = [-1.0, 1.0] }  [rad]", "position = { torso_1_joint = [1.0, -1.0] }", "limits.position.torso_1_joint", "lower < upper"),
        ("arm_left_4_joint = -1.3", "arm_left_4_joint = 0.5", "posture.arm_left_4_joint", "outside the limits"),
        ('reference_posture = "half_sitting"', 'reference_posture = "crouching"', "model.reference_posture", "no reference"),
    ],
)
def test_malformed_field_is_named_in_the_error(tmp_path, old, new, field, words):
    assert old in TALOS_TOML
    err = _error(tmp_path, TALOS_TOML.replace(old, new))
    assert err.field == field
    assert words in err.problem


@pytest.mark.parametrize("section, field", [("[stiffness]", "stiffness.k_min"), ("[hands.right]", "hands.right.frame")])
def test_missing_field_is_named_in_the_error(tmp_path, section, field):
    key = field.rsplit(".", 1)[1]
    lines = TALOS_TOML.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(section))
    drop = next(i for i in range(start, len(lines)) if lines[i].startswith(f"{key} ="))
    err = _error(tmp_path, "\n".join(lines[:drop] + lines[drop + 1 :]))
    assert (err.field, err.problem) == (field, "missing field")


def test_missing_right_hand_is_an_error(tmp_path):
    text = TALOS_TOML.replace("[hands.right]", "[hands.third]")
    assert _error(tmp_path, text).field == "hands"


def test_invalid_toml_syntax_is_an_error(tmp_path):
    assert _error(tmp_path, TALOS_TOML.replace("[qp]", "[qp")).field == "<toml>"


def test_gravity_beyond_limit_at_the_default_posture_is_an_error(tmp_path):
    text = (robots_dir() / "baxter.toml").read_text().replace("left_s1 = 80.0", "left_s1 = 10.0")
    err = _error(tmp_path, text)
    assert err.field == "posture.left_s1"
    assert "gravity" in err.problem


def test_absurd_urdf_effort_limit_must_be_overridden(tmp_path):
    # Baxter's head pan has effortLimit 50000 N·m in the URDF: unlocking it without an override fails
    text = (robots_dir() / "baxter.toml").read_text().replace('joints = ["head_pan", ', "joints = [")
    err = _error(tmp_path, text)
    assert err.field == "limits.effort.head_pan"
    assert "override" in err.problem
    fixed = text.replace("[limits.effort]   # [N·m]", "[limits.velocity]\nhead_pan = 1.0\n[limits.effort]\nhead_pan = 5.0")
    assert load_robot(_write(tmp_path, fixed)).model.nv == 15


def test_unknown_robot_name_is_an_error():
    with pytest.raises(ConfigError, match="no robot called 'r2d2'"):
        load_robot("r2d2")


# ---------------------------------------------------------------------------------------------
# issue 17, class 1 (a robot that cannot move its hands) and class 7 (misspelt keys)

_NO_POSTURE = TALOS_TOML[: TALOS_TOML.index("[posture]")] + TALOS_TOML[TALOS_TOML.index("[limits]") :]
_LOCK = 'joints = ["leg_*", "head_*", "gripper_*"]'


def test_locking_every_joint_is_an_error_at_load_not_a_crash_at_the_first_step(tmp_path):
    err = _error(tmp_path, _NO_POSTURE.replace(_LOCK, 'joints = ["*"]'))
    assert err.field == "lock.joints"
    assert "every joint" in err.problem


@pytest.mark.parametrize(
    "lock, words",
    [
        ('joints = ["leg_*", "head_*", "gripper_*", "arm_right_*", "torso_*"]', "no free joint"),
        ('joints = ["leg_*", "head_*", "gripper_*", "arm_right_*"]', "only 2 of 3 directions"),
    ],
)
def test_a_hand_its_free_joints_cannot_place_is_an_error(tmp_path, lock, words):
    err = _error(tmp_path, _NO_POSTURE.replace(_LOCK, lock))
    assert err.field == "hands.right.frame"
    assert words in err.problem


@pytest.mark.parametrize(
    "old, new, field, closest",
    [
        ("floating_base = false", "floating-base = false", "model.floating-base", "floating_base"),
        ("[limits]", "[limit]", "limit", "limits"),
        ("tool_xyz = [0.0, 0.0, -0.10]   #", "tool_xzy = [0.0, 0.0, -0.10]   #", "hands.left.tool_xzy", "tool_xyz"),
        ("k_min = 50.0", "kmin = 50.0", "stiffness.kmin", "k_min"),
        ("posture_damping = 10.0", "posture_dampign = 10.0", "qp.posture_dampign", "posture_damping"),
    ],
)
def test_a_misspelt_key_is_rejected_with_the_closest_valid_name(tmp_path, old, new, field, closest):
    assert old in TALOS_TOML
    err = _error(tmp_path, TALOS_TOML.replace(old, new, 1))
    assert err.field == field
    assert f"did you mean {closest!r}" in err.problem


def test_a_robot_file_that_is_not_utf8_is_an_error_naming_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b'name = "\xff\xfe"\n')
    with pytest.raises(ConfigError) as info:
        load_robot(p)
    assert (info.value.path, info.value.field) == (str(p), "<file>")
    assert "UTF-8" in info.value.problem


def test_a_hand_without_a_tool_offset_gets_the_identity(tmp_path):
    text = "\n".join(line for line in TALOS_TOML.splitlines() if not line.startswith(("tool_xyz", "tool_rpy")))
    r = load_robot(_write(tmp_path, text))
    assert all(h.tool.isIdentity() for h in r.hands)
