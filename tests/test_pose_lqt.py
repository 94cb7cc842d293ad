"""Specification of the pose LQT (issue 14, item 2): the multi-frame LQT over position and orientation
linearised in the tangent space, its R^6-per-hand (R^12 coupled) acceleration distributions, and the
rotational impedance clamped to the robot file's range."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.control import PoseLQT, solve_lqt
from teleassist.control.impedance import pose_impedance_from_gains
from teleassist.errors import ConfigError, InputError
from teleassist.manifold import quat_conjugate, quat_exp, quat_log, quat_multiply

DT, T = 0.01, 100


def angle_deg(a, b):
    return np.degrees(np.linalg.norm(quat_log(quat_multiply(a, quat_conjugate(b))), axis=-1))


def via_problem(n_hands=1):
    """Targets: a via pose at step 49 and a goal at the end (positions, orientations, zero end velocity)."""
    goal = np.r_[0.3, 0.1, 0.2, quat_exp([0.0, 0.0, 2.6])]
    via = np.r_[0.1, 0.1, 0.1, quat_exp([1.5, 0.0, 0.0])]
    n = 12 * n_hands
    mu = np.zeros((1, T, 13 * n_hands))
    for h in range(n_hands):
        mu[0, :50, 7 * h : 7 * h + 7] = via
        mu[0, 50:, 7 * h : 7 * h + 7] = goal
    Q = np.zeros((1, T, n, n))
    Q[0, 49, : 6 * n_hands, : 6 * n_hands] = 1e4 * np.eye(6 * n_hands)
    Q[0, -1] = 1e4 * np.eye(n)
    Q[0, -1, 6 * n_hands :, 6 * n_hands :] = 1e2 * np.eye(6 * n_hands)
    return mu, Q, goal, via


def simulate_rotation(q0, w0, alpha):
    """True rotation dynamics driven by the plan's angular accelerations (world frame)."""
    q, w, out = q0.copy(), w0.copy(), [q0.copy()]
    for a in alpha:
        q = quat_multiply(quat_exp(DT * w + 0.5 * DT * DT * a), q)
        w = w + DT * a
        out.append(q)
    return np.array(out)


def test_relinearised_plan_is_followed_by_the_true_rotation_dynamics():
    mu, Q, goal, via = via_problem()
    q0, tw = quat_exp([0.3, 0.2, -0.4]), np.r_[0.0, 0.0, 0.0, 1.0, -2.0, 0.5]
    lqt = PoseLQT(1, DT, T)
    errs = []
    for n_iter in (1, 2, 3, 5):
        plan = lqt.solve(mu, Q, 1e-3, np.r_[0.0, 0.0, 0.0, q0], tw, n_iter=n_iter)
        sim = simulate_rotation(q0, tw[3:], plan.u[:, 3:])
        errs.append(angle_deg(sim, plan.orientations[:, 0]).max())
        assert angle_deg(plan.orientations[49, 0], via[3:]) < 0.5
        assert angle_deg(plan.orientations[-1, 0], goal[3:]) < 0.5
    # measured 15.6, 8.4, 1.7, 0.24 degrees: each pass around the previous plan gets closer
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.5, errs


def test_plan_ignores_the_sign_of_target_and_start_quaternions():
    mu, Q, *_ = via_problem()
    q0, tw = quat_exp([0.3, 0.2, -0.4]), np.zeros(6)
    lqt = PoseLQT(1, DT, T)
    a = lqt.solve(mu, Q, 1e-3, np.r_[0.0, 0.0, 0.0, q0], tw, n_iter=2)
    flipped = mu.copy()
    flipped[0, ::3, 3:7] *= -1  # every third step's target given with the other sign
    b = lqt.solve(flipped, Q, 1e-3, np.r_[0.0, 0.0, 0.0, -q0], tw, n_iter=2)
    np.testing.assert_allclose(b.u, a.u, atol=1e-9)
    assert angle_deg(a.orientations, b.orientations).max() < 1e-7


