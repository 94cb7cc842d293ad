"""Scripted demonstrations that carry the hands' orientations (issue 14), for learning on (R^3 x S^3)^H.

One demonstrator for the kinds (``_oriented_demonstrations``): the kind's scripted keyframes (positions
as :meth:`~teleassist.scenarios.task.Task.demonstrations`) and, per hand, an orientation along the
keyframe segments as the kind's ``ORIENTATION_SEGMENTS`` says (approach to the grip, hold it, turn with
the object, hold the turned grip, go home). The valve's (one hand) is below; the box's
(:func:`oriented_box_demonstrations`, two hands) holds each hand's grip on its handle in the box frame
(:func:`box_grip`) from the close through the lift. :func:`oriented_demonstrations` picks by kind.

:func:`oriented_valve_demonstrations` runs the valve task's scripted demonstrator
(:meth:`~teleassist.scenarios.task.Task.keyframes`, the same scenes, segments and positions as
:meth:`~teleassist.scenarios.task.Task.demonstrations`) and adds the orientation a real gripper must
have: from the rest orientation it turns during the approach (minimum-jerk in rotation) to the grasp
orientation ``R_valve Rz(a) R_grip`` (``R_grip`` the gripper's pose on the handle: per scene for a task
with orientation, :func:`scene_grip`, the habitual grip rolled about the handle's axis for the wrist's
margin over the turn; by default one fixed grip tilted by ``GRASP_TILT_DEG`` from the rest orientation
so the approach rotates), follows the rim while the valve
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

__all__ = ["OrientedDemonstration", "angular_velocities", "box_grip", "box_grip_rotations", "grip_orientations", "grip_roll", "grip_rotation",
           "oriented_box_demonstrations", "oriented_demonstrations", "oriented_valve_demonstrations", "rest_rotation",
           "scene_grip", "turn_joint_margins", "valve_grip"]

GRASP_TILT_DEG = 35.0
#: [deg] the valve tasks' nominal grip (:func:`valve_grip`): the hand's rest orientation turned by this
#: rotation vector, in the gripper's own frame. Chosen so that a turn of 0-120 deg keeps the right
#: wrist (arm_right_5/6/7_joint) inside its limits with margin (README, "Scenarios"); the old tilt
#: (``GRASP_TILT_DEG`` about the gripper's x) puts arm_right_7_joint on its limit during the turn.
GRIP_ROTVEC_DEG = (-30.0, 30.0, -90.0)
#: the per-scene grip (:func:`scene_grip`, :func:`grip_roll`): the grip ``valve_grip`` rolled about the
#: handle's axis (the valve's z) on a grid of ``GRIP_ROLL_STEP_DEG`` up to ``GRIP_ROLL_MAX_DEG`` the way the
#: valve turns [deg], the roll for which 6-D inverse kinematics holds the handle over a turn to ``GRIP_CHECK_TURN_DEG``
#: [deg] (the demonstrations' 80-100 deg and other_intent's 120 deg) with the wrist joints furthest from
#: their limits (the smallest roll within ``GRIP_MARGIN_SLACK`` [rad] of the best); reachable: position
#: and orientation residuals below ``GRIP_IK_TOLERANCE`` ([m], [rad]). ``GRIP_WRIST_MARGIN`` [rad]: what
#: the tests ask of the chosen grip over the turn
GRIP_ROLL_STEP_DEG = 20.0
GRIP_ROLL_MAX_DEG = 60.0
GRIP_CHECK_TURN_DEG = 120.0
GRIP_WRIST_MARGIN = 0.15
GRIP_IK_TOLERANCE = (2e-3, math.radians(1.0))
GRIP_MARGIN_SLACK = 0.05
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
    """One demonstration with the hands' orientations, H hands (a valve's one, a box's two): times ``t``
    (T,) [s], ``positions`` (T, 3H) [m], ``velocities`` (T, 3H) [m/s], ``quaternions`` (T, 4H) (x, y, z, w
    per hand; sign continuous along time, w >= 0 at the start), ``angular_velocities`` (T, 3H) [rad/s]
    (world), ``grip`` (T,), the frame poses ``poses`` as :class:`pinocchio.SE3` (of ``frame_names``: the
    robot and the object) and the ``turn`` [rad] demonstrated (0 for a box)."""

    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    quaternions: np.ndarray
    angular_velocities: np.ndarray
    grip: np.ndarray
    poses: tuple
    turn: float
    frame_names: tuple = ("robot", "valve")

    @property
    def n_hands(self) -> int:
        return int(self.positions.shape[1]) // 3

    def manifold_demonstration(self, name: str = "demo") -> ManifoldDemonstration:
        """As points ``[p_1, q_1, ..., p_H, q_H, v_1, omega_1, ..., v_H, omega_H]`` on
        ``(R^3 x S^3)^H x R^{6H}`` with the task's frames (:func:`teleassist.manifold.pose_manifold`)."""
        H = self.n_hands
        M = pose_manifold(H, velocities=True)
        cols = []
        for h in range(H):
            cols += [self.positions[:, 3 * h : 3 * h + 3], self.quaternions[:, 4 * h : 4 * h + 4]]
        for h in range(H):
            cols += [self.velocities[:, 3 * h : 3 * h + 3], self.angular_velocities[:, 3 * h : 3 * h + 3]]
        pts = np.hstack(cols)
        frames = tuple(ManifoldFrame.from_pose(M, pose, name=n) for n, pose in zip(self.frame_names, self.poses))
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
        w = np.hstack([angular_velocities(q[:, 4 * h : 4 * h + 4], t) for h in range(self.n_hands)])
        return OrientedDemonstration(t, self.positions[::k], self.velocities[::k], q, w,
                                     self.grip[::k], self.poses, self.turn, self.frame_names)


