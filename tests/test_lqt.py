"""Multi-frame LQT as a distribution (paper Sections II-III): batch and recursive solvers.

Problems are random but well conditioned: per-frame local Gaussians (K components, eigenvalues of
the local covariances in [0.05, 2] m^2 / (m/s)^2), mapped to the world through time-varying frames
(rotation and translation drifting over the horizon, A not orthonormal), one frame that only
constrains positions (a singular PSD precision), a stepwise state sequence, and R = r I.
"""

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.stats import ortho_group

from teleassist.control import double_integrator, lifted, solve_lqt, tracking_cost
from teleassist.control.lqt import HAVE_NUMBA
from teleassist.errors import InputError, NotPositiveDefiniteError

REL = 1e-8  # batch vs recursive, relative to the largest entry of the batch quantity
# The recursive solver's loops run in numpy or, when installed, compiled by numba: test both.
BACKENDS = ["numpy"] + (["numba"] if HAVE_NUMBA else [])


def _rotation(basis, angle):
    """A rotation by ``angle`` [rad] in the plane of the first two columns of the orthonormal ``basis``."""
    D = basis.shape[0]
    G = np.eye(D)
    if D > 1:
        c, s = np.cos(angle), np.sin(angle)
        G[:2, :2] = [[c, -s], [s, c]]
    return basis @ G @ basis.T