def test_without_rotation_the_pose_lqt_is_the_euclidean_lqt_in_6d():
    # Orientation targets at the identity and an identity reference: the tangent coordinates are the
    # rotation vectors themselves and the problem is exactly solve_lqt's in D = 6.
    rng = np.random.default_rng(3)
    mu = np.zeros((2, T, 13))
    mu[..., 3:7] = [0.0, 0.0, 0.0, 1.0]
    mu[..., :3] = rng.normal(size=(2, T, 3)) * 0.1
    mu[..., 7:] = rng.normal(size=(2, T, 6)) * 0.1
    V = np.linalg.qr(rng.normal(size=(2, T, 12, 12)))[0]
    Q = V @ (rng.uniform(1, 100, size=(2, T, 12))[..., None] * np.swapaxes(V, -1, -2))
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    ref = np.tile([0.0, 0.0, 0.0, 1.0], (T, 1, 1))
    plan = PoseLQT(1, DT, T).solve(mu, Q, 1e-3, np.r_[0.0, 0, 0, 0, 0, 0, 1], np.zeros(6), reference=ref)
    from teleassist.control import double_integrator

    m = np.concatenate([mu[..., :3], np.zeros((2, T, 3)), mu[..., 7:]], axis=-1)
    ref_plan = solve_lqt(m, Q, 1e-3, np.zeros(12), *double_integrator(6, DT))
    np.testing.assert_allclose(plan.u, ref_plan.u, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(plan.Sigma_u, ref_plan.Sigma_u, rtol=1e-10, atol=1e-14)


def test_bimanual_accelerations_are_one_coupled_gaussian_in_r12():
    mu, Q, *_ = via_problem(n_hands=2)
    # the goal couples the hands: their relative rotation about z is what must be precise
    C = np.zeros((24, 24))
    C[5, 5] = C[11, 11] = 1.0
    C[5, 11] = C[11, 5] = -1.0
    for t in (49, T - 1):
        Q[0, t, [5, 11], :] = 0.0
        Q[0, t, :, [5, 11]] = 0.0
    Q[0, 50:] += 1e8 * C  # (the per-step Sigma_u is close to R^-1 unless the precision is large)
    q0 = quat_exp([0.3, 0.2, -0.4])
    pose0 = np.r_[0.0, 0.2, 0.0, q0, 0.0, -0.2, 0.0, q0]
    plan = PoseLQT(2, DT, T).solve(mu, Q, 1e-3, pose0, np.zeros(12), n_iter=2)
    assert plan.u.shape == (T - 1, 12) and plan.Sigma_u.shape == (T - 1, 12, 12)
    assert np.all(np.linalg.eigvalsh(plan.Sigma_u) > 0)
    S = plan.Sigma_u[90]
    corr = S[5, 11] / np.sqrt(S[5, 5] * S[11, 11])
    # near the goal the hands' z angular accelerations move together (measured 0.84): only their
    # difference is constrained, so the distribution is one coupled Gaussian over both hands
    assert corr > 0.5, corr
    assert plan.orientations.shape == (T, 2, 4) and plan.positions.shape == (T, 2, 3)


def test_rotational_impedance_is_clamped_to_its_own_range():
    mu, Q, *_ = via_problem(n_hands=2)
    plan = PoseLQT(2, DT, T).solve(mu, Q, 1e-3, np.r_[0, 0.2, 0, 0, 0, 0, 1, 0, -0.2, 0, 0, 0, 0, 1.0], np.zeros(12))
    imp = pose_impedance_from_gains(plan.lqt.gains[0], 2, linear_range=(10.0, 400.0), angular_range=(2.0, 50.0))
    assert imp.linear.stiffness.shape == (6, 6) and imp.angular.stiffness.shape == (6, 6)
    assert np.all(imp.angular.eigenvalues >= 2.0 - 1e-9) and np.all(imp.angular.eigenvalues <= 50.0 + 1e-9)
    assert np.all(imp.linear.eigenvalues >= 10.0 - 1e-9) and np.all(imp.linear.eigenvalues <= 400.0 + 1e-9)
    w = np.linalg.eigvalsh(imp.angular.damping)
    np.testing.assert_allclose(np.sort(w), np.sort(np.sqrt(2.0 * imp.angular.eigenvalues)), rtol=1e-9)
    with pytest.raises(InputError, match="expected shape"):
        pose_impedance_from_gains(plan.lqt.gains[0][:6], 2, (1, 2), (1, 2))


def test_robot_files_carry_a_rotational_stiffness_range(tmp_path):
    from teleassist.robot import load_robot

    robot = load_robot("talos_upper")
    assert robot.rotational_stiffness_range == (1.0, 30.0)
    src = robot.source.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace("[rotational_stiffness]   # per hand [N·m/rad]: the clamp of the stiffness of the hands' orientation\nk_min = 1.0", "[rotational_stiffness]\nk_min = -1.0"))
    with pytest.raises(ConfigError, match="k_min"):
        load_robot(bad)


def test_compiled_and_numpy_backends_agree_and_refuse_bad_poses():
    """The compiled path (numba linearisation, fusion, state and poses) gives the numpy path's plan (1e-12);
    a NaN or zero quaternion in ``pose0`` is refused by both, never planned on."""
    from teleassist.control.lqt import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(2)
    T, P, H = 40, 2, 2
    mu = np.zeros((P, T, 13 * H))
    for h in range(H):
        mu[..., 7 * h : 7 * h + 3] = rng.normal(scale=0.1, size=(P, 1, 3))
        mu[..., 7 * h + 3 : 7 * h + 7] = quat_exp(rng.normal(size=(P, 1, 3)) + np.linspace(0, 1, T)[:, None])
    V = np.linalg.qr(rng.normal(size=(P, T, 12 * H, 12 * H)))[0]
    Q = V @ (rng.uniform(1.0, 100.0, size=(P, T, 12 * H))[..., None] * np.swapaxes(V, -1, -2))
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    pose0 = np.r_[0.1, 0.0, 0.2, quat_exp(np.array([0.3, -0.2, 1.0])), -0.1, 0.1, 0.2, quat_exp(np.array([2.0, 0.5, 0.1]))]
    twist0 = rng.normal(scale=0.1, size=6 * H)
    a = PoseLQT(H, 0.01, T, backend="numba").solve(mu, Q, 1e-3, pose0, twist0, n_iter=3)
    b = PoseLQT(H, 0.01, T, backend="numpy").solve(mu, Q, 1e-3, pose0, twist0, n_iter=3)
    for x, y in ((a.orientations, b.orientations), (a.positions, b.positions),
                 (a.angular_velocities, b.angular_velocities), (a.u, b.u), (a.offsets, b.offsets)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    for bad in (np.nan, 0.0):
        p = pose0.copy()
        p[10:14] = bad
        for backend in ("numba", "numpy"):
            with pytest.raises(InputError, match="pose0"):
                PoseLQT(H, 0.01, T, backend=backend).solve(mu, Q, 1e-3, p, twist0)
