"""Oriented valve demonstrations (issue 14): the wrist follows the rim while the valve turns, and the
manifold pipeline on them does not depend on the quaternions' signs."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.errors import InputError
from teleassist.manifold import ManifoldTPGMM, pose_manifold, quat_conjugate, quat_from_matrix, quat_log, quat_multiply
from teleassist.manifold.geometry import S3
from teleassist.scenarios import load_task
from teleassist.scenarios.oriented import oriented_valve_demonstrations


@pytest.fixture(scope="module")
def demos():
    task = load_task("valve_turn")
    return task, oriented_valve_demonstrations(task, 3, np.random.default_rng(4))


def test_grasped_hand_turns_with_the_valve_about_its_axis(demos):
    _, ds = demos
    for d in ds:
        closed = np.flatnonzero(d.grip > 0.5)
        q0, q1 = d.quaternions[closed[0]], d.quaternions[closed[-1]]
        # the relative rotation over the grasp, seen in the valve frame, is about the valve's z axis
        o = np.asarray(d.poses[1].rotation)
        w = o.T @ quat_log(quat_multiply(q1, quat_conjugate(q0)))
        assert abs(np.degrees(np.linalg.norm(w)) - np.degrees(d.turn)) < 2.0  # sample noise 0.2 deg, grip fixed
        assert np.degrees(np.linalg.norm(w[:2])) < 2.0 and w[2] > 0
        np.testing.assert_allclose(np.linalg.norm(d.quaternions, axis=1), 1.0, atol=1e-12)
        assert np.all(np.sum(d.quaternions[1:] * d.quaternions[:-1], axis=1) > 0)  # sign-continuous


def test_manifold_tpgmm_does_not_depend_on_quaternion_signs(demos):
    _, ds = demos
    M = pose_manifold(1, velocities=True)
    md = [d.manifold_demonstration() for d in ds]
    flipped = []
    for m in md:
        pts = m.points[::8].copy()
        pts[::2, 3:7] *= -1  # every other sample with the other sign, as sensors may give it
        flipped.append(type(m)(m.t[::8], pts, m.frames))
    plain = [type(m)(m.t[::8], m.points[::8], m.frames) for m in md]
    a = ManifoldTPGMM(M, 4, reg=1e-5).fit(plain)
    b = ManifoldTPGMM(M, 4, reg=1e-5).fit(flipped)
    np.testing.assert_allclose(b.log_likelihood, a.log_likelihood, rtol=1e-9)
    np.testing.assert_allclose(b.covariances, a.covariances, rtol=1e-7, atol=1e-12)
    assert np.max(S3().distance(b.means[..., 3:7], a.means[..., 3:7])) < 1e-8


def test_subsampled_demo_recomputes_angular_velocities_on_its_grid(demos):
    """Issue 14 follow-up: the orientation benchmark subsampled the 0.01 s angular velocities, so the
    manifold model saw rates differenced over 0.02 s from 0.2 deg-noisy quaternions (about 0.25 rad/s
    rms noise) while the Euclidean model differentiated the kept quaternions (dq/dt over 0.08 s). A
    subsampled demo's rates must be those of its own quaternions, the same data in both charts."""
    _, ds = demos
    for d in ds:
        s = d.subsampled(4)
        np.testing.assert_array_equal(s.quaternions, d.quaternions[::4])
        np.testing.assert_array_equal(s.t, d.t[::4])
        np.testing.assert_array_equal(s.positions, d.positions[::4])
        # the Euclidean chart's rate: omega = 2 vec(dq/dt (x) q^-1), dq/dt by numpy.gradient of the kept samples
        w_chart = 2.0 * quat_multiply(np.gradient(s.quaternions, s.t, axis=0), quat_conjugate(s.quaternions))[:, :3]
        rms = lambda a: float(np.sqrt(np.mean(a * a)))  # noqa: E731
        assert rms(s.angular_velocities - w_chart) < 2e-3  # same differences, O(dt^2) apart [rad/s]
        assert rms(d.angular_velocities[::4] - w_chart) > 0.1  # what the benchmark fed the manifold model before
        np.testing.assert_array_equal(d.subsampled(1).angular_velocities, d.angular_velocities)


def test_wide_scenes_rotate_the_grasp_with_the_valve_frame():
    """``roll_deg``/``yaw_deg``: the grasp orientation varies with the scene by large angles (> 100 deg apart in
    the world) while, in the valve frame, it is the same grip for every demo (within the 2 deg grip noise per axis
    and the 0.2 deg sample noise); the valve frame turned about its own axis by the drawn roll."""
    task = load_task("valve_turn")
    ds = oriented_valve_demonstrations(task, 6, np.random.default_rng(3), roll_deg=(-90.0, 90.0), yaw_deg=(-40.0, 40.0))
    S = S3()
    world, local = [], []
    for d in ds:
        g = np.flatnonzero(d.grip > 0.5)[0]
        o = quat_from_matrix(np.asarray(d.poses[1].rotation))
        world.append(d.quaternions[g])
        local.append(quat_multiply(quat_conjugate(o), d.quaternions[g]))
        assert d.poses[1].rotation[:, 2] @ np.array([-1.0, 0.0, 0.0]) > np.cos(np.radians(45.0))  # axis still faces the robot
    spread_world = max(np.degrees(S.distance(a, b)) for a in world for b in world)  # rotation angles [deg]
    spread_local = max(np.degrees(S.distance(a, b)) for a in local for b in local)
    assert spread_world > 100.0 and spread_local < 12.0  # task-file scenes (same seed): 33 and 10 deg
    with pytest.raises(InputError, match="roll_deg"):
        oriented_valve_demonstrations(task, 2, np.random.default_rng(0), roll_deg=(10.0, -10.0))
