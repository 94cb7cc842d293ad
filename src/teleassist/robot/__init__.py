"""teleassist.robot: robot configurations (``robots/*.toml``) and the QP inverse-dynamics layer.

``load_robot(name_or_path) -> Robot``, ``list_robots()``; ``QPInverseDynamics(robot, solver=...)``
with ``.step(q, v, hand_targets) -> StepResult`` (see :mod:`teleassist.robot.qpid`);
``PlainSimulation`` / ``run_closed_loop`` for testing the layer (see :mod:`teleassist.robot.simloop`).
"""

from __future__ import annotations

from .model import Hand, Robot, list_robots, load_robot, robots_dir
from .qpid import DEFAULT_SOLVER, DynamicsTerms, HandTarget, QPInverseDynamics, StepResult
from .simloop import ClosedLoopLog, PlainSimulation, run_closed_loop
from .solvers import available_solvers

__all__ = [
    "DEFAULT_SOLVER",
    "ClosedLoopLog",
    "DynamicsTerms",
    "Hand",
    "HandTarget",
    "PlainSimulation",
    "QPInverseDynamics",
    "Robot",
    "StepResult",
    "available_solvers",
    "list_robots",
    "load_robot",
    "robots_dir",
    "run_closed_loop",
]
