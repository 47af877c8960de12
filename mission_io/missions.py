"""Mission items: grid path <-> MISSION_ITEM_INT list, and QGC WPL 110 text files.

A grid path (the planner's H cells, each (col, row)) becomes one NAV_WAYPOINT (command 16) per
cell, at the cell centre (`Georef.cell_to_latlon`), frame 6 (GLOBAL_RELATIVE_ALT_INT),
x = lat * 1e7, y = lon * 1e7, z = altitude_m, seq 0..H-1, autocontinue 1, mission_type 0.
`items_to_cells` goes back with `Georef.latlon_to_cell`.

QGC WPL 110 (QGC, Mission Planner, MAVProxy `wp load/save`): a first line ``QGC WPL 110``, then
one tab-separated line per item: seq, current, frame, command, param1..4, lat_deg, lon_deg, alt,
autocontinue. Coordinates are degrees in the file and 1e7-scaled integers in `MissionItem`.

Geofence items (mission_type 1, MAV_MISSION_TYPE_FENCE, moved by the same protocol as missions):
`fence_polygon_items` makes one polygon, one item per vertex, command 5001 (inclusion: stay
inside) or 5002 (exclusion: stay out), param1 = the polygon's vertex count, frame 0 (GLOBAL),
x, y = lat, lon * 1e7; `fence_circle_items` one circle, command 5003 / 5004, param1 = radius (m).
`fence_polygons` / `fence_circles` read them back. `home_item` is what an ArduPilot-style vehicle
holds as mission item 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from decsmu_base.georef import Georef
from mission_io.errors import MissionIoError

__all__ = [
    "FRAME_GLOBAL",
    "FRAME_GLOBAL_RELATIVE_ALT",
    "FRAME_GLOBAL_RELATIVE_ALT_INT",
    "MAV_CMD_NAV_LOITER_UNLIM",
    "MAV_CMD_NAV_WAYPOINT",
    "MissionFileError",
    "MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION",
    "MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION",
    "MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION",
    "MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION",
    "MAV_CMD_NAV_LAND",
    "MAV_CMD_NAV_TAKEOFF",
    "MISSION_TYPE_FENCE",
    "MISSION_TYPE_MISSION",
    "MissionItem",
    "fence_circle_items",
    "fence_circles",
    "fence_polygon_items",
    "fence_problem",
    "fence_polygons",
    "home_item",
    "items_to_cells",
    "path_to_items",
    "path_to_mission",
    "parse_wpl",
    "read_wpl",
    "renumbered",
    "same_mission",
    "wpl_text",
    "write_wpl",
]

FRAME_GLOBAL = 0
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION = 5003
MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION = 5004
FENCE_POLYGON_COMMANDS = (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
FENCE_CIRCLE_COMMANDS = (MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1
WPL_HEADER = "QGC WPL 110"


class MissionFileError(MissionIoError, ValueError):
    """A mission file that cannot be read: names the file and the line."""


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT, field for field (x, y: degrees * 1e7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7

    @classmethod
    def waypoint(
        cls, seq: int, lat_deg: float, lon_deg: float, altitude_m: float, frame: int = FRAME_GLOBAL_RELATIVE_ALT_INT
    ) -> MissionItem:
        return cls(
            seq,
            frame,
            MAV_CMD_NAV_WAYPOINT,
            0,
            1,
            0.0,
            0.0,
            0.0,
            0.0,
            round(lat_deg * 1e7),
            round(lon_deg * 1e7),
            float(altitude_m),
        )

    @classmethod
    def loiter_unlimited(
        cls,
        seq: int,
        lat_deg: float,
        lon_deg: float,
        altitude_m: float,
        radius_m: float = 0.0,
        frame: int = FRAME_GLOBAL_RELATIVE_ALT_INT,
    ) -> MissionItem:
        """NAV_LOITER_UNLIM: orbit (lat, lon) until told otherwise; param3 = radius (m, > 0 clockwise,
        0: the vehicle's default)."""
        return cls(
            seq,
            frame,
            MAV_CMD_NAV_LOITER_UNLIM,
            0,
            1,
            0.0,
            0.0,
            float(radius_m),
            0.0,
            round(lat_deg * 1e7),
            round(lon_deg * 1e7),
            float(altitude_m),
        )

    @classmethod
    def from_message(cls, msg: object) -> MissionItem:
        """From a MISSION_ITEM_INT, or a legacy MISSION_ITEM whose x/y are float degrees."""
        x, y = msg.x, msg.y  # type: ignore[attr-defined]
        if msg.get_type() == "MISSION_ITEM":  # type: ignore[attr-defined]
            x, y = _legacy_degrees_e7(x), _legacy_degrees_e7(y)
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,  # type: ignore[attr-defined]
            float(msg.param1),
            float(msg.param2),
            float(msg.param3),
            float(msg.param4),  # type: ignore[attr-defined]
            int(x),
            int(y),
            float(msg.z),
            getattr(msg, "mission_type", 0),
        )  # type: ignore[attr-defined]

    def same_as(self, other: MissionItem) -> bool:
        """Equal up to float32 rounding (MAVLink carries params and z as float32)."""

        def close(a: float, b: float) -> bool:
            return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-4)

        return (self.seq, self.frame, self.command, self.autocontinue, self.x, self.y, self.mission_type) == (
            other.seq,
            other.frame,
            other.command,
            other.autocontinue,
            other.x,
            other.y,
            other.mission_type,
        ) and all(
            close(a, b)
            for a, b in zip(
                (self.param1, self.param2, self.param3, self.param4, self.z),
                (other.param1, other.param2, other.param3, other.param4, other.z),
            )
        )


