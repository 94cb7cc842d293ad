"""Per-trial metrics of how the assistant behaves towards a person: smoothness of the commands,
gentleness of the grasp, and (when logged) disagreement, yielding and the option decided.

- ``max_stiffness_change``: max over ticks of ``‖K_{t+1} − K_t‖₂ / ‖K_t‖₂`` of the executed
  stiffness (each hand's block and the full matrix), a fraction per tick (bound: 0.05).
- ``max_torque_step``: max over ticks and joints of ``|τ_{t+1} − τ_t|`` [N·m] outside the 50 ms
  windows around a grasp or a release (bound: 5 N·m); ``max_torque_step_all`` with them.
- ``grasp_speed``: the largest hand speed [m/s] at the ticks where a grasp engaged (bound 0.02).
- ``grasp_refusals``: the world's refused grasp requests (log header), summed over hands.
- ``grasp_force``: the peak wrist force [N] within 0.3 s after a grasp engaged.
- ``disagreement_time`` [s]: the time the operator and the model disagreed, i.e. the ticks at
  which the disagreement test had evidence (operator engaged, object held) and it pushed the CUSUM
  up (``z² > κ``: the commanded position further than κ in the normalised metric from every model
  component near the phase), times dt.
- ``yield_fired`` (bool): the test fired (the false alarm on a nominal run); ``yield_time`` [s] when.
- ``cusum_max`` [s]: the largest value of the test's statistic C (compare with its threshold h).
- ``push_start`` [s]: the start of the persistent push that fired the test, the CUSUM's own
  change-point estimate (the last tick before the first alarm at which C was 0); NaN if it never
  fired. The task's ``override_latency`` runs from it (:func:`teleassist.scenarios.valve.success`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["assist_metrics", "push_start", "GRASP_WINDOW"]

GRASP_WINDOW = 0.05  # [s] either side of a grasp or release where the torque may step


def assist_metrics(log: Any) -> dict:
    t = np.asarray(log["t"], dtype=float)
    out: dict = {}
    n = t.shape[0]
    dt = float(np.median(np.diff(t))) if n > 1 else 1e-3
    if "stiffness_full" in log and n > 1:
        K = np.asarray(log["stiffness_full"], dtype=float)
        blocks = [K]
        if "stiffness" in log:
            S = np.asarray(log["stiffness"], dtype=float)
            blocks += [S[:, h] for h in range(S.shape[1])]
        worst = 0.0
        for B in blocks:
            ok = np.all(np.isfinite(B.reshape(n, -1)), axis=1)
            ok = ok[1:] & ok[:-1]
            if not ok.any():
                continue
            dK = np.linalg.norm(np.diff(B, axis=0)[ok], ord=2, axis=(1, 2))
            ref = np.linalg.norm(B[:-1][ok], ord=2, axis=(1, 2))
            worst = max(worst, float(np.max(dK / np.maximum(ref, 1e-12))))
        out["max_stiffness_change"] = worst
    grasped = np.asarray(log["grasped"], dtype=bool).reshape(n, -1) if "grasped" in log else np.zeros((n, 0), bool)
    changes = np.flatnonzero(np.any(np.diff(grasped.astype(int), axis=0) != 0, axis=1)) + 1 if n > 1 else np.zeros(0, int)
    if "tau" in log and n > 1:
        tau = np.asarray(log["tau"], dtype=float)
        step = np.max(np.abs(np.diff(tau, axis=0)), axis=1)  # step from tick k to k+1
        mask = np.ones(n - 1, bool)
        for c in changes:
            mask &= np.abs(t[:-1] - t[c]) > GRASP_WINDOW
        out["max_torque_step_all"] = float(step.max())
        out["max_torque_step"] = float(step[mask].max()) if mask.any() else 0.0
    closes = [c for c in changes if grasped[c].sum() > grasped[c - 1].sum()]
    if "hand_vel" in log and closes:
        v = np.linalg.norm(np.asarray(log["hand_vel"], dtype=float), axis=-1)  # (N, H)
        out["grasp_speed"] = float(max(v[c - 1][grasped[c] & ~grasped[c - 1]].max() for c in closes))
    else:
        out["grasp_speed"] = math.nan
    if "constraint_force" in log and closes:
        f = np.linalg.norm(np.asarray(log["constraint_force"], dtype=float), axis=-1)
        f = np.where(np.isfinite(f), f, 0.0).max(axis=1)
        out["grasp_force"] = float(max(f[c : c + int(round(0.3 / dt))].max() for c in closes))
    else:
        out["grasp_force"] = math.nan
    refusals = log.header.get("grasp_refusals", {}) if hasattr(log, "header") else {}
    out["grasp_refusals"] = int(sum(refusals.values())) if refusals else 0
    if "intent_disagree" in log:
        dis = np.asarray(log["intent_disagree"], dtype=float)
        out["disagreement_time"] = float(np.nansum(dis > 0.5) * dt)
    if "intent_fired" in log:
        fired = np.asarray(log["intent_fired"], dtype=float) > 0.5
        out["yield_fired"] = bool(fired.any())
        out["yield_time"] = float(t[np.argmax(fired)]) if fired.any() else math.nan
        out["push_start"] = push_start(log)
    if "intent_cusum" in log:
        c = np.asarray(log["intent_cusum"], dtype=float)
        out["cusum_max"] = float(np.nanmax(c)) if c.size else 0.0
    return out


def push_start(log: Any) -> float:
    """The start [s] of the persistent push that fired the disagreement test: the last tick before
    the first alarm at which the CUSUM was 0 (its change-point estimate); NaN if it never fired."""
    if "intent_fired" not in log or "intent_cusum" not in log:
        return math.nan
    fired = np.asarray(log["intent_fired"], dtype=float) > 0.5
    if not fired.any():
        return math.nan
    t = np.asarray(log["t"], dtype=float)
    first = int(np.argmax(fired))
    zero = np.flatnonzero(np.asarray(log["intent_cusum"], dtype=float)[: first + 1] <= 0.0)
    return float(t[zero[-1]]) if zero.size else float(t[0])
