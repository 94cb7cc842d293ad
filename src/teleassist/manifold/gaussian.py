r"""Gaussians on a manifold, their product, and frames that move them (Calinon, IEEE RAM 2020).

A :class:`ManifoldGaussian` ``N_M(mu, Sigma)`` has its mean ``mu`` on the manifold and its covariance
``Sigma`` in the tangent space at ``mu`` (tangent coordinates of :mod:`.geometry`: metres for positions,
radians for rotation vectors): its density at ``x`` is ``N(Log_mu(x) | 0, Sigma)``.

**Product** (:func:`product`), the iterative tangent-space method: from a start ``x`` (the first mean),

.. math::  u_i = \mathrm{Log}_x(\mu_i),\quad \tilde\Sigma_i = \Gamma_{\mu_i \to x} \Sigma_i \Gamma_{\mu_i \to x}^T,
           \quad \Lambda = \sum_i \tilde\Sigma_i^{-1},\quad \Delta = \Lambda^{-1} \sum_i \tilde\Sigma_i^{-1} u_i,
           \quad x \leftarrow \mathrm{Exp}_x(\Delta),

repeated until ``|Delta| < tol`` (the convergence criterion: the tangent-space update, in the tangent
coordinates' units), the result ``N_M(x, Lambda^-1)``. On R^n it is Appendix I's product in one step;
with equal means it is the Euclidean product of the transported covariances in the tangent space.

**Frames** (:class:`ManifoldFrame`): a pose acts on each component by its role -- positions
``A x + b``, orientations ``o (x) q``, vectors (velocities) ``A v``, time unchanged -- and on tangent
vectors at any point by the block-diagonal ``J = blockdiag(1, A, R(o), A, ...)`` (world rotation
vectors rotate with the frame), so ``N_M(mu, Sigma)`` seen in the frame is ``N_M(F(mu), J Sigma J^T)``
in the world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..gauss import check_covariance, check_finite, inv_spd
from .geometry import Manifold, check_roles, quat_conjugate, quat_from_matrix, quat_multiply, quat_normalize, quat_to_matrix

__all__ = ["ManifoldFrame", "ManifoldGaussian", "ProductResult", "log_density", "product"]

_LOG_2PI = np.log(2.0 * np.pi)


def log_density(U: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``log N(U | 0, Sigma)`` for tangent vectors ``U (..., N, n)`` and ``covs (..., n, n)``: (..., N)."""
    L = np.linalg.cholesky(covs)
    n = U.shape[-1]
    L_inv = np.linalg.solve(L, np.broadcast_to(np.eye(n), L.shape))
    Z = U @ np.swapaxes(L_inv, -1, -2)  # rows L^-1 u
    maha = np.sum(Z * Z, axis=-1)
    log_det = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * (maha + log_det[..., None] + n * _LOG_2PI)


class ManifoldGaussian:
    """``N_M(mean, cov)``: mean on ``manifold`` (point), covariance (tangent_dim, tangent_dim) at the mean."""

    __slots__ = ("manifold", "mean", "cov")

    def __init__(self, manifold: Manifold, mean: np.ndarray, cov: np.ndarray) -> None:
        if not isinstance(manifold, Manifold):
            raise InputError(f"manifold: expected a Manifold, got {type(manifold).__name__}")
        self.manifold = manifold
        mean = manifold.project(check_finite(mean, "mean").reshape(-1), "mean")
        cov = check_covariance(cov, "cov")
        if cov.shape != (manifold.tangent_dim,) * 2:
            raise InputError(f"cov: expected ({manifold.tangent_dim}, {manifold.tangent_dim}) on {manifold!r}, got {cov.shape}")
        self.mean = mean
        self.cov = cov

    def __repr__(self) -> str:
        return f"ManifoldGaussian({self.manifold!r}, mean={np.array2string(self.mean, precision=4)})"

    def logpdf(self, x: np.ndarray) -> np.ndarray | float:
        """``log N(Log_mu(x) | 0, Sigma)`` at points ``x`` (n_p,) or (N, n_p)."""
        X = np.atleast_2d(np.asarray(x, float))
        U = self.manifold.log(self.mean, X)
        out = log_density(U, self.cov)
        return float(out[0]) if np.ndim(x) == 1 else out

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws ``Exp_mu(L z)``, ``z ~ N(0, I)``, shape (n, point_dim)."""
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        z = rng.standard_normal((int(n), self.manifold.tangent_dim)) @ np.linalg.cholesky(self.cov).T
        return self.manifold.exp(self.mean, z)

    def transported_cov(self, x: np.ndarray) -> np.ndarray:
        """The covariance parallel-transported from ``T_mu`` to ``T_x``: ``Gamma Sigma Gamma^T``."""
        G = self.manifold.transport_matrix(self.mean, x)
        return G @ self.cov @ G.T


@dataclass(frozen=True)
class ProductResult:
    """A product's Gaussian, the number of iterations and whether ``|Delta| < tol`` was reached."""

    gaussian: ManifoldGaussian
    n_iter: int
    converged: bool
    step_norms: tuple[float, ...]


