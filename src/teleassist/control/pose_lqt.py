r"""Multi-frame LQT over hand poses (position and orientation), linearised in the tangent space.

Symbols as in :mod:`.lqt` (Table I), for H hands: the targets are Gaussians on the manifold
``(R^3 x S^3)^H x R^{6H}`` (:func:`teleassist.manifold.pose_manifold` with velocities), points
``[p_1, q_1, ..., p_H, q_H, v_1, w_1, ..., v_H, w_H]`` ([m], unit quaternions (x, y, z, w), [m/s], [rad/s]
in the world frame) with their precisions in the tangent space at each target (world coordinates
``[dp_1, dtheta_1, ..., dv_1, dw_1, ...]``).

**Linearisation around a reference.** Given reference orientations ``r_t`` per hand (the previous plan,
re-linearised at each replan), the rotation of hand h is described by the coordinate

.. math::  \theta_t = c_t + \mathrm{Log}_{r_t}(q_t), \qquad c_0 = 0,\quad c_{t+1} = c_t + \mathrm{Log}_{r_t}(r_{t+1}),

in which ``q_{t+1} = exp(dt omega_t) (x) q_t`` becomes ``theta_{t+1} = theta_t + dt omega_t`` to first order
(BCH): the state ``zeta = [x; xd]`` with ``x = [p_1, theta_1, ..., p_H, theta_H]`` and
``xd = [v_1, omega_1, ...]`` is a double integrator in ``D = 6H`` dimensions, the control the hands'
linear and angular accelerations ``[a_1, alpha_1, ...]`` ([m/s^2], [rad/s^2]). A frame's target
orientation becomes ``c_t + Log_{r_t}(mu_t^(j))`` and its precision is parallel-transported from the
target's tangent space to ``r_t``'s (``Gamma Q Gamma^T``, Gamma orthogonal: no inverse needed). The LQT
of :mod:`.lqt` then gives ``N(u_hat, Sigma_u)`` over the 6H-dimensional accelerations (coupled across
hands and between translation and rotation), the feedback gains and the state marginals; the planned
orientations are ``q_t = Exp_{r_t}(theta_t - c_t)``.

Re-linearising around that plan and solving again (``n_iter``, or the previous plan as ``reference`` at
each replan) converges to a plan that the true rotation dynamics ``q_{t+1} = exp(dt omega_t + dt^2/2
alpha_t) (x) q_t`` follow exactly: at the fixed point ``r_t = q_t`` the coordinates are exact. The
convergence is linear, not quadratic: one pass neglects that world tangent coordinates rotate with the
reference along the horizon (``e_{t+1} = R(Log_{r_t} r_{t+1}) (e_t + dt nu_t)`` to first order), an error
proportional to the reference's rotation over the horizon. Measured (``tests/test_pose_lqt.py``): a
150-degree path through a via-point with an initial spin, the simulated dynamics depart from the plan by
15.6, 8.4, 1.7, 0.24 degrees after 1, 2, 3, 5 passes.

Pure numpy: no robot, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..manifold.geometry import S3, pose_manifold, quat_exp, quat_normalize, quat_to_matrix
from .lifted import double_integrator
from .lqt import LQTPlan, MultiFrameLQT

__all__ = ["PoseLQT", "PosePlan", "pose_state_index"]

_S3 = S3()


def pose_state_index(n_hands: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices, in the LQT state ``[x; xd]`` (size 12H), of the positions and of the rotation coordinates
    of all hands: ``(pos (3H,), rot (3H,))`` (velocities: add 6H)."""
    H = int(n_hands)
    pos = np.concatenate([np.arange(6 * h, 6 * h + 3) for h in range(H)])
    return pos, pos + 3


