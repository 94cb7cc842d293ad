"""Specification of state sequences: time-based (pbdlib's convention) and the HSMM-style duration
model (order and durations learned from the demonstrations' segmentations, stretching, starting mid-phase)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy import stats

from teleassist.errors import InputError
from teleassist.learn import DurationModel, TimeModel, time_based
from teleassist.learn.sequence import segments


@dataclass
class FakeModel:
    """What the sequence models read from a fitted TPGMM (responsibilities, phases, lengths, dt)."""

    labels: list[np.ndarray]
    K: int
    dt: float = 0.01
    priors: np.ndarray = field(init=False)
    responsibilities: np.ndarray = field(init=False)
    phase: np.ndarray = field(init=False)
    lengths: list[int] = field(init=False)

    def __post_init__(self) -> None:
        lab = np.concatenate(self.labels)
        h = np.full((self.K, lab.size), 1e-6)
        h[lab, np.arange(lab.size)] = 1.0
        self.responsibilities = h / h.sum(axis=0)
        self.priors = self.responsibilities.mean(axis=1)
        self.phase = np.concatenate([np.linspace(0, 1, len(x)) for x in self.labels])
        self.lengths = [len(x) for x in self.labels]


def runs(*pairs):
    return np.concatenate([np.full(n, k) for k, n in pairs])


# component 2 comes first, then 0, then 1: the order must be learned, not assumed
DEMOS = [runs((2, 30), (0, 30), (1, 40)), runs((2, 50), (0, 70), (1, 80)), runs((2, 40), (0, 50), (1, 60))]


def test_duration_model_learns_order_from_the_data():
    assert DurationModel.fit(FakeModel(DEMOS, K=3)).order == (2, 0, 1)


def test_duration_model_learns_gaussian_durations_in_seconds():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    np.testing.assert_allclose(dm.duration_mean, [0.5, 0.6, 0.4], rtol=1e-12)
    np.testing.assert_allclose(dm.duration_std, np.std([[0.3, 0.4, 0.3], [0.7, 0.8, 0.5], [0.5, 0.6, 0.4]], axis=0, ddof=1), rtol=1e-12)


def test_duration_sequence_uses_mean_durations_in_order():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    s = dm.sequence(200)
    assert segments(s) == [(2, 0, 40), (0, 40, 50), (1, 90, 110)]  # last component fills the horizon


def test_duration_sequence_stretches_the_phases():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    s = dm.sequence(300, stretch=2.0)
    assert segments(s)[:2] == [(2, 0, 80), (0, 80, 100)]


def test_duration_sequence_can_stretch_one_phase():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    s = dm.sequence(300, stretch=[3.0, 1.0, 1.0])  # indexed by component: 0 lasts three times longer
    assert segments(s)[:2] == [(2, 0, 40), (0, 40, 150)]


def test_duration_sequence_starting_mid_task_skips_earlier_phases():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    s = dm.sequence(100, start=0, elapsed=0.0)
    assert segments(s)[0] == (0, 0, 50) and 2 not in s


def test_remaining_time_is_truncated_gaussian_mean_minus_elapsed():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    mu, sd = dm.duration_mean[0], dm.duration_std[0]
    for tau in (0.0, 0.5, 0.8, 1.5):
        ref = stats.truncnorm((tau - mu) / sd, np.inf, loc=mu, scale=sd).mean() - tau
        assert dm.remaining(0, tau) == pytest.approx(max(ref, dm.dt), rel=1e-6)


def test_remaining_time_never_ends_before_the_next_step():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    assert dm.remaining(0, elapsed=100.0) >= dm.dt
    s = dm.sequence(50, start=0, elapsed=100.0)
    assert s[0] == 0 and s[-1] == 1


def test_duration_sequence_rejects_unknown_start_and_bad_stretch():
    dm = DurationModel.fit(FakeModel([runs((0, 30), (1, 30))] * 2, K=3))  # component 2 never visited
    assert dm.order == (0, 1)
    with pytest.raises(InputError, match="start: component 2"):
        dm.sequence(10, start=2)
    with pytest.raises(InputError, match="stretch"):
        dm.sequence(10, stretch=0.0)


def test_time_based_sequence_follows_the_phase_of_the_responsibilities():
    model = FakeModel(DEMOS, K=3)
    tm = TimeModel.fit(model)
    assert np.argsort(tm.means).tolist() == [2, 0, 1]
    s = time_based(model, 100)
    assert [k for k, _, _ in segments(s)] == [2, 0, 1]
    # the switch from 2 to 0 happens at the phase where the two time Gaussians' weights cross
    first = segments(s)[0][2]
    assert 0.25 < first / 100 < 0.45  # component 2 covers phases 0..~0.33 in the demos


def test_time_based_sequence_over_part_of_the_movement():
    model = FakeModel(DEMOS, K=3)
    s = time_based(model, 50, phase_start=0.5, phase_end=1.0)
    assert s[0] == 0 and s[-1] == 1 and 2 not in s


def test_stretch_of_wrong_length_is_rejected():
    dm = DurationModel.fit(FakeModel(DEMOS, K=3))
    with pytest.raises(InputError, match="stretch: expected a positive factor or 3"):
        dm.sequence(10, stretch=[1.0, 2.0])
