"""Reproduction of pbdlib's demonstrations by TP-GMM + multi-frame LQT (pbdlib's demo_TPMPC01 setting).

DataWithDeriv01.mat: 4 demos, state [x; dx], dt = 0.01 s, T = 200; TP-GMM with K = 3, kbins, 1e-8 I
regularization; time-based state sequence; LQT with R = 1e-3 I from the demo's own start state and
frames. "Baseline" for demo n is the frame-blind prediction: the mean trajectory of the other demos.

Measured (fit on all 4 / leave-one-out), per demo 0..3:
  RMS position error / baseline RMS error:   0.33 0.34 0.37 0.15  /  0.62 0.49 0.48 0.33
  end-point error [file units]:              0.084 0.069 0.063 0.025  /  0.195 0.081 0.088 0.247
  baseline end-point error:                  0.63 0.43 0.25 0.82
The assertions below hold these with margins. Skips when the data or the LQT is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import pbdlib_file
from teleassist.learn import TPGMM, load_pbdlib, load_task_params, time_based

try:
    from teleassist.control import double_integrator, solve_lqt
except ImportError:
    try:
        from teleassist.control.lifted import double_integrator
        from teleassist.control.lqt import solve_lqt
    except ImportError as err:  # the control room is written in parallel
        pytest.skip(f"teleassist.control.solve_lqt is not available yet ({err})", allow_module_level=True)

T, DT, R = 200, 0.01, 1e-3


@pytest.fixture(scope="module")
def demos():
    return load_pbdlib(pbdlib_file("DataWithDeriv01.mat"))


def fit(demos):
    return TPGMM(3, init="kbins", reg=1e-8, tol=1e-5, min_iter=5, max_iter=100).fit(demos)


def reproduce(model, frames, zeta1):
    A, B = double_integrator(2, DT)
    mu, Q = model.targets(frames, time_based(model, T))
    return solve_lqt(mu, Q, R, zeta1, A, B, method="recursive").zeta


def errors(demos, n, zeta):
    x = demos[n].positions
    others = np.mean([d.positions for i, d in enumerate(demos) if i != n], axis=0)
    rms = np.sqrt(np.mean(np.sum((zeta[:, :2] - x) ** 2, axis=1)))
    base = np.sqrt(np.mean(np.sum((others - x) ** 2, axis=1)))
    return rms / base, np.linalg.norm(zeta[-1, :2] - x[-1]), np.linalg.norm(others[-1] - x[-1])


@pytest.fixture(scope="module")
def reproductions(demos):
    model = fit(demos)
    return [errors(demos, n, reproduce(model, d.frames, d.states[0])) for n, d in enumerate(demos)]


@pytest.fixture(scope="module")
def held_out(demos):
    out = []
    for n, d in enumerate(demos):
        model = fit([e for i, e in enumerate(demos) if i != n])
        out.append(errors(demos, n, reproduce(model, d.frames, d.states[0])))
    return out


def test_reproduction_follows_each_demo_far_better_than_frame_blind_baseline(reproductions):
    ratio = np.array([r for r, _, _ in reproductions])
    assert np.all(ratio < 0.5)  # measured at most 0.37


def test_reproduction_ends_near_each_demos_end(reproductions):
    end = np.array([e for _, e, _ in reproductions])
    base = np.array([b for _, _, b in reproductions])
    assert np.all(end < 0.12)  # file units (the demos span about 2); measured at most 0.084
    assert np.all(end < 0.35 * base)  # measured at most 0.26 x the baseline's end error


def test_leave_one_out_reproduction_generalizes_to_held_out_frames(held_out):
    ratio = np.array([r for r, _, _ in held_out])
    assert np.all(ratio < 0.75)  # measured at most 0.62


def test_leave_one_out_reproduction_ends_near_the_held_out_demos_end(held_out):
    end = np.array([e for _, e, _ in held_out])
    base = np.array([b for _, _, b in held_out])
    assert np.all(end < 0.32)  # measured at most 0.247
    assert np.all(end < 0.6 * base)  # measured at most 0.36 x the baseline's end error


def test_new_situations_end_at_the_goal_frame(demos):
    # taskParams: new frame pairs without demos; start at frame 0's origin at rest (as the demos do).
    model = fit(demos)
    for frames in load_task_params(pbdlib_file("taskParams.mat")):
        zeta = reproduce(model, frames, np.r_[frames[0].b[:2], 0.0, 0.0])
        travel = np.linalg.norm(frames[1].b[:2] - frames[0].b[:2])
        # measured: end 0.02..0.35 from the goal frame's origin over travels of 1.5..2.2
        assert np.linalg.norm(zeta[-1, :2] - frames[1].b[:2]) < 0.25 * travel