def make_problem(D, P, T, seed=0, dt=0.05, r=1e-2, K=3, position_only_frame=True):
    """World targets ``mu (P, T, d)`` and precisions ``Q (P, T, d, d)`` from moving frames."""
    rng = np.random.default_rng(seed)
    d = 2 * D
    s = np.minimum((np.arange(T) * K) // T, K - 1)  # stepwise state sequence
    mu = np.empty((P, T, d))
    Q = np.empty((P, T, d, d))
    for j in range(P):
        centers = rng.normal(size=(K, d))
        covs = []
        for _ in range(K):
            V = ortho_group.rvs(d, random_state=rng) if d > 1 else np.eye(1)
            covs.append(V @ np.diag(rng.uniform(0.05, 2.0, size=d)) @ V.T)
        covs = np.array(covs)
        angle0, rate = rng.uniform(-1, 1), rng.uniform(-1, 1)
        b0, bdot = rng.normal(size=D), rng.normal(size=D)
        scale = rng.uniform(0.5, 1.5)
        basis = ortho_group.rvs(D, random_state=rng) if D > 1 else np.eye(1)
        for t in range(T):
            Rt = scale * _rotation(basis, angle0 + rate * t / T)
            A_f = sla.block_diag(Rt, Rt)
            b_f = np.r_[b0 + bdot * t / T, np.zeros(D)]
            mu[j, t] = A_f @ centers[s[t]] + b_f
            Sigma = A_f @ covs[s[t]] @ A_f.T
            Q[j, t] = np.linalg.inv(Sigma)
            if position_only_frame and j == P - 1 and P > 1:
                # This frame only cares about positions: exact precision of the marginal, padded.
                Q[j, t] = 0.0
                Q[j, t, :D, :D] = np.linalg.inv(Sigma[:D, :D])
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    A, B = double_integrator(D, dt)
    zeta1 = rng.normal(size=d)
    return mu, Q, r * np.eye(D), zeta1, A, B


def rel_err(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(b).max()


def dense_lifted_reference(mu, Q, R, zeta1, A, B):
    """Paper eq. (5) for P frames, with dense block-diagonal Q_s^(j) (small problems only)."""
    P, T, d = mu.shape
    D = B.shape[1]
    S_zeta, S_u = lifted(A, B, T)
    Qs = [sla.block_diag(*Q[j]) for j in range(P)]
    Rs = np.kron(np.eye(T - 1), R)
    Hm = sum(S_u.T @ Qj @ S_u for Qj in Qs) + Rs
    g = sum(S_u.T @ Qs[j] @ (mu[j].ravel() - S_zeta @ zeta1) for j in range(P))
    K1 = np.linalg.solve(Hm, sum(S_u.T @ Qj @ S_zeta for Qj in Qs))[:D]
    return np.linalg.solve(Hm, g), np.linalg.inv(Hm), K1, S_u


# ---------------------------------------------------------------------------------------------
# The solution is the minimizer of the cost
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method, backend", [("batch", "numpy")] + [("recursive", b) for b in BACKENDS])
def test_solution_is_the_least_squares_minimizer_of_the_multiframe_cost(method, backend):
    """u_hat equals the weighted least-squares solution of cost (4) over the stacked residuals."""
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=2, T=40, seed=3)
    P, T, d = mu.shape
    S_zeta, S_u = lifted(A, B, T)
    # Residuals: L_t^(j)T (mu_t^(j) - zeta_t) per frame and step, and R^(1/2) u: c = ||J u - y||^2.
    rows, rhs = [], []
    for j in range(P):
        for t in range(T):
            w, V = np.linalg.eigh(Q[j, t])
            Lt = V * np.sqrt(np.clip(w, 0, None))  # Q = Lt Lt^T (PSD allowed)
            rows.append(-Lt.T @ S_u[t * d:(t + 1) * d])
            rhs.append(-Lt.T @ (mu[j, t] - S_zeta[t * d:(t + 1) * d] @ zeta1))
    rows.append(np.kron(np.eye(T - 1), np.linalg.cholesky(R).T))
    rhs.append(np.zeros((T - 1) * B.shape[1]))
    J, y = np.vstack(rows), np.concatenate(rhs)
    u_ls = sla.lstsq(J, y)[0]
    plan = solve_lqt(mu, Q, R, zeta1, A, B, method=method, full_covariance=True, backend=backend)
    assert rel_err(plan.u.ravel(), u_ls) < 1e-9
    # Sigma_u is the inverse Gauss-Newton Hessian of c/2: (J^T J)^{-1}, from J's QR factor.
    Rq = sla.qr(J, mode="r")[0][: J.shape[1]]
    Rinv = sla.solve_triangular(Rq, np.eye(J.shape[1]))
    assert rel_err(plan.Sigma_u_full, Rinv @ Rinv.T) < 1e-9
    # And the cost at u_hat is below the cost at nearby controls.
    c0 = tracking_cost(plan.u, mu, Q, R, zeta1, A, B)
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert tracking_cost(plan.u + 1e-3 * rng.normal(size=plan.u.shape), mu, Q, R, zeta1, A, B) > c0


def test_multiframe_cost_equals_product_of_gaussians_cost_up_to_a_constant():
    """sum_j ||mu^(j) - zeta||^2_{Q^(j)} = ||mu - zeta||^2_{Q} + const with Q = sum Q^(j), mu = Q^-1 sum Q^(j) mu^(j)."""
    mu, Q, R, zeta1, A, B = make_problem(D=3, P=3, T=25, seed=4)
    Q_prod = Q.sum(axis=0)
    mu_prod = np.linalg.solve(Q_prod, (Q @ mu[..., None]).sum(axis=0))[..., 0]
    const = np.einsum("pti,ptij,ptj->", mu, Q, mu) - np.einsum("ti,tij,tj->", mu_prod, Q_prod, mu_prod)
    rng = np.random.default_rng(5)
    for scale in (0.0, 1.0, 30.0):
        u = scale * rng.normal(size=(24, 3))
        multi = tracking_cost(u, mu, Q, R, zeta1, A, B)
        single = tracking_cost(u, mu_prod, Q_prod, R, zeta1, A, B)
        assert abs(multi - (single + const)) <= 1e-9 * max(abs(multi), 1.0)
    # Hence both give the same plan.
    p_multi = solve_lqt(mu, Q, R, zeta1, A, B)
    p_single = solve_lqt(mu_prod, Q_prod, R, zeta1, A, B)
    assert rel_err(p_multi.u, p_single.u) < 1e-9
    assert rel_err(p_multi.Sigma_u, p_single.Sigma_u) < 1e-9


@pytest.mark.parametrize("D, P", [(2, 3), (3, 2), (6, 1)])
@pytest.mark.parametrize("method", ["recursive", "batch"])
def test_solution_matches_the_papers_dense_formula_and_batch_gain(D, P, method):
    """Against eq. (5) with dense block-diagonal Q and explicit inverse; K_1 vs Sigma_u S_u^T Q S_zeta."""
    mu, Q, R, zeta1, A, B = make_problem(D=D, P=P, T=50, seed=6 + D)
    u_ref, Sigma_ref, K1_ref, S_u = dense_lifted_reference(mu, Q, R, zeta1, A, B)
    plan = solve_lqt(mu, Q, R, zeta1, A, B, method=method, full_covariance=True)
    assert rel_err(plan.u.ravel(), u_ref) < 1e-8
    assert rel_err(plan.Sigma_u_full, Sigma_ref) < 1e-8
    assert rel_err(plan.gains[0], K1_ref) < 1e-8


# ---------------------------------------------------------------------------------------------
# Batch and recursive agree
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("D", [2, 3, 6])
@pytest.mark.parametrize("P", [1, 2, 3])
def test_batch_and_recursive_agree_on_time_varying_frames(D, P):
    mu, Q, R, zeta1, A, B = make_problem(D=D, P=P, T=200, seed=10 * D + P)
    bat = solve_lqt(mu, Q, R, zeta1, A, B, method="batch")
    for backend in BACKENDS:
        rec = solve_lqt(mu, Q, R, zeta1, A, B, method="recursive", backend=backend)
        for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains", "innovation_cov"):
            assert rel_err(getattr(rec, name), getattr(bat, name)) <= REL, (backend, name)
    # Shapes of the contract.
    assert rec.u.shape == (199, D) and rec.zeta.shape == (200, 2 * D)
    assert rec.Sigma_u.shape == (199, D, D) and rec.Sigma_zeta.shape == (200, 2 * D, 2 * D)
    assert rec.gains.shape == (199, D, 2 * D)


@pytest.mark.parametrize("T", [2, 3, 7])
@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_and_recursive_agree_on_short_horizons(T, backend):
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=2, T=T, seed=T)
    rec = solve_lqt(mu, Q, R, zeta1, A, B, method="recursive", full_covariance=True, backend=backend)
    bat = solve_lqt(mu, Q, R, zeta1, A, B, method="batch", full_covariance=True)
    for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains", "Sigma_u_full", "Sigma_zeta_full"):
        assert rel_err(getattr(rec, name), getattr(bat, name)) <= REL, name


