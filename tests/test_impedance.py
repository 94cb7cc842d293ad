"""Stiffness from the LQT gains: minimal intervention, clamp, consistent damping."""

import numpy as np
import pytest
import scipy.linalg as sla

from teleassist.control.impedance import (
    clamp_stiffness,
    damping_from_stiffness,
    impedance_from_gains,
    infinite_horizon_stiffness,
    split_hands,
)
from teleassist.errors import InputError


def _rotation(rng):
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return Q * np.sign(np.linalg.det(Q))


def _dare_gain(Sigma, r, dt=0.01, qv=1e-6):
    """Infinite-horizon LQR gain of the discrete double integrator, computed independently by scipy."""
    D = Sigma.shape[0]
    A = np.block([[np.eye(D), dt * np.eye(D)], [np.zeros((D, D)), np.eye(D)]])
    B = np.vstack([0.5 * dt**2 * np.eye(D), dt * np.eye(D)])
    Q = sla.block_diag(np.linalg.inv(Sigma), qv * np.eye(D))
    R = r * np.eye(D)
    P = sla.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), dt


def test_stiffness_eigenvectors_align_with_covariance_and_order_reverses():
    rng = np.random.default_rng(0)
    V = _rotation(rng)
    variances = np.array([1e-4, 4e-3, 9e-2])  # m²: precise, medium, loose
    Sigma = (V * variances) @ V.T
    gain, _ = _dare_gain(Sigma, r=1e-3)
    imp = impedance_from_gains(gain, k_min=1e-3, k_max=1e6)
    w, U = np.linalg.eigh(imp.stiffness)
    # largest stiffness along the smallest variance, and so on: |cos| between matched axes ~ 1
    for i in range(3):
        assert abs(U[:, 2 - i] @ V[:, i]) > 1 - 1e-3
    assert w[0] < w[1] < w[2]


def test_dare_gain_matches_closed_form_limit():
    # per-step Q = Σ⁻¹ and R = r I: the ratio Q/R is that of the continuous problem, so for
    # ω dt << 1 the discrete gain tends to K^P = (Σ⁻¹ / r)^½ (here ω dt ≈ 0.02)
    Sigma = np.diag([1e-2, 4e-2, 1e-1])
    r = 1e-3
    gain, _ = _dare_gain(Sigma, r=r, dt=1e-3)
    expected = infinite_horizon_stiffness(Sigma, r)
    np.testing.assert_allclose(gain[:, :3], expected, rtol=0.05)
    # and K^V ≈ (2 K^P)^½
    np.testing.assert_allclose(gain[:, 3:], damping_from_stiffness(expected), rtol=0.05)


def test_clamp_holds_and_keeps_eigenvectors():
    rng = np.random.default_rng(1)
    V = _rotation(rng)
    K_P = (V * np.array([0.01, 50.0, 1e5])) @ V.T
    K, raw = clamp_stiffness(K_P, 1.0, 400.0)
    w, U = np.linalg.eigh(K)
    np.testing.assert_allclose(w, [1.0, 50.0, 400.0], rtol=1e-10)
    np.testing.assert_allclose(np.sort(raw), [0.01, 50.0, 1e5], rtol=1e-10, atol=1e-9)
    for i in range(3):
        assert abs(U[:, i] @ V[:, i]) > 1 - 1e-10


def test_damping_is_consistent_with_clamped_stiffness():
    K = np.diag([1.0, 100.0, 400.0])
    D = damping_from_stiffness(K, ratio=1.0)
    np.testing.assert_allclose(D, np.diag([2.0, 20.0, 40.0]), rtol=1e-12)
    imp = impedance_from_gains(np.hstack([np.diag([1e4, 1.0, 0.0]), np.zeros((3, 3))]), 2.0, 900.0)
    np.testing.assert_allclose(np.linalg.eigvalsh(imp.damping), np.sqrt(2 * np.array([2.0, 2.0, 900.0])), rtol=1e-12)


def test_coupled_bimanual_stiffness_keeps_cross_terms():
    # a 6-D (two hands) stiffness with coordination between the hands keeps its off-diagonal blocks
    rng = np.random.default_rng(2)
    Q6, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    K_P = (Q6 * np.linspace(10, 300, 6)) @ Q6.T
    imp = impedance_from_gains(np.hstack([K_P, np.zeros((6, 6))]), 1.0, 1000.0)
    np.testing.assert_allclose(imp.stiffness, K_P, rtol=1e-9, atol=1e-9)
    assert np.abs(imp.stiffness[:3, 3:]).max() > 1.0
    assert split_hands(imp.stiffness, 2).shape == (2, 3, 3)


