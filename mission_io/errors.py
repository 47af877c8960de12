"""The one error root of mission_io; narrower errors subclass it (and the built-in they refine)."""


class MissionIoError(Exception):
    """Root of every error mission_io raises on purpose."""