@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_and_recursive_agree_on_ill_conditioned_pbdlib_like_problems(backend):
    """dt = 0.01, R = 1e-3 I and precision eigenvalues spread over 1e-2..1e8 (pbdlib's 1e-8 I
    regularization): agreement within 1e-7 relative (the lifted Hessian's condition number is
    ~1e12 here, so the batch reference itself is only that accurate)."""
    rng = np.random.default_rng(22)
    D, P, T = 2, 2, 200
    d = 2 * D
    V = np.linalg.qr(rng.normal(size=(P, T, d, d)))[0]
    Q = V @ ((10.0 ** rng.uniform(-2, 8, size=(P, T, d)))[..., None] * np.swapaxes(V, -1, -2))
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    mu = rng.normal(size=(P, T, d))
    A, B = double_integrator(D, 0.01)
    zeta1 = rng.normal(size=d)
    rec = solve_lqt(mu, Q, 1e-3, zeta1, A, B, backend=backend)
    bat = solve_lqt(mu, Q, 1e-3, zeta1, A, B, method="batch")
    for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains"):
        assert rel_err(getattr(rec, name), getattr(bat, name)) <= 1e-7, name


@pytest.mark.parametrize("backend", BACKENDS)
def test_steps_without_tracking_cost_are_allowed(backend):
    """Q_t = 0 in every frame except at a few via-points: still a PD problem thanks to R."""
    mu, Q, R, zeta1, A, B = make_problem(D=3, P=2, T=90, seed=21)
    free = np.ones(90, dtype=bool)
    free[[30, 60, 89]] = False
    Q[:, free] = 0.0
    rec = solve_lqt(mu, Q, R, zeta1, A, B, backend=backend)
    bat = solve_lqt(mu, Q, R, zeta1, A, B, method="batch")
    for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains"):
        assert rel_err(getattr(rec, name), getattr(bat, name)) <= REL, name


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_step_R_is_used_per_step(backend):
    mu, Q, _, zeta1, A, B = make_problem(D=2, P=2, T=30, seed=11)
    R = np.array([np.diag([1e-2 + 1e-3 * t, 5e-3]) for t in range(29)])
    rec = solve_lqt(mu, Q, R, zeta1, A, B, backend=backend)
    bat = solve_lqt(mu, Q, R, zeta1, A, B, method="batch")
    u_ref, Sigma_ref, _, _ = dense_lifted_reference(mu, Q, R[0], zeta1, A, B)  # R_0 everywhere: differs
    assert rel_err(rec.u, bat.u) <= REL and rel_err(rec.Sigma_u, bat.Sigma_u) <= REL
    assert rel_err(rec.u.ravel(), u_ref) > 1e-6


