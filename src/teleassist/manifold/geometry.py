r"""Riemannian geometry of R^n x S^3 for hand poses: exponential and logarithmic maps, parallel transport.

Orientations are unit quaternions in Pinocchio's order ``(x, y, z, w)``. ``q`` and ``-q`` are the same
rotation (S^3 double covers SO(3)): every map here picks the representative of the second argument on
the first's hemisphere, so distances are rotation angles in [0, pi] and the sign of a stored quaternion
never matters.

**Tangent coordinates.** A tangent vector at ``q`` is a rotation vector ``omega`` in R^3 [rad],
expressed in the *world* frame (Pinocchio's LOCAL_WORLD_ALIGNED convention, the frame angular
velocities [rad/s] and accelerations [rad/s^2] of the hands are given in):

.. math::  \mathrm{Exp}_q(\omega) = \exp(\omega) \otimes q, \qquad
           \mathrm{Log}_q(p) = \log(p \otimes q^{-1}),

with ``exp`` and ``log`` the quaternion maps of the rotation vector. On S^3 embedded in R^4 this is the
sphere's exponential map with the tangent vector ``u = (1/2) [omega; 0] (x) q`` (orthogonal to ``q``,
``|u| = |omega| / 2``): the geodesic distance on S^3 is half the rotation angle, and Calinon's
(IEEE RAM 2020) S^3 formulas ``Exp_x(u) = x cos|u| + u sin|u| / |u|``, ``Log_x(y) = arccos(x.y) (y -
(x.y) x) / |y - (x.y) x|`` give the same points (``tests/test_manifold.py`` checks it to 1e-10).
World coordinates make a frame act on them as on positions: a frame rotation ``o`` maps ``q`` to
``o (x) q`` and ``omega`` to ``R(o) omega``.

**Parallel transport** along the geodesic from ``q`` to ``p = Exp_q(omega)`` (Levi-Civita connection of
the bi-invariant metric, which in world coordinates obeys ``v' = (1/2) omega x v``):

.. math::  \Gamma_{q \to p}(v) = R(\exp(\omega / 2))\, v,

a rotation by half the relative rotation; it equals the sphere's closed form
``Gamma(u) = u - <p, u> / (1 + <q, p>) (q + p)`` in the embedding and keeps inner products.

On R^n the maps are ``Exp_x(u) = x + u``, ``Log_x(y) = y - x`` and transport is the identity.

Everything is vectorised over leading axes (numpy broadcasting), arrays in, arrays out; Pinocchio's
``exp3``/``log3`` do one rotation per call, so the batched closed forms are written here and checked
against them in the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = [
    "Euclidean",
    "Manifold",
    "S3",
    "quat_conjugate",
    "quat_exp",
    "quat_log",
    "quat_multiply",
    "quat_to_matrix",
    "quat_from_matrix",
    "quat_normalize",
]

_SMALL = 1e-6  # below this |v| (half-angle sine) the series forms are used (error < 1e-17)


# ---------------------------------------------------------------------------------------------------
# Quaternion algebra, (x, y, z, w), vectorised over leading axes
# ---------------------------------------------------------------------------------------------------


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a (x) b`` of quaternions (..., 4) in (x, y, z, w) order."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """``q^-1`` of unit quaternions (..., 4): ``(-x, -y, -z, w)``."""
    q = np.asarray(q, float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_normalize(q: np.ndarray, name: str = "q") -> np.ndarray:
    """Unit quaternions (..., 4) from nonzero 4-vectors (raises :class:`InputError` naming ``name``)."""
    q = np.asarray(q, float)
    if q.shape[-1:] != (4,):
        raise InputError(f"{name}: expected quaternions (..., 4) in (x, y, z, w) order, got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise InputError(f"{name}: quaternions must be finite and nonzero")
    return q / n


def quat_exp(omega: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) of the rotation vector ``omega`` (..., 3) [rad]: ``[sin(θ/2) ω/θ, cos(θ/2)]``."""
    omega = np.asarray(omega, float)
    theta = np.linalg.norm(omega, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = half < _SMALL
    safe = np.where(small, 1.0, theta)
    # sin(θ/2)/θ, with its series 1/2 - θ²/48 for small angles
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / safe)
    return np.concatenate([k * omega, np.cos(half)], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) [rad] of quaternions (..., 4), angle in [0, pi] (the sign of q is irrelevant)."""
    q = np.asarray(q, float)
    v, w = q[..., :3], q[..., 3:]
    sgn = np.where(w < 0.0, -1.0, 1.0)  # the representative with w >= 0: angle <= pi
    v, w = sgn * v, sgn * w
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    small = s < _SMALL
    safe_s = np.where(small, 1.0, s)
    safe_w = np.where(small, w, 1.0)
    # 2 atan2(s, w) / s, with its series (2/w)(1 - s²/(3w²)) for small s (then w ~ 1)
    k = np.where(small, 2.0 / safe_w * (1.0 - s * s / (3.0 * safe_w * safe_w)), 2.0 * np.arctan2(s, w) / safe_s)
    return k * v


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    q = np.asarray(q, float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), ``w >= 0``, of rotation matrices (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, float)
    lead = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    out = np.empty((Rf.shape[0], 4))
    for n, M in enumerate(Rf):
        tr = np.trace(M)
        cand = np.array([M[0, 0], M[1, 1], M[2, 2], tr])
        i = int(np.argmax(cand))
        if i == 3:
            w = 0.5 * np.sqrt(1.0 + tr)
            out[n] = [(M[2, 1] - M[1, 2]) / (4 * w), (M[0, 2] - M[2, 0]) / (4 * w), (M[1, 0] - M[0, 1]) / (4 * w), w]
        else:
            j, k = (i + 1) % 3, (i + 2) % 3
            qi = 0.5 * np.sqrt(1.0 + M[i, i] - M[j, j] - M[k, k])
            q = np.empty(4)
            q[i] = qi
            q[j] = (M[j, i] + M[i, j]) / (4 * qi)
            q[k] = (M[k, i] + M[i, k]) / (4 * qi)
            q[3] = (M[k, j] - M[j, k]) / (4 * qi)
            out[n] = q
    out *= np.where(out[:, 3:] < 0, -1.0, 1.0)
    return out.reshape(lead + (4,))


def _rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", R, v)


# ---------------------------------------------------------------------------------------------------
# Manifolds
# ---------------------------------------------------------------------------------------------------


class Manifold:
    """A product of components (R^n and S^3); points and tangent vectors are concatenations.

    ``point_dim``: size of a stored point; ``tangent_dim``: size of a tangent vector. A single
    :class:`Euclidean` or :class:`S3` is a manifold of one component. Methods broadcast over leading axes.
    """

    def __init__(self, *components: Manifold) -> None:
        parts: list[Manifold] = []
        for c in components:
            if not isinstance(c, Manifold):
                raise InputError(f"components: expected Euclidean or S3, got {type(c).__name__}")
            parts.extend(c.components)
        if not parts:
            raise InputError("components: a manifold needs at least one component")
        self._components = tuple(parts)
        p = np.cumsum([0] + [c.point_dim for c in parts])
        t = np.cumsum([0] + [c.tangent_dim for c in parts])
        self._point_slices = tuple(slice(int(a), int(b)) for a, b in zip(p[:-1], p[1:]))
        self._tangent_slices = tuple(slice(int(a), int(b)) for a, b in zip(t[:-1], t[1:]))

    # -- structure ----------------------------------------------------------------------------------
    @property
    def components(self) -> tuple[Manifold, ...]:
        return self._components

    @property
    def point_dim(self) -> int:
        return self._point_slices[-1].stop

    @property
    def tangent_dim(self) -> int:
        return self._tangent_slices[-1].stop

    @property
    def point_slices(self) -> tuple[slice, ...]:
        return self._point_slices

    @property
    def tangent_slices(self) -> tuple[slice, ...]:
        return self._tangent_slices

    def __repr__(self) -> str:
        return " x ".join(repr(c) for c in self._components)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Manifold) and repr(self) == repr(other)

    def __hash__(self) -> int:
        return hash(repr(self))

    def _parts(self, x: np.ndarray, name: str, tangent: bool = False):
        x = np.asarray(x, float)
        n = self.tangent_dim if tangent else self.point_dim
        if x.shape[-1:] != (n,):
            kind = "tangent vectors" if tangent else "points"
            raise InputError(f"{name}: expected {kind} of size {n} on {self!r}, got shape {x.shape}")
        sl = self._tangent_slices if tangent else self._point_slices
        return [x[..., s] for s in sl]

    # -- maps ---------------------------------------------------------------------------------------
    def exp(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``Exp_x(u)``: the point reached from ``x`` along the geodesic of initial velocity ``u``."""
        xs, us = self._parts(x, "x"), self._parts(u, "u", tangent=True)
        return np.concatenate([c.exp(a, b) for c, a, b in zip(self._components, xs, us)], axis=-1)

    def log(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``Log_x(y)``: the tangent vector at ``x`` pointing to ``y`` (shortest geodesic)."""
        xs, ys = self._parts(x, "x"), self._parts(y, "y")
        return np.concatenate([c.log(a, b) for c, a, b in zip(self._components, xs, ys)], axis=-1)

    def transport_matrix(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Matrix (..., n_t, n_t) of the parallel transport ``T_x -> T_y`` along the geodesic (block diagonal)."""
        xs, ys = self._parts(x, "x"), self._parts(y, "y")
        lead = np.broadcast_shapes(np.shape(x)[:-1], np.shape(y)[:-1])
        G = np.zeros(lead + (self.tangent_dim, self.tangent_dim))
        for c, s, a, b in zip(self._components, self._tangent_slices, xs, ys):
            G[..., s, s] = c.transport_matrix(a, b)
        return G

    def transport(self, x: np.ndarray, y: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Parallel transport of ``v`` in ``T_x`` to ``T_y`` along the geodesic."""
        return _rotate(self.transport_matrix(x, y), np.asarray(v, float))

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Geodesic distance ``|Log_x(y)|`` (rotation angles [rad] for S^3, metres for positions)."""
        return np.linalg.norm(self.log(x, y), axis=-1)

    def project(self, x: np.ndarray, name: str = "x") -> np.ndarray:
        """Points made valid (quaternions normalised); raises :class:`InputError` for NaN or zero quaternions."""
        xs = self._parts(x, name)
        return np.concatenate([c.project(a, name) for c, a in zip(self._components, xs)], axis=-1)

    def identity(self) -> np.ndarray:
        """The origin: zeros for R^n, the identity rotation ``(0, 0, 0, 1)`` for S^3."""
        return np.concatenate([c.identity() for c in self._components])

    def mean(self, X: np.ndarray, weights: np.ndarray | None = None, x0: np.ndarray | None = None,
             tol: float = 1e-12, max_iter: int = 100) -> np.ndarray:
        """Weighted Fréchet (Karcher) mean of points ``X (N, n_p)``: iterate ``x <- Exp_x(sum_n w_n Log_x(X_n))``
        from ``x0`` (default: the first point) until the step is below ``tol``."""
        X = self.project(X, "X")
        w = np.full(X.shape[0], 1.0 / X.shape[0]) if weights is None else np.asarray(weights, float)
        w = w / w.sum()
        x = X[0] if x0 is None else np.asarray(x0, float)
        for _ in range(max_iter):
            step = w @ self.log(x, X)
            x = self.exp(x, step)
            if np.linalg.norm(step) < tol:
                break
        return x


class Euclidean(Manifold):
    """R^n: ``Exp_x(u) = x + u``, ``Log_x(y) = y - x``, identity transport (positions [m], time [s], velocities)."""

    def __init__(self, n: int = 3) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"Euclidean: n: expected a positive integer, got {n!r}")
        self.n = int(n)
        self._components = (self,)
        self._point_slices = (slice(0, self.n),)
        self._tangent_slices = (slice(0, self.n),)

    def __repr__(self) -> str:
        return f"R{self.n}"

    def exp(self, x, u):
        return np.asarray(x, float) + np.asarray(u, float)

    def log(self, x, y):
        return np.asarray(y, float) - np.asarray(x, float)

    def transport_matrix(self, x, y):
        lead = np.broadcast_shapes(np.shape(x)[:-1], np.shape(y)[:-1])
        return np.broadcast_to(np.eye(self.n), lead + (self.n, self.n)).copy()

    def project(self, x, name="x"):
        x = np.asarray(x, float)
        if not np.all(np.isfinite(x)):
            raise InputError(f"{name}: contains NaN or inf")
        return x

    def identity(self):
        return np.zeros(self.n)


class S3(Manifold):
    """Unit quaternions (x, y, z, w) with world rotation-vector tangent coordinates (module docstring)."""

    def __init__(self) -> None:
        self._components = (self,)
        self._point_slices = (slice(0, 4),)
        self._tangent_slices = (slice(0, 3),)

    def __repr__(self) -> str:
        return "S3"

    def exp(self, q, omega):
        return quat_multiply(quat_exp(omega), q)

    def log(self, q, p):
        return quat_log(quat_multiply(p, quat_conjugate(q)))

    def transport_matrix(self, q, p):
        return quat_to_matrix(quat_exp(0.5 * self.log(q, p)))

    def project(self, x, name="x"):
        return quat_normalize(x, name)

    def identity(self):
        return np.array([0.0, 0.0, 0.0, 1.0])


def pose_manifold(n_hands: int = 1, time: bool = False, velocities: bool = False) -> Manifold:
    """The manifold of ``[t?; (p_h, q_h) per hand; (v_h, omega_h) per hand?]``: R^1? x (R^3 x S^3)^H x R^{6H}?.

    Points: ``[t, p_1, q_1, ..., p_H, q_H, v_1, w_1, ..., v_H, w_H]`` ([s], [m], quaternion, [m/s], [rad/s]);
    tangent vectors ``[dt, dp_1, dtheta_1, ..., dv, dw]``.
    """
    parts: list[Manifold] = [Euclidean(1)] if time else []
    for _ in range(int(n_hands)):
        parts += [Euclidean(3), S3()]
    if velocities:
        parts.append(Euclidean(6 * int(n_hands)))
    return Manifold(*parts)


@dataclass(frozen=True)
class Role:
    """What a frame does to one manifold component: ``"time"`` (nothing), ``"position"`` (R x + p),
    ``"orientation"`` (o (x) q), ``"vector"`` (R v: velocities, angular velocities; R^3 blocks)."""

    kind: str

    def __post_init__(self) -> None:
        if self.kind not in ("time", "position", "orientation", "vector"):
            raise InputError(f"role: expected time, position, orientation or vector, got {self.kind!r}")


def default_roles(manifold: Manifold) -> list[str]:
    """Roles of the components by their kind: R^1 -> time, R^3 -> position, S^3 -> orientation, R^n with
    n a larger multiple of 3 -> vectors (velocities, rotated only). Give roles explicitly otherwise."""
    roles = []
    for c in manifold.components:
        if isinstance(c, S3):
            roles.append("orientation")
        elif c.tangent_dim == 1:
            roles.append("time")
        elif c.tangent_dim == 3:
            roles.append("position")
        elif c.tangent_dim % 3 == 0:
            roles.append("vector")
        else:
            raise InputError(f"roles: cannot guess the role of component {c!r}; give roles explicitly")
    return roles


def check_roles(manifold: Manifold, roles: Sequence[str] | None) -> list[str]:
    roles = default_roles(manifold) if roles is None else [Role(r).kind for r in roles]
    if len(roles) != len(manifold.components):
        raise InputError(f"roles: {len(roles)} roles for {len(manifold.components)} components of {manifold!r}")
    for c, r in zip(manifold.components, roles):
        if (r == "orientation") != isinstance(c, S3):
            raise InputError(f"roles: {r!r} does not fit component {c!r}")
        if r == "position" and c.tangent_dim != 3:
            raise InputError(f"roles: 'position' needs R3, got {c!r}")
        if r == "vector" and c.tangent_dim % 3:
            raise InputError(f"roles: 'vector' needs R^(3k), got {c!r}")
    return roles