def home_item(lat_deg: float, lon_deg: float, altitude_m: float = 0.0) -> MissionItem:
    """Mission item 0 as an ArduPilot-style vehicle holds it (its home): NAV_WAYPOINT, frame 0
    (GLOBAL), altitude above sea level. Upload it as item 0 and a read-back compares equal."""
    return MissionItem.waypoint(0, lat_deg, lon_deg, altitude_m, frame=FRAME_GLOBAL)


def _fence_item(seq: int, command: int, param1: float, lat_deg: float, lon_deg: float) -> MissionItem:
    return MissionItem(
        seq, FRAME_GLOBAL, command, 0, 1, float(param1), 0.0, 0.0, 0.0,
        round(lat_deg * 1e7), round(lon_deg * 1e7), 0.0, MISSION_TYPE_FENCE,
    )  # fmt: skip


def fence_polygon_items(
    vertices_latlon: Sequence[tuple[float, float]], *, inclusion: bool = True, seq0: int = 0
) -> list[MissionItem]:
    """One fence polygon (>= 3 vertices (lat, lon), degrees) -> its items, seq from seq0."""
    if len(vertices_latlon) < 3:
        raise MissionIoError(f"a fence polygon needs at least 3 vertices, got {len(vertices_latlon)}")
    command = FENCE_POLYGON_COMMANDS[0 if inclusion else 1]
    n = len(vertices_latlon)
    return [_fence_item(seq0 + i, command, n, lat, lon) for i, (lat, lon) in enumerate(vertices_latlon)]


def fence_circle_items(
    lat_deg: float, lon_deg: float, radius_m: float, *, inclusion: bool = True, seq0: int = 0
) -> list[MissionItem]:
    """One fence circle (centre, radius in m) -> its one item, seq seq0."""
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise MissionIoError(f"a fence circle needs a radius > 0 m, got {radius_m}")
    return [_fence_item(seq0, FENCE_CIRCLE_COMMANDS[0 if inclusion else 1], radius_m, lat_deg, lon_deg)]


def fence_polygons(items: Iterable[MissionItem]) -> list[tuple[bool, list[tuple[float, float]]]]:
    """Fence items -> [(inclusion, [(lat, lon), ...]), ...], one per polygon, in order; circles
    are skipped (`fence_circles`). A polygon whose vertices do not come as param1 consecutive items
    of one command raises MissionIoError (`fence_problem` says why without raising)."""
    items = list(items)
    problem = fence_problem(items)
    if problem is not None:
        raise MissionIoError(problem)
    polygons: list[tuple[bool, list[tuple[float, float]]]] = []
    left = 0
    for item in items:
        if item.command not in FENCE_POLYGON_COMMANDS:
            continue
        if left == 0:
            polygons.append((item.command == MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, []))
            left = int(item.param1)
        polygons[-1][1].append((item.lat_deg, item.lon_deg))
        left -= 1
    return polygons


def fence_circles(items: Iterable[MissionItem]) -> list[tuple[bool, float, float, float]]:
    """Fence items -> [(inclusion, lat, lon, radius_m), ...] for the circles among them."""
    return [
        (item.command == MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, item.lat_deg, item.lon_deg, item.param1)
        for item in items
        if item.command in FENCE_CIRCLE_COMMANDS
    ]


def fence_problem(items: Sequence[MissionItem]) -> str | None:
    """Why a list of fence items is not a valid fence (None: it is): every polygon is param1 >= 3
    consecutive vertices of one command with that same param1; a circle's radius is > 0."""
    i = 0
    while i < len(items):
        item = items[i]
        if item.command in FENCE_CIRCLE_COMMANDS:
            if not (math.isfinite(item.param1) and item.param1 > 0):
                return f"fence item {i}: circle radius {item.param1} is not > 0"
            i += 1
            continue
        if item.command not in FENCE_POLYGON_COMMANDS:
            return f"fence item {i}: command {item.command} is not a fence command"
        n = item.param1
        if not (math.isfinite(n) and n == int(n) and n >= 3):
            return f"fence item {i}: vertex count {n} is not an integer >= 3"
        run = items[i : i + int(n)]
        if len(run) < n or any((v.command, v.param1) != (item.command, n) for v in run):
            return f"fence item {i}: a polygon of {int(n)} vertices is not {int(n)} consecutive items"
        i += int(n)
    return None