def _minjerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``Exp_q0(s Log_q0(q1))`` for phases ``s (N,)``."""
    w = _S3.log(q0, q1)
    return _S3.exp(q0, s[:, None] * w[None, :])


def _noisy(q: np.ndarray, deg: float, rng: np.random.Generator) -> np.ndarray:
    return quat_multiply(quat_exp(rng.normal(0.0, math.radians(deg), q.shape[:-1] + (3,))), q)


_GRIPS: dict = {}


def valve_grip(task, robot=None) -> np.ndarray:
    """The task's nominal grip (3, 3): the gripper's orientation in the valve frame when the valve is
    at angle 0, i.e. in the handle's frame (the handle frame is the valve frame turned by the valve's
    angle, :class:`teleassist.sim.objects.Valve`): the rest orientation of the task's hand (robot at
    its default posture) turned by ``GRIP_ROTVEC_DEG`` in the gripper's frame, expressed in the
    unrotated valve frame (:func:`teleassist.scenarios.valve.base_rotation`). The habitual grip: a
    scene's grip (:func:`scene_grip`, what the demonstrations hold, the operators command and
    ``grasp_orientation_error`` measures against) is this one rolled about the handle's axis by as
    little as the wrist needs in that scene."""
    from . import valve as valve_kind

    key = (task.robot, task.hands[0])
    if robot is None and key in _GRIPS:
        return _GRIPS[key].copy()
    R = valve_kind.base_rotation().T @ rest_rotation(task, robot) @ pin.exp3(np.radians(np.asarray(GRIP_ROTVEC_DEG, float)))
    if robot is None:
        _GRIPS[key] = R.copy()
    return R


def rest_rotation(task, robot=None) -> np.ndarray:
    """World orientation (3, 3) of the task's (first) hand at the robot's default posture."""
    return _hand_rest_rotation(task, task.hands[0], robot)


def _scene_key(task, scene) -> tuple:
    pose = scene.pose("valve")
    return ("scene", task.fingerprint() if hasattr(task, "fingerprint") else str(task.source), task.robot, task.hands[0],
            np.asarray(pose.rotation, float).tobytes(), np.asarray(pose.translation, float).tobytes())


def grip_roll(task, scene, robot=None) -> float:
    """The roll [rad] about the handle's axis (the valve frame's z) of ``scene``'s grip relative to the
    habitual one (:func:`valve_grip`), chosen as a person grasps a handle for the turn to come: of the
    rolls on a grid (0, ``GRIP_ROLL_STEP_DEG``, ... up to ``GRIP_ROLL_MAX_DEG``, the way the valve turns:
    the sign of the scene's ``turn``) at which
    :func:`turn_joint_margins` over a turn to ``GRIP_CHECK_TURN_DEG`` reaches every pose (residuals below
    ``GRIP_IK_TOLERANCE``), the one that keeps the wrist joints
    (:func:`teleassist.scenarios.metrics.wrist_joints`) furthest from their limits over the whole turn
    (the smallest of their margins largest), or the smallest roll within ``GRIP_MARGIN_SLACK`` [rad] of
    that margin (no roll the wrist does not need); 0 if no roll is reachable. Rolls against the turn
    are not offered: in the scenes demonstrated they are the ones IK prefers (-20 to -40 deg), and a
    TP-GMM learned from them turns the hand out of range to grips the arm cannot reach (autonomous
    out_of_range, plain seeds 0-9: 3/10, no grasp in 7, against 7/10 with the habitual grip; README).
    A function of the scene
    only (deterministic, cached per scene): the demonstrator, the operators and the metric see the same
    grip."""
    key = _scene_key(task, scene)
    if robot is None and key in _GRIPS:
        return _GRIPS[key]
    from ..robot import load_robot
    from .metrics import wrist_joints

    if robot is None:
        rob = _GRIPS.get(("robot", task.robot))
        if rob is None:
            rob = _GRIPS[("robot", task.robot)] = load_robot(task.robot)
    else:
        rob = robot
    G0 = valve_grip(task)
    wrist = [rob.model.names[j] for j in wrist_joints(rob.model, rob.hand(task.hands[0]).frame_id)]
    n = int(round(GRIP_ROLL_MAX_DEG / GRIP_ROLL_STEP_DEG))
    found = []  # (wrist margin [rad], |roll| [rad], roll [rad])
    sign = -1.0 if float(scene.params.get("turn", 1.0)) < 0 else 1.0  # rolls the way the valve turns
    for k in range(n + 1):
        phi = sign * math.radians(k * GRIP_ROLL_STEP_DEG)
        r = turn_joint_margins(task, scene, GRIP_CHECK_TURN_DEG, grip=pin.utils.rotate("z", phi) @ G0, robot=rob)
        if r["position_error"] <= GRIP_IK_TOLERANCE[0] and r["orientation_error"] <= GRIP_IK_TOLERANCE[1]:
            found.append((min(r["margins"][j] for j in wrist), abs(phi), phi))
    phi = 0.0
    if found:
        best = max(f[0] for f in found)
        phi = min((f for f in found if f[0] >= best - GRIP_MARGIN_SLACK), key=lambda f: f[1])[2]
    if robot is None:
        _GRIPS[key] = phi
    return phi


def scene_grip(task, scene, robot=None) -> np.ndarray:
    """The grip (3, 3) for ``scene``: the gripper's orientation in the valve frame at angle 0,
    ``Rz(grip_roll) R_grip`` (:func:`grip_roll`, :func:`valve_grip`)."""
    return pin.utils.rotate("z", grip_roll(task, scene, robot)) @ valve_grip(task)


def grip_orientations(task, scene) -> dict | None:
    """The frames' grips the assistant is given for ``scene`` (:meth:`teleassist.assistant.Assistant.set_frames`
    ``orientations``): a valve task with the hands as poses, ``{"valve": R_v Rz(grip_roll)}`` -- the valve
    frame acting on the hand's orientations by the scene's grip (:func:`scene_grip`), the one the
    demonstrator, the operators and the metric use, chosen by the robot's kinematics for the turn (the
    demonstrations, all in scenes that need no roll, cannot teach it: valve_turn_pose out_of_range rolls
    20-40 deg); ``None`` for any other task (its frames act by their poses)."""
    if task.kind != "valve" or not getattr(task, "orientation", False):
        return None
    from . import valve as valve_kind

    return {valve_kind.FRAME: scene.pose(valve_kind.FRAME).rotation @ pin.utils.rotate("z", grip_roll(task, scene))}


def grip_rotation(task, scene, angle: float, grip: np.ndarray | None = None) -> np.ndarray:
    """World orientation (3, 3) of the scene's grip when the valve of ``scene`` is at ``angle``
    [rad]: ``R_v Rz(angle) R_grip`` (``grip`` default :func:`scene_grip`)."""
    from . import valve as valve_kind

    R_grip = scene_grip(task, scene) if grip is None else np.asarray(grip, float)
    return scene.pose(valve_kind.FRAME).rotation @ pin.utils.rotate("z", float(angle)) @ R_grip


def turn_joint_margins(task, scene, turn_deg: float, grip: np.ndarray | None = None, robot=None, steps: int = 7) -> dict:
    """How close the hand's joints come to their limits when the hand holds the grip ``grip``
    (default the task's) on the handle of ``scene``'s valve while it turns from 0 to ``turn_deg``
    [deg]: 6-D inverse kinematics (within the limits, back towards the default posture in the null
    space, warm-started from the default posture and then from the previous angle) at ``steps``
    angles, the arm's redundancy spent on keeping the wrist centred (the wrist joints,
    :func:`teleassist.scenarios.metrics.wrist_joints`, pulled back to the default posture ten times
    harder than the others) and away from limits closer than 0.3 rad. Returns ``{"margins": {joint:
    smallest distance to a limit [rad]}, "position_error": [m], "orientation_error": [rad]}`` (the
    largest IK residuals: a pose the arm cannot take within its limits shows there)."""
    from ..robot import load_robot
    from . import valve as valve_kind
    from .metrics import wrist_joints
    from .task import _pose_ik

    robot = load_robot(task.robot) if robot is None else robot
    m, d = robot.model, robot.model.createData()
    hand = robot.hand(task.hands[0])
    limited = np.isfinite(robot.q_min) & np.isfinite(robot.q_max)
    valve = valve_kind.make_valve(task, scene)
    joints = [j for j in range(1, m.njoints) if m.joints[j].nq == 1 and limited[m.joints[j].idx_q]]
    margins = {m.names[j]: math.inf for j in joints}
    gain = np.full(m.nv, 0.1)
    q_rest = robot.q_default.copy()
    for j in wrist_joints(m, hand.frame_id)[:2]:  # Talos: arm_<side>_7, 6 to the middle of their ranges
        gain[m.joints[j].idx_v] = 1.0
        q_rest[m.joints[j].idx_q] = 0.5 * (robot.q_min[m.joints[j].idx_q] + robot.q_max[m.joints[j].idx_q])
    q = robot.q_default.copy()
    ep = er = 0.0
    for a in np.radians(np.linspace(0.0, float(turn_deg), int(steps))):
        q, e_p, e_r = _pose_ik(m, d, hand.tool_frame_id, q, valve.handle_point(a), grip_rotation(task, scene, a, grip),
                               robot.q_min, robot.q_max, limited, q_rest, rest_gain=gain)
        ep, er = max(ep, e_p), max(er, e_r)
        for j in joints:
            iq = m.joints[j].idx_q
            margins[m.names[j]] = min(margins[m.names[j]], float(min(q[iq] - robot.q_min[iq], robot.q_max[iq] - q[iq])))
    return {"margins": margins, "position_error": ep, "orientation_error": er}


def oriented_valve_demonstrations(task, n: int, rng: np.random.Generator, robot=None,
                                  roll_deg: tuple[float, float] | None = None,
                                  yaw_deg: tuple[float, float] | None = None,
                                  grip=None) -> list[OrientedDemonstration]:
    """``n`` valve demonstrations with the hand's orientation (module docstring).

    ``grip`` (3, 3): the gripper's orientation on the handle in the valve frame at angle 0 (the
    handle frame's orientation there), or a callable ``grip(scene) -> (3, 3)`` giving it per
    demonstration scene; ``None``: the rest orientation tilted by ``GRASP_TILT_DEG`` (what
    ``benchmarks/orientation.py`` measures on). :meth:`Task.oriented_demonstrations` passes each
    scene's grip, :func:`scene_grip`.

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
        raise InputError(f"task: oriented valve demonstrations need a valve task, got kind {task.kind!r}")
    from ..robot import load_robot
    from . import valve as valve_kind

    robot = load_robot(task.robot) if robot is None else robot
    if grip is None:  # the rest orientation expressed in the unrotated valve frame, tilted
        R_fixed = valve_kind.base_rotation().T @ rest_rotation(task, robot) @ pin.utils.rotate("x", math.radians(GRASP_TILT_DEG))
    elif not callable(grip):
        R_fixed = _checked_grip(grip)

    def grips(scene) -> np.ndarray:
        return (_checked_grip(grip(scene)) if callable(grip) else R_fixed)[None]

    def scene_of(rng_: np.random.Generator):
        scene = task.sample_scene(rng_, "in", **valve_kind.demo_params(task, rng_))
        if roll_deg is not None or yaw_deg is not None:
            pose = scene.pose(valve_kind.FRAME)
            R = pose.rotation
            if yaw_deg is not None:  # replace the task file's yaw (world z), keep its pitch
                rpy = pin.rpy.matrixToRpy(R @ valve_kind.base_rotation().T)
                R = pin.rpy.rpyToMatrix(0.0, rpy[1], math.radians(rng_.uniform(*yaw_deg))) @ valve_kind.base_rotation()
            if roll_deg is not None:  # the wheel turned about its own axis: the handle elsewhere on the rim
                R = R @ pin.utils.rotate("z", math.radians(rng_.uniform(*roll_deg)))
            frames = dict(scene.frames)
            frames[valve_kind.FRAME] = pin.SE3(R, pose.translation)
            scene = type(scene)(frames, scene.params, scene.range)
        return scene

    return _oriented_demonstrations(task, n, rng, robot, scene_of, grips, valve_kind.FRAME, valve_kind.ORIENTATION_SEGMENTS,
                                    turn=lambda scene: float(scene.params["turn"]))


