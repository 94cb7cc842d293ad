"""teleassist: a whole-body teleoperation assistant.

Learn a task from demonstrations seen in several frames (TP-GMM), plan with a multi-frame
probabilistic MPC (a distribution over hand accelerations), map it to joint torques with a
QP inverse-dynamics layer on Pinocchio, and share authority with a human operator.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import ConfigError, InputError, NotPositiveDefiniteError, SingularFrameError, TeleassistError

__all__ = [
    "__version__",
    "Assistant",
    "TaskModel",
    "ConfigError",
    "InputError",
    "NotPositiveDefiniteError",
    "SingularFrameError",
    "TeleassistError",
]


def __getattr__(name: str):
    # the assistant pulls in Pinocchio and the QP solvers: import it only when asked for
    if name in ("Assistant", "TaskModel"):
        from . import assistant

        return getattr(assistant, name)
    raise AttributeError(f"module 'teleassist' has no attribute {name!r}")
