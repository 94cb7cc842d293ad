"""Coordinate systems (frames) acting on a state layout.

A frame j is an affine map ``(A_j, b_j)`` on the state ``zeta``: a vector seen in the frame, ``X``, is
``zeta = A_j X + b_j`` in the world, and ``X = A_j^-1 (zeta - b_j)``. For a pose ``(R, p)`` (rotation,
translation of the frame in the world, metres) and a state of H hands of D dims, order C = 2,

    zeta = [x_1, ..., x_H, xd_1, ..., xd_H],   A = blockdiag(R, ..., R),   b = [p, ..., p, 0, ..., 0],

so positions (m) are rotated and translated, velocities (m/s) only rotated. ``A`` need not be orthonormal
(pbdlib's data has A = 0.316 R); it must be invertible.

A Gaussian ``N(mu, Sigma)`` seen in the frame is ``N(A mu + b, A Sigma A^T)`` in the world (Appendix I);
its world precision is computed exactly as ``(A Sigma A^T)^-1 = A^-T Sigma^-1 A^-1`` (which equals
``A Sigma^-1 A^T`` only for orthonormal A).

A frame is *static* (``A (d, d)``, ``b (d,)``) or *time-varying* over T steps (``A (T, d, d)``,
``b (T, d)``); the methods broadcast over that leading time axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from .errors import InputError, SingularFrameError
from .gauss import Gaussian, check_covariance, check_finite, inv_spd

__all__ = ["Frame", "StateLayout"]

#: A frame is singular when its smallest singular value is below this fraction of its largest.
SINGULAR_RTOL = 1e-12


@dataclass(frozen=True)
class StateLayout:
    """The layout of a state of ``n_hands`` hands of ``dim`` position dims, up to derivative order-1.

    ``zeta = [x_1..x_H, xd_1..xd_H]`` (order 2) or ``[x_1..x_H]`` (order 1); size ``order * H * D``.
    With ``time=True`` the time [s] comes first, ``zeta = [t; x; xd]`` (pbdlib's layout where the frames
    act on ``[t; x; dx]``): size ``1 + order * H * D``; a frame leaves the time unchanged.
    """

    n_hands: int = 1
    dim: int = 3
    order: int = 2
    time: bool = False

    def __post_init__(self) -> None:
        for field in ("n_hands", "dim", "order"):
            v = getattr(self, field)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"StateLayout.{field}: expected a positive integer, got {v!r}")
        if not isinstance(self.time, (bool, np.bool_)):
            raise InputError(f"StateLayout.time: expected a bool, got {self.time!r}")
        if self.order > 2:
            raise InputError(f"StateLayout.order: only 1 ([x]) or 2 ([x; xd]) are supported, got {self.order}")

    @property
    def n_pos(self) -> int:
        """Number of position coordinates ``H * D`` (also the control dimension of the LQT)."""
        return self.n_hands * self.dim

    @property
    def size(self) -> int:
        """State size ``d = C * H * D`` (plus 1 with time)."""
        return self.order * self.n_pos + self.offset

    @property
    def offset(self) -> int:
        """Index of the first position: 1 when time is the first state variable, else 0."""
        return int(bool(self.time))

    @property
    def time_index(self) -> int | None:
        """Index of the time in the state (0), or None without time."""
        return 0 if self.time else None

    def position_index(self, hand: int | None = None) -> np.ndarray:
        """Indices of the positions of one hand (or all hands) in the state."""
        if hand is None:
            return self.offset + np.arange(self.n_pos)
        self._check_hand(hand)
        return self.offset + np.arange(hand * self.dim, (hand + 1) * self.dim)

    def velocity_index(self, hand: int | None = None) -> np.ndarray:
        """Indices of the velocities of one hand (or all hands) in the state (order 2 only)."""
        if self.order < 2:
            raise InputError("StateLayout.velocity_index: this layout has no velocities (order 1)")
        return self.n_pos + self.position_index(hand)

    def _check_hand(self, hand: int) -> None:
        if not 0 <= hand < self.n_hands:
            raise InputError(f"hand: expected 0..{self.n_hands - 1}, got {hand}")

    def lift(self, R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A = blockdiag(R, ..., R)`` (H * C blocks), ``b = [p, ..., p, 0, ..., 0]`` (H copies of p).

        ``R`` is (D, D) or (T, D, D); ``p`` is (D,) or (T, D). Returns A (..., d, d) and b (..., d).
        """
        R = check_finite(R, "R")
        p = check_finite(p, "p")
        D = self.dim
        if R.shape[-2:] != (D, D) or R.ndim not in (2, 3):
            raise InputError(f"R: expected shape ({D}, {D}) or (T, {D}, {D}), got {R.shape}")
        if p.shape[-1:] != (D,) or p.ndim not in (1, 2):
            raise InputError(f"p: expected shape ({D},) or (T, {D}), got {p.shape}")
        lead = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
        n_blocks = self.n_hands * self.order
        o = self.offset
        A = np.zeros(lead + (self.size, self.size))
        if o:
            A[..., 0, 0] = 1.0
        for k in range(n_blocks):
            A[..., o + k * D : o + (k + 1) * D, o + k * D : o + (k + 1) * D] = R
        b = np.zeros(lead + (self.size,))
        b[..., o : o + self.n_pos] = np.tile(p, (1,) * (p.ndim - 1) + (self.n_hands,))
        return A, b

    def lift_position_map(self, A_x: np.ndarray, b_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lift an affine map of all positions ``(A_x (n_pos, n_pos), b_x (n_pos,))`` (or (T, ...)) to the
        state: ``A = blockdiag(A_x, A_x)``, ``b = [b_x, 0]`` (velocities are only mapped linearly)."""
        A_x = check_finite(A_x, "A")
        b_x = check_finite(b_x, "b")
        n = self.n_pos
        if A_x.shape[-2:] != (n, n) or b_x.shape[-1:] != (n,):
            raise InputError(f"A, b: expected ({n}, {n}) and ({n},) over the positions, got {A_x.shape}, {b_x.shape}")
        lead = np.broadcast_shapes(A_x.shape[:-2], b_x.shape[:-1])
        o = self.offset
        A = np.zeros(lead + (self.size, self.size))
        b = np.zeros(lead + (self.size,))
        if o:
            A[..., 0, 0] = 1.0
        for k in range(self.order):
            A[..., o + k * n : o + (k + 1) * n, o + k * n : o + (k + 1) * n] = A_x
        b[..., o : o + n] = b_x
        return A, b

    def split(self, zeta: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(x, xd)`` parts of states ``zeta (..., d)`` (``xd`` is None for order 1; time left out)."""
        z = np.asarray(zeta)
        if z.shape[-1] != self.size:
            raise InputError(f"zeta: expected last dimension {self.size}, got {z.shape}")
        z = z[..., self.offset :]
        if self.order == 1:
            return z, None
        return z[..., : self.n_pos], z[..., self.n_pos :]


def _pose_parts(pose: Any) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pose.rotation, dtype=float), np.asarray(pose.translation, dtype=float).reshape(-1)


