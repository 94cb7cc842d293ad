"""TP-GMM on pbdlib's real demonstrations (DataWithDeriv01.mat: 4 reaches from frame 0 to frame 1,
state [x; dx], dt = 0.01 s, K = 3, kbins, 1e-8 I regularization -- pbdlib's demo_TPMPC01 setting).
The demos start at frame 0's origin and end at frame 1's origin; the model must say so.
Skips when the shared data is absent."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import pbdlib_file
from teleassist.gauss import Gaussian
from teleassist.learn import TPGMM, DurationModel, load_pbdlib, time_based
from teleassist.learn.sequence import segments


@pytest.fixture(scope="module")
def demos():
    return load_pbdlib(pbdlib_file("DataWithDeriv01.mat"))


@pytest.fixture(scope="module")
def model(demos):
    return TPGMM(3, init="kbins", reg=1e-8, tol=1e-5, min_iter=5, max_iter=100).fit(demos)


def maha(g: Gaussian, x: np.ndarray) -> float:
    return float(np.sqrt((x - g.mean) @ g.precision @ (x - g.mean)))


def test_em_converges_with_non_decreasing_log_likelihood(model):
    ll = model.log_likelihood
    assert model.converged and 5 <= model.n_iter < 100  # measured: 11 iterations
    assert np.all(np.diff(ll) >= -1e-12 * np.abs(ll[1:]))
    assert ll[-1] == pytest.approx(-7.2993, abs=0.01)  # measured mean log-likelihood per sample


def test_start_is_precise_in_frame_0_and_end_in_frame_1(model):
    # log-determinant of the position covariance: measured -9.6 (frame 0) vs 1.2 (frame 1) for the
    # first component, -0.35 (frame 0) vs -8.2 (frame 1) for the last one; require 5 nats of contrast.
    logdet = np.array([[np.linalg.slogdet(model.covariances[j, k][:2, :2])[1] for k in range(3)] for j in range(2)])
    assert logdet[1, 0] - logdet[0, 0] > 5.0
    assert logdet[0, 2] - logdet[1, 2] > 5.0


def test_first_component_holds_the_starts_in_frame_0(model, demos):
    g = Gaussian(model.means[0, 0], model.covariances[0, 0])
    d = [maha(g, demo.frame_states(0)[0]) for demo in demos]
    assert max(d) < 3.5  # measured 1.7..2.8 (4-D state: chi-4 quantiles)
    np.testing.assert_allclose(model.means[0, 0, :1], 0.0, atol=0.05)  # x at frame 0's origin (measured -0.028)


def test_last_component_holds_the_ends_in_frame_1(model, demos):
    g = Gaussian(model.means[1, 2], model.covariances[1, 2])
    d = [maha(g, demo.frame_states(1)[-1]) for demo in demos]
    assert max(d) < 3.0  # measured 2.17..2.33
    ends = np.array([demo.frame_states(1)[-1, :2] for demo in demos])
    assert abs(model.means[1, 2, 0] - ends[:, 0].mean()) < 0.05  # measured 0.011


def test_time_based_sequence_is_left_to_right(model):
    s = time_based(model, 200)
    assert [k for k, _, _ in segments(s)] == [0, 1, 2]
    assert [n for _, _, n in segments(s)] == pytest.approx([70, 66, 64], abs=5)  # measured 70/66/64


def test_duration_model_covers_the_demonstrated_duration(model):
    dm = DurationModel.fit(model)
    assert dm.order == (0, 1, 2)
    assert dm.duration_mean.sum() == pytest.approx(2.0, abs=1e-9)  # every 0.01 s sample of 2 s demos
    np.testing.assert_allclose(dm.duration_mean, [0.7125, 0.625, 0.6625], atol=0.05)


def test_kmeans_initialization_also_fits(demos):
    m = TPGMM(3, init="kmeans", rng=np.random.default_rng(0)).fit(demos)
    ll = m.log_likelihood
    assert np.all(np.diff(ll) >= -1e-12 * np.abs(ll[1:]))
    assert np.isfinite(ll[-1])


def test_reach_target_demos_of_different_lengths_fit():
    demos = load_pbdlib(pbdlib_file("reach_target.npz"))
    m = TPGMM(4).fit(demos)
    ll = m.log_likelihood
    assert np.all(np.diff(ll) >= -1e-12 * np.abs(ll[1:]))
    assert [k for k, _, _ in segments(time_based(m, 100))] == [0, 1, 2, 3]
