"""Double integrator and lifted transfer matrices (paper eq. (1), (3), Appendix II)."""

import numpy as np
import pytest

from teleassist.control import double_integrator, lifted
from teleassist.control.lifted import matrix_powers
from teleassist.errors import InputError


@pytest.mark.parametrize("D", [1, 2, 3, 6])
def test_double_integrator_is_pbdlib_taylor_discretization(D):
    dt = 0.01
    Ac = np.kron([[0.0, 1.0], [0.0, 0.0]], np.eye(D))
    Bc = np.kron([[0.0], [1.0]], np.eye(D))
    A, B = double_integrator(D, dt)
    np.testing.assert_allclose(A, np.eye(2 * D) + Ac * dt, rtol=0, atol=1e-15)
    np.testing.assert_allclose(B, Bc * dt + Ac @ Bc * dt**2 / 2, rtol=0, atol=1e-15)


def test_double_integrator_steps_position_and_velocity_with_constant_acceleration():
    A, B = double_integrator(3, 0.1)
    x, xd, u = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.0, -1.0]), np.array([2.0, 1.0, -4.0])
    nxt = A @ np.r_[x, xd] + B @ u
    np.testing.assert_allclose(nxt[:3], x + 0.1 * xd + 0.5 * 0.01 * u, atol=1e-14)
    np.testing.assert_allclose(nxt[3:], xd + 0.1 * u, atol=1e-14)


def test_matrix_powers_match_repeated_products():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4)) / 2
    P = matrix_powers(A, 11)
    for k in range(11):
        np.testing.assert_allclose(P[k], np.linalg.matrix_power(A, k), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("system", ["double_integrator", "random"])
def test_lifted_form_reproduces_the_rollout(system):
    rng = np.random.default_rng(1)
    T = 17
    if system == "double_integrator":
        A, B = double_integrator(2, 0.05)
    else:
        A, B = rng.normal(size=(5, 5)) / 2, rng.normal(size=(5, 3))
    d, D = B.shape
    S_zeta, S_u = lifted(A, B, T)
    assert S_zeta.shape == (T * d, d) and S_u.shape == (T * d, (T - 1) * D)
    zeta1, u = rng.normal(size=d), rng.normal(size=(T - 1, D))
    zeta = [zeta1]
    for t in range(T - 1):
        zeta.append(A @ zeta[-1] + B @ u[t])
    np.testing.assert_allclose(S_zeta @ zeta1 + S_u @ u.ravel(), np.concatenate(zeta), rtol=1e-12, atol=1e-12)


def test_lifted_input_matrix_is_causal_with_appendix_ii_blocks():
    A, B = double_integrator(2, 0.1)
    T, d, D = 6, 4, 2
    _, S_u = lifted(A, B, T)
    blocks = S_u.reshape(T, d, T - 1, D)
    for t in range(T):
        for s in range(T - 1):
            expected = np.linalg.matrix_power(A, t - 1 - s) @ B if t > s else np.zeros((d, D))
            np.testing.assert_allclose(blocks[t, :, s, :], expected, atol=1e-15)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: double_integrator(0, 0.1), "D"),
        (lambda: double_integrator(2, 0.0), "dt"),
        (lambda: double_integrator(2, float("nan")), "dt"),
        (lambda: lifted(np.eye(4), np.zeros((4, 2)), 1), "T"),
        (lambda: lifted(np.zeros((4, 3)), np.zeros((4, 2)), 5), "A"),
        (lambda: lifted(np.eye(4), np.zeros((3, 2)), 5), "B"),
        (lambda: lifted(np.full((4, 4), np.nan), np.zeros((4, 2)), 5), "NaN"),
    ],
)
def test_bad_system_input_is_rejected_with_its_name(call, match):
    with pytest.raises(InputError, match=match):
        call()
