"""Mission exports for ground stations: a QGroundControl `.plan` and a WPL 110 `.waypoints` per
vehicle, and one `mission.kml` for Google Earth (`planner run --export DIR`, `planner replay LOG
--export DIR`; docs/run.md, "Exports").

The writers are pure: routes in lat/lon, the mission area and the geofence in lon/lat (shapely,
as GeoJSON orders them) in, file contents out (`export_files`); `write_export_dir` puts them on
disk, all or nothing, never over an existing file. `run_exports` is the glue for an offline run
(a map and the cells flown), planner/replay/export.py the one for a log (the missions sent).

Layouts (what each reader expects):

- ``uav{sysid}.plan``: QGroundControl's JSON plan. ``fileType`` "Plan", ``version`` 1,
  ``groundStation``; ``mission`` (version 2, ``firmwareType`` 3 ArduPilot, ``vehicleType`` 1
  fixed wing, ``cruiseSpeed`` the config's airspeed, ``hoverSpeed``, ``globalPlanAltitudeMode`` 1
  relative, ``plannedHomePosition`` [lat, lon, alt], ``items``: one ``SimpleItem`` per waypoint,
  frame 3 (relative altitude), ``params`` [p1, 0, 0, null, lat, lon, alt], ``doJumpId`` from 1);
  ``geoFence`` (version 2: ``polygons`` [{inclusion, polygon: [[lat, lon], ...] clockwise, not
  closed, version 1}], ``circles`` [{circle: {center: [lat, lon], radius: m}, inclusion, version
  1}]); ``rallyPoints`` (version 2, no points).
- ``uav{sysid}.waypoints``: QGC WPL 110 (MAVProxy ``wp load``, Mission Planner): item 0 is home
  (frame 0, current 1), then the waypoints, frame 3, tab-separated (mission_io.missions.wpl_text).
- ``mission.kml``: KML 2.2; the mission area, the geofence's inclusion area when it is another
  polygon, each no-fly zone as Polygons, and each vehicle's route as a LineString
  (``relativeToGround``); coordinates are ``lon,lat,alt``, as KML orders them.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Point, Polygon
from shapely.geometry.polygon import orient

from decsmu_base.georef import EARTH_RADIUS_M, Georef
from mission_io.missions import (
    FRAME_GLOBAL_RELATIVE_ALT,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
    home_item,
    wpl_text,
)
from planner.errors import PlannerError

__all__ = [
    "KML_NAME",
    "CircleZone",
    "Geofence",
    "VehicleRoute",
    "Waypoint",
    "area_from_mask",
    "breach_warnings",
    "check_export_dir",
    "export_files",
    "export_geometry",
    "export_names",
    "fence_breaches",
    "flyable_box",
    "kml_text",
    "make_geofence",
    "plan_json",
    "route_from_cells",
    "run_exports",
    "waypoints_text",
    "write_export_dir",
]

KML_NAME = "mission.kml"
KML_NS = "http://www.opengis.net/kml/2.2"
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_FIXED_WING = 1
QGC_ALTITUDE_MODE_RELATIVE = 1
HOVER_SPEED_M_S = 5.0  # QGC wants one; a fixed wing never hovers
AREA_SIMPLIFY_CELLS = 0.5  # the cell outline of a raster's area, simplified to within half a cell
CIRCLE_KML_VERTICES = 72  # a circular zone drawn in KML, as a polygon of this many vertices


@dataclass(frozen=True)
class Waypoint:
    """One mission item of a route: a position (degrees, metres above home) and its command."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    command: int = MAV_CMD_NAV_WAYPOINT
    param1: float = 0.0


@dataclass(frozen=True)
class VehicleRoute:
    """One vehicle's route: its sysid (the file names), waypoints in flying order and its home."""

    sysid: int
    waypoints: tuple[Waypoint, ...]
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float = 0.0


@dataclass(frozen=True)
class CircleZone:
    """A circular no-fly zone: centre (lat, lon degrees) and radius in metres."""

    lat_deg: float
    lon_deg: float
    radius_m: float


@dataclass(frozen=True)
class Geofence:
    """A plan's geofence, lon/lat shapely polygons: stay inside one of `inclusion`, out of every
    `exclusion` polygon and every (exclusion) circle."""

    inclusion: tuple[Polygon, ...]
    exclusion: tuple[Polygon, ...] = ()
    circles: tuple[CircleZone, ...] = ()


# --- geometry -------------------------------------------------------------------------------


def _to_lonlat(georef: Georef):
    size = georef.cell_size_m

    def transform(xy: np.ndarray) -> np.ndarray:
        lat, lon = georef.xy_m_to_latlon(xy[:, 0] * size, xy[:, 1] * size)
        return np.column_stack([lon, lat])

    return transform


