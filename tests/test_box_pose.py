"""The box held with both hands' orientations (issue 14, item 3; tasks/bimanual_reach_pose.toml): the
oriented demonstrator of the valve generalised to the bimanual kind (a grip per handle in the box frame,
kept while the box is lifted), learned as one pose model over two hands, and the grasp's orientation
error per hand in the metrics."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleassist.manifold import quat_to_matrix
from teleassist.scenarios import load_task
from teleassist.scenarios.oriented import (
    GRIP_NOISE_DEG,
    SAMPLE_NOISE_DEG,
    box_grip,
    box_grip_rotations,
    oriented_box_demonstrations,
)


def _angle(R_a, R_b) -> float:
    return math.degrees(np.linalg.norm(pin.log3(np.asarray(R_a).T @ np.asarray(R_b))))


@pytest.fixture(scope="module")
def box():
    task = load_task("bimanual_reach_pose")
    return task, task.oriented_demonstrations(3, np.random.default_rng(2))


def test_box_demonstrations_hold_each_hands_grip_relative_to_the_box(box):
    """Each hand closes on its handle with its grip turned with the box (within the grip's per-demo
    noise) and keeps it, unchanged in the box frame, while the box is lifted: before this change the
    oriented demonstrator refused a bimanual task (InputError: valve tasks only)."""
    task, ds = box
    assert task.orientation and task.object["grasp"] == "weld" and task.hands == ["left", "right"]
    G = box_grip(task)
    assert G.shape == (2, 3, 3)
    rest_gap = _angle(G[0], G[1])  # the two grips are the two hands' own, not one copied
    assert rest_gap > 10.0
    yaws = []
    for d in ds:
        assert d.n_hands == 2 and d.quaternions.shape == (d.t.size, 8) and d.angular_velocities.shape == (d.t.size, 6)
        R_box = np.asarray(d.poses[1].rotation)
        yaws.append(math.degrees(math.atan2(R_box[1, 0], R_box[0, 0])))
        closed = np.flatnonzero(d.grip > 0.5)
        nominal = box_grip_rotations(task, R_box)
        for h in range(2):
            q = d.quaternions[:, 4 * h : 4 * h + 4]
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
            assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)  # sign-continuous per hand
            R = quat_to_matrix(q[closed])
            # at the close: the grip turned with the box, off by this demo's grip noise (3 axes of 2 deg)
            assert _angle(R[0], nominal[h]) < 4.0 * GRIP_NOISE_DEG
            # held through the lift: only the sensor noise (0.2 deg per axis) about one orientation
            assert max(_angle(R[0], R[k]) for k in range(0, len(R), 10)) < 10.0 * SAMPLE_NOISE_DEG
        pts = d.manifold_demonstration().points
        assert pts.shape == (d.t.size, 26)  # [p_l, q_l, p_r, q_r, v_l, w_l, v_r, w_r]
        np.testing.assert_allclose(pts[:, 10:14], d.quaternions[:, 4:8], atol=1e-12)
    assert max(yaws) - min(yaws) > 3.0  # the scenes turn the box, and the grips with it


def test_box_demonstrator_refuses_another_kind():
    from teleassist.errors import InputError

    with pytest.raises(InputError, match="bimanual"):
        oriented_box_demonstrations(load_task("valve_turn"), 2, np.random.default_rng(0))


def test_bimanual_orientation_metrics_per_hand_and_worst(box):
    """The metrics of a box task with orientation: the grasp's orientation error per hand at its close
    against its grip at the box's logged orientation, and the worst over the hands."""
    from teleassist.scenarios.bimanual import orientation_metrics
    from teleassist.robot import load_robot

    task, _ = box
    robot = load_robot(task.robot)
    n = 6
    R_box = pin.utils.rotate("z", math.radians(10.0))
    G = box_grip_rotations(task, R_box)
    rot = np.stack([G] * n)
    rot[:, 1] = pin.utils.rotate("x", math.radians(7.0)) @ G[1]  # the right hand closes 7 deg off its grip
    grasped = np.zeros((n, 2))
    grasped[3:, 0] = 1.0
    grasped[4:, 1] = 1.0
    q = pin.Quaternion(R_box)

    class Log(dict):
        header = {"hands": ["left", "right"], "robot": {"name": task.robot}}

    log = Log(hand_rot=rot, grasped=grasped, box_quaternion=np.tile([q.x, q.y, q.z, q.w], (n, 1)),
              q=np.tile(robot.q_default, (n, 1)), t=np.arange(n) * 0.001)
    m = orientation_metrics(task, log, None)
    assert m["grasp_orientation_error_left"] == pytest.approx(0.0, abs=1e-6)
    assert m["grasp_orientation_error_right"] == pytest.approx(7.0, abs=1e-6)
    assert m["grasp_orientation_error"] == pytest.approx(7.0, abs=1e-6)
    # the twist about the handle's bar (the box's x) is not a swing: 7 deg about the world x, the box
    # turned by 10 deg about z: the swing is the part off the bar's axis
    assert 0.0 < m["grasp_swing_error_right"] < 7.0
    assert math.isfinite(m["wrist_margin"]) and m["wrist_stop_ticks"] == 0


