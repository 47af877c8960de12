"""The one error root of the planner package; the CLI turns any of these into one line and exit code 2."""

from __future__ import annotations


class PlannerError(Exception):
    """Root of every error the planner raises on purpose."""


class ConfigError(PlannerError, ValueError):
    """A configuration key is unknown or its value is invalid; the message names the key, and
    ``key`` is it when the value is what is wrong (the CLI names its option instead)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class MapError(PlannerError, ValueError):
    """A map file is missing, unreadable, malformed or has no mission cells; the message names the file."""


class ResourceError(PlannerError):
    """A run would need more memory than the machine has; the message gives the estimate."""
