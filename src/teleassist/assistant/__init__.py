"""The assistant: the two-rate controller a real robot runs (it knows no simulator).

One module per concern, the tick importing the others:

* :mod:`.model` — :class:`TaskModel`, the learned task and its file format;
* :mod:`.phase` — the task's phase and where the hands are with respect to the demonstrations
  (progress, gripper);
* :mod:`.planner` — the multi-frame MPC at the slow rate (:class:`Plan`, :class:`Planner`);
* :mod:`.operator_input` — the operator's command as a Gaussian over the acceleration;
* :mod:`.loads` — feed-forward of a held load's weight;
* :mod:`.held` — a pose model's hands on a held (welded) object: when the release's orientation is
  reached, when the operator's command leaves the object;
* :mod:`.tick` — :class:`Assistant`, the 1 kHz tick: plan + operator → sharing → QP → torques.
"""

from __future__ import annotations

from .model import TaskModel
from .planner import Plan, Planner
from .tick import Assistant, AssistantOutput

__all__ = ["Assistant", "AssistantOutput", "Plan", "Planner", "TaskModel"]
