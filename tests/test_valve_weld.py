"""The valve handle grasped as a 6-D weld (issue 14): the sim's weld, the oriented task's nominal grip
within the wrist's limits over the turn, the grasp's orientation error metric, the task file's keys."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import ConfigError, InputError
from teleassist.manifold.geometry import quat_to_matrix
from teleassist.scenarios import load_task
from teleassist.scenarios.oriented import (
    GRASP_TILT_DEG,
    OrientedDemonstration,
    grip_rotation,
    turn_joint_margins,
    valve_grip,
)
from teleassist.scenarios.task import tasks_dir
from teleassist.sim.objects import Valve, object_from_spec
from teleassist.sim.world import World


@pytest.fixture(scope="module")
def pose_task():
    return load_task("valve_turn_pose")


def _turn_held(robot, grasp: str, steps: int = 600):
    """A valve whose handle is at the right gripper at the default posture, grasped with ``grasp``
    and turned by a 2 N·m torque on its joint for ``steps`` ms, the arm gravity-compensated and
    damped: (world, the gripper in the handle frame at the close, the largest change of it over the
    run: rotation [rad], translation [m])."""
    d = robot.model.createData()
    pin.forwardKinematics(robot.model, d, robot.q_default)
    p = robot.hand_placement(d, "right").translation
    valve = Valve.with_handle_at(p, axis=(-1.0, 0.0, 0.0), radius=0.1, mass=1.5, inertia=0.015, damping=0.2,
                                 friction_dynamic=0.4, friction_static=0.6, handle_angle=0.0, grasp=grasp)
    world = World(robot, [valve], control_dt=1e-3, joint_damping=2.0)
    assert world.grasp("right", "valve/handle"), world.last_grasp_refusal
    rel0 = world.handle_placement("valve/handle").actInv(world.gripper_placement("right"))
    d_rot = d_pos = 0.0
    for _ in range(steps):
        world.step(pin.computeGeneralizedGravity(robot.model, d, world.q[: world.nq_robot]), {"valve": np.array([2.0])})
        rel = world.handle_placement("valve/handle").actInv(world.gripper_placement("right"))
        d_rot = max(d_rot, float(np.linalg.norm(pin.log3(rel0.rotation.T @ rel.rotation))))
        d_pos = max(d_pos, float(np.linalg.norm(rel.translation - rel0.translation)))
    return world, d_rot, d_pos


def test_weld_holds_the_hand_orientation_relative_to_the_turning_handle(talos):
    world, d_rot, d_pos = _turn_held(talos, "weld")
    obs = world.observe()
    angle = math.degrees(obs.objects["valve"].angle)
    assert angle > 5.0  # the wheel turned (measured 11.0 deg in 0.6 s), the hand with it
    # the gripper's pose in the handle frame is fixed: measured 5.7e-4 deg and 3.2e-6 m
    assert math.degrees(d_rot) < 0.01 and d_pos < 1e-4
    assert np.linalg.norm(obs.constraint_torque[obs.hand_index("right")]) > 0.1  # a weld transmits torque
    assert world.spec()["objects"][0]["grasp"] == "weld"


def test_point_grasp_unchanged(talos):
    """The default is the 3-D point grasp: no torque through it, the hand turns freely about the
    handle (measured: the wheel at 54 deg after 0.3 s turned the gripper by 56 deg relative to the handle),
    the grasp point held (7e-5 m)."""
    assert Valve(pin.SE3.Identity()).grasp == "point" and Valve(pin.SE3.Identity()).handles[0].constraint == "point"
    task = load_task("valve_turn")
    scene = task.sample_scene(np.random.default_rng(0))
    assert task.objects(scene)[0].handles[0].constraint == "point"
    world, d_rot, d_pos = _turn_held(talos, "point", steps=300)
    obs = world.observe()
    assert np.all(obs.constraint_torque == 0.0)
    assert math.degrees(d_rot) > 5.0 and d_pos < 1e-3
    spec = Valve(pin.SE3.Identity(), grasp="weld").spec()
    assert object_from_spec(spec).grasp == "weld"
    assert object_from_spec({k: v for k, v in spec.items() if k != "grasp"}).grasp == "point"  # old logs' specs
    with pytest.raises(InputError, match="grasp"):
        Valve(pin.SE3.Identity(), grasp="glue")


def test_oriented_demos_grip_within_the_wrist_limits_over_the_turn(pose_task, talos):
    """The scene's grip (oriented.scene_grip), held over a turn to 120 deg (other_intent's; the demonstrations turn 80-100
    deg) in in-range scenes: 6-D inverse kinematics within the joint limits reaches every pose, and
    the wrist (arm_right_5/6/7) keeps >= 0.1 rad from its limits. The old grip (the rest orientation
    tilted by GRASP_TILT_DEG) puts arm_right_7_joint on its limit."""
    rng = np.random.default_rng(3)
    scenes = [pose_task.sample_scene(rng, "in") for _ in range(2)]
    wrist = ("arm_right_5_joint", "arm_right_6_joint", "arm_right_7_joint")
    for scene in scenes:
        r = turn_joint_margins(pose_task, scene, 120.0, robot=talos)
        assert r["position_error"] < 1e-3 and math.degrees(r["orientation_error"]) < 0.5, r
        assert min(r["margins"][j] for j in wrist) >= 0.1, r["margins"]  # measured 0.185, 0.349 (arm_right_7)
    from teleassist.scenarios import valve as valve_kind

    d = talos.model.createData()
    pin.forwardKinematics(talos.model, d, talos.q_default)
    old = valve_kind.base_rotation().T @ talos.hand_placement(d, "right").rotation @ pin.utils.rotate("x", math.radians(GRASP_TILT_DEG))
    r_old = turn_joint_margins(pose_task, scenes[0], 120.0, grip=old, robot=talos)
    assert min(r_old["margins"][j] for j in wrist) < 0.02

    from teleassist.scenarios.oriented import scene_grip
    from teleassist.scenarios.task import Scene

    demos = pose_task.oriented_demonstrations(2, np.random.default_rng(1))
    assert len(demos) == 2 and all(isinstance(x, OrientedDemonstration) for x in demos)
    for x in demos:
        k = np.flatnonzero(x.grip > 0.5)[0]  # the close: the demonstrated grip, in the handle frame at angle 0
        Rv = x.poses[1].rotation
        R = quat_to_matrix(x.quaternions[k])
        scene = Scene({"robot": x.poses[0], "valve": x.poses[1]}, {"turn": x.turn}, "in")
        err = np.degrees(np.linalg.norm(pin.log3((Rv @ scene_grip(pose_task, scene)).T @ R)))
        assert err < 8.0  # the scene's grip; the grip noise (2 deg per axis) and the sample noise (0.2 deg)


class _Log:
    def __init__(self, arrays, header):
        self.arrays, self.header = arrays, header

    def __getitem__(self, k):
        return self.arrays[k]

    def __contains__(self, k):
        return k in self.arrays


def _two_closes(N):
    """A constructed log's valve angle (N,) [rad] (0, then 40 deg from tick 12) and gripper (N, 1): closed on
    the handle over ticks 5-9 and 15-19."""
    angle = np.zeros(N)
    angle[12:] = math.radians(40.0)
    grasped = np.zeros((N, 1), bool)
    grasped[5:10] = True
    grasped[15:20] = True
    return angle, grasped


def test_grasp_orientation_error_on_a_constructed_log(pose_task, talos):
    """Two closes: at valve angle 0 the hand 3 deg off the nominal grip (about the valve's x), at 40
    deg 7 deg off (about an oblique axis); the wrist joint arm_right_7 at 0.6 rad (limit 0.698)."""
    scene = pose_task.sample_scene(np.random.default_rng(0))
    N = 30
    angle, grasped = _two_closes(N)
    R = np.empty((N, 1, 3, 3))
    axis = np.array([1.0, 2.0, -1.0]) / math.sqrt(6.0)
    for k in range(N):
        nominal = grip_rotation(pose_task, scene, angle[k])
        off = pin.exp3(np.array([math.radians(3.0), 0.0, 0.0])) if k < 12 else pin.exp3(math.radians(7.0) * axis)
        R[k, 0] = nominal @ off
    q = np.tile(talos.q_default, (N, 1))
    iq = talos.model.joints[talos.model.getJointId("arm_right_7_joint")].idx_q
    q[20, iq] = 0.6
    arrays = {
        "t": np.arange(N) * 1e-3, "grasped": grasped, "hand_rot": R, "valve_angle": angle, "q": q,
        "constraint_torque": np.zeros((N, 1, 3)),
    }
    header = {"scene": scene.to_dict(), "robot": {"name": "talos_upper"}, "hands": ["right"], "joint_stop_ticks": {"arm_right_7_joint": 4}}
    from teleassist.scenarios.valve import orientation_metrics

    m = orientation_metrics(pose_task, _Log(arrays, header), None)
    assert m["grasp_orientation_error_first"] == pytest.approx(3.0, abs=1e-9)
    assert m["grasp_orientation_error"] == pytest.approx(7.0, abs=1e-9)
    assert m["wrist_margin"] == pytest.approx(0.698 - 0.6, abs=2e-3)
    assert m["wrist_margin_arm_right_7_joint"] == pytest.approx(m["wrist_margin"])
    assert m["wrist_stop_ticks"] == 4 and m["peak_torque"] == 0.0
    arrays["grasped"] = np.zeros((N, 1), bool)
    assert math.isnan(orientation_metrics(pose_task, _Log(arrays, header), scene)["grasp_orientation_error"])


def test_grasp_swing_error_leaves_out_the_roll_about_the_valve_axis(pose_task, talos):
    """First close: the hand rolled 30 deg about the valve's axis from the scene's grip (a handle
    grasped with another roll): orientation error 30 deg, swing error 0. Second close (valve at 40 deg):
    rolled 30 deg and tilted 4 deg about an axis across the valve's: swing 4 deg, the full error more."""
    from teleassist.scenarios.valve import orientation_metrics

    scene = pose_task.sample_scene(np.random.default_rng(3))
    z = scene.pose("valve").rotation[:, 2]
    across = np.cross(z, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    N = 30
    angle, grasped = _two_closes(N)
    R = np.empty((N, 1, 3, 3))
    for k in range(N):
        roll = pin.exp3(math.radians(30.0) * z)
        tilt = pin.exp3(math.radians(4.0) * across) if k >= 12 else np.eye(3)
        R[k, 0] = tilt @ roll @ grip_rotation(pose_task, scene, angle[k])
    arrays = {"t": np.arange(N) * 1e-3, "grasped": grasped, "hand_rot": R, "valve_angle": angle,
              "q": np.tile(talos.q_default, (N, 1)), "constraint_torque": np.zeros((N, 1, 3))}
    header = {"scene": scene.to_dict(), "robot": {"name": "talos_upper"}, "hands": ["right"]}
    m = orientation_metrics(pose_task, _Log(arrays, header), None)
    assert m["grasp_orientation_error_first"] == pytest.approx(30.0, abs=1e-9)
    assert m["grasp_swing_error"] == pytest.approx(4.0, abs=1e-9)
    assert m["grasp_orientation_error"] > 30.0
    from teleassist.scenarios.metrics import rotation_angle, swing_angle

    bad = np.full((3, 3), np.nan)  # a non-finite orientation is no angle, not 180 deg (old code: pi for both)
    assert math.isnan(swing_angle(bad, np.eye(3), z)) and math.isnan(rotation_angle(bad, np.eye(3)))
    arrays["grasped"] = np.zeros((N, 1), bool)
    assert math.isnan(orientation_metrics(pose_task, _Log(arrays, header), scene)["grasp_swing_error"])


@pytest.mark.parametrize(
    "old, new, field",
    [
        ('grasp = "weld"', 'grasp = "glue"', "object.grasp"),
        ('grasp = "weld"', "grasp = 6", "object.grasp"),
        ("orientation = true", 'orientation = "yes"', "model.orientation"),
        ("orientation = true", "orientation = 1", "model.orientation"),
        ("orientation = true", "orientatoin = true", "model.orientatoin"),
    ],
)
def test_malformed_grasp_or_orientation_key(tmp_path, old, new, field):
    text = (tasks_dir() / "valve_turn_pose.toml").read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new))
    with pytest.raises(ConfigError) as err:
        load_task(path)
    assert err.value.field == field
    assert load_task("valve_turn").orientation is False and load_task("valve_turn_pose").orientation is True