# ---------------------------------------------------------------------------------------------
# Distributions: Sigma_zeta, feedback, sampling
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["recursive", "batch"])
def test_state_covariance_is_the_lifted_transform_of_the_control_covariance(method):
    """Sigma_zeta = S_u Sigma_u S_u^T (and zeta_hat = S_zeta zeta_1 + S_u u_hat)."""
    mu, Q, R, zeta1, A, B = make_problem(D=3, P=2, T=35, seed=12)
    plan = solve_lqt(mu, Q, R, zeta1, A, B, method=method, full_covariance=True)
    S_zeta, S_u = lifted(A, B, 35)
    full = S_u @ plan.Sigma_u_full @ S_u.T
    assert rel_err(plan.Sigma_zeta_full, full) < 1e-10
    blocks = full.reshape(35, 6, 35, 6)[np.arange(35), :, np.arange(35), :]
    assert rel_err(plan.Sigma_zeta, blocks) < 1e-10
    np.testing.assert_allclose(plan.zeta.ravel(), S_zeta @ zeta1 + S_u @ plan.u.ravel(), rtol=0, atol=1e-10)


def test_feedback_from_a_perturbed_state_equals_replanning_from_it():
    """Bellman: rolling out u_t = u[t] + K_t (zeta[t] - zeta_t) from zeta_1 + delta is the new optimum."""
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=2, T=80, seed=13)
    plan = solve_lqt(mu, Q, R, zeta1, A, B)
    start = zeta1 + np.array([0.3, -0.2, 1.0, 0.5])
    replanned = solve_lqt(mu, Q, R, start, A, B)
    z, us = start.copy(), []
    for t in range(79):
        us.append(plan.control(t, z))
        z = A @ z + B @ us[-1]
    assert rel_err(np.array(us), replanned.u) < 1e-9
    np.testing.assert_allclose(plan.control(5, plan.zeta[5]), plan.u[5], rtol=0, atol=1e-12)


