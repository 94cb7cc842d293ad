"""teleassist.assistant._inverse.KeptInverse: the inverse numpy gives, kept while the matrix is the same to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.assistant._inverse import KeptInverse


def test_kept_inverse_is_numpys_inverse_bit_for_bit_and_recomputed_only_on_a_change():
    rng = np.random.default_rng(5)
    inv = KeptInverse()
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
