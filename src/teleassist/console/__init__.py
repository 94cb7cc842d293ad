"""teleassist.console: a person at the controls, in a browser.

``teleassist console <task>`` serves one local page (loopback only unless ``--allow-remote``) with
meshcat's live 3-D view, the operator's controls (keys per axis, a gamepad, a clutch held on Space,
grasp / release, the mode switch, a new seeded scene) and a readout of what the assistant is doing
(phase, authority, stiffness, option, link). The loop runs in real time in its own thread
(:class:`~teleassist.console.session.ConsoleSession`: ``teleassist.sim.run`` paced to the wall
clock); the page talks to it over a WebSocket (:class:`~teleassist.console.server.ConsoleServer`,
the ``websockets`` package). Every trial is written as a ``teleassist run`` log.

- :mod:`~teleassist.console.operator`: the events as an operator command each tick (rate control,
  clutch, indexing), deterministic given the (tick, event) sequence.
- :mod:`~teleassist.console.protocol`: the page's messages, validated; anything else is counted.
- :mod:`~teleassist.console.view`: meshcat commands for the scene, node transforms per frame.
- :mod:`~teleassist.console.devices`: a 6-DoF mouse (``pyspacemouse``), the UDP JSON bridge.
"""

from .operator import ConsoleOperator
from .protocol import Rejected, parse
from .session import ConsoleSession

__all__ = ["ConsoleOperator", "ConsoleSession", "Rejected", "parse"]