def oriented_box_demonstrations(task, n: int, rng: np.random.Generator, robot=None, grip=None) -> list[OrientedDemonstration]:
    """``n`` bimanual box demonstrations with both hands' orientations: the scenes, segments and
    positions of :meth:`~teleassist.scenarios.task.Task.demonstrations` for a ``bimanual`` task, each
    hand turning from its rest orientation during the approach (minimum-jerk in rotation, over the
    approach and the reach to the handles) to its grip on its handle, ``R_box R_grip,h`` (``grip``: a
    callable ``grip(scene) -> (2, 3, 3)`` of the grips in the box frame, left then right; default
    :func:`box_grip`), which it keeps relative to the box while the box is lifted (and carried: the
    demonstrations translate the box, so the grip's world orientation stays that at the grasp).
    Per-demonstration variation as for the valve: start orientations (``ORIENTATION_NOISE_DEG``),
    the grip per hand (``GRIP_NOISE_DEG``), sensor noise per sample (``SAMPLE_NOISE_DEG``)."""
    if task.kind != "bimanual":
        raise InputError(f"task: oriented box demonstrations need a bimanual task, got kind {task.kind!r}")
    from ..robot import load_robot
    from . import bimanual as box_kind

    robot = load_robot(task.robot) if robot is None else robot
    if grip is not None and not callable(grip):
        raise InputError("grip: expected a callable grip(scene) -> (2, 3, 3) (the grips in the box frame)")

    def grips(scene) -> np.ndarray:
        G = np.asarray(grip(scene) if grip is not None else box_grip(task), float)
        if G.shape != (len(task.hands), 3, 3):
            raise InputError(f"grip: expected ({len(task.hands)}, 3, 3) grips in the box frame, got {G.shape}")
        return np.stack([_checked_grip(g) for g in G])

    def scene_of(rng_: np.random.Generator):
        return task.sample_scene(rng_, "in", **box_kind.demo_params(task, rng_))

    return _oriented_demonstrations(task, n, rng, robot, scene_of, grips, box_kind.FRAME, box_kind.ORIENTATION_SEGMENTS,
                                    turn=lambda scene: 0.0)