def product(gaussians: Sequence[ManifoldGaussian], tol: float = 1e-10, max_iter: int = 50,
            x0: np.ndarray | None = None) -> ProductResult:
    """Product of Gaussians on one manifold by the iterative tangent-space method (module docstring).

    ``tol``: stop when the update's norm ``|Delta|`` (tangent units) is below it; ``max_iter`` caps the
    iterations (``converged`` says whether the criterion was met). ``x0``: start (default: first mean).
    """
    gs = list(gaussians)
    if not gs:
        raise InputError("product: needs at least one Gaussian")
    M = gs[0].manifold
    for k, g in enumerate(gs):
        if not isinstance(g, ManifoldGaussian) or g.manifold != M:
            raise InputError(f"product: argument {k} is not a ManifoldGaussian on {M!r}")
    mus = np.stack([g.mean for g in gs])
    covs = np.stack([g.cov for g in gs])
    x = mus[0].copy() if x0 is None else M.project(np.asarray(x0, float), "x0")
    steps = []
    converged = False
    Lam = None
    for it in range(1, max_iter + 1):
        U = M.log(x, mus)  # (I, n)
        G = M.transport_matrix(mus, x)  # (I, n, n)
        P = inv_spd(G @ covs @ np.swapaxes(G, -1, -2), "transported covariances")
        Lam = P.sum(axis=0)
        delta = np.linalg.solve(Lam, np.einsum("inm,im->n", P, U))
        x = M.exp(x, delta)
        steps.append(float(np.linalg.norm(delta)))
        if steps[-1] < tol:
            converged = True
            break
    # covariance at the final point (one more linearisation: the update was below tol)
    G = M.transport_matrix(mus, x)
    Lam = inv_spd(G @ covs @ np.swapaxes(G, -1, -2), "transported covariances").sum(axis=0)
    return ProductResult(ManifoldGaussian(M, x, inv_spd(Lam, "sum of precisions")), it, converged, tuple(steps))


