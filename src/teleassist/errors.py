"""The package's own exceptions.

Every error raised for bad input derives from :class:`TeleassistError` *and* from
:class:`ValueError`, so callers can catch either. Messages name the offending
argument (or file and field) and the expected form.
"""

from __future__ import annotations


class TeleassistError(Exception):
    """Base class of every teleassist error."""


class WorkerError(TeleassistError, RuntimeError):
    """A worker process the controller needs (the planner's) could not be started or died."""


class InputError(TeleassistError, ValueError):
    """An argument, array or value has the wrong shape, type or content."""


class ConfigError(TeleassistError, ValueError):
    """A robot or task configuration file is malformed.

    ``str(err)`` reads ``<file>: <field>: <problem>``.
    """

    def __init__(self, path: object, field: str, problem: str) -> None:
        self.path = str(path)
        self.field = field
        self.problem = problem
        super().__init__(f"{self.path}: {field}: {problem}")


class NotPositiveDefiniteError(InputError):
    """A covariance or precision matrix is not symmetric positive definite."""


class SingularFrameError(InputError):
    """A frame's linear part A is singular (cannot map to and from the frame)."""