def test_separated_pose_model_puts_positions_where_the_positions_alone_do():
    """``[model] pose_coupling = "separate"`` (bimanual_reach_pose): a component's position-orientation
    covariance in a frame, a regression of the position on the wrist's orientation that no demonstration
    constrains out of range, moves the frames' product on the manifold off the product of the positions
    alone when the frames disagree on the orientation (here an object frame yawed 20 deg: 4.7 cm); with the
    cross-covariances cut the manifold product's positions are the position marginals' product (within 1e-7
    m) and the rest of the model (priors, means, the blocks themselves) is unchanged. Fails before this
    change (ImportError: no separate_position_orientation)."""
    from teleassist.assistant.pose import marginal_indices, pose_frames, pose_tpgmm_from_parameters, position_marginal, separate_position_orientation
    from teleassist.frames import Frame, StateLayout

    rng = np.random.default_rng(4)
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    means = np.array([[np.r_[0.40, -0.10, 0.0, quat, np.zeros(6)]], [np.r_[0.05, -0.20, 0.02, quat, np.zeros(6)]]])  # (P=2, K=1, 13)
    covs = []
    for s_p, s_r in ((0.01, 0.05), (0.02, 0.2)):  # the robot frame tighter than the object's
        A = rng.normal(size=(12, 12)) * 0.1
        C = A @ A.T + np.diag(np.r_[[s_p**2] * 3, [s_r**2] * 3, [0.01] * 6])
        C[0, 5] = C[5, 0] = 0.8 * s_p * s_r  # x with the rotation about z
        C[1, 5] = C[5, 1] = -0.6 * s_p * s_r
        covs.append(C[None])
    tp = pose_tpgmm_from_parameters(1, np.ones(1), means, np.stack(covs), dt=0.04)
    sep = separate_position_orientation(tp, 1)
    _, tg = marginal_indices(1)
    rot = np.setdiff1d(np.arange(12), tg)
    assert np.all(sep.covariances[..., tg[:, None], rot[None, :]] == 0.0)
    assert np.array_equal(sep.covariances[..., tg[:, None], tg[None, :]], tp.covariances[..., tg[:, None], tg[None, :]])
    assert np.array_equal(sep.covariances[..., rot[:, None], rot[None, :]], tp.covariances[..., rot[:, None], rot[None, :]])
    assert np.array_equal(sep.means, tp.means) and np.array_equal(sep.priors, tp.priors)
    assert np.all(np.linalg.eigvalsh(sep.covariances) > 0)
    assert not np.all(tp.covariances[..., tg[:, None], rot[None, :]] == 0.0)  # the original untouched

    layout = StateLayout(1, 3, 2)
    frames = [Frame.from_pose(pin.SE3.Identity(), layout=layout, name="robot"),
              Frame.from_pose(pin.SE3(pin.utils.rotate("z", math.radians(20.0)), np.array([0.38, 0.12, -0.02])), layout=layout, name="box")]
    pt, _ = marginal_indices(1)
    gaps = {}
    for name, model in (("full", tp), ("separate", sep)):
        marginal = position_marginal(model, 1, 1e-12, "kbins").in_world(frames)[0][0, :3]
        product = model.in_world(pose_frames(model.manifold, frames))[0].mean[pt][:3]
        gaps[name] = float(np.linalg.norm(product - marginal))
    assert gaps["separate"] < 1e-7, gaps
    assert gaps["full"] > 5e-3, gaps


def test_pose_coupling_key():
    """The task files' ``[model] pose_coupling``: bimanual_reach_pose separates, the valve keeps the fitted
    covariances (default "full"), anything else is a ConfigError naming the key."""
    from teleassist.errors import ConfigError
    from teleassist.scenarios.task import Task

    assert load_task("bimanual_reach_pose").model.pose_coupling == "separate"
    assert load_task("valve_turn_pose").model.pose_coupling == "full"
    task = load_task("bimanual_reach_pose")
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in task.reader.raw.items()}
    raw["model"]["pose_coupling"] = "diagonal"
    with pytest.raises(ConfigError, match="pose_coupling"):
        Task(task.source, raw)
