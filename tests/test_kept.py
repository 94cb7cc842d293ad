"""teleassist._kept.Kept: a computation's result kept while its inputs are the same to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist._kept import Kept, bytes_key


def test_a_kept_inverse_is_numpys_inverse_bit_for_bit_and_recomputed_only_on_a_change():
    rng = np.random.default_rng(5)
    inv = Kept(np.linalg.inv)
    for _ in range(200):
        A = rng.normal(size=(6, 6))
        A = A @ A.T + 1e-3 * np.eye(6)
        first = inv(A)
        assert first.tobytes() == np.linalg.inv(A).tobytes()
        assert inv(A.copy()) is first  # same bytes: the kept array
        B = A.copy()
        B[2, 3] = np.nextafter(B[2, 3], np.inf)  # one ulp: computed again
        second = inv(B)
        assert second is not first and second.tobytes() == np.linalg.inv(B).tobytes()
    with pytest.raises(ValueError):
        first[0, 0] = 1.0  # the kept answer is read-only: shared with the next calls
    assert inv(np.eye(3)).shape == (3, 3)  # another shape is another matrix
    assert inv(np.eye(3)) is inv(np.eye(3))


def test_the_key_tells_apart_inputs_that_compare_equal_but_differ_in_a_bit():
    calls = []
    kept = Kept(lambda *x: calls.append(x) or len(calls))
    z, mz = np.zeros(3), -np.zeros(3)
    assert kept(z, 1.0) == 1 and kept(z.copy(), 1.0) == 1  # the same bits: kept
    assert kept(mz, 1.0) == 2  # −0 == +0, but not the same bits
    assert kept(mz, -0.0) == 3 and kept(mz, 0.0) == 4  # the same for a float
    assert kept(mz, 0.0, None) == 5 and kept(mz, 0.0, (None, z)) == 6 and kept(mz, 0.0, (None, z.copy())) == 6
    assert kept(z.astype(np.float32), 0.0, (None, z)) == 7  # another dtype
    assert kept(z.reshape(1, 3), 0.0, (None, z)) == 8  # another shape
    nan = np.array([np.nan])
    assert kept(nan) == 9 and kept(nan.copy()) == 9  # a NaN's bits equal themselves
    with pytest.raises(TypeError, match="bits"):
        bytes_key(object())


def test_a_computation_that_raises_keeps_nothing():
    def f(x):
        if x[0] < 0:
            raise ValueError("negative")
        return 2.0 * x

    kept = Kept(f)
    good = kept(np.ones(2))
    for _ in range(2):
        with pytest.raises(ValueError):
            kept(-np.ones(2))
    assert kept(np.ones(2)) is good  # the raising inputs replaced nothing
    kept.clear()
    assert kept._key is None