def test_orientation_table_of_an_oriented_cell():
    """The evaluation's orientation table: a cell of three trials (one never closed on the handle)."""
    from teleassist.scenarios.runner import _aggregate, format_orientation_table, format_table

    base = dict(success=True, max_torque_ratio=0.5, qp_fallbacks=0, operator="scripted", completion_time=5.0, final_error=1.0,
                device_path=0.5, engaged_time=5.0, submovements=3, authority_share=1.0, peak_force=15.0)
    trials = [
        {**base, "grasp_orientation_error": 2.0, "wrist_margin": 0.2, "wrist_stop_ticks": 0, "peak_torque": 3.0, "grasp_force": 9.0},
        {**base, "grasp_orientation_error": 7.0, "wrist_margin": 0.0, "wrist_stop_ticks": 12, "peak_torque": 5.0, "grasp_force": 11.0},
        {**base, "success": False, "grasp_orientation_error": math.nan, "wrist_margin": 0.1, "wrist_stop_ticks": 0, "peak_torque": 0.0,
         "grasp_force": math.nan},
    ]
    row = _aggregate("valve_turn_pose", "teleop", "scripted_nominal", trials)
    assert row["grasp_orientation_error"] == 4.5 and row["grasp_orientation_error_max"] == 7.0
    assert (row["grasp_orientation_within_5"], row["grasp_closes"]) == (1, 2)
    assert row["wrist_margin"] == 0.0 and row["wrist_margin_median"] == 0.1 and row["wrist_stop_trials"] == 1
    table = format_orientation_table([row])
    assert "| valve_turn_pose | scripted_nominal | teleop | 3 | 67 % | 4.5 / 7.0 | 1 of 2 | 0.000 / 0.100 | 1 of 3 |" in table
    assert table.splitlines()[2].endswith("| – / –, 0 |")  # no swing errors in these trials: the column says so
    plain = _aggregate("valve_turn", "teleop", "scripted_nominal", [base])
    assert "grasp_orientation_error" not in plain and format_orientation_table([plain]) == ""
    assert format_table([plain]).count("\n") == 2  # the README's table itself is unchanged


