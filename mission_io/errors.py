"""The one error root of mission_io; narrower errors subclass it (and the built-in they refine)."""


class MissionIoError(Exception):
    """Root of every error mission_io raises on purpose."""


class GeorefError(MissionIoError, ValueError):
    """A georeference or heading value that is out of range or of the wrong kind."""
