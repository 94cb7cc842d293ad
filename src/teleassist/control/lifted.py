"""Discrete double integrator and the lifted transfer matrices (paper, eq. (1), (3), Appendix II).

Symbols (Table I of ``seeds/000_08b05cec281bef92.txt``):

- ``D``: number of position dimensions (for H hands of 3-D positions, ``D = 3 H``);
- state ``zeta_t = [x_t; xd_t]`` of size ``d = 2 D`` (positions [m], velocities [m/s]);
- control ``u_t`` of size ``D``: accelerations [m/s^2];
- ``zeta_{t+1} = A zeta_t + B u_t`` (1) with a time step ``dt`` [s];
- lifted form ``zeta = S_zeta zeta_1 + S_u u`` (3) over ``T`` states and ``T - 1`` controls.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["double_integrator", "lifted", "matrix_powers"]


def double_integrator(D: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Taylor-discretized double integrator in ``D`` dimensions (as pbdlib).

    With the continuous system ``Ac = [[0, I], [0, 0]]``, ``Bc = [0; I]`` this returns
    ``A = I + Ac dt`` and ``B = Bc dt + Ac Bc dt^2 / 2``, i.e. for an acceleration ``u`` [m/s^2]
    held over one step ``x_{t+1} = x_t + dt xd_t + dt^2/2 u_t`` and ``xd_{t+1} = xd_t + dt u_t``.

    Args:
        D: number of position dimensions (>= 1).
        dt: time step [s] (> 0).

    Returns:
        ``(A, B)`` of shapes ``(2D, 2D)`` and ``(2D, D)``, state layout ``[x; xd]``.
    """
    if isinstance(D, bool) or not isinstance(D, (int, np.integer)) or D < 1:
        raise InputError(f"D: expected a positive integer number of position dimensions, got {D!r}")
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0.0:
        raise InputError(f"dt: expected a positive finite time step [s], got {dt!r}")
    eye = np.eye(D)
    A = np.eye(2 * D)
    A[:D, D:] = dt * eye
    B = np.zeros((2 * D, D))
    B[:D] = 0.5 * dt * dt * eye
    B[D:] = dt * eye
    return A, B


def _check_system(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise InputError(f"A: expected a square (d, d) state matrix, got shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise InputError(f"B: expected an input matrix of shape ({A.shape[0]}, D), got shape {B.shape}")
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise InputError("A, B: the system matrices contain NaN or inf")
    return A, B


def matrix_powers(A: np.ndarray, n: int) -> np.ndarray:
    """``A^0 .. A^(n-1)`` stacked as ``(n, d, d)``, by repeated doubling (log2(n) batched products)."""
    d = A.shape[0]
    P = np.empty((max(n, 1), d, d))
    P[0] = np.eye(d)
    filled = 1
    while filled < n:
        # A^(filled + i) = A^filled A^i for the next block of powers at once.
        step = min(filled, n - filled)
        P[filled:filled + step] = (P[filled - 1] @ A) @ P[:step]
        filled += step
    return P[:n]


def lifted(A: np.ndarray, B: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Lifted transfer matrices of Appendix II for ``T`` states and ``T - 1`` controls.

    ``zeta = S_zeta zeta_1 + S_u u`` with ``zeta = [zeta_1; ..; zeta_T]`` and ``u = [u_1; ..; u_{T-1}]``:
    ``S_zeta = [I; A; ..; A^{T-1}]`` and block ``(t, s)`` of ``S_u`` (0-based) is ``A^{t-1-s} B`` for
    ``t > s``, zero otherwise. Built by gathering the ``T - 1`` blocks ``A^k B``, no loop over blocks.

    Returns:
        ``S_zeta (T d, d)``, ``S_u (T d, (T-1) D)``.
    """
    A, B = _check_system(A, B)
    if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T < 2:
        raise InputError(f"T: expected an integer horizon >= 2, got {T!r}")
    d, D = B.shape
    Apow = matrix_powers(A, T)
    S_zeta = Apow.reshape(T * d, d)
    # Blocks A^k B for k = 0..T-2 plus one zero block (index T-1) for the upper triangle.
    blocks = np.zeros((T, d, D))
    blocks[: T - 1] = Apow[: T - 1] @ B
    t = np.arange(T)[:, None]
    s = np.arange(T - 1)[None, :]
    k = t - 1 - s
    k = np.where(k >= 0, k, T - 1)
    S_u = blocks[k].transpose(0, 2, 1, 3).reshape(T * d, (T - 1) * D)
    return S_zeta, S_u