@pytest.mark.parametrize(
    "gain, lo, hi",
    [
        (np.full((3, 6), np.nan), 1.0, 10.0),
        (np.zeros((3, 5)), 1.0, 10.0),
        (np.zeros((3, 6)), 10.0, 1.0),
        (np.zeros((3, 6)), -1.0, 10.0),
    ],
)
def test_bad_input_is_rejected(gain, lo, hi):
    with pytest.raises(InputError):
        impedance_from_gains(gain, lo, hi)


def test_rate_limited_stiffness_bounds_the_change_per_call_in_every_direction():
    from teleassist.control.impedance import rate_limited_stiffness

    rng = np.random.default_rng(0)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        K0 = A @ A.T + 50.0 * np.eye(3)
        B = rng.normal(size=(3, 3))
        K1 = 20.0 * (B @ B.T) + 10.0 * np.eye(3)
        K = rate_limited_stiffness(K0, K1, 0.05)
        # relative change ≤ 5 % in the spectral norm (and in every direction of K0's metric)
        assert np.linalg.norm(K - K0, 2) <= 0.05 * np.linalg.norm(K0, 2) * (1 + 1e-9)
        L = np.linalg.cholesky(K0)
        w = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, K).T))
        assert w.min() >= 1 / 1.05 - 1e-9 and w.max() <= 1.05 + 1e-9
    # a target within the bound is reached exactly
    K0 = np.diag([100.0, 200.0, 300.0])
    assert rate_limited_stiffness(K0, 1.01 * K0, 0.05) is not K0
    np.testing.assert_allclose(rate_limited_stiffness(K0, 1.01 * K0, 0.05), 1.01 * K0, rtol=1e-12)


def test_the_rate_limits_compiled_within_test_decides_as_the_exact_one_at_and_near_the_bound(monkeypatch):
    """The compiled test (two Cholesky factorisations, margin 1e-7) returns K_target only where the
    exact test (Cholesky, inverse, eigh) does; at and within round-off of the bound it defers to
    the exact one: every output equals the exact-only function's, bit for bit."""
    from teleassist.control import impedance as imp

    if imp._within_rate is None:
        pytest.skip("numba not available: the exact test only")
    rng = np.random.default_rng(3)
    r = 0.05
    lo, hi = 1 / (1 + r), 1 + r
    cases, fast_within = [], 0
    for n in (3, 6):
        for _ in range(40):
            A = rng.normal(size=(n, n))
            K0 = A @ A.T + 50.0 * np.eye(n)
            L = np.linalg.cholesky(K0)
            V = np.linalg.qr(rng.normal(size=(n, n)))[0]
            for edge in (lo, hi):
                for rel in (-1e-3, -1e-7, -1e-9, -1e-14, 0.0, 1e-14, 1e-9, 1e-7, 1e-3):
                    w = rng.uniform(lo * (1 + 1e-3), hi * (1 - 1e-3), n)
                    w[0] = edge * (1 + rel)
                    LV = L @ V
                    cases.append((K0, (LV * w) @ LV.T))
    for K0, K1 in cases:
        got = imp.rate_limited_stiffness(K0, K1, r)
        fast_within += got is K1 and bool(imp._within_rate(K0, K1, lo * (1 + imp._RATE_MARGIN), hi * (1 - imp._RATE_MARGIN)))
        with monkeypatch.context() as m:
            m.setattr(imp, "_within_rate", None)
            ref = imp.rate_limited_stiffness(K0, K1, r)
        assert (got is K1) == (ref is K1)
        assert np.array_equal(got, ref)
    assert fast_within >= len(cases) // 9  # it decides those clearly within (2 of the 18 offsets, and some of ±1e-7)
    # NaN, a shape mismatch, a non-SPD previous stiffness: not "within" (the exact test raises or decides)
    K0 = np.diag([100.0, 200.0, 300.0])
    assert not imp._within_rate(K0, np.full((3, 3), np.nan), lo, hi)
    assert not imp._within_rate(K0, np.eye(2), lo, hi)
    assert not imp._within_rate(-K0, -K0, lo, hi)
