"""The disagreement test and the bounded yield (teleassist.assistant.intent)."""

import numpy as np

from teleassist.assistant.intent import Disagreement, YieldSettings


def _run(z2_of_t, seconds=3.0, dt=1e-3):
    d = Disagreement(3, dt)
    Sigma = 0.01 * np.eye(3)
    fired_at, lams = None, []
    for k in range(int(seconds / dt)):
        t = k * dt
        S = d.update(np.zeros(3), Sigma, np.array([1.0, 0.0, 0.0]), z2_of_t(t))
        lams.append(d.lam)
        if d.fired and fired_at is None:
            fired_at = t
    return d, fired_at, np.array(lams), S


def test_a_slip_shorter_than_the_bound_never_fires_however_large():
    s = YieldSettings()
    shortest = s.threshold / (s.clip - s.drift)  # 0.3 s
    d, fired_at, lams, _ = _run(lambda t: 1e6 if t < 0.95 * shortest else 1.0)
    assert fired_at is None and lams.max() == 0.0


def test_noise_at_the_agreement_level_never_fires():
    rng = np.random.default_rng(0)
    # z² of a 3-D standard normal / 3: mean 1, occasional large draws
    d, fired_at, _, _ = _run(lambda t: float(np.sum(rng.normal(size=3) ** 2) / 3), seconds=20.0)
    assert fired_at is None


def test_a_persistent_push_fires_and_widens_the_covariance_along_it_at_a_bounded_rate():
    s = YieldSettings()
    d, fired_at, lams, S = _run(lambda t: 0.0 if t < 0.5 else 10.0, seconds=3.0)
    # fires after h / (z² − κ) = 3 / 8 s of the push (± a tick)
    assert abs(fired_at - (0.5 + s.threshold / (10.0 - s.drift))) < 2e-3
    assert np.max(np.diff(lams)) <= s.lambda_rate * 1e-3 * (1 + 1e-12)
    assert lams[-1] == s.lambda_max
    # widened along the push direction (x) only
    np.testing.assert_allclose(S, 0.01 * np.eye(3) + s.lambda_max * np.diag([1.0, 0.0, 0.0]), atol=1e-9)
