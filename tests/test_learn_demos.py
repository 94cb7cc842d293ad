"""Specification of teleassist.learn.demos: Demonstration, derivatives, resampling, and the pbdlib
loaders (the files' own content is the reference; those tests skip when the shared data is absent)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io as sio

from conftest import pbdlib_file
from teleassist.errors import InputError
from teleassist.frames import Frame, StateLayout
from teleassist.learn import Demonstration, align, derivatives, load_pbdlib, load_task_params


def two_frames(rng):
    R = np.linalg.qr(rng.standard_normal((2, 2)))[0]
    L = StateLayout(1, 2)
    return [Frame.from_pose(np.eye(2), np.zeros(2), L, name="start"),
            Frame.from_pose(0.5 * R, np.array([1.0, 2.0]), L, name="goal")]


def test_forward_derivatives_follow_pbdlib_convention():
    t = np.arange(5) * 0.01
    x = np.c_[t**2, -t]
    xd = derivatives(t, x, "forward")
    np.testing.assert_allclose(xd[:-1], np.diff(x, axis=0) / 0.01, rtol=1e-12)
    np.testing.assert_array_equal(xd[-1], 0.0)


def test_central_derivatives_are_exact_for_a_quadratic_inside():
    t = np.linspace(0, 1, 11)
    xd = derivatives(t, (3 * t**2)[:, None], "central")
    np.testing.assert_allclose(xd[1:-1, 0], 6 * t[1:-1], atol=1e-12)


def test_from_positions_lifts_position_frames_to_the_state(rng):
    t = np.linspace(0, 1, 20)
    x = np.c_[np.sin(t), np.cos(t)]
    f_pos = Frame(2.0 * np.eye(2), np.array([1.0, -1.0]), name="p")
    demo = Demonstration.from_positions(t, x, [f_pos])
    f = demo.frames[0]
    np.testing.assert_array_equal(f.A, 2.0 * np.eye(4))
    np.testing.assert_array_equal(f.b, [1.0, -1.0, 0.0, 0.0])
    np.testing.assert_array_equal(demo.positions, x)


def test_frame_states_are_inverse_mapped_states(rng):
    t = np.linspace(0, 1, 30)
    states = rng.standard_normal((30, 4))
    demo = Demonstration(t, states, two_frames(rng))
    f = demo.frames[1]
    ref = np.array([np.linalg.solve(f.A, z - f.b) for z in states])
    np.testing.assert_allclose(demo.frame_states(1), ref, atol=1e-12)


def test_frame_states_with_time_varying_frame_use_each_steps_pose(rng):
    T = 10
    t = np.linspace(0, 1, T)
    A = np.stack([np.eye(4) * (1 + 0.1 * k) for k in range(T)])
    b = rng.standard_normal((T, 4))
    demo = Demonstration(t, rng.standard_normal((T, 4)), [Frame(A, b, name="moving")])
    np.testing.assert_allclose(demo.frame_states(0)[7], (demo.states[7] - b[7]) / 1.7, atol=1e-12)


def test_resample_is_exact_for_linear_motion_and_keeps_end_points(rng):
    t = np.linspace(0.0, 2.0, 50)
    states = np.c_[t, 2 * t, np.ones(50), 2 * np.ones(50)]
    d2 = Demonstration(t, states, two_frames(rng)).resample(17)
    assert d2.n_steps == 17
    np.testing.assert_allclose(d2.states[:, 1], 2 * d2.t, atol=1e-12)
    np.testing.assert_allclose([d2.t[0], d2.t[-1]], [0.0, 2.0])


def test_align_gives_every_demo_the_same_length(rng):
    frames = two_frames(rng)
    demos = [Demonstration(np.linspace(0, 1, n), rng.standard_normal((n, 4)), frames) for n in (30, 45, 38)]
    assert [d.n_steps for d in align(demos)] == [45, 45, 45]


def test_nan_in_states_is_rejected_naming_the_demo(rng):
    states = np.zeros((10, 4))
    states[3, 2] = np.nan
    with pytest.raises(InputError, match="demo7: states: contains NaN .*\\(3, 2\\)"):
        Demonstration(np.arange(10.0), states, two_frames(rng), name="demo7")


def test_non_increasing_time_is_rejected(rng):
    t = np.array([0.0, 0.1, 0.1, 0.3])
    with pytest.raises(InputError, match="t: time stamps must increase"):
        Demonstration(t, np.zeros((4, 4)), two_frames(rng))


def test_frame_of_wrong_size_is_rejected_naming_it(rng):
    with pytest.raises(InputError, match="frames\\[0\\] \\('big'\\).*size 6"):
        Demonstration(np.arange(5.0), np.zeros((5, 4)), [Frame(np.eye(6), np.zeros(6), name="big")])


def test_time_varying_frame_with_wrong_length_is_rejected(rng):
    f = Frame(np.stack([np.eye(4)] * 6), np.zeros((6, 4)), name="moving")
    with pytest.raises(InputError, match="'moving'.*6 steps, expected 5"):
        Demonstration(np.arange(5.0), np.zeros((5, 4)), [f])


def test_states_and_time_of_different_lengths_are_rejected(rng):
    with pytest.raises(InputError, match="states: expected shape \\(5, d\\)"):
        Demonstration(np.arange(5.0), np.zeros((6, 4)), two_frames(rng))


# --- pbdlib files ----------------------------------------------------------------------------------


def test_datawithderiv01_frame_states_equal_the_files_frame_data():
    path = pbdlib_file("DataWithDeriv01.mat")
    demos = load_pbdlib(path)
    m = sio.loadmat(path, squeeze_me=True, struct_as_record=False)
    assert [(d.n_steps, d.dim, d.n_frames) for d in demos] == [(200, 4, 2)] * 4
    assert demos[0].dt == pytest.approx(0.01, rel=1e-9)
    for n, demo in enumerate(demos):
        for j in range(2):
            # the file's `Data` is A \ ([x; dx] - b) with forward differences: our loader must agree
            np.testing.assert_allclose(demo.frame_states(j), m["Data"][:, j, n * 200 : (n + 1) * 200].T, atol=1e-10)


@pytest.mark.parametrize("name", ["Data01.mat", "Data02.mat"])
def test_time_row_layouts_give_the_same_states_and_frames(name):
    ref = load_pbdlib(pbdlib_file("DataWithDeriv01.mat"))
    demos = load_pbdlib(pbdlib_file(name))
    assert len(demos) == len(ref)
    for a, b in zip(demos, ref):
        np.testing.assert_allclose(a.states, b.states, atol=1e-10)
        np.testing.assert_allclose(np.diff(a.t), 0.01, rtol=1e-9)
        for fa, fb in zip(a.frames, b.frames):
            np.testing.assert_allclose(fa.A, fb.A, atol=1e-12)
            np.testing.assert_allclose(fa.b, fb.b, atol=1e-12)


def test_reach_target_npz_layout():
    path = pbdlib_file("reach_target.npz")
    demos = load_pbdlib(path)
    raw = np.load(path)
    assert len(demos) == 9
    assert sorted({d.n_steps for d in demos})[0] == 72 and max(d.n_steps for d in demos) == 92
    # no time stamps in the file: dt is the step that explains x by dx (about 20 Hz)
    assert demos[0].dt == pytest.approx(0.0505, abs=0.001)
    d3 = demos[3]
    assert all(f.is_static for f in d3.frames)
    A, b, x = raw["A_3"][0, 1], raw["b_3"][0, 1], raw["x_3"]
    np.testing.assert_allclose(d3.frame_states(1)[:, :2], (x - b) @ A, atol=1e-9)  # A^T (x - b) per row
    np.testing.assert_array_equal(d3.velocities, raw["dx_3"])


def test_task_params_are_lifted_to_the_state():
    path = pbdlib_file("taskParams.mat")
    sets = load_task_params(path)
    raw = sio.loadmat(path, squeeze_me=True, struct_as_record=False)["taskParams"]
    assert [len(s) for s in sets] == [2, 2, 2, 2]
    f = sets[2][1]
    A3, b3 = raw[2].p[1].A, raw[2].p[1].b
    np.testing.assert_allclose(f.A[:2, :2], A3[1:, 1:])
    np.testing.assert_allclose(f.A[2:, 2:], A3[1:, 1:])
    np.testing.assert_allclose(f.b, np.r_[b3[1:], 0.0, 0.0])


def test_mat_file_without_demos_is_rejected_naming_the_file(tmp_path):
    path = tmp_path / "empty.mat"
    sio.savemat(path, {"foo": np.zeros(3)})
    with pytest.raises(InputError, match="empty.mat: no demonstrations"):
        load_pbdlib(path)


def test_npz_demo_missing_an_array_is_rejected(tmp_path):
    path = tmp_path / "broken.npz"
    np.savez(path, x_0=np.zeros((5, 2)), A_0=np.zeros((5, 1, 2, 2)), b_0=np.zeros((5, 1, 2)))
    with pytest.raises(InputError, match="broken.npz: demo 0: missing array 'dx_0'"):
        load_pbdlib(path)


def test_npz_demo_with_nan_is_rejected(tmp_path):
    x = np.zeros((5, 2))
    x[2, 1] = np.nan
    path = tmp_path / "nan.npz"
    A = np.broadcast_to(np.eye(2), (5, 1, 2, 2))
    np.savez(path, x_0=x, dx_0=np.ones((5, 2)), A_0=A, b_0=np.zeros((5, 1, 2)))
    with pytest.raises(InputError, match="x_0: contains NaN"):
        load_pbdlib(path)


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_pbdlib(tmp_path / "nope.mat")
