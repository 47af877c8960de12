"""Grid cell <-> WGS84 latitude/longitude, the one conversion the planner, the vehicles and replay share.

Grid convention (docs/design/algorithm.md, "The grid"): cell (col, row), row 0 at the top (north), columns run east,
rows run south. A cell's position is its centre (col + 0.5, row + 0.5) in cell units from the
raster's north-west corner. The projection is a local equirectangular one around the north-west
corner: exact enough for maps of a few hundred cells (Oahu's 80 km raster: < 0.1 % scale error).

Georeference files: `load_georef` reads a map's YAML (a PNG's sidecar or a shape map), and
`georef_from_mapping` takes the georeference out of an already read mapping (the map reader's
way): the one reader of the keys north_west_corner_lat_deg, north_west_corner_lon_deg,
cell_size_m and altitude_m. Grid headings live in decsmu_base/headings.py.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from decsmu_base.errors import GeorefError

__all__ = [
    "EARTH_RADIUS_M",
    "GEOREF_KEYS",
    "Georef",
    "GeorefError",
    "georef_from_mapping",
    "load_georef",
    "read_georef_yaml",
]

EARTH_RADIUS_M = 6_371_008.8
# The keys a georeference must have; altitude_m is optional (default 120 m).
GEOREF_KEYS = ("north_west_corner_lat_deg", "north_west_corner_lon_deg", "cell_size_m")


@dataclass(frozen=True)
class Georef:
    """Where a raster lies on Earth: its north-west corner and the side of a (square) cell."""

    north_west_corner_lat_deg: float
    north_west_corner_lon_deg: float
    cell_size_m: float
    altitude_m: float = 120.0

    def __post_init__(self) -> None:
        for name in (*GEOREF_KEYS, "altitude_m"):
            _finite(getattr(self, name), name)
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
        if "altitude_m" in meta:
            raise GeorefError(f"altitude_m given without {', '.join(GEOREF_KEYS)}")
        return None
    missing = [key for key in GEOREF_KEYS if key not in meta]
    if missing:
        raise GeorefError(f"georeference is missing {', '.join(missing)}")
    values = {key: _finite(meta[key], key) for key in (*GEOREF_KEYS, "altitude_m") if key in meta}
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
    cell_size_m, optional altitude_m; other keys such as `starts` are ignored) -> Georef."""
    return read_georef_yaml(path)[0]
