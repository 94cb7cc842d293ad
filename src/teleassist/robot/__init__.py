"""teleassist.robot: robot configurations (``robots/*.toml``) and the QP inverse-dynamics layer.

``load_robot(name_or_path) -> Robot``, ``list_robots()``; ``QPInverseDynamics(robot, solver=...)``
with ``.step(q, v, hand_targets) -> StepResult`` (see :mod:`teleassist.robot.qpid`).
"""

from __future__ import annotations

from .model import Hand, Robot, list_robots, load_robot, robots_dir

__all__ = ["Hand", "Robot", "list_robots", "load_robot", "robots_dir"]
