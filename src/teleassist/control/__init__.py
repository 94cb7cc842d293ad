"""teleassist.control: the multi-frame probabilistic MPC (paper, Sections II-III).

- :mod:`.lifted`: discrete double integrator ``A, B`` and the lifted ``S_zeta, S_u``;
- :mod:`.lqt`: multi-frame LQT as ``N(u_hat, Sigma_u)`` / ``N(zeta_hat, Sigma_zeta)`` with feedback
  gains, batch and recursive solvers, sampling;
- :mod:`.mpc`: receding-horizon replanning from the current state and time index;
- :mod:`.pose_lqt`: the multi-frame LQT over hand poses (position and orientation), linearised in the
  tangent space around the plan (issue 14);
- :mod:`.impedance`, :mod:`.sharing`: stiffness from covariance and operator fusion (issue 5).
"""

from __future__ import annotations

from .lifted import double_integrator, lifted
from .lqt import LQTPlan, MultiFrameLQT, fuse_frames, solve_lqt, tracking_cost
from .mpc import MPC
from .pose_lqt import PoseLQT, PosePlan

__all__ = [
    "LQTPlan",
    "MPC",
    "MultiFrameLQT",
    "PoseLQT",
    "PosePlan",
    "double_integrator",
    "fuse_frames",
    "lifted",
    "solve_lqt",
    "tracking_cost",
]
