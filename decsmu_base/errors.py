"""The one error root of decsmu_base: BaseError."""


class BaseError(Exception):
    """Anything decsmu_base refuses."""


class GeorefError(BaseError, ValueError):
    """A georeference or heading value that is out of range or of the wrong kind."""