def oriented_demonstrations(task, n: int, rng: np.random.Generator, robot=None) -> list[OrientedDemonstration]:
    """The task's demonstrations with its hands' orientations, by kind: a valve's with each scene's
    grip (:func:`oriented_valve_demonstrations` with :func:`scene_grip`), a box's with each hand's
    grip (:func:`oriented_box_demonstrations` with :func:`box_grip`)."""
    if task.kind == "valve":
        return oriented_valve_demonstrations(task, n, rng, robot=robot, grip=lambda scene: scene_grip(task, scene))
    if task.kind == "bimanual":
        return oriented_box_demonstrations(task, n, rng, robot=robot)
    raise InputError(f"{task.name}: oriented demonstrations exist for valve and bimanual tasks, not kind {task.kind!r}")


#: [deg] the box tasks' grip per hand (:func:`box_grip`): the hand's rest orientation turned by this
#: rotation vector in the gripper's own frame (the right hand's; the left hand's is mirrored about the
#: box's x-z plane). 0: the hands hold the handles as they hang at the default posture, turned with the box
BOX_GRIP_ROTVEC_DEG = (0.0, 0.0, 0.0)


def box_grip(task, robot=None) -> np.ndarray:
    """The box task's grips (H, 3, 3), left then right: each gripper's orientation in the box frame
    (its handle's frame: :class:`teleassist.sim.objects.BimanualBox` gives both handles the box's
    orientation), the hand's rest orientation at the robot's default posture (the box frame at yaw 0
    is the world's) turned by ``BOX_GRIP_ROTVEC_DEG`` in the gripper's frame (mirrored for the left
    hand). In the world the grip turns with the box: ``R_box R_grip,h``
    (:func:`box_grip_rotations`)."""
    out = []
    for h in task.hands:
        w = np.radians(np.asarray(BOX_GRIP_ROTVEC_DEG, float))
        if h == "left":
            w = w * np.array([-1.0, 1.0, -1.0])
        out.append(_hand_rest_rotation(task, h, robot) @ pin.exp3(w))
    return np.stack(out)


