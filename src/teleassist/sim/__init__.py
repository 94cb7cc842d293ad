"""teleassist.sim: headless simulation of the robot, the objects it handles and its operators.

``World(robot, objects)`` (one Pinocchio model, constrained dynamics, grasps), objects ``Valve`` and
``BimanualBox``, operators (``ScriptedOperator``, ``RecordedOperator``, ``UDPOperator``), the closed
loop ``run(world, controller, operator, duration, ...) -> Log`` and ``Log`` (``.npz`` + JSON header).
"""

from __future__ import annotations

from .log import Log
from .objects import BimanualBox, Handle, SimObject, Valve, object_from_spec
from .operators import (
    HandCommand,
    Operator,
    OperatorCommand,
    RecordedOperator,
    ScriptedOperator,
    UDPOperator,
    Waypoint,
)
from .run import ControlOutput, run, stop_on_signals
from .world import Observation, ObjectState, RobotFell, SimulationDiverged, World

__all__ = [
    "BimanualBox",
    "ControlOutput",
    "Handle",
    "HandCommand",
    "Log",
    "ObjectState",
    "Observation",
    "Operator",
    "OperatorCommand",
    "RecordedOperator",
    "ScriptedOperator",
    "SimObject",
    "RobotFell",
    "SimulationDiverged",
    "UDPOperator",
    "Valve",
    "Waypoint",
    "World",
    "object_from_spec",
    "run",
    "stop_on_signals",
]
