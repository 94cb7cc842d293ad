"""Specification of teleassist.gauss: Appendix I's product and linear transform, marginals,
conditioning, log-density, sampling and input validation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

from teleassist.errors import InputError, NotPositiveDefiniteError
from teleassist.gauss import Gaussian, check_covariance, product


def random_spd(rng: np.random.Generator, d: int, scale: float = 1.0) -> np.ndarray:
    M = rng.standard_normal((d, d))
    return scale * (M @ M.T + 0.5 * np.eye(d))


def random_gaussian(rng: np.random.Generator, d: int) -> Gaussian:
    return Gaussian(rng.standard_normal(d), random_spd(rng, d))


def test_product_mean_is_minimizer_of_summed_quadratic_cost(rng):
    # Appendix I: mu minimizes sum_i (x - mu_i)^T Sigma_i^-1 (x - mu_i); checked with a generic optimizer.
    gs = [random_gaussian(rng, 4) for _ in range(3)]

    def cost(x):
        return sum((x - g.mean) @ np.linalg.solve(g.cov, x - g.mean) for g in gs)

    x_min = optimize.minimize(cost, np.zeros(4), method="BFGS", options={"gtol": 1e-12}).x
    np.testing.assert_allclose(product(*gs).mean, x_min, atol=1e-6)


def test_product_covariance_is_inverse_hessian_of_half_cost(rng):
    # The cost's Hessian is 2 sum_i Sigma_i^-1, so Sigma = (sum_i Sigma_i^-1)^-1 (dense reference).
    gs = [random_gaussian(rng, 3) for _ in range(4)]
    ref = np.linalg.inv(sum(np.linalg.inv(g.cov) for g in gs))
    np.testing.assert_allclose(product(*gs).cov, ref, rtol=1e-10, atol=1e-12)


def test_product_of_one_gaussian_is_itself(rng):
    g = random_gaussian(rng, 3)
    p = product(g)
    np.testing.assert_allclose(p.mean, g.mean, rtol=1e-12)
    np.testing.assert_allclose(p.cov, g.cov, rtol=1e-10)


def test_product_operator_and_sequence_agree(rng):
    g1, g2, g3 = (random_gaussian(rng, 2) for _ in range(3))
    np.testing.assert_allclose((g1 * g2 * g3).mean, product([g1, g2, g3]).mean, rtol=1e-10)


def test_transform_matches_appendix_formula(rng):
    g = random_gaussian(rng, 4)
    A = rng.standard_normal((3, 4))
    c = rng.standard_normal(3)
    h = g.transform(A, c)
    np.testing.assert_allclose(h.mean, A @ g.mean + c, rtol=1e-12)
    np.testing.assert_allclose(h.cov, A @ g.cov @ A.T, rtol=1e-10)


def test_transform_with_rank_deficient_A_is_rejected(rng):
    g = random_gaussian(rng, 3)
    A = np.array([[1.0, 0, 0], [2.0, 0, 0]])
    with pytest.raises(NotPositiveDefiniteError, match="A Sigma A"):
        g.transform(A)


def test_marginal_selects_mean_and_covariance_blocks(rng):
    g = random_gaussian(rng, 5)
    m = g.marginal([3, 1])
    np.testing.assert_array_equal(m.mean, g.mean[[3, 1]])
    np.testing.assert_array_equal(m.cov, g.cov[np.ix_([3, 1], [3, 1])])


def test_condition_matches_schur_complement_formula(rng):
    # Independent formula: conditioning through the precision matrix (Lambda_oo^-1, mu_o - Lambda_oo^-1 Lambda_oi (x - mu_i)).
    g = random_gaussian(rng, 5)
    i, o = [0, 3], [1, 2, 4]
    x_in = rng.standard_normal(2)
    Lam = np.linalg.inv(g.cov)
    cov_ref = np.linalg.inv(Lam[np.ix_(o, o)])
    mean_ref = g.mean[o] - cov_ref @ Lam[np.ix_(o, i)] @ (x_in - g.mean[i])
    c = g.condition(i, x_in)
    np.testing.assert_allclose(c.mean, mean_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c.cov, cov_ref, rtol=1e-9, atol=1e-12)


def test_logpdf_matches_scipy_for_one_and_many_points(rng):
    g = random_gaussian(rng, 3)
    X = rng.standard_normal((7, 3))
    ref = stats.multivariate_normal(g.mean, g.cov).logpdf(X)
    np.testing.assert_allclose(g.logpdf(X), ref, rtol=1e-12)
    assert g.logpdf(X[0]) == pytest.approx(ref[0], rel=1e-12)


def test_from_precision_inverts_the_precision(rng):
    P = random_spd(rng, 4)
    g = Gaussian.from_precision(np.ones(4), P)
    np.testing.assert_allclose(g.cov @ P, np.eye(4), atol=1e-10)
    np.testing.assert_allclose(g.precision, P, rtol=1e-12)


def test_sample_statistics_of_20000_draws(rng):
    # Sample mean: standard error sqrt(diag(Sigma)/n); we allow 4.5 standard errors per coordinate.
    # Sample covariance entries: standard error sqrt((S_ij^2 + S_ii S_jj)/n); 4.5 standard errors.
    g = Gaussian(np.array([1.0, -2.0, 0.5]), random_spd(rng, 3))
    n = 20_000
    X = g.sample(n, np.random.default_rng(7))
    assert X.shape == (n, 3)
    se_mean = np.sqrt(np.diag(g.cov) / n)
    assert np.all(np.abs(X.mean(axis=0) - g.mean) < 4.5 * se_mean)
    S = g.cov
    se_cov = np.sqrt((S**2 + np.outer(np.diag(S), np.diag(S))) / n)
    assert np.all(np.abs(np.cov(X.T) - S) < 4.5 * se_cov)


def test_sample_is_reproducible_from_the_generator(rng):
    g = random_gaussian(rng, 2)
    np.testing.assert_array_equal(g.sample(5, np.random.default_rng(3)), g.sample(5, np.random.default_rng(3)))


def test_sample_needs_a_generator(rng):
    with pytest.raises(InputError, match="rng"):
        random_gaussian(rng, 2).sample(3, 42)


def test_non_positive_definite_covariance_is_rejected_by_name():
    with pytest.raises(NotPositiveDefiniteError, match="cov: not positive definite.*-1"):
        Gaussian(np.zeros(2), np.diag([1.0, -1.0]))


def test_asymmetric_covariance_is_rejected():
    with pytest.raises(NotPositiveDefiniteError, match="not symmetric"):
        Gaussian(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]))


def test_round_off_asymmetry_is_tolerated_and_symmetrized():
    S = np.array([[2.0, 0.3], [0.3 + 1e-13, 1.0]])
    out = check_covariance(S, "S")
    np.testing.assert_array_equal(out, out.T)


def test_mismatched_shapes_are_rejected():
    with pytest.raises(InputError, match="cov: expected shape \\(3, 3\\)"):
        Gaussian(np.zeros(3), np.eye(2))


def test_nan_mean_is_rejected():
    with pytest.raises(InputError, match="mean: contains NaN"):
        Gaussian(np.array([0.0, np.nan]), np.eye(2))


def test_product_of_different_dimensions_is_rejected(rng):
    with pytest.raises(InputError, match="argument 1 has dimension 3"):
        product(random_gaussian(rng, 2), random_gaussian(rng, 3))


def test_gaussian_keeps_its_own_copy_of_the_mean():
    mu = np.zeros(2)
    g = Gaussian(mu, np.eye(2))
    mu[0] = 5.0
    assert g.mean[0] == 0.0
