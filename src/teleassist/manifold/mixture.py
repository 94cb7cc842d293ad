r"""EM for Gaussian mixtures on a manifold, and the Riemannian TP-GMM (Calinon, IEEE RAM 2020).

Data observed in P frames at once, ``X (P, N, n_p)`` (points on the manifold; P = 1 for a plain GMM).
Component k has one :class:`~.gaussian.ManifoldGaussian` ``N_M(mu_k^(j), Sigma_k^(j))`` per frame and,
as in the Euclidean tensor GMM, the E-step multiplies the frames' likelihoods:

.. math::  h_{k,n} \propto \pi_k \prod_j N(\mathrm{Log}_{\mu_k^{(j)}}(X^{(j)}_n) \mid 0, \Sigma_k^{(j)}).

M-step, per frame and component, with the normalised responsibilities ``w_n = h_{k,n} / sum_n h_{k,n}``:
the weighted Fréchet mean by the Gauss-Newton iteration
``mu <- Exp_mu(sum_n w_n Log_mu(X_n))`` (until the step is below ``mean_tol``), then
``Sigma = sum_n w_n u_n u_n^T + diag(reg)`` with ``u_n = Log_mu(X_n)`` at the new mean (``reg`` a number,
or one per tangent coordinate since they carry different units: m², rad², (m/s)², (rad/s)²).

On a curved manifold the Fréchet mean is not exactly the maximiser of the expected complete-data
log-likelihood ``Q`` (the log-map's Jacobian is not the identity away from the mean), so the update is
guarded as a generalised EM step: it is kept only if its ``Q`` is at least that of the old mean with its
own optimal covariance; otherwise the old mean is kept with that covariance. ``Q`` therefore never
decreases, and neither does the likelihood (beyond round-off and the effect of ``reg``):
``tests/test_manifold.py`` checks it on generated data with a known answer.

Initialisation: pbdlib's k-bins (each demonstration cut into K time bins, edges
``round(linspace(1, T, K+1))``), a component's mean the Fréchet mean of its bins, its covariance their
(N-1)-normalised scatter in the tangent space there. Convergence: the mean log-likelihood per sample
improves by less than ``tol`` after ``min_iter`` iterations, or ``max_iter``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ..errors import InputError
from ..gauss import check_finite
from ..learn.gmm import FittedEM
from .gaussian import ManifoldFrame, ManifoldGaussian, log_density, product
from .geometry import Manifold

__all__ = [
    "ManifoldDemonstration",
    "ManifoldEMResult",
    "ManifoldGMM",
    "ManifoldTPGMM",
    "em_manifold",
    "init_kbins_manifold",
    "weighted_means",
]


@dataclass
class ManifoldEMResult:
    """Parameters and diagnostics of a manifold EM fit."""

    priors: np.ndarray  # (K,)
    means: np.ndarray  # (P, K, n_p) points
    covariances: np.ndarray  # (P, K, n, n) in the tangent space at each mean
    log_likelihood: np.ndarray  # (n_iter + 1,) mean log-likelihood per sample
    responsibilities: np.ndarray  # (K, N)
    n_iter: int
    converged: bool
    n_guarded: int  # M-steps where the Fréchet mean was rejected by the GEM guard


def weighted_means(M: Manifold, X: np.ndarray, W: np.ndarray, x0: np.ndarray, tol: float = 1e-12,
                   max_iter: int = 50) -> np.ndarray:
    """Weighted Fréchet means of ``X (P, N, n_p)`` for weights ``W (K, N)`` (rows sum to 1), from
    ``x0 (P, K, n_p)``: returns (P, K, n_p). Gauss-Newton ``x <- Exp_x(sum_n w_n Log_x(X_n))``."""
    x = np.array(x0, float)
    for _ in range(max_iter):
        U = M.log(x[:, :, None, :], X[:, None, :, :])  # (P, K, N, n)
        step = np.einsum("kn,pkni->pki", W, U)
        x = M.exp(x, step)
        if np.max(np.linalg.norm(step, axis=-1)) < tol:
            break
    return x


def _scatter(M: Manifold, X: np.ndarray, W: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent vectors ``U (P, K, N, n)`` at ``mu`` and the weighted scatter ``sum_n w_n u_n u_n^T (P, K, n, n)``."""
    U = M.log(mu[:, :, None, :], X[:, None, :, :])
    S = np.einsum("kn,pkni,pknj->pkij", W, U, U)
    return U, 0.5 * (S + np.swapaxes(S, -1, -2))


