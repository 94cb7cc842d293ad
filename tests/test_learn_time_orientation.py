"""Data interop (issue 14, item 5): time as the first state variable ([t; x; dx] frames, pbdlib's
TP-HSMM layout with Data0 / dData0 / Data1 and per-demo p(m).A, b), quaternions in the data, GMR by
conditioning on time, and pbdlib's normalised-responsibility state sequence."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.io import savemat

from conftest import pbdlib_file
from teleassist.errors import InputError
from teleassist.frames import Frame, StateLayout
from teleassist.learn import TPGMM, Demonstration, load_pbdlib, normalized_sequence, time_based
from teleassist.manifold import quat_exp, quat_multiply


def left_matrix_wxyz(o_xyzw):
    """4x4 matrix of q -> o (x) q acting on quaternions stored (w, x, y, z), as pbdlib-matlab stores them."""
    perm = [3, 0, 1, 2]  # wxyz position of x, y, z, w
    L = np.column_stack([quat_multiply(o_xyzw, e) for e in np.eye(4)])  # acts on xyzw
    P = np.eye(4)[perm]  # xyzw -> wxyz
    return P @ L @ P.T


def write_tphsmm_file(path, rng, n_demos=3, T=60):
    """pbdlib's layout: Data0 = [t; p; q(wxyz)], dData0 = d/dt [p; q], Data1 = [t; x; dx], A (15, 15)."""
    dtype = [("Data0", "O"), ("dData0", "O"), ("Data1", "O"), ("p", "O"), ("nbData", "O")]
    s = np.empty((n_demos,), dtype=dtype)
    raw = []
    for n in range(n_demos):
        t = np.arange(1, T + 1) * 0.1
        pos = np.cumsum(rng.normal(scale=0.01, size=(T, 3)), axis=0)
        w = np.linspace(0, 1, T)[:, None] * rng.normal(size=3)
        q_xyzw = quat_exp(w)
        q_wxyz = q_xyzw[:, [3, 0, 1, 2]]
        x = np.hstack([pos, q_wxyz])
        dx = np.gradient(x, t, axis=0)
        frames = np.empty((2,), dtype=[("A", "O"), ("b", "O")])
        for m in range(2):
            R = pin.exp3(rng.normal(size=3))
            o = quat_exp(pin.log3(R))
            blk = np.zeros((7, 7))
            blk[:3, :3] = R
            blk[3:, 3:] = left_matrix_wxyz(o)
            A = np.zeros((15, 15))
            A[0, 0] = 1.0
            A[1:8, 1:8] = blk
            A[8:, 8:] = blk
            b = np.zeros(15)
            b[1:4] = rng.normal(size=3)
            frames[m] = (A, b)
        s[n] = (np.vstack([t, x.T]), dx.T, np.vstack([t, x.T, dx.T]), frames, T)
        raw.append((t, x, dx, frames))
    savemat(path, {"s": s})
    return raw


def test_tphsmm_layout_keeps_time_in_state_and_quaternions_in_pinocchio_order(tmp_path, rng):
    path = tmp_path / "tphsmm.mat"
    raw = write_tphsmm_file(path, rng)
    demos = load_pbdlib(path, quaternions=[3])
    assert len(demos) == 3
    for dm, (t, x, dx, frames) in zip(demos, raw):
        assert dm.layout == StateLayout(1, 7, 2, time=True) and dm.dim == 15
        np.testing.assert_array_equal(dm.states[:, 0], t)
        np.testing.assert_allclose(dm.states[:, 4:8], x[:, [4, 5, 6, 3]], atol=1e-12)  # (x, y, z, w)
        np.testing.assert_allclose(dm.velocities, np.hstack([dx[:, :3], dx[:, [4, 5, 6, 3]]]), atol=1e-12)
        # a frame seen from the file's order (pbdlib: A \ ([t; x; dx] - b)) equals ours, permuted
        perm = np.r_[0, 1, 2, 3, 5, 6, 7, 4, 8, 9, 10, 12, 13, 14, 11]
        Z = np.hstack([t[:, None], x, dx])
        for j in range(2):
            ref = np.linalg.solve(frames[j]["A"], (Z - frames[j]["b"]).T).T[:, perm]
            np.testing.assert_allclose(dm.frame_states(j), ref, atol=1e-9)
    flat = load_pbdlib(path, time_in_state=False)
    assert flat[0].layout == StateLayout(1, 7, 2) and flat[0].dim == 14


