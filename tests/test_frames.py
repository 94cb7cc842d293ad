"""Specification of teleassist.frames: state layout, frames from poses, exact mapping of Gaussians
and points between a frame and the world, time-varying frames, singular frames."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import InputError, SingularFrameError
from teleassist.frames import Frame, StateLayout
from teleassist.gauss import Gaussian


def rotation(rng: np.random.Generator, D: int = 3) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((D, D)))
    return Q * np.sign(np.diag(R))


def spd(rng: np.random.Generator, d: int) -> np.ndarray:
    M = rng.standard_normal((d, d))
    return M @ M.T + 0.1 * np.eye(d)


def test_layout_sizes_and_indices():
    L = StateLayout(n_hands=2, dim=3)
    assert (L.n_pos, L.size) == (6, 12)
    np.testing.assert_array_equal(L.position_index(1), [3, 4, 5])
    np.testing.assert_array_equal(L.velocity_index(0), [6, 7, 8])


def test_from_pose_builds_blockdiagonal_A_and_positions_only_b(rng):
    L = StateLayout(n_hands=2, dim=3)
    R, p = rotation(rng), rng.standard_normal(3)
    f = Frame.from_pose(R, p, L)
    for k in range(4):
        np.testing.assert_array_equal(f.A[3 * k : 3 * k + 3, 3 * k : 3 * k + 3], R)
    np.testing.assert_array_equal(f.A[:3, 3:], 0.0)
    np.testing.assert_array_equal(f.b, np.concatenate([p, p, np.zeros(6)]))


def test_from_pose_accepts_pinocchio_se3(rng):
    L = StateLayout(1, 3)
    M = pin.SE3(rotation(rng), rng.standard_normal(3))
    f = Frame.from_pose(M, layout=L)
    np.testing.assert_allclose(f.points_to_world(np.r_[1.0, 0, 0, 0, 0, 0])[:3], M.act(np.r_[1.0, 0, 0]), atol=1e-12)


def test_from_sequence_of_poses_is_time_varying(rng):
    L = StateLayout(1, 3)
    poses = [pin.SE3(rotation(rng), rng.standard_normal(3)) for _ in range(4)]
    f = Frame.from_pose(poses, layout=L)
    assert f.n_steps == 4
    np.testing.assert_allclose(f.b[2, :3], poses[2].translation)


def test_points_round_trip_through_a_non_orthonormal_frame(rng):
    A = 0.316 * rotation(rng, 4)
    f = Frame(A, rng.standard_normal(4))
    X = rng.standard_normal((10, 4))
    np.testing.assert_allclose(f.points_from_world(f.points_to_world(X)), X, atol=1e-12)


def test_gaussian_to_world_is_linear_transform(rng):
    A, b = 0.316 * rotation(rng, 4), rng.standard_normal(4)
    f = Frame(A, b)
    mu, S = rng.standard_normal(4), spd(rng, 4)
    mean_w, cov_w = f.to_world(mu, S)
    np.testing.assert_allclose(mean_w, A @ mu + b, rtol=1e-12)
    np.testing.assert_allclose(cov_w, A @ S @ A.T, rtol=1e-10)


def test_world_precision_is_exact_for_non_orthonormal_A(rng):
    # (A Sigma A^T)^-1, not A Sigma^-1 A^T (which differs by a factor 1/0.316^4 here).
    A = 0.316 * rotation(rng, 4)
    f = Frame(A, np.zeros(4))
    S = spd(rng, 4)
    Q = f.precision_to_world(S)
    np.testing.assert_allclose(Q @ (A @ S @ A.T), np.eye(4), atol=1e-9)
    assert not np.allclose(Q, A @ np.linalg.inv(S) @ A.T, rtol=1e-2)


def test_gaussian_from_world_inverts_to_world(rng):
    f = Frame(2.0 * rotation(rng, 3), rng.standard_normal(3))
    g = Gaussian(rng.standard_normal(3), spd(rng, 3))
    back = f.gaussian_from_world(f.gaussian_to_world(g))
    np.testing.assert_allclose(back.mean, g.mean, atol=1e-12)
    np.testing.assert_allclose(back.cov, g.cov, atol=1e-11)


def test_time_varying_frame_maps_each_step_with_its_own_pose(rng):
    T = 5
    A = np.stack([rotation(rng, 2) * (1 + t) for t in range(T)])
    b = rng.standard_normal((T, 2))
    f = Frame(A, b, name="moving")
    X = rng.standard_normal((T, 2))
    Z = f.points_to_world(X)
    for t in range(T):
        np.testing.assert_allclose(Z[t], A[t] @ X[t] + b[t], atol=1e-12)
    S = spd(rng, 2)
    Q = f.precision_to_world(S)
    assert Q.shape == (T, 2, 2)
    np.testing.assert_allclose(Q[3], np.linalg.inv(A[3] @ S @ A[3].T), rtol=1e-9)


def test_time_varying_frame_rejects_wrong_number_of_steps(rng):
    f = Frame(np.stack([np.eye(2)] * 5), np.zeros((5, 2)), name="moving")
    with pytest.raises(InputError, match="moving.*5 steps"):
        f.points_to_world(np.zeros((4, 2)))


def test_singular_frame_is_rejected_with_its_name():
    A = np.diag([1.0, 1.0, 0.0, 1.0])
    with pytest.raises(SingularFrameError, match="frame 'object'.*singular"):
        Frame(A, np.zeros(4), name="object")


def test_singular_step_of_time_varying_frame_is_located():
    A = np.stack([np.eye(2), np.eye(2), np.zeros((2, 2))])
    with pytest.raises(SingularFrameError, match="at step 2"):
        Frame(A, np.zeros((3, 2)), name="moving")


def test_mismatched_A_and_b_are_rejected():
    with pytest.raises(InputError, match="b: expected shape \\(4,\\)"):
        Frame(np.eye(4), np.zeros(3), name="f")


def test_nan_in_frame_is_rejected():
    with pytest.raises(InputError, match="frame 'f': b: contains NaN"):
        Frame(np.eye(2), np.array([0.0, np.nan]), name="f")
