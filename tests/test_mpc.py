"""Receding-horizon MPC over the multi-frame LQT: windows, end of task, reuse of work."""

import numpy as np
import pytest

from teleassist.control import MPC, double_integrator, solve_lqt
from teleassist.control.lqt import HAVE_NUMBA
from teleassist.errors import InputError

D, DT, R, HORIZON = 2, 0.05, 1e-2, 30


def task(N=80, P=2, seed=0):
    """Whole-task world targets (P, N, d) and SPD precisions (P, N, d, d), eigenvalues in [0.5, 20]."""
    rng = np.random.default_rng(seed)
    d = 2 * D
    mu = np.cumsum(rng.normal(scale=0.05, size=(P, N, d)), axis=1)
    V = np.linalg.qr(rng.normal(size=(P, N, d, d)))[0]
    Q = V @ (rng.uniform(0.5, 20.0, size=(P, N, d))[..., None] * np.swapaxes(V, -1, -2))
    return mu, 0.5 * (Q + np.swapaxes(Q, -1, -2))


def test_plan_equals_the_lqt_on_the_window_of_the_task():
    mu, Q = task()
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    mpc.set_targets(mu, Q)
    zeta = np.array([0.1, -0.2, 0.0, 0.3])
    plan = mpc.plan(zeta, t_index=17)
    A, B = double_integrator(D, DT)
    ref = solve_lqt(mu[:, 17:47], Q[:, 17:47], R, zeta, A, B)
    np.testing.assert_allclose(plan.u, ref.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plan.Sigma_u, ref.Sigma_u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plan.gains, ref.gains, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(plan.zeta[0], zeta)


def test_window_past_the_end_holds_the_last_target():
    mu, Q = task(N=40)
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    mpc.set_targets(mu, Q)
    idx = np.minimum(25 + np.arange(HORIZON), 39)
    np.testing.assert_array_equal(mpc.window(25, 40), idx)
    zeta = np.zeros(4)
    plan = mpc.plan(zeta, t_index=25)
    A, B = double_integrator(D, DT)
    ref = solve_lqt(mu[:, idx], Q[:, idx], R, zeta, A, B)
    assert plan.T == HORIZON
    np.testing.assert_allclose(plan.u, ref.u, rtol=0, atol=1e-12)


def test_shrinking_end_plans_only_the_remaining_steps():
    mu, Q = task(N=40)
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON, end="shrink")
    mpc.set_targets(mu, Q)
    assert mpc.plan(np.zeros(4), t_index=30).T == 10
    assert mpc.plan(np.zeros(4), t_index=39).T == 2  # at least one control, holding the last target


@pytest.mark.parametrize("backend", ["numpy"] + (["numba"] if HAVE_NUMBA else []))
def test_replanning_in_the_same_window_reuses_the_backward_pass_exactly(backend):
    mu, Q = task(N=40)
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON, backend=backend)
    mpc.set_targets(mu, Q)
    mpc.plan(np.zeros(4), t_index=39)
    second = mpc.plan(np.array([0.5, 0.0, -1.0, 0.2]), t_index=45)  # same (held) window
    assert mpc.stats["backward_reused"] == 1
    A, B = double_integrator(D, DT)
    ref = solve_lqt(mu[:, [39] * HORIZON], Q[:, [39] * HORIZON], R, np.array([0.5, 0.0, -1.0, 0.2]), A, B)
    np.testing.assert_allclose(second.u, ref.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(second.Sigma_zeta, ref.Sigma_zeta, rtol=0, atol=1e-12)


def test_full_covariance_replans_do_not_leave_stale_reused_work():
    mu, Q = task(N=60)
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    mpc.set_targets(mu, Q)
    mpc.plan(np.zeros(4), t_index=0)
    mpc.plan(np.zeros(4), t_index=20, full_covariance=True)
    plan = mpc.plan(np.zeros(4), t_index=20)
    A, B = double_integrator(D, DT)
    ref = solve_lqt(mu[:, 20:50], Q[:, 20:50], R, np.zeros(4), A, B)
    np.testing.assert_allclose(plan.u, ref.u, rtol=0, atol=1e-12)


def test_new_targets_invalidate_the_reused_work():
    mu, Q = task(N=40)
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    mpc.set_targets(mu, Q)
    first = mpc.plan(np.zeros(4), t_index=3)
    mpc.set_targets(mu + 1.0, Q)
    second = mpc.plan(np.zeros(4), t_index=3)
    assert mpc.stats["backward_reused"] == 0
    assert np.abs(second.u - first.u).max() > 1e-3


def test_target_provider_feeds_moving_frames():
    mu, Q = task(N=60)
    calls = []

    def provider(t_index, T):
        calls.append((t_index, T))
        idx = np.minimum(t_index + np.arange(T), 59)
        return mu[:, idx], Q[:, idx]

    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON, targets=provider)
    zeta = np.array([0.0, 0.1, 0.2, 0.0])
    plan = mpc.plan(zeta, t_index=12)
    assert calls == [(12, HORIZON)]
    A, B = double_integrator(D, DT)
    ref = solve_lqt(mu[:, 12:42], Q[:, 12:42], R, zeta, A, B)
    np.testing.assert_allclose(plan.u, ref.u, rtol=0, atol=1e-12)
    mpc.plan(zeta, t_index=12)  # same targets from the provider: backward pass kept
    assert mpc.stats["backward_reused"] == 1