def area_from_mask(mask: np.ndarray, georef: Georef, tolerance_cells: float = AREA_SIMPLIFY_CELLS):
    """The outline of the mission cells (rows, cols) in lon/lat: the union of their squares,
    simplified to within `tolerance_cells` (topology kept). A (Multi)Polygon; empty for no cells."""
    mask = np.asarray(mask, dtype=bool)
    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    steps = np.diff(padded, axis=1)
    rows, starts = np.nonzero(steps == 1)
    _, ends = np.nonzero(steps == -1)  # row-major: the n-th end closes the n-th start
    cells = shapely.union_all(shapely.box(starts, rows, ends, rows + 1))
    if tolerance_cells > 0:
        cells = cells.simplify(tolerance_cells, preserve_topology=True)
    return shapely.transform(cells, _to_lonlat(georef))


def flyable_box(georef: Georef, rows: int, cols: int, margin_cells: int) -> Polygon:
    """The flyable area, the raster plus `margin_cells` on every side (what `planner serve
    --fence` uploads), as a lon/lat polygon of the outer cell edges."""
    c0 = r0 = -margin_cells
    c1, r1 = cols + margin_cells, rows + margin_cells
    return shapely.transform(shapely.box(c0, r0, c1, r1), _to_lonlat(georef))


def _polygons(geometry: Any) -> list[Polygon]:
    if geometry is None or geometry.is_empty:
        return []
    if isinstance(geometry, Polygon):
        return [geometry]
    if isinstance(geometry, MultiPolygon) or hasattr(geometry, "geoms"):
        return [p for g in geometry.geoms for p in _polygons(g)]
    return []


def _zone_parts(zone: Any, index: int) -> tuple[list[Polygon], list[CircleZone]]:
    """One no-fly zone -> (polygons, circles). A circle is a `CircleZone` or a (shapely Point
    (lon, lat), radius_m) pair: only where the map says it is one; every area geometry stays a
    polygon (its holes dropped: the zone's whole outline is kept out of)."""
    if isinstance(zone, CircleZone):
        return [], [zone]
    if isinstance(zone, (tuple, list)) and len(zone) == 2 and isinstance(zone[0], Point):
        point, radius = zone
        return [], [CircleZone(float(point.y), float(point.x), float(radius))]
    polygons = _polygons(zone) if hasattr(zone, "geom_type") else []
    if not polygons:
        kind = getattr(zone, "geom_type", type(zone).__name__)
        raise PlannerError(f"no-fly zone {index + 1}: a {kind} is no area (a polygon, or a circle with a radius)")
    return [Polygon(p.exterior) for p in polygons], []


def make_geofence(inclusion: Any, zones: Iterable[Any] | None = None) -> Geofence:
    """The geofence of a plan: the inclusion (Multi)Polygon (lon/lat; each hole becomes an
    exclusion polygon) and the no-fly zones (exclusion polygons and circles)."""
    polygons = _polygons(inclusion)
    if not polygons:
        raise PlannerError("the export's geofence has no inclusion area")
    exclusion = [Polygon(ring) for p in polygons for ring in p.interiors]
    circles: list[CircleZone] = []
    for index, zone in enumerate(zones or ()):
        zone_polygons, zone_circles = _zone_parts(zone, index)
        exclusion += zone_polygons
        circles += zone_circles
    return Geofence(tuple(Polygon(p.exterior) for p in polygons), tuple(exclusion), tuple(circles))


def _distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine), metres."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


def fence_breaches(route: VehicleRoute, fence: Geofence) -> int:
    """How many of the route's waypoints lie outside every inclusion polygon or inside a no-fly zone."""
    inside = shapely.union_all(fence.inclusion)
    keep_out = shapely.union_all(fence.exclusion) if fence.exclusion else None
    count = 0
    for w in route.waypoints:
        point = Point(w.lon_deg, w.lat_deg)
        if not inside.covers(point) or (keep_out is not None and keep_out.contains(point)):
            count += 1
        elif any(_distance_m(w.lat_deg, w.lon_deg, c.lat_deg, c.lon_deg) < c.radius_m for c in fence.circles):
            count += 1
    return count


