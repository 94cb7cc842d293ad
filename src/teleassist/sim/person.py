"""A simulated person at the master device, in closed loop with what it sees.

:class:`ReactingOperator` watches the robot through a visual delay, compares what it sees with what it
wants (its *intent*: a sequence of :class:`Goal` per hand, with grasp requests) and, when the error it
perceives exceeds a threshold, makes a corrective minimum-jerk submovement of the device; otherwise it
rests. With the ``"clutch"`` engagement policy it lets go of the clutch while the robot does what it
wants and takes it again when it does not. :class:`PassiveOperator` holds the device still (engaged);
:class:`AbsentOperator` never presses the clutch. All are deterministic for a seeded
``numpy.random.Generator`` (every draw comes from it, in tick order).

The device is an *indexed* position master (``HandCommand.mode = "indexed"``): its own coordinates
(axes of the world) start at the hand's position; what moves the hand is the device's displacement
since the clutch was pressed. So a person who lets go while the robot moves on and takes over later
corrects from where the hand is, as with a real master.

Where each number comes from (defaults; the task file may override them per condition):

* ``delay`` = 0.2 s, visual feedback delay: corrections of a seen error start 0.15–0.25 s after it
  (Keele & Posner 1968, J. Exp. Psychol. 77: 155–158, ~190–260 ms; Carlton 1981, J. Exp. Psychol.
  HPP 7: 1019–1030, ~135 ms for a seen hand; Miall, Weir, Wolpert & Stein 1993, J. Motor Behav. 25:
  203–216, the ~0.2 s delay that a Smith predictor must bridge).
* Intermittent correction (Craik 1947, Br. J. Psychol. 38: 56–61 and 142–148, corrections at about
  2 Hz with a refractory time between them; Miall et al. 1993; Gawthrop, Loram, Lakie & Gollee 2011,
  Biol. Cybern. 104: 31–51, event-driven intermittent control with a threshold): a submovement is
  launched only when the perceived error exceeds ``threshold`` and the outcome of the previous one
  has been seen (``delay`` + ``refractory`` = 0.15 s after it ended: the psychological refractory
  period, Welford 1952).
* Submovements are minimum-jerk (Flash & Hogan 1985, J. Neurosci. 5: 1688–1703) with a duration
  from Fitts' law in Shannon's form (Fitts 1954; MacKenzie 1992) ``T = a + b log2(A/W + 1)``,
  ``a`` = 0.1 s, ``b`` = 0.1 s/bit, clipped to [0.2, 0.6] s, the range of the submovements of aimed
  movements (Meyer, Abrams, Kornblum, Wright & Smith 1988, Psychol. Rev. 95: 340–370; Novak, Miller &
  Houk 2002: primary submovements 0.2–0.6 s) and at least ``1.875 A / max_speed`` so that the peak
  speed stays below ``max_speed``: 0.25 m/s by default, the reduced speed of an operator-guided robot
  (ISO 10218-1:2011 §5.6, 250 mm/s; a person's own reaching peaks at 0.5–1.5 m/s, Morasso 1981, but a
  person moves a robot no faster than it follows safely). The scenarios set it to the peak hand speed
  of the task's demonstrations (median; at most 0.25 m/s): the simulated person is no faster than the
  people who demonstrated the task. A longer distance is covered by several submovements.
* Signal-dependent motor noise (Harris & Wolpert 1998, Nature 394: 780–784; van Beers, Haggard &
  Wolpert 2004, J. Neurophysiol. 91: 1050–1063): the endpoint of a submovement of amplitude A is off
  by a Gaussian of standard deviation ``motor_cv · A`` per axis, ``motor_cv`` = 0.07 (coefficient of
  variation 0.05–0.1 in those studies).
* Perception noise ``perception_noise`` = 2 mm per axis on the seen hand positions (visual
  localization of the hand at arm's length, a few mm: van Beers, Sittig & Denier van der Gon 1999,
  J. Neurophysiol. 81: 1355–1364), plus ``depth_noise`` = 1 cm along ``view_axis`` (the camera's
  optical axis, default the robot's forward x): the person sees the robot through its head camera,
  where depth comes from weak monocular cues and is judged several times worse than direction (van
  Beers et al. 1999 already find depth 2–3× worse with direct binocular vision; a camera image loses
  the binocular cues: a modelling choice, not a measured constant). Drawn per fixation (every
  ``fixation`` = 0.1 s) and held in between.
* ``patience`` = 1.0 s: how long the robot may seem not to progress before a person who let go
  takes over: longer than the pauses the task's demonstrations contain (grasp and release holds of
  0.4–0.5 s, up to 0.63 s at the slowest demonstrated speed), so that a demonstrated pause is not
  taken for a stuck robot. A modelling choice, not a measured constant.
* The person knows whether the robot assists (:meth:`ReactingOperator.expect_assistance`): in
  teleoperation it holds the clutch from the start (the robot would not move by itself); with
  assistance a ``"clutch"`` person starts by watching.
* Progress is judged on the path the person wants, not only on the straight line to its current
  goal: a robot that still converges on a via point the person has seen it come within reach of
  (the demonstrations stop at each key point) is following the intended process (Lee & See 2004:
  reliance rests on whether the automation's behaviour matches the process the person knows), so
  motion towards the via just passed counts as progress too, as motion towards an upcoming via's
  goal already did.
* Intervention is episodic: a ``"clutch"`` person who took over to get one goal done does not go on
  to drive the next one at once, but gives the assisting robot the same ``patience`` to move on
  towards it as when watching (it corrects only once the robot has not progressed for that long;
  if the robot moves on, it lets go). In supervisory control the supervisor intervenes on an
  observed failure and returns to monitoring once it is handled (Sheridan 1992, *Telerobotics,
  Automation, and Human Supervisory Control*, MIT Press, ch. 1), and reliance on automation
  follows its observed behaviour rather than a presumed failure (Lee & See 2004, Human Factors 46:
  50–80). Without it, a person engaged at a goal switch (e.g. at the end of the turn, where the
  robot pauses for the release as demonstrated) launched its own movement towards the next goal the
  moment it saw the robot at rest there, expecting its own tempo rather than the robot's.
* Orientation (issue 14): a goal may also say how each hand should be turned (``Goal.rotations``,
  world rotation matrices, reached within ``angle_tolerance`` = 0.1 rad, about 6 deg). The person then
  sees the hand's orientation through the same delay, with ``rotation_noise`` = 0.035 rad (2 deg) per
  axis drawn per fixation (judging an object's orientation by eye is good to a few degrees; a
  modelling choice, not a measured constant), the device turns too (an indexed 6-D master: its
  orientation starts at the hand's, the command's ``rotation`` is the device's), and a correction is
  one minimum-jerk submovement in position and rotation (about a fixed world axis, by the seen
  rotation error, with the same signal-dependent endpoint noise ``motor_cv`` per axis on the angle),
  its duration from Fitts' law for the larger of the two (the rotation's amplitude over twice the
  angular tolerance) and at most ``max_angular_speed`` = 1 rad/s at its peak (a wrist turns a master
  at a few rad/s; the assistant turns the hand at up to 2 rad/s). A hand turning towards its goal
  orientation at more than ``progress_rate`` = 0.05 rad/s (seen between two decisions) is
  progressing. An intent without rotations is the position-only person: no orientation is sent, no
  extra random draw (the same runs, bit for bit).
* Holding: once the person sees the hands hold (the gripper closed on the object), it judges the goals
  that keep holding (the grasp that was made, the turn along the rim) by the hands' positions and the
  gripper only, not by the orientation: a grasp ends an action phase at its contact event, and the
  next phase starts from the grasp that was made (Johansson & Flanagan 2009, Nat. Rev. Neurosci. 10:
  345–359, contact events as the sensory subgoals of manipulation; Flanagan, Bowman & Johansson 2006,
  Curr. Opin. Neurobiol. 16: 650–659). A person does not re-grasp a welded handle for a few degrees of
  wrist angle. At the goal where it lets go the orientation is still judged: through the weld it shows
  how far the wheel has turned (the position tolerance there, 2.5 cm on a 10 cm rim, is 14 deg; judged
  on positions alone, the person who wanted 120 deg let go at 104, other_intent seed 3, session 16). Without it, a grasp made by the assisting robot up
  to 4.8 deg off the demonstrated grip, seen with 2 deg of noise per axis, was never "reached"
  (tolerance 0.1 rad): the person took over and dragged the welded hand, and the valve, back
  towards the pre-grasp (valve_turn_pose shared noisy_delayed seeds 2 and 5, session 16). Only with
  assistance (``expect_assistance(True)``): in teleoperation nobody but the person turns the wrist, the
  device's rotation is what the hand is asked to do, so the person keeps judging it along the rim (applied
  to teleoperation as well, the rule stopped the person's corrections of the wrist and the welded wheel
  under-turned: valve_turn_pose teleop nominal and noisy_delayed, session 16's evaluation scenes, 2 of 15
  against 12 of 15 without it, the same 15 scenes).
* Two hands on one object (session 18): in teleoperation, when every hand is seen holding the same object
  (the world's handle names ``"box/left"``, ``"box/right"``: the object is what the person sees held) at a
  goal that keeps holding, a 6-D person judges the object, not each hand: the seen position and rotation
  errors of a rigid object held by several hands are the hands' mean errors, and a correction moves and
  turns every hand by them. A person carrying a box with both hands looks at the box; where and how each
  hand closed on its handle is the grasp that was made (as in "Holding"), and two welds on one rigid box
  cannot each be brought to their own goal pose. Without it, the teleoperating person at
  bimanual_reach_pose's lift kept correcting single wrists and hands of a box whose left grip had closed
  3.9 deg off (session 17), instead of lifting. (With assistance "Holding" already drops the orientation of
  held goals; their positions are judged per hand as before.)
* Contact (session 18): without assistance, the goal where a 6-D person asked the hands to close is
  done once it sees every hand holding, wherever on the handle the gripper closed (a grasp ends at its
  contact event, Johansson & Flanagan 2009, as in "Holding"). A welded gripper stays where it closed: a
  close 1.8 cm from the spot the person aimed at (the world closes within 3 cm) left the goal's 1.2 cm
  out of reach for good, and the teleoperating person pushed the held hand, the device 11 cm ahead of
  it, until the trial ended (valve_turn_pose teleop nominal seed 2, session 18, with a person who held
  the clutch throughout).
* Re-indexing (session 19): without assistance the robot moves only because the person moved the device, so
  a hand still seen turning or moving after a submovement is the hand catching up with the person's own
  command, not the robot progressing by itself: a ``"clutch"`` person with an orientation intent who knows
  the robot does not assist keeps the clutch while the hand follows (it rests, as when it sees progress) and
  lets go only at the end. When it sees the hand *not* following (not progressing, and the device already
  asking for more than the whole seen error left to the goal plus the goal's tolerance, in position or in
  rotation), it re-indexes, as an operator at a clutch-based master does (a surgical console, a haptic
  device: the clutch exists to bring the master back into its workspace while the slave holds): it releases
  the clutch, brings the device back over the hand it sees (a minimum-jerk movement of the released device,
  duration from Fitts' law on the offset as for a correction) and presses again, then corrects from where
  the hand is. The device–hand relation it compares is the one it saw at the last press (the device's
  displacement since then against the seen hand's). Before, the person let go whenever it saw the lagging
  wrist progress and waited its ``patience`` to take the clutch again, 1 s at each of the rim's pieces
  (4–5 s of a 12 s valve_turn_pose teleop trial, sessions 15–18); holding the clutch without re-indexing
  pushed a hand it saw stalled (a wrist at its joint limit) with the device running 27 cm ahead of it
  (session 18, plain seed 3). Scoped to orientation intents in teleoperation, so that the position-only
  person (the point tasks) and every assisted run stay bit for bit; the same reasoning holds for them. And
  to one hand: with two (bimanual_reach_pose, plain seeds 0–4) it kept the success (nominal 5/5, noisy_delayed
  4/5, out_of_range 5/5, as before) but re-indexed at the two-hand grasp and lift for offsets of 1–5 cm and
  0.13–0.23 rad, about what the person can see of an offset through its own perception noise (the difference of
  two seen poses), and finished later (completion median 4.5 → 5.2 s, 7.2 → 8.5 s, 6.7 → 7.4 s; out_of_range
  seed 4 at 9.0 s of the 10 s limit): a margin from the person's own noise (signal detection) is the next step.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError
from .operators import HandCommand, Operator, OperatorCommand, _covariance, _intervals, _vec3

__all__ = ["Goal", "ReactingOperator", "PassiveOperator", "AbsentOperator", "ENGAGEMENT_POLICIES"]

ENGAGEMENT_POLICIES = ("always", "clutch")


@dataclass(frozen=True)
class Goal:
    """One goal of a person's intent: where each hand should be and what its gripper should do.

    ``positions``: hand name → (3,) [m, world]. ``grasp``: ``True`` (the hands must hold), ``False``
    (must be free) or ``None`` (no request). ``tolerance`` [m]: reached when every seen hand is this
    close (and the seen grasp state is the requested one). ``via``: a via point (passed also when the
    hand is already closer to the next goal than this goal is: a person does not insist on a via).
    """

    positions: Mapping[str, np.ndarray]
    grasp: bool | None = None
    tolerance: float = 0.015
    via: bool = False
    rotations: Mapping[str, np.ndarray] | None = None  # hand -> (3, 3) world orientation, or no request
    angle_tolerance: float = 0.1  # [rad] reached when every seen hand is turned this close

    def __post_init__(self) -> None:
        if not isinstance(self.positions, Mapping) or not self.positions:
            raise InputError("Goal.positions: expected a non-empty mapping hand -> (3,) [m]")
        object.__setattr__(self, "positions", {h: _vec3(p, f"Goal.positions[{h!r}]") for h, p in self.positions.items()})
        if not (math.isfinite(float(self.tolerance)) and float(self.tolerance) > 0):
            raise InputError(f"Goal.tolerance: expected a finite number > 0 [m], got {self.tolerance!r}")
        if self.grasp is not None and not isinstance(self.grasp, (bool, np.bool_)):
            raise InputError(f"Goal.grasp: expected True, False or None, got {self.grasp!r}")
        if self.rotations is not None:
            if not isinstance(self.rotations, Mapping) or set(self.rotations) != set(self.positions):
                raise InputError("Goal.rotations: expected a mapping with the hands of Goal.positions -> (3, 3) rotation")
            rots = {}
            for h, R in self.rotations.items():
                R = np.array(R, dtype=float)
                if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
                    raise InputError(f"Goal.rotations[{h!r}]: expected a finite (3, 3) rotation matrix")
                rots[h] = R
            object.__setattr__(self, "rotations", rots)
        if not (math.isfinite(float(self.angle_tolerance)) and float(self.angle_tolerance) > 0):
            raise InputError(f"Goal.angle_tolerance: expected a finite number > 0 [rad], got {self.angle_tolerance!r}")


def _held_object(handle: str | None) -> str | None:
    """The object a hand is seen holding (``"box"`` for the handle ``"box/left"``), ``None`` when free."""
    if handle is None:
        return None
    return str(handle).split("/", 1)[0]


def _exp3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (3,) [rad] (Rodrigues)."""
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / th**2 * (K @ K)


