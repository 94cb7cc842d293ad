"""The operator's command filter (OperatorReader's ``filter_hz``): two first-order low-pass stages
on the commanded positions and velocities, reset at each clutch press, so that a device's tremor and
per-tick noise do not step the teleoperation spring's force (issue 12, item 3: torque steps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleassist.assistant.operator_input import OperatorReader
from teleassist.errors import InputError
from teleassist.sim.operators import HandCommand, OperatorCommand

DT = 1e-3
K = 100.0 * np.eye(3)
Dm = 20.0 * np.eye(3)


def _cmd(p, engaged=True, mode="absolute"):
    return OperatorCommand.with_variance(0.0, {"right": HandCommand(np.asarray(p, float), np.zeros(3), None, None, mode)}, 1e-4, engaged)


def _targets(reader, positions, engaged=None, x=np.zeros(3)):
    zeta = np.concatenate([x, np.zeros(3)])
    out = []
    for k, p in enumerate(positions):
        e = True if engaged is None else engaged[k]
        out.append(reader.read(_cmd(p, e), zeta, K, Dm, 4.0).position)
    return out


def test_a_step_of_the_device_rises_as_a_critically_damped_second_order_filter():
    """After a 1 cm step the target follows y(t) = 1 − (1 + t/τ) e^(−t/τ), τ = 1/(2π f_c), within
    1 % of the step (the discretisation), and moves at most α = 1 − e^(−Δt/τ) of it per tick."""
    f_c = 8.0
    r = OperatorReader(["right"], DT, filter_hz=f_c)
    step = np.array([0.01, 0.0, 0.0])
    y = np.array(_targets(r, [np.zeros(3)] + [step] * 200))[:, 0] / 0.01
    assert y[0] == 0.0  # the press: the command itself
    tau = 1.0 / (2 * math.pi * f_c)
    t = DT * np.arange(1, 201)
    want = 1.0 - (1.0 + t / tau) * np.exp(-t / tau)
    assert np.max(np.abs(y[1:] - want)) <= 0.01
    alpha = 1.0 - math.exp(-DT / tau)
    assert np.max(np.diff(y)) <= alpha + 1e-12
    assert y[-1] == pytest.approx(1.0, abs=1e-3)  # 200 ms = 10 τ: arrived


def test_voluntary_motion_passes_and_tremor_and_per_tick_noise_do_not():
    """A 1 Hz motion keeps ≥ 98 % of its amplitude (1/(1 + (1/8)²) = 0.985); a 10 Hz tremor keeps
    ≤ 40 % (0.39); 1 cm of white noise per tick leaves per-tick steps of the target ≤ 1/50 of the
    raw command's (the spring's force steps with them: K_op = 1000 N/m makes 1 cm 10 N)."""
    rng = np.random.default_rng(0)
    t = DT * np.arange(4000)
    for f, lo, hi in ((1.0, 0.98, 1.0), (10.0, 0.3, 0.40)):
        r = OperatorReader(["right"], DT, filter_hz=8.0)
        raw = [np.array([0.01 * math.sin(2 * math.pi * f * tk), 0.0, 0.0]) for tk in t]
        y = np.array(_targets(r, raw))[2000:, 0]  # past the transient
        gain = (y.max() - y.min()) / 0.02
        assert lo <= gain <= hi, (f, gain)
    r = OperatorReader(["right"], DT, filter_hz=8.0)
    raw = [0.01 * rng.standard_normal(3) for _ in range(3000)]
    y = np.array(_targets(r, raw))[500:]
    raw_steps = np.linalg.norm(np.diff(np.array(raw)[500:], axis=0), axis=1)
    steps = np.linalg.norm(np.diff(y, axis=0), axis=1)
    assert np.std(steps) <= np.std(raw_steps) / 50 and steps.max() <= raw_steps.max() / 50


def test_a_clutch_press_starts_the_filter_at_the_command_and_zero_turns_it_off():
    """Released and pressed again 5 cm away (an absolute device): the first engaged tick commands
    the device's position itself (no filtered glide from the old one; the tick's bumpless transfer
    fades the command); filter_hz = 0 passes every command through unchanged."""
    r = OperatorReader(["right"], DT, filter_hz=8.0)
    a, b = np.array([0.3, 0.0, 0.0]), np.array([0.35, 0.0, 0.0])
    out = _targets(r, [a] * 50 + [a] * 5 + [b] * 3, engaged=[True] * 50 + [False] * 5 + [True] * 3)
    assert all(o is None for o in out[50:55])
    assert np.array_equal(out[55], b)
    r0 = OperatorReader(["right"], DT, filter_hz=0.0)
    raw = [np.array([0.01 * k, 0.0, 0.0]) for k in range(20)]
    assert all(np.array_equal(o, p) for o, p in zip(_targets(r0, raw), raw))


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_bad_filter_frequency_is_an_input_error(bad):
    with pytest.raises(InputError, match="filter_hz"):
        OperatorReader(["right"], DT, filter_hz=bad)


def test_the_commands_covariance_term_is_the_formulas_bytes_and_is_kept_only_while_its_inputs_are_the_same():
    # Σ_op = σ² I + K_op C K_opᵀ (C block-diagonal per hand), computed again only on a change of its inputs' bits
    from teleassist.assistant.operator_input import OperatorReader, _block_diag

    rng = np.random.default_rng(11)
    reader = OperatorReader(("left", "right"), 1e-3)
    eye = np.eye(6)
    for _ in range(100):
        K = rng.normal(size=(6, 6))
        covs = {h: (lambda A: A @ A.T)(rng.normal(size=(3, 3))) for h in ("left", "right") if rng.random() < 0.8}
        var = float(rng.uniform(1e-5, 1e-3))
        C = _block_diag(np.stack([np.asarray(covs[h], float) if h in covs else np.zeros((3, 3)) for h in ("left", "right")]))
        want = var * eye + K @ C @ K.T
        got = reader._command_covariance(covs, K, var, eye)
        assert got.tobytes() == want.tobytes()
        assert reader._command_covariance({h: c.copy() for h, c in covs.items()}, K.copy(), var, eye) is got  # same bytes: kept
        if covs:
            h = next(iter(covs))
            changed = dict(covs)
            changed[h] = covs[h].copy()
            changed[h][0, 0] = np.nextafter(changed[h][0, 0], np.inf)
            again = reader._command_covariance(changed, K, var, eye)
            assert again is not got
        assert reader._command_covariance(covs, K, np.nextafter(var, 1.0), eye) is not got
    bad = {"left": np.full((3, 3), np.nan)}
    np.testing.assert_array_equal(reader._command_covariance(bad, np.eye(6), 1e-4, eye), 1e-4 * eye)  # non-finite C: σ² I alone


def test_the_readers_drive_is_operator_accelerations_bytes_and_refuses_a_bad_hand_state_as_it_does():
    # the reader's u_op = K_op (p − x) + D_op (v − ẋ) checks the measured state once, not its four vectors
    from teleassist.assistant.operator_input import _drive
    from teleassist.control.sharing import operator_acceleration

    rng = np.random.default_rng(12)
    for D in (3, 6):
        for _ in range(300):
            p, v, zeta = rng.normal(size=D), rng.normal(size=D), rng.normal(size=2 * D)
            K, Dm = rng.normal(size=(D, D)), rng.normal(size=(D, D))
            want = operator_acceleration(p, v, zeta[:D], zeta[D:], K, Dm)
            assert _drive(p, v, zeta, K, Dm).tobytes() == want.tobytes()
        assert _drive(p, v, zeta, 100.0, 20.0).tobytes() == operator_acceleration(p, v, zeta[:D], zeta[D:], 100.0, 20.0).tobytes()
        for k, name in ((0, "hand position"), (D, "hand velocity")):
            bad = zeta.copy()
            bad[k] = np.nan
            with pytest.raises(InputError, match=name):
                _drive(p, v, bad, K, Dm)
