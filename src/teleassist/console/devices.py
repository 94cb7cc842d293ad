"""Devices beside the page: a 6-DoF mouse, and any other device over the UDP JSON bridge.

- :class:`SpaceMouse`: a 3Dconnexion-style 6-DoF mouse read through ``pyspacemouse`` (optional
  extra: ``pip install 'teleassist[spacemouse]'``). A rate device: the cap's translation (each axis
  in [-1, 1], dead band 0.08) is the rate direction, the left button held is the clutch, the right
  button toggles grasp / release. It submits the same events as the page.
- The UDP bridge: ``teleassist console <task> --udp PORT`` listens for the JSON lines of
  ``docs/interfaces.md`` / :class:`teleassist.sim.operators.UDPOperator` (absolute hand positions,
  optional ``engaged``) and passes them on while the page's clutch is released: a haptic master, a
  VR controller or a script drives the robot and the page shows what happens.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from ..errors import TeleassistError

__all__ = ["DeviceError", "SpaceMouse", "udp_bridge"]

DEAD_BAND = 0.08


class DeviceError(TeleassistError):
    """A device that cannot be used (package missing, nothing plugged in)."""


class SpaceMouse:
    """Reads a 6-DoF mouse at ``rate`` [Hz] in a thread and submits events to ``operator``.

    ``module``: the ``pyspacemouse`` module (default: imported; tests pass a stand-in).
    """

    def __init__(self, operator: Any, rate: float = 100.0, module: Any = None) -> None:
        if module is None:
            try:
                import pyspacemouse as module  # type: ignore[no-redef]
            except ImportError:
                raise DeviceError(
                    "--device spacemouse: the optional package pyspacemouse is not installed "
                    "(pip install 'teleassist[spacemouse]'; it needs the hidapi library: apt-get install libhidapi-hidraw0)"
                ) from None
        self.module, self.operator, self.period = module, operator, 1.0 / float(rate)
        try:
            opened = module.open()
        except Exception as err:  # hidapi errors come in many types
            raise DeviceError(f"--device spacemouse: pyspacemouse could not open a device ({err})") from None
        if not opened:
            raise DeviceError("--device spacemouse: no 6-DoF mouse found (pyspacemouse.open() returned nothing; is it plugged in, and readable by you?)")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="teleassist-spacemouse", daemon=True)
        self._last: tuple | None = None
        self._grasp = False
        self._right_was = False

    def start(self) -> "SpaceMouse":
        self._thread.start()
        return self

    @staticmethod
    def event_of(state: Any) -> tuple[dict, bool]:
        """(input event, right button pressed) from a pyspacemouse state (``x``, ``y``, ``z`` in
        [-1, 1], ``buttons``): x forward, y left, z up in the robot's world frame."""

        def dead(v: float) -> float:
            v = float(v)
            return 0.0 if abs(v) < DEAD_BAND else max(-1.0, min(1.0, round(v, 3)))

        axes = [dead(state.y), dead(-state.x), dead(state.z)]
        norm = sum(a * a for a in axes) ** 0.5
        if norm > 1.0:
            axes = [a / norm for a in axes]
        buttons = list(getattr(state, "buttons", []) or [])
        clutch = bool(buttons[0]) if buttons else norm > 0
        right = bool(buttons[1]) if len(buttons) > 1 else False
        return {"type": "input", "clutch": clutch, "axes": axes}, right

    def _loop(self) -> None:
        while not self._stop.is_set():
            state = self.module.read()
            if state is not None:
                event, right = self.event_of(state)
                key = (event["clutch"], tuple(event["axes"]))
                if key != self._last:
                    self._last = key
                    self.operator.submit(event, None, time.time() * 1e3)
                if right and not self._right_was:
                    self._grasp = not self._grasp
                    self.operator.submit({"type": "grasp", "close": self._grasp}, None, time.time() * 1e3)
                self._right_was = right
            time.sleep(self.period)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        close = getattr(self.module, "close", None)
        if close is not None:
            try:
                close()
            except Exception:
                pass


def udp_bridge(port: int, hands) -> Any:
    """The UDP JSON listener (:class:`teleassist.sim.operators.UDPOperator`) on loopback ``port``."""
    from ..sim.operators import UDPOperator

    return UDPOperator(port=port, hands=tuple(hands))
