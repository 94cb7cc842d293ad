"""The control path's thread pools: BLAS / LAPACK / OpenMP pinned (threadpoolctl).

The tick's linear algebra is small (16 × 3 triangular solves, 6 × 6 eigen-decompositions): one thread
is fastest, and a pool of threads that spin-wait for work on a busy machine made one such solve 4 ms
instead of 14 µs (issue 13). :func:`pin_blas_threads` is called where a control loop starts
(:class:`teleassist.assistant.Assistant` at construction, :func:`teleassist.sim.run`, the planner's
worker process).
"""

from __future__ import annotations

from typing import Any

from .errors import InputError

__all__ = ["pin_blas_threads"]

_limits: Any = None  # threadpoolctl's limiter, kept so the limits stay set


def pin_blas_threads(n: int = 1) -> int:
    """Limit every BLAS / LAPACK / OpenMP pool of this process to ``n`` threads; returns ``n``.

    Process-wide and lasting (threadpoolctl's ``threadpool_limits`` used without ``with``): whatever
    runs in the same process afterwards runs on the pinned pools too.
    """
    global _limits
    from threadpoolctl import threadpool_limits

    n = int(n)
    if n < 1:
        raise InputError(f"blas_threads: expected an integer >= 1, got {n}")
    _limits = threadpool_limits(limits=n)
    return n