@dataclass(frozen=True)
class PosePlan:
    """A pose plan: the tangent-space :class:`~.lqt.LQTPlan` and its poses on the manifold.

    ``lqt``: the LQT solution over ``zeta = [p_1, theta_1, ..., v_1, omega_1, ...]`` (``lqt.u`` the
    accelerations ``[a_1, alpha_1, ...]`` (T-1, 6H), ``lqt.Sigma_u`` their per-step covariances, ``lqt.gains``
    the feedback ``K_t`` (6H, 12H)); ``positions`` (T, H, 3) [m]; ``orientations`` (T, H, 4) unit
    quaternions; ``angular_velocities`` (T, H, 3) [rad/s] (world); ``reference`` (T, H, 4) the orientations it
    was linearised around and ``offsets`` (T, H, 3) [rad] the accumulated ``c_t``.
    """

    lqt: LQTPlan
    positions: np.ndarray
    orientations: np.ndarray
    angular_velocities: np.ndarray
    reference: np.ndarray
    offsets: np.ndarray

    @property
    def u(self) -> np.ndarray:
        return self.lqt.u

    @property
    def Sigma_u(self) -> np.ndarray:
        return self.lqt.Sigma_u


class PoseLQT:
    """Multi-frame pose LQT for ``n_hands`` hands over a horizon of ``T`` steps of ``dt`` [s].

    ``solve(mu, Q, R, pose0, twist0, reference=None, n_iter=1)``:

    - ``mu`` (P, T, 13H) per-frame world targets on the pose manifold (see module docstring);
    - ``Q`` (P, T, 12H, 12H) their precisions in the tangent space at each target (world coordinates);
    - ``R``: control precision, scalar, (6H, 6H) or (T-1, 6H, 6H) (units of 1/acceleration²);
    - ``pose0`` (7H,) ``[p_1, q_1, ...]`` and ``twist0`` (6H,) ``[v_1, omega_1, ...]``: the current state;
    - ``reference`` (T, H, 4): orientations to linearise around (the previous plan); default: at each
      step, the target orientation of the frame with the largest rotational precision;
    - ``n_iter``: linearise-and-solve passes (each later pass around the previous pass's plan).
    """

    def __init__(self, n_hands: int, dt: float, T: int, backend: str = "auto") -> None:
        if isinstance(n_hands, bool) or not isinstance(n_hands, (int, np.integer)) or n_hands < 1:
            raise InputError(f"n_hands: expected a positive integer, got {n_hands!r}")
        self.H = int(n_hands)
        self.D = 6 * self.H
        self.T = int(T)
        self.dt = float(dt)
        A, B = double_integrator(self.D, self.dt)
        self.solver = MultiFrameLQT(A, B, self.T, backend=backend)
        self.manifold = pose_manifold(self.H, velocities=True)
        self._pos, self._rot = pose_state_index(self.H)
        # point layout: per hand p (3) then q (4); then the velocities (6H)
        self._p_at = np.array([7 * h for h in range(self.H)])
        self._q_at = self._p_at + 3

    # -- helpers ----------------------------------------------------------------------------------
    def _check(self, mu: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu = np.asarray(mu, float)
        Q = np.asarray(Q, float)
        n_p, n = self.manifold.point_dim, self.manifold.tangent_dim
        if mu.ndim == 2:
            mu = mu[None]
        if Q.ndim == 3:
            Q = Q[None]
        if mu.shape[1:] != (self.T, n_p) or Q.shape != mu.shape[:2] + (n, n):
            raise InputError(f"mu, Q: expected (P, {self.T}, {n_p}) and (P, {self.T}, {n}, {n}), got {mu.shape}, {Q.shape}")
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(Q))):
            raise InputError("mu, Q: contain NaN or inf")
        return mu, Q

    def target_orientations(self, mu: np.ndarray) -> np.ndarray:
        """Per-frame target orientations (P, T, H, 4) of targets ``mu (P, T, 13H)``."""
        return np.stack([mu[..., i : i + 4] for i in self._q_at], axis=-2)

    def default_reference(self, mu: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """At each step and hand, the target orientation of the frame with the largest rotational precision (trace)."""
        mu, Q = self._check(mu, Q)
        qs = quat_normalize(self.target_orientations(mu), "mu")  # (P, T, H, 4)
        tr = np.stack([np.trace(Q[..., r : r + 3, r : r + 3], axis1=-2, axis2=-1) for r in self._rot[::3]], axis=-1)
        best = np.argmax(tr, axis=0)  # (T, H)
        return np.take_along_axis(qs, best[None, ..., None], axis=0)[0]

    def linearise(self, mu: np.ndarray, Q: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets ``m (P, T, 12H)`` and precisions ``Q' (P, T, 12H, 12H)`` in the LQT coordinates around
        ``reference (T, H, 4)``, and the offsets ``c (T, H, 3)`` [rad] (module docstring)."""
        mu, Q = self._check(mu, Q)
        r = quat_normalize(np.asarray(reference, float), "reference")
        if r.shape != (self.T, self.H, 4):
            raise InputError(f"reference: expected ({self.T}, {self.H}, 4), got {r.shape}")
        c = np.zeros((self.T, self.H, 3))
        c[1:] = np.cumsum(_S3.log(r[:-1], r[1:]), axis=0)
        P = mu.shape[0]
        H, D = self.H, self.D
        m = np.empty((P, self.T, 2 * D))
        qs = self.target_orientations(mu)  # (P, T, H, 4)
        for h in range(H):
            m[..., 6 * h : 6 * h + 3] = mu[..., self._p_at[h] : self._p_at[h] + 3]
            m[..., 6 * h + 3 : 6 * h + 6] = c[None, :, h] + _S3.log(r[None, :, h], qs[:, :, h])
        m[..., D:] = mu[..., 7 * H :]
        # Gamma Q Gamma^T with Gamma = blockdiag(I, G_h, ...): rotate the rows and columns of each hand's
        # rotation block by the transport T_mu -> T_r (a rotation).
        G = quat_to_matrix(quat_exp(0.5 * _S3.log(qs, r[None])))  # (P, T, H, 3, 3)
        Qt = Q.copy()
        for h in range(H):
            s = slice(6 * h + 3, 6 * h + 6)
            Qt[..., s, :] = G[:, :, h] @ Qt[..., s, :]
            Qt[..., :, s] = Qt[..., :, s] @ np.swapaxes(G[:, :, h], -1, -2)
        return m, 0.5 * (Qt + np.swapaxes(Qt, -1, -2)), c

    def state(self, pose0: np.ndarray, twist0: np.ndarray, reference0: np.ndarray) -> np.ndarray:
        """The LQT state ``zeta_0`` of the current pose and twist, around ``reference0 (H, 4)`` (c_0 = 0)."""
        pose0 = np.asarray(pose0, float).reshape(-1)
        twist0 = np.asarray(twist0, float).reshape(-1)
        if pose0.shape != (7 * self.H,) or twist0.shape != (6 * self.H,):
            raise InputError(f"pose0, twist0: expected ({7 * self.H},) and ({6 * self.H},), got {pose0.shape}, {twist0.shape}")
        z = np.empty(2 * self.D)
        for h in range(self.H):
            z[6 * h : 6 * h + 3] = pose0[7 * h : 7 * h + 3]
            q = quat_normalize(pose0[7 * h + 3 : 7 * h + 7], "pose0")
            z[6 * h + 3 : 6 * h + 6] = _S3.log(reference0[h], q)
        z[self.D :] = twist0
        return z

    # -- solve ------------------------------------------------------------------------------------
    def solve(self, mu, Q, R, pose0, twist0, reference=None, n_iter: int = 1) -> PosePlan:
        mu, Q = self._check(mu, Q)
        if int(n_iter) < 1:
            raise InputError(f"n_iter: expected at least 1 pass, got {n_iter!r}")
        ref = self.default_reference(mu, Q) if reference is None else np.asarray(reference, float)
        plan = None
        for _ in range(int(n_iter)):
            m, Qt, c = self.linearise(mu, Q, ref)
            zeta0 = self.state(pose0, twist0, quat_normalize(ref[0], "reference"))
            lqt = self.solver.solve(m, Qt, R, zeta0)
            plan = self._poses(lqt, ref, c)
            ref = plan.orientations
        return plan

    def _poses(self, lqt: LQTPlan, ref: np.ndarray, c: np.ndarray) -> PosePlan:
        z = lqt.zeta
        pos = np.stack([z[:, 6 * h : 6 * h + 3] for h in range(self.H)], axis=1)
        theta = np.stack([z[:, 6 * h + 3 : 6 * h + 6] for h in range(self.H)], axis=1)
        q = _S3.exp(quat_normalize(ref, "reference"), theta - c)
        omega = np.stack([z[:, self.D + 6 * h + 3 : self.D + 6 * h + 6] for h in range(self.H)], axis=1)
        return PosePlan(lqt, pos, q, omega, np.asarray(ref, float), c)
