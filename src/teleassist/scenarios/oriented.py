"""Scripted demonstrations that carry the hand's orientation (issue 14), for learning on R^3 x S^3.

:func:`oriented_valve_demonstrations` runs the valve task's scripted demonstrator
(:meth:`~teleassist.scenarios.task.Task.keyframes`, the same scenes, segments and positions as
:meth:`~teleassist.scenarios.task.Task.demonstrations`) and adds the orientation a real gripper must
have: from the rest orientation it turns during the approach (minimum-jerk in rotation) to the grasp
orientation ``R_valve Rz(a) R_grip`` (``R_grip`` a fixed gripper pose on the handle, tilted by
``GRASP_TILT_DEG`` from the rest orientation so the approach rotates), follows the rim while the valve
turns by ``theta`` (``a = theta s(t)`` with the segment's minimum-jerk phase), holds, and turns back to
a rest orientation while retracting. Per-demonstration variation: the start and home orientations
(``ORIENTATION_NOISE_DEG``), the grip on the handle (``GRIP_NOISE_DEG``), and sensor noise on every
sample (``SAMPLE_NOISE_DEG``). Angular velocities [rad/s] (world) are the finite differences of the
quaternions on the manifold (central inside, as :func:`numpy.gradient` gives the linear velocities).

This does not change the valve scenario's closed loop (a 3-D point grasp today): it is the data the
orientation learning is measured on (``benchmarks/orientation.py``); subsample with
:meth:`OrientedDemonstration.subsampled`, which recomputes the angular velocities on the coarser grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..errors import InputError
from ..manifold import ManifoldDemonstration, ManifoldFrame, pose_manifold, quat_conjugate, quat_exp, quat_from_matrix
from ..manifold.geometry import S3, quat_multiply

__all__ = ["OrientedDemonstration", "angular_velocities", "oriented_valve_demonstrations"]

GRASP_TILT_DEG = 35.0
ORIENTATION_NOISE_DEG = 6.0
GRIP_NOISE_DEG = 2.0
SAMPLE_NOISE_DEG = 0.2

_S3 = S3()


def angular_velocities(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World angular velocities (T, 3) [rad/s] of quaternions ``q (T, 4)`` at times ``t (T,)`` [s]: the
    rotation rate ``Log_{q_k}(q_{k+1}) / (t_{k+1} - t_k)`` of each interval, averaged over the two
    intervals around a sample inside (central, as :func:`numpy.gradient` for positions), one-sided at the
    ends. Sign-invariant (``Log`` picks the representative on ``q_k``'s hemisphere)."""
    q = np.asarray(q, float)
    t = np.asarray(t, float).reshape(-1)
    if q.shape != (t.size, 4) or t.size < 2:
        raise InputError(f"q, t: expected (T, 4) and (T,) with T >= 2, got {q.shape}, {t.shape}")
    step = _S3.log(q[:-1], q[1:]) / np.diff(t)[:, None]
    w = np.empty((t.size, 3))
    w[0], w[-1] = step[0], step[-1]
    w[1:-1] = 0.5 * (step[:-1] + step[1:])
    return w


@dataclass(frozen=True)
class OrientedDemonstration:
    """One valve demonstration with orientation: times ``t`` (T,) [s], ``positions`` (T, 3) [m],
    ``velocities`` (T, 3) [m/s], ``quaternions`` (T, 4) (x, y, z, w; sign continuous along time, w >= 0
    at the start), ``angular_velocities`` (T, 3) [rad/s] (world), ``grip`` (T,), the frame poses
    ``poses`` (robot, valve) as :class:`pinocchio.SE3` and the ``turn`` [rad] demonstrated."""

    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    quaternions: np.ndarray
    angular_velocities: np.ndarray
    grip: np.ndarray
    poses: tuple
    turn: float

    def manifold_demonstration(self, name: str = "demo") -> ManifoldDemonstration:
        """As points ``[p, q, v, omega]`` on ``R^3 x S^3 x R^6`` with the robot and valve frames."""
        M = pose_manifold(1, velocities=True)
        pts = np.hstack([self.positions, self.quaternions, self.velocities, self.angular_velocities])
        frames = tuple(ManifoldFrame.from_pose(M, pose, name=n) for n, pose in zip(("robot", "valve"), self.poses))
        return ManifoldDemonstration(self.t, pts, frames, name=name)

    def subsampled(self, step: int) -> OrientedDemonstration:
        """Every ``step``-th sample, with the angular velocities *recomputed* on the coarser grid
        (:func:`angular_velocities` of the kept quaternions). Keeping the fine-grid rates instead would
        hand a learner rates differenced over ``2 dt`` from noisy quaternions (``SAMPLE_NOISE_DEG``: about
        0.25 rad/s rms at dt = 0.01 s) while a model that differentiates its own states (``dq/dt`` of the
        kept quaternions) sees ``step`` times less noise -- not the same data. Linear velocities are the
        demonstrator's (noise-free positions) and are subsampled."""
        if isinstance(step, bool) or int(step) != step or step < 1:
            raise InputError(f"step: expected a positive integer, got {step!r}")
        k = int(step)
        t, q = self.t[::k], self.quaternions[::k]
        return OrientedDemonstration(t, self.positions[::k], self.velocities[::k], q, angular_velocities(q, t),
                                     self.grip[::k], self.poses, self.turn)


