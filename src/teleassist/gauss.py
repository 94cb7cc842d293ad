"""Gaussian algebra (the paper's Appendix I).

A :class:`Gaussian` ``N(mu, Sigma)`` over R^d, with

- the product of any number of Gaussians (Appendix I):
  ``Sigma = (sum_i Sigma_i^-1)^-1``, ``mu = Sigma sum_i Sigma_i^-1 mu_i``, whose mean is the minimizer of
  the summed quadratic cost ``sum_i (x - mu_i)^T Sigma_i^-1 (x - mu_i)`` and whose covariance is the error
  on that estimate;
- the linear transform ``A x + c ~ N(A mu + c, A Sigma A^T)`` (Appendix I);
- marginals, conditioning (the building block of Gaussian mixture regression), log-density and sampling
  from a given :class:`numpy.random.Generator`.

Everything goes through Cholesky factors and triangular solves; the only explicit inverses are the
precision matrices a caller asks for. Units are those of the vectors the Gaussian is over (e.g. m and m/s
for a state ``zeta = [x; xd]``); the Gaussian itself knows no frame.

Covariances are validated where they enter (:func:`check_covariance`): finite, square, symmetric within a
relative tolerance and positive definite, otherwise :class:`~teleassist.errors.NotPositiveDefiniteError`
naming the argument.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import linalg

from .errors import InputError, NotPositiveDefiniteError

__all__ = [
    "Gaussian",
    "check_covariance",
    "check_finite",
    "cholesky",
    "inv_spd",
    "product",
]

#: Default relative tolerance on the asymmetry ``max|S - S^T| / max(1, max|S|)`` of a covariance.
SYMMETRY_RTOL = 1e-8


def check_finite(x: np.ndarray, name: str) -> np.ndarray:
    """Return ``x`` as a float array, or raise :class:`InputError` naming ``name`` if it holds NaN/inf."""
    arr = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(f"{name}: contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return arr


def check_covariance(S: np.ndarray, name: str = "cov", tol: float = SYMMETRY_RTOL) -> np.ndarray:
    """Validate a covariance (or precision) matrix, or a stack of them ``(..., d, d)``.

    The matrix must be finite, square, symmetric within ``tol`` relative to its largest entry (at least
    1), and positive definite (its Cholesky factorization must succeed). Returns the symmetrized copy
    ``(S + S^T) / 2`` so small asymmetries from round-off do not propagate.

    Raises :class:`NotPositiveDefiniteError` (a ``ValueError``) naming ``name`` otherwise.
    """
    arr = np.asarray(S, dtype=float)
    if arr.ndim < 2 or arr.shape[-1] != arr.shape[-2]:
        raise NotPositiveDefiniteError(f"{name}: expected a square matrix (..., d, d), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NotPositiveDefiniteError(f"{name}: contains NaN or inf")
    scale = max(1.0, float(np.max(np.abs(arr)))) if arr.size else 1.0
    asym = float(np.max(np.abs(arr - np.swapaxes(arr, -1, -2)))) if arr.size else 0.0
    if asym > tol * scale:
        raise NotPositiveDefiniteError(
            f"{name}: not symmetric (max |S - S^T| = {asym:.3g} > {tol:g} x {scale:.3g})"
        )
    sym = 0.5 * (arr + np.swapaxes(arr, -1, -2))
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(sym)
        flat = eig.reshape(-1, eig.shape[-1])
        which = int(np.argmin(flat.min(axis=1)))
        where = f" (matrix {np.unravel_index(which, eig.shape[:-1])})" if eig.ndim > 1 else ""
        raise NotPositiveDefiniteError(
            f"{name}: not positive definite{where}, smallest eigenvalue {flat.min():.3g}"
        ) from None
    return sym


def cholesky(S: np.ndarray, name: str = "cov") -> np.ndarray:
    """Lower Cholesky factor(s) ``L`` with ``S = L L^T`` of a (stack of) SPD matrix, clear error if not SPD."""
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        check_covariance(S, name)  # raises with a precise message
        raise  # pragma: no cover  (check_covariance found no problem: should not happen)


def inv_spd(S: np.ndarray, name: str = "cov") -> np.ndarray:
    """Inverse of a (stack of) SPD matrix through its Cholesky factor: ``S^-1 = L^-T L^-1``."""
    S = np.asarray(S, dtype=float)
    L = cholesky(S, name)
    eye = np.broadcast_to(np.eye(S.shape[-1]), S.shape)
    L_inv = np.linalg.solve(L, eye)  # triangular system; batched
    P = np.swapaxes(L_inv, -1, -2) @ L_inv
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _as_index(idx: Sequence[int] | slice | np.ndarray, d: int, name: str) -> np.ndarray:
    out = np.arange(d)[idx] if isinstance(idx, slice) else np.asarray(idx, dtype=int).reshape(-1)
    if out.size == 0:
        raise InputError(f"{name}: empty index")
    if np.any(out < -d) or np.any(out >= d):
        raise InputError(f"{name}: index out of range for dimension {d}: {out.tolist()}")
    out = out % d
    if len(np.unique(out)) != out.size:
        raise InputError(f"{name}: repeated indices {out.tolist()}")
    return out


class Gaussian:
    """A multivariate normal ``N(mean, cov)`` over R^d.

    Parameters
    ----------
    mean : (d,) array
    cov : (d, d) array, symmetric positive definite (checked; see :func:`check_covariance`).

    Attributes ``mean`` and ``cov`` are read-only arrays; ``chol`` is the lower Cholesky factor of ``cov``.
    """

    __slots__ = ("_mean", "_cov", "_chol", "_precision")

    def __init__(self, mean: np.ndarray, cov: np.ndarray, *, _checked: bool = False) -> None:
        mu = check_finite(mean, "mean").reshape(-1) if not _checked else np.asarray(mean, float)
        if _checked:
            S = np.asarray(cov, float)
        else:
            S = check_covariance(cov, "cov")
            if S.ndim != 2 or S.shape[0] != mu.size:
                raise InputError(f"cov: expected shape ({mu.size}, {mu.size}) to match mean, got {S.shape}")
        self._mean = np.array(mu, dtype=float)  # own copies: callers may mutate their arrays
        self._cov = np.array(S, dtype=float)
        self._mean.flags.writeable = False
        self._cov.flags.writeable = False
        self._chol = np.linalg.cholesky(S) if _checked else cholesky(S, "cov")
        self._precision: np.ndarray | None = None

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_precision(cls, mean: np.ndarray, precision: np.ndarray) -> Gaussian:
        """``N(mean, precision^-1)`` from a (validated) precision matrix."""
        mu = check_finite(mean, "mean").reshape(-1)
        P = check_covariance(precision, "precision")
        if P.shape != (mu.size, mu.size):
            raise InputError(f"precision: expected shape ({mu.size}, {mu.size}) to match mean, got {P.shape}")
        g = cls(mu, inv_spd(P, "precision"), _checked=True)
        g._precision = P
        return g

    # -- properties ---------------------------------------------------------------------------------
    @property
    def mean(self) -> np.ndarray:
        return self._mean

    @property
    def cov(self) -> np.ndarray:
        return self._cov

    @property
    def chol(self) -> np.ndarray:
        """Lower Cholesky factor ``L`` of ``cov`` (``cov = L L^T``)."""
        return self._chol

    @property
    def dim(self) -> int:
        return self._mean.size

    @property
    def precision(self) -> np.ndarray:
        """``cov^-1`` (computed once from the Cholesky factor)."""
        if self._precision is None:
            L_inv = linalg.solve_triangular(self._chol, np.eye(self.dim), lower=True)
            P = L_inv.T @ L_inv
            self._precision = 0.5 * (P + P.T)
            self._precision.flags.writeable = False
        return self._precision

    def __repr__(self) -> str:
        return f"Gaussian(dim={self.dim}, mean={np.array2string(self.mean, precision=4)})"

    # -- algebra ------------------------------------------------------------------------------------
    def __mul__(self, other: Gaussian) -> Gaussian:
        if not isinstance(other, Gaussian):
            return NotImplemented
        return product(self, other)

    def transform(self, A: np.ndarray, c: np.ndarray | None = None) -> Gaussian:
        """Distribution of ``A x + c`` (Appendix I): ``N(A mu + c, A Sigma A^T)``.

        ``A`` is (m, d); the result must be non-degenerate (A of full row rank), else
        :class:`NotPositiveDefiniteError` naming ``A Sigma A^T``.
        """
        A = check_finite(A, "A")
        if A.ndim != 2 or A.shape[1] != self.dim:
            raise InputError(f"A: expected shape (m, {self.dim}), got {A.shape}")
        c_arr = np.zeros(A.shape[0]) if c is None else check_finite(c, "c").reshape(-1)
        if c_arr.size != A.shape[0]:
            raise InputError(f"c: expected shape ({A.shape[0]},), got {np.shape(c)}")
        AL = A @ self._chol
        S = AL @ AL.T
        return Gaussian(A @ self._mean + c_arr, check_covariance(S, "A Sigma A^T"), _checked=True)

    def marginal(self, idx: Sequence[int] | slice | np.ndarray) -> Gaussian:
        """Marginal over the coordinates ``idx`` (in that order)."""
        i = _as_index(idx, self.dim, "idx")
        return Gaussian(self._mean[i].copy(), self._cov[np.ix_(i, i)].copy(), _checked=True)

    def conditional(self, idx_in: Sequence[int] | slice | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Linear-Gaussian form of ``x_out | x_in`` (used by Gaussian mixture regression).

        Returns ``(idx_out, K, offset, cov)`` with ``E[x_out | x_in] = offset + K x_in`` and
        ``Cov[x_out | x_in] = cov = Sigma_oo - Sigma_oi Sigma_ii^-1 Sigma_io`` (independent of x_in), where
        ``K = Sigma_oi Sigma_ii^-1`` (computed by Cholesky solves) and ``offset = mu_o - K mu_i``.
        """
        i = _as_index(idx_in, self.dim, "idx_in")
        o = np.setdiff1d(np.arange(self.dim), i)
        if o.size == 0:
            raise InputError("idx_in: conditioning on every coordinate leaves nothing to predict")
        S_ii = self._cov[np.ix_(i, i)]
        S_oi = self._cov[np.ix_(o, i)]
        cf = linalg.cho_factor(S_ii, lower=True)
        K = linalg.cho_solve(cf, S_oi.T).T
        cov = self._cov[np.ix_(o, o)] - K @ S_oi.T
        cov = 0.5 * (cov + cov.T)
        return o, K, self._mean[o] - K @ self._mean[i], cov

    def condition(self, idx_in: Sequence[int] | slice | np.ndarray, x_in: np.ndarray) -> Gaussian:
        """``p(x_out | x_in)`` for the coordinates not in ``idx_in`` (ascending order)."""
        o, K, offset, cov = self.conditional(idx_in)
        x = check_finite(x_in, "x_in").reshape(-1)
        if x.size != K.shape[1]:
            raise InputError(f"x_in: expected {K.shape[1]} values (one per idx_in), got {x.size}")
        return Gaussian(offset + K @ x, check_covariance(cov, "conditional covariance"), _checked=True)

    # -- density and sampling -----------------------------------------------------------------------
    def logpdf(self, x: np.ndarray) -> np.ndarray | float:
        """Log-density at ``x`` of shape (d,) (returns a float) or (N, d) (returns (N,))."""
        X = check_finite(x, "x")
        single = X.ndim == 1
        X2 = np.atleast_2d(X)
        if X2.ndim != 2 or X2.shape[1] != self.dim:
            raise InputError(f"x: expected shape (d,) or (N, d) with d = {self.dim}, got {X.shape}")
        Z = linalg.solve_triangular(self._chol, (X2 - self._mean).T, lower=True)
        log_det = 2.0 * np.sum(np.log(np.diag(self._chol)))
        out = -0.5 * (np.sum(Z * Z, axis=0) + log_det + self.dim * np.log(2.0 * np.pi))
        return float(out[0]) if single else out

    def pdf(self, x: np.ndarray) -> np.ndarray | float:
        """Density at ``x`` (see :meth:`logpdf`)."""
        return np.exp(self.logpdf(x))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` independent draws, shape (n, d), from the given generator (no global random state)."""
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        if int(n) != n or n < 0:
            raise InputError(f"n: expected a non-negative integer, got {n!r}")
        z = rng.standard_normal((int(n), self.dim))
        return self._mean + z @ self._chol.T


def product(*gaussians: Gaussian) -> Gaussian:
    """Product of Gaussians (Appendix I), renormalized: ``N(mu, Sigma)`` with
    ``Sigma^-1 = sum_i Sigma_i^-1`` and ``mu = Sigma sum_i Sigma_i^-1 mu_i``.

    ``mu`` minimizes ``sum_i (x - mu_i)^T Sigma_i^-1 (x - mu_i)``. Accepts one or more Gaussians of the
    same dimension (or a single sequence of them).
    """
    if len(gaussians) == 1 and not isinstance(gaussians[0], Gaussian):
        gaussians = tuple(gaussians[0])  # type: ignore[assignment]
    if not gaussians:
        raise InputError("product: needs at least one Gaussian")
    for k, g in enumerate(gaussians):
        if not isinstance(g, Gaussian):
            raise InputError(f"product: argument {k} is a {type(g).__name__}, not a Gaussian")
    d = gaussians[0].dim
    for k, g in enumerate(gaussians):
        if g.dim != d:
            raise InputError(f"product: argument {k} has dimension {g.dim}, argument 0 has {d}")
    Lam = np.zeros((d, d))
    eta = np.zeros(d)
    for g in gaussians:
        Lam += g.precision
        eta += linalg.cho_solve((g.chol, True), g.mean)  # Sigma_i^-1 mu_i by two triangular solves
    Lam = check_covariance(Lam, "sum of precisions")
    L = np.linalg.cholesky(Lam)
    mu = linalg.cho_solve((L, True), eta)
    L_inv = linalg.solve_triangular(L, np.eye(d), lower=True)
    S = L_inv.T @ L_inv
    out = Gaussian(mu, 0.5 * (S + S.T), _checked=True)
    out._precision = Lam
    return out