def test_out_of_range_scene_grip_keeps_the_wrist_off_its_stops_over_the_turn(pose_task, talos):
    """The grip is the scene's (oriented.scene_grip: the habitual grip rolled about the handle's axis so
    that the wrist keeps furthest from its limits over the turn): in an out-of-range scene (the valve
    further, yawed 27 deg), held over a turn to 120 deg, 6-D IK reaches every pose with the wrist
    (arm_right_5/6/7) >= GRIP_WRIST_MARGIN (0.15 rad) from its limits. Session 15's one fixed grip
    (oriented.valve_grip) put arm_right_5/6 on their limits and missed the rim by 10 mm there. The
    reacting person's grasp goal holds the same grip as the metric."""
    from teleassist.scenarios.operator_factory import person_intent
    from teleassist.scenarios.oriented import GRIP_WRIST_MARGIN, scene_grip

    rng = np.random.default_rng(100)
    scene = [pose_task.sample_scene(rng, "out") for _ in range(3)][2]
    wrist = ("arm_right_5_joint", "arm_right_6_joint", "arm_right_7_joint")
    r = turn_joint_margins(pose_task, scene, 120.0, robot=talos)  # the scene's grip (the default)
    assert r["position_error"] < 2e-3 and math.degrees(r["orientation_error"]) < 1.0, r
    assert min(r["margins"][j] for j in wrist) >= GRIP_WRIST_MARGIN, r["margins"]  # measured 0.364 (arm_right_7)
    G = scene_grip(pose_task, scene)
    roll = pin.log3(G @ valve_grip(pose_task).T)  # about the handle's axis (the valve frame's z) only
    assert np.allclose(roll[:2], 0.0, atol=1e-9) and math.degrees(abs(roll[2])) == pytest.approx(40.0, abs=1e-6)
    goal = next(g for g in person_intent(pose_task, scene, np.random.default_rng(0)) if g.grasp)
    assert np.allclose(goal.rotations["right"], grip_rotation(pose_task, scene, 0.0), atol=1e-12)
    r_old = turn_joint_margins(pose_task, scene, 120.0, grip=valve_grip(pose_task), robot=talos)
    assert min(r_old["margins"][j] for j in wrist) < 0.02 and r_old["position_error"] > 5e-3  # measured 0.0, 10.3 mm
