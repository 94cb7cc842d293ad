"""Metrics of a run's log shared by every task: force, torque, QP health and the operator's workload.

Workload, as a person would feel it (all from the log, so they work for a simulated, a recorded or a
live UDP device alike):

* ``device_path`` [m]: length of the path of the master device (``cmd_pos``, its own coordinates; a
  rate-mode hand counts the displacement it commands, ∫‖v‖ dt), low-passed by a 0.1 s moving average
  first (sensor noise and tremor above ~10 Hz are not work), summed over hands, while the link is up.
* ``engaged_time`` [s]: how long the clutch / dead-man switch was held (``engaged``).
* ``submovements``: corrective submovements counted *from the device signal*: onsets where the device
  speed (0.1 s centred differences of the smoothed path) rises above 0.03 m/s after having fallen
  below 0.01 m/s. (A simulated person's own count is ``submovements_launched``, from the log header.)
* ``authority_share`` [m/s]: ``∫ ‖Λ u_op‖ dt``, the operator's share of the executed hand
  acceleration (all of it in teleoperation). It is *not* the operator's work: it is the authority
  weight times whatever the operator commanded (formerly called "operator effort").
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["closes", "common_metrics", "grasp_orientation_errors", "grasp_swing_errors", "joint_limit_margins", "wrist_joints", "workload_metrics",
           "wilson_interval"]

_SMOOTH = 0.1  # [s] moving average of the device signal
_V_ON, _V_OFF = 0.03, 0.01  # [m/s] submovement onset / rest speeds


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a success rate ``successes / n``, as fractions."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (float(max(0.0, centre - half)), float(min(1.0, centre + half)))


def _moving_average(x: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average of (N, ...) over ``w`` samples (edges: the shorter window)."""
    if w <= 1 or x.shape[0] < 2:
        return x
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    n = x.shape[0]
    lo = np.clip(np.arange(n) - w // 2, 0, n)
    hi = np.clip(np.arange(n) + (w - w // 2), 0, n)
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def workload_metrics(log: Any) -> dict:
    """``device_path`` [m], ``engaged_time`` [s], ``submovements`` (see the module docstring) and
    ``submovements_launched`` (the simulated person's own count, NaN for another operator)."""
    t = np.asarray(log["t"], dtype=float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1e-3
    out = dict(device_path=0.0, engaged_time=0.0, submovements=0, submovements_launched=float("nan"))
    if "engaged" in log:
        out["engaged_time"] = float(np.sum(np.asarray(log["engaged"], dtype=bool)) * dt)
    elif "link_up" in log:
        out["engaged_time"] = float(np.sum(np.asarray(log["link_up"], dtype=bool)) * dt)
    spec = log.header.get("operator") if hasattr(log, "header") else None
    if isinstance(spec, dict) and "submovements" in spec:
        out["submovements_launched"] = float(spec["submovements"])
    if "cmd_pos" not in log or "link_up" not in log:
        return out
    pos = np.asarray(log["cmd_pos"], dtype=float)  # (N, H, 3)
    up = np.asarray(log["link_up"], dtype=bool)
    mode = np.asarray(log["cmd_mode"], dtype=float) if "cmd_mode" in log else np.zeros(pos.shape[:2])
    if "cmd_vel" in log:  # rate hands: the device "position" is the integrated rate command
        vel = np.nan_to_num(np.asarray(log["cmd_vel"], dtype=float))
        rate = (mode == 2)[..., None]
        pos = np.where(rate, np.cumsum(vel * dt, axis=0), pos)
    w = max(1, int(round(_SMOOTH / dt)))
    half = max(1, w // 2)
    path = 0.0
    speed = np.zeros(pos.shape[0])  # the fastest hand's device speed [m/s] (0 where unknown)
    for i in range(pos.shape[1]):
        # contiguous runs of ticks with the link up and a finite reading of this hand's device
        ok = up & np.all(np.isfinite(pos[:, i]), axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            seg = _moving_average(pos[a:b, i], w)  # (n, 3)
            path += float(np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=-1)))
            if seg.shape[0] > 2 * half:
                sp = np.linalg.norm(seg[2 * half :] - seg[: -2 * half], axis=-1) / (2 * half * dt)
                speed[a + half : b - half] = np.maximum(speed[a + half : b - half], sp)
    count, armed = 0, True
    for sp in speed:
        if armed and sp > _V_ON:
            count += 1
            armed = False
        elif sp < _V_OFF:
            armed = True
    out["device_path"], out["submovements"] = path, count
    return out


def common_metrics(log: Any, tau_max: np.ndarray | None = None) -> dict:
    """Peak interaction force [N], max |τ|/τ_max, authority share [m/s], command gap [m·s], QP
    fallbacks, and the workload (:func:`workload_metrics`).

    The authority share is the integral of the norm of the operator's share of the executed hand
    acceleration, ``∫ ‖Λ u_op‖ dt`` [m/s]: all of the motion in teleoperation, none in autonomous
    mode, the part the model leaves to the operator in shared mode. The command gap is the integral,
    over the ticks where the link is up, of the distance between where the operator commanded the
    hands and where they were [m·s].
    """
    t = np.asarray(log["t"], dtype=float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    f = np.asarray(log["constraint_force"], dtype=float)
    peak_force = float(np.nanmax(np.linalg.norm(f, axis=-1))) if f.size else 0.0
    tau = np.asarray(log["tau"], dtype=float)
    if tau_max is None:
        tau_max = np.asarray(log.header.get("tau_max", np.full(tau.shape[1], np.nan)), dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(tau) / tau_max[None, :]
    max_ratio = float(np.nanmax(ratio)) if np.any(np.isfinite(ratio)) else float("nan")
    effort = 0.0
    if "operator_share" in log:
        share = np.nan_to_num(np.asarray(log["operator_share"], dtype=float))
        effort = float(np.sum(np.linalg.norm(share, axis=-1)) * dt)
    gap = 0.0
    if "cmd_pos" in log and "link_up" in log:
        up = np.asarray(log["link_up"], dtype=bool)
        g = np.linalg.norm(np.asarray(log["cmd_pos"]) - np.asarray(log["hand_pos"]), axis=-1)  # (N, H)
        g = np.where(np.isfinite(g), g, 0.0)
        gap = float(np.sum(g[up]) * dt)
    fallbacks = int(np.sum(np.asarray(log["qp_ok"]) < 0.5)) if "qp_ok" in log else 0
    out = dict(peak_force=peak_force, max_torque_ratio=max_ratio, authority_share=effort, command_gap=gap, qp_fallbacks=fallbacks, duration=float(t[-1] - t[0] + dt) if t.size else 0.0)
    out.update(workload_metrics(log))
    return out


def closes(log: Any, hand: int = 0) -> np.ndarray:
    """Tick indices at which hand ``hand``'s grasp engaged (``grasped`` false, then true; a run that
    starts holding counts its first tick)."""
    g = np.asarray(log["grasped"], dtype=bool).reshape(np.asarray(log["t"]).size, -1)[:, hand]
    return np.flatnonzero(g & ~np.concatenate([[False], g[:-1]]))


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle [rad] of the rotation between two rotation matrices (3, 3), ``‖log(R_aᵀ R_b)‖``, in
    [0, π] (from the trace, clipped against round-off); NaN when either holds a NaN."""
    c = 0.5 * (float(np.trace(np.asarray(R_a).T @ np.asarray(R_b))) - 1.0)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))  # NaN stays NaN (a non-finite rotation is not 180 deg off)


def grasp_orientation_errors(log: Any, nominal, hand: int = 0) -> np.ndarray:
    """The orientation error [deg] of hand ``hand`` at each close (:func:`closes`): the angle between
    the gripper's orientation then (``hand_rot``) and ``nominal(k)`` (3, 3), the orientation it should
    have at tick ``k`` (a valve: the demonstrated grip in the valve frame at the valve's angle then).
    (n_closes,); empty when the hand never closed."""
    return np.array([np.degrees(rotation_angle(R, nominal(k))) for k, R in _close_rotations(log, hand)])


def _close_rotations(log: Any, hand: int):
    """(tick, the hand's orientation (3, 3) then) at each close of hand ``hand`` (:func:`closes`)."""
    R = np.asarray(log["hand_rot"], dtype=float)
    R = R.reshape(R.shape[0], -1, 3, 3)[:, hand]
    return [(int(k), R[k]) for k in closes(log, hand)]


def swing_angle(R_a: np.ndarray, R_b: np.ndarray, axis: np.ndarray) -> float:
    """The angle [rad] of the rotation between ``R_a`` and ``R_b`` (3, 3) with its twist about the
    world ``axis`` (3,) taken out: ``min_φ ∠(R_a, Rot(axis, φ) R_b)``, which is the angle between
    ``axis`` and ``E axis`` for ``E = R_a R_bᵀ`` (the swing of the swing-twist decomposition of ``E``
    about ``axis``). Zero when the two differ by a rotation about ``axis`` alone."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    c = float(a @ (np.asarray(R_a) @ (np.asarray(R_b).T @ a)))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))  # NaN stays NaN


def grasp_swing_errors(log: Any, nominal, axis, hand: int = 0) -> np.ndarray:
    """Like :func:`grasp_orientation_errors` [deg], with the error's twist about ``axis(k)`` (3,) (a
    valve: its axis, the handle's axis of symmetry) left out (:func:`swing_angle`): a handle grasped
    with another roll about its own axis is grasped as well. (n_closes,)."""
    return np.array([np.degrees(swing_angle(R, nominal(k), axis(k))) for k, R in _close_rotations(log, hand)])


def wrist_joints(model, frame_id: int, n: int = 3) -> list[int]:
    """The ``n`` one-dof joints nearest a hand frame on its kinematic chain (the wrist: Talos'
    arm_<side>_7, 6, 5), hand first, as joint indices of ``model``."""
    out = []
    j = model.frames[frame_id].parentJoint
    while j > 0 and len(out) < n:
        if model.joints[j].nq == 1:
            out.append(int(j))
        j = model.parents[j]
    return out


def joint_limit_margins(q: np.ndarray, model, joints, q_min: np.ndarray, q_max: np.ndarray) -> dict[str, float]:
    """Per joint (name → [rad]) the closest approach of a trajectory ``q`` (N, nq) to the joint's
    position limits (negative: beyond a limit)."""
    q = np.asarray(q, dtype=float)
    out = {}
    for j in joints:
        iq = model.joints[j].idx_q
        out[model.names[j]] = float(np.min(np.minimum(q[:, iq] - q_min[iq], q_max[iq] - q[:, iq])))
    return out


def wrist_metrics(log: Any, header: Any, robot, joints) -> dict:
    """The wrist and contact columns of an oriented task's metrics: ``wrist_margin`` [rad] (the
    closest approach of the ``joints`` (:func:`wrist_joints`) to their position limits over the
    trial, :func:`joint_limit_margins`; NaN with no joints) and each joint's ``wrist_margin_<name>``,
    ``wrist_stop_ticks`` (ticks those joints spent on the simulator's end stops, from the header's
    ``joint_stop_ticks``), ``peak_torque`` [N·m] (the largest wrench torque at a grasp, 0 without
    ``constraint_torque`` in the log)."""
    out: dict = {}
    margins = joint_limit_margins(np.asarray(log["q"]), robot.model, joints, robot.q_min, robot.q_max)
    out["wrist_margin"] = min(margins.values()) if margins else float("nan")
    for jn, v in margins.items():
        out[f"wrist_margin_{jn}"] = v
    stops = header.get("joint_stop_ticks") or {}
    out["wrist_stop_ticks"] = int(sum(int(stops.get(robot.model.names[j], 0)) for j in joints))
    tq = np.asarray(log["constraint_torque"], dtype=float) if "constraint_torque" in log else np.zeros((1, 1, 3))
    out["peak_torque"] = float(np.nanmax(np.linalg.norm(tq, axis=-1))) if tq.size else 0.0
    return out
