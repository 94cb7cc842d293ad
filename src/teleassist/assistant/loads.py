"""Feed-forward of a held load's weight, read on the wrist force/torque sensors.

With the model's ``load_compensation`` gain g > 0, the vertical part of each wrist force (the
load's weight), low-pass filtered over ``time_constant``, is fed forward:
``τ += −g J_handᵀ [0, 0, f_z]`` (then clipped to the torque limits), so a held box does not sag on
the stiffness. Horizontal forces are not fed forward: between two hands holding one rigid object
they are internal forces, and feeding them back would only squeeze harder.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pinocchio as pin

__all__ = ["LoadCompensation"]


class LoadCompensation:
    """Low-pass filtered vertical wrist forces and their torque feed-forward.

    Args:
        robot: the :class:`teleassist.robot.Robot`; ``hands`` its hands (in the model's order).
        gain: g (0 = off); ``control_dt`` [s]; ``time_constant`` [s] of the filter.
    """

    def __init__(self, robot: Any, hands: Sequence[Any], gain: float, control_dt: float, time_constant: float = 0.2) -> None:
        self.robot = robot
        self.hands = list(hands)
        self.gain = float(gain)
        self.alpha = min(1.0, control_dt / time_constant)
        self.data = robot.model.createData()
        self.load = np.zeros(len(self.hands))  # filtered vertical wrist force per hand [N]

    def reset(self) -> None:
        self.load[:] = 0.0

    def __call__(self, q: np.ndarray, tau: np.ndarray, wrist_forces: Mapping[str, np.ndarray] | None) -> np.ndarray:
        """``tau`` (nv,) [N·m] with the load's weight fed forward; ``wrist_forces`` hand name →
        (3,) force [N, world] the held object exerts on the hand, as guarded by
        :class:`~teleassist.assistant.wrist.WristForces` (a hand without a good reading is left
        out: its load decays towards 0)."""
        if self.gain <= 0.0:
            return tau
        for i, h in enumerate(self.hands):
            f = None if wrist_forces is None else wrist_forces.get(h.name)
            fz = float(f[2]) if f is not None else 0.0
            self.load[i] += self.alpha * (fz - self.load[i])
        if not np.any(self.load):
            return tau
        m, d = self.robot.model, self.data
        pin.computeJointJacobians(m, d, q)
        extra = np.zeros(m.nv)
        for i, h in enumerate(self.hands):
            J = pin.getFrameJacobian(m, d, h.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:3]
            extra -= self.gain * J[2] * self.load[i]
        return np.clip(tau + extra, -self.robot.tau_max, self.robot.tau_max)
