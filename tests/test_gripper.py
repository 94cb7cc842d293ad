"""The model gripper's integral pull towards a hold (assistant/gripper.py): it breaks a stiction
that the plan's spring cannot, and never pushes the hand past the hold (issue 11: valve_turn seed 3
was wound on to 111.6° for a 90° target by a pull that kept its value while the hand moved)."""

from types import SimpleNamespace

import numpy as np
import pytest

from teleassist.assistant.gripper import ModelGripper

SIGMA = 0.002  # [m] the hold component's std per axis (1 σ = "at the hold")


def _model():
    # one expected change (closed -> open, the release) at φ = 0.5; the hold after it at φ = 0.6
    m = SimpleNamespace(
        grip_wait=0.0, duration=10.0, time_mean=np.array([0.3, 0.6, 0.8]), n_components=3, grasp_speed=0.02,
    )
    m.grip_changes = lambda: (np.array([0.5]), np.array([False]))
    return m


def _hold(offset=0.0):
    means = np.zeros((3, 3))
    means[1] = [0.10, offset, 0.0]  # the hold [m]
    precisions = np.repeat(np.eye(3)[None] / SIGMA**2, 3, axis=0)
    return means, precisions


def _stiction_run(gripper, x0=0.07, offset=0.0, K=100.0, mass=1.0, f_static=6.0, f_kinetic=4.0, T=4.0, dt=1e-3, with_velocity=True, phase=0.6):
    """A hand (``mass`` [kg]) constrained to the x axis (the valve's rim, straightened) and held by
    a spring ``K`` [1/s²] (critically damped) at the hold, ``x0`` [m] short of it, against
    static/kinetic friction [N] that the spring alone cannot break (K (0.1 − x0) mass = 3 N < 6 N);
    the hold may lie ``offset`` [m] off the axis (a demonstrated hold the hand cannot be at exactly,
    as on a valve whose rim is not where the demonstrations' was). The pull ``e_I`` moves the
    spring's set-point. Returns the positions [m] and the pulls along x [m] over time."""
    means, precisions = _hold(offset)
    gripper.closed = True  # holding the valve: the release is awaited
    x, v = x0, 0.0
    xs, pulls = [], []
    D = 2.0 * np.sqrt(K)
    for i in range(int(T / dt)):
        xv = np.array([x, 0.0, 0.0])
        e_I, _ = gripper.pull(xv, phase, means, precisions, dt, abs(v), velocity=np.array([v, 0.0, 0.0]) if with_velocity else None)
        f = mass * (K * (means[1, 0] - x + e_I[0]) - D * v)
        if v == 0.0 and abs(f) <= f_static:
            a = 0.0
        else:
            a = (f - np.sign(v if v != 0.0 else f) * f_kinetic) / mass
        v_new = v + a * dt
        if v != 0.0 and np.sign(v_new) != np.sign(v):
            v_new = 0.0  # kinetic friction stops the hand, it does not reverse it
        v = v_new
        x += v * dt
        xs.append(x)
        pulls.append(e_I[0])
    return np.array(xs), np.array(pulls)


@pytest.mark.parametrize("offset", [0.0, 2.5 * SIGMA])
@pytest.mark.parametrize("f_kinetic", [1.0, 2.0])
def test_the_pull_breaks_the_stiction_and_never_pushes_past_the_hold(offset, f_kinetic):
    # kinetic friction well below the static one: a pull kept at its break-away value while the
    # hand moves carried it 17-20 mm past the hold here (the code before issue 11's fix)
    g = ModelGripper(_model())
    g.wait_timeout = 10.0
    xs, pulls = _stiction_run(g, offset=offset, f_kinetic=f_kinetic)
    hold = 0.10
    assert xs.max() <= hold + 0.005  # at most 5 mm (2.5 σ) past the hold
    assert abs(xs[-1] - hold) <= 3 * SIGMA  # ends at the hold within 3 σ (6 mm), not stuck 3 cm short
    assert pulls.max() > 0.03  # the spring alone could not: the pull did it


