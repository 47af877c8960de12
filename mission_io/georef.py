"""Grid cell <-> WGS84 latitude/longitude, the one conversion the planner, the vehicles and replay share.

Grid convention (DECSMU.md Sec. 6): cell (col, row), row 0 at the top (north), columns run east,
rows run south. A cell's position is its centre (col + 0.5, row + 0.5) in cell units from the
raster's north-west corner. The projection is a local equirectangular one around the north-west
corner: exact enough for maps of a few hundred cells (Oahu's 80 km raster: < 0.1 % scale error).

Grid headings are indices 0..7, 45 deg apart, counter-clockwise from east (0 E, 1 NE, 2 N, 3 NW,
4 W, 5 SW, 6 S, 7 SE), so a left turn adds one. Compass headings are degrees clockwise from north.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from mission_io.errors import MissionIoError

__all__ = [
    "EARTH_RADIUS_M",
    "HEADING_NAMES",
    "Georef",
    "GeorefError",
    "compass_deg_to_heading",
    "heading_to_compass_deg",
    "parse_heading",
]

EARTH_RADIUS_M = 6_371_008.8
HEADING_NAMES = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")


class GeorefError(MissionIoError, ValueError):
    """A georeference or heading value that is out of range or of the wrong kind."""


def heading_to_compass_deg(heading: int) -> float:
    """Grid heading index (0 = E, counter-clockwise) -> compass degrees (0 = N, clockwise)."""
    return (90.0 - 45.0 * heading) % 360.0


def compass_deg_to_heading(compass_deg: float) -> int:
    """Compass degrees -> the nearest of the 8 grid headings."""
    return int(round((90.0 - compass_deg) / 45.0)) % 8


def parse_heading(value: str | int) -> int:
    """A heading given as a name ('NE'), a grid index (0..7) -> grid index; GeorefError otherwise."""
    if isinstance(value, str):
        name = value.strip().upper()
        if name in HEADING_NAMES:
            return HEADING_NAMES.index(name)
        raise GeorefError(f"heading {value!r} is not one of {', '.join(HEADING_NAMES)}")
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 8:
        raise GeorefError(f"heading {value!r} is not a name or an index 0..7")
    return value


@dataclass(frozen=True)
class Georef:
    """Where a raster lies on Earth: its north-west corner and the side of a (square) cell."""

    north_west_corner_lat_deg: float
    north_west_corner_lon_deg: float
    cell_size_m: float
    altitude_m: float = 120.0

    def __post_init__(self) -> None:
        for name in ("north_west_corner_lat_deg", "north_west_corner_lon_deg", "cell_size_m", "altitude_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise GeorefError(f"{name} {value!r} is not a finite number")
        if not -89.0 <= self.north_west_corner_lat_deg <= 89.0:
            raise GeorefError(f"north_west_corner_lat_deg {self.north_west_corner_lat_deg} is outside [-89, 89]")
        if not -180.0 <= self.north_west_corner_lon_deg <= 180.0:
            raise GeorefError(f"north_west_corner_lon_deg {self.north_west_corner_lon_deg} is outside [-180, 180]")
        if not self.cell_size_m > 0:
            raise GeorefError(f"cell_size_m {self.cell_size_m} must be > 0")

    @property
    def _m_per_deg_lat(self) -> float:
        return EARTH_RADIUS_M * math.pi / 180.0

    @property
    def _m_per_deg_lon(self) -> float:
        return self._m_per_deg_lat * math.cos(math.radians(self.north_west_corner_lat_deg))

    def xy_m_to_latlon(self, east_m: float, south_m: float) -> tuple[float, float]:
        """Metres east and south of the north-west corner -> (lat_deg, lon_deg)."""
        return (
            self.north_west_corner_lat_deg - south_m / self._m_per_deg_lat,
            self.north_west_corner_lon_deg + east_m / self._m_per_deg_lon,
        )

    def latlon_to_xy_m(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) -> metres east and south of the north-west corner."""
        return (
            (lon_deg - self.north_west_corner_lon_deg) * self._m_per_deg_lon,
            (self.north_west_corner_lat_deg - lat_deg) * self._m_per_deg_lat,
        )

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
