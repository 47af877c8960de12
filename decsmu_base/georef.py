"""Grid cell <-> WGS84 latitude/longitude, the one conversion the planner, the vehicles and replay share.

Grid convention (docs/design/algorithm.md, "The grid"): cell (col, row), row 0 at the top (north), columns run east,
rows run south. A cell's position is its centre (col + 0.5, row + 0.5) in cell units from the
raster's north-west corner.

The projection: every conversion goes through pyproj, a local azimuthal equidistant frame on the
WGS84 ellipsoid (``+proj=aeqd``), x east and y north in metres at its centre. The centre is the
raster's north-west corner (the existing georeference files: their keys unchanged), or the
optional ``projection_centre_lat_deg`` / ``projection_centre_lon_deg`` (the area maps, GeoJSON,
KML and .plan, centre their frame on the area: planner/core/areas.py writes the pair into the
georeference it makes). The raster's cells are squares of that frame with the north-west corner
at its projected position, so "east" and "south" are the frame's -y and x axes everywhere. The
equidistant frame keeps distances from its centre exact and scales others by < 0.01 % within
100 km. Before the pyproj frame the projection was equirectangular on a sphere about the
north-west corner; against it the far (south-east) corner of Oahu's 80 km raster moves 751 m and
Malta's 42 km one 353 m: the ellipsoid's north-south scale at these latitudes (0.4 % beyond the
mean sphere's) and the frame's east axis, a geodesic that bends south of the corner's parallel
(docs/maps.md, "Georeference").

A Transformer is built once per centre (cached) and a scalar conversion costs ~3 us; the
conversions take numpy arrays too (mask_geojson's outline).

Georeference files: `load_georef` reads a map's YAML (a PNG's sidecar or a shape map), and
`georef_from_mapping` takes the georeference out of an already read mapping (the map reader's
way): the one reader of the keys north_west_corner_lat_deg, north_west_corner_lon_deg,
cell_size_m and altitude_m. Grid headings live in decsmu_base/headings.py.
"""

from __future__ import annotations

import math
import numbers
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml
from pyproj import Transformer
from pyproj.enums import TransformDirection

from decsmu_base.errors import GeorefError

__all__ = [
    "EARTH_RADIUS_M",
    "GEOREF_KEYS",
    "GEOREF_OPTIONAL_KEYS",
    "Georef",
    "GeorefError",
    "georef_from_mapping",
    "load_georef",
    "local_frame",
    "read_georef_yaml",
]

EARTH_RADIUS_M = 6_371_008.8
# The keys a georeference must have; altitude_m is optional (default 120 m).
GEOREF_KEYS = ("north_west_corner_lat_deg", "north_west_corner_lon_deg", "cell_size_m")
# The keys it may have besides: altitude_m (default 120 m) and the projection centre, a pair
# (default: the north-west corner). A reader of a georeference (a log's header) takes these too.
GEOREF_OPTIONAL_KEYS = ("altitude_m", "projection_centre_lat_deg", "projection_centre_lon_deg")
_CENTRE_KEYS = GEOREF_OPTIONAL_KEYS[1:]
_INVERSE = TransformDirection.INVERSE


@lru_cache(maxsize=256)
def local_frame(lat_deg: float, lon_deg: float) -> Transformer:
    """lon/lat (degrees, WGS84) -> x east, y north (metres) of the azimuthal equidistant frame
    centred at (lat_deg, lon_deg), the one projection of every map (``transform(lon, lat)``, and
    ``direction=INVERSE`` back); built once per centre."""
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=aeqd +lat_0={lat_deg!r} +lon_0={lon_deg!r} +ellps=WGS84"
    )


@lru_cache(maxsize=256)
def _frame(
    thread_id: int, centre_lat: float, centre_lon: float, nw_lat: float, nw_lon: float
) -> tuple[Transformer, float, float]:
    """The frame's transformer and the north-west corner's (x, y) in it, cached per thread (a Georef
    is frozen; a pyproj Transformer is not thread-safe: shared by two threads it returns wrong
    points, tens of metres off)."""
    transformer = local_frame(centre_lat, centre_lon)
    x0, y0 = transformer.transform(nw_lon, nw_lat)
    return transformer, float(x0), float(y0)


