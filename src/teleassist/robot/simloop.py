"""A plain simulation loop for testing the QP layer: forward dynamics (``pinocchio.aba``),
semi-implicit Euler at the control rate (1 kHz by default), optional external forces at the hands.

Not the scenario simulator (objects, grasps, contacts live in :mod:`teleassist.sim`): just the robot
alone, so the inverse-dynamics layer can be checked in closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import pinocchio as pin

from ..errors import InputError
from .model import Robot

__all__ = ["PlainSimulation", "ClosedLoopLog", "run_closed_loop"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class PlainSimulation:
    """The robot's rigid-body dynamics M q̈ + h = τ + Σ_hands J_pᵀ f_hand, stepped with
    semi-implicit Euler: q̇ ← q̇ + dt q̈, q ← q ⊕ dt q̇.

    ``hand_forces`` are world-frame forces [N] applied at the hands' controlled points.
    """

    def __init__(self, robot: Robot, q0=None, v0=None, dt: float = 1e-3):
        if not (dt > 0):
            raise InputError(f"dt: expected a positive time step [s], got {dt}")
        self.robot, self.model, self.dt = robot, robot.model, float(dt)
        self.data = robot.model.createData()
        self.q = np.array(robot.q_default if q0 is None else q0, dtype=float)
        self.v = np.zeros(robot.model.nv) if v0 is None else np.array(v0, dtype=float)
        if self.q.shape != (self.model.nq,) or self.v.shape != (self.model.nv,):
            raise InputError(f"q0, v0: expected shapes ({self.model.nq},), ({self.model.nv},)")
        self.t = 0.0
        self._hand = {h.name: h for h in robot.hands}

    def step(self, tau, hand_forces: Mapping[str, np.ndarray] | None = None) -> None:
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.model.nv,) or not np.all(np.isfinite(tau)):
            raise InputError(f"tau: expected a finite ({self.model.nv},) torque vector")
        if hand_forces:
            tau = tau.copy()
            pin.computeJointJacobians(self.model, self.data, self.q)
            for name, f in hand_forces.items():
                J = pin.getFrameJacobian(self.model, self.data, self._hand[name].tool_frame_id, _LWA)
                tau += J[:3].T @ np.asarray(f, dtype=float)
        a = pin.aba(self.model, self.data, self.q, self.v, tau)
        self.v = self.v + self.dt * a
        self.q = pin.integrate(self.model, self.q, self.dt * self.v)
        self.t += self.dt

    def hand_position(self, name: str) -> np.ndarray:
        """World position [m] of hand ``name``'s controlled point at the current state."""
        pin.forwardKinematics(self.model, self.data, self.q)
        return self.robot.hand_placement(self.data, self._hand[name]).translation.copy()


@dataclass
class ClosedLoopLog:
    """Arrays over the N steps of a closed-loop run: ``t (N,)`` [s], ``q (N,nq)``, ``v (N,nv)``,
    ``tau (N,nv)`` [N·m], ``hand_pos (N,H,3)`` [m] (hands in ``robot.hands`` order, measured before
    each step), ``status (N,)`` ("ok"/"fallback"), ``reasons`` the distinct fallback reasons."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    hand_pos: np.ndarray
    status: np.ndarray
    reasons: list[str]


def run_closed_loop(
    qpid,
    targets: Callable[[float, PlainSimulation], Mapping[str, object]],
    duration: float,
    sim: PlainSimulation | None = None,
    hand_forces: Callable[[float, PlainSimulation], Mapping[str, np.ndarray]] | None = None,
) -> ClosedLoopLog:
    """Run ``qpid`` (a QPInverseDynamics) against the plain simulation for ``duration`` [s].

    ``targets(t, sim)`` gives the hand targets of each step, ``hand_forces(t, sim)`` optional
    external forces. The hand positions are read from the QP layer's own kinematics (no extra cost).
    """
    robot = qpid.robot
    sim = sim or PlainSimulation(robot)
    n = int(round(duration / sim.dt))
    H = len(robot.hands)
    log = ClosedLoopLog(
        t=np.zeros(n), q=np.zeros((n, robot.model.nq)), v=np.zeros((n, robot.model.nv)),
        tau=np.zeros((n, robot.model.nv)), hand_pos=np.zeros((n, H, 3)), status=np.empty(n, dtype=object), reasons=[],
    )
    for k in range(n):
        res = qpid.step(sim.q, sim.v, targets(sim.t, sim))
        log.t[k], log.q[k], log.v[k], log.tau[k] = sim.t, sim.q, sim.v, res.tau
        for i in range(H):
            log.hand_pos[k, i] = qpid.terms.placement[i].translation
        log.status[k] = res.status
        if res.status != "ok" and res.reason not in log.reasons:
            log.reasons.append(res.reason)
        sim.step(res.tau, hand_forces(sim.t, sim) if hand_forces else None)
    return log
