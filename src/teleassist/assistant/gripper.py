"""The model's gripper: where the demonstrations changed it, and only on a hand at rest.

The demonstrations close the gripper on a hand at rest at the handle and open it once the turn is
over. The model's gripper state follows :meth:`Phase.grip` (time weight × likelihood of the hands'
positions) but a *change* is also gated on the hands' speed: it happens only when every hand moves
slower than ``model.grasp_speed`` [m/s] (relative to the handle, which is at rest before a grasp and
moves with the hand after it). So a grasp never closes on a hand still travelling, and a release
does not happen while the hand is still turning the valve (the hand lags the plan along the rim:
released as soon as it is within the demonstrated spread, the valve was left ~10° short).

The task waits for the gripper: until the gripper has made the next change of the expected gripper
state (:meth:`TaskModel.grip_changes`), the phase may not run past the time centre of the first
component after that change (the demonstrations' hold: the hands at rest at the handle, or at the
end of the turn), nor less than ``model.grip_wait`` [s of the nominal task] past the change. So the
plan holds the hands where the demonstrations held them instead of moving on without the object
(and a release waits at the end of the turn, not at its first half).

While the task waits there, the change also waits for the hands to be at that hold (within 1 σ of
its component, ``m² ≤ 1``; after ``wait_timeout`` [s] the plain likelihood decides, so a hold that
cannot be reached does not deadlock the task; a pose model's welded hands also when their orientation is at
the release's: :attr:`ModelGripper.orientation_at_hold`, :mod:`teleassist.assistant.held`; a welded hand on a
turning object whose release wait timed out is released where it is, :meth:`ModelGripper.release_timed_out`
and ``Assistant._pose_wanted``, not carried holding into the retract), and an integral pull
``e_I ← e_I + dt / T_i (μ_hold − x)`` (``‖e_I‖ ≤ e_max``, fed through the stiffness, ``u += K e_I``)
moves the hands there against what the plan's spring alone cannot overcome (the valve's stiction
against the compliant end of the turn, where the demonstrations spread 80–100°). It decays over
``T_i`` once the change is made.

The pull is a stiction compensator, so it winds up only while the hands are held up and only as
far as they are from the hold (anti-windup, as for any integral action on a plant with static
friction: Åström & Hägglund, *Advanced PID Control*, 2006, §3.5; Armstrong-Hélouvry, Dupont &
Canudas de Wit 1994, Automatica 30: 1083–1138, on stick–slip under integral control):

* it integrates only while the hands approach the hold slower than they would close the distance
  ``d`` to it in ``approach_time`` τ (speed towards the hold below ``min(d / τ, approach_speed)``;
  a still hand always); once they are faster, the static friction is broken (kinetic friction is
  lower) and what was integrated to break it is more than it takes to go on: it bleeds off over
  ``T_i`` (kept, it carried the hands on past the hold with the whole break-away force: the valve
  wound on to 111.6° for a 90° target). With "still" (slower than half ``grasp_speed``) as the only
  criterion, the pull regulated the hand to creep at 1 cm/s towards the hold (valve_turn seed 4:
  2.5 s for the last 14°); the speed reference d / τ falls to zero at the hold, so the hand slows
  down as it arrives instead of being pushed on;
* it never pushes past the hold: it is dropped at once when the hands have passed the hold in the
  direction it pulls (``e_I · (μ_hold − x) ≤ 0``) or along the way they have travelled since the
  wait began, having moved towards it (``(x − x_0) · (μ_hold − x_0) > 0`` and
  ``(x − x_0) · (μ_hold − x) ≤ 0``: the pull may also have wound up across that way, towards a
  hold the hands cannot be at). (Its size is not capped by the distance to the
  hold: against stiction the spring set-point must go past the hold, e.g. 4 cm of pull for a hand
  1.7 cm short of it, valve_turn seed 0.) A hand that has passed the hold so (with a pull of at
  least 1 mm to drop) is as close to it as it can get along the way it moves, the rest of the
  distance being across (a hold the hand cannot be at exactly, e.g. off the rim of this valve):
  the awaited change may then be made, as at m² ≤ 1, instead of after ``wait_timeout``.

It goes on winding up while an engaged operator corrects: with the operator's variance of the task
files the operator's authority at the hold is ~0.01 (the model's plan is confident there), so the
person's correction cannot break the stiction itself; a pull frozen while the person steered left
valve_turn seed 3 stuck at 75.9° (14° short). The two rules above are what keep it from pushing on.
"""

