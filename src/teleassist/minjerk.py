"""Minimum-jerk motion between via points: how a human moves a hand (Flash & Hogan, 1985).

Used by the scripted demonstrators (``teleassist.scenarios``) and the scripted operator
(``teleassist.sim.operators``). Positions in metres, times in seconds.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["minimum_jerk", "MinJerkPath"]


def minimum_jerk(p0: np.ndarray, p1: np.ndarray, duration: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest-to-rest minimum-jerk segment from ``p0`` to ``p1`` [m] over ``duration`` [s].

    Returns positions and velocities at times ``t`` (clipped to the segment), shapes (len(t), d).
    """
    if not duration > 0:
        raise InputError(f"duration: expected > 0, got {duration}")
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    s = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)[:, None]
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    return p0 + shape * (p1 - p0), dshape * (p1 - p0)


class MinJerkPath:
    """A chain of rest-to-rest minimum-jerk segments through via points.

    Args:
        points: (n, d) via points [m] (n >= 1).
        durations: (n - 1,) segment durations [s] (> 0), or with ``holds`` a pause at points.
        holds: optional (n,) time spent at rest at each point before leaving it [s].
    """

    def __init__(self, points: np.ndarray, durations: np.ndarray, holds: np.ndarray | None = None) -> None:
        self.points = np.atleast_2d(np.asarray(points, dtype=float))
        self.durations = np.asarray(durations, dtype=float).reshape(-1)
        n = self.points.shape[0]
        if self.durations.shape[0] != n - 1:
            raise InputError(f"durations: expected {n - 1} values for {n} points, got {self.durations.shape[0]}")
        if np.any(self.durations <= 0) or not np.all(np.isfinite(self.points)):
            raise InputError("durations must be > 0 and points finite")
        self.holds = np.zeros(n) if holds is None else np.asarray(holds, dtype=float).reshape(-1)
        if self.holds.shape[0] != n or np.any(self.holds < 0):
            raise InputError(f"holds: expected {n} non-negative values")
        # start time of each segment's motion
        starts = []
        t = 0.0
        for i in range(n - 1):
            t += self.holds[i]
            starts.append(t)
            t += self.durations[i]
        self.starts = np.array(starts)
        self.duration = t + self.holds[-1]

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at times ``t`` [s]; before/after the path: at rest at its ends."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        pos = np.repeat(self.points[:1], t.shape[0], axis=0)
        vel = np.zeros_like(pos)
        for i in range(self.points.shape[0] - 1):
            m = t >= self.starts[i]
            if not np.any(m):
                break
            p, v = minimum_jerk(self.points[i], self.points[i + 1], self.durations[i], t[m] - self.starts[i])
            pos[m] = p
            vel[m] = v
        return pos, vel
