"""The operator's command as a Gaussian over the hands' acceleration, N(u_op, Σ_op).

``u_op = K_op (p_op − x) + D_op (v_op − ẋ)`` drives the hands to the commanded pose through the
teleoperation impedance (:func:`teleassist.control.sharing.operator_acceleration`);
``Σ_op = σ² I + K_op C K_opᵀ``: the task's trust in the operator plus the command's own position
covariance ``C`` [m²] mapped to accelerations.

:class:`OperatorReader` is the assistant's side of the master device, one tick at a time: the clutch
(``command.engaged``; released = no input, told apart from a link that is down), indexing (an
``"indexed"`` hand's target is its pose at clutch press plus the device's displacement since), rate
mode (a ``"rate"`` hand's velocity integrated into a target from its pose at clutch press) and the
reading of a device held still while engaged.

**A resting device is weak evidence, not a command to stop the task.** A person who holds the device
still has, most of the time, nothing to correct: they watch. Reading that stillness as "hold the hand
here" (a confident u_op towards a static target) makes a watching operator drag the robot back. So
once every hand's device has stayed within ``rest_radius`` [m] for ``rest_time`` [s], the rest level
ρ rises from 0 to 1 over ``rest_ramp`` [s] and the operator's covariance grows to
``Σ_op (1 + (rest_gain − 1) ρ)``: in the product of Gaussians the authority Λ = Σ̂_u (Σ̂_u + Σ_op)⁻¹
falls towards 0 and the model carries on. In shared mode the index of indexed/rate hands also
follows the hand while at rest (time constant ``reindex_time`` [s]): when the person moves again,
the motion is read from where the robot is now, so nothing jumps. The moment the device leaves the
rest ball ρ falls back to 0 within ``rest_release`` [s] and the operator's vote is whole again. In
teleoperation there is nobody else: a still device means "hold here" and is read as such
(the rest level is computed but has no effect there since u = u_op).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .._kept import Kept
from ._kernels import HAVE_KERNEL, command_filter
from ..control.sharing import operator_acceleration
from ..errors import InputError

__all__ = ["OperatorInput", "OperatorReader", "operator_input"]

_and_reduce, _add_reduce, _max_reduce = np.logical_and.reduce, np.add.reduce, np.maximum.reduce
_F64 = np.dtype(np.float64)


@dataclass(frozen=True)
class OperatorInput:
    """One tick's operator input: ``u`` (D,) [m/s²] and ``Sigma`` (D, D) [(m/s²)²], or both
    ``None`` when there is none (link down, no hands, a bad command); ``position`` (D,) [m] the
    commanded positions; ``grasp`` hand → request; ``link_up`` a command arrived; ``engaged`` its
    clutch was held; ``rest`` the rest level ρ ∈ [0, 1] of the device (see the module docstring)."""

    u: np.ndarray | None = None
    Sigma: np.ndarray | None = None
    position: np.ndarray | None = None
    grasp: dict[str, bool] = field(default_factory=dict)
    link_up: bool = False
    engaged: bool = False
    rest: float = 0.0
    velocity: np.ndarray | None = None  # (D,) [m/s] the device's commanded velocity (goal inference)
    # per hand, the commanded orientation (3, 3) in the world (after indexing), or None (none given)
    rotation: tuple | None = None


NONE = OperatorInput()


def operator_input(
    command: Any,
    zeta: np.ndarray,
    hands: Sequence[str],
    K_op: np.ndarray,
    D_op: np.ndarray,
    operator_variance: float,
) -> OperatorInput:
    """(u_op, Σ_op, grasp flags) from an operator command (``None`` = link down).

    ``zeta`` = [x; ẋ] (2D,) the measured hand state [m, m/s]; a hand the command does not drive is
    held where it is.
    """
    if command is None:
        return NONE
    cmd_hands = getattr(command, "hands", None)
    if not cmd_hands:
        return NONE
    H = len(hands)
    D = 3 * H
    p = np.empty(D)
    v = np.empty(D)
    grasp = {}
    for i, h in enumerate(hands):
        hc = cmd_hands.get(h)
        if hc is None:  # the operator does not drive this hand: hold where it is
            p[3 * i : 3 * i + 3] = zeta[3 * i : 3 * i + 3]
            v[3 * i : 3 * i + 3] = 0.0
            continue
        p[3 * i : 3 * i + 3] = hc.position
        vel = getattr(hc, "velocity", None)
        v[3 * i : 3 * i + 3] = 0.0 if vel is None else vel
        g = getattr(hc, "grasp", None)
        if g is not None:
            grasp[h] = bool(g)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        return NONE  # never pass a bad command on: treat as link down
    u_op = operator_acceleration(p, v, zeta[:D], zeta[D:], K_op, D_op)
    Sigma = operator_variance * np.eye(D)
    cov = getattr(command, "covariance", None)
    if isinstance(cov, Mapping):
        cov = np.stack([np.asarray(cov[h], float) if h in cov else np.zeros((3, 3)) for h in hands])
    if cov is not None:
        C = np.asarray(cov, dtype=float)
        if C.ndim == 0:
            C = float(C) * np.eye(D)
        elif C.shape == (H, 3, 3):
            C = _block_diag(C)
        if C.shape == (D, D) and np.all(np.isfinite(C)):
            Sigma = Sigma + K_op @ C @ K_op.T
    return OperatorInput(u_op, Sigma, p.copy(), grasp, True, bool(getattr(command, "engaged", True)), velocity=v.copy())


class OperatorReader:
    """The master device as the assistant reads it, one control tick at a time (mutable state).

    Args:
        hands: the model's hand names (the order of the D = 3H rows).
        control_dt: tick period [s].
        rest_radius: [m] a device whose every hand stays within this ball is still.
        rest_time: [s] still for this long → at rest (0.3 s: longer than the pauses inside a
            submovement sequence, shorter than a person's watching).
        rest_ramp: [s] the rest level rises from 0 to 1 over this time.
        rest_release: [s] it falls back to 0 within this time once the device moves.
        rest_gain: Σ_op multiplier at full rest (1: a still device is read like a moving one).
        reindex: let the index of indexed/rate hands follow the hand at rest (shared mode).
        reindex_time: [s] time constant of that.
        filter_hz: [Hz] corner frequency f_c of the command filter (0: off): the commanded
            positions and velocities (after indexing) pass two first-order low-pass stages, each
            with time constant τ = 1/(2π f_c) (a critically damped second-order filter, gain
            1/(1 + (f/f_c)²), delay 2τ at low frequency), reset to the command at each clutch press
            or link return. A person's voluntary motion lies below ~3 Hz, physiological tremor at
            8–12 Hz and a device's sensor noise at every tick: the default 8 Hz keeps the first
            (−3 dB at 5.1 Hz, 40 ms delay), divides a 10 Hz tremor by 2.6 and a 1 kHz white
            noise's per-tick step by ~100 (see :meth:`_filter`).
    """

    def __init__(
        self,
        hands: Sequence[str],
        control_dt: float,
        *,
        rest_radius: float = 0.01,
        rest_time: float = 0.3,
        rest_ramp: float = 0.2,
        rest_release: float = 0.05,
        rest_gain: float = 1e4,
        reindex: bool = False,
        reindex_time: float = 0.2,
        filter_hz: float = 8.0,
    ) -> None:
        self.hands = tuple(hands)
        self.dt = float(control_dt)
        self.rest_radius, self.rest_time, self.rest_ramp = float(rest_radius), float(rest_time), float(rest_ramp)
        self.rest_release, self.rest_gain = float(rest_release), float(rest_gain)
        self.reindex, self.reindex_time = bool(reindex), float(reindex_time)
        f_c = float(filter_hz)
        if not (math.isfinite(f_c) and f_c >= 0.0):
            raise InputError(f"filter_hz: expected a finite number >= 0 Hz (0: off), got {filter_hz!r}")
        self.filter_hz = f_c
        # each stage's gain per tick: the exact discretisation of dy/dt = (u − y)/τ for u held over a tick
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * f_c * self.dt) if f_c > 0 else 1.0
        self.reset()

    def reset(self) -> None:
        H = len(self.hands)
        self.engaged = False
        self.device = np.zeros((H, 3))  # device coordinates [m] (rate hands: integrated velocity)
        self.device_anchor = np.zeros((H, 3))  # device at clutch press
        self.hand_anchor = np.zeros((H, 3))  # hand at clutch press (the index)
        # orientation index: the device's and the hand's orientations when the device's first
        # orientation after a clutch press arrived (None: not yet)
        self.device_rot_anchor: list = [None] * H
        self.hand_rot_anchor: list = [None] * H
        self._rest_centre: np.ndarray | None = None
        self._still = 0.0
        self.rest = 0.0
        self.target: np.ndarray | None = None  # last commanded positions (D,) [m]
        self._stages: np.ndarray | None = None  # (2, 2D) the command filter's two stages over [p; v]
        self._eye: np.ndarray | None = None  # (D, D) identity (read)
        self._cov_kept = Kept(_command_covariance)  # Σ_op before the rest level (_command_covariance)

    def read(
        self,
        command: Any,
        zeta: np.ndarray,
        K_op: np.ndarray,
        D_op: np.ndarray,
        operator_variance: float,
        hand_rotations: Sequence[np.ndarray] | None = None,
    ) -> OperatorInput:
        """(u_op, Σ_op, grasp flags, link/clutch state) from this tick's command (``None``: link down).

        ``zeta`` = [x; ẋ] (2D,) the measured hand state [m, m/s]. A hand the command does not drive
        is held where it is. A link that comes back counts as a new clutch press (the index is set
        again, so nothing jumps). ``hand_rotations``: the hands' measured orientations (H × (3, 3),
        world), needed to index an ``"indexed"`` hand's orientation; the commanded orientations are
        in ``rotation`` of the result (:meth:`_rotations`).
        """
        if command is None or not getattr(command, "hands", None):
            self.engaged = False
            self.rest, self._still, self._rest_centre = 0.0, 0.0, None
            return OperatorInput(link_up=command is not None)
        if not getattr(command, "engaged", True):
            self.engaged = False
            self.rest, self._still, self._rest_centre = 0.0, 0.0, None
            return OperatorInput(link_up=True, engaged=False)
        H = len(self.hands)
        D = 3 * H
        x = zeta[:D].reshape(H, 3)
        press = not self.engaged
        p = np.empty((H, 3))
        v = np.empty((H, 3))
        relative = np.zeros(H, dtype=bool)
        grasp = {}
        for i, h in enumerate(self.hands):
            hc = command.hands.get(h)
            if hc is None:
                p[i], v[i] = x[i], 0.0
                continue
            mode = getattr(hc, "mode", "absolute")
            vel = getattr(hc, "velocity", None)
            v[i] = 0.0 if vel is None else vel
            if mode == "rate":
                self.device[i] = self.device[i] + self.dt * v[i] if not press else self.device[i]
            else:
                self.device[i] = hc.position
            if mode == "absolute":
                p[i] = self.device[i]
            else:
                relative[i] = True
                if press:
                    self.device_anchor[i], self.hand_anchor[i] = self.device[i], x[i]
                p[i] = self.hand_anchor[i] + self.device[i] - self.device_anchor[i]
            g = getattr(hc, "grasp", None)
            if g is not None:
                grasp[h] = bool(g)
        self.engaged = True
        if not (_and_reduce(np.isfinite(p), None) and _and_reduce(np.isfinite(v), None)):  # (np.all, without its wrapper)
            return OperatorInput(link_up=True, engaged=True)  # never pass a bad command on
        self._update_rest(press)
        if self.reindex and self.rest > 0 and any(relative.tolist()):
            gain = min(1.0, self.rest * self.dt / self.reindex_time)
            self.hand_anchor[relative] += gain * (x[relative] - p[relative])
            p[relative] = self.hand_anchor[relative] + self.device[relative] - self.device_anchor[relative]
        p, v = self._filter(p.reshape(D), v.reshape(D), press)
        u_op = _drive(p, v, zeta, K_op, D_op)
        eye = self._eye
        if eye is None or eye.shape[0] != D:
            eye = self._eye = np.eye(D)  # (read only here: Sigma below is a new array)
        cov = getattr(command, "covariance", None)
        if isinstance(cov, Mapping):
            Sigma = self._command_covariance(cov, K_op, operator_variance, eye)
        else:
            Sigma = operator_variance * eye
        Sigma = Sigma * (1.0 + (self.rest_gain - 1.0) * self.rest)
        self.target = p.copy()
        rotation = self._rotations(command, press, hand_rotations)
        return OperatorInput(u_op, Sigma, p.copy(), grasp, True, True, self.rest, v.copy(), rotation)

    def _command_covariance(self, cov: Mapping, K_op: np.ndarray, operator_variance: float, eye: np.ndarray) -> np.ndarray:
        """Σ_op before the rest level [(m/s²)²]: ``operator_variance I + K_op C K_opᵀ`` with C the
        command's per-hand position covariances (D, D) [m²] block-diagonal (a non-finite C: the
        variance alone). Computed again only when its inputs' bits change (a device's covariances
        stay the same for whole messages: ~45 µs a tick in situ; :class:`teleassist._kept.Kept`),
        else the kept result (read-only: ``read`` multiplies it into a new array)."""
        mats = tuple(np.asarray(cov[h], float) if h in cov else None for h in self.hands)
        return self._cov_kept(float(operator_variance), K_op, eye, *mats)

    def _filter(self, p: np.ndarray, v: np.ndarray, press: bool) -> tuple[np.ndarray, np.ndarray]:
        """The command filter (``filter_hz``) on the commanded positions ``p`` and velocities ``v``.

        Why: in teleoperation the command goes straight into the hands' spring, u_op = K_op (p − x)
        + D_op (v − ẋ), with K_op = 1000 N/m on Talos: a device's position noise of 1 cm at every
        tick is a 10 N step of the commanded force at every tick, and the torque follows (the
        scripted operator with 1 cm noise and 4 mm tremor: torque steps up to 12 N·m). Both stages
        start at the command on a clutch press or a link's return, so a press is no step; the
        same filter acts on p and v, so a v that is p's derivative stays its derivative.
        """
        if self.filter_hz <= 0:
            return p, v
        s = self._stages
        if (HAVE_KERNEL and not press and s is not None and s.shape[1] == 2 * p.shape[0]
                and p.dtype == _F64 and v.dtype == _F64 and s.dtype == _F64):
            # the same stage updates in one compiled call (teleassist.assistant._kernels, bit for bit)
            fits, p_f, v_f = command_filter(p, v, s, self._alpha)
            if fits:
                return p_f, v_f
        z = np.concatenate([p, v])
        if press or self._stages is None or self._stages.shape[1] != z.shape[0]:
            self._stages = np.stack([z, z])
        else:
            s = self._stages
            s[0] += self._alpha * (z - s[0])
            s[1] += self._alpha * (s[0] - s[1])
        D = p.shape[0]
        out = self._stages[1]
        return out[:D].copy(), out[D:].copy()

    def _rotations(self, command: Any, press: bool, hand_rotations: Sequence[np.ndarray] | None) -> tuple | None:
        """Per hand, the orientation (3, 3) the command asks for, or None (no rotation given, rate
        mode, or an indexed hand whose measured orientation is unknown): ``"absolute"``: the
        device's; ``"indexed"``: the hand's orientation at the first orientation after the press,
        turned by the device's rotation since then, in world axes, ``R_dev R_dev,0ᵀ R_hand,0``."""
        out = []
        for i, h in enumerate(self.hands):
            hc = command.hands.get(h)
            R = None if hc is None else getattr(hc, "rotation", None)
            mode = "absolute" if hc is None else getattr(hc, "mode", "absolute")
            if press or R is None:
                self.device_rot_anchor[i] = self.hand_rot_anchor[i] = None
            if R is None or mode == "rate":
                out.append(None)
            elif mode == "absolute":
                out.append(np.asarray(R, float))
            elif hand_rotations is None:
                out.append(None)
            else:
                if self.device_rot_anchor[i] is None:
                    self.device_rot_anchor[i] = np.asarray(R, float).copy()
                    self.hand_rot_anchor[i] = np.asarray(hand_rotations[i], float).copy()
                out.append(np.asarray(R, float) @ self.device_rot_anchor[i].T @ self.hand_rot_anchor[i])
        return None if all(r is None for r in out) else tuple(out)

    def _update_rest(self, press: bool) -> None:
        """Rest level ρ from the device's stillness (its own coordinates, not the target)."""
        dev = self.device
        if press or self._rest_centre is None or _max_row_norm(dev - self._rest_centre) > self.rest_radius:
            self._rest_centre = dev.copy()
            self._still = 0.0
        else:
            self._still += self.dt
        goal = 0.0 if self.rest_ramp <= 0 else min(1.0, max(0.0, (self._still - self.rest_time) / self.rest_ramp))
        if self.rest_ramp <= 0 and self._still >= self.rest_time:
            goal = 1.0
        drop = 1.0 if self.rest_release <= 0 else self.dt / self.rest_release
        self.rest = goal if goal >= self.rest else max(goal, self.rest - drop)


