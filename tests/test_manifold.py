"""Specification of teleassist.manifold: maps and transport on R^3 x S^3 equal their closed forms,
the product of Gaussians on the manifold, and EM on generated data with a known answer."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from teleassist.errors import InputError
from teleassist.manifold import (
    S3,
    Euclidean,
    Manifold,
    ManifoldDemonstration,
    ManifoldFrame,
    ManifoldGaussian,
    ManifoldGMM,
    ManifoldTPGMM,
    pose_manifold,
    product,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_matrix,
)

TOL = 1e-10


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(p, q):
    """p and q (..., 4) are the same rotation: |p.q| = 1."""
    return np.abs(np.abs(np.sum(p * q, axis=-1)) - 1.0)


def random_spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + 0.3 * np.eye(n))


# -- quaternion maps against Pinocchio --------------------------------------------------------------


def test_quat_exp_and_log_equal_pinocchio_exp3_log3(rng):
    for w in rng.normal(size=(20, 3)) * 1.2:
        q = quat_exp(w)
        assert same_rotation(q, pin.Quaternion(pin.exp3(w)).coeffs()) < TOL
        np.testing.assert_allclose(quat_to_matrix(q), pin.exp3(w), atol=TOL)
        np.testing.assert_allclose(quat_log(q), pin.log3(pin.exp3(w)), atol=TOL)


def test_quat_log_is_sign_agnostic_and_exact_for_tiny_angles(rng):
    q = random_quats(rng, 50)
    np.testing.assert_allclose(quat_log(q), quat_log(-q), atol=TOL)
    w = rng.normal(size=(10, 3)) * 1e-9
    np.testing.assert_allclose(quat_log(quat_exp(w)), w, rtol=1e-12, atol=1e-22)


# -- exp / log / transport against the sphere's closed forms --------------------------------------


def embed(v, q):
    """World rotation vector v at q as the S^3 tangent vector (1/2) [v; 0] (x) q in R^4."""
    return 0.5 * quat_multiply(np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], -1), q)


def test_exp_log_identity_on_pose_manifold(rng):
    M = pose_manifold(2)
    X = M.project(rng.normal(size=(30, M.point_dim)), "X")
    Y = M.project(rng.normal(size=(30, M.point_dim)), "Y")
    Z = M.exp(X, M.log(X, Y))
    for s in M.point_slices:
        if s.stop - s.start == 4:
            assert np.max(same_rotation(Z[:, s], Y[:, s])) < TOL
        else:
            np.testing.assert_allclose(Z[:, s], Y[:, s], atol=TOL)
    U = rng.normal(size=(30, M.tangent_dim)) * 0.9  # |omega| < pi: log inverts exp
    np.testing.assert_allclose(M.log(X, M.exp(X, U)), U, atol=TOL)


def test_s3_maps_equal_sphere_closed_forms(rng):
    # Calinon (RAM 2020): Exp_x(u) = x cos|u| + u sin|u|/|u|; Log_x(y) = arccos(x.y) (y - (x.y) x)/|...|
    S = S3()
    for _ in range(20):
        q = random_quats(rng, 1)[0]
        w = rng.normal(size=3)
        u = embed(w, q)
        assert abs(u @ q) < TOL and abs(np.linalg.norm(u) - np.linalg.norm(w) / 2) < TOL
        nu = np.linalg.norm(u)
        sphere_exp = q * np.cos(nu) + u * np.sin(nu) / nu
        assert same_rotation(S.exp(q, w), sphere_exp) < TOL
        p = random_quats(rng, 1)[0]
        p = p if p @ q >= 0 else -p  # the hemisphere of q: the shortest geodesic
        c = p @ q
        r = p - c * q
        sphere_log = np.arccos(c) * r / np.linalg.norm(r)
        np.testing.assert_allclose(embed(S.log(q, p), q), sphere_log, atol=TOL)


def test_transport_equals_sphere_closed_form_and_keeps_inner_products(rng):
    S = S3()
    for _ in range(20):
        q, p = random_quats(rng, 2)
        p = p if p @ q >= 0 else -p
        v1, v2 = rng.normal(size=(2, 3))
        G = S.transport_matrix(q, p)
        # Sphere: Gamma(u) = u - <p, u> / (1 + <q, p>) (q + p)
        u = embed(v1, q)
        sphere = u - (p @ u) / (1.0 + q @ p) * (q + p)
        np.testing.assert_allclose(embed(G @ v1, p), sphere, atol=TOL)
        assert abs((G @ v1) @ (G @ v2) - v1 @ v2) < TOL
        # the geodesic's own velocity is transported to (minus) the way back
        np.testing.assert_allclose(G @ S.log(q, p), -S.log(p, q), atol=TOL)
    M = pose_manifold(1, velocities=True)
    x, y = M.project(rng.normal(size=(2, M.point_dim)), "x")
    G = M.transport_matrix(x, y)
    np.testing.assert_allclose(G.T @ G, np.eye(M.tangent_dim), atol=TOL)


def test_manifold_rejects_bad_points():
    M = pose_manifold(1)
    with pytest.raises(InputError, match="expected points of size 7"):
        M.log(np.zeros(6), np.zeros(6))
    with pytest.raises(InputError, match="nonzero"):
        M.project(np.zeros(7))


# -- product of Gaussians -------------------------------------------------------------------------


def test_product_with_same_mean_is_euclidean_product_in_tangent_space(rng):
    M = pose_manifold(1)
    mu = M.project(rng.normal(size=7))
    S1, S2 = random_spd(rng, 6, 0.05), random_spd(rng, 6, 0.02)
    res = product([ManifoldGaussian(M, mu, S1), ManifoldGaussian(M, mu, S2)])
    assert res.converged
    np.testing.assert_allclose(res.gaussian.cov, np.linalg.inv(np.linalg.inv(S1) + np.linalg.inv(S2)), rtol=TOL, atol=1e-14)
    assert np.max(same_rotation(res.gaussian.mean[3:], mu[3:])) < TOL
    np.testing.assert_allclose(res.gaussian.mean[:3], mu[:3], atol=TOL)


def test_product_on_euclidean_space_is_appendix_I_in_one_step(rng):
    M = Manifold(Euclidean(3))
    gs = [ManifoldGaussian(M, rng.normal(size=3), random_spd(rng, 3)) for _ in range(3)]
    res = product(gs)
    Lam = sum(np.linalg.inv(g.cov) for g in gs)
    np.testing.assert_allclose(res.gaussian.mean, np.linalg.solve(Lam, sum(np.linalg.solve(g.cov, g.mean) for g in gs)), atol=TOL)
    assert res.n_iter <= 2


def test_product_on_s3_is_the_stationary_point_of_the_summed_tangent_cost(rng):
    # At the product's mean x, sum_i Sigma~_i^-1 Log_x(mu_i) = 0 (the convergence criterion's fixed point).
    S = Manifold(S3())
    gs = [ManifoldGaussian(S, q, random_spd(rng, 3, 0.05)) for q in random_quats(rng, 3)]
    res = product(gs, tol=1e-13)
    assert res.converged and res.step_norms[-1] < 1e-13
    x = res.gaussian.mean
    grad = sum(np.linalg.solve(g.transported_cov(x), S.log(x, g.mean)) for g in gs)
    assert np.linalg.norm(grad) < 1e-9
    # symmetric case: two equal covariances about the identity -> mean halfway on the geodesic
    w = np.array([0.0, 0.0, 1.2])
    a, b = quat_exp(w / 2), quat_exp(-w / 2)
    Sig = np.diag([0.01, 0.02, 0.03])
    mid = product([ManifoldGaussian(S, a, Sig), ManifoldGaussian(S, b, quat_to_matrix(b) @ quat_to_matrix(a).T @ Sig @ quat_to_matrix(a) @ quat_to_matrix(b).T)]).gaussian
    assert same_rotation(mid.mean, np.array([0, 0, 0, 1.0])) < 1e-9


def test_frame_moves_gaussians_as_rigid_motion(rng):
    M = pose_manifold(1, velocities=True)
    R = pin.exp3(rng.normal(size=3))
    f = ManifoldFrame.from_pose(M, R, rng.normal(size=3))
    X = M.project(rng.normal(size=(5, M.point_dim)))
    np.testing.assert_allclose(f.from_world(f.to_world(X))[:, :3], X[:, :3], atol=TOL)
    assert np.max(same_rotation(f.from_world(f.to_world(X))[:, 3:7], X[:, 3:7])) < TOL
    # tangent map: log of moved points = J (log of points)
    Y = f.to_world(X)
    np.testing.assert_allclose(M.log(Y[0], Y[1:]), M.log(X[0], X[1:]) @ f.tangent_map.T, atol=1e-9)


# -- EM -------------------------------------------------------------------------------------------


def generated_mixture(rng, n_per=2000):
    M = pose_manifold(1)
    means = np.array([
        np.r_[0.1, 0.0, 0.2, quat_exp([0.0, 0.0, 0.0])],
        np.r_[0.3, 0.1, 0.1, quat_exp([0.0, 0.0, 1.4])],
        np.r_[0.2, 0.4, 0.0, quat_exp([1.0, -0.8, 0.5])],
    ])
    covs = []
    for k in range(3):
        A = rng.normal(size=(6, 6)) * 0.2
        C = A @ A.T + np.diag([1e-3] * 3 + [1e-2] * 3)
        C[:3, :3] *= 1e-2
        C[:3, 3:] *= 0.1
        C[3:, :3] *= 0.1
        covs.append(C * 0.3)
    X = np.concatenate([ManifoldGaussian(M, m, c).sample(n_per, rng) for m, c in zip(means, covs)])
    flip = rng.random(X.shape[0]) < 0.5  # sensors give either sign: must not matter
    X[flip, 3:] *= -1
    return M, means, np.array(covs), X


def test_gmm_em_never_decreases_likelihood_and_recovers_known_answer(rng):
    M, means, covs, X = generated_mixture(rng)
    gmm = ManifoldGMM(M, 3, reg=1e-10, tol=1e-10, max_iter=60).fit(X, lengths=[X.shape[0]])
    ll = gmm.log_likelihood
    assert np.all(np.diff(ll) >= -1e-10 * max(1.0, abs(ll[-1])))
    for k in range(3):
        rot_err = np.degrees(M.distance(gmm.means[k], means[k]))  # position and angle: both tiny
        angle = np.degrees(np.linalg.norm(M.log(gmm.means[k], means[k])[3:]))
        assert angle < 2.0, (k, angle, rot_err)
        C = gmm.component(k).transported_cov(means[k])
        assert np.linalg.norm(C - covs[k]) / np.linalg.norm(covs[k]) < 0.10
        assert abs(gmm.priors[k] - 1 / 3) < 0.01


def test_tpgmm_on_manifold_recovers_components_seen_in_rotating_frames(rng):
    # Two phases: the first fixed in the world frame, the second fixed in a moving object frame
    # (position and orientation). The model must find each in its frame, and the product of the
    # frames' Gaussians for a new object pose must land on the second phase's pose there.
    M = pose_manifold(1)
    local = [ManifoldGaussian(M, np.r_[0.0, 0.0, 0.3, quat_exp([0.2, 0.0, 0.0])], np.diag([1e-5] * 3 + [1e-4] * 3)),
             ManifoldGaussian(M, np.r_[0.05, 0.0, 0.0, quat_exp([0.0, 0.5, 0.0])], np.diag([1e-5] * 3 + [1e-4] * 3))]
    demos = []
    for n in range(16):  # enough scenes that no world direction of the object phase looks certain
        obj = ManifoldFrame.from_pose(M, pin.exp3(rng.normal(size=3) * 0.8), rng.normal(size=3) * 0.3, name="object")
        world = ManifoldFrame.identity(M)
        pts = np.concatenate([local[0].sample(40, rng), obj.to_world(local[1].sample(40, rng))])
        demos.append(ManifoldDemonstration(np.arange(80) * 0.01, pts, (world, obj), name=f"demo{n}"))
    tp = ManifoldTPGMM(M, 2, reg=1e-9).fit(demos)
    ll = tp.log_likelihood
    assert np.all(np.diff(ll) >= -1e-10 * max(1.0, abs(ll[-1])))
    np.testing.assert_allclose(tp.means[0, 0, :3], local[0].mean[:3], atol=3e-3)
    assert np.degrees(np.linalg.norm(M.log(tp.means[1, 1], local[1].mean)[3:])) < 2.0
    new = ManifoldFrame.from_pose(M, pin.exp3(np.array([0.3, -1.0, 0.4])), np.array([0.1, 0.2, 0.3]))
    g = tp.in_world([ManifoldFrame.identity(M), new])
    target = new.to_world(local[1].mean)
    assert np.degrees(np.linalg.norm(M.log(g[1].mean, target)[3:])) < 2.0
    np.testing.assert_allclose(g[1].mean[:3], target[:3], atol=5e-3)
