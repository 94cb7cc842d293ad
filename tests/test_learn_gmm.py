"""Specification of GMM / TP-GMM learning: pbdlib's k-bins initialization, EM (tensor E-step,
per-frame M-step, regularization, convergence), numerical safety, product for new frames and the
per-frame world targets along a state sequence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from teleassist.errors import InputError, NotPositiveDefiniteError
from teleassist.frames import Frame, StateLayout
from teleassist.gauss import Gaussian, product
from teleassist.learn import GMM, TPGMM, Demonstration, TimeModel
from teleassist.learn.gmm import em_tensor, init_kbins

LAYOUT = StateLayout(1, 2)


def rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def reaching_demos(rng, n=5, T=60, scale=1.0):
    """Synthetic 2-D reaches from the origin of a 'start' frame to that of a 'goal' frame (poses vary)."""
    demos = []
    for i in range(n):
        p0 = rng.uniform(-1, 1, 2)
        p1 = rng.uniform(2, 3, 2)
        f0 = Frame.from_pose(rot(rng.uniform(-1, 1)), p0, LAYOUT, name=f"start{i}")
        f1 = Frame.from_pose(scale * rot(rng.uniform(-1, 1)), p1, LAYOUT, name=f"goal{i}")
        t = np.linspace(0, 1, T)
        s = 10 * t**3 - 15 * t**4 + 6 * t**5
        x = p0 + np.outer(s, p1 - p0) + 0.2 * np.sin(np.pi * t)[:, None] * rng.standard_normal(2)
        x += 1e-3 * rng.standard_normal(x.shape)
        demos.append(Demonstration.from_positions(t, x, [f0, f1], LAYOUT, name=f"demo{i}"))
    return demos


def three_clusters(rng, n=300):
    centers = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    return centers, np.concatenate([c + 0.5 * rng.standard_normal((n, 2)) for c in centers])


# --- initialization ---------------------------------------------------------------------------------


def test_kbins_bins_are_pbdlibs_rounded_linspace_with_shared_edges():
    # T = 200, K = 3: edges round(linspace(1, 200, 4)) = [1, 67, 134, 200], bins 1..67, 67..134, 134..200.
    X = np.arange(1.0, 201.0)[None, :, None]
    priors, means, covs = init_kbins(X, [200], 3)
    np.testing.assert_allclose(means[0, :, 0], [34.0, 100.5, 167.0])
    np.testing.assert_allclose(priors, np.array([67, 68, 67]) / 202)
    np.testing.assert_allclose(covs[0, 0, 0, 0], np.var(np.arange(1.0, 68.0), ddof=1))


def test_kbins_rounds_half_away_from_zero_like_matlab():
    # linspace(1, 8, 3) = [1, 4.5, 8]: MATLAB's round gives 5 (numpy's round would give 4).
    X = np.arange(1.0, 9.0)[None, :, None]
    _, means, _ = init_kbins(X, [8], 2)
    np.testing.assert_allclose(means[0, :, 0], [3.0, 6.5])


def test_kbins_bins_each_demo_separately():
    X = np.r_[np.arange(1.0, 11.0), 100 + np.arange(1.0, 21.0)][None, :, None]
    _, means, _ = init_kbins(X, [10, 20], 2)
    # demo 1 bins: 1..6 (edge round(5.5)=6), 6..10; demo 2: 1..11 (round(10.5)=11), 11..20
    np.testing.assert_allclose(means[0, 0, 0], np.mean(np.r_[np.arange(1, 7), 100 + np.arange(1, 12)]))


# --- EM --------------------------------------------------------------------------------------------


def test_one_em_step_matches_independent_formulas(rng):
    # E-step multiplies the frames' likelihoods; M-step per frame; reg added to each covariance.
    P, N, d, K, reg = 2, 40, 2, 2, 1e-3
    X = rng.standard_normal((P, N, d))
    priors = np.array([0.3, 0.7])
    means = rng.standard_normal((P, K, d))
    covs = np.stack([[np.eye(d) * (1 + k + j) for k in range(K)] for j in range(P)])
    res = em_tensor(X, priors, means, covs, reg=reg, tol=0, min_iter=1, max_iter=1)
    L = np.array([priors[k] * np.prod([stats.multivariate_normal(means[j, k], covs[j, k]).pdf(X[j]) for j in range(P)], axis=0) for k in range(K)])
    g = L / L.sum(axis=0)
    assert res.log_likelihood[0] == pytest.approx(np.mean(np.log(L.sum(axis=0))), rel=1e-12)
    np.testing.assert_allclose(res.priors, g.sum(axis=1) / N, rtol=1e-12)
    for j in range(P):
        for k in range(K):
            w = g[k] / g[k].sum()
            mu = w @ X[j]
            S = (X[j] - mu).T @ np.diag(w) @ (X[j] - mu) + reg * np.eye(d)
            np.testing.assert_allclose(res.means[j, k], mu, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(res.covariances[j, k], S, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("init", ["kbins", "kmeans"])
def test_gmm_log_likelihood_never_decreases(rng, init):
    _, X = three_clusters(rng)
    gmm = GMM(3, init=init, reg=1e-8, tol=0.0, min_iter=30, max_iter=30, rng=np.random.default_rng(1)).fit(X)
    ll = gmm.log_likelihood
    assert ll.size == 31
    assert np.all(np.diff(ll) >= -1e-12 * np.abs(ll[1:]))


def test_tpgmm_log_likelihood_never_decreases(rng):
    m = TPGMM(4, tol=0.0, min_iter=40, max_iter=40).fit(reaching_demos(rng))
    ll = m.log_likelihood
    assert np.all(np.diff(ll) >= -1e-12 * np.abs(ll[1:]))
    assert ll[-1] > ll[0]


def test_gmm_with_kmeans_finds_separated_clusters(rng):
    centers, X = three_clusters(rng)
    gmm = GMM(3, init="kmeans", rng=np.random.default_rng(5)).fit(X)
    found = gmm.means[np.argsort(gmm.means[:, 0] + 2 * gmm.means[:, 1])]
    np.testing.assert_allclose(found, centers, atol=0.1)  # 300 points of std 0.5: standard error ~0.03
    np.testing.assert_allclose(gmm.priors, 1 / 3, atol=0.01)


def test_kmeans_init_is_reproducible_from_the_seed(rng):
    _, X = three_clusters(rng)
    a = GMM(3, init="kmeans", rng=np.random.default_rng(9)).fit(X).means
    b = GMM(3, init="kmeans", rng=np.random.default_rng(9)).fit(X).means
    np.testing.assert_array_equal(a, b)


def test_em_stops_at_max_iter_and_runs_min_iter():
    X = np.random.default_rng(0).standard_normal((200, 2))
    g = GMM(2, max_iter=3, tol=-np.inf, min_iter=0).fit(X)  # never converges by tol
    assert (g.log_likelihood.size, g.converged) == (4, False)
    g = GMM(2, min_iter=6, max_iter=50, tol=np.inf).fit(X)  # converges as soon as allowed
    assert (g.log_likelihood.size, g.converged) == (7, True)


def test_reg_is_added_to_each_covariance():
    # a constant coordinate has zero spread: its variance after EM is exactly reg
    X = np.c_[np.random.default_rng(0).standard_normal(100), np.full(100, 3.0)]
    g = GMM(2, reg=1e-4).fit(X)
    np.testing.assert_allclose(g.covariances[:, 1, 1], 1e-4, rtol=1e-9)


def test_reg_per_dimension_is_a_floor_per_dimension(rng, tmp_path):
    # two constant coordinates (say a position [m] and a velocity [m/s]): each ends at its own floor
    X = np.c_[np.random.default_rng(0).standard_normal(100), np.full(100, 3.0), np.full(100, -1.0)]
    g = GMM(2, reg=[0.0, 1e-6, 1e-4]).fit(X)
    np.testing.assert_allclose(g.covariances[:, 1, 1], 1e-6, rtol=1e-9)
    np.testing.assert_allclose(g.covariances[:, 2, 2], 1e-4, rtol=1e-9)
    with pytest.raises(InputError, match="reg"):
        GMM(2, reg=[1e-4, 1e-4]).fit(X)  # 2 floors for 3 dimensions
    with pytest.raises(InputError, match="reg"):
        TPGMM(3, reg=[1e-4, -1.0])
    m = TPGMM(3, reg=[1e-6, 1e-6, 1e-4, 1e-4]).fit(reaching_demos(rng))  # [x, y, ẋ, ẏ]
    m.save(tmp_path / "m.npz")
    np.testing.assert_array_equal(TPGMM.load(tmp_path / "m.npz").reg, [1e-6, 1e-6, 1e-4, 1e-4])


def test_far_away_points_do_not_underflow_the_e_step():
    # two very tight clusters 2000 apart: naive densities underflow to 0 for every component
    rng = np.random.default_rng(2)
    X = np.r_[rng.normal(-1000, 1e-3, (50, 1)), rng.normal(1000, 1e-3, (50, 1))]
    g = GMM(2, reg=1e-10).fit(X)
    assert np.all(np.isfinite(g.log_likelihood))
    np.testing.assert_allclose(np.sort(g.means[:, 0]), [-1000, 1000], atol=1e-3)
    np.testing.assert_allclose(g.responsibilities.sum(axis=0), 1.0, rtol=1e-12)


def test_gmr_of_a_single_gaussian_is_its_conditional(rng):
    X = rng.multivariate_normal([1.0, 2.0], [[1.0, 0.8], [0.8, 2.0]], size=500)
    g = GMM(1).fit(X)
    mean, cov = g.regress([0], np.array([[0.5], [1.5]]))
    ref = g.component(0).condition([0], [1.5])
    np.testing.assert_allclose(mean[1], ref.mean, rtol=1e-10)
    np.testing.assert_allclose(cov[1], ref.cov, rtol=1e-10)


# --- TP-GMM retrieval ------------------------------------------------------------------------------


def test_in_world_is_the_product_of_the_frames_world_gaussians(rng):
    demos = reaching_demos(rng, scale=0.316)
    m = TPGMM(3).fit(demos)
    frames = reaching_demos(np.random.default_rng(99), n=1, scale=0.316)[0].frames
    means, covs = m.in_world(frames)
    for k in range(3):
        ref = product(*[f.gaussian_to_world(Gaussian(m.means[j, k], m.covariances[j, k])) for j, f in enumerate(frames)])
        np.testing.assert_allclose(means[k], ref.mean, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(covs[k], ref.cov, rtol=1e-7, atol=1e-12)


def test_targets_are_world_means_and_exact_precisions(rng):
    m = TPGMM(3).fit(reaching_demos(rng, scale=0.316))
    frames = reaching_demos(np.random.default_rng(5), n=1, scale=0.316)[0].frames
    s = np.array([0, 0, 1, 2, 2, 1])
    mu, Q = m.targets(frames, s)
    assert mu.shape == (2, 6, 4) and Q.shape == (2, 6, 4, 4)
    j, t = 1, 3
    A, b = frames[j].A, frames[j].b
    np.testing.assert_allclose(mu[j, t], A @ m.means[j, s[t]] + b, rtol=1e-12)
    np.testing.assert_allclose(Q[j, t], np.linalg.inv(A @ m.covariances[j, s[t]] @ A.T), rtol=1e-7)


def test_targets_follow_time_varying_frames(rng):
    m = TPGMM(2).fit(reaching_demos(rng))
    T = 8
    A = np.stack([np.kron(np.eye(2), rot(0.1 * t)) for t in range(T)])
    b = np.c_[np.linspace(0, 1, T), np.zeros(T), np.zeros((T, 2))]
    frames = [Frame.identity(4), Frame(A, b, name="moving")]
    s = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    mu, Q = m.targets(frames, s)
    t = 6
    np.testing.assert_allclose(mu[1, t], A[t] @ m.means[1, 1] + b[t], rtol=1e-12)
    np.testing.assert_allclose(Q[1, t], np.linalg.inv(A[t] @ m.covariances[1, 1] @ A[t].T), rtol=1e-7)


def test_targets_reject_bad_sequence_and_frames(rng):
    m = TPGMM(2).fit(reaching_demos(rng, n=3))
    frames = reaching_demos(rng, n=1)[0].frames
    with pytest.raises(InputError, match="s: component indices"):
        m.targets(frames, np.array([0, 2]))
    with pytest.raises(InputError, match="frames: the model has 2 frames, got 1"):
        m.targets(frames[:1], np.array([0, 1]))
    moving = Frame(np.stack([np.eye(4)] * 3), np.zeros((3, 4)), name="moving")
    with pytest.raises(InputError, match="'moving'.*3 steps, expected 2"):
        m.targets([frames[0], moving], np.array([0, 1]))


def test_fit_rejects_demos_with_different_frame_counts(rng):
    demos = reaching_demos(rng, n=2)
    demos[1] = demos[1].with_frames(demos[1].frames[:1])
    with pytest.raises(InputError, match="demos\\[1\\].*1 frames, demos\\[0\\] has 2"):
        TPGMM(2).fit(demos)


def test_bad_settings_are_rejected():
    with pytest.raises(InputError, match="init"):
        TPGMM(3, init="random")
    with pytest.raises(InputError, match="n_components"):
        TPGMM(0)
    with pytest.raises(InputError, match="reg"):
        TPGMM(3, reg=-1.0)


def test_unfitted_model_says_so():
    with pytest.raises(InputError, match="not fitted"):
        TPGMM(2).means


def test_responsibilities_of_world_states_match_training_responsibilities(rng):
    demos = reaching_demos(rng)
    m = TPGMM(3).fit(demos)
    h = m.responsibilities_at(demos[2].states, demos[2].frames)
    np.testing.assert_allclose(h, m.demo_responsibilities(2), atol=1e-10)
    np.testing.assert_allclose(m.responsibilities_at(demos[2].states[-1], demos[2].frames), h[:, -1], atol=1e-12)


def test_fit_sees_each_sample_in_the_pose_its_frame_had_then(rng):
    # The goal frame moves during each demo and the hand ends on it: seen from the moving frame, the
    # last component's position is tight around the origin (it would not be with the frame's first pose).
    demos = []
    for i in range(5):
        T = 60
        t = np.linspace(0, 1, T)
        goal = rng.uniform(2, 3, 2) + np.outer(t, rng.uniform(-1, 1, 2))  # (T, 2) moving goal
        A, b = LAYOUT.lift(np.broadcast_to(np.eye(2), (T, 2, 2)), goal)
        s = 10 * t**3 - 15 * t**4 + 6 * t**5
        x = np.outer(1 - s, rng.uniform(-1, 1, 2)) + s[:, None] * goal
        demos.append(Demonstration.from_positions(t, x, [Frame.identity(4), Frame(A, b, name=f"goal{i}")], LAYOUT))
    m = TPGMM(3).fit(demos)
    static = [d.with_frames([d.frames[0], d.frames[1].at(0)]) for d in demos]
    m0 = TPGMM(3).fit(static)
    ends = [d.frame_states(1)[-1] for d in demos]
    np.testing.assert_allclose(ends, 0.0, atol=1e-9)  # every demo ends on the moving frame's origin
    # the last component (latest in time) is tight in the moving frame, loose in the frozen one
    last = lambda model: int(np.argmax(TimeModel.fit(model).means))
    logdet_moving = np.linalg.slogdet(m.covariances[1, last(m)][:2, :2])[1]
    logdet_frozen = np.linalg.slogdet(m0.covariances[1, last(m0)][:2, :2])[1]
    assert logdet_frozen > logdet_moving + 3.0  # measured -2.3 vs -8.8


def test_saved_model_reloads_identically(rng, tmp_path):
    m = TPGMM(3).fit(reaching_demos(rng))
    m.save(tmp_path / "model.npz")
    m2 = TPGMM.load(tmp_path / "model.npz")
    frames = reaching_demos(rng, n=1)[0].frames
    s = np.array([0, 1, 2])
    np.testing.assert_array_equal(m2.targets(frames, s)[0], m.targets(frames, s)[0])
    assert (m2.lengths, m2.dt, m2.init) == (m.lengths, m.dt, m.init)


def test_data_without_spread_and_no_reg_gives_a_clear_error():
    X = np.c_[np.random.default_rng(0).standard_normal(60), np.zeros(60)]
    with pytest.raises(NotPositiveDefiniteError, match="component .* singular.*increase reg"):
        GMM(2, reg=0.0).fit(X)


def test_tpgmm_from_parameters_checks_them_and_retrieves_like_the_fitted_model():
    import numpy as np
    import pytest

    from teleassist.errors import InputError, NotPositiveDefiniteError
    from teleassist.frames import Frame
    from teleassist.learn import TPGMM

    priors = np.array([0.5, 0.5])
    means = np.zeros((2, 2, 2))
    covs = np.broadcast_to(np.eye(2), (2, 2, 2, 2)).copy()
    m = TPGMM.from_parameters(priors, means, covs)
    frames = [Frame(np.eye(2), np.zeros(2)), Frame(np.eye(2), np.ones(2))]
    mu, S = m.in_world(frames)
    np.testing.assert_allclose(mu, 0.5 * np.ones((2, 2)), atol=1e-12)  # product of N(0, I) and N(1, I)
    np.testing.assert_allclose(S, np.broadcast_to(0.5 * np.eye(2), (2, 2, 2)), atol=1e-12)
    bad = covs.copy()
    bad[1, 0] = -np.eye(2)
    with pytest.raises(NotPositiveDefiniteError):
        TPGMM.from_parameters(priors, means, bad)
    with pytest.raises(InputError):
        TPGMM.from_parameters(priors[:1], means, covs)


def test_soft_targets_are_the_hard_ones_for_one_hot_weights_and_move_continuously(rng):
    """``targets_weighted``: one-hot weights give ``targets``; halfway between two components the
    precision is the average of theirs (log-linear pooling) — between the two, never a jump."""
    m = TPGMM(3).fit(reaching_demos(rng, scale=0.316))
    demos = reaching_demos(rng, n=1)
    frames = demos[0].frames
    s = np.array([0, 1, 2, 2])
    h = np.eye(3)[:, s]
    mu, Q = m.targets(frames, s)
    mu_w, Q_w = m.targets_weighted(frames, h)
    np.testing.assert_allclose(mu_w, mu, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Q_w, Q, rtol=1e-9, atol=1e-6 * np.abs(Q).max())
    half = np.zeros((3, 1))
    half[[0, 1], 0] = 0.5
    _, Qh = m.targets_weighted(frames, half)
    np.testing.assert_allclose(Qh[:, 0], 0.5 * (Q[:, 0] + Q[:, 1]), rtol=1e-9, atol=1e-6 * np.abs(Q).max())