def test_tphsmm_layout_rejects_non_unit_quaternions_and_bad_blocks(tmp_path, rng):
    path = tmp_path / "tphsmm.mat"
    write_tphsmm_file(path, rng, n_demos=1)
    with pytest.raises(InputError, match="not unit"):
        load_pbdlib(path, quaternions=[2])  # rows 2..5 mix a position and the quaternion
    with pytest.raises(InputError, match="does not fit"):
        load_pbdlib(path, quaternions=[5])
    with pytest.raises(InputError, match="quaternion_order"):
        load_pbdlib(path, quaternions=[3], quaternion_order="zyxw")


def test_demonstration_accepts_time_as_first_state_variable():
    t = np.linspace(0, 1, 20)
    x = np.column_stack([np.sin(t), np.cos(t)])
    states = np.column_stack([t, x, np.gradient(x, t, axis=0)])
    dm = Demonstration(t, states, [Frame.identity(5)])
    assert dm.layout.time and dm.layout.size == 5
    np.testing.assert_array_equal(dm.positions, x)
    with pytest.raises(InputError, match="time column"):
        Demonstration(t + 1.0, states, [Frame.identity(5)])
    L = StateLayout(1, 2, 2, time=True)
    A, b = L.lift(pin.exp3(np.zeros(3))[:2, :2], np.array([1.0, 2.0]))
    assert A[0, 0] == 1.0 and b[0] == 0.0 and np.allclose(b[1:3], [1, 2]) and np.allclose(b[3:], 0)


def test_gmr_on_time_reproduces_pbdlib_demonstrations(pbdlib_data):
    demos = load_pbdlib(pbdlib_file("Data02.mat"), time_in_state=True)
    assert demos[0].layout.time and demos[0].frames[0].dim == 5
    tp = TPGMM(3, reg=1e-8).fit(demos)
    E = np.zeros((len(demos), len(demos)))  # RMS position error of reproduction i against demo j
    for i, dm in enumerate(demos):
        mean, cov = tp.regress_time(dm.frames, dm.t)
        assert mean.shape == (dm.n_steps, 4) and np.all(np.linalg.eigvalsh(cov) > 0)
        for j, other in enumerate(demos):
            E[i, j] = np.sqrt(np.mean(np.sum((mean[:, :2] - other.positions) ** 2, axis=1)))
    span = np.ptp(np.concatenate([dm.positions for dm in demos]), axis=0).max()
    # The frames steer the retrieval: each reproduction is nearest its own demonstration (measured:
    # diagonal 0.08-0.25 against 0.27-0.83 off it, workspace span 1.43), within 20 % of the span.
    np.testing.assert_array_equal(np.argmin(E, axis=1), np.arange(len(demos)))
    assert np.max(np.diag(E)) < 0.2 * span, (E, span)


def test_regress_time_rejects_frames_that_move_time(pbdlib_data):
    demos = load_pbdlib(pbdlib_file("Data02.mat"), time_in_state=True)
    tp = TPGMM(2).fit(demos)
    A = np.eye(5)
    A[0, 0] = 2.0
    with pytest.raises(InputError, match="time"):
        tp.regress_time([Frame(A, np.zeros(5)), demos[0].frames[1]], demos[0].t)


def test_normalized_sequence_gives_a_weak_component_the_steps_where_it_peaks():
    # Component 1 never has the largest responsibility, but relative to its own total it peaks at t = 2.
    h = np.array([[0.6, 0.6, 0.55, 0.6, 0.1],
                  [0.05, 0.05, 0.4, 0.05, 0.05],
                  [0.35, 0.35, 0.05, 0.35, 0.85]])
    assert 1 not in np.argmax(h, axis=0)
    s = normalized_sequence(h)
    assert s[2] == 1
    with pytest.raises(InputError):
        normalized_sequence(-h)


def test_time_based_normalized_sequence_visits_every_component_in_order(pbdlib_data):
    demos = load_pbdlib(pbdlib_file("DataWithDeriv01.mat"))
    tp = TPGMM(3).fit(demos)
    for normalized in (False, True):
        s = time_based(tp, 200, normalized=normalized)
        assert set(s.tolist()) == {0, 1, 2}
        assert np.all(np.diff(s) >= 0)