def path_to_items(path: Iterable[Sequence[int]], georef: Georef, altitude_m: float | None = None) -> list[MissionItem]:
    """Grid cells (col, row) -> one NAV_WAYPOINT per cell at its centre (see module docstring)."""
    alt = georef.altitude_m if altitude_m is None else altitude_m
    items = []
    for seq, cell in enumerate(path):
        col, row = int(cell[0]), int(cell[1])
        lat, lon = georef.cell_to_latlon(col, row)
        items.append(MissionItem.waypoint(seq, lat, lon, alt))
    return items


def path_to_mission(
    path: Sequence[Sequence[int]], georef: Georef, altitude_m: float | None = None
) -> list[MissionItem]:
    """The waypoints of `path_to_items`, then NAV_LOITER_UNLIM at the last cell: a vehicle whose next
    mission does not come (a lost link, a dead planner) circles there instead of flying away."""
    items = path_to_items(path, georef, altitude_m)
    last = items[-1]
    items.append(MissionItem.loiter_unlimited(len(items), last.lat_deg, last.lon_deg, last.z))
    return items


def items_to_cells(items: Iterable[MissionItem], georef: Georef) -> list[tuple[int, int]]:
    """Mission items -> the (col, row) cell that holds each item's position."""
    return [georef.latlon_to_cell(item.lat_deg, item.lon_deg) for item in items]


def _wpl_degrees(scaled: int) -> str:
    # MAVProxy reads a WPL coordinate with int(deg * 1e7), truncating toward zero, where others
    # round; a quarter-unit bias away from zero makes both recover exactly our integer.
    biased = scaled + (0.25 if scaled >= 0 else -0.25)
    return f"{biased / 1e7:.9f}"


def wpl_text(items: Sequence[MissionItem]) -> str:
    """Items -> QGC WPL 110 text; whether a reader rounds or truncates deg * 1e7, it gets item.x/y back."""
    lines = [WPL_HEADER]
    for item in items:
        lines.append(
            "\t".join(
                [
                    str(item.seq),
                    str(item.current),
                    str(item.frame),
                    str(item.command),
                    *(f"{p:.8g}" for p in (item.param1, item.param2, item.param3, item.param4)),
                    _wpl_degrees(item.x),
                    _wpl_degrees(item.y),
                    f"{item.z:.6f}",
                    str(item.autocontinue),
                ]
            )
        )
    return "\n".join(lines) + "\n"


def parse_wpl(text: str, source: str = "<text>") -> list[MissionItem]:
    """QGC WPL 110 text -> items; MissionFileError names the line that is wrong."""
    lines = text.splitlines()
    if not lines or not lines[0].strip().startswith("QGC WPL"):
        raise MissionFileError(f"{source}: line 1 is not a 'QGC WPL 110' header")
    version = lines[0].split()[-1]
    if version != "110":
        raise MissionFileError(f"{source}: QGC WPL version {version!r} is not 110")
    items = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 12:
            raise MissionFileError(f"{source}: line {number} has {len(fields)} fields, expected 12")
        try:
            seq, current, frame, command = (int(f) for f in fields[:4])
            p1, p2, p3, p4, lat, lon, alt = (float(f) for f in fields[4:11])
            autocontinue = int(fields[11])
        except ValueError:
            raise MissionFileError(f"{source}: line {number} has a field that is not a number") from None
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
            raise MissionFileError(f"{source}: line {number}: lat/lon {lat}, {lon} out of range")
        items.append(
            MissionItem(
                seq, frame, command, current, autocontinue, p1, p2, p3, p4, round(lat * 1e7), round(lon * 1e7), alt
            )
        )
    for index, item in enumerate(items):
        if item.seq != index:
            raise MissionFileError(f"{source}: item {index} has seq {item.seq}; seqs must run 0, 1, 2, ...")
    return items


def write_wpl(path: str | Path, items: Sequence[MissionItem]) -> None:
    Path(path).write_text(wpl_text(items))


def read_wpl(path: str | Path) -> list[MissionItem]:
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionFileError(f"{path}: cannot read: {exc}") from None
    return parse_wpl(text, str(path))


def same_mission(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """The same items in the same order (`MissionItem.same_as` each)."""
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b))


def renumbered(items: Sequence[MissionItem]) -> list[MissionItem]:
    """The same items with seq 0..n-1 (after concatenating or slicing missions)."""
    return [replace(item, seq=i) for i, item in enumerate(items)]


_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def _legacy_degrees_e7(degrees: float) -> int:
    """A legacy MISSION_ITEM's float degrees as MISSION_ITEM_INT's degrees * 1e7 (int32). What no int32
    holds (NaN, +-inf, beyond +-214.7 degrees: only a hostile or broken sender) becomes the int32 bound
    on its side (NaN: the upper one), outside every valid latitude and longitude, so a vehicle refuses
    it (MAV_MISSION_INVALID_PARAM5_X / PARAM6_Y) and a read-back finds it different, instead of
    round() raising ValueError / OverflowError out of the protocol code."""
    if math.isnan(degrees):
        return _INT32_MAX
    scaled = degrees * 1e7
    if scaled >= _INT32_MAX:
        return _INT32_MAX
    if scaled <= _INT32_MIN:
        return _INT32_MIN
    return round(scaled)
