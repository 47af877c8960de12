"""The one error root of decsmu_base."""


class GeorefError(ValueError):
    """A georeference or heading value that is out of range or of the wrong kind."""