def test_samples_have_the_plans_mean_and_covariance():
    """20 000 draws: |mean - u_hat| <= 5 sigma/sqrt(n) per entry; covariance entries within 6 standard
    errors of the sample covariance, sqrt((C_ii C_jj + C_ij^2) / n), over the whole lifted Sigma_u;
    the sampled states are the rollouts of the sampled controls."""
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=2, T=25, seed=14)
    plan = solve_lqt(mu, Q, R, zeta1, A, B, full_covariance=True)
    n = 20_000
    u, zeta = plan.sample(n, np.random.default_rng(15))
    assert u.shape == (n, 24, 2) and zeta.shape == (n, 25, 4)
    flat = u.reshape(n, -1)
    C = plan.Sigma_u_full
    sd = np.sqrt(np.diag(C))
    assert (np.abs(flat.mean(axis=0) - plan.u.ravel()) <= 5 * sd / np.sqrt(n)).all()
    C_hat = np.cov(flat, rowvar=False)
    se = np.sqrt((np.outer(np.diag(C), np.diag(C)) + C**2) / n)
    assert (np.abs(C_hat - C) <= 6 * se).all()
    # States: exact rollouts; their per-step covariance matches Sigma_zeta within the same bound.
    z = np.repeat(zeta1[None], n, axis=0)
    for t in range(24):
        z = z @ A.T + u[:, t] @ B.T
    np.testing.assert_allclose(zeta[:, -1], z, rtol=0, atol=1e-9)
    S = plan.Sigma_zeta[-1]
    se_z = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / n)
    assert (np.abs(np.cov(zeta[:, -1], rowvar=False) - S) <= 6 * se_z).all()


def test_sampling_is_deterministic_for_a_seed():
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=1, T=10, seed=16)
    plan = solve_lqt(mu, Q, R, zeta1, A, B)
    a = plan.sample(3, np.random.default_rng(1))[0]
    b = plan.sample(3, np.random.default_rng(1))[0]
    np.testing.assert_array_equal(a, b)


def test_plan_exposes_stiffness_and_damping_blocks_of_the_gains():
    mu, Q, R, zeta1, A, B = make_problem(D=3, P=2, T=20, seed=17)
    plan = solve_lqt(mu, Q, R, zeta1, A, B)
    np.testing.assert_array_equal(plan.K_P, plan.gains[:, :, :3])
    np.testing.assert_array_equal(plan.K_V, plan.gains[:, :, 3:])
    np.testing.assert_allclose(plan.feedforward - (plan.gains @ plan.zeta[:-1, :, None])[..., 0], plan.u, atol=1e-12)
    with pytest.raises(ValueError):
        plan.u[0, 0] = 1.0  # plans are values


