"""Gaussian mixture models fitted by EM, and the tensor-EM core shared with TP-GMM.

The core works on data observed in P frames at once, ``X (P, N, d)``: component k has one Gaussian
``N(mu_k^(j), Sigma_k^(j))`` per frame j and the E-step multiplies the frames' likelihoods
(a tensor GMM, pbdlib's ``EM_tensorGMM``),

    gamma_{k,n} ∝ pi_k prod_j N(X^(j)_n | mu_k^(j), Sigma_k^(j)),

computed in the log domain with log-sum-exp. The M-step updates ``pi_k`` and, per frame, ``mu_k^(j)``
and ``Sigma_k^(j) + reg I``. A plain GMM is the case P = 1. ``reg`` is a number or one floor per
dimension, (d,): ``Sigma + diag(reg)`` (a state of positions [m] and velocities [m/s] needs one floor
per unit: a single number is either a loose position floor or a tight velocity one).

Initializations: ``"kbins"`` (pbdlib's ``init_tensorGMM_kbins``: each demonstration cut into K bins of
equal length with edges ``round(linspace(1, T, K+1))``, 1-based and inclusive, so adjacent bins share their
edge sample; a component's mean and covariance are those of its bins' samples, its prior their count) and
``"kmeans"`` (k-means++ on the frames' data side by side, from a seeded generator).

Convergence (pbdlib's): stop when the mean log-likelihood per sample improves by less than ``tol`` after
at least ``min_iter`` iterations, or after ``max_iter``. ``log_likelihood`` holds that mean per
iteration, the last entry for the returned parameters; EM never lets it decrease (up to the effect of
``reg``, which is negligible for a small ``reg``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ..errors import InputError, NotPositiveDefiniteError
from ..gauss import Gaussian, check_finite

__all__ = ["EMResult", "GMM", "em_tensor", "gmr", "init_kbins", "init_kmeans", "log_gaussian"]

INITS = ("kbins", "kmeans")


def log_gaussian(X: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``log N(X_n | mu_k, Sigma_k)`` for data ``X (..., N, d)``, ``means (..., K, d)``, ``covs (..., K, d, d)``.

    Returns (..., K, N). Via batched Cholesky factors ``Sigma = L L^T``; the Mahalanobis term is
    ``|L^-1 (x - mu)|^2``."""
    L = np.linalg.cholesky(covs)  # (..., K, d, d)
    d = X.shape[-1]
    L_inv = np.linalg.solve(L, np.broadcast_to(np.eye(d), L.shape))  # small triangular inverses
    # L^-1 (x - mu) = L^-1 x - L^-1 mu, as batched matrix products (no (K, N, d) difference array)
    Z = L_inv @ np.swapaxes(X, -1, -2)[..., None, :, :] - (L_inv @ means[..., None])  # (..., K, d, N)
    maha = np.sum(Z * Z, axis=-2)
    log_det = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * (maha + log_det[..., None] + d * np.log(2.0 * np.pi))


@dataclass
class EMResult:
    """Parameters and diagnostics of a tensor-EM fit (see :func:`em_tensor`)."""

    priors: np.ndarray  # (K,)
    means: np.ndarray  # (P, K, d)
    covariances: np.ndarray  # (P, K, d, d)
    log_likelihood: np.ndarray  # (n_iter + 1,) mean log-likelihood per sample
    responsibilities: np.ndarray  # (K, N) for the returned parameters
    n_iter: int
    converged: bool


def _check_data(X: np.ndarray) -> np.ndarray:
    X = check_finite(X, "data")
    if X.ndim != 3:
        raise InputError(f"data: expected shape (P, N, d), got {X.shape}")
    return X


def _reg_matrix(reg, d: int) -> np.ndarray:
    """``reg I`` for a number, ``diag(reg)`` for one floor per dimension (d,)."""
    r = np.asarray(reg, dtype=float)
    if r.ndim == 0:
        return float(r) * np.eye(d)
    if r.shape != (d,):
        raise InputError(f"reg: expected a number or {d} floors (one per dimension), got shape {r.shape}")
    return np.diag(r)


