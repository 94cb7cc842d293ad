"""Fusion of operator and model commands as a product of Gaussians; modes; dropout and recovery."""

import numpy as np
import pytest

from teleassist.control.sharing import AuthorityArbiter, fuse, operator_acceleration
from teleassist.errors import InputError, NotPositiveDefiniteError
from teleassist.gauss import Gaussian, product


u_model = np.array([1.0, -2.0, 0.5])
u_op = np.array([-3.0, 1.0, 2.0])


def test_very_confident_model_gives_the_model_command():
    f = fuse(u_model, 1e-9, u_op, 1e3)
    np.testing.assert_allclose(f.u, u_model, atol=1e-9)
    assert f.authority_level < 1e-9


def test_very_confident_operator_gives_the_operator_command():
    f = fuse(u_model, 1e3, u_op, 1e-9)
    np.testing.assert_allclose(f.u, u_op, atol=1e-9)
    assert f.authority_level > 1 - 1e-9


def test_in_between_it_is_the_product_of_gaussians():
    rng = np.random.default_rng(3)
    L1, L2 = rng.standard_normal((2, 3, 3))
    S_m = L1 @ L1.T + 0.1 * np.eye(3)
    S_o = L2 @ L2.T + 0.1 * np.eye(3)
    f = fuse(u_model, S_m, u_op, S_o)
    expected = product(Gaussian(u_model, S_m), Gaussian(u_op, S_o))
    np.testing.assert_allclose(f.u, expected.mean, rtol=1e-10, atol=1e-12)


def test_authority_is_per_direction():
    # model sure along x, unsure along y: the operator wins along y only
    f = fuse(u_model, np.diag([1e-6, 1e2, 1.0]), u_op, np.eye(3))
    assert abs(f.u[0] - u_model[0]) < 1e-5
    assert abs(f.u[1] - (u_model[1] + 100 / 101 * (u_op[1] - u_model[1]))) < 1e-9  # operator leads
    assert abs(f.u[1] - u_op[1]) < 0.031
    assert abs(f.u[2] - 0.5 * (u_model[2] + u_op[2])) < 1e-12


def test_modes():
    for mode, expected in (("teleop", u_op), ("autonomous", u_model)):
        arb = AuthorityArbiter(mode=mode, ramp_time=0.0)
        np.testing.assert_allclose(arb.command(u_model, 1.0, u_op, 1.0).u, expected)
    arb = AuthorityArbiter(mode="shared", ramp_time=0.0)
    np.testing.assert_allclose(arb.command(u_model, 1.0, u_op, 1.0).u, 0.5 * (u_model + u_op))


def test_dropout_goes_autonomous_and_recovery_is_smooth():
    dt, ramp = 1e-3, 0.3
    arb = AuthorityArbiter(mode="shared", control_dt=dt, ramp_time=ramp)
    S_m, S_o = 1.0, 0.25  # the operator is trusted 4x more than the model
    cmds, link = [], []
    for k in range(1500):
        up = not (400 <= k < 800)
        f = arb.command(u_model, S_m, u_op if up else None, S_o if up else None)
        cmds.append(f.u)
        link.append(up)
    cmds = np.array(cmds)
    # link down: exactly the model
    np.testing.assert_allclose(cmds[400:800], np.tile(u_model, (400, 1)))
    # the step change at the link's return is within the stated bound
    lam = 0.8 * np.eye(3)  # Σ_m (Σ_m + Σ_o)⁻¹
    bound = arb.max_jump(lam, u_op - u_model)
    jumps = np.linalg.norm(np.diff(cmds[790:1200], axis=0), axis=1)
    assert jumps.max() <= bound * (1 + 1e-9)
    assert bound < 0.02  # m/s² per tick for this gap of 4.6 m/s²
    # after the ramp the product is back exactly
    np.testing.assert_allclose(cmds[-1], u_model + 0.8 * (u_op - u_model), rtol=1e-12)


def test_operator_acceleration_is_a_pd_law():
    a = operator_acceleration([0.1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0.2, 0], 100.0, 20.0)
    np.testing.assert_allclose(a, [10.0, -4.0, 0.0])


def test_bad_inputs():
    with pytest.raises(InputError):
        fuse([np.nan, 0, 0], 1.0, u_op, 1.0)
    with pytest.raises(InputError):
        fuse(u_model, 1.0, [0, 0], 1.0)
    with pytest.raises(NotPositiveDefiniteError):
        fuse(u_model, -np.eye(3), u_op, -np.eye(3))
    with pytest.raises(NotPositiveDefiniteError):
        fuse(u_model, np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]), u_op, 1.0)
    with pytest.raises(InputError):
        AuthorityArbiter(mode="boss")


def test_covariance_symmetry_tolerance_is_allclose_rtol_1e8():
    """A covariance off symmetric by 1e-10 (relative) is accepted (and symmetrized); by 1e-6, refused."""
    S = np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
    near = S.copy()
    near[0, 1] += 1e-10
    f = fuse(u_model, near, u_op, 1.0)
    assert np.allclose(f.authority, fuse(u_model, S, u_op, 1.0).authority, atol=1e-9)
    far = S.copy()
    far[0, 1] += 1e-6
    with pytest.raises(NotPositiveDefiniteError, match="not symmetric"):
        fuse(u_model, far, u_op, 1.0)


def test_the_arbiters_command_with_its_kept_sigma_op_gives_fuses_bytes():
    # the arbiter keeps Σ_op's checked, symmetrised matrix while its bits are the same (teleassist._kept;
    # Σ̂_u, new every tick, is checked every tick): its command's numbers are fuse's, a changed Σ_op is
    # checked again, and a bad one is still refused
    rng = np.random.default_rng(9)
    D = 6
    arbiter = AuthorityArbiter("shared", control_dt=1e-3, ramp_time=0.0)
    So = (lambda A: A @ A.T + 1e-3 * np.eye(D))(rng.normal(size=(D, D)))
    for k in range(60):
        Sm = (lambda A: A @ A.T + 1e-3 * np.eye(D))(rng.normal(size=(D, D)))
        Sm[0, 1] *= 1 + 1e-12  # off symmetric by an ulp or so: symmetrised, as fuse does
        if k % 3 == 0:
            So = So.copy()
            So[1, 2] = So[2, 1] = So[1, 2] * (1 + 1e-12)
        u_m, u_o = rng.normal(size=D), rng.normal(size=D)
        got = arbiter.command(u_m, Sm, u_o, So.copy())
        want = fuse(u_m, Sm, u_o, So, got.weight)
        assert got.u.tobytes() == want.u.tobytes() and got.authority.tobytes() == want.authority.tobytes()
    kept = arbiter._sigma_op(np.asarray(So), D)
    assert arbiter._sigma_op(So.copy(), D) is kept  # same bytes: not checked again
    bad = So.copy()
    bad[0, 1] += 1.0  # not symmetric: refused, as always
    with pytest.raises(NotPositiveDefiniteError):
        arbiter.command(u_m, Sm, u_o, bad)
    with pytest.raises(NotPositiveDefiniteError):
        arbiter.command(u_m, Sm, u_o, bad)  # (a refused matrix is not kept)