def _circle_ring(circle: CircleZone, n: int = CIRCLE_KML_VERTICES) -> list[tuple[float, float]]:
    """A circle as n (lon, lat) vertices, in the local equirectangular projection at its centre."""
    m_per_deg_lat = EARTH_RADIUS_M * math.pi / 180.0
    m_per_deg_lon = m_per_deg_lat * math.cos(math.radians(circle.lat_deg))
    return [
        (
            circle.lon_deg + circle.radius_m * math.sin(a) / m_per_deg_lon,
            circle.lat_deg + circle.radius_m * math.cos(a) / m_per_deg_lat,
        )
        for a in (2 * math.pi * k / n for k in range(n))
    ]


# --- routes ---------------------------------------------------------------------------------


def route_from_cells(
    sysid: int,
    cells: np.ndarray,
    georef: Georef,
    *,
    home_latlon: tuple[float, float] | None = None,
    altitude_m: float | None = None,
) -> VehicleRoute:
    """A path of grid cells (k, 2) (col, row) -> one waypoint per cell, at its centre, at the map's
    altitude (every cell: exact, the path as flown); home `home_latlon` or the first cell."""
    alt = georef.altitude_m if altitude_m is None else float(altitude_m)
    waypoints = tuple(Waypoint(*georef.cell_to_latlon(int(c), int(r)), alt) for c, r in np.asarray(cells))
    if not waypoints:
        raise PlannerError(f"uav{sysid}: no waypoints to export")
    lat, lon = home_latlon if home_latlon is not None else (waypoints[0].lat_deg, waypoints[0].lon_deg)
    return VehicleRoute(int(sysid), waypoints, float(lat), float(lon))


# --- the writers ----------------------------------------------------------------------------


def _ring_latlon(polygon: Polygon) -> list[list[float]]:
    """A polygon's outline for QGC: [[lat, lon], ...] clockwise on the map, not closed."""
    ring = orient(Polygon(polygon.exterior), sign=-1.0).exterior.coords[:-1]
    return [[lat, lon] for lon, lat in ring]


