"""Exceptions that carry a message meant for the user.

Every error a user can cause (bad config, unreachable pose, malformed file, missing port) is an
:class:`AracmmError`; the command line prints its message on one line and exits with code 2.
Anything else is a bug and keeps its traceback.
"""


class AracmmError(Exception):
    """An error caused by input; ``str(err)`` is one line saying what is wrong and how to fix it."""


class ConfigError(AracmmError):
    """A configuration file is missing, malformed or out of bounds (names file, key, problem)."""


class UnreachableError(AracmmError):
    """A pose the arm cannot reach inside its joint limits."""

    def __str__(self) -> str:
        return f"unreachable: {self.args[0]}" if self.args else "unreachable"


class PlanError(AracmmError):
    """A plan that cannot be made or run: bad parameters for a scan or probe plan, or a motion
    plan that does not fit the arm's state (it starts elsewhere, or it is empty)."""
