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
from ..errors import NotPositiveDefiniteError
from .lifted import double_integrator
from .lqt import _PSD_RTOL, _SYM_RTOL, HAVE_NUMBA, LQTPlan, MultiFrameLQT, _as_control_precision, _numba, fuse_frames

if HAVE_NUMBA:
    from .lqt import _nb_symmetric_part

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


if HAVE_NUMBA:

    @_numba.njit(cache=True, nogil=True)
    def _nb_qlog_rel(p, q, out):  # pragma: no cover - compiled
        """out = Log_q(p) = log(p (x) q^-1) (rotation vector, world), quaternions (x, y, z, w)."""
        # a = p (x) conj(q)
        qx, qy, qz, qw = -q[0], -q[1], -q[2], q[3]
        px, py, pz, pw = p[0], p[1], p[2], p[3]
        ax = pw * qx + qw * px + (py * qz - pz * qy)
        ay = pw * qy + qw * py + (pz * qx - px * qz)
        az = pw * qz + qw * pz + (px * qy - py * qx)
        aw = pw * qw - (px * qx + py * qy + pz * qz)
        if aw < 0.0:
            ax, ay, az, aw = -ax, -ay, -az, -aw
        sn = np.sqrt(ax * ax + ay * ay + az * az)
        if sn < 1e-6:
            k = 2.0 / aw * (1.0 - sn * sn / (3.0 * aw * aw))
        else:
            k = 2.0 * np.arctan2(sn, aw) / sn
        out[0] = k * ax
        out[1] = k * ay
        out[2] = k * az

    @_numba.njit(cache=True, nogil=True)
    def _nb_rot_half(w, G):  # pragma: no cover - compiled
        """G = R(exp(w / 2)): the rotation by half the rotation vector w (Rodrigues)."""
        th = 0.5 * np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        if th < 1e-8:
            a = 1.0 - th * th / 6.0
            b = 0.5 - th * th / 24.0
        else:
            a = np.sin(th) / th
            b = (1.0 - np.cos(th)) / (th * th)
        x, y, z = 0.5 * w[0], 0.5 * w[1], 0.5 * w[2]
        G[0, 0] = 1.0 - b * (y * y + z * z)
        G[0, 1] = -a * z + b * x * y
        G[0, 2] = a * y + b * x * z
        G[1, 0] = a * z + b * x * y
        G[1, 1] = 1.0 - b * (x * x + z * z)
        G[1, 2] = -a * x + b * y * z
        G[2, 0] = -a * y + b * x * z
        G[2, 1] = a * x + b * y * z
        G[2, 2] = 1.0 - b * (x * x + y * y)

    @_numba.njit(cache=True, nogil=True)
    def _nb_linearise(mu, ref, H):  # pragma: no cover - compiled
        """m (P, T, 12H), G (P, T, H, 3, 3) = transports T_mu -> T_r, c (T, H, 3) (module docstring)."""
        P, T, n_p = mu.shape
        D = 6 * H
        m = np.empty((P, T, 2 * D))
        G = np.empty((P, T, H, 3, 3))
        c = np.zeros((T, H, 3))
        w = np.empty(3)
        for h in range(H):
            for t in range(1, T):
                _nb_qlog_rel(ref[t, h], ref[t - 1, h], w)
                for a in range(3):
                    c[t, h, a] = c[t - 1, h, a] + w[a]
        for j in range(P):
            for t in range(T):
                for h in range(H):
                    for a in range(3):
                        m[j, t, 6 * h + a] = mu[j, t, 7 * h + a]
                    _nb_qlog_rel(mu[j, t, 7 * h + 3 : 7 * h + 7], ref[t, h], w)
                    for a in range(3):
                        m[j, t, 6 * h + 3 + a] = c[t, h, a] + w[a]
                    # transport T_mu -> T_r: R(exp(Log_mu(r) / 2)) with Log_mu(r) = -Log_r(mu)
                    for a in range(3):
                        w[a] = -w[a]
                    _nb_rot_half(w, G[j, t, h])
                for a in range(D):
                    m[j, t, D + a] = mu[j, t, 7 * H + a]
        return m, G, c

    @_numba.njit(cache=True, nogil=True)
    def _nb_state(pose0, twist0, ref0, H):  # pragma: no cover - compiled
        """zeta_0 (12H,) of ``PoseLQT.state`` (reference ``ref0 (H, 4)`` unit); ok False if a quaternion of
        pose0 is not finite or is zero."""
        D = 6 * H
        z = np.empty(2 * D)
        q = np.empty(4)
        w = np.empty(3)
        for h in range(H):
            n = 0.0
            for a in range(4):
                q[a] = pose0[7 * h + 3 + a]
                n += q[a] * q[a]
            n = np.sqrt(n)
            if not (n >= 1e-12 and n < np.inf):
                return z, False
            for a in range(4):
                q[a] /= n
            for a in range(3):
                z[6 * h + a] = pose0[7 * h + a]
            _nb_qlog_rel(q, ref0[h], w)
            for a in range(3):
                z[6 * h + 3 + a] = w[a]
        for a in range(D):
            z[D + a] = twist0[a]
        return z, True

    @_numba.njit(cache=True, nogil=True)
    def _nb_poses(z, ref, c, H):  # pragma: no cover - compiled
        """Positions (T, H, 3), orientations ``Exp_{r_t}(theta_t - c_t) = exp(theta_t - c_t) (x) r_t``
        (T, H, 4) and angular velocities (T, H, 3) of the LQT states ``z (T, 12H)``; ``ref`` unit."""
        T = z.shape[0]
        D = 6 * H
        pos = np.empty((T, H, 3))
        q = np.empty((T, H, 4))
        om = np.empty((T, H, 3))
        for t in range(T):
            for h in range(H):
                wx = z[t, 6 * h + 3] - c[t, h, 0]
                wy = z[t, 6 * h + 4] - c[t, h, 1]
                wz = z[t, 6 * h + 5] - c[t, h, 2]
                th = np.sqrt(wx * wx + wy * wy + wz * wz)
                half = 0.5 * th
                if half < 1e-8:
                    k = 0.5 - th * th / 48.0
                else:
                    k = np.sin(half) / th
                ex, ey, ez, ew = k * wx, k * wy, k * wz, np.cos(half)
                rx, ry, rz, rw = ref[t, h, 0], ref[t, h, 1], ref[t, h, 2], ref[t, h, 3]
                # e (x) r
                q[t, h, 0] = ew * rx + rw * ex + (ey * rz - ez * ry)
                q[t, h, 1] = ew * ry + rw * ey + (ez * rx - ex * rz)
                q[t, h, 2] = ew * rz + rw * ez + (ex * ry - ey * rx)
                q[t, h, 3] = ew * rw - (ex * rx + ey * ry + ez * rz)
                for a in range(3):
                    pos[t, h, a] = z[t, 6 * h + a]
                    om[t, h, a] = z[t, D + 6 * h + 3 + a]
        return pos, q, om

    @_numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
    def _nb_transport_fuse(m, Q, G, check, sym_rtol, psd_rtol):  # pragma: no cover - compiled
        """Fused ``Q_t = sum_j Gamma Q_t^(j) Gamma^T``, ``q_t``, ``c_t`` with Gamma = blockdiag(I, G_h, ...)
        rotating each hand's rotation rows/columns (6h+3..6h+5); status 0 ok, 3 asymmetric, 4 not PSD at (j, t)."""
        P, T, d = m.shape
        H = G.shape[2]
        Qs = np.zeros((T, d, d))
        q = np.zeros((T, d))
        c = np.zeros(T)
        S = np.empty((d, d))
        tmp = np.empty((3, d))
        L = np.zeros((d, d))
        for j in range(P):
            for t in range(T):
                status = _nb_symmetric_part(Q, j, t, S, L, check, sym_rtol, psd_rtol)
                if status:
                    return Qs, q, c, status, j, t
                for h in range(H):
                    r = 6 * h + 3
                    for a in range(3):  # rows: S[r:r+3, :] = G S[r:r+3, :]
                        for k in range(d):
                            tmp[a, k] = G[j, t, h, a, 0] * S[r, k] + G[j, t, h, a, 1] * S[r + 1, k] + G[j, t, h, a, 2] * S[r + 2, k]
                    for a in range(3):
                        for k in range(d):
                            S[r + a, k] = tmp[a, k]
                    for a in range(3):  # columns: S[:, r:r+3] = S[:, r:r+3] G^T
                        for k in range(d):
                            tmp[a, k] = G[j, t, h, a, 0] * S[k, r] + G[j, t, h, a, 1] * S[k, r + 1] + G[j, t, h, a, 2] * S[k, r + 2]
                    for a in range(3):
                        for k in range(d):
                            S[k, r + a] = tmp[a, k]
                for i in range(d):
                    sk = 0.0
                    for k in range(d):
                        Qs[t, i, k] += S[i, k]
                        sk += S[i, k] * m[j, t, k]
                    q[t, i] += sk
                    c[t] += m[j, t, i] * sk
        return Qs, q, c, 0, -1, -1