def plan_json(
    route: VehicleRoute, fence: Geofence, *, cruise_speed_m_s: float, ground_station: str = "DECSMU planner"
) -> dict[str, Any]:
    """QGroundControl's plan of one route and the geofence (the layout in the module docstring)."""
    items = [
        {
            "AMSLAltAboveTerrain": None,
            "Altitude": w.alt_m,
            "AltitudeMode": QGC_ALTITUDE_MODE_RELATIVE,
            "autoContinue": True,
            "command": w.command,
            "doJumpId": i + 1,
            "frame": FRAME_GLOBAL_RELATIVE_ALT,
            "params": [w.param1, 0, 0, None, w.lat_deg, w.lon_deg, w.alt_m],
            "type": "SimpleItem",
        }
        for i, w in enumerate(route.waypoints)
    ]
    polygons = [{"inclusion": True, "polygon": _ring_latlon(p), "version": 1} for p in fence.inclusion]
    polygons += [{"inclusion": False, "polygon": _ring_latlon(p), "version": 1} for p in fence.exclusion]
    circles = [
        {"circle": {"center": [c.lat_deg, c.lon_deg], "radius": c.radius_m}, "inclusion": False, "version": 1}
        for c in fence.circles
    ]
    return {
        "fileType": "Plan",
        "geoFence": {"circles": circles, "polygons": polygons, "version": 2},
        "groundStation": ground_station,
        "mission": {
            "cruiseSpeed": cruise_speed_m_s,
            "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "globalPlanAltitudeMode": QGC_ALTITUDE_MODE_RELATIVE,
            "hoverSpeed": HOVER_SPEED_M_S,
            "items": items,
            "plannedHomePosition": [route.home_lat_deg, route.home_lon_deg, route.home_alt_m],
            "vehicleType": MAV_TYPE_FIXED_WING,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def waypoints_text(route: VehicleRoute) -> str:
    """QGC WPL 110: item 0 home (frame 0, current 1), then the waypoints (frame 3)."""
    home = home_item(route.home_lat_deg, route.home_lon_deg, route.home_alt_m)
    items = [replace(home, current=1)]
    for seq, w in enumerate(route.waypoints, start=1):
        item = MissionItem.waypoint(seq, w.lat_deg, w.lon_deg, w.alt_m, frame=FRAME_GLOBAL_RELATIVE_ALT)
        items.append(replace(item, command=w.command, param1=float(w.param1)))
    return wpl_text(items)


def _coordinates(points: Iterable[Sequence[float]]) -> str:
    return " ".join(f"{lon:.9f},{lat:.9f},{alt:g}" for lon, lat, alt in points)


def _kml_polygon(parent: ET.Element, polygon: Polygon) -> None:
    element = ET.SubElement(parent, "Polygon")
    ET.SubElement(element, "tessellate").text = "1"
    rings = [("outerBoundaryIs", polygon.exterior)] + [("innerBoundaryIs", r) for r in polygon.interiors]
    for tag, ring in rings:
        linear = ET.SubElement(ET.SubElement(element, tag), "LinearRing")
        ET.SubElement(linear, "coordinates").text = _coordinates((x, y, 0) for x, y in ring.coords)


def _placemark(document: ET.Element, name: str, style: str) -> ET.Element:
    placemark = ET.SubElement(document, "Placemark")
    ET.SubElement(placemark, "name").text = name
    ET.SubElement(placemark, "styleUrl").text = f"#{style}"
    return placemark


def _kml_area(document: ET.Element, name: str, style: str, polygons: Sequence[Polygon]) -> None:
    if not polygons:
        return
    placemark = _placemark(document, name, style)
    parent = ET.SubElement(placemark, "MultiGeometry") if len(polygons) > 1 else placemark
    for polygon in polygons:
        _kml_polygon(parent, polygon)


def kml_text(name: str, area: Any, fence: Geofence, routes: Sequence[VehicleRoute]) -> str:
    """One KML document: the mission area, the flyable area (the fence's inclusion polygons, when
    not the area itself), the no-fly zones and one LineString per route (lon,lat,alt)."""
    kml = ET.Element("kml", xmlns=KML_NS)
    document = ET.SubElement(kml, "Document")
    ET.SubElement(document, "name").text = name
    for style, line, fill in (
        ("area", "ff00aa00", "4000aa00"),
        ("flyable", "ffaaaaaa", "00ffffff"),
        ("zone", "ff0000ff", "600000ff"),
        ("route", "ff00ffff", "00ffffff"),
    ):
        element = ET.SubElement(document, "Style", id=style)
        line_style = ET.SubElement(element, "LineStyle")
        ET.SubElement(line_style, "color").text = line
        ET.SubElement(line_style, "width").text = "2"
        ET.SubElement(ET.SubElement(element, "PolyStyle"), "color").text = fill
    area_polygons = _polygons(area)
    _kml_area(document, "mission area", "area", area_polygons)
    outline = shapely.union_all([Polygon(p.exterior) for p in area_polygons]) if area_polygons else None
    if outline is None or not shapely.union_all(fence.inclusion).equals(outline):
        _kml_area(document, "flyable area (geofence)", "flyable", list(fence.inclusion))
    zones = [*fence.exclusion, *(Polygon(_circle_ring(c)) for c in fence.circles)]
    for index, zone in enumerate(zones):
        _kml_area(document, f"no-fly zone {index + 1}", "zone", [zone])
    for route in routes:
        placemark = _placemark(document, f"uav{route.sysid}", "route")
        line = ET.SubElement(placemark, "LineString")
        ET.SubElement(line, "altitudeMode").text = "relativeToGround"
        ET.SubElement(line, "coordinates").text = _coordinates((w.lon_deg, w.lat_deg, w.alt_m) for w in route.waypoints)
    ET.indent(kml)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(kml, encoding="unicode") + "\n"


def export_names(sysids: Iterable[int]) -> list[str]:
    """The files an export writes for these vehicles: uav{sysid}.plan, uav{sysid}.waypoints, mission.kml."""
    return [f"uav{s}.{ext}" for s in sysids for ext in ("plan", "waypoints")] + [KML_NAME]


def export_files(
    routes: Sequence[VehicleRoute], *, name: str, area: Any, fence: Geofence, cruise_speed_m_s: float
) -> dict[str, str]:
    """Every file of an export, name -> text: a .plan and a .waypoints per route, one mission.kml."""
    import json

    sysids = [r.sysid for r in routes]
    if len(set(sysids)) != len(sysids):
        raise PlannerError(f"two routes for one sysid in {sysids}")
    files: dict[str, str] = {}
    for route in routes:
        plan = plan_json(route, fence, cruise_speed_m_s=cruise_speed_m_s)
        files[f"uav{route.sysid}.plan"] = json.dumps(plan, indent=2) + "\n"
        files[f"uav{route.sysid}.waypoints"] = waypoints_text(route)
    files[KML_NAME] = kml_text(name, area, fence, routes)
    return files


# --- on disk --------------------------------------------------------------------------------


def check_export_dir(out_dir: str | Path, names: Iterable[str] = (), *, option: str = "--export") -> None:
    """Fail now, before the work, when `out_dir` cannot take the export: not a folder, a parent
    that is not one, or a file of `names` already there (files are never overwritten)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PlannerError(f"{option} {out_dir}: exists and is not a folder")
    existing = next((Path(out_dir, n) for n in names if os.path.lexists(Path(out_dir, n))), None)
    if existing is not None:
        raise PlannerError(
            f"{option} {out_dir}: {existing} exists; exports never overwrite (remove it or give another DIR)"
        )
    ancestor = out_dir
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise PlannerError(f"{option} {out_dir}: {ancestor} is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PlannerError(f"{option} {out_dir}: {ancestor} is not writable")


def _link_new(source: Path, target: Path, what: str) -> None:
    """Give `source` the name `target`, which must not exist (a hard link: exclusive and atomic)."""
    try:
        os.link(source, target)
    except FileExistsError:
        raise PlannerError(
            f"{what}: {target} exists; exports never overwrite (remove it or give another DIR)"
        ) from None
    except OSError:  # a file system without hard links: rename, after one more look
        if os.path.lexists(target):
            raise PlannerError(f"{what}: {target} exists; exports never overwrite") from None
        os.rename(source, target)


def write_export_dir(out_dir: str | Path, files: Mapping[str, str], *, option: str = "--export") -> list[Path]:
    """Write `files` into `out_dir` (made if missing), all or nothing: each is written whole to a
    temporary folder inside it, then linked to its name, which fails if the name exists (an
    exclusive create, never an overwrite); on any failure the files linked so far are removed.
    PlannerError, one line naming the file or the folder."""
    out_dir = Path(out_dir)
    check_export_dir(out_dir, files, option=option)
    made = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out_dir))
    except OSError as exc:
        raise PlannerError(f"{option} {out_dir}: cannot write there: {exc.strerror or exc}") from None
    done: list[Path] = []
    try:
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        for name in files:
            _link_new(tmp / name, out_dir / name, f"{option} {out_dir}")
            done.append(out_dir / name)
    except BaseException as exc:
        for path in done:
            path.unlink(missing_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        if made:
            with contextlib.suppress(OSError):
                out_dir.rmdir()  # only if nothing else came into it meanwhile
        if isinstance(exc, OSError):
            where = exc.filename or out_dir
            raise PlannerError(f"{option} {out_dir}: cannot write {where}: {exc.strerror or exc}") from None
        raise
    shutil.rmtree(tmp, ignore_errors=True)
    return done


# --- an offline run -------------------------------------------------------------------------


def run_exports(
    mission_map: Any, paths: np.ndarray, *, margin_cells: int, cruise_speed_m_s: float
) -> tuple[dict[str, str], list[str]]:
    """An offline run's export: vehicle i (sysid i + 1) flies paths[i], (k, 2) cells; the area and
    the geofence of `export_geometry`; home the map's `launch_latlon`, else each start cell.
    Returns (files, warnings: one line per route that breaches the fence)."""
    georef = mission_map.georef
    if georef is None:
        raise PlannerError(f"--export: map {mission_map.source} has no georeference (north_west_corner_lat_deg, ...)")
    area, fence = export_geometry(mission_map.mission, georef, margin_cells, mission_map)
    launch = getattr(mission_map, "launch_latlon", None)
    home = (float(launch[0]), float(launch[1])) if launch is not None else None
    routes = [route_from_cells(i + 1, path, georef, home_latlon=home) for i, path in enumerate(paths)]
    files = export_files(routes, name=mission_map.name, area=area, fence=fence, cruise_speed_m_s=cruise_speed_m_s)
    return files, breach_warnings(routes, fence)


def export_geometry(
    mission: np.ndarray, georef: Georef, margin_cells: int, mission_map: Any = None
) -> tuple[Any, Geofence]:
    """(the mission area, the geofence) of an export, lon/lat. The area is the map's `area_lonlat`
    when it has one (an area map), else the outline of the mission cells; the geofence's inclusion
    polygon is `area_lonlat`, else the flyable area (the raster plus the margin: the paths fly the
    margin, so a fence at the cell outline would be breached by the plan itself); its exclusions
    the map's `zones_lonlat` (and the area's holes)."""
    rows, cols = np.asarray(mission).shape
    area = getattr(mission_map, "area_lonlat", None)
    inclusion = area if area is not None else flyable_box(georef, rows, cols, margin_cells)
    if area is None:
        area = area_from_mask(mission, georef)
    return area, make_geofence(inclusion, getattr(mission_map, "zones_lonlat", None))


def breach_warnings(routes: Sequence[VehicleRoute], fence: Geofence) -> list[str]:
    """One line per route with waypoints outside the geofence (outside its area, or in a zone)."""
    lines = []
    for route in routes:
        n = fence_breaches(route, fence)
        if n:
            lines.append(f"uav{route.sysid}: {n} of {len(route.waypoints)} waypoints outside the exported geofence")
    return lines