@dataclass(frozen=True)
class Georef:
    """Where a raster lies on Earth: its north-west corner and the side of a (square) cell, in the
    azimuthal equidistant frame centred on the projection centre (default: the north-west corner)."""

    north_west_corner_lat_deg: float
    north_west_corner_lon_deg: float
    cell_size_m: float
    altitude_m: float = 120.0
    projection_centre_lat_deg: float | None = None
    projection_centre_lon_deg: float | None = None

    def __post_init__(self) -> None:
        for name in (*GEOREF_KEYS, "altitude_m"):
            _finite(getattr(self, name), name)
        given = [name for name in _CENTRE_KEYS if getattr(self, name) is not None]
        if len(given) == 1:
            other = _CENTRE_KEYS[1 - _CENTRE_KEYS.index(given[0])]
            raise GeorefError(f"{given[0]} given without {other}")
        if given:
            for name in _CENTRE_KEYS:
                _finite(getattr(self, name), name)
            if not -89.0 <= self.projection_centre_lat_deg <= 89.0:
                raise GeorefError(f"projection_centre_lat_deg {self.projection_centre_lat_deg} is outside [-89, 89]")
            if not -180.0 <= self.projection_centre_lon_deg <= 180.0:
                raise GeorefError(f"projection_centre_lon_deg {self.projection_centre_lon_deg} is outside [-180, 180]")
        if not -89.0 <= self.north_west_corner_lat_deg <= 89.0:
            raise GeorefError(f"north_west_corner_lat_deg {self.north_west_corner_lat_deg} is outside [-89, 89]")
        if not -180.0 <= self.north_west_corner_lon_deg <= 180.0:
            raise GeorefError(f"north_west_corner_lon_deg {self.north_west_corner_lon_deg} is outside [-180, 180]")
        if not self.cell_size_m > 0:
            raise GeorefError(f"cell_size_m {self.cell_size_m} must be > 0")

    @property
    def projection_centre(self) -> tuple[float, float]:
        """(lat_deg, lon_deg) of the frame's centre: the given pair, else the north-west corner."""
        if self.projection_centre_lat_deg is None:
            return self.north_west_corner_lat_deg, self.north_west_corner_lon_deg
        return self.projection_centre_lat_deg, self.projection_centre_lon_deg

    @property
    def _frame(self) -> tuple[Transformer, float, float]:
        return _frame(
            threading.get_ident(), *self.projection_centre, self.north_west_corner_lat_deg, self.north_west_corner_lon_deg
        )

    def xy_m_to_latlon(self, east_m: float, south_m: float) -> tuple[float, float]:
        """Metres east and south of the north-west corner -> (lat_deg, lon_deg)."""
        transformer, x0, y0 = self._frame
        lon, lat = transformer.transform(x0 + east_m, y0 - south_m, direction=_INVERSE)
        return lat, lon

    def latlon_to_xy_m(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) -> metres east and south of the north-west corner."""
        transformer, x0, y0 = self._frame
        x, y = transformer.transform(lon_deg, lat_deg)
        return x - x0, y0 - y

    def to_mapping(self) -> dict[str, float]:
        """The georeference's keys and values, as a georeference YAML holds them (the centre
        pair only when given): what ``georef_from_mapping`` reads back."""
        keys = (*GEOREF_KEYS, *GEOREF_OPTIONAL_KEYS)
        return {key: getattr(self, key) for key in keys if getattr(self, key) is not None}

    def cell_to_latlon(self, col: float, row: float) -> tuple[float, float]:
        """The centre of cell (col, row) -> (lat_deg, lon_deg). Cells outside the raster are fine."""
        return self.xy_m_to_latlon((col + 0.5) * self.cell_size_m, (row + 0.5) * self.cell_size_m)

    def latlon_to_cell(self, lat_deg: float, lon_deg: float) -> tuple[int, int]:
        """(lat_deg, lon_deg) -> the (col, row) of the cell that contains it."""
        east_m, south_m = self.latlon_to_xy_m(lat_deg, lon_deg)
        return math.floor(east_m / self.cell_size_m), math.floor(south_m / self.cell_size_m)

    def latlon_to_cell_frac(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) -> continuous (col, row) in cell units (cell centres at +0.5)."""
        east_m, south_m = self.latlon_to_xy_m(lat_deg, lon_deg)
        return east_m / self.cell_size_m, south_m / self.cell_size_m


def _finite(value: Any, name: str) -> float:
    """``value`` as a float when it is a finite real number (not a bool); GeorefError naming ``name``."""
    try:
        ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    except OverflowError:  # an integer beyond any float (YAML reads 400 digits as an int)
        ok = False
    if not ok:
        text = repr(value) if not isinstance(value, int) or value.bit_length() < 4000 else "a huge integer"
        raise GeorefError(f"{name} {text if len(text) <= 40 else text[:37] + '...'} is not a finite number")
    return float(value)


def georef_from_mapping(meta: Mapping[str, Any], *, cell_scale: float = 1.0) -> Georef | None:
    """The georeference in a map's YAML mapping -> Georef (its cell_size_m times ``cell_scale``, for
    a resampled map); None when the mapping has none of the keys. Other keys (starts, a shape map's
    grid and region) are the caller's. GeorefError, one line naming the key, when it is incomplete
    or a value is wrong; the caller adds which file."""
    if not any(key in meta for key in GEOREF_KEYS):
        for key in GEOREF_OPTIONAL_KEYS:
            if key in meta:
                raise GeorefError(f"{key} given without {', '.join(GEOREF_KEYS)}")
        return None
    missing = [key for key in GEOREF_KEYS if key not in meta]
    if missing:
        raise GeorefError(f"georeference is missing {', '.join(missing)}")
    values = {key: _finite(meta[key], key) for key in (*GEOREF_KEYS, *GEOREF_OPTIONAL_KEYS) if key in meta}
    values["cell_size_m"] *= cell_scale
    return Georef(**values)


def read_georef_yaml(path: str | Path) -> tuple[Georef, dict[str, Any]]:
    """A georeference YAML file -> (its Georef, the whole mapping, e.g. for a shape map's
    grid_size_cells). GeorefError naming the file, in one line, when it cannot be read or holds
    no complete georeference."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise GeorefError(f"{path}: cannot read georeference: {exc}".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise GeorefError(f"{path}: georeference is not a YAML mapping")
    try:
        georef = georef_from_mapping(data)
    except GeorefError as exc:
        raise GeorefError(f"{path}: {exc}") from None
    if georef is None:
        raise GeorefError(f"{path}: georeference is missing {', '.join(GEOREF_KEYS)}")
    return georef, data


def load_georef(path: str | Path) -> Georef:
    """A map's georeference YAML (keys north_west_corner_lat_deg, north_west_corner_lon_deg,
    cell_size_m, optional altitude_m and projection_centre_lat_deg / _lon_deg; other keys such as
    `starts` are ignored) -> Georef."""
    return read_georef_yaml(path)[0]