def test_single_frame_arrays_without_frame_axis_are_accepted():
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=1, T=15, seed=18)
    a = solve_lqt(mu[0], Q[0], R, zeta1, A, B)
    b = solve_lqt(mu, Q, R, zeta1, A, B)
    np.testing.assert_array_equal(a.u, b.u)
    c = solve_lqt(mu, Q, float(R[0, 0]), zeta1, A, B)  # scalar R = r I
    np.testing.assert_allclose(c.u, b.u, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def _bad(kind):
    mu, Q, R, zeta1, A, B = make_problem(D=2, P=2, T=10, seed=19)
    if kind == "nan_mu":
        mu[1, 4, 0] = np.nan
    elif kind == "nan_Q":
        Q[0, 2, 1, 1] = np.nan
    elif kind == "asym_Q":
        Q[1, 3, 0, 1] += 1.0
    elif kind == "indefinite_Q":
        Q[0, 5] = -np.eye(4)
    elif kind == "shape_Q":
        Q = Q[:, :9]
    elif kind == "shape_mu":
        mu, Q = mu[..., :3], Q[..., :3, :3]
    elif kind == "R_not_pd":
        R = np.diag([1.0, -1.0])
    elif kind == "R_shape":
        R = np.eye(3)
    elif kind == "R_nan":
        R = np.full((2, 2), np.nan)
    elif kind == "zeta1_shape":
        zeta1 = zeta1[:3]
    elif kind == "zeta1_nan":
        zeta1[0] = np.nan
    elif kind == "T1":
        mu, Q = mu[:, :1], Q[:, :1]
    return mu, Q, R, zeta1, A, B


@pytest.mark.parametrize(
    "kind, error, match",
    [
        ("nan_mu", InputError, r"mu: NaN or inf at frame 1, step 4"),
        ("nan_Q", InputError, r"Q: NaN or inf at frame 0, step 2"),
        ("asym_Q", NotPositiveDefiniteError, r"Q: matrix at index \(1, 3\) is not symmetric"),
        ("indefinite_Q", NotPositiveDefiniteError, r"Q: matrix at index \(0, 5\) is not positive semi-definite"),
        ("shape_Q", InputError, r"Q: shape"),
        ("shape_mu", InputError, r"mu: state size 3"),
        ("R_not_pd", NotPositiveDefiniteError, r"R: control precision must be positive definite"),
        ("R_shape", InputError, r"R: expected"),
        ("R_nan", InputError, r"R: contains NaN"),
        ("zeta1_shape", InputError, r"zeta1: expected"),
        ("zeta1_nan", InputError, r"zeta1: state contains NaN"),
        ("T1", InputError, r"T = 1"),
    ],
)
@pytest.mark.parametrize("method, backend", [("batch", "numpy")] + [("recursive", b) for b in BACKENDS])
def test_bad_input_raises_a_clear_error(kind, error, match, method, backend):
    with pytest.raises(error, match=match):
        solve_lqt(*_bad(kind), method=method, backend=backend)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: only the numpy backend exists")
def test_compiled_and_numpy_backends_agree_to_rounding():
    mu, Q, R, zeta1, A, B = make_problem(D=3, P=3, T=150, seed=20)
    a = solve_lqt(mu, Q, R, zeta1, A, B, backend="numpy")
    b = solve_lqt(mu, Q, R, zeta1, A, B, backend="numba")
    for name in ("u", "zeta", "Sigma_u", "Sigma_zeta", "gains", "innovation_cov"):
        assert rel_err(getattr(b, name), getattr(a, name)) < 1e-11, name


def test_unknown_backend_is_rejected():
    with pytest.raises(InputError, match="backend"):
        solve_lqt(*make_problem(D=2, P=1, T=5), backend="cuda")


def test_unknown_method_is_rejected():
    with pytest.raises(InputError, match="method"):
        solve_lqt(*make_problem(D=2, P=1, T=5), method="qr")


def test_errors_are_value_errors():
    with pytest.raises(ValueError):
        solve_lqt(*_bad("indefinite_Q"))


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")
@pytest.mark.parametrize("D", [1, 3, 12])
def test_double_integrator_kernels_equal_the_general_ones(D):
    # The structured kernels (used when (A, B) is exactly double_integrator(D, dt)) and the general
    # numba kernels (given the same system written as a general one) agree to rounding.
    from teleassist.control.lqt import _nb_backward, _nb_backward_di, _nb_forward, _nb_forward_di

    rng = np.random.default_rng(D)
    d, T, dt = 2 * D, 40, 0.01
    A, B = double_integrator(D, dt)
    V = np.linalg.qr(rng.normal(size=(T, d, d)))[0]
    Qs = V @ (rng.uniform(1.0, 100.0, size=(T, d))[..., None] * np.swapaxes(V, -1, -2))
    Qs = 0.5 * (Qs + np.swapaxes(Qs, -1, -2))
    q = rng.normal(size=(T, d))
    R = np.broadcast_to(1e-3 * np.eye(D), (T - 1, D, D)).copy()
    X1, H1, f1 = _nb_backward(A, B, Qs, q, R)
    X2, H2, f2 = _nb_backward_di(B[0, 0], dt, Qs, q, R)
    assert f1 == f2 == -1
    assert rel_err(X2, X1) < 1e-10 and rel_err(H2, H1) < 1e-10
    zeta1 = rng.normal(size=d)
    for a, b in zip(_nb_forward_di(B[0, 0], dt, X1, H1, zeta1), _nb_forward(A, B, X1, H1, zeta1)):
        assert rel_err(a, b) < 1e-10