class Frame:
    """A frame ``(A, b)`` on the state: world ``zeta = A X + b`` for ``X`` seen in the frame.

    Parameters
    ----------
    A : (d, d) or (T, d, d) array, invertible at every step.
    b : (d,) or (T, d) array (same units as the state).
    name : used in error messages (e.g. ``"object"``, ``"s[2].p[1]"``).

    Raises :class:`SingularFrameError` (naming the frame and the step) if ``A`` is singular, and
    :class:`InputError` for mismatched shapes or non-finite entries.
    """

    __slots__ = ("A", "b", "A_inv", "name")

    def __init__(self, A: np.ndarray, b: np.ndarray, name: str = "frame") -> None:
        self.name = str(name)
        A = check_finite(A, f"frame {self.name!r}: A")
        b = check_finite(b, f"frame {self.name!r}: b")
        if A.ndim not in (2, 3) or A.shape[-1] != A.shape[-2]:
            raise InputError(f"frame {self.name!r}: A: expected shape (d, d) or (T, d, d), got {A.shape}")
        d = A.shape[-1]
        if b.ndim not in (1, 2) or b.shape[-1] != d:
            raise InputError(f"frame {self.name!r}: b: expected shape ({d},) or (T, {d}) to match A, got {b.shape}")
        if A.ndim == 3 and b.ndim == 2 and A.shape[0] != b.shape[0]:
            raise InputError(
                f"frame {self.name!r}: A has {A.shape[0]} steps but b has {b.shape[0]}"
            )
        if A.ndim == 3 or b.ndim == 2:
            T = A.shape[0] if A.ndim == 3 else b.shape[0]
            A = np.broadcast_to(A, (T, d, d)).copy()
            b = np.broadcast_to(b, (T, d)).copy()
        else:
            A = A.copy()
            b = b.copy()
        sv = np.linalg.svd(A, compute_uv=False)
        bad = sv[..., -1] <= SINGULAR_RTOL * sv[..., 0]
        if np.any(bad):
            where = f" at step {int(np.argmax(bad))}" if A.ndim == 3 else ""
            raise SingularFrameError(
                f"frame {self.name!r}: A is singular{where} (singular values down to "
                f"{float(np.min(sv[..., -1])):.3g}); a frame must be invertible"
            )
        self.A = A
        self.b = b
        self.A_inv = np.linalg.inv(A)
        for arr in (self.A, self.b, self.A_inv):
            arr.flags.writeable = False

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_pose(
        cls,
        R: Any,
        p: np.ndarray | None = None,
        layout: StateLayout | None = None,
        name: str = "frame",
    ) -> Frame:
        """Frame of a pose (rotation ``R``, translation ``p`` in metres) on ``layout``.

        ``R`` may be a (D, D) / (T, D, D) array with ``p`` (D,) / (T, D), or an object with
        ``.rotation`` and ``.translation`` (e.g. ``pinocchio.SE3``), or a sequence of such objects
        (a time-varying frame); then ``p`` is omitted. ``R`` need not be orthonormal (only invertible).
        """
        if layout is None:
            raise InputError("layout: from_pose needs the StateLayout the frame acts on")
        if hasattr(R, "rotation") and hasattr(R, "translation"):
            if p is not None:
                raise InputError("p: give either a pose object or (R, p), not both")
            R, p = _pose_parts(R)
        elif isinstance(R, Sequence) and len(R) > 0 and hasattr(R[0], "rotation"):
            if p is not None:
                raise InputError("p: give either a sequence of pose objects or (R, p), not both")
            parts = [_pose_parts(pose) for pose in R]
            R = np.stack([r for r, _ in parts])
            p = np.stack([t for _, t in parts])
        if p is None:
            raise InputError("p: the translation is missing")
        A, b = layout.lift(R, p)
        return cls(A, b, name=name)

    @classmethod
    def identity(cls, d: int | StateLayout, name: str = "world") -> Frame:
        """The world frame (A = I, b = 0) on a state of size ``d`` (or a layout)."""
        n = d.size if isinstance(d, StateLayout) else int(d)
        return cls(np.eye(n), np.zeros(n), name=name)

    # -- properties ---------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return self.A.shape[-1]

    @property
    def is_static(self) -> bool:
        return self.A.ndim == 2

    @property
    def n_steps(self) -> int | None:
        """Number of time steps of a time-varying frame, None for a static one."""
        return None if self.is_static else self.A.shape[0]

    def at(self, t: int) -> Frame:
        """The static frame at step ``t`` (the frame itself if static)."""
        if self.is_static:
            return self
        return Frame(self.A[t], self.b[t], name=f"{self.name}[{t}]")

    def static(self, tol: float = 0.0) -> Frame:
        """This frame as a static one if it is constant over time (within ``tol``), else itself."""
        if self.is_static:
            return self
        if np.ptp(self.A, axis=0).max() <= tol and np.ptp(self.b, axis=0).max() <= tol:
            return Frame(self.A[0], self.b[0], name=self.name)
        return self

    def resample(self, idx_float: np.ndarray) -> Frame:
        """Time-varying frame linearly interpolated at fractional step indices (static: unchanged)."""
        if self.is_static:
            return self
        s = np.asarray(idx_float, float)
        grid = np.arange(self.n_steps)
        A = np.stack([np.interp(s, grid, self.A[:, i, j]) for i in range(self.dim) for j in range(self.dim)], -1)
        b = np.stack([np.interp(s, grid, self.b[:, i]) for i in range(self.dim)], -1)
        return Frame(A.reshape(s.size, self.dim, self.dim), b, name=self.name)

    def __repr__(self) -> str:
        kind = "static" if self.is_static else f"{self.n_steps} steps"
        return f"Frame({self.name!r}, d={self.dim}, {kind})"

    # -- mapping ------------------------------------------------------------------------------------
    def _check_vectors(self, X: np.ndarray, name: str) -> np.ndarray:
        X = check_finite(X, name)
        if X.shape[-1:] != (self.dim,):
            raise InputError(f"{name}: expected last dimension {self.dim} (frame {self.name!r}), got {X.shape}")
        if not self.is_static and X.ndim >= 2 and X.shape[-2] != self.n_steps:
            raise InputError(
                f"{name}: frame {self.name!r} varies over {self.n_steps} steps; expected ({self.n_steps}, "
                f"{self.dim}) or ({self.dim},), got {X.shape}"
            )
        return X

    def points_to_world(self, X: np.ndarray) -> np.ndarray:
        """World points ``A X + b`` for frame points ``X`` (..., d); a time-varying frame maps row t with step t."""
        X = self._check_vectors(X, "X")
        return np.einsum("...ij,...j->...i", self.A, X) + self.b

    def points_from_world(self, Z: np.ndarray) -> np.ndarray:
        """Frame points ``A^-1 (Z - b)`` for world points ``Z`` (..., d)."""
        Z = self._check_vectors(Z, "Z")
        return np.einsum("...ij,...j->...i", self.A_inv, Z - self.b)

    def to_world(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``(A mu + b, A Sigma A^T)`` of Gaussian(s) seen in the frame.

        ``mean`` (..., d) and ``cov`` (..., d, d) broadcast against each other and, for a time-varying
        frame, against its time axis. Covariances are validated.
        """
        mean = self._check_vectors(mean, "mean")
        cov = check_covariance(cov, "cov")
        if cov.shape[-1] != self.dim:
            raise InputError(f"cov: expected (..., {self.dim}, {self.dim}) (frame {self.name!r}), got {cov.shape}")
        mean_w = np.einsum("...ij,...j->...i", self.A, mean) + self.b
        cov_w = self.A @ cov @ np.swapaxes(self.A, -1, -2)
        return mean_w, 0.5 * (cov_w + np.swapaxes(cov_w, -1, -2))

    def precision_to_world(self, cov: np.ndarray) -> np.ndarray:
        """Exact world precision ``(A Sigma A^T)^-1 = A^-T Sigma^-1 A^-1`` of covariance(s) ``cov`` (..., d, d)."""
        cov = check_covariance(cov, "cov")
        if cov.shape[-1] != self.dim:
            raise InputError(f"cov: expected (..., {self.dim}, {self.dim}) (frame {self.name!r}), got {cov.shape}")
        Lam = inv_spd(cov, "cov")
        Q = np.swapaxes(self.A_inv, -1, -2) @ Lam @ self.A_inv
        return 0.5 * (Q + np.swapaxes(Q, -1, -2))

    def gaussian_to_world(self, g: Gaussian, t: int | None = None) -> Gaussian:
        """The world Gaussian of ``g`` seen in this frame (at step ``t`` for a time-varying frame)."""
        f = self if self.is_static else self._step(t)
        if g.dim != f.dim:
            raise InputError(f"g: dimension {g.dim} does not match frame {self.name!r} ({f.dim})")
        return g.transform(f.A, f.b)

    def gaussian_from_world(self, g: Gaussian, t: int | None = None) -> Gaussian:
        """The Gaussian seen in this frame of a world Gaussian ``g``: ``N(A^-1 (mu - b), A^-1 Sigma A^-T)``."""
        f = self if self.is_static else self._step(t)
        if g.dim != f.dim:
            raise InputError(f"g: dimension {g.dim} does not match frame {self.name!r} ({f.dim})")
        return g.transform(f.A_inv, -f.A_inv @ f.b)

    def _step(self, t: int | None) -> Frame:
        if t is None:
            raise InputError(f"t: frame {self.name!r} is time-varying; give the time step")
        return self.at(t)


def check_frames(frames: Sequence[Frame], d: int, n_steps: int | None = None, name: str = "frames") -> list[Frame]:
    """Validate a list of frames: each a :class:`Frame` of state size ``d``, time-varying ones with ``n_steps``."""
    if isinstance(frames, Frame):
        frames = [frames]
    out = list(frames)
    if not out:
        raise InputError(f"{name}: needs at least one frame")
    for j, f in enumerate(out):
        if not isinstance(f, Frame):
            raise InputError(f"{name}[{j}]: expected a Frame, got {type(f).__name__}")
        if f.dim != d:
            raise InputError(f"{name}[{j}] ({f.name!r}): acts on a state of size {f.dim}, expected {d}")
        if not f.is_static and n_steps is not None and f.n_steps != n_steps:
            raise InputError(
                f"{name}[{j}] ({f.name!r}): varies over {f.n_steps} steps, expected {n_steps}"
            )
    return out