def box_grip_rotations(task, R_box: np.ndarray) -> np.ndarray:
    """World orientations (H, 3, 3) of the box grips (:func:`box_grip`) for a box at orientation
    ``R_box`` (3, 3)."""
    return np.einsum("ij,hjk->hik", np.asarray(R_box, float), box_grip(task))


def _hand_rest_rotation(task, hand: str, robot=None) -> np.ndarray:
    """World orientation (3, 3) of ``hand`` at the robot's default posture (cached without ``robot``)."""
    from ..robot import load_robot

    key = ("rest", task.robot, hand)
    if robot is None and key in _GRIPS:
        return _GRIPS[key].copy()
    cache = robot is None
    robot = load_robot(task.robot) if robot is None else robot
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, robot.q_default)
    R = np.array(robot.hand_placement(data, hand).rotation)
    if cache:
        _GRIPS[key] = R.copy()
    return R


def _checked_grip(R) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
        raise InputError("grip: expected a (3, 3) rotation matrix (the gripper in the object's frame)")
    return R


def _oriented_demonstrations(task, n: int, rng: np.random.Generator, robot, scene_of, grips, frame: str,
                             segments: tuple, turn) -> list[OrientedDemonstration]:
    """The demonstrator shared by the kinds: per demonstration a scene ``scene_of(rng)``, the kind's
    keyframes (:meth:`Task.keyframes`, positions as :meth:`Task.demonstrations`) and per hand the
    orientation along ``segments`` (one word per keyframe segment): ``"approach"`` (the consecutive
    approach segments from the start: one minimum-jerk rotation from the noisy rest orientation to the
    grasp orientation), ``"grasp"`` (held at the grasp orientation), ``"turn"`` (the grip turned with the
    object about the frame's z by ``turn(scene) s`` [rad], s the segment's minimum-jerk phase),
    ``"held"`` (the grip at the object's end of the turn), ``"home"`` (minimum-jerk back to a noisy rest
    orientation). ``grips(scene)`` (H, 3, 3): each hand's grip in the object frame ``frame``. Random
    draws per demonstration: the scene, the keyframes, the position noise, then per hand the grip noise,
    per hand the start, per hand the home orientation, and the sample noise (for one hand the draws of
    the valve demonstrator of earlier sessions)."""
    H = len(task.hands)
    n_app = 0
    while n_app < len(segments) and segments[n_app] == "approach":
        n_app += 1
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, robot.q_default)
    rest_poses = [robot.hand_placement(data, h) for h in task.hands]
    rest = np.stack([p.translation for p in rest_poses])
    q_rest = [quat_from_matrix(p.rotation) for p in rest_poses]
    dt = task.model.dt
    noise = float(task.demo.get("noise", 0.0))
    out = []
    for _ in range(int(n)):
        scene = scene_of(rng)
        kf = task.keyframes(scene, rest, rng, speed=rng.uniform(*task.speed))
        if len(kf.durations) != len(segments):
            raise InputError(f"{task.name}: {len(segments)} orientation segments for {len(kf.durations)} keyframe segments")
        t, x, xd, grip = kf.sample(dt)
        if noise > 0:
            x = x + rng.normal(0.0, noise, x.shape)
        theta = float(turn(scene))
        R_o = scene.pose(frame).rotation
        q_o = quat_from_matrix(R_o)
        R_grips = grips(scene)
        g = [_noisy(quat_from_matrix(R_o @ R_grips[h]), GRIP_NOISE_DEG, rng) for h in range(H)]  # each hand's grasp
        g_local = [quat_multiply(quat_conjugate(q_o), g[h]) for h in range(H)]  # the grips in the object frame
        start = [_noisy(q_rest[h], ORIENTATION_NOISE_DEG, rng) for h in range(H)]
        home = [_noisy(q_rest[h], ORIENTATION_NOISE_DEG, rng) for h in range(H)]
        edges = np.concatenate([[0.0], np.cumsum(kf.durations)])
        segment = np.searchsorted(edges[1:-1], t, side="right")  # index of the segment of each sample

        def grasp_at(a: np.ndarray, h: int) -> np.ndarray:
            # R_o Rz(a) (R_o^T g): the grip turned with the object about its z axis
            qa = quat_exp(np.outer(a, [0.0, 0.0, 1.0]))
            return quat_multiply(q_o, quat_multiply(qa, g_local[h]))

        q = np.empty((t.size, H, 4))
        for h in range(H):
            for i, kind in enumerate(segments):
                m = segment == i
                if kind == "approach":  # one minimum-jerk rotation over the approach segments
                    q[m, h] = _slerp(start[h], g[h], _minjerk((t[m] - edges[0]) / (edges[n_app] - edges[0])))
                elif kind == "grasp":
                    q[m, h] = g[h]
                elif kind == "turn":
                    q[m, h] = grasp_at(theta * _minjerk((t[m] - edges[i]) / (edges[i + 1] - edges[i])), h)
                elif kind == "held":
                    q[m, h] = grasp_at(np.array([theta]), h)[0]
                elif kind == "home":
                    q[m, h] = _slerp(grasp_at(np.array([theta]), h)[0], home[h], _minjerk((t[m] - edges[i]) / (edges[i + 1] - edges[i])))
                else:
                    raise InputError(f"segments: unknown orientation segment {kind!r}")
        q = _noisy(q, SAMPLE_NOISE_DEG, rng)
        for h in range(H):
            if q[0, h, 3] < 0:
                q[0, h] = -q[0, h]
            for k in range(1, q.shape[0]):  # sign-continuous along time
                if q[k, h] @ q[k - 1, h] < 0:
                    q[k, h] = -q[k, h]
        # angular velocities [rad/s] by differences on the manifold, central inside (as numpy.gradient
        # does for the positions' velocities), one-sided at the ends
        w = np.hstack([angular_velocities(q[:, h], t) for h in range(H)])
        poses = tuple(scene.frames[nm] for nm in task.frame_names)
        out.append(OrientedDemonstration(t, x, xd, q.reshape(t.size, 4 * H), w, grip, poses, theta, tuple(task.frame_names)))
    return out
