"""The operator's command as a Gaussian over the hands' acceleration, N(u_op, Σ_op).

``u_op = K_op (p_op − x) + D_op (v_op − ẋ)`` drives the hands to the commanded pose through the
teleoperation impedance (:func:`teleassist.control.sharing.operator_acceleration`);
``Σ_op = σ² I + K_op C K_opᵀ``: the task's trust in the operator plus the command's own position
covariance ``C`` [m²] mapped to accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..control.sharing import operator_acceleration

__all__ = ["OperatorInput", "operator_input"]


@dataclass(frozen=True)
class OperatorInput:
    """One tick's operator input: ``u`` (D,) [m/s²] and ``Sigma`` (D, D) [(m/s²)²], or both
    ``None`` when there is none (link down, no hands, a bad command); ``position`` (D,) [m] the
    commanded positions; ``grasp`` hand → request."""

    u: np.ndarray | None = None
    Sigma: np.ndarray | None = None
    position: np.ndarray | None = None
    grasp: dict[str, bool] = field(default_factory=dict)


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
    return OperatorInput(u_op, Sigma, p.copy(), grasp)


def _block_diag(C: np.ndarray) -> np.ndarray:
    H = C.shape[0]
    out = np.zeros((3 * H, 3 * H))
    for i in range(H):
        out[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = C[i]
    return out