from __future__ import annotations

import math

import numpy as np

from .model import TaskModel
from ._vec import norm as _norm

__all__ = ["ModelGripper"]


class ModelGripper:
    """The model's gripper state and the phase limit it imposes (mutable state of one run)."""

    def __init__(self, model: TaskModel) -> None:
        self.model = model
        self.changes, self.after = model.grip_changes()
        margin = model.grip_wait / model.duration
        self.limits = np.array([max(c + margin, min([m for m in model.time_mean if m > c], default=1.0)) for c in self.changes])
        after = [[k for k in range(model.n_components) if model.time_mean[k] > c] for c in self.changes]
        self.holds = np.array([min(ks, key=lambda k: model.time_mean[k]) if ks else -1 for ks in after], dtype=int)
        self.integral_time = 0.3  # T_i [s]
        # e_max 0.4 m and 3 s of patience: with 0.2 m / 1.5 s the valve's stiction held the hand at
        # 70-75° and the gripper opened 15° short (valve_turn seed 1, every mode); measured with
        # 0.4 m / 3 s: seeds 0-5 end at 86-90° (autonomous 0, 1, 2, 3; shared 1, 4, 5)
        self.integral_max = 0.4  # e_max [m]
        self.wait_timeout = 3.0  # [s]
        # τ [s] and its speed cap [m/s]: the pull winds up while the hands close the distance to the
        # hold slower than in τ (0.5 s: the demonstrations' holds last 0.4-0.5 s), at most 5 cm/s
        # (below the demonstrated turn's mean hand speed, ~7 cm/s: 90° of a 0.1 m rim in 2.2 s)
        self.approach_time = 0.5
        self.approach_speed = 0.05
        # a held hand that stalls short of the awaited release's hold (the valve's stiction at the end
        # of the turn) is pulled at once, not only once the phase has run to the limit: within
        # stall_lead [s of the nominal task] before the limit, a still held hand starts the pull
        # (valve_turn seed 1: stalled at 74.5° from 5.8 s, the phase at the limit only at 6.4 s)
        self.stall_lead = 0.5
        # the set-point winds up at least at pull_floor / T_i [m/s] (0.17 m/s): e/T_i alone, with the
        # hand 2.4 cm short, took 1.4 s to build the ~11 cm of pull that breaks the stiction
        # (valve_turn seed 1, K ≈ 43 1/s²); what is wound up at the break-away is the same, the
        # anti-windup rules below bleed and drop it as before. Only up to pull_floor_cap [m] (the
        # break-away of the valve's stiction needed ~0.11 m): beyond, e/T_i alone, as before; a
        # floor without it wound up to 0.3 m within 2 s against a hold the hand cannot reach (off the
        # rim, out of the demonstrated range: valve_turn out_of_range seed 7), and the arm chattered
        # at 5.9 N·m per tick pressing into the handle
        self.pull_floor = 0.05
        self.pull_floor_cap = 0.15
        self.reset()

    def reset(self) -> None:
        self.closed = False
        self.next = 0  # index of the next expected change not yet made
        self.e_I: np.ndarray | None = None  # integral pull towards the hold [m] (replaced, never written into)
        self._e_I_zero: np.ndarray | None = None  # the all-zero e_I the no-pull branch of pull() keeps (see there)
        self._zero_made: np.ndarray | None = None  # the zeros _bounded returned last
        self.waited = 0.0  # time spent at the phase limit [s]
        self.passed = False  # the hands passed the awaited hold in the direction of the pull
        # a pose model's held hands have reached the awaited release's orientation (set by the tick
        # every tick, teleassist.assistant.held): the hold is reached, no pull (False: positions decide)
        self.orientation_at_hold = False
        self._x_wait: np.ndarray | None = None  # the hands' positions when the wait began [m]
        self._e_wait: np.ndarray | None = None  # and their offset to the hold then [m]

    @property
    def phase_limit(self) -> float:
        """The phase the task may reach before the gripper has made its next change."""
        if self.next >= len(self.changes) or self.waited >= self.wait_timeout:
            return 1.0  # nothing awaited, or the hold could not be reached: the task goes on
        return float(min(1.0, self.limits[self.next]))

    def waiting(self, phase: float) -> bool:
        """The phase is held at the limit of the next change, which is not made yet."""
        return self.next < len(self.changes) and phase >= self.phase_limit - 1e-9

    def release_timed_out(self) -> bool:
        """Holding, the next change is a release, and its wait at the phase limit has timed out
        (``wait_timeout``): the hands could not reach the release's hold."""
        return self.closed and self.next < len(self.changes) and not bool(self.after[self.next]) and self.waited >= self.wait_timeout

    def at_hold(self, m2_hold: float) -> bool:
        """The hands are where the next change may be made: within 1 σ of its hold (``m2_hold``, the
        squared Mahalanobis distance; ∞: no hold), or its wait timed out, or the phase went past it,
        or (a pose model holding) the hands' orientation is at the release's (:attr:`orientation_at_hold`)."""
        return m2_hold <= 1.0 or math.isinf(m2_hold) or self.waited >= self.wait_timeout or self.passed or self.orientation_at_hold

    def holding_near_release(self, phase: float) -> bool:
        """Holding, the next change is a release, and the phase is within ``stall_lead`` of its
        limit: a still hand here is stalled short of the end of the turn."""
        return (
            self.closed
            and self.next < len(self.changes)
            and not bool(self.after[self.next])
            and self.waited < self.wait_timeout
            and phase >= self.phase_limit - self.stall_lead / self.model.duration - 1e-9
        )

    def pull(
        self,
        x: np.ndarray,
        phase: float,
        means: np.ndarray,
        precisions: np.ndarray,
        dt: float,
        hand_speed: float = 0.0,
        active: bool = True,
        velocity: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """The integral pull ``e_I`` [m] (D,) towards the awaited hold and the hands' squared
        Mahalanobis distance m² [σ²] to it (inf when none); one tick of ``dt`` [s].

        It integrates only while the hands are held up: slower than half ``grasp_speed`` [m/s]
        (``hand_speed``, the fastest hand's), or, given ``velocity`` (D,) [m/s], slower towards the
        hold than ``min(d / approach_time, approach_speed)`` (d [m] the distance to it); it bleeds off over ``T_i`` while they move
        and once they are at the hold (m² ≤ 1), and it is dropped once the hands are past the
        hold: no push past the hold. ``active`` False (the model yields to the operator): no pull, it
        decays. :attr:`orientation_at_hold` (a pose model's held hands at the release's orientation): the
        hold is reached, the pull is dropped (as once past the hold)."""
        if self.e_I is None:
            self.e_I = np.zeros_like(x)
        m2 = math.inf
        e = None
        if self.next < len(self.changes) and self.holds[self.next] >= 0:
            k = self.holds[self.next]
            e = means[k] - x
            m2 = float(e @ precisions[k] @ e)
        bleed = max(0.0, 1.0 - dt / self.integral_time)
        at_limit = self.waiting(phase)
        near = self.holding_near_release(phase)
        stalled = not at_limit and near and hand_speed < 0.5 * self.model.grasp_speed
        pulling = near and _norm(self.e_I) > 0.0  # a pull under way carries on
        if self.orientation_at_hold and e is not None:
            # the welded object is where the demonstrations let it go (its orientation): no push further
            if _norm(self.e_I) > 0.0 or self.e_I is not self._e_I_zero:
                self._zero_made = np.zeros_like(x)
                self.e_I = self._e_I_zero = self._zero_made
            if at_limit and self.waited < self.wait_timeout:
                self.waited += dt  # the wait's timeout runs on (the change is due now)
            return self.e_I, m2
        if active and (at_limit or stalled or pulling) and math.isfinite(m2) and m2 > 1.0 and self.waited < self.wait_timeout:
            if self._x_wait is None:
                self._x_wait = np.array(x, dtype=float)  # where the hands were when the wait began
                self._e_wait = np.array(e, dtype=float)
            still = hand_speed < 0.5 * self.model.grasp_speed
            if velocity is not None:
                d = _norm(e)
                towards = float(np.asarray(velocity) @ e) / max(d, 1e-12)
                still = still or towards < min(d / self.approach_time, self.approach_speed)
            if still:
                d = _norm(e)
                floor = self.pull_floor if _norm(self.e_I) < self.pull_floor_cap else 0.0
                self.e_I = self.e_I + (dt / self.integral_time) * e * max(1.0, floor / max(d, 1e-12))
            else:
                self.e_I = self.e_I * bleed  # broken free: the break-away force is not needed any more
            self.e_I = self._bounded(self.e_I, e, waiting=True, x=x)
            if at_limit:
                self.waited += dt
        elif self.e_I is self._e_I_zero:
            # no pull under way: e_I is the zero array _bounded made and stays it (0 · bleed = 0; with a
            # hold, 0 · e ≤ 0 is "past": zeros again): the numbers below, without their arithmetic
            if self.waited < self.wait_timeout:
                self.waited = 0.0
                self._x_wait = None
        else:
            self.e_I = self.e_I * bleed
            if e is not None:
                self.e_I = self._bounded(self.e_I, e)
                if self.e_I is self._zero_made:
                    self._e_I_zero = self.e_I
            if self.waited < self.wait_timeout:
                self.waited = 0.0
                self._x_wait = None
        return self.e_I, m2

    def _bounded(self, e_I: np.ndarray, e: np.ndarray, waiting: bool = False, x: np.ndarray | None = None) -> np.ndarray:
        """``e_I`` within ``integral_max`` [m], and zero once the hands are at or past the hold
        (``e`` = μ_hold − x [m]) in the direction it pulls, or (``waiting``, ``x`` the hands'
        positions) along the way they have travelled since the wait began."""
        past = float(e_I @ e) <= 0.0
        if waiting and x is not None and self._x_wait is not None:
            travel = x - self._x_wait
            towards = float(travel @ self._e_wait) > 0.0  # it did move towards the hold
            if towards and _norm(travel) > 1e-3 and float(travel @ e) <= 0.0:
                past = True  # the hold's projection on the way the hands move is behind them
        if past:
            if waiting and _norm(e_I) > 1e-3:
                self.passed = True  # as close to the hold as the hands get along their way
            self._zero_made = np.zeros_like(e_I)
            return self._zero_made
        n = _norm(e_I)
        if n > self.integral_max:
            e_I = e_I * (self.integral_max / n)
        return e_I

    def update(self, wanted: bool | None, hand_speed: float, m2_hold: float = 0.0) -> bool:
        """One tick: ``wanted`` is the model's expected state where the hands are (None: far from
        the demonstrations, keep the state), ``hand_speed`` the fastest hand's speed [m/s],
        ``m2_hold`` the distance to the next change's hold from :meth:`pull` (inf: none).
        Returns the gripper state (True closed)."""
        at_hold = self.at_hold(m2_hold)
        if wanted is not None and wanted != self.closed and hand_speed <= self.model.grasp_speed and at_hold:
            self.closed = wanted
        return self._advance()

    def follow(self, state: bool) -> bool:
        """Take the operator's gripper state (the model yields to the operator)."""
        self.closed = bool(state)
        return self._advance()

    def state(self) -> tuple:
        """The gripper's state, for :meth:`restore` (an operator's close that may not take)."""
        return (self.closed, self.next, self.waited, self.passed, self._x_wait, self._e_wait)

    def restore(self, state: tuple) -> None:
        """Back to a :meth:`state`: the change followed since was not made (the close did not take)."""
        self.closed, self.next, self.waited, self.passed, self._x_wait, self._e_wait = state

    def _advance(self) -> bool:
        """A change the task was waiting for is made (or the task's phase went past it anyway): on
        to the next one, its wait started afresh. Returns the gripper state."""
        while self.next < len(self.changes) and bool(self.after[self.next]) == self.closed:
            self.next += 1
            self.waited = 0.0
            self.passed = False
            self._x_wait = None
        return self.closed