def test_batch_mpc_gives_the_same_plan():
    mu, Q = task()
    rec = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    bat = MPC(D=D, dt=DT, R=R, horizon=HORIZON, method="batch")
    rec.set_targets(mu, Q)
    bat.set_targets(mu, Q)
    a, b = rec.plan(np.ones(4), 5), bat.plan(np.ones(4), 5)
    assert np.abs(a.u - b.u).max() <= 1e-8 * np.abs(b.u).max()


def test_closed_loop_with_replanning_reaches_the_final_target():
    """Static single-frame goal: replanning every 5 steps from the true state ends within 1 cm, 2 cm/s."""
    N, d = 120, 4
    goal = np.array([0.4, -0.3, 0.0, 0.0])
    mu = np.repeat(goal[None, None], N, axis=1)
    Q = np.repeat(np.diag([1e3, 1e3, 1.0, 1.0])[None, None], N, axis=1)
    Q[:, : N // 2] *= 1e-3  # loose at first, tight at the end
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    mpc.set_targets(mu, Q)
    A, B = double_integrator(D, DT)
    zeta = np.zeros(d)
    for t in range(N):
        if t % 5 == 0:
            mpc.plan(zeta, t)
        zeta = A @ zeta + B @ mpc.control(zeta, t)
    assert np.linalg.norm(zeta[:2] - goal[:2]) < 0.01
    assert np.linalg.norm(zeta[2:]) < 0.02


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(R=R, horizon=HORIZON), "A, B or as D and dt"),
        (dict(A=np.eye(4), R=R, horizon=HORIZON), "both A and B"),
        (dict(D=D, dt=DT, R=R, horizon=1), "horizon"),
        (dict(D=D, dt=DT, horizon=HORIZON), "R"),
        (dict(D=D, dt=DT, R=R, horizon=HORIZON, method="fast"), "method"),
        (dict(D=D, dt=DT, R=R, horizon=HORIZON, end="wrap"), "end"),
        (dict(D=D, dt=DT, R=-1.0, horizon=HORIZON), "R"),
    ],
)
def test_bad_configuration_is_rejected(kwargs, match):
    with pytest.raises(InputError, match=match):
        MPC(**kwargs)


def test_bad_plan_calls_are_rejected():
    mpc = MPC(D=D, dt=DT, R=R, horizon=HORIZON)
    with pytest.raises(InputError, match="no targets"):
        mpc.plan(np.zeros(4), 0)
    with pytest.raises(InputError, match="no plan yet"):
        mpc.control(np.zeros(4), 0)
    mpc.set_targets(*task())
    with pytest.raises(InputError, match="t_index"):
        mpc.plan(np.zeros(4), -1)
    with pytest.raises(InputError, match="zeta_now: expected the state"):
        mpc.plan(np.zeros(3), 0)
    with pytest.raises(InputError, match="NaN"):
        mpc.plan(np.array([0.0, np.nan, 0.0, 0.0]), 0)
