"""teleassist.robot: robot configurations (``robots/*.toml``) and the QP inverse-dynamics layer.

``load_robot(name_or_path) -> Robot``, ``list_robots()``; ``QPInverseDynamics(robot, solver=...)``
with ``.step(q, v, hand_targets) -> StepResult`` (see :mod:`teleassist.robot.qpid`). The layer is
tested in closed loop with the simulator's :class:`teleassist.sim.World` (one simulator, in ``sim``).
"""

from __future__ import annotations

from .model import Hand, Robot, list_robots, load_robot, robots_dir
from .qpid import DEFAULT_SOLVER, DynamicsTerms, HandTarget, QPInverseDynamics, StepResult
from .solvers import available_solvers

__all__ = [
    "DEFAULT_SOLVER",
    "DynamicsTerms",
    "Hand",
    "HandTarget",
    "QPInverseDynamics",
    "Robot",
    "StepResult",
    "available_solvers",
    "list_robots",
    "load_robot",
    "robots_dir",
]
