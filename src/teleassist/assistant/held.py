"""A pose model's hands on a held object (issue 14): when a welded hand has reached the release.

With the handle grasped as a 6-D weld (``[object] grasp = "weld"``) the hand's orientation *is* the
held object's: a valve's wheel turns exactly as the wrist does. The model's gripper waits for the
hands at the release's hold (:class:`~teleassist.assistant.gripper.ModelGripper`: within 1 σ of the
first component after the release, judged on the positions of the model's *position marginal*, and an
integral pull ``e_I`` moves them there against the valve's stiction). In a scene away from the
demonstrated ones the product over the frames of those position Gaussians lies farther along the
object's path than where the demonstrations let go *in the object's own frame*: the robot frame's view
(the demonstrations' end points in the robot's coordinates) pulls it along the rim. Measured, valve_turn_pose
plain seeds (the release hold, the valve's angle of its world mean): nominal 9, 104.4° (valve frame's
own view 94.4°, robot frame's 112.2°); out_of_range 4, 109.2° (94.4°, 123.8°). The pull then drags the
welded wheel there for up to the wait's 3 s (autonomous nominal 9: from 85° to 104.3° at ~7°/s, released
at 105.5°; shared out_of_range 4: 97° → 109.4° → 114.6°), against the plan's own rotational spring, whose
target (the pose model's product on the manifold, where the orientation's robot-frame view is wide) is
the release's orientation turned by 96.3° / 96.4° from the grasp.

So, for a pose model whose gripper holds and waits for a release, the hold is also reached when each
hand's *orientation* is there (:func:`rotation_errors`: within 1 σ per dimension of the hold component's
orientation, its world Gaussian on S³), or has gone past it (its error to the hold's orientation has
turned against the error it had when the hold was first awaited, :class:`ReleaseOrientation`): the
gripper then stops pulling and the release may be made. (A close keeps waiting for positions *and*
orientation, :meth:`Assistant._hold_rotation_m2`: there the hand must be where the handle is.)

**Leaving a welded object** (:class:`WeldLeave`, shared mode, the gripper closed): does the operator
command the hands *away* from what they hold (to release and go) rather than move it? Its thresholds
are the task file's ``[sharing]`` keys ``weld_leave_distance`` and ``weld_on_plane`` [m] (scaled to the
held object: this valve's handle moves in a plane, its rim 0.10 m in radius, the demonstrations'
pre-grasp and retract 0.08 m off that plane) and ``weld_leave_trust`` (:class:`WeldLeave`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["ReleaseOrientation", "WeldLeave", "held_centres", "rotation_errors", "turn_with_held"]

_S3 = None  # teleassist.manifold.S3(), made at the first call (the module imports without the manifold room)


def _s3():
    global _S3
    if _S3 is None:
        from ..manifold import S3

        _S3 = S3()
    return _S3


def rotation_errors(comp, q: np.ndarray, n_hands: int) -> tuple[float, np.ndarray]:
    """The hands' orientations ``q`` (4H,) (unit quaternions x, y, z, w) against a pose component's
    world Gaussian ``comp`` (``.mean`` (13H,), ``.cov`` (12H, 12H)): the largest over the hands of the
    squared Mahalanobis distance per dimension eᵀ Σ_rot⁻¹ e / 3, and the errors e = Log_μ(q) (H, 3)
    [rad, world rotation vectors from the component's orientation to the hand's]."""
    s3 = _s3()
    worst = 0.0
    errors = np.empty((int(n_hands), 3))
    for i in range(int(n_hands)):
        mu = comp.mean[7 * i + 3 : 7 * i + 7]
        e = s3.log(mu, q[4 * i : 4 * i + 4])
        C = comp.cov[6 * i + 3 : 6 * i + 6, 6 * i + 3 : 6 * i + 6]
        worst = max(worst, float(e @ np.linalg.solve(C, e)) / 3.0)
        errors[i] = e
    return worst, errors


class ReleaseOrientation:
    """Whether a welded hand's orientation has reached the awaited release's hold (module docstring).

    One per run (:meth:`reset`); :meth:`update` once per tick while the gripper holds and its next
    change is a release, :meth:`clear` otherwise."""

    #: the hold's orientation is reached within this many σ per dimension (squared: m² ≤ REACHED²)
    REACHED = 1.0

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._key = None  # (gripper change index) the errors at the wait's start belong to
        self._e0: np.ndarray | None = None  # (H, 3) [rad] the errors when the hold was first awaited
        self.reached = False

    def clear(self) -> bool:
        """No release awaited with the object held: nothing reached."""
        self._key, self._e0, self.reached = None, None, False
        return False

    def update(self, key, comp, q: np.ndarray, n_hands: int) -> bool:
        """The hands' orientations ``q`` (4H,) against the hold component ``comp`` of the change
        ``key`` (the gripper's change index): reached when m² ≤ ``REACHED``² per dimension, or once
        every hand's error e has turned against its error at the first tick of this wait
        (e · e₀ ≤ 0: past the hold's orientation along the way the object turns); once reached, it
        stays so until the wait ends (:meth:`clear`, another ``key``)."""
        if self._key != key or self._e0 is None:
            self._key, self._e0, self.reached = key, None, False
        if self.reached:
            return True  # kept for the rest of this wait (a hand at rest on the hold's 1 σ edge does not flicker)
        m2, e = rotation_errors(comp, q, n_hands)
        if self._e0 is None:  # the wait's first tick: its errors are e₀
            self._e0 = e
        passed = bool(np.all(np.einsum("hi,hi->h", e, self._e0) <= 0.0))
        self.reached = m2 <= self.REACHED**2 or passed
        return self.reached


#: defaults of the task file's ``[sharing]`` keys (valve_turn_pose's values, measured on its valve; :class:`WeldLeave`)
WELD_LEAVE_DISTANCE = 0.04
WELD_ON_PLANE = 0.02
WELD_LEAVE_TRUST = 1e4


@dataclass(frozen=True)
class WeldLeave:
    """When a command leaves a welded object instead of moving it (shared mode, a pose model, the
    gripper closed; :meth:`leaving`), and how little say the operator keeps over the object then.

    Attributes (each the task file's ``[sharing]`` key named first):
        distance: ``weld_leave_distance`` [m]: a command this far off the plane the held object moves
            in (n̂, :meth:`Assistant._held_axes`) may be a leave. Scale: between how far off that plane
            an operator's hand strays while it turns the object and where the task goes without it
            (this valve: 0.04 m, measured on valve_turn_pose shared, session 16, plain seeds: the person's
            device on its way back to the pre-grasp 6–9 cm off the valve's plane (noisy_delayed 2 and 5,
            out_of_range 0; the standoff is 8 cm); the 120-deg person turning up to 2.4 cm off it on the
            retract's side (other_intent 3: a 2 cm rule took it for a leave and the valve was released at
            90 deg) and 2.9 cm on the other). A larger object, a larger standoff: larger.
        on_plane: ``weld_on_plane`` [m]: the model's components farther than this from that plane are off
            it (not on the object's path: the pre-grasp, the retract; this valve's lie 2–14 cm off, the
            release hold and the turn within 1 cm). Below ``distance``.
        trust: ``weld_leave_trust`` (≥ 1, no unit): while the operator leaves, its Σ_op is multiplied by
            this, so its authority over the held object, Λ = Σ̂ (Σ̂ + Σ_op)⁻¹, falls to ~1/trust of
            itself (through the tick's 50 ms trust low-pass).

    Invalid values: :class:`~teleassist.errors.InputError`."""

    distance: float = WELD_LEAVE_DISTANCE
    on_plane: float = WELD_ON_PLANE
    trust: float = WELD_LEAVE_TRUST

    def __post_init__(self) -> None:
        for name, v in (("weld_leave_distance", self.distance), ("weld_on_plane", self.on_plane), ("weld_leave_trust", self.trust)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{name}: expected a finite number, got {v!r}")
        if not self.distance > 0:
            raise InputError(f"weld_leave_distance: expected > 0 m, got {self.distance!r}")
        if not 0 <= self.on_plane < self.distance:
            raise InputError(f"weld_on_plane: expected 0 <= weld_on_plane < weld_leave_distance ({self.distance} m), got {self.on_plane!r}")
        if not self.trust >= 1:
            raise InputError(f"weld_leave_trust: expected >= 1 (a factor on the operator's variance), got {self.trust!r}")

    def leaving(self, x_op: np.ndarray, x: np.ndarray, means: np.ndarray, precisions: np.ndarray,
                axes: np.ndarray, grip: np.ndarray) -> bool:
        """Does the operator command the hands *away* from the welded object (to release and go,
        e.g. to the retract or back to the pre-grasp) rather than move it (turn further or less)?

        True when, for a hand whose held object moves in a plane (its normal n̂ a row of ``axes``
        (H, 3), NaN rows: none), the commanded position ``x_op`` (D,) [m] is more than ``distance``
        off that plane through the hand ``x`` (D,) [m], *and* the component that explains it best
        (least Mahalanobis distance, ``means`` (K, D) [m], ``precisions`` (K, D, D) [1/m²], every
        phase) is one in which the demonstrations had the gripper open (``grip`` (K,) bool: closed)
        *and* were themselves off the plane (``on_plane``) on the command's side (the pre-grasp, the
        retract, the way home; not the release hold nor the approach's last point, which lie on the
        plane where the object is): the command is where the task goes without the object, not where
        the object can go. (A push along the object's path, past the demonstrated turn or short of
        it, stays near the plane and nearest a component on it: the yield's case.) Why: through a
        6-D weld the operator's pull off the plane turns the wheel through the wrist (session 15,
        valve_turn_pose shared: in 13 of 18 failures the valve was dragged back by a person who went
        for the pre-grasp or the release); a point grasp passes no moment and the same pull does not
        turn it."""
        away = np.zeros(means.shape[0], dtype=bool)  # open-gripper components off the plane, on the command's side
        for i in range(axes.shape[0]):
            n = axes[i]
            if n[0] != n[0]:
                continue
            s = float(n @ (x_op[3 * i : 3 * i + 3] - x[3 * i : 3 * i + 3]))
            if abs(s) <= self.distance:
                continue
            s_k = (means[:, 3 * i : 3 * i + 3] - x[3 * i : 3 * i + 3]) @ n
            away |= ~grip & (np.abs(s_k) > self.on_plane) & (s_k * s > 0.0)
        if not away.any():
            return False
        diff = x_op[None, :] - means
        m2 = np.einsum("ki,kij,kj->k", diff, precisions, diff)
        return bool(away[int(np.argmin(m2))])


def held_centres(means: np.ndarray, grip: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Per hand, the centre c (H, 3) [m, world] about which its held object turns (NaN rows: none):
    the least-squares circle (Kåsa's algebraic fit) through the positions of the components in which
    the hand grips (``means`` (K, D) [m], ``grip`` (K,) bool), in the plane normal to the hand's n̂
    (a row of ``axes`` (H, 3), :meth:`Assistant._held_axes`; NaN: no plane, no centre). A valve's
    handle moves on its rim: c is the wheel's centre (on the valve's axis, in the handle's plane). A
    path that does not bend (collinear positions) has no centre (NaN)."""
    H = axes.shape[0]
    out = np.full((H, 3), np.nan)
    for i in range(H):
        n = axes[i]
        if not np.all(np.isfinite(n)):
            continue
        P = means[grip, 3 * i : 3 * i + 3]
        if P.shape[0] < 3:
            continue
        o = P.mean(axis=0)
        e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        a, b = (P - o) @ e1, (P - o) @ e2
        # (a - a0)² + (b - b0)² = r²  ⇔  2 a0 a + 2 b0 b + (r² - a0² - b0²) = a² + b²
        A = np.stack([2.0 * a, 2.0 * b, np.ones_like(a)], axis=1)
        sol, _, rank, _ = np.linalg.lstsq(A, a * a + b * b, rcond=None)
        if rank < 3:
            continue
        out[i] = o + sol[0] * e1 + sol[1] * e2
    return out


def turn_with_held(x: np.ndarray, xd: np.ndarray, u: np.ndarray, centres: np.ndarray, axes: np.ndarray):
    """The rotation of hands welded to an object that turns about a fixed axis (n̂ through c), implied
    by their positions' motion: per hand, with r = x − c across the axis (r⊥ = r − (n̂·r) n̂), the
    angular velocity ω = n̂ (n̂·(r⊥ × ẋ)) / |r⊥|² [rad/s] and angular acceleration
    α = n̂ (n̂·(r⊥ × u)) / |r⊥|² [rad/s²] of a rigid body turning about that axis as the hand's point
    moves at ẋ with the commanded acceleration u (the tangential parts only). ``x``, ``xd``, ``u``
    (3H,) [m, m/s, m/s²]; ``centres``, ``axes`` (H, 3) (:func:`held_centres`,
    :meth:`Assistant._held_axes`). Returns (ω, α), each (3H,); zero for a hand without a centre."""
    H = axes.shape[0]
    w = np.zeros(3 * H)
    a = np.zeros(3 * H)
    for i in range(H):
        n, c = axes[i], centres[i]
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(c))):
            continue
        sl = slice(3 * i, 3 * i + 3)
        r = x[sl] - c
        r = r - float(n @ r) * n
        rho2 = float(r @ r)
        if rho2 < 1e-6:  # the hand on the axis: no lever
            continue
        w[sl] = n * (float(n @ np.cross(r, xd[sl])) / rho2)
        a[sl] = n * (float(n @ np.cross(r, u[sl])) / rho2)
    return w, a
