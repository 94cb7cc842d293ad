"""Task-parameterized GMM (TP-GMM): one GMM seen from P frames, sharing its responsibilities.

Each demonstration point is observed in every frame, ``X^(j)_t = A_j^-1 (zeta_t - b_j)``; EM fits K
components with ``N(mu_k^(j), Sigma_k^(j))`` per frame, the E-step multiplying the frames' likelihoods
(:mod:`teleassist.learn.gmm`). For new frames (A_j, b_j), component k in the world is the product of its
frames' Gaussians transformed to the world (Appendix I),

    Q_k = sum_j (A_j Sigma_k^(j) A_j^T)^-1,   mu_k = Q_k^-1 sum_j (A_j Sigma_k^(j) A_j^T)^-1 (A_j mu_k^(j) + b_j),

and along a state sequence s the multi-frame LQT needs, per frame, the world targets
``mu_{s_t}^(j) = A_j mu_{s_t}^(j) + b_j`` and precisions ``Q_{s_t}^(j) = A_j^-T Sigma_{s_t}^(j)^-1 A_j^-1``
(Section III, ``Q_s^(j) = blockdiag(...)``): :meth:`TPGMM.targets`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..frames import Frame, check_frames
from ..gauss import inv_spd
from .demos import Demonstration
from .gmm import EMResult, EMSettings, em_tensor, gmr, init_kbins, init_kmeans, log_gaussian

__all__ = ["TPGMM"]


def _check_demos(demos: Sequence[Demonstration]) -> list[Demonstration]:
    if isinstance(demos, Demonstration):
        demos = [demos]
    demos = list(demos)
    if not demos:
        raise InputError("demos: empty list")
    for n, dm in enumerate(demos):
        if not isinstance(dm, Demonstration):
            raise InputError(f"demos[{n}]: expected a Demonstration, got {type(dm).__name__}")
    P, d = demos[0].n_frames, demos[0].dim
    for n, dm in enumerate(demos):
        if dm.n_frames != P:
            raise InputError(f"demos[{n}] ({dm.name}): has {dm.n_frames} frames, demos[0] has {P}")
        if dm.dim != d:
            raise InputError(f"demos[{n}] ({dm.name}): state size {dm.dim}, demos[0] has {d}")
    return demos


class TPGMM(EMSettings):
    """Task-parameterized Gaussian mixture model.

    ``TPGMM(n_components, init="kbins"|"kmeans", reg=1e-8, tol=1e-5, min_iter=5, max_iter=100, rng=None)``
    (pbdlib's defaults for ``DataWithDeriv01``); ``fit(demos)``. After fitting:

    - ``priors`` (K,), ``means`` (P, K, d), ``covariances`` (P, K, d, d) -- in each frame's coordinates;
    - ``log_likelihood``: mean log-likelihood per sample at each EM iteration (last: final parameters);
    - ``responsibilities`` (K, N) of the training samples, with ``phase`` (N,) their normalized time and
      ``lengths`` the demos' sample counts (what :mod:`teleassist.learn.sequence` learns from).
    """

    _fit_call = "fit(demos)"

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
        super().__init__(n_components, init, reg, tol, min_iter, max_iter, rng)
        self._precisions: np.ndarray | None = None
        self.lengths: list[int] = []
        self.phase = np.empty(0)
        self.dt = float("nan")

    # -- fitting ------------------------------------------------------------------------------------
    @staticmethod
    def frame_data(demos: Sequence[Demonstration]) -> np.ndarray:
        """The demos seen from each frame, concatenated in time: ``X (P, N, d)``."""
        demos = _check_demos(demos)
        return np.stack([np.concatenate([dm.frame_states(j) for dm in demos]) for j in range(demos[0].n_frames)])

    def fit(self, demos: Sequence[Demonstration]) -> TPGMM:
        demos = _check_demos(demos)
        X = self.frame_data(demos)
        self.lengths = [dm.n_steps for dm in demos]
        if self.init == "kbins":
            init = init_kbins(X, self.lengths, self.n_components, self.reg)
        else:
            rng = self.rng if self.rng is not None else np.random.default_rng(0)
            init = init_kmeans(X, self.n_components, rng, self.reg)
        self._result = em_tensor(X, *init, reg=self.reg, tol=self.tol, min_iter=self.min_iter, max_iter=self.max_iter)
        self._precisions = None
        self.phase = np.concatenate([dm.phase for dm in demos])
        self.dt = float(np.median(np.concatenate([np.diff(dm.t) for dm in demos])))
        return self

    def save(self, path: str | Path) -> None:
        """Save the fitted model (parameters, training responsibilities, settings) to an ``.npz`` file."""
        r = self._fitted()
        np.savez(
            path, priors=r.priors, means=r.means, covariances=r.covariances, log_likelihood=r.log_likelihood,
            responsibilities=r.responsibilities, n_iter=r.n_iter, converged=r.converged,
            lengths=np.asarray(self.lengths), phase=self.phase, dt=self.dt,
            settings=np.array([self.n_components, np.nan if np.ndim(self.reg) else self.reg, self.tol, self.min_iter, self.max_iter], float),
            reg=np.asarray(self.reg, float), init=np.array(self.init),
        )

    @classmethod
    def load(cls, path: str | Path) -> TPGMM:
        """A model saved by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("priors", "means", "covariances", "settings", "init") if k not in z.files]
            if missing:
                raise InputError(f"{path}: not a saved TPGMM (missing {missing})")
            K, reg, tol, min_iter, max_iter = z["settings"]
            if "reg" in z.files and np.ndim(z["reg"]):  # one floor per dimension
                reg = np.asarray(z["reg"], float)
            m = cls.from_parameters(
                z["priors"], z["means"], z["covariances"], init=str(z["init"]), reg=reg, tol=tol,
                min_iter=int(min_iter), max_iter=int(max_iter), dt=float(z["dt"]),
            )
            m._result = EMResult(
                m.priors, m.means, m.covariances, z["log_likelihood"], z["responsibilities"],
                int(z["n_iter"]), bool(z["converged"]),
            )
            m.lengths = [int(n) for n in z["lengths"]]
            m.phase = z["phase"]
        return m

    @classmethod
    def from_parameters(
        cls,
        priors: np.ndarray,
        means: np.ndarray,
        covariances: np.ndarray,
        dt: float = float("nan"),
        **settings,
    ) -> TPGMM:
        """A model from its parameters (``priors (K,)``, ``means (P, K, d)``, ``covariances (P, K, d, d)``,
        each checked) for retrieval (``in_world``, ``targets``); it has no training data or history."""
        priors = np.asarray(priors, dtype=float)
        means = np.asarray(means, dtype=float)
        covariances = np.asarray(covariances, dtype=float)
        if means.ndim != 3 or priors.shape != (means.shape[1],) or covariances.shape != means.shape + (means.shape[2],):
            raise InputError(
                f"parameters: inconsistent shapes priors {priors.shape}, means {means.shape}, covariances {covariances.shape}"
            )
        if not (np.all(np.isfinite(priors)) and np.all(np.isfinite(means))) or np.any(priors < 0):
            raise InputError("parameters: priors and means must be finite (priors >= 0)")
        inv_spd(covariances, "covariances")  # raises NotPositiveDefiniteError naming them
        m = cls(means.shape[1], **settings)
        m._result = EMResult(priors, means, covariances, np.zeros(1), np.zeros((means.shape[1], 0)), 0, True)
        m.dt = float(dt)
        return m

    @property
    def means(self) -> np.ndarray:
        return self._fitted().means

    @property
    def covariances(self) -> np.ndarray:
        return self._fitted().covariances

    @property
    def precisions(self) -> np.ndarray:
        """``Sigma_k^(j)^-1`` (P, K, d, d), in each frame's coordinates (computed once)."""
        if self._precisions is None:
            self._precisions = inv_spd(self.covariances, "covariances")
        return self._precisions

    @property
    def n_frames(self) -> int:
        return self.means.shape[0]

    @property
    def dim(self) -> int:
        return self.means.shape[2]

    def demo_responsibilities(self, n: int) -> np.ndarray:
        """Responsibilities (K, T_n) of training demo n."""
        start = int(np.sum(self.lengths[:n]))
        return self.responsibilities[:, start : start + self.lengths[n]]

    def responsibilities_of(self, demo: Demonstration) -> np.ndarray:
        """Responsibilities (K, T) of the samples of a demonstration (seen from its own frames)."""
        return self.responsibilities_at(demo.states, demo.frames)

    def responsibilities_at(self, zeta: np.ndarray, frames: Sequence[Frame]) -> np.ndarray:
        """Responsibilities (K, N) of world states ``zeta (N, d)`` (or (d,) -> (K,)) seen from the frames (static, or time-varying over N steps):
        ``h_k ∝ pi_k prod_j N(A_j^-1 (zeta - b_j) | mu_k^(j), Sigma_k^(j))`` (which phase the state is in)."""
        frames = check_frames(frames, self.dim, name="frames")
        if len(frames) != self.n_frames:
            raise InputError(f"frames: the model has {self.n_frames} frames, got {len(frames)}")
        z = np.asarray(zeta, float)
        single = z.ndim == 1
        Z = np.atleast_2d(z)
        if Z.shape[1] != self.dim or not np.all(np.isfinite(Z)):
            raise InputError(f"zeta: expected finite states of size {self.dim}, got shape {z.shape}")
        X = np.stack([f.points_from_world(Z) for f in frames])
        with np.errstate(divide="ignore"):
            lj = np.log(self.priors)[:, None] + log_gaussian(X, self.means, self.covariances).sum(axis=0)
        lj -= lj.max(axis=0)
        h = np.exp(lj)
        h /= h.sum(axis=0)
        return h[:, 0] if single else h

    # -- retrieval ----------------------------------------------------------------------------------

    def in_world(self, frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
        """Each component in the world for new static frames: the product over frames of
        ``N(A_j mu_k^(j) + b_j, A_j Sigma_k^(j) A_j^T)``. Returns ``means (K, d)``, ``covs (K, d, d)``."""
        frames = check_frames(frames, self.dim, name="frames")
        if len(frames) != self.n_frames:
            raise InputError(f"frames: the model has {self.n_frames} frames, got {len(frames)}")
        for j, f in enumerate(frames):
            if not f.is_static:
                raise InputError(f"frames[{j}] ({f.name!r}): time-varying; use targets(frames, s) or frame.at(t)")
        Lam, A_inv = self.precisions, np.stack([f.A_inv for f in frames])
        A = np.stack([f.A for f in frames])
        b = np.stack([f.b for f in frames])
        mu_w = np.einsum("pij,pkj->pki", A, self.means) + b[:, None, :]  # (P, K, d)
        Q_w = np.einsum("pai,pkab,pbj->pkij", A_inv, Lam, A_inv)  # A^-T Sigma^-1 A^-1
        Q = Q_w.sum(axis=0)  # (K, d, d)
        eta = np.einsum("pkij,pkj->ki", Q_w, mu_w)
        L = np.linalg.cholesky(0.5 * (Q + np.swapaxes(Q, -1, -2)))
        means = np.linalg.solve(np.swapaxes(L, -1, -2), np.linalg.solve(L, eta[..., None]))[..., 0]
        covs = inv_spd(Q, "sum of world precisions")
        return means, covs

    def targets(self, frames: Sequence[Frame], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame world targets and precisions along a state sequence ``s (T,)`` (component indices).

        Frames are static or time-varying over exactly T steps. Returns ``mu (P, T, d)`` with
        ``mu[j, t] = A_j(t) mu_{s_t}^(j) + b_j(t)`` and ``Q (P, T, d, d)`` with
        ``Q[j, t] = (A_j(t) Sigma_{s_t}^(j) A_j(t)^T)^-1 = A_j(t)^-T Sigma_{s_t}^(j)^-1 A_j(t)^-1``:
        the multi-frame LQT's ``mu_s^(j)`` and the diagonal blocks of ``Q_s^(j)`` (Section III).
        """
        s = np.asarray(s)
        if s.ndim != 1 or s.size == 0 or not np.issubdtype(s.dtype, np.integer):
            raise InputError(f"s: expected a 1-D integer array of component indices, got {s.dtype} {s.shape}")
        if s.min() < 0 or s.max() >= self.n_components:
            raise InputError(f"s: component indices must be in 0..{self.n_components - 1}, got {s.min()}..{s.max()}")
        T = s.size
        frames = check_frames(frames, self.dim, T, name="frames")
        if len(frames) != self.n_frames:
            raise InputError(f"frames: the model has {self.n_frames} frames, got {len(frames)}")
        Lam = self.precisions  # (P, K, d, d)
        d = self.dim
        A = np.stack([np.broadcast_to(f.A, (T, d, d)) for f in frames])  # (P, T, d, d)
        A_inv = np.stack([np.broadcast_to(f.A_inv, (T, d, d)) for f in frames])
        b = np.stack([np.broadcast_to(f.b, (T, d)) for f in frames])
        mu = np.einsum("ptij,ptj->pti", A, self.means[:, s]) + b
        Q = np.einsum("ptai,ptab,ptbj->ptij", A_inv, Lam[:, s], A_inv, optimize=True)
        return mu, 0.5 * (Q + np.swapaxes(Q, -1, -2))

    def targets_weighted(self, frames: Sequence[Frame], h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame world targets along a *soft* state sequence: weights ``h (K, T)`` (columns sum
        to 1) instead of one component per step.

        Each step's target in frame j is the weighted geometric mean of the components (log-linear
        pooling, ``∏_k N(μ_k^(j), Σ_k^(j))^{h_kt}``):
        ``Q_t^(j) = Σ_k h_kt Q_k^(j)``, ``μ_t^(j) = Q_t^(j)⁻¹ Σ_k h_kt Q_k^(j) μ_k^(j)`` (world). With
        one-hot weights it is :meth:`targets`; between components the precision and the mean move
        continuously with the weights, so the LQT's gains (the stiffness) do too.
        Static frames only. Returns ``mu (P, T, d)``, ``Q (P, T, d, d)``.
        """
        frames = check_frames(frames, self.dim, name="frames")
        if len(frames) != self.n_frames:
            raise InputError(f"frames: the model has {self.n_frames} frames, got {len(frames)}")
        h = np.asarray(h, float)
        if h.ndim != 2 or h.shape[0] != self.n_components or not np.all(np.isfinite(h)) or np.any(h < 0):
            raise InputError(f"h: expected non-negative finite weights of shape ({self.n_components}, T), got {h.shape}")
        A = np.stack([f.A for f in frames])
        A_inv = np.stack([f.A_inv for f in frames])
        b = np.stack([f.b for f in frames])
        mu_w = np.einsum("pij,pkj->pki", A, self.means) + b[:, None, :]  # (P, K, d)
        Q_w = np.einsum("pai,pkab,pbj->pkij", A_inv, self.precisions, A_inv)  # (P, K, d, d)
        eta_w = np.einsum("pkij,pkj->pki", Q_w, mu_w)
        Q = np.einsum("kt,pkij->ptij", h, Q_w)
        Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
        eta = np.einsum("kt,pki->pti", h, eta_w)
        mu = np.linalg.solve(Q, eta[..., None])[..., 0]
        return mu, Q

    def regress_time(self, frames: Sequence[Frame], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GMR by conditioning on time, for a model learned with time as the first state variable.

        The components are first mapped to the world for the static ``frames`` (:meth:`in_world`);
        then ``p(x, xd | t)`` at the times ``t (N,)`` [s]. Returns means (N, d - 1) and covariances
        (N, d - 1, d - 1) over ``[x; xd]``. The frames must leave the time unchanged (unit time row).
        """
        frames = check_frames(frames, self.dim, name="frames")
        for j, f in enumerate(frames):
            if f.is_static and not (np.isclose(f.A[0, 0], 1.0) and np.allclose(f.A[0, 1:], 0.0)
                                    and np.allclose(f.A[1:, 0], 0.0) and np.isclose(f.b[0], 0.0)):
                raise InputError(f"frames[{j}] ({f.name!r}): does not leave the time (state 0) unchanged")
        means, covs = self.in_world(frames)
        return gmr(self.priors, means, covs, [0], np.asarray(t, float).reshape(-1, 1))
