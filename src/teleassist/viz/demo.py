"""A made-up run for looking at the viewer and the plots without running a controller.

:func:`demo_log` moves the robot's arms along smooth joint-space sines, turns a valve, and fills the
arrays a closed-loop run logs (stiffness, authority, operator command with a link dropout), so the
replay and the plots can be tried, tested and documented on their own. It is not a simulation: no
dynamics, no contact; the hand positions are the robot's forward kinematics.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from teleassist.errors import InputError

__all__ = ["demo_log", "demo_valve"]


def demo_valve():
    """The valve of the demo: 0.2 m wheel facing the robot, 0.55 m in front, right of the torso."""
    from teleassist.sim.objects import Valve

    pose = pin.SE3(pin.utils.rotate("y", -np.pi / 2), np.array([0.65, -0.25, -0.05]))
    return Valve(pose=pose, radius=0.15, name="valve")


def demo_log(robot, duration: float = 4.0, dt: float = 0.01, valve=None, dropout=(0.35, 0.55)):
    """A :class:`teleassist.sim.log.Log` of ``duration`` [s] sampled every ``dt`` [s].

    ``robot``: a ``teleassist.robot.Robot`` with two hands. ``dropout``: the operator link is down
    between these fractions of the duration. Arrays: ``t``, ``q``, ``hand_pos (N, 2, 3)`` [m],
    ``stiffness (N, 2, 3, 3)`` [N/m], ``authority (N,)`` (operator's share, 0..1), ``link_up (N,)``,
    ``cmd_pos (N, 2, 3)`` [m] (NaN while the link is down), ``valve_angle (N,)`` [rad],
    and the plan's hand position mean and standard deviation ``plan_mean``/``plan_std`` (N, 2, 3) [m].
    """
    from teleassist.sim.log import Log

    if not (duration > 0 and dt > 0 and dt <= duration):
        raise InputError(f"demo_log: need 0 < dt <= duration, got dt={dt!r}, duration={duration!r}")
    if len(robot.hands) != 2:
        raise InputError(f"demo_log: robot '{robot.name}' must have two hands, has {len(robot.hands)}")
    valve = valve if valve is not None else demo_valve()
    model = robot.model
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    n = t.size
    s = t / duration
    phase = 0.5 - 0.5 * np.cos(np.pi * s)  # 0 -> 1, smooth at both ends
    q = np.tile(robot.q_default, (n, 1))
    for name, amplitude in (("arm_right_1_joint", 0.5), ("arm_right_2_joint", 0.25), ("arm_right_4_joint", 0.6),
                            ("arm_left_1_joint", -0.25), ("arm_left_4_joint", 0.3)):
        if model.existJointName(name):
            q[:, model.joints[model.getJointId(name)].idx_q] += amplitude * np.sin(np.pi * phase)
    q = np.clip(q, robot.q_min, robot.q_max)
    data = model.createData()
    hand_pos = np.zeros((n, 2, 3))
    for i in range(n):
        pin.forwardKinematics(model, data, q[i])
        pin.updateFramePlacements(model, data)
        for h, hand in enumerate(robot.hands):
            hand_pos[i, h] = robot.hand_placement(data, hand).translation
    k_min, k_max = robot.stiffness_range
    # Stiff across the motion, compliant along it early on, stiffening as the task converges.
    stiffness = np.zeros((n, 2, 3, 3))
    for i in range(n):
        for h in range(2):
            k = np.array([k_min + (k_max - k_min) * phase[i] ** 2, 0.5 * (k_min + k_max), k_max * (0.3 + 0.7 * h)])
            R = pin.utils.rotate("z", 0.6 * np.pi * s[i] * (1 - 2 * h))
            stiffness[i, h] = R @ np.diag(k) @ R.T
    link_up = ~((s > dropout[0]) & (s < dropout[1]))
    authority = np.where(link_up, 0.8 * (1 - phase) + 0.1, 0.0)
    cmd_pos = hand_pos + np.array([0.03, 0.0, 0.02]) * np.cos(2 * np.pi * s)[:, None, None]
    cmd_pos[~link_up] = np.nan
    plan_std = 0.005 + 0.04 * (1 - phase)[:, None, None] * np.ones((n, 2, 3))
    plan_mean = hand_pos + 0.01 * np.sin(3 * np.pi * s)[:, None, None]
    header = {
        "robot": robot.name,
        "task": "demo",
        "mode": "shared",
        "seed": 0,
        "objects": [valve.spec()],
        "hands": [hand.name for hand in robot.hands],
    }
    arrays = dict(
        t=t,
        q=q,
        hand_pos=hand_pos,
        stiffness=stiffness,
        authority=authority,
        link_up=link_up,
        cmd_pos=cmd_pos,
        valve_angle=1.2 * phase,
        plan_mean=plan_mean,
        plan_std=plan_std,
    )
    return Log(arrays, header)