def test_the_pull_bleeds_off_while_the_hand_moves_and_is_dropped_past_the_hold():
    means, precisions = _hold()
    g = ModelGripper(_model())
    g.closed = True
    x = np.array([0.07, 0.0, 0.0])
    for _ in range(300):  # 0.3 s stuck: it winds up
        e_I, _ = g.pull(x, 0.6, means, precisions, 1e-3, 0.0)
    wound = float(np.linalg.norm(e_I))
    assert wound > 0.02
    for _ in range(300):  # 0.3 s moving at 5 cm/s (still short of the hold): it bleeds off (1/e over T_i)
        e_I, _ = g.pull(x, 0.6, means, precisions, 1e-3, 0.05)
    assert np.linalg.norm(e_I) <= wound * np.exp(-1.0) * 1.01
    for _ in range(300):  # winds up again, then the hand is past the hold: dropped at once
        g.pull(x, 0.6, means, precisions, 1e-3, 0.0)
    e_I, _ = g.pull(np.array([0.101, 0.0, 0.0]), 0.6, means, precisions, 1e-3, 0.05)
    assert np.all(e_I == 0.0)


@pytest.mark.parametrize("f_kinetic", [2.0, 4.0, 5.5])
def test_the_pull_brings_the_hand_to_the_hold_at_a_pace_not_a_creep(f_kinetic):
    # winding up while the hand is slower towards the hold than d / 0.5 s (not only while it is
    # still): here it arrives in 0.6-1.2 s; with "still" alone it crept there in 2.1-2.7 s
    g = ModelGripper(_model())
    g.wait_timeout = 10.0
    xs, _ = _stiction_run(g, f_kinetic=f_kinetic)
    arrived = np.flatnonzero(np.abs(xs - 0.10) <= 3 * SIGMA)
    assert arrived.size and arrived[0] * 1e-3 <= 1.5  # within 3 σ of the hold in ≤ 1.5 s
    assert xs.max() <= 0.10 + 0.005  # and still at most 5 mm past it


def test_a_hand_past_an_unreachable_hold_lets_the_gripper_change_without_the_timeout():
    # the hold lies 1 cm (5 σ) off the hand's axis: m² ≤ 1 is never reached; once the hand has
    # passed it along the axis the release is made (before: only after wait_timeout, 3 s)
    g = ModelGripper(_model())
    xs, _ = _stiction_run(g, offset=5 * SIGMA, f_kinetic=2.0, T=2.0)
    assert g.passed
    assert g.update(False, 0.0, m2_hold=30.0) is False  # opened: the awaited change is made
    assert g.waited < g.wait_timeout


def test_a_held_hand_stalled_before_the_limit_is_pulled_at_once_and_soon():
    # the phase 0.3 s of the nominal task short of the release's limit (0.6): a held hand stalled
    # there is pulled at once (before: only once the phase had reached the limit, 0.6 s later on
    # valve_turn seed 1), fast enough to arrive within 1 s (the set-point winds up at >= 0.17 m/s;
    # at e/T_i alone, 1.4 s to break the valve's stiction), and still no push past the hold
    g = ModelGripper(_model())
    xs, pulls = _stiction_run(g, phase=0.6 - 0.3 / 10.0, T=2.0)
    arrived = np.flatnonzero(np.abs(xs - 0.10) <= 3 * SIGMA)
    assert arrived.size and arrived[0] * 1e-3 <= 1.0
    assert xs.max() <= 0.10 + 0.005
    assert g.waited == 0.0  # not at the limit: the wait (and its timeout) has not begun
    # earlier in the turn (1 s of the nominal task short of the limit) a still hand is not pulled
    g = ModelGripper(_model())
    xs, pulls = _stiction_run(g, phase=0.6 - 1.0 / 10.0, T=0.5)
    assert np.all(pulls == 0.0) and xs.max() == pytest.approx(0.07)