def _expected_loglik(U: np.ndarray, W: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``sum_n w_n log N(u_n | 0, Sigma)`` per frame and component: (P, K)."""
    return np.einsum("kn,pkn->pk", W, log_density(U, covs))


def _reg_matrix(reg, n: int) -> np.ndarray:
    r = np.asarray(reg, float)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,) or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InputError(f"reg: expected a non-negative number or {n} of them (one per tangent coordinate), got {reg!r}")
    return np.diag(r)


def init_kbins_manifold(M: Manifold, X: np.ndarray, lengths: Sequence[int], n_components: int,
                        reg: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pbdlib's k-bins initialisation on the manifold (module docstring): ``(priors (K,), means
    (P, K, n_p), covs (P, K, n, n))``."""
    K = int(n_components)
    lengths = [int(n) for n in lengths]
    P, N, _ = X.shape
    if sum(lengths) != N:
        raise InputError(f"lengths: sum {sum(lengths)} does not match the {N} samples")
    W = np.zeros((K, N))
    start = 0
    for T in lengths:
        if T < K + 1:
            raise InputError(f"lengths: a demonstration of {T} samples cannot be cut into {K} bins")
        edges = np.floor(np.linspace(1, T, K + 1) + 0.5).astype(int) - 1
        for k in range(K):
            W[k, start + edges[k] : start + edges[k + 1] + 1] = 1.0
        start += T
    counts = W.sum(axis=1)
    Wn = W / counts[:, None]
    first = np.argmax(W > 0, axis=1)  # a bin's first sample starts its mean iteration
    means = weighted_means(M, X, Wn, X[:, first, :])
    _, S = _scatter(M, X, Wn, means)
    n = M.tangent_dim
    covs = S * (counts / (counts - 1))[None, :, None, None] + _reg_matrix(reg, n)
    return counts / counts.sum(), means, covs


def _e_step(M: Manifold, X: np.ndarray, priors: np.ndarray, means: np.ndarray, covs: np.ndarray):
    U = M.log(means[:, :, None, :], X[:, None, :, :])  # (P, K, N, n)
    with np.errstate(divide="ignore"):
        log_joint = np.log(priors)[:, None] + log_density(U, covs).sum(axis=0)  # (K, N)
    log_norm = logsumexp(log_joint, axis=0)
    return np.exp(log_joint - log_norm), float(np.mean(log_norm))


def em_manifold(M: Manifold, X: np.ndarray, priors: np.ndarray, means: np.ndarray, covs: np.ndarray,
                reg: float | np.ndarray = 1e-8, tol: float = 1e-6, min_iter: int = 5, max_iter: int = 100,
                mean_tol: float = 1e-12) -> ManifoldEMResult:
    """EM for a (tensor) GMM on the manifold from initial parameters (module docstring)."""
    X = M.project(check_finite(X, "data"), "data")
    if X.ndim != 3:
        raise InputError(f"data: expected shape (P, N, n_p), got {X.shape}")
    P, N, _ = X.shape
    priors = np.array(priors, float)
    means = np.array(means, float)
    covs = np.array(covs, float)
    reg_I = _reg_matrix(reg, M.tangent_dim)
    gamma, ll = _e_step(M, X, priors, means, covs)
    history = [ll]
    converged = False
    n_guarded = 0
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        Nk = gamma.sum(axis=1)
        alive = Nk > 1e-12 * N
        priors = Nk / N
        W = gamma[alive] / Nk[alive, None]
        old = means[:, alive]
        new = weighted_means(M, X, W, old, tol=mean_tol)
        U_new, S_new = _scatter(M, X, W, new)
        U_old, S_old = _scatter(M, X, W, old)
        C_new, C_old = S_new + reg_I, S_old + reg_I
        keep_new = _expected_loglik(U_new, W, C_new) >= _expected_loglik(U_old, W, C_old)
        n_guarded += int(np.sum(~keep_new))
        means[:, alive] = np.where(keep_new[..., None], new, old)
        covs[:, alive] = np.where(keep_new[..., None, None], C_new, C_old)
        gamma, ll = _e_step(M, X, priors, means, covs)
        history.append(ll)
        if n_iter >= min_iter and history[-1] - history[-2] < tol:
            converged = True
            break
    return ManifoldEMResult(priors, means, covs, np.array(history), gamma, n_iter, converged, n_guarded)


class _Settings(FittedEM):
    def __init__(self, manifold: Manifold, n_components: int, reg: float = 1e-8, tol: float = 1e-6,
                 min_iter: int = 5, max_iter: int = 100) -> None:
        if not isinstance(manifold, Manifold):
            raise InputError(f"manifold: expected a Manifold, got {type(manifold).__name__}")
        if isinstance(n_components, bool) or int(n_components) != n_components or n_components < 1:
            raise InputError(f"n_components: expected a positive integer, got {n_components!r}")
        _reg_matrix(reg, manifold.tangent_dim if isinstance(manifold, Manifold) else 1)
        if min_iter < 0 or max_iter < 1 or min_iter > max_iter:
            raise InputError(f"min_iter, max_iter: expected 0 <= min_iter <= max_iter, got {min_iter}, {max_iter}")
        self.manifold = manifold
        self.n_components = int(n_components)
        self.reg = float(reg) if np.ndim(reg) == 0 else np.asarray(reg, float).copy()
        self.tol = float(tol)
        self.min_iter = int(min_iter)
        self.max_iter = int(max_iter)
        self._result: ManifoldEMResult | None = None



class ManifoldGMM(_Settings):
    """A GMM on a manifold: ``ManifoldGMM(manifold, K, reg=1e-8, tol=1e-6, min_iter=5, max_iter=100)``,
    ``fit(X (N, n_p), lengths=None, init=None)`` (``init``: ``(priors, means (K, n_p), covs (K, n, n))``,
    default k-bins over ``lengths``). After fitting: ``priors``, ``means``, ``covariances``,
    ``log_likelihood``, ``responsibilities``, ``component(k)``."""

    def fit(self, X: np.ndarray, lengths: Sequence[int] | None = None, init=None) -> ManifoldGMM:
        X = self.manifold.project(check_finite(X, "X"), "X")
        if X.ndim != 2:
            raise InputError(f"X: expected shape (N, n_p), got {X.shape}")
        data = X[None]
        if init is None:
            p0 = init_kbins_manifold(self.manifold, data, [X.shape[0]] if lengths is None else lengths,
                                     self.n_components, self.reg)
        else:
            pri, mu, cov = init
            p0 = (np.asarray(pri, float), np.asarray(mu, float)[None], np.asarray(cov, float)[None])
        self._result = em_manifold(self.manifold, data, *p0, reg=self.reg, tol=self.tol,
                                   min_iter=self.min_iter, max_iter=self.max_iter)
        return self

    @property
    def means(self) -> np.ndarray:
        return self._fitted().means[0]

    @property
    def covariances(self) -> np.ndarray:
        return self._fitted().covariances[0]

    def component(self, k: int) -> ManifoldGaussian:
        return ManifoldGaussian(self.manifold, self.means[k], self.covariances[k])


@dataclass(frozen=True)
class ManifoldDemonstration:
    """One demonstration on a manifold: time stamps ``t (T,)`` [s], points ``points (T, n_p)`` and the P
    :class:`~.gaussian.ManifoldFrame` objects (static) it was observed in."""

    t: np.ndarray
    points: np.ndarray
    frames: tuple[ManifoldFrame, ...]
    name: str = "demo"

    def __post_init__(self) -> None:
        t = check_finite(self.t, f"{self.name}: t").reshape(-1)
        if t.size < 2 or np.any(np.diff(t) <= 0):
            raise InputError(f"{self.name}: t: needs at least 2 strictly increasing time stamps")
        frames = tuple(self.frames)
        if not frames or not all(isinstance(f, ManifoldFrame) for f in frames):
            raise InputError(f"{self.name}: frames: expected at least one ManifoldFrame")
        M = frames[0].manifold
        pts = M.project(check_finite(self.points, f"{self.name}: points"), f"{self.name}: points")
        if pts.shape != (t.size, M.point_dim):
            raise InputError(f"{self.name}: points: expected ({t.size}, {M.point_dim}), got {pts.shape}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "frames", frames)

    @property
    def manifold(self) -> Manifold:
        return self.frames[0].manifold

    @property
    def n_steps(self) -> int:
        return self.t.size

    @property
    def phase(self) -> np.ndarray:
        return (self.t - self.t[0]) / (self.t[-1] - self.t[0])

    def frame_points(self, j: int) -> np.ndarray:
        """The points seen from frame j (T, n_p)."""
        return self.frames[j].from_world(self.points)


class ManifoldTPGMM(_Settings):
    """Riemannian TP-GMM: frames rotate orientations and move positions; EM on the manifold per frame.

    ``ManifoldTPGMM(manifold, K, reg=1e-8, tol=1e-6, min_iter=5, max_iter=100).fit(demos)`` with
    :class:`ManifoldDemonstration` objects. After fitting: ``priors (K,)``, ``means (P, K, n_p)``,
    ``covariances (P, K, n, n)``, ``responsibilities (K, N)``, ``phase (N,)``, ``lengths``, ``dt`` (what
    :func:`teleassist.learn.sequence.time_based` reads). Retrieval: :meth:`in_world` (product over the
    frames on the manifold per component) and :meth:`targets` (per-frame world Gaussians along a state
    sequence, for the tangent-space LQT).
    """

    def __init__(self, manifold: Manifold, n_components: int, reg: float = 1e-8, tol: float = 1e-6,
                 min_iter: int = 5, max_iter: int = 100) -> None:
        super().__init__(manifold, n_components, reg, tol, min_iter, max_iter)
        self.lengths: list[int] = []
        self.phase = np.empty(0)
        self.dt = float("nan")

    def fit(self, demos: Sequence[ManifoldDemonstration]) -> ManifoldTPGMM:
        demos = list(demos)
        if not demos:
            raise InputError("demos: empty list")
        P = len(demos[0].frames)
        for n, dm in enumerate(demos):
            if not isinstance(dm, ManifoldDemonstration):
                raise InputError(f"demos[{n}]: expected a ManifoldDemonstration, got {type(dm).__name__}")
            if len(dm.frames) != P or dm.manifold != self.manifold:
                raise InputError(f"demos[{n}] ({dm.name}): expected {P} frames on {self.manifold!r}")
        X = np.stack([np.concatenate([dm.frame_points(j) for dm in demos]) for j in range(P)])
        self.lengths = [dm.n_steps for dm in demos]
        p0 = init_kbins_manifold(self.manifold, X, self.lengths, self.n_components, self.reg)
        self._result = em_manifold(self.manifold, X, *p0, reg=self.reg, tol=self.tol,
                                   min_iter=self.min_iter, max_iter=self.max_iter)
        self.phase = np.concatenate([dm.phase for dm in demos])
        self.dt = float(np.median(np.concatenate([np.diff(dm.t) for dm in demos])))
        return self

    @property
    def means(self) -> np.ndarray:
        return self._fitted().means

    @property
    def covariances(self) -> np.ndarray:
        return self._fitted().covariances

    @property
    def n_frames(self) -> int:
        return self.means.shape[0]

    def _check_frames(self, frames: Sequence[ManifoldFrame]) -> list[ManifoldFrame]:
        frames = list(frames)
        if len(frames) != self.n_frames or not all(isinstance(f, ManifoldFrame) for f in frames):
            raise InputError(f"frames: expected {self.n_frames} ManifoldFrame objects, got {len(frames)}")
        return frames

    def in_world(self, frames: Sequence[ManifoldFrame], tol: float = 1e-10) -> list[ManifoldGaussian]:
        """Each component in the world: the product on the manifold of its frames' world Gaussians."""
        frames = self._check_frames(frames)
        out = []
        for k in range(self.n_components):
            gs = [f.gaussian_to_world(ManifoldGaussian(self.manifold, self.means[j, k], self.covariances[j, k]))
                  for j, f in enumerate(frames)]
            out.append(product(gs, tol=tol).gaussian)
        return out

    def targets(self, frames: Sequence[ManifoldFrame], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame world means ``(P, T, n_p)`` and covariances ``(P, T, n, n)`` (tangent space at each mean)
        along the state sequence ``s (T,)``."""
        frames = self._check_frames(frames)
        s = np.asarray(s)
        if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer) or s.min() < 0 or s.max() >= self.n_components:
            raise InputError(f"s: expected component indices in 0..{self.n_components - 1}")
        mu = np.stack([f.to_world(self.means[j, s]) for j, f in enumerate(frames)])
        J = np.stack([f.tangent_map for f in frames])
        cov = np.einsum("pab,ptbc,pdc->ptad", J, self.covariances[:, s], J)
        return mu, 0.5 * (cov + np.swapaxes(cov, -1, -2))
