"""Grid headings: the eight directions a vehicle flies on the grid, their names, steps and angles.

Indices 0..7, 45 deg apart, counter-clockwise from east (0 E, 1 NE, 2 N, 3 NW, 4 W, 5 SW, 6 S,
7 SE), so a left turn adds one. A heading's step is the (dcol, drow) of the neighbour it moves to
(rows run south, so north is row - 1). Compass headings are degrees clockwise from north.
No dependencies beyond the standard library: the planner core, the map reader and the vehicles
share it.
"""

from __future__ import annotations

import math

from decsmu_base.errors import GeorefError

__all__ = [
    "HEADING_NAMES",
    "HEADING_STEPS",
    "compass_deg_to_heading",
    "heading_of_step",
    "heading_to_compass_deg",
    "parse_heading",
]

HEADING_NAMES = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")
# (dcol, drow) per heading, in HEADING_NAMES order.
HEADING_STEPS = ((1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1))


def heading_to_compass_deg(heading: int) -> float:
    """Grid heading index (0 = E, counter-clockwise) -> compass degrees (0 = N, clockwise)."""
    return (90.0 - 45.0 * heading) % 360.0


def compass_deg_to_heading(compass_deg: float) -> int:
    """Compass degrees -> the nearest of the 8 grid headings."""
    return int(round((90.0 - compass_deg) / 45.0)) % 8


def heading_of_step(east: float, north: float) -> int:
    """The grid heading nearest to the direction (east, north); E for (0, 0)."""
    if east == 0 and north == 0:
        return 0
    return round(math.degrees(math.atan2(north, east)) / 45.0) % 8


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
