"""Hand poses in the assistant (issue 14): the pose model's pieces the model, the planner and the tick share.

A task whose hands are poses (``[model] orientation = true``) is learned on ``(R^3 x S^3)^H x R^{6H}``
(:func:`teleassist.manifold.pose_manifold` with velocities; points ``[p_1, q_1, ..., v_1, omega_1, ...]``
[m, unit quaternion (x, y, z, w), m/s, rad/s], tangent vectors ``[dp_1, dtheta_1, ..., dv_1, domega_1, ...]``)
by the Riemannian TP-GMM (:class:`~teleassist.manifold.ManifoldTPGMM`). Its *position marginal* (the same
components, their means' positions and linear velocities and the covariances' blocks of them) is an ordinary
Euclidean :class:`~teleassist.learn.TPGMM` over ``[x_1..x_H, xd_1..xd_H]``: a frame's action on positions
and velocities is the same in both (``R x + p``, ``R v``), so the phase, the gripper per component, the
progress test and the displayed whole-task plan read that marginal exactly as they read a position model,
with the pose model's components and time model.

Pure numpy (no robot): the tick's use of the plans is in :mod:`.tick`.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..frames import Frame
from ..manifold import ManifoldFrame, ManifoldTPGMM, pose_manifold
from ..manifold.mixture import ManifoldEMResult

__all__ = [
    "GRIP_FREE_STD_DEG",
    "POSE_FIT_STEP",
    "GripFrame",
    "grip_pose_model",
    "marginal_indices",
    "pose_frames",
    "pose_reg",
    "pose_targets_weighted",
    "pose_tpgmm_from_parameters",
    "position_marginal",
    "separate_position_orientation",
]

#: the pose model is fitted on every ``POSE_FIT_STEP``-th sample of the demonstrations (0.04 s at the
#: task's 0.01 s): the Riemannian EM costs ~20-35 s on the 8 full-rate valve demonstrations, ~6 s so;
#: the angular velocities are recomputed on that grid (:meth:`OrientedDemonstration.subsampled`).
POSE_FIT_STEP = 4


def pose_reg(reg, n_hands: int) -> float | np.ndarray:
    """The pose model's covariance floor from the task's ``[model] reg``: a number as it is (every
    tangent coordinate: m², rad², (m/s)², (rad/s)²), or ``[pose, velocity]`` as the tangent vector
    ``[pose] * 6 per hand + [velocity] * 6 per hand`` (positions and rotation coordinates, then linear
    and angular velocities; a bimanual task's 1 mm floor on the grasp poses, 1 cm/s on the rates)."""
    r = np.asarray(reg, float)
    if r.ndim == 0:
        return float(r)
    if r.shape != (2,):
        raise InputError(f"reg: expected a number or [pose, velocity], got {np.asarray(reg).tolist()!r}")
    H = int(n_hands)
    return np.concatenate([np.full(6 * H, r[0]), np.full(6 * H, r[1])])


def marginal_indices(n_hands: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the position marginal ``[x_1..x_H, xd_1..xd_H]`` in a pose point (13H) and in its
    tangent space (12H): ``(point (6H,), tangent (6H,))``."""
    H = int(n_hands)
    pt = np.concatenate([np.arange(7 * h, 7 * h + 3) for h in range(H)] + [7 * H + np.arange(6 * h, 6 * h + 3) for h in range(H)])
    tg = np.concatenate([np.arange(6 * h, 6 * h + 3) for h in range(H)] + [6 * H + np.arange(6 * h, 6 * h + 3) for h in range(H)])
    return pt, tg


def position_marginal(tp: ManifoldTPGMM, n_hands: int, reg, init: str):
    """The Euclidean :class:`~teleassist.learn.TPGMM` of the pose model's positions and linear
    velocities (module docstring): its priors, the means' and covariances' position blocks."""
    from ..learn import TPGMM

    pt, tg = marginal_indices(n_hands)
    return TPGMM.from_parameters(tp.priors, tp.means[..., pt], tp.covariances[..., tg[:, None], tg[None, :]],
                                 dt=float(tp.dt), reg=reg, init=init)


def separate_position_orientation(tp: ManifoldTPGMM, n_hands: int) -> ManifoldTPGMM:
    """The pose model with every component's covariance, in every frame, cut into two blocks: the hands'
    positions and linear velocities (``[dp_1..dp_H, dv_1..dv_H]``), and their orientations and angular
    velocities; the covariances between the two set to 0 (each block as fitted: the hands' positions stay
    coupled with each other, and their orientations with each other). A copy; its priors, means, EM
    diagnostics and responsibilities are ``tp``'s.

    Why (``[model] pose_coupling = "separate"``): a frame's position-orientation covariance, estimated from a
    dozen demonstrations, acts as a regression of the position on the orientation (and back) whose slope
    ``Sigma_p,theta Sigma_theta,theta^-1`` no demonstration constrains beyond the demonstrated range. Out of it
    the frames' predictions of the wrist's orientation disagree (the box yawed 6-13 deg beyond the
    demonstrated +-12 deg), and through that slope the product moved the approach's positions by 1.5-4 cm
    (and the grip's roll by degrees) from where the positions alone put them: bimanual_reach_pose autonomous
    out_of_range seed 0 closed at 6.09 s with the left hand 6.6 deg off its grip; separated, 3.83 s and 2.5
    deg (notes/s18/box18.md). The block diagonal of a positive definite matrix is positive definite."""
    import copy
    import dataclasses

    _, tg = marginal_indices(n_hands)
    n = 12 * int(n_hands)
    rot = np.setdiff1d(np.arange(n), tg)
    if tp.covariances.shape[-1] != n:
        raise InputError(f"pose model: covariances of size {tp.covariances.shape[-1]}, expected {n} for {n_hands} hand(s)")
    C = np.array(tp.covariances, float, copy=True)
    C[..., tg[:, None], rot[None, :]] = 0.0
    C[..., rot[:, None], tg[None, :]] = 0.0
    out = copy.copy(tp)
    out._result = dataclasses.replace(tp._result, covariances=C)
    return out


def pose_tpgmm_from_parameters(n_hands: int, priors: np.ndarray, means: np.ndarray, covariances: np.ndarray,
                               reg=1e-8, dt: float = float("nan")) -> ManifoldTPGMM:
    """A :class:`ManifoldTPGMM` on the hands' pose manifold from its parameters (a saved model):
    ``priors (K,)``, ``means (P, K, 13H)`` (unit quaternions), ``covariances (P, K, 12H, 12H)``
    (symmetric positive definite), each checked (:class:`~teleassist.errors.InputError`)."""
    M = pose_manifold(int(n_hands), velocities=True)
    priors = np.asarray(priors, float)
    means = np.asarray(means, float)
    covs = np.asarray(covariances, float)
    n_p, n = M.point_dim, M.tangent_dim
    if means.ndim != 3 or means.shape[2] != n_p or priors.shape != (means.shape[1],) or covs.shape != means.shape[:2] + (n, n):
        raise InputError(f"pose model: inconsistent shapes priors {priors.shape}, means {means.shape} (P, K, {n_p}), "
                         f"covariances {covs.shape} (P, K, {n}, {n})")
    if not (np.all(np.isfinite(priors)) and np.all(np.isfinite(means)) and np.all(np.isfinite(covs))) or np.any(priors < 0):
        raise InputError("pose model: priors, means and covariances must be finite (priors >= 0)")
    q = np.stack([means[..., 7 * h + 3 : 7 * h + 7] for h in range(int(n_hands))], axis=-2)
    if np.any(np.abs(np.linalg.norm(q, axis=-1) - 1.0) > 1e-6):
        raise InputError("pose model: the means' orientations are not unit quaternions")
    if np.any(np.abs(covs - np.swapaxes(covs, -1, -2)) > 1e-9 * np.maximum(1.0, np.abs(covs).max())):
        raise InputError("pose model: covariances not symmetric")
    if np.any(np.linalg.eigvalsh(covs)[..., 0] <= 0):
        raise InputError("pose model: covariances not positive definite")
    K = means.shape[1]
    tp = ManifoldTPGMM(M, K, reg=reg)
    tp._result = ManifoldEMResult(priors, means, covs, np.zeros(1), np.zeros((K, 0)), 0, True, 0)
    tp.dt = float(dt)
    return tp


class GripFrame(Frame):
    """A task frame that also carries the *grip*: the rotation ``orientation`` (3, 3) by which the frame
    acts on the hands' orientations, where a plain frame acts by its pose's rotation (``A[:3, :3]``) on
    positions and orientations alike. A task parameter as the pose is (TP-GMM: the frames are what the
    scene gives): a valve's handle is round about its axis (the frame's z), so the roll of a grip about it is
    the scene's choice (:func:`teleassist.scenarios.oriented.scene_grip`, the wrist's margin over the turn),
    not the handle's; the frame's pose gives the positions and the grip the orientations. Built by
    :meth:`teleassist.assistant.Assistant.set_frames` from its ``orientations``."""

    __slots__ = ("orientation",)

    def __init__(self, A: np.ndarray, b: np.ndarray, orientation: np.ndarray, name: str = "frame") -> None:
        super().__init__(A, b, name=name)
        R = np.asarray(orientation, float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-8) or np.linalg.det(R) < 0:
            raise InputError(f"frame {self.name!r}: orientation: expected a (3, 3) rotation, got {R.tolist()!r}")
        self.orientation = R.copy()


def pose_frames(manifold, frames: Sequence) -> list[ManifoldFrame]:
    """The :class:`ManifoldFrame` of each task frame (a :class:`teleassist.frames.Frame` of a rigid
    pose: its first 3 x 3 block the rotation, its ``b[:3]`` the origin [m]); a :class:`GripFrame` acts
    on orientations by its grip."""
    from ..manifold.geometry import quat_from_matrix

    out = []
    for f in frames:
        A, b = np.asarray(f.A, float), np.asarray(f.b, float)
        R_grip = getattr(f, "orientation", None)
        if R_grip is None or np.array_equal(R_grip, A[:3, :3]):  # a roll of 0: the plain frame, bit for bit
            out.append(ManifoldFrame.from_pose(manifold, A[:3, :3], b[:3], name=getattr(f, "name", "frame")))
        else:
            out.append(ManifoldFrame(manifold, A[:3, :3], b[:3], quat_from_matrix(R_grip), name=getattr(f, "name", "frame")))
    return out


def grip_pose_model(tp: ManifoldTPGMM, frames: Sequence, grip: np.ndarray) -> ManifoldTPGMM:
    """The pose model for frames of which one carries a grip (:class:`GripFrame`, the scene's task
    parameter): ``tp`` itself when none does, or when the grip is the frame's own rotation (a roll of
    exactly 0, every demonstrated scene's grip: today's model, bit for bit).

    The grip frame acts on the orientations by its grip (:func:`pose_frames`) and keeps the
    demonstrations' Gaussians (the grip relative to the handle, and the rim's geometry the turn uses).
    Every *other* frame's covariances, in a copy, say less where the demonstrations cannot speak for a
    rolled grip (a rolled grip means a scene no demonstration covers: they all need the habitual one):

    * on the components that hold (``grip (K,) > 0.5``, the gripper closed), the variance
      ``(GRIP_FREE_STD_DEG)^2`` is added to each hand's orientation about the grip frame's z axis (the
      handle's axis of symmetry, in that frame's coordinates). The demonstrations' grips never rolled
      about it, so a frame other than the object's is as sure of the roll 0 as the object's frame (std
      1.8-4.0 deg against 1.6 deg), and the product of the frames' precisions (TP-GMM) would split a rolled
      grip between them (valve_turn_pose out_of_range, rolled 20-40 deg: the grasp component 14-30 deg
      from the scene's grip with the grip in the valve frame alone);
    * on the same held components, without their position-orientation cross-covariances (as
      :func:`separate_position_orientation` does). In a frame other than the object's that block is a
      regression, across the demonstrated scenes, of the held wrist's orientation on its position, which
      out of their range only extrapolates (the swing error, 6-8 deg); while the hand holds, its
      orientation is the grip's, which the grip frame gives. The free components (the approach) keep
      theirs: there the hand's orientation does co-vary with where it is on its way, and dropping it
      there too made the grasp ~1.5 s sooner and the reacting person (shared out_of_range plain seed 3)
      fell behind, disagreed, and drove the yielded wheel back (notes/s21/grip21.md).

    Turning the other frames' held Gaussians by the roll instead (the same roll seen from every frame)
    was measured worse: the turn stalls on the 40 deg scenes (notes/s21/grip21.md).
    """
    g = [j for j, f in enumerate(frames) if getattr(f, "orientation", None) is not None]
    if not g:
        return tp
    if len(g) > 1:
        raise InputError(f"frames: one frame may carry a grip, got {len(g)} ({[frames[j].name for j in g]})")
    R_frame = np.asarray(frames[g[0]].A, float)[:3, :3]
    if np.array_equal(np.asarray(frames[g[0]].orientation, float), R_frame):
        return tp
    import copy
    import dataclasses

    H = (tp.covariances.shape[-1]) // 12
    _, tg = marginal_indices(H)
    rot = np.setdiff1d(np.arange(12 * H), tg)
    axis = R_frame[:, 2]  # the grip frame's z in the world
    s2 = math.radians(GRIP_FREE_STD_DEG) ** 2
    C = np.array(tp.covariances, float, copy=True)
    for j, f in enumerate(frames):
        if j == g[0]:
            continue
        a = np.asarray(f.A, float)[:3, :3].T @ axis  # in frame j's coordinates (a rotation's inverse)
        for k in range(C.shape[1]):
            if grip[k] > 0.5:
                C[j, k][np.ix_(tg, rot)] = 0
                C[j, k][np.ix_(rot, tg)] = 0
                for h in range(H):
                    C[j, k][6 * h + 3 : 6 * h + 6, 6 * h + 3 : 6 * h + 6] += s2 * np.outer(a, a)
    out = copy.copy(tp)
    out._result = dataclasses.replace(tp._result, covariances=C)
    return out


#: [deg] the standard deviation added, about a grip frame's z axis (the handle's axis of symmetry), to the
#: other frames' orientation covariances on the held components when the grip is rolled (:func:`grip_pose_model`)
GRIP_FREE_STD_DEG = 60.0


def world_components(tp: ManifoldTPGMM, mframes: Sequence[ManifoldFrame]) -> tuple[np.ndarray, np.ndarray]:
    """Each component seen from each frame, in the world: means ``(P, K, n_p)`` and precisions
    ``(P, K, n, n)`` in the tangent space at each world mean."""
    mu = np.stack([f.to_world(tp.means[j]) for j, f in enumerate(mframes)])
    Q = np.stack([f.precision_to_world(tp.covariances[j]) for j, f in enumerate(mframes)])
    return mu, 0.5 * (Q + np.swapaxes(Q, -1, -2))


def pose_targets_weighted(M, mu_w: np.ndarray, Q_w: np.ndarray, h: np.ndarray, cache: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame world targets along a *soft* state sequence ``h (K, T)`` on the manifold: the
    manifold version of :meth:`teleassist.learn.TPGMM.targets_weighted` (log-linear pooling of the
    components, ``prod_k N_M(mu_k, Sigma_k)^{h_kt}``), computed in the tangent space at each step's
    dominant component ``b_t = argmax_k h_kt`` (one Gauss-Newton step of the pooled mean):

    ``Q_t = sum_k h_kt G_k Q_k G_k^T``, ``mu_t = Exp_{b_t}(Q_t^-1 sum_k h_kt G_k Q_k G_k^T Log_{b_t}(mu_k))``

    with ``G_k`` the parallel transport from ``T_{mu_k}`` to ``T_{b_t}``; ``Q_t`` is left in ``T_{b_t}``
    (the pooled mean is within the components' spread of ``b_t``: a second-order difference). With
    one-hot weights it is the components themselves. ``mu_w (P, K, n_p)``, ``Q_w (P, K, n, n)``
    (:func:`world_components`); returns ``mu (P, T, n_p)``, ``Q (P, T, n, n)``. ``cache``: a dict
    kept while ``mu_w, Q_w`` are the same (the frames), holding each dominant component's transported
    terms (they depend on the frames only)."""
    h = np.asarray(h, float)
    P, K, n_p = mu_w.shape
    n = Q_w.shape[-1]
    if h.ndim != 2 or h.shape[0] != K or not np.all(np.isfinite(h)) or np.any(h < 0):
        raise InputError(f"h: expected non-negative finite weights of shape ({K}, T), got {h.shape}")
    T = h.shape[1]
    base = np.argmax(h, axis=0)
    mu = np.empty((P, T, n_p))
    Q = np.empty((P, T, n, n))
    for b in np.unique(base):
        cols = np.flatnonzero(base == b)
        at = mu_w[:, b : b + 1]  # (P, 1, n_p)
        terms = None if cache is None else cache.get(int(b))
        if terms is None:
            U = M.log(at, mu_w)  # (P, K, n) at b
            G = M.transport_matrix(mu_w, at)  # (P, K, n, n): T_mu_k -> T_b
            Qb = G @ Q_w @ np.swapaxes(G, -1, -2)
            terms = (Qb, np.einsum("pkij,pkj->pki", Qb, U))
            if cache is not None:
                cache[int(b)] = terms
        Qb, eta_b = terms
        hc = h[:, cols]
        Qc = np.einsum("kt,pkij->ptij", hc, Qb)
        Qc = 0.5 * (Qc + np.swapaxes(Qc, -1, -2))
        delta = np.linalg.solve(Qc, np.einsum("kt,pki->pti", hc, eta_b)[..., None])[..., 0]
        mu[:, cols] = M.exp(np.broadcast_to(at, (P, cols.size, n_p)), delta)
        Q[:, cols] = Qc
    return mu, Q


def pose_ik(robot, frame_ids: Sequence[int], poses: Sequence[tuple[np.ndarray, np.ndarray]], q0: np.ndarray,
            iterations: int = 200, tol: tuple[float, float] = (1e-4, 1e-3)) -> tuple[np.ndarray, float, float]:
    """A configuration within the joint limits that puts each frame ``frame_ids[i]`` at ``poses[i] =
    (position (3,) [m], rotation (3, 3))`` (world): damped least squares from ``q0`` with an active set
    on the limits (a joint on a limit that the step would push further out is left out of that step, the
    others make up for it), in the tasks' null space back towards ``robot.q_default``, each step at most
    0.3 rad. Returns (q, largest position error [m], largest orientation error [rad])."""
    import pinocchio as pin

    model = robot.model
    data = model.createData()
    q = np.array(q0, float)
    lo, hi = np.asarray(robot.q_min, float), np.asarray(robot.q_max, float)
    limited = np.isfinite(lo) & np.isfinite(hi)
    n = 6 * len(frame_ids)
    ep = eo = np.inf
    for _ in range(int(iterations)):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        e = np.empty(n)
        J = np.empty((n, model.nv))
        for i, (fid, (p, R)) in enumerate(zip(frame_ids, poses)):
            M = data.oMf[fid]
            e[6 * i : 6 * i + 3] = np.asarray(p, float) - M.translation
            e[6 * i + 3 : 6 * i + 6] = pin.log3(np.asarray(R, float) @ M.rotation.T)  # world rotation error
            J[6 * i : 6 * i + 6] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        ep = max(float(np.linalg.norm(e[6 * i : 6 * i + 3])) for i in range(len(frame_ids)))
        eo = max(float(np.linalg.norm(e[6 * i + 3 : 6 * i + 6])) for i in range(len(frame_ids)))
        if ep < tol[0] and eo < tol[1]:
            break
        back = 0.1 * pin.difference(model, q, robot.q_default)
        free = np.ones(model.nv, bool)
        dq = np.zeros(model.nv)
        for _k in range(4):
            Jf = J[:, free]
            A = Jf.T @ np.linalg.inv(Jf @ Jf.T + 1e-4 * np.eye(n))
            dq = np.zeros(model.nv)
            dq[free] = A @ e + back[free] - A @ (Jf @ back[free])
            out = limited & (((q <= lo + 1e-9) & (dq < 0)) | ((q >= hi - 1e-9) & (dq > 0)))
            if not out.any():
                break
            free &= ~out
        norm = float(np.linalg.norm(dq))
        if norm > 0.3:
            dq *= 0.3 / norm
        q = pin.integrate(model, q, dq)
        q[limited] = np.clip(q[limited], lo[limited], hi[limited])
    return q, ep, eo
