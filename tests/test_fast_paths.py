"""Session 16's cheaper simulation loop: every fast path gives the numbers of the code it replaced, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.errors import InputError
from teleassist.robot import qpid
from teleassist.sim import ControlOutput, World, run


def test_ok_result_is_the_dataclass_the_constructor_builds():
    tau, qdd, commanded, timings = np.arange(3.0), np.ones(3), {"right": np.zeros(3)}, {"total": 1e-4}
    fast = qpid._ok_result(tau, qdd, 0.25, 0.5, commanded, timings)
    slow = qpid.StepResult(tau, qdd, "ok", "", 0.25, 0.25, 0.5, commanded, timings)
    assert type(fast) is qpid.StepResult
    assert list(vars(fast)) == list(vars(slow))  # the same fields in the same order (repr, asdict)
    for key, value in vars(slow).items():  # the very objects, or equal scalars and strings
        assert vars(fast)[key] is value or (not isinstance(value, (np.ndarray, dict)) and vars(fast)[key] == value), key
    assert repr(fast) == repr(slow)


def test_check_state_still_converts_and_rejects(talos):
    layer = qpid.QPInverseDynamics(talos)
    q, v = layer._check_state(list(talos.q_default), np.zeros(talos.nv, dtype=np.float32))
    assert q.dtype == np.float64 and v.dtype == np.float64
    q2, _ = layer._check_state(talos.q_default.astype(">f8"), np.zeros(talos.nv))  # non-native byte order
    assert q2.dtype.isnative and np.array_equal(q2, talos.q_default)
    with pytest.raises(InputError, match="non-finite"):
        layer._check_state(talos.q_default, np.full(talos.nv, np.nan))
    with pytest.raises(InputError, match="shape"):
        layer._check_state(talos.q_default[:-1], np.zeros(talos.nv))


def test_clip_as_minimum_of_maximum_gives_np_clip_bits():
    """WholeBodyQP's limit-disturbance sample: max then min with d > 0 is np.clip, NaN and ±0 included."""
    rng = np.random.default_rng(1)
    for d in (1e-3, 1.0, 10.0):
        x = np.concatenate([rng.normal(size=5000) * 20, [np.nan, -0.0, 0.0, d, -d, np.inf, -np.inf]])
        e = x.copy()
        np.maximum(e, -d, out=e)
        np.minimum(e, d, out=e)
        assert e.tobytes() == np.clip(x, -d, d).tobytes()


class _Internals:
    """A controller whose internals are of every kind a controller logs: float64 arrays and scalars,
    Python floats and bools, integer arrays, lists, a non-native float array."""

    def __init__(self, robot):
        self.robot = robot

    def step(self, t, obs, cmd):
        k = int(round(t * 1e3))
        return ControlOutput(np.zeros(self.robot.nv), internals={
            "f64": np.full((2, 3), 0.1 * k), "f64_0d": np.array(k / 7), "py_float": k / 3, "py_bool": k % 2 == 0,
            "ints": np.arange(3) * k, "list": [k, 0.5], "swapped": np.full(2, k / 9, dtype=">f8"), "f32": np.float32(k / 11),
        })


def test_recorder_stores_every_kind_of_internal_as_np_asarray_float_would(talos):
    log = run(World(talos), _Internals(talos), None, 0.02)
    k = np.arange(20)
    expected = {
        "f64": np.full((20, 2, 3), 0.1) * k[:, None, None], "f64_0d": k / 7, "py_float": k / 3,
        "py_bool": (k % 2 == 0).astype(float), "ints": np.arange(3.0)[None] * k[:, None],
        "list": np.stack([k, np.full(20, 0.5)], axis=1), "swapped": np.repeat((k / 9)[:, None], 2, axis=1),
        "f32": np.asarray([np.asarray(np.float32(i / 11), dtype=float) for i in k]),
    }
    for key, want in expected.items():
        got = log[key]
        assert got.dtype == np.float64 and got.tobytes() == np.asarray(want, dtype=float).tobytes(), key
    assert log["grasped"].dtype == bool and not log["grasped"].any()


def test_whole_body_terms_live_views_follow_pinocchio_data():
    """WholeBodyTerms reads data.M, data.nle, data.Jcom through views kept from construction: after
    updates at other states they are still pinocchio's buffers and hold what a fresh read gives."""
    from teleassist.robot import load_robot
    from teleassist.robot.wholebody import WholeBodyTerms, load_feet

    robot = load_robot("talos")
    terms = WholeBodyTerms(robot, tuple(load_feet(robot)))
    rng = np.random.default_rng(2)
    for _ in range(3):
        q = robot.q_default.copy()
        q[7:] += 0.1 * rng.normal(size=robot.nv - 6)
        terms.update(q, rng.normal(size=robot.nv))
        d = terms.data
        for view, fresh in ((terms._data_M, d.M), (terms._data_nle, d.nle), (terms._data_Jcom, d.Jcom)):
            assert np.shares_memory(view, fresh) and view.tobytes() == fresh.tobytes()
        assert terms.Jcom.tobytes() == d.Jcom.tobytes() and terms.h.tobytes() == d.nle.tobytes()