class ManifoldFrame:
    """A frame (pose) acting on points of ``manifold`` by the components' roles (module docstring).

    Parameters
    ----------
    manifold : the manifold of the points.
    A : (3, 3) linear part for positions and vectors (a rotation, or any invertible matrix as in pbdlib).
    b : (3,) translation of positions [m].
    orientation : (4,) unit quaternion (x, y, z, w) rotating orientations; default: that of ``A``
        (which must then be a rotation).
    roles : the components' roles (default :func:`~.geometry.default_roles`).
    """

    __slots__ = ("manifold", "A", "A_inv", "b", "orientation", "roles", "name", "_J", "_J_inv")

    def __init__(self, manifold: Manifold, A: np.ndarray, b: np.ndarray, orientation: np.ndarray | None = None,
                 roles: Sequence[str] | None = None, name: str = "frame") -> None:
        self.name = str(name)
        self.manifold = manifold
        self.roles = check_roles(manifold, roles)
        A = check_finite(A, f"frame {self.name!r}: A")
        b = check_finite(b, f"frame {self.name!r}: b").reshape(-1)
        if A.shape != (3, 3) or b.shape != (3,):
            raise InputError(f"frame {self.name!r}: expected A (3, 3) and b (3,), got {A.shape}, {b.shape}")
        if abs(np.linalg.det(A)) < 1e-12:
            raise InputError(f"frame {self.name!r}: A is singular")
        if orientation is None:
            if not np.allclose(A.T @ A, np.eye(3), atol=1e-8) or np.linalg.det(A) < 0:
                raise InputError(f"frame {self.name!r}: A is not a rotation; give the orientation quaternion")
            orientation = quat_from_matrix(A)
        self.A = A.copy()
        self.A_inv = np.linalg.inv(A)
        self.b = b.copy()
        self.orientation = quat_normalize(np.asarray(orientation, float).reshape(4), f"frame {self.name!r}: orientation")
        R = quat_to_matrix(self.orientation)
        n = manifold.tangent_dim
        J = np.eye(n)
        for role, s in zip(self.roles, manifold.tangent_slices):
            if role in ("position", "vector"):
                for k in range(s.start, s.stop, 3):
                    J[k : k + 3, k : k + 3] = A
            elif role == "orientation":
                J[s, s] = R
        self._J = J
        self._J_inv = np.linalg.inv(J)

    @classmethod
    def from_pose(cls, manifold: Manifold, R: np.ndarray, p: np.ndarray | None = None, roles: Sequence[str] | None = None,
                  name: str = "frame") -> ManifoldFrame:
        """Frame of a rigid pose (rotation ``R`` (3, 3), translation ``p`` [m]) or an object with
        ``.rotation``/``.translation`` (``pinocchio.SE3``; then ``p`` is omitted)."""
        if hasattr(R, "rotation"):
            R, p = np.asarray(R.rotation, float), np.asarray(R.translation, float)
        if p is None:
            raise InputError("p: the translation is missing")
        return cls(manifold, R, p, None, roles, name)

    @classmethod
    def identity(cls, manifold: Manifold, roles: Sequence[str] | None = None, name: str = "world") -> ManifoldFrame:
        return cls(manifold, np.eye(3), np.zeros(3), np.array([0.0, 0, 0, 1]), roles, name)

    @property
    def tangent_map(self) -> np.ndarray:
        """``J``: tangent vectors seen in the frame -> world tangent vectors (at the mapped point)."""
        return self._J

    def __repr__(self) -> str:
        return f"ManifoldFrame({self.name!r}, {self.manifold!r})"

    def _apply(self, X: np.ndarray, inverse: bool) -> np.ndarray:
        X = np.array(self.manifold.project(X, "X"), float)
        o = quat_conjugate(self.orientation) if inverse else self.orientation
        for role, s in zip(self.roles, self.manifold.point_slices):
            part = X[..., s]
            if role == "position":
                X[..., s] = (part - self.b) @ self.A_inv.T if inverse else part @ self.A.T + self.b
            elif role == "vector":
                M = self.A_inv if inverse else self.A
                X[..., s] = (part.reshape(part.shape[:-1] + (-1, 3)) @ M.T).reshape(part.shape)
            elif role == "orientation":
                X[..., s] = quat_multiply(o, part)
        return X

    def to_world(self, X: np.ndarray) -> np.ndarray:
        """World points of points ``X (..., n_p)`` seen in the frame."""
        return self._apply(X, inverse=False)

    def from_world(self, X: np.ndarray) -> np.ndarray:
        """Points seen in the frame of world points ``X (..., n_p)``."""
        return self._apply(X, inverse=True)

    def gaussian_to_world(self, g: ManifoldGaussian) -> ManifoldGaussian:
        """``N_M(F(mu), J Sigma J^T)``."""
        return ManifoldGaussian(self.manifold, self.to_world(g.mean), self._J @ g.cov @ self._J.T)

    def precision_to_world(self, cov: np.ndarray) -> np.ndarray:
        """Exact world precision ``(J Sigma J^T)^-1 = J^-T Sigma^-1 J^-1`` of covariance(s) (..., n, n)."""
        return np.swapaxes(self._J_inv, -1, -2) @ inv_spd(cov, "cov") @ self._J_inv
