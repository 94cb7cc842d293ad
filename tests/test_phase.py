"""The phase's time-localisation (assistant/phase.py): a constant offset across the nominal path
does not slow the phase, a lag along it does (issue 11: the valve's turn crept at min_rate with the
grasped hand on the rim ~1-3 cm off the frames' product, on time)."""

import numpy as np
import pytest

from teleassist.assistant.phase import Phase
from teleassist.frames import Frame


def _phase_at(valve, valve_model, phase):
    p = Phase(valve_model, phase)
    poses = valve.sample_scene(np.random.default_rng(0)).frames
    p.set_frames([Frame.from_pose(poses[n], layout=valve_model.layout, name=n) for n in valve_model.frame_names])
    return p


def _across(p, phase, offset):
    """A point ``offset`` [m] off the nominal path at ``phase``, perpendicular to it."""
    T = p.model.duration
    mu = p.path(np.array([phase - 0.05 / T, phase, phase + 0.05 / T]))
    tangent = mu[2] - mu[0]
    tangent /= np.linalg.norm(tangent)
    n = np.cross(tangent, [0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    return mu[1] + offset * n, np.linalg.norm(mu[2] - mu[0]) / 0.1  # and the path's speed [m/s]


@pytest.mark.parametrize("phase", [0.5, 0.55, 0.6])  # during the turn
def test_an_offset_across_the_path_does_not_slow_the_phase(valve, valve_model, phase):
    p = _phase_at(valve, valve_model, phase)
    x, speed = _across(p, phase, 0.015)  # 1.5 cm (measured: ~1 cm in range, ≤ 1.2 cm out of it)
    assert speed > 0.02  # the path moves here (a turn, not a hold)
    for k in range(25):  # 0.5 s of replans (the rate moves at a bounded speed), the hand on time
        x, _ = _across(p, p.phase, 0.015)
        p.advance(0.02 * k, x)
    # the distance alone reads the offset as far from the demonstrations (the old rate: < 1) ...
    assert p.progress_sigma > valve_model.progress_tolerance[0]
    # ... and not behind along it (on the curved path an offset may read as ahead): full speed
    assert p.lag <= p.lag_tolerance[0]
    assert p.rate >= 1.0  # not slowed (up to max_rate)


def test_a_hand_behind_along_the_path_slows_the_phase(valve, valve_model):
    phase = 0.6
    p = _phase_at(valve, valve_model, phase)
    behind = phase - 0.8 / valve_model.duration  # where the plan was 0.8 s ago, on the path
    x, _ = _across(p, behind, 0.0)
    for k in range(50):
        p.advance(0.02 * k, x)
    assert p.lag == pytest.approx(0.8, abs=0.05 + 1.0 * valve_model.min_rate)  # the phase crept on for 1 s
    assert p.rate == pytest.approx(valve_model.min_rate)
    # and one pushed off the path by more than across_max is not let through by its lag
    x, _ = _across(p, phase, 0.06)
    for k in range(50, 100):
        p.advance(0.02 * k, x)
    assert p.rate < 1.0


def test_the_rate_moves_at_a_bounded_speed(valve, valve_model):
    # readings that flip between full speed and min_rate every replan move the rate by at most
    # rate_slew × dt (they flipped it 1.25 -> 0.44 within 80 ms: a 6 N·m torque step)
    p = _phase_at(valve, valve_model, 0.5)
    on, _ = _across(p, 0.5, 0.0)
    far = on + np.array([0.0, 0.0, 0.2])
    rates = []
    for k in range(100):
        p.advance(0.02 * k, on if k % 2 else far)
        rates.append(p.rate)
    assert np.max(np.abs(np.diff(rates))) <= p.rate_slew * 0.02 + 1e-12


def test_the_active_components_kept_between_ticks_are_those_of_the_current_phase(valve, valve_model):
    """Phase.active keeps the active set while φ and the model are the same objects' (the tick asks
    every tick, φ moves at each advance): after a move of φ, another model or replaced time arrays
    it is recomputed, equal to a fresh Phase's, bit for bit."""
    import dataclasses

    p = _phase_at(valve, valve_model, 0.2)
    x = p.components_in_world()[0][0] + 0.01

    def same(a, b):
        return all(np.array_equal(u, v) for u, v in zip(a, b, strict=True))

    first = p.active(x)
    assert same(p.active(x), first)
    for phase in (0.2, 0.55, 0.9):
        p.phase = phase
        fresh = _phase_at(valve, valve_model, phase)
        assert same(p.active(x), fresh.active(x))
    assert not same(p.active(x), first)  # the phase moved: other components
    other = dataclasses.replace(valve_model, time_mean=valve_model.time_mean + 0.3)  # another model
    p.model = other
    q = Phase(other, 0.9)
    q.set_frames(p.frames)
    assert same(p.active(x), q.active(x))
