"""Metrics of a run's log shared by every task (force, torque, operator effort, QP health)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["common_metrics"]


def common_metrics(log: Any, tau_max: np.ndarray | None = None) -> dict:
    """Peak interaction force [N], max |τ|/τ_max, operator effort [m/s], command gap [m·s], QP fallbacks.

    Operator effort is the integral of the norm of the operator's share of the executed hand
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
    return dict(peak_force=peak_force, max_torque_ratio=max_ratio, operator_effort=effort, command_gap=gap, qp_fallbacks=fallbacks, duration=float(t[-1] - t[0] + dt) if t.size else 0.0)