def _stats(X: np.ndarray, w: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted means (P, d) and covariances (P, d, d) of X (P, N, d) with normalized weights w (N,)."""
    mu = np.einsum("n,pnd->pd", w, X)
    diff = X - mu[:, None, :]
    S = np.einsum("n,pni,pnj->pij", w, diff, diff)
    return mu, S + _reg_matrix(reg, X.shape[-1])


def init_kbins(X: np.ndarray, lengths: Sequence[int], n_components: int, reg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pbdlib's k-bins initialization of a tensor GMM on ``X (P, N, d)``, N = sum(lengths).

    Demo n's samples (in order) are cut at ``e = round(linspace(1, T_n, K+1))`` (1-based, rounding half
    away from zero as MATLAB does); bin k holds samples ``e_k .. e_{k+1}`` inclusive. Component k gets the
    sample mean and (unbiased, N-1) covariance of its bins, plus ``reg I``, and a prior proportional to
    its sample count. Returns ``(priors (K,), means (P, K, d), covs (P, K, d, d))``.
    """
    X = _check_data(X)
    K = int(n_components)
    lengths = [int(n) for n in lengths]
    if sum(lengths) != X.shape[1]:
        raise InputError(f"lengths: sum {sum(lengths)} does not match the {X.shape[1]} samples")
    bins: list[list[np.ndarray]] = [[] for _ in range(K)]
    start = 0
    for T in lengths:
        if T < K + 1:
            raise InputError(f"lengths: a demonstration of {T} samples cannot be cut into {K} bins")
        edges = np.floor(np.linspace(1, T, K + 1) + 0.5).astype(int) - 1  # 0-based, inclusive
        for k in range(K):
            bins[k].append(start + np.arange(edges[k], edges[k + 1] + 1))
        start += T
    P, _, d = X.shape
    priors = np.empty(K)
    means = np.empty((P, K, d))
    covs = np.empty((P, K, d, d))
    for k in range(K):
        idx = np.concatenate(bins[k])
        priors[k] = idx.size
        Xk = X[:, idx, :]
        means[:, k] = Xk.mean(axis=1)
        diff = Xk - means[:, k, None, :]
        covs[:, k] = np.einsum("pni,pnj->pij", diff, diff) / (idx.size - 1) + _reg_matrix(reg, d)
    return priors / priors.sum(), means, covs


def init_kmeans(X: np.ndarray, n_components: int, rng: np.random.Generator, reg: float = 0.0, n_iter: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """k-means (k-means++ seeding from ``rng``, Lloyd iterations) on the frames' data side by side
    ``[X^(1), ..., X^(P)]`` (N, P d), as pbdlib's ``init_tensorGMM_kmeans``; each component then gets the
    mean, covariance (plus ``reg I``) and share of its cluster in every frame."""
    from scipy.cluster.vq import kmeans2

    X = _check_data(X)
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    P, N, d = X.shape
    K = int(n_components)
    if N < 2 * K:
        raise InputError(f"data: {N} samples are too few for {K} components")
    flat = np.concatenate([X[j] for j in range(P)], axis=1)
    scale = flat.std(axis=0)
    scale[scale == 0] = 1.0
    _, labels = kmeans2(flat / scale, K, iter=n_iter, minit="++", seed=rng, missing="raise")
    priors = np.empty(K)
    means = np.empty((P, K, d))
    covs = np.empty((P, K, d, d))
    for k in range(K):
        idx = np.flatnonzero(labels == k)
        if idx.size < 2:
            raise InputError(f"kmeans: cluster {k} got {idx.size} sample(s); use fewer components or 'kbins'")
        priors[k] = idx.size
        w = np.full(idx.size, 1.0 / idx.size)
        means[:, k], covs[:, k] = _stats(X[:, idx, :], w, 0.0)
        covs[:, k] = covs[:, k] * idx.size / (idx.size - 1) + _reg_matrix(reg, d)
    return priors / priors.sum(), means, covs


def _e_step(X: np.ndarray, priors: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, float]:
    """Responsibilities (K, N) and the mean log-likelihood per sample."""
    with np.errstate(divide="ignore"):
        log_w = np.log(priors)
    try:
        log_lik = log_gaussian(X, means, covs)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(0.5 * (covs + np.swapaxes(covs, -1, -2)))[..., 0]
        j, k = np.unravel_index(int(np.argmin(eig)), eig.shape)
        raise NotPositiveDefiniteError(
            f"covariances: component {k} in frame {j} is singular (smallest eigenvalue {eig[j, k]:.3g}); "
            "the data has no spread there -- increase reg"
        ) from None
    log_joint = log_w[:, None] + log_lik.sum(axis=0)  # (K, N): frames multiply
    log_norm = logsumexp(log_joint, axis=0)
    return np.exp(log_joint - log_norm), float(np.mean(log_norm))


def em_tensor(
    X: np.ndarray,
    priors: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    reg: float = 1e-8,
    tol: float = 1e-5,
    min_iter: int = 5,
    max_iter: int = 100,
) -> EMResult:
    """EM for a tensor GMM on ``X (P, N, d)`` from initial ``priors (K,)``, ``means (P, K, d)``,
    ``covs (P, K, d, d)`` (see the module docstring)."""
    X = _check_data(X)
    P, N, d = X.shape
    priors = np.array(priors, float)
    means = np.array(means, float)
    covs = np.array(covs, float)
    eye = _reg_matrix(reg, d)
    history = []
    converged = False
    n_iter = 0
    gamma, ll = _e_step(X, priors, means, covs)
    history.append(ll)
    for n_iter in range(1, max_iter + 1):
        # M-step
        Nk = gamma.sum(axis=1)  # (K,)
        alive = Nk > 1e-12 * N  # a component with no responsibility keeps its parameters
        priors = Nk / N
        W = gamma[alive] / Nk[alive, None]  # (K', N)
        mu = np.einsum("kn,pnd->pkd", W, X)
        diff = X[:, None, :, :] - mu[:, :, None, :]  # (P, K', N, d)
        S = np.swapaxes(diff * W[None, :, :, None], -1, -2) @ diff  # sum_n w_kn d_n d_n^T, batched BLAS
        means[:, alive] = mu
        covs[:, alive] = 0.5 * (S + np.swapaxes(S, -1, -2)) + eye
        # E-step for the new parameters
        gamma, ll = _e_step(X, priors, means, covs)
        history.append(ll)
        if n_iter >= min_iter and history[-1] - history[-2] < tol:
            converged = True
            break
    return EMResult(priors, means, covs, np.array(history), gamma, n_iter, converged)


def _check_em_settings(n_components: int, init: str, reg: float, tol: float, min_iter: int, max_iter: int) -> None:
    if int(n_components) != n_components or n_components < 1:
        raise InputError(f"n_components: expected a positive integer, got {n_components!r}")
    if init not in INITS:
        raise InputError(f"init: expected one of {INITS}, got {init!r}")
    r = np.asarray(reg, dtype=float) if isinstance(reg, (int, float, np.ndarray, list, tuple)) else np.array(np.nan)
    if r.ndim > 1 or r.size == 0 or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InputError(f"reg: expected a finite non-negative number (or one per dimension), got {reg!r}")
    if np.isnan(tol):
        raise InputError(f"tol: expected a number (the mean log-likelihood gain that stops EM), got {tol!r}")
    if min_iter < 0 or max_iter < 1 or min_iter > max_iter:
        raise InputError(f"min_iter, max_iter: expected 0 <= min_iter <= max_iter, max_iter >= 1, got {min_iter}, {max_iter}")


class FittedEM:
    """The fitted-model accessors shared by every EM-fitted mixture (:class:`GMM`,
    :class:`~teleassist.learn.tpgmm.TPGMM`, :mod:`teleassist.manifold`'s): the EM result is in
    ``_result`` (``None`` until fitted); ``_fit_call`` names the call that fits it, for the error."""

    _result = None
    _fit_call = "fit(...)"

    def _fitted(self):
        if self._result is None:
            raise InputError(f"{type(self).__name__}: not fitted yet; call {self._fit_call} first")
        return self._result

    @property
    def priors(self) -> np.ndarray:
        return self._fitted().priors

    @property
    def log_likelihood(self) -> np.ndarray:
        return self._fitted().log_likelihood

    @property
    def responsibilities(self) -> np.ndarray:
        return self._fitted().responsibilities

    @property
    def converged(self) -> bool:
        return self._fitted().converged

    @property
    def n_iter(self) -> int:
        return self._fitted().n_iter


class EMSettings(FittedEM):
    """The EM settings shared by :class:`GMM` and :class:`~teleassist.learn.tpgmm.TPGMM`, checked on entry."""

    def __init__(
        self,
        n_components: int,
        init: str = "kbins",
        reg: float = 1e-8,
        tol: float = 1e-5,
        min_iter: int = 5,
        max_iter: int = 100,
        rng: np.random.Generator | None = None,
    ) -> None:
        _check_em_settings(n_components, init, reg, tol, min_iter, max_iter)
        self.n_components = int(n_components)
        self.init = init
        self.reg = float(reg) if np.ndim(reg) == 0 else np.asarray(reg, float).copy()
        self.tol = float(tol)
        self.min_iter = int(min_iter)
        self.max_iter = int(max_iter)
        self.rng = rng
        self._result: EMResult | None = None


class GMM(EMSettings):
    """A Gaussian mixture model over R^d, fitted by EM.

    ``GMM(n_components, init="kbins"|"kmeans", reg=1e-8, tol=1e-5, min_iter=5, max_iter=100, rng=None)``;
    ``fit(X, lengths=None)`` with data ``X (N, d)`` made of consecutive sequences of the given lengths
    (needed by "kbins"; default: one sequence). After fitting: ``priors (K,)``, ``means (K, d)``,
    ``covariances (K, d, d)``, ``log_likelihood`` (history of the mean log-likelihood per sample),
    ``responsibilities (K, N)``.
    """

    _fit_call = "fit(X)"


    def fit(self, X: np.ndarray, lengths: Sequence[int] | None = None) -> GMM:
        X = check_finite(X, "X")
        if X.ndim != 2:
            raise InputError(f"X: expected shape (N, d), got {X.shape}")
        data = X[None]
        lengths = [X.shape[0]] if lengths is None else list(lengths)
        if self.init == "kbins":
            init = init_kbins(data, lengths, self.n_components, self.reg)
        else:
            rng = self.rng if self.rng is not None else np.random.default_rng(0)
            init = init_kmeans(data, self.n_components, rng, self.reg)
        self._result = em_tensor(data, *init, reg=self.reg, tol=self.tol, min_iter=self.min_iter, max_iter=self.max_iter)
        return self

    @property
    def means(self) -> np.ndarray:
        return self._fitted().means[0]

    @property
    def covariances(self) -> np.ndarray:
        return self._fitted().covariances[0]

    def component(self, k: int) -> Gaussian:
        return Gaussian(self.means[k], self.covariances[k])

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Log-density of the mixture at ``X (N, d)``."""
        X = check_finite(X, "X")
        lg = log_gaussian(np.atleast_2d(X), self.means, self.covariances)
        with np.errstate(divide="ignore"):
            return logsumexp(np.log(self.priors)[:, None] + lg, axis=0)

    def regress(self, idx_in: Sequence[int], x_in: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gaussian mixture regression of the other coordinates given ``x_in (N, len(idx_in))``
        (see :func:`gmr`)."""
        return gmr(self.priors, self.means, self.covariances, idx_in, x_in)


def gmr(priors: np.ndarray, means: np.ndarray, covs: np.ndarray, idx_in: Sequence[int],
        x_in: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian mixture regression: ``p(x_out | x_in)`` of the mixture ``priors (K,)``, ``means (K, d)``,
    ``covs (K, d, d)``, moment-matched to one Gaussian per query.

    With ``h_k(x_in) ∝ pi_k N(x_in | mu_k^I, Sigma_k^II)`` and each component's conditional
    ``N(mu_k^O + Sigma_k^OI Sigma_k^II^-1 (x_in - mu_k^I), Sigma_k^OO - Sigma_k^OI Sigma_k^II^-1 Sigma_k^IO)``,
    returns the means (N, d_out) and covariances (N, d_out, d_out) of the conditional mixture (output
    coordinates in ascending order). Conditioning on time (``idx_in = [0]`` of a ``[t; x; dx]`` state)
    retrieves a trajectory from a model learned with time in the state.
    """
    x = check_finite(x_in, "x_in")
    idx_in = [int(i) for i in np.atleast_1d(idx_in)]
    x = x.reshape(-1, len(idx_in)) if x.ndim < 2 else x
    means = np.asarray(means, float)
    covs = np.asarray(covs, float)
    K = means.shape[0]
    parts = [Gaussian(means[k], covs[k]).conditional(idx_in) for k in range(K)]
    comp_in = means[:, idx_in]
    cov_in = covs[:, idx_in][:, :, idx_in]
    with np.errstate(divide="ignore"):
        log_h = np.log(np.asarray(priors, float))[:, None] + log_gaussian(x, comp_in, cov_in)
    h = np.exp(log_h - logsumexp(log_h, axis=0))  # (K, N)
    mu_k = np.stack([off + x @ Kg.T for (_, Kg, off, _) in parts])  # (K, N, d_out)
    cov_k = np.stack([c for (*_, c) in parts])  # (K, d_out, d_out)
    mean = np.einsum("kn,kni->ni", h, mu_k)
    dev = mu_k - mean[None]
    cov = np.einsum("kn,kij->nij", h, cov_k) + np.einsum("kn,kni,knj->nij", h, dev, dev)
    return mean, cov
