"""Small-vector helpers for the 1 kHz tick: the same numbers as numpy's, without its Python wrappers."""

from __future__ import annotations

import math

import numpy as np


def norm(x: np.ndarray) -> float:
    """Euclidean norm of a vector (any units; the same ones out), as a float: exactly what
    ``float(np.linalg.norm(x))`` computes for a real vector (``sqrt(x·x)`` of the raveled array, the
    same dot product and a correctly rounded square root: bit-identical), at a fraction of its cost
    (~1 µs instead of ~4 µs a call; the tick makes a dozen)."""
    x = np.asarray(x, dtype=float).ravel()
    return math.sqrt(x.dot(x))