def _max_row_norm(d: np.ndarray) -> float:
    """max_h ‖d_h‖ of the rows of ``d`` (H, 3): what ``np.max(np.linalg.norm(d, axis=1))`` computes
    (the square root of each row's sum of squares, then the largest; NaN propagates), without
    their Python wrappers."""
    return _max_reduce(np.sqrt(_add_reduce(d * d, 1)), None)


def _drive(p: np.ndarray, v: np.ndarray, zeta: np.ndarray, K_op: np.ndarray, D_op: np.ndarray) -> np.ndarray:
    """``u_op = K_op (p − x) + D_op (v − ẋ)`` [m/s²] for the reader's filtered command (p, v) (D,)
    [m, m/s], already checked finite, and the measured ``zeta`` = [x; ẋ] (2D,): the numbers of
    :func:`~teleassist.control.sharing.operator_acceleration`, whose four vector checks are here one
    finiteness test of ``zeta`` (a non-finite one, or gains that are not (D, D) float64 matrices: that
    function itself, with its checks and errors)."""
    D = p.shape[0]
    if (type(K_op) is np.ndarray and type(D_op) is np.ndarray and K_op.shape == (D, D) and D_op.shape == (D, D)
            and K_op.dtype == np.float64 and D_op.dtype == np.float64 and zeta.shape == (2 * D,)
            and _and_reduce(np.isfinite(zeta), None)):
        return K_op @ (p - zeta[:D]) + D_op @ (v - zeta[D:])
    return operator_acceleration(p, v, zeta[:D], zeta[D:], K_op, D_op)


def _command_covariance(operator_variance: float, K_op: np.ndarray, eye: np.ndarray, *mats: np.ndarray | None) -> np.ndarray:
    """``operator_variance I + K_op C K_opᵀ`` [(m/s²)²], C = blockdiag(mats) [m²] (a hand's None: 0;
    a non-finite C: the variance alone)."""
    Sigma = operator_variance * eye
    C = _block_diag(np.stack([np.zeros((3, 3)) if m is None else m for m in mats]))
    if np.all(np.isfinite(C)):
        Sigma = Sigma + K_op @ C @ K_op.T
    return Sigma


def _block_diag(C: np.ndarray) -> np.ndarray:
    H = C.shape[0]
    out = np.zeros((3 * H, 3 * H))
    for i in range(H):
        out[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = C[i]
    return out