def _minjerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``Exp_q0(s Log_q0(q1))`` for phases ``s (N,)``."""
    w = _S3.log(q0, q1)
    return _S3.exp(q0, s[:, None] * w[None, :])


def _noisy(q: np.ndarray, deg: float, rng: np.random.Generator) -> np.ndarray:
    return quat_multiply(quat_exp(rng.normal(0.0, math.radians(deg), q.shape[:-1] + (3,))), q)


def oriented_valve_demonstrations(task, n: int, rng: np.random.Generator, robot=None,
                                  roll_deg: tuple[float, float] | None = None,
                                  yaw_deg: tuple[float, float] | None = None) -> list[OrientedDemonstration]:
    """``n`` valve demonstrations with the hand's orientation (module docstring).

    ``roll_deg = (lo, hi)`` [deg]: each scene's valve frame is also rotated about its own axis by an
    angle drawn uniformly from it -- where the handle starts on the wheel (a valve stays where its last
    turn left it), so the grasp orientation varies with the scene by large angles, not only by noise.
    ``yaw_deg = (lo, hi)`` [deg]: the valve's yaw about the world z axis drawn from this range instead of
    the task file's. ``None`` (default): the task file's scenes, and no extra random draw (the data are
    those of earlier sessions for the same ``rng``)."""
    for name, rng_ in (("roll_deg", roll_deg), ("yaw_deg", yaw_deg)):
        if rng_ is not None and (len(rng_) != 2 or not np.all(np.isfinite(rng_)) or rng_[0] > rng_[1]):
            raise InputError(f"{name}: expected (low, high) [deg] with low <= high, got {rng_!r}")
    if task.kind != "valve":
        raise InputError(f"task: oriented demonstrations exist for the valve task, got kind {task.kind!r}")
    from ..robot import load_robot
    from . import valve as valve_kind

    robot = load_robot(task.robot) if robot is None else robot
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, robot.q_default)
    rest_pose = robot.hand_placement(data, task.hands[0])
    rest = np.array([rest_pose.translation])
    q_rest = quat_from_matrix(rest_pose.rotation)
    # the gripper on the handle: the rest orientation expressed in the unrotated valve frame, tilted
    R_grip = valve_kind.base_rotation().T @ rest_pose.rotation @ pin.utils.rotate("x", math.radians(GRASP_TILT_DEG))
    dt = task.model.dt
    noise = float(task.demo.get("noise", 0.0))
    out = []
    for _ in range(int(n)):
        scene = task.sample_scene(rng, "in", **valve_kind.demo_params(task, rng))
        if roll_deg is not None or yaw_deg is not None:
            pose = scene.pose(valve_kind.FRAME)
            R = pose.rotation
            if yaw_deg is not None:  # replace the task file's yaw (world z), keep its pitch
                rpy = pin.rpy.matrixToRpy(R @ valve_kind.base_rotation().T)
                R = pin.rpy.rpyToMatrix(0.0, rpy[1], math.radians(rng.uniform(*yaw_deg))) @ valve_kind.base_rotation()
            if roll_deg is not None:  # the wheel turned about its own axis: the handle elsewhere on the rim
                R = R @ pin.utils.rotate("z", math.radians(rng.uniform(*roll_deg)))
            frames = dict(scene.frames)
            frames[valve_kind.FRAME] = pin.SE3(R, pose.translation)
            scene = type(scene)(frames, scene.params, scene.range)
        kf = task.keyframes(scene, rest, rng, speed=rng.uniform(*task.speed))
        t, x, xd, grip = kf.sample(dt)
        if noise > 0:
            x = x + rng.normal(0.0, noise, x.shape)
        theta = float(scene.params["turn"])
        R_v = scene.pose(valve_kind.FRAME).rotation
        g = _noisy(quat_from_matrix(R_v @ R_grip), GRIP_NOISE_DEG, rng)  # grasp at angle 0 with this demo's grip
        g_local = quat_multiply(quat_conjugate(quat_from_matrix(R_v)), g)  # the grip in the valve frame
        start = _noisy(q_rest, ORIENTATION_NOISE_DEG, rng)
        home = _noisy(q_rest, ORIENTATION_NOISE_DEG, rng)
        edges = np.concatenate([[0.0], np.cumsum(kf.durations)])

        def grasp_at(a: np.ndarray) -> np.ndarray:
            # R_v Rz(a) (R_v^T g): the grip turned with the valve about its axis
            qa = quat_exp(np.outer(a, [0.0, 0.0, 1.0]))
            return quat_multiply(quat_from_matrix(R_v), quat_multiply(qa, g_local))

        q = np.empty((t.size, 4))
        segment = np.searchsorted(edges[1:-1], t, side="right")  # index of the segment of each sample
        for i in range(len(kf.durations)):
            m = segment == i
            if i in (0, 1):  # approach and reach the handle: one minimum-jerk rotation over both segments
                s = _minjerk((t[m] - edges[0]) / (edges[2] - edges[0]))
                q[m] = _slerp(start, g, s)
            elif i == 2:
                q[m] = g
            elif i == 3:
                q[m] = grasp_at(theta * _minjerk((t[m] - edges[3]) / (edges[4] - edges[3])))
            elif i in (4, 5):
                q[m] = grasp_at(np.array([theta]))[0]
            else:
                q[m] = _slerp(grasp_at(np.array([theta]))[0], home, _minjerk((t[m] - edges[6]) / (edges[7] - edges[6])))
        q = _noisy(q, SAMPLE_NOISE_DEG, rng)
        if q[0, 3] < 0:
            q[0] = -q[0]
        for k in range(1, q.shape[0]):  # sign-continuous along time
            if q[k] @ q[k - 1] < 0:
                q[k] = -q[k]
        # angular velocities [rad/s] by differences on the manifold, central inside (as numpy.gradient
        # does for the positions' velocities), one-sided at the ends
        w = angular_velocities(q, t)
        poses = tuple(scene.frames[nm] for nm in task.frame_names)
        out.append(OrientedDemonstration(t, x, xd, q, w, grip, poses, theta))
    return out
