"""A floating-base robot standing on flat ground: the feet as unilateral contacts with friction.

:class:`StandingWorld` is a :class:`~teleassist.sim.world.World` whose robot has a free-flyer root and
whose feet (``teleassist.robot.wholebody.FootContact``, from the robot's ``[feet.*]`` tables) rest on
the ground plane z = ``ground_height`` (default: the soles' height at ``q0``). Each foot in contact is a
``CONTACT_6D`` rigid constraint between its sole frame and the world (where it touched down), solved
with the other constraints by ``pinocchio.constraintDynamics`` (Baumgarte drift correction).

Unilateral contact and friction are enforced on the constraint's wrench λ = (f, τ) (sole frame, the
ground on the foot): after each solve, a foot whose wrench would *pull* (f_z < 0), leave the friction
cone (‖f_xy‖ > μ f_z), twist beyond |τ_z| ≤ μ_z f_z, or put its centre of pressure outside the sole
rectangle is **released** — its constraint is removed and the step solved again — and the event is
recorded in :attr:`StandingWorld.foot_events` with the reason. A released foot moves freely (it can
slip, lift, or the robot tip over its edge); it is welded again when its sole comes back to the ground
flat (every corner within ``touchdown_height`` [m] of the ground, tilt below ``touchdown_tilt`` [rad])
and slowly (< ``touchdown_speed`` [m/s]). What this does not model: sliding with Coulomb friction (a
slipping foot is free, not braked), a foot rolling on its edge (a tipping foot is free), and collisions
of other bodies with the ground; a controller that trips these has failed, which is what the tests
check for.

External pushes: :meth:`StandingWorld.step` takes ``push={frame_name: force (3,) [N], world frame}``
applied at the frame's origin (as the generalized force Jᵀ F).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import pinocchio as pin

from ..errors import InputError
from . import _kernels
from .world import World

__all__ = ["StandingWorld", "FootEvent"]


@dataclass(frozen=True)
class FootEvent:
    """A foot contact change: ``t`` [s], ``foot``, ``event`` ("release" | "touchdown"), ``reason``."""

    t: float
    foot: str
    event: str
    reason: str


class StandingWorld(World):
    """A :class:`World` for a floating-base robot whose feet stand on flat ground.

    Extra parameters: ``feet`` (default ``load_feet(robot)``); ``ground_height`` [m] (default: the
    soles' height at ``q0``); ``touchdown_height`` [m], ``touchdown_tilt`` [rad], ``touchdown_speed``
    [m/s] for a released foot to be welded again; ``friction_margin`` (≥ 1) divides μ, μ_z and the
    sole rectangle of the *simulated* contact (1 = exactly the controller's numbers, a larger value =
    a slipperier, smaller foot than the controller believes). ``fall_tilt`` [rad] and ``fall_height``
    [m]: the robot has fallen (:class:`~teleassist.sim.world.RobotFell` from :meth:`step`; a run
    ends there) once its base tilts more than ``fall_tilt`` from upright or comes lower than
    ``fall_height`` above the ground (Talos's pelvis stands at about 1.0 m and squats to 0.6 m);
    ``None`` turns either check off. Other parameters as :class:`World`.
    """

    def __init__(self, robot, objects: Sequence = (), *, feet=None, ground_height: float | None = None,
                 touchdown_height: float = 2e-3, touchdown_tilt: float = 0.05, touchdown_speed: float = 0.05,
                 friction_margin: float = 1.0, fall_tilt: float | None = 0.6, fall_height: float | None = 0.35,
                 **kwargs) -> None:
        from ..robot.wholebody import load_feet

        if not getattr(robot, "floating_base", False):
            raise InputError(f"robot {getattr(robot, 'name', robot)!r}: StandingWorld needs a floating-base robot")
        self.feet = tuple(load_feet(robot) if feet is None else feet)
        if not (math.isfinite(friction_margin) and friction_margin >= 1.0):
            raise InputError(f"friction_margin: expected a number >= 1, got {friction_margin!r}")
        self.friction_margin = float(friction_margin)
        for name, val in (("fall_tilt", fall_tilt), ("fall_height", fall_height)):
            if val is not None and not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0.0):
                raise InputError(f"{name}: expected a positive number or None, got {val!r}")
        self.fall_tilt = math.inf if fall_tilt is None else float(fall_tilt)
        self.fall_height = -math.inf if fall_height is None else float(fall_height)
        self.touchdown_height = float(touchdown_height)
        self.touchdown_tilt = float(touchdown_tilt)
        self.touchdown_speed = float(touchdown_speed)
        self._ground_arg = ground_height
        self._foot_cms: dict[str, pin.RigidConstraintModel] = {}
        self.foot_events: list[FootEvent] = []
        # per foot, the bounds _violation computes (μ/m, μ_z/m, −l_x⁻/m − 1e-9, l_x⁺/m + 1e-9, l_y/m + 1e-9), for
        # the compiled test of _solve, and its buffer of the feet's wrenches
        m = self.friction_margin
        self._foot_bounds = np.array([[f.mu / m, f.mu_torsion / m, -f.lx_back / m - 1e-9, f.lx_front / m + 1e-9, f.ly / m + 1e-9]
                                      for f in self.feet]).reshape(len(self.feet), 5)
        self._foot_wrench_rows = np.zeros((len(self.feet), 6))
        self._foot_wrench_views = {f.name: self._foot_wrench_rows[j] for j, f in enumerate(self.feet)}
        super().__init__(robot, objects, **kwargs)

    # ------------------------------------------------------------------------------------------------
    def reset(self, q=None, v=None) -> None:
        self._foot_cms = {}
        self.foot_events = []
        self._foot_wrench = {f.name: np.zeros(6) for f in self.feet}
        if not getattr(self, "_foot_frames", None):  # first reset, from World.__init__ (the model exists)
            self._foot_frames = [self.model_frame(f.frame) for f in self.feet]
        super().reset(q, v)  # ends with _rebuild_constraints and _kinematics
        z = [self.data.oMf[fid].translation[2] for fid in self._foot_frames]
        self.ground_height = float(np.mean(z)) if self._ground_arg is None else float(self._ground_arg)
        for f, fid in zip(self.feet, self._foot_frames):
            self._weld(f.name, fid, flatten=True)
        self._rebuild_constraints()

    def model_frame(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise InputError(f"feet: frame {name!r} is not in the world's model")
        return self.model.getFrameId(name)

    def _weld(self, foot: str, fid: int, flatten: bool) -> None:
        """Weld the sole frame to the world where it is (projected onto the ground, yaw kept)."""
        frame = self.model.frames[fid]
        oMs = pin.SE3(self.data.oMf[fid])
        if flatten:
            yaw = math.atan2(oMs.rotation[1, 0], oMs.rotation[0, 0])
            oMs = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw), np.array([oMs.translation[0], oMs.translation[1], self.ground_height]))
        self._foot_cms[foot] = self._make_constraint(pin.ContactType.CONTACT_6D, frame.parentJoint, frame.placement, 0, oMs)

    def _rebuild_constraints(self) -> None:
        super()._rebuild_constraints()
        self._foot_rows: dict[str, int] = {}
        k = sum(3 if cm.type == pin.ContactType.CONTACT_3D else 6 for cm in self._cms)
        for f in self.feet:
            cm = self._foot_cms.get(f.name)
            if cm is None:
                continue
            self._cms.append(cm)
            self._cds.append(cm.createData())
            self._foot_rows[f.name] = k
            k += 6
        # the same rows for the compiled test (sim/_kernels.feet_within): −1 where a foot has no contact
        self._foot_row_index = np.array([self._foot_rows.get(f.name, -1) for f in self.feet], dtype=np.int64)
        if len(self._cms):
            pin.initConstraintDynamics(self.model, self.data, self._cms, self._cds)

    def _warm_up_kernels(self) -> None:
        """:meth:`World._warm_up_kernels` and the feet's release test (``_kernels.feet_within``) for
        the arguments :meth:`_solve` hands it (λ a fresh float64 copy, the wrench rows a scratch
        array of their kind: the world's own are not written)."""
        super()._warm_up_kernels()
        if self._compiled:
            _kernels.feet_within(np.zeros(6 * len(self.feet)), self._foot_row_index, self._foot_bounds,
                                 np.zeros_like(self._foot_wrench_rows))

    # ------------------------------------------------------------------------------------------------
    @property
    def feet_in_contact(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.feet if f.name in self._foot_cms)

    @property
    def foot_wrenches(self) -> dict[str, np.ndarray]:
        """Ground wrench on each foot in contact, sole frame (f [N], τ [N·m]) from the last step."""
        return {k: w.copy() for k, w in self._foot_wrench.items() if k in self._foot_cms}

    def _violation(self, foot, lam: np.ndarray) -> str:
        fx, fy, fz, tx, ty, tz = lam.tolist()  # Python floats: the same doubles, cheaper arithmetic
        mu = foot.mu / self.friction_margin
        if fz < 0.0:
            return f"normal force {fz:.1f} N < 0 (the foot would pull on the ground)"
        if math.hypot(fx, fy) > mu * fz * (1 + 1e-6) + 1e-9:
            return f"tangential force {math.hypot(fx, fy):.1f} N outside the friction cone μ f_z = {mu * fz:.1f} N (slip)"
        if abs(tz) > foot.mu_torsion / self.friction_margin * fz * (1 + 1e-6) + 1e-9:
            return f"yaw torque {tz:.2f} N·m beyond μ_z f_z = {foot.mu_torsion / self.friction_margin * fz:.2f} N·m (twist)"
        if fz > 0.0:
            px, py = -ty / fz, tx / fz
            m = self.friction_margin
            if not (-foot.lx_back / m - 1e-9 <= px <= foot.lx_front / m + 1e-9) or abs(py) > foot.ly / m + 1e-9:
                return f"centre of pressure ({px:.3f}, {py:.3f}) m outside the sole (tipping)"
        return ""

    def _solve(self, tau: np.ndarray, again: bool = False):
        for k in range(len(self.feet) + 1):
            a, lam = super()._solve(tau, again=again and k == 0)
            if self._compiled and _kernels.feet_within(lam, self._foot_row_index, self._foot_bounds, self._foot_wrench_rows):
                # every foot certainly within its tests (what the loop below finds, in one compiled call)
                # and its wrench (zeros without a contact) copied into the rows of _foot_wrench_rows: the
                # loop below only when a foot may have to be released
                self._foot_wrench = self._foot_wrench_views
                return a, lam
            released = False
            for f in self.feet:
                row = self._foot_rows.get(f.name)
                if row is None:
                    continue
                why = self._violation(f, lam[row : row + 6])
                if why:
                    del self._foot_cms[f.name]
                    self.foot_events.append(FootEvent(self.t, f.name, "release", why))
                    released = True
            if not released:
                rows = self._foot_rows
                self._foot_wrench = {f.name: lam[rows[f.name] : rows[f.name] + 6].copy() if f.name in rows else np.zeros(6)
                                     for f in self.feet}  # a new dict: the fast path's is _foot_wrench_views
                return a, lam
            self._rebuild_constraints()
        return a, lam  # pragma: no cover - every foot released: the last solve had no foot rows

    def step(self, tau: np.ndarray, object_tau=None, push: Mapping[str, np.ndarray] | None = None) -> None:
        """Advance by ``control_dt`` with robot torques ``tau`` (nv_robot,) [N·m] (free-flyer rows must be 0)
        and optional pushes ``{frame name: force (3,) [N] in the world frame}`` at the frames' origins."""
        tau = self._checked_tau(tau)
        if any((tau[:6] != 0.0).tolist()):  # np.any of the six tests (a Python any of their list: cheaper)
            raise InputError(f"tau: the 6 free-flyer rows must be zero (unactuated), got {tau[:6]}")
        if push:
            tau = tau.copy()
            pin.computeJointJacobians(self.model, self.data, self.q)
            for name, force in push.items():
                fid = self.model_frame(name)
                F = self._check_vector(force, 3, f"push[{name!r}]")
                J = pin.getFrameJacobian(self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3, : self.nv_robot]
                tau += J.T @ F
        n_before = len(self._foot_cms)
        self._step(tau, object_tau)  # World.step without checking tau again
        if len(self._foot_cms) != n_before:
            self._rebuild_constraints()  # a foot let go during this step: keep the rows consistent
        self._touchdowns()
        self._check_fall()

    def _check_fall(self) -> None:
        """Raise :class:`RobotFell` once the base is tilted past ``fall_tilt`` or lower than
        ``fall_height`` above the ground (the free-flyer's quaternion q[3:7] is x, y, z, w)."""
        x, y = float(self.q[3]), float(self.q[4])
        n2 = float(self.q[3:7] @ self.q[3:7])
        cos_tilt = 1.0 - 2.0 * (x * x + y * y) / n2  # R[2, 2]: the base's z axis against the world's
        tilt = math.acos(max(-1.0, min(1.0, cos_tilt)))
        height = float(self.q[2]) - self.ground_height
        if tilt > self.fall_tilt or height < self.fall_height:
            from .world import RobotFell

            raise RobotFell(
                f"the robot fell at t = {self.t:.3f} s (step {self.step_count}): base tilted {math.degrees(tilt):.0f}° "
                f"(bound {math.degrees(self.fall_tilt):.0f}°), base {height:.2f} m above the ground (bound {self.fall_height:.2f} m)"
            )

    def _touchdowns(self) -> None:
        for f, fid in zip(self.feet, self._foot_frames):
            if f.name in self._foot_cms:
                continue
            oMs = self.data.oMf[fid]
            corners = np.array([[f.lx_front, f.ly, 0], [f.lx_front, -f.ly, 0], [-f.lx_back, f.ly, 0], [-f.lx_back, -f.ly, 0]])
            z = (oMs.rotation @ corners.T)[2] + oMs.translation[2] - self.ground_height
            tilt = math.acos(max(-1.0, min(1.0, oMs.rotation[2, 2])))
            speed = np.linalg.norm(pin.getFrameVelocity(self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).linear)
            if z.min() <= self.touchdown_height and tilt <= self.touchdown_tilt and speed <= self.touchdown_speed:
                self._weld(f.name, fid, flatten=True)
                self.foot_events.append(FootEvent(self.t, f.name, "touchdown", f"corners {z.min() * 1e3:.1f} mm above the ground"))
                self._rebuild_constraints()

    # ------------------------------------------------------------------------------------------------
    def base_position(self) -> np.ndarray:
        """World position of the free-flyer (pelvis) [m]."""
        return self.q[:3].copy()

    def spec(self) -> dict:
        out = super().spec()
        out["feet"] = [dict(name=f.name, frame=f.frame, lx_front=f.lx_front, lx_back=f.lx_back, ly=f.ly, mu=f.mu,
                            mu_torsion=f.mu_torsion, f_min=f.f_min, f_max=f.f_max) for f in self.feet]
        out["ground_height"] = self.ground_height
        out["friction_margin"] = self.friction_margin
        return out


# ----------------------------------------------------------------------------------------------------
# a standing robot placed in the scenes' frame (the trial itself is scenarios.runner.run_standing_trial)


def standing_robot(robot):
    """``robot`` with its default base position moved to the origin (orientation and joints kept).

    The scenarios place their objects in the frame of the robot's base (``talos_upper``'s pelvis is
    the world origin); for a standing robot to see the same scene its pelvis must start there too,
    so the ground is then at z = −(half_sitting's base height) (−1.019 m for Talos).
    """
    import dataclasses

    q = np.array(robot.q_default, dtype=float)
    q[:3] = 0.0
    q.flags.writeable = False
    return dataclasses.replace(robot, q_default=q)