class PoseLQT:
    """Multi-frame pose LQT for ``n_hands`` hands over a horizon of ``T`` steps of ``dt`` [s].

    ``solve(mu, Q, R, pose0, twist0, reference=None, n_iter=1)``:

    - ``mu`` (P, T, 13H) per-frame world targets on the pose manifold (see module docstring);
    - ``Q`` (P, T, 12H, 12H) their precisions in the tangent space at each target (world coordinates);
    - ``R``: control precision, scalar, (6H, 6H) or (T-1, 6H, 6H) (units of 1/acceleration²);
    - ``pose0`` (7H,) ``[p_1, q_1, ...]`` and ``twist0`` (6H,) ``[v_1, omega_1, ...]``: the current state;
    - ``reference`` (T, H, 4): orientations to linearise around (the previous plan); default: at each
      step, the target orientation of the frame with the largest rotational precision;
    - ``n_iter``: linearise-and-solve passes (each later pass around the previous pass's plan);
    - ``check_inputs``: check that the targets are finite and every ``Q_t^(j)`` symmetric PSD (as
      :func:`~.lqt.solve_lqt`); a replanning caller whose targets were checked once may skip it.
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
        self._R_key: np.ndarray | None = None
        self._R_cache: np.ndarray | None = None

    # -- helpers ----------------------------------------------------------------------------------
    def _control_precision(self, R) -> np.ndarray:
        """``R (T-1, D, D)`` checked once per distinct ``R`` (replans usually keep it)."""
        key = np.asarray(R, float)
        if self._R_key is not None and key.shape == self._R_key.shape and np.array_equal(key, self._R_key):
            return self._R_cache
        self._R_cache = _as_control_precision(R, self.D, self.T)
        self._R_key = key.copy()
        return self._R_cache

    def _check(self, mu: np.ndarray, Q: np.ndarray, finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
        mu = np.asarray(mu, float)
        Q = np.asarray(Q, float)
        n_p, n = self.manifold.point_dim, self.manifold.tangent_dim
        if mu.ndim == 2:
            mu = mu[None]
        if Q.ndim == 3:
            Q = Q[None]
        if mu.shape[1:] != (self.T, n_p) or Q.shape != mu.shape[:2] + (n, n):
            raise InputError(f"mu, Q: expected (P, {self.T}, {n_p}) and (P, {self.T}, {n}, {n}), got {mu.shape}, {Q.shape}")
        if finite and not (np.all(np.isfinite(mu)) and np.all(np.isfinite(Q))):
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

    def linearise(self, mu: np.ndarray, Q: np.ndarray, reference: np.ndarray, full: bool = True):
        """Targets ``m (P, T, 12H)`` and precisions ``Q' (P, T, 12H, 12H)`` in the LQT coordinates around
        ``reference (T, H, 4)``, and the offsets ``c (T, H, 3)`` [rad] (module docstring). With
        ``full=False`` the transports ``G (P, T, H, 3, 3)`` instead of ``Q'`` (the compiled path fuses them)."""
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
        if not full:
            return m, G, c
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
    def solve(self, mu, Q, R, pose0, twist0, reference=None, n_iter: int = 1, check_inputs: bool = True) -> PosePlan:
        mu, Q = self._check(mu, Q, finite=check_inputs)
        if int(n_iter) < 1:
            raise InputError(f"n_iter: expected at least 1 pass, got {n_iter!r}")
        ref = self.default_reference(mu, Q) if reference is None else np.asarray(reference, float)
        Rt = self._control_precision(R)
        plan = None
        compiled = self.solver.backend == "numba"
        if compiled:
            pose0 = np.ascontiguousarray(pose0, dtype=float).reshape(-1)
            twist0 = np.ascontiguousarray(twist0, dtype=float).reshape(-1)
            if pose0.shape != (7 * self.H,) or twist0.shape != (6 * self.H,):
                raise InputError(f"pose0, twist0: expected ({7 * self.H},) and ({6 * self.H},), got {pose0.shape}, {twist0.shape}")
        for _ in range(int(n_iter)):
            if compiled:
                r = np.ascontiguousarray(ref, dtype=float)
                if r.shape != (self.T, self.H, 4):
                    raise InputError(f"reference: expected ({self.T}, {self.H}, 4), got {r.shape}")
                n = np.sqrt(np.einsum("thi,thi->th", r, r))[..., None]
                if not (np.all(np.isfinite(r)) and np.all(n >= 1e-12)):
                    raise InputError("reference: quaternions must be finite and nonzero")
                r = r / n
                zeta0, ok = _nb_state(pose0, twist0, r[0], self.H)
                if not ok:
                    raise InputError("pose0: quaternions must be finite and nonzero")
                m, G, c = _nb_linearise(mu, r, self.H)
                Qs, q, cc, status, j, t = _nb_transport_fuse(np.ascontiguousarray(m), np.ascontiguousarray(Q),
                                                              np.ascontiguousarray(G), check_inputs, _SYM_RTOL, _PSD_RTOL)
                if status:
                    what = "not symmetric" if status == 3 else "not positive semidefinite"
                    raise NotPositiveDefiniteError(f"Q: precision of frame {j} at step {t} is {what}")
            else:
                zeta0 = self.state(pose0, twist0, quat_normalize(ref[0], "reference"))
                m, Qt, c = self.linearise(mu, Q, ref)
                Qs, q, cc = fuse_frames(m, Qt, 2 * self.D, check=check_inputs, backend="numpy")
            lqt = self.solver.solve_fused(Qs, q, cc, Rt, zeta0)
            if compiled:
                pos, qo, om = _nb_poses(np.ascontiguousarray(lqt.zeta), r, c, self.H)
                plan = PosePlan(lqt, pos, qo, om, np.asarray(ref, float), c)
            else:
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