def _log3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of a rotation matrix (angle in [0, pi])."""
    c = min(max(0.5 * (np.trace(R) - 1.0), -1.0), 1.0)
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if math.pi - th < 1e-4:  # near pi: the axis from the symmetric part
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        a = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        return th * a * (1.0 if a @ v >= 0 else -1.0)
    return th / (2.0 * math.sin(th)) * v


@dataclass
class _Submovement:
    start: np.ndarray  # (H, 3) device [m]
    end: np.ndarray
    t0: float
    duration: float
    rot_start: np.ndarray | None = None  # (H, 3, 3) device orientations at the start
    turn: np.ndarray | None = None  # (H, 3) [rad] world rotation vector of the whole submovement

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / self.duration
        d = self.end - self.start
        return self.start + shape * d, dshape * d

    def rotation_at(self, t: float) -> np.ndarray:
        """Device orientations (H, 3, 3): ``exp(shape(s) turn) R_start`` (about a fixed world axis)."""
        s = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        return np.stack([_exp3(shape * w) @ R for w, R in zip(self.turn, self.rot_start)])


class _Device:
    """Common part: the device's state, the link's dropouts, the command."""

    def __init__(self, hands: Sequence[str], variance, dropouts) -> None:
        self.hands = tuple(hands)
        if not self.hands:
            raise InputError("hands: expected at least one hand name")
        self.dropouts = _intervals(dropouts, "dropouts")
        if isinstance(variance, Mapping):
            self.covariance = {h: _covariance(variance[h], f"variance[{h!r}]") for h in self.hands}
        else:
            c = _covariance(variance, "variance")
            self.covariance = {h: c for h in self.hands}

    def link_up(self, t: float) -> bool:
        return not any(a <= t < b for a, b in self.dropouts)

    def _command(self, t: float, device: np.ndarray, velocity: np.ndarray, grasp, engaged: bool,
                 rotation: np.ndarray | None = None) -> OperatorCommand | None:
        if not self.link_up(t):
            return None
        hands = {
            h: HandCommand(device[i], velocity[i], None if rotation is None else rotation[i],
                           grasp.get(h) if grasp else None, "indexed")
            for i, h in enumerate(self.hands)
        }
        return OperatorCommand(t, hands, self.covariance, engaged)


class PassiveOperator(Operator, _Device):
    """Engaged the whole time, device held still (a person who lets the robot do the task without
    letting go of the clutch). ``dropouts`` [s] intervals of link loss."""

    engaged = True

    def __init__(self, hands: Sequence[str], *, variance=1e-4, dropouts: Sequence[tuple[float, float]] = ()) -> None:
        _Device.__init__(self, hands, variance, dropouts)
        self._device: np.ndarray | None = None

    def reset(self) -> None:
        self._device = None

    def finished(self, t: float) -> bool:
        return True

    def spec(self) -> dict:
        return {"kind": type(self).__name__, "hands": list(self.hands), "dropouts": [list(d) for d in self.dropouts]}

    def command(self, t: float, observation) -> OperatorCommand | None:
        if self._device is None:
            self._device = np.stack([observation.hand_pos[observation.hand_index(h)] for h in self.hands])
        return self._command(t, self._device, np.zeros_like(self._device), None, self.engaged)


class AbsentOperator(PassiveOperator):
    """The link is up but the clutch is never pressed: no input the whole time."""

    engaged = False


class ReactingOperator(Operator, _Device):
    """A simulated person in closed loop with the observation (see the module docstring for the
    meaning and the source of every parameter).

    Parameters
    ----------
    intent : sequence of :class:`Goal` (the task as the person wants it done, in order).
    rng : numpy.random.Generator (every random draw; never global state).
    delay : [s] visual feedback delay. perception_noise : [m] std per axis of the seen hand positions.
    fixation : [s] the perception noise is redrawn this often.
    threshold : [m] a perceived error above this launches a correction (default: the goal's tolerance).
    motor_cv : coefficient of variation of a submovement's endpoint (signal-dependent noise).
    fitts_a : [s], fitts_b : [s/bit] of Fitts' law; min_duration, max_duration : [s] of a submovement.
    max_speed : [m/s] peak device speed. refractory : [s] after a submovement's outcome is seen.
    engagement : ``"always"`` (steers the whole time) or ``"clutch"`` (lets go while the robot
        progresses towards the goal on its own, takes over after ``patience`` [s] when it does not; in
        teleoperation with an orientation intent it holds the clutch and re-indexes instead, module docstring).
    progress_speed : [m/s] seen hand speed towards the goal that counts as progress.
    dropouts : ``(start, end)`` intervals [s] of link loss (the person goes on moving the device).
    variance : the trust ``Sigma_op`` sent along [m²].
    rotation_noise : [rad] std per axis of the seen hand orientations. max_angular_speed : [rad/s] peak
        device rotation speed. progress_rate : [rad/s] seen turning towards the goal orientation that
        counts as progress. (Used only when a goal has ``rotations``.)
    """

    def __init__(
        self,
        intent: Sequence[Goal],
        hands: Sequence[str] | None = None,
        *,
        rng: np.random.Generator,
        delay: float = 0.2,
        perception_noise: float = 0.002,
        depth_noise: float = 0.01,
        view_axis=(1.0, 0.0, 0.0),
        fixation: float = 0.1,
        threshold: float | None = None,
        motor_cv: float = 0.07,
        fitts_a: float = 0.1,
        fitts_b: float = 0.1,
        min_duration: float = 0.2,
        max_duration: float = 0.6,
        max_speed: float = 0.25,
        refractory: float = 0.15,
        engagement: str = "clutch",
        patience: float = 1.0,
        progress_speed: float = 0.02,
        dropouts: Sequence[tuple[float, float]] = (),
        variance=1e-4,
        rotation_noise: float = 0.035,
        max_angular_speed: float = 1.0,
        progress_rate: float = 0.05,
    ) -> None:
        intent = tuple(intent)
        if not intent or not all(isinstance(g, Goal) for g in intent):
            raise InputError("intent: expected a non-empty sequence of Goal")
        hands = tuple(intent[0].positions) if hands is None else tuple(hands)
        for k, g in enumerate(intent):
            if set(g.positions) != set(hands):
                raise InputError(f"intent[{k}].positions: expected the hands {list(hands)}, got {sorted(g.positions)}")
        _Device.__init__(self, hands, variance, dropouts)
        self.intent = intent
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng: a numpy.random.Generator is required")
        self.rng = rng
        nums = dict(
            delay=delay, perception_noise=perception_noise, depth_noise=depth_noise, motor_cv=motor_cv, fitts_a=fitts_a, fitts_b=fitts_b,
            refractory=refractory, patience=patience, progress_speed=progress_speed,
            rotation_noise=rotation_noise, progress_rate=progress_rate,
        )
        for name, val in nums.items():
            if not (math.isfinite(float(val)) and float(val) >= 0):
                raise InputError(f"{name}: expected a finite number >= 0, got {val!r}")
            setattr(self, name, float(val))
        for name, val in (("fixation", fixation), ("min_duration", min_duration), ("max_duration", max_duration), ("max_speed", max_speed),
                          ("max_angular_speed", max_angular_speed)):
            if not (math.isfinite(float(val)) and float(val) > 0):
                raise InputError(f"{name}: expected a finite number > 0, got {val!r}")
            setattr(self, name, float(val))
        if self.max_duration < self.min_duration:
            raise InputError("max_duration: must be >= min_duration")
        axis = _vec3(view_axis, "view_axis")
        if not np.linalg.norm(axis) > 0:
            raise InputError("view_axis: expected a non-zero direction")
        self.view_axis = axis / np.linalg.norm(axis)
        if threshold is not None and not (math.isfinite(float(threshold)) and float(threshold) > 0):
            raise InputError(f"threshold: expected a finite number > 0 [m], got {threshold!r}")
        self.threshold = None if threshold is None else float(threshold)
        if engagement not in ENGAGEMENT_POLICIES:
            raise InputError(f"engagement: expected one of {ENGAGEMENT_POLICIES}, got {engagement!r}")
        self.engagement = engagement
        self.turns = any(g.rotations is not None for g in intent)  # orientation in the intent: a 6-D person
        self.reset()

    # -- state ------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget what was seen and done (before a new run; the generator is not rewound)."""
        self._seen: collections.deque = collections.deque()
        self._device: np.ndarray | None = None
        self._velocity: np.ndarray | None = None
        self._device_rot: np.ndarray | None = None  # (H, 3, 3) when the intent has rotations
        self._rot_noise = None
        self._last_angles: tuple | None = None  # (t, seen angle errors (H,), fixation, goal) at the last decision
        self._turning: np.ndarray | None = None  # (H,) [rad/s] seen turning towards the goal orientation
        self._move: _Submovement | None = None
        self._reindexing = False  # the current _move repositions the released device (module docstring, "Re-indexing")
        self._index_pos: np.ndarray | None = None  # (H, 3) device - seen hand at the last clutch press [m]
        self._index_rot: np.ndarray | None = None  # (H, 3, 3) R_dev,0^T R_seen,0 at the last clutch press
        self.reindexes = 0
        self._ready_at = 0.0  # no decision before this time [s]
        self._goal = 0
        self._goal_since = 0.0  # when the current goal became the current one (seen) [s]
        self._goal_moves = 0  # submovements launched towards the current goal
        self._assisted = getattr(self, "_assisted", True)
        self.engaged = self.engagement == "always" or not self._assisted
        self._unhappy_since: float | None = None
        self._grip: dict[str, bool] = {}
        self._noise = None
        self._next_fixation = -math.inf
        self.submovements = 0
        self.takeovers = 0
        self.done_at: float | None = None
        self.events: list[tuple] = []  # (t [s], what, goal index, seen error [m]) for inspection

    def spec(self) -> dict:
        return {
            "kind": "ReactingOperator",
            "hands": list(self.hands),
            "delay": self.delay,
            "perception_noise": self.perception_noise,
            "depth_noise": self.depth_noise,
            "motor_cv": self.motor_cv,
            "engagement": self.engagement,
            "patience": self.patience,
            "max_speed": self.max_speed,
            "dropouts": [list(d) for d in self.dropouts],
            "goals": len(self.intent),
            "goals_reached": self._goal,
            "submovements": self.submovements,
            "takeovers": self.takeovers,
            "done_at": self.done_at,
        }

    def expect_assistance(self, assisted: bool) -> None:
        """Tell the person whether the robot assists (shared / autonomous) or not (teleoperation):
        without assistance a ``"clutch"`` person holds the clutch from the start."""
        self._assisted = bool(assisted)
        if self._goal == 0 and self._move is None:
            self.engaged = self.engagement == "always" or not self._assisted

    def finished(self, t: float) -> bool:
        """Every goal of the intent seen reached (and the last submovement over)."""
        return self.done_at is not None and self._move is None

    @property
    def goal_index(self) -> int:
        return self._goal

    # -- perception -------------------------------------------------------------------------------

    def _perceive(self, t: float, observation):
        """The newest snapshot at least ``delay`` old (hand positions, velocities, grasp flags), with
        the held perception noise; ``None`` before anything is seen."""
        idx = [observation.hand_index(h) for h in self.hands]
        grasped = tuple(_held_object(observation.grasped.get(h)) for h in self.hands)
        rot = observation.hand_rot[idx].copy() if self.turns else None
        self._seen.append((t, observation.hand_pos[idx].copy(), observation.hand_vel[idx].copy(), grasped, rot))
        snap = None
        while self._seen and self._seen[0][0] <= t - self.delay + 1e-9:
            snap = self._seen.popleft()
        if snap is None:
            return None
        self._seen.appendleft(snap)  # it stays the newest old-enough one until a newer one is
        if t >= self._next_fixation:
            H = len(self.hands)
            self._noise = self.rng.normal(0.0, 1.0, (H, 3)) * self.perception_noise
            self._noise += self.rng.normal(0.0, 1.0, (H, 1)) * self.depth_noise * self.view_axis
            if self.turns:  # only a person with orientation goals draws this (position-only runs unchanged)
                self._rot_noise = self.rng.normal(0.0, 1.0, (H, 3)) * self.rotation_noise
            self._next_fixation = t + self.fixation
        if not self.turns:
            return snap[1] + self._noise, snap[2], snap[3], None
        rot = np.stack([_exp3(w) @ R for w, R in zip(self._rot_noise, snap[4])])
        return snap[1] + self._noise, snap[2], snap[3], rot

    # -- the intent -------------------------------------------------------------------------------

    def _positions(self, goal: Goal) -> np.ndarray:
        return np.stack([goal.positions[h] for h in self.hands])

    def _rotation_errors(self, goal: Goal, rot: np.ndarray | None, grasped: tuple = ()) -> np.ndarray | None:
        """World rotation vectors (H, 3) [rad] from the seen orientations to the goal's, ``log(R_goal R_seen^T)``;
        ``None`` when the goal has no rotations, or when the robot assists and the goal asks the hands to
        hold and they are seen holding (``grasped``): the hand's orientation is then the held object's
        (module docstring, "Holding")."""
        if goal.rotations is None or rot is None:
            return None
        if self._assisted and goal.grasp and grasped and all(bool(s) for s in grasped):
            return None
        e = np.stack([_log3(goal.rotations[h] @ R.T) for h, R in zip(self.hands, rot)])
        if self._held_together(goal, grasped):  # it judges (and turns) the object: the hands' mean error
            e = np.broadcast_to(e.mean(axis=0), e.shape).copy()
        return e

    def _held_together(self, goal: Goal, grasped: tuple) -> bool:
        """A 6-D person without assistance at a goal that keeps holding, every hand seen holding the same
        object: it judges the object (module docstring, "Two hands on one object")."""
        return (self.turns and not self._assisted and bool(goal.grasp) and len(self.hands) > 1 and bool(grasped)
                and bool(grasped[0]) and all(s == grasped[0] for s in grasped))

    def _position_errors(self, goal: Goal, pos: np.ndarray, grasped: tuple) -> np.ndarray:
        """(H, 3) [m] from the seen hands to the goal's positions; the object's (the hands' mean) for hands
        holding one object together (:meth:`_held_together`)."""
        err = self._positions(goal) - pos
        if self._held_together(goal, grasped):
            err = np.broadcast_to(err.mean(axis=0), err.shape).copy()
        return err

    def _grasp_made(self, k: int, grasped: tuple) -> bool:
        """Goal ``k`` is where a 6-D person without assistance asked the hands to close (the goal before it did
        not hold) and it sees every hand holding: the grasp is done where it was made (module docstring,
        "Contact")."""
        g = self.intent[k]
        if not (self.turns and not self._assisted and g.grasp and grasped and all(bool(s) for s in grasped)):
            return False
        return k == 0 or not self.intent[k - 1].grasp

    def _reached(self, k: int, pos: np.ndarray, grasped: tuple, rot: np.ndarray | None = None) -> bool:
        g = self.intent[k]
        if g.grasp is not None and any(bool(s) != bool(g.grasp) for s in grasped):
            return False
        if self._grasp_made(k, grasped):
            return True
        e = self._rotation_errors(g, rot, grasped)
        if e is not None and np.linalg.norm(e, axis=1).max() > g.angle_tolerance:
            return False
        return bool(np.linalg.norm(self._position_errors(g, pos, grasped), axis=1).max() <= g.tolerance)

    def _window(self, k: int) -> range:
        """Goals ``k`` .. the first goal that is not a via (a via may be skipped: a person does not
        insist on a via point once the robot is where the via was leading)."""
        m = k
        while m < len(self.intent) - 1 and self.intent[m].via:
            m += 1
        return range(k, m + 1)

    # -- the loop ---------------------------------------------------------------------------------

    def command(self, t: float, observation) -> OperatorCommand | None:
        H = len(self.hands)
        if self._device is None:
            self._device = np.stack([observation.hand_pos[observation.hand_index(h)] for h in self.hands])
            self._velocity = np.zeros((H, 3))
            if self.turns:  # the device's orientation starts at the hand's (indexed)
                self._device_rot = np.stack([observation.hand_rot[observation.hand_index(h)] for h in self.hands]).copy()
        seen = self._perceive(t, observation)
        if self._move is not None:
            self._device, self._velocity = self._move.at(t)
            if self._move.turn is not None:
                self._device_rot = self._move.rotation_at(t)
            if t >= self._move.t0 + self._move.duration:
                self._move = None
                self._velocity = np.zeros((H, 3))
                self._ready_at = t + self.delay + self.refractory
                if self._reindexing:  # the device is back over the hand: press the clutch again
                    self._reindexing = False
                    self.engaged = True
                    self._index_pos, self._index_rot = None, None  # set from the next seen hand
                    self.events.append((t, "re-engage", self._goal, 0.0))
        if seen is not None:
            self._decide(t, *seen)
        return self._command(t, self._device, self._velocity, self._grip if self.engaged else None, self.engaged,
                             self._device_rot)

    def _decide(self, t: float, pos: np.ndarray, vel: np.ndarray, grasped: tuple, rot: np.ndarray | None = None) -> None:
        while self._goal < len(self.intent):
            hit = [j for j in self._window(self._goal) if self._reached(j, pos, grasped, rot)]
            if not hit:
                break
            self._goal = hit[-1] + 1
            self._goal_since = t
            self._goal_moves = 0
            self._unhappy_since = None  # what it was unhappy about is done: the next goal's patience starts now
            self.events.append((t, "goal reached", hit[-1], 0.0))
        if self._goal >= len(self.intent):
            if self.done_at is None:
                self.done_at = t
            if self.engagement == "clutch" and self._move is None:
                self.engaged = False
            return
        goal = self.intent[self._goal]
        err = self._position_errors(goal, pos, grasped)  # (H, 3)
        dist = np.linalg.norm(err, axis=1)
        threshold = goal.tolerance if self.threshold is None else self.threshold
        far = dist > threshold
        rot_err = self._rotation_errors(goal, rot, grasped)
        turning = None
        if rot_err is not None:
            angles = np.linalg.norm(rot_err, axis=1)
            far_rot = angles > goal.angle_tolerance
            # [rad/s] towards the goal, differenced within one fixation (the held perception noise cancels;
            # across a new fixation's draw the last rate is kept)
            last = self._last_angles
            if last is not None and last[2] == self._next_fixation and t > last[0] and last[3] == self._goal:
                self._turning = (last[1] - angles) / (t - last[0])
            elif last is None or last[3] != self._goal:
                self._turning = None
            turning = self._turning
            self._last_angles = (t, angles, self._next_fixation, self._goal)
            far_pos = far
            far = far_pos | far_rot
        # progress: every hand that is not there moves towards the goal (or towards the goal its via
        # leads to, or still towards the via just passed: the path the person wants) on its own
        progress = not far.any()
        path = [self._goal, self._window(self._goal)[-1]]
        if self._goal > 0 and self.intent[self._goal - 1].via:
            path.append(self._goal - 1)
        for j in path:
            e = self._positions(self.intent[j]) - pos
            d = np.linalg.norm(e, axis=1)
            towards = np.einsum("hi,hi->h", vel, e) / np.maximum(d, 1e-9)
            if rot_err is None:
                progress = progress or bool(np.all(towards[far] > self.progress_speed))
            else:  # hands off in position progress in position; hands off in rotation turn towards the goal
                ok_rot = turning is not None and bool(np.all(turning[far_rot] > self.progress_rate))
                progress = progress or (bool(np.all(towards[far_pos] > self.progress_speed)) and (ok_rot or not far_rot.any()))
        # the gripper: ask for the goal's grasp once the hands are there
        want_grip = goal.grasp is not None and not far.any()
        grip_wrong = want_grip and any(bool(s) != bool(goal.grasp) for s in grasped)
        if want_grip:
            self._grip = {h: bool(goal.grasp) for h in self.hands}
        if self._move is not None or t < self._ready_at:
            return
        content = (not far.any() and not grip_wrong) or (far.any() and progress)
        if self._holds_clutch():
            self._note_index(pos, rot)
            if far.any() and not progress and self._not_following(pos, rot, dist, rot_err, goal):
                self._reindex(t, pos, rot, goal)
                return
        elif self.engagement == "clutch":
            if self.engaged and content and far.any():
                self.engaged = False  # the robot moves towards the goal by itself: let go
                self.events.append((t, "release", self._goal, float(dist.max())))
                self._unhappy_since = None
                return
            if not self.engaged:
                if content:
                    self._unhappy_since = None
                    return
                if self._unhappy_since is None:
                    self._unhappy_since = t
                if t - self._unhappy_since < self.patience:
                    return
                self.engaged = True  # take over
                self.events.append((t, "take over", self._goal, float(dist.max())))
                self.takeovers += 1
                self._unhappy_since = None
                if not far.any():
                    return  # only the gripper is wrong: the grasp request goes out engaged
        if far.any() and not (self.engagement == "clutch" and progress):
            if self.engagement == "clutch" and self._assisted and self._goal_moves == 0 and t - self._goal_since < self.patience:
                return  # engaged at a goal switch: the robot gets its patience to move on first
            self._launch(t, err, 2.0 * goal.tolerance, rot_err, 2.0 * goal.angle_tolerance)
            self._goal_moves += 1

    def _holds_clutch(self) -> bool:
        """A ``"clutch"`` person with an orientation intent for one hand in teleoperation: it keeps the clutch while
        the hand follows and re-indexes when it does not (module docstring, "Re-indexing")."""
        return self.engagement == "clutch" and not self._assisted and self.turns and len(self.hands) == 1

    def _note_index(self, pos: np.ndarray, rot: np.ndarray | None) -> None:
        """At the first decision after a clutch press, remember how the device stands to the seen hand."""
        if self._index_pos is None:
            self._index_pos = self._device - pos
            if rot is not None:
                self._index_rot = np.einsum("hji,hjk->hik", self._device_rot, rot)  # R_dev^T R_seen

    def _offsets(self, pos: np.ndarray, rot: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The seen device-hand offsets: (H,) [m] from the seen hand to where the device asks it to be, and
        (H,) [rad] from the seen orientation to the one it asks for (``None`` without rotations)."""
        off = np.linalg.norm(self._device - self._index_pos - pos, axis=1)
        if rot is None or self._index_rot is None:
            return off, None
        target = np.einsum("hij,hjk->hik", self._device_rot, self._index_rot)
        return off, np.array([np.linalg.norm(_log3(A @ R.T)) for A, R in zip(target, rot)])

    def _not_following(self, pos: np.ndarray, rot: np.ndarray | None, dist: np.ndarray, rot_err: np.ndarray | None,
                       goal: Goal) -> bool:
        """The hand, not progressing, lags the device by more than its whole seen error to the goal plus the goal's
        tolerance, in position or in rotation: the device already asks for more than what is left to do, and the
        hand does not follow it."""
        off, roff = self._offsets(pos, rot)
        lost = off > dist + goal.tolerance
        if roff is not None and rot_err is not None:
            lost = lost | (roff > np.linalg.norm(rot_err, axis=1) + goal.angle_tolerance)
        return bool(lost.any())

    def _reindex(self, t: float, pos: np.ndarray, rot: np.ndarray | None, goal: Goal) -> None:
        """Release the clutch and bring the device back over the seen hand (a minimum-jerk movement of the released
        device, Fitts' law on the offset), then press it again (in :meth:`command`)."""
        target = self._device - self._index_pos
        err = pos - target  # device displacement that puts it back over the seen hand
        rot_err = None
        if rot is not None and self._index_rot is not None:
            R_target = np.einsum("hij,hjk->hik", self._device_rot, self._index_rot)
            rot_err = np.stack([_log3(R @ A.T) for R, A in zip(rot, R_target)])
        self.engaged = False
        self.events.append((t, "re-index", self._goal, float(self._offsets(pos, rot)[0].max())))
        self.reindexes += 1
        corrections = self.submovements
        if rot_err is None:
            self._launch(t, err, 2.0 * goal.tolerance)
        else:
            self._launch(t, err, 2.0 * goal.tolerance, rot_err, 2.0 * goal.angle_tolerance)
        self.submovements = corrections  # a repositioning of the released device, not a correction of the hand
        e = self.events[-1]
        self.events[-1] = (e[0], "device back over the hand" + e[1][len("submovement"):], e[2], e[3])
        self._reindexing = True

    def _launch(self, t: float, err: np.ndarray, width: float, rot_err: np.ndarray | None = None,
                rot_width: float = 1.0) -> None:
        """A minimum-jerk submovement of the device by the perceived error (with signal-dependent
        endpoint noise), duration from Fitts' law within [min_duration, max_duration] and the speed
        bound; with ``rot_err`` (H, 3) [rad] it also turns the device by it (module docstring)."""
        if rot_err is not None:
            return self._launch_pose(t, err, width, rot_err, rot_width)
        amp = float(np.linalg.norm(err, axis=1).max())
        a_max = self.max_speed * self.max_duration / 1.875
        if amp > a_max:
            err = err * (a_max / amp)
            amp = a_max
        T = self.fitts_a + self.fitts_b * math.log2(amp / width + 1.0)
        T = min(max(T, self.min_duration), self.max_duration)
        T = max(T, 1.875 * amp / self.max_speed)
        sd = self.motor_cv * np.linalg.norm(err, axis=1, keepdims=True)
        end = self._device + err + sd * self.rng.normal(size=err.shape)
        self._move = _Submovement(self._device.copy(), end, t, T)
        self.events.append((t, f"submovement {amp:.3f} m in {T:.2f} s", self._goal, amp))
        self.submovements += 1

    def _launch_pose(self, t: float, err: np.ndarray, width: float, rot_err: np.ndarray, rot_width: float) -> None:
        """:meth:`_launch` in position and rotation: one submovement, duration from Fitts' law for the
        larger index of difficulty, bounded by both peak speeds; endpoint noise ``motor_cv`` x amplitude per
        axis on each."""
        amp = float(np.linalg.norm(err, axis=1).max())
        a_max = self.max_speed * self.max_duration / 1.875
        if amp > a_max:
            err = err * (a_max / amp)
            amp = a_max
        ang = float(np.linalg.norm(rot_err, axis=1).max())
        w_max = self.max_angular_speed * self.max_duration / 1.875
        if ang > w_max:
            rot_err = rot_err * (w_max / ang)
            ang = w_max
        bits = max(math.log2(amp / width + 1.0), math.log2(ang / rot_width + 1.0))
        T = self.fitts_a + self.fitts_b * bits
        T = min(max(T, self.min_duration), self.max_duration)
        T = max(T, 1.875 * amp / self.max_speed, 1.875 * ang / self.max_angular_speed)
        sd = self.motor_cv * np.linalg.norm(err, axis=1, keepdims=True)
        end = self._device + err + sd * self.rng.normal(size=err.shape)
        sd_r = self.motor_cv * np.linalg.norm(rot_err, axis=1, keepdims=True)
        turn = rot_err + sd_r * self.rng.normal(size=rot_err.shape)
        self._move = _Submovement(self._device.copy(), end, t, T, self._device_rot.copy(), turn)
        self.events.append((t, f"submovement {amp:.3f} m, {ang:.3f} rad in {T:.2f} s", self._goal, amp))
        self.submovements += 1
