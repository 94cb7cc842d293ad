"""Reference controllers for headless runs that do not need the QP layer.

:class:`HandImpedanceController` is plain Cartesian impedance on the gripper points with gravity
compensation, ``tau = g(q) + Σ_h J_hᵀ (K (p_ref − p_h) + D (v_ref − v_h)) + K_q (q_0 − q) − D_q v``
(``J_h`` the linear Jacobian of hand h's gripper point in the world frame). Its references come from
the operator's command (pure teleoperation) or from a callable ``targets(t, observation)``; it
forwards the command's grasp requests. Baselines and tests use it; the assistant uses the QP layer.
"""

from __future__ import annotations

from typing import Callable, Mapping

import numpy as np
import pinocchio as pin

from ..errors import InputError
from .run import ControlOutput

__all__ = ["HandImpedanceController", "GravityCompensation"]


class GravityCompensation:
    """``tau = g(q) − D_q v``: holds the robot still against gravity (``joint_damping`` [N·m·s/rad])."""

    def __init__(self, robot, joint_damping: float = 2.0) -> None:
        self.model = robot.model
        self.data = self.model.createData()
        self.joint_damping = float(joint_damping)

    def step(self, t: float, observation, command) -> ControlOutput:
        g = pin.computeGeneralizedGravity(self.model, self.data, observation.q)
        return ControlOutput(g - self.joint_damping * observation.v)


class HandImpedanceController:
    """Cartesian impedance on the gripper points plus a joint posture spring, gravity compensated.

    ``stiffness`` [N/m] and ``damping`` [N·s/m] (scalars or (3, 3)) of the hands; ``posture_stiffness``
    [N·m/rad] and ``joint_damping`` [N·m·s/rad] of the joint-space term towards ``q_posture`` (default
    ``robot.q_default``). ``targets(t, observation)`` → mapping hand -> (position (3,) [m], velocity
    (3,) [m/s]) overrides the operator's command; hands without a reference are only held by the
    posture term. Torques are clipped to ``robot.tau_max``.
    """

    def __init__(
        self,
        robot,
        *,
        stiffness=400.0,
        damping=40.0,
        posture_stiffness: float = 20.0,
        joint_damping: float = 2.0,
        q_posture: np.ndarray | None = None,
        targets: Callable[[float, object], Mapping[str, tuple[np.ndarray, np.ndarray]]] | None = None,
    ) -> None:
        self.robot = robot
        self.model = pin.Model(robot.model)  # a copy: frames may be added below
        self.data = self.model.createData()
        self.K = self._gain(stiffness, "stiffness")
        self.D = self._gain(damping, "damping")
        self.posture_stiffness = float(posture_stiffness)
        self.joint_damping = float(joint_damping)
        self.q_posture = np.array(robot.q_default if q_posture is None else q_posture, dtype=float)
        self.targets = targets
        self._tool_frames = {}
        for h in robot.hands:
            fid = getattr(h, "tool_frame_id", -1)
            if fid is None or fid < 0:
                frame = self.model.frames[h.frame_id]
                fid = self.model.addFrame(
                    pin.Frame(f"{h.name}/controlled", frame.parentJoint, h.frame_id, frame.placement * h.tool, pin.FrameType.OP_FRAME)
                )
                self.data = self.model.createData()
            self._tool_frames[h.name] = fid

    @staticmethod
    def _gain(x, name: str) -> np.ndarray:
        arr = np.array(x, dtype=float)
        if arr.ndim == 0:
            arr = float(arr) * np.eye(3)
        if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
            raise InputError(f"{name}: expected a scalar or a finite (3, 3) matrix, got {x!r}")
        return arr

    def step(self, t: float, observation, command) -> ControlOutput:
        q, v = observation.q, observation.v
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        tau = pin.computeGeneralizedGravity(model, data, q)
        tau += self.posture_stiffness * (self.q_posture - q) - self.joint_damping * v
        refs = {}
        grasp = {}
        if self.targets is not None:
            refs = dict(self.targets(t, observation))
        elif command is not None:
            refs = {h: (c.position, c.velocity) for h, c in command.hands.items()}
            grasp = {h: c.grasp for h, c in command.hands.items() if c.grasp is not None}
        for hand, (p_ref, v_ref) in refs.items():
            i = observation.hand_index(hand)
            J = pin.getFrameJacobian(model, data, self._tool_frames[hand], pin.LOCAL_WORLD_ALIGNED)[:3]
            f = self.K @ (np.asarray(p_ref) - observation.hand_pos[i]) + self.D @ (np.asarray(v_ref) - observation.hand_vel[i])
            tau += J.T @ f
        tau = np.clip(tau, -self.robot.tau_max, self.robot.tau_max)
        return ControlOutput(tau, grasp)
