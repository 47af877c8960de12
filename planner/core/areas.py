"""Area maps: a search area drawn on the Earth -> mission raster, no-fly cells, georeference, launch.

Three formats, chosen by suffix (planner.core.maps.load_map dispatches here; docs/maps.md):

- GeoJSON (``.geojson``, ``.json``; RFC 7946, positions [lon, lat]): a bare Polygon or
  MultiPolygon, a Feature, or a FeatureCollection. A feature is the area unless its properties
  say otherwise: ``"role": "no-fly"`` (also ``nofly``, ``no_fly``, ``exclusion``) or
  ``"nofly": true`` / ``"no_fly": true`` / ``"no-fly": true`` make it a no-fly zone (a Polygon,
  a MultiPolygon, or a Point with ``radius_m``: a circle), ``"role": "launch"`` a launch point; a
  Point feature without a role is the launch point. ``"role": "area"`` is the default. An
  unknown role is refused (a typo must not turn a no-fly zone into area).
- KML (``.kml``): every Placemark's Polygons (outer and inner boundaries; inside MultiGeometry
  too) and Points. A Placemark is no-fly when its ``name`` begins with "no-fly", "no fly" or
  "nofly" (any case), or its ExtendedData has ``role`` = no-fly (``Data`` or ``SimpleData``) or
  ``nofly`` / ``no_fly`` = true; a no-fly Point needs ExtendedData ``radius_m`` (a circle). A
  Point that is not no-fly is the launch point.
- QGroundControl plan (``.plan``, JSON, positions [lat, lon]): ``geoFence.polygons[]`` and
  ``geoFence.circles[]`` with ``inclusion: true`` are the area, those with ``inclusion: false``
  no-fly zones; ``mission.plannedHomePosition`` [lat, lon, alt] is the launch point.

Holes (GeoJSON's later rings, KML's innerBoundaryIs) are not part of the area: their cells are
not searched, but they may be flown over. Only explicit zones are no-fly.

Projection and raster: the area's lon/lat bounds' centre is the centre of a local azimuthal
equidistant frame (decsmu_base.georef.local_frame); the vertices are projected (edges are straight
in that frame) and the raster covers the projected area's bounds, in square cells of ``cell_m``,
and any part of a zone within ZONE_REACH_CELLS of them (the flyable margin around the raster).
A cell is a mission cell when its centre is strictly inside the area (holes excluded), and
forbidden when its square intersects a zone (circles are buffered in their own centre's frame,
64 segments); a forbidden cell is never a mission cell. The georeference names the raster's
north-west corner and the projection centre, so cell -> lat/lon goes back through the same frame.

Launch starts (``launch_starts``): n cells on a circle of radius max(2, n / pi) cells around
the launch cell (clamped onto the raster), UAV 0 (sysid 1) on the side towards the mission's
centre and the others spread evenly counter-clockwise, each heading away from the launch cell
(the nearest of the 8 grid headings); a cell that is forbidden, taken or next to a taken one moves to the nearest cell that is not.

Every problem raises MapError, one line naming the file and where in it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj.enums import TransformDirection
from shapely.validation import explain_validity

from decsmu_base.georef import Georef, GeorefError, local_frame
from planner.errors import MapError

__all__ = ["AREA_SUFFIXES", "ZONE_REACH_CELLS", "Area", "AreaRaster", "launch_starts", "load_area", "read_area"]

AREA_SUFFIXES = (".geojson", ".json", ".kml", ".plan")
# Zones within this many cells of the area's bounds grow the raster so that they are forbidden
# in the flyable margin too (the default margin is H = 7 cells).
ZONE_REACH_CELLS = 16
_CIRCLE_SEGMENTS = 64
_ROLES = {
    "area": "area", "mission": "area", "search": "area",
    "no-fly": "no-fly", "nofly": "no-fly", "no_fly": "no-fly", "no fly": "no-fly", "exclusion": "no-fly",
    "launch": "launch", "home": "launch",
}  # fmt: skip
_NOFLY_FLAGS = ("nofly", "no_fly", "no-fly")
_KML_NOFLY_NAMES = ("no-fly", "no fly", "nofly", "no_fly")
_STRIP_CELLS = 1 << 20  # cells sampled at a time (bounded memory on big grids)


@dataclass(frozen=True)
class Area:
    """What an area file says, in lon/lat (shapely: x lon, y lat): the area (holes are not area),
    the no-fly zones (circles as polygons), the launch point (lat, lon) or None."""

    area: shapely.Geometry
    zones: tuple[shapely.Geometry, ...]
    launch_latlon: tuple[float, float] | None


@dataclass(frozen=True)
class AreaRaster:
    """An area on its raster: mission and forbidden (rows, cols) bool, the georeference of the frame."""

    mission: np.ndarray
    forbidden: np.ndarray
    georef: Georef
    area: Area

    def map_fields(self) -> dict[str, Any]:
        """The planner.core.maps.MissionMap fields it gives (forbidden None when no cell is)."""
        return dict(
            mission=self.mission,
            georef=self.georef,
            forbidden=self.forbidden if self.forbidden.any() else None,
            area_lonlat=self.area.area,
            zones_lonlat=self.area.zones,
            launch_latlon=self.area.launch_latlon,
        )


def load_area(
    path: Path,
    *,
    cell_m: float | None,
    altitude_m: float | None = None,
    check_grid: Callable[[int, int], None] | None = None,
    max_cells: int | None = None,
    grid_size: tuple[int, int] | None = None,
    invert: bool = False,
) -> AreaRaster:
    """Read an area file and rasterise it at ``cell_m`` metres a cell (module docstring).

    ``check_grid(cols, rows)`` is called once the grid's size is known, before any cell is
    sampled (the CLI's memory estimate); without it a grid over ``max_cells`` is refused.
    ``grid_size`` and ``invert`` (load_map's options for rasters) are refused."""
    where = f"map {path}"
    if grid_size is not None:
        raise MapError(f"{where}: an area map's grid comes from its cell size (cell_m, --cell-m), not a grid size")
    if invert:
        raise MapError(f"{where}: invert is for PNG and shape maps, not area maps")
    if not path.is_file():
        raise MapError(f"{where}: no such file")
    if cell_m is None:
        raise MapError(
            f"{where}: an area map needs a cell size: cell_m (planner: --cell-m M, or --altitude-m A with --fov-deg F)"
        )
    if isinstance(cell_m, bool) or not isinstance(cell_m, (int, float)) or not math.isfinite(cell_m) or cell_m <= 0:
        raise MapError(f"{where}: cell size {cell_m!r} must be a finite number of metres > 0")
    area = read_area(path)
    return rasterise(area, where, float(cell_m), altitude_m, check_grid, max_cells)


def read_area(path: Path) -> Area:
    """The area, zones and launch point of a GeoJSON, KML or .plan file."""
    suffix = path.suffix.lower()
    if suffix == ".kml":
        return _read_kml(path)
    if suffix == ".plan":
        return _read_plan(path)
    if suffix in (".geojson", ".json"):
        return _read_geojson(path)
    raise MapError(f"map {path}: not an area file (suffix {path.suffix or 'missing'!r})")


# --- geometry checks shared by the readers ------------------------------------------------------


def _position(value: Any, where: str, *, lat_first: bool) -> tuple[float, float]:
    """A position -> (lon, lat), checked: finite numbers, |lat| <= 90, |lon| <= 180."""
    order = "[lat, lon]" if lat_first else "[lon, lat]"
    if not isinstance(value, (list, tuple)) or len(value) < 2:
        raise MapError(f"{where} must be a position {order}, not {_short(value)}")
    for v in value[:2]:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MapError(f"{where} must be a position {order} of finite numbers, not {_short(value)}")
    lat, lon = (value[0], value[1]) if lat_first else (value[1], value[0])
    if not -90.0 <= lat <= 90.0:
        swapped = " (swapped? positions here are " + order + ")" if abs(lon) <= 90.0 else ""
        raise MapError(f"{where}: latitude {lat:g} is outside [-90, 90]{swapped}")
    if not -180.0 <= lon <= 180.0:
        raise MapError(f"{where}: longitude {lon:g} is outside [-180, 180]")
    return float(lon), float(lat)


def _ring(points: Any, where: str, *, lat_first: bool = False, closed: bool = True) -> list[tuple[float, float]]:
    """A linear ring of positions -> [(lon, lat), ...]; ``closed``: first == last is required."""
    if not isinstance(points, (list, tuple)):
        raise MapError(f"{where} must be a list of positions, not {_short(points)}")
    ring = [_position(p, f"{where}[{i}]", lat_first=lat_first) for i, p in enumerate(points)]
    if closed:
        if len(ring) < 4:
            raise MapError(f"{where} has {len(ring)} positions: a closed ring needs at least 4 (first = last)")
        if ring[0] != ring[-1]:
            raise MapError(
                f"{where} does not close: its first position {_fmt(ring[0])} and its last {_fmt(ring[-1])} differ"
            )
    else:
        if len(ring) > 1 and ring[0] == ring[-1]:
            ring = ring[:-1]
        if len(ring) < 3:
            raise MapError(f"{where} has {len(ring)} distinct positions: a polygon needs at least 3")
    return ring


def _polygon(shell: list, holes: list, where: str) -> shapely.Polygon:
    polygon = shapely.Polygon(shell, holes)
    if not polygon.is_valid:
        raise MapError(f"{where} is not a valid polygon: {_validity(polygon)}")
    if polygon.area == 0:
        raise MapError(f"{where} has no area")
    return polygon


def _validity(geometry: shapely.Geometry) -> str:
    """explain_validity, its [lon lat] spelled out."""
    reason = explain_validity(geometry)
    match = re.match(r"^(.*)\[([-+\deE.]+) ([-+\deE.]+)\]$", reason)
    if not match:
        return reason
    what, lon, lat = match.group(1), float(match.group(2)), float(match.group(3))
    return f"{what.lower()} at lat {lat:.6f}, lon {lon:.6f}"


def _circle(lon: float, lat: float, radius_m: Any, where: str) -> shapely.Polygon:
    """A circle on the ground: buffered in its own centre's frame, back to lon/lat."""
    if isinstance(radius_m, bool) or not isinstance(radius_m, (int, float)) or not math.isfinite(radius_m):
        raise MapError(f"{where}: radius {_short(radius_m)} must be a finite number of metres")
    if radius_m <= 0:
        raise MapError(f"{where}: radius {radius_m:g} m must be > 0")
    frame = local_frame(lat, lon)
    disc = shapely.Point(0.0, 0.0).buffer(float(radius_m), quad_segs=_CIRCLE_SEGMENTS // 4)
    return shapely.transform(disc, lambda xy: _inverse(frame, xy))


def _inverse(frame: Any, xy: np.ndarray) -> np.ndarray:
    lon, lat = frame.transform(xy[:, 0], xy[:, 1], direction=TransformDirection.INVERSE)
    return np.column_stack([lon, lat])


def _forward(frame: Any, lonlat: np.ndarray) -> np.ndarray:
    x, y = frame.transform(lonlat[:, 0], lonlat[:, 1])
    return np.column_stack([x, y])


def _assemble(parts: list, zones: list, launch: tuple[float, float] | None, where: str, none_hint: str) -> Area:
    if not parts:
        raise MapError(f"{where}: {none_hint}")
    area = parts[0] if len(parts) == 1 else shapely.union_all(parts)
    if not area.is_valid:  # a union of valid polygons is valid; kept as a guard
        raise MapError(f"{where}: the area is not valid: {_validity(area)}")
    min_lon, _, max_lon, _ = area.bounds
    if max_lon - min_lon > 180.0:
        raise MapError(f"{where}: the area spans {max_lon - min_lon:.1f} deg of longitude (across the antimeridian?)")
    return Area(area, tuple(zones), launch)


def _launch(current: tuple[float, float] | None, lon: float, lat: float, where: str) -> tuple[float, float]:
    if current is not None:
        raise MapError(f"{where}: a second launch point (the first is at lat {current[0]:.6f}, lon {current[1]:.6f})")
    return lat, lon


# --- GeoJSON ------------------------------------------------------------------------------------


def _read_geojson(path: Path) -> Area:
    where = f"map {path}"
    data = _read_json(path, where)
    parts: list = []
    zones: list = []
    launch = None
    for here, geometry, role in _features(data, where):
        if geometry is None:
            continue
        kind = geometry.get("type")
        coords = geometry.get("coordinates")
        if kind in ("Polygon", "MultiPolygon"):
            if role == "launch":
                raise MapError(f"{here}: a launch point must be a Point, not a {kind}")
            polygons = [coords] if kind == "Polygon" else coords
            if not isinstance(polygons, list) or not polygons:
                raise MapError(f"{here}.coordinates must be a non-empty list of rings")
            for k, rings in enumerate(polygons):
                at = f"{here}.coordinates" + ("" if kind == "Polygon" else f"[{k}]")
                if not isinstance(rings, list) or not rings:
                    raise MapError(f"{at} must be a non-empty list of rings (outer first, then holes)")
                shell = _ring(rings[0], f"{at}[0]")
                holes = [_ring(hole, f"{at}[{i}]") for i, hole in enumerate(rings[1:], 1)]
                (zones if role == "no-fly" else parts).append(_polygon(shell, holes, at))
        elif kind == "Point":
            lon, lat = _position(coords, f"{here}.coordinates", lat_first=False)
            if role == "no-fly":
                radius = geometry.get("_radius_m")
                if radius is None:
                    raise MapError(f"{here}: a no-fly Point needs a radius_m property (metres)")
                zones.append(_circle(lon, lat, radius, here))
            else:
                launch = _launch(launch, lon, lat, here)
        else:
            raise MapError(f"{here}: geometry type {kind!r} is not an area (Polygon, MultiPolygon or Point)")
    return _assemble(parts, zones, launch, where, "no area: no Polygon or MultiPolygon that is not a no-fly zone")


def _features(data: Any, where: str):
    """(where, geometry with a no-fly Point's radius, role) of each feature of a GeoJSON object."""
    if not isinstance(data, dict) or "type" not in data:
        raise MapError(f"{where}: not a GeoJSON object (a mapping with a 'type')")
    kind = data["type"]
    if kind == "FeatureCollection":
        features = data.get("features")
        if not isinstance(features, list):
            raise MapError(f"{where}: the FeatureCollection's 'features' must be a list")
        for i, feature in enumerate(features):
            yield from _feature(feature, f"{where}: features[{i}]")
    elif kind == "Feature":
        yield from _feature(data, f"{where}: the Feature")
    elif kind == "GeometryCollection":
        for i, geometry in enumerate(data.get("geometries") or []):
            yield from _geometries(geometry, f"{where}: geometries[{i}]", None)
    else:
        yield from _geometries(data, f"{where}: the {kind}", None)


def _feature(feature: Any, where: str):
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise MapError(f"{where} is not a GeoJSON Feature")
    properties = feature.get("properties") or {}
    if not isinstance(properties, dict):
        raise MapError(f"{where}.properties must be a mapping or null")
    role = _role(properties, where)
    geometry = feature.get("geometry")
    if geometry is None:
        return
    if isinstance(geometry, dict) and role == "no-fly" and geometry.get("type") == "Point":
        geometry = {**geometry, "_radius_m": properties.get("radius_m")}
    yield from _geometries(geometry, f"{where}.geometry", role)


def _geometries(geometry: Any, where: str, role: str | None):
    if not isinstance(geometry, dict) or not isinstance(geometry.get("type"), str):
        raise MapError(f"{where} is not a GeoJSON geometry (a mapping with a 'type')")
    if geometry["type"] == "GeometryCollection":
        for i, part in enumerate(geometry.get("geometries") or []):
            yield from _geometries(part, f"{where}.geometries[{i}]", role)
    else:
        yield where, geometry, role


def _role(properties: dict, where: str) -> str | None:
    role = properties.get("role")
    if role is not None:
        if not isinstance(role, str) or role.strip().lower() not in _ROLES:
            known = ", ".join(sorted(_ROLES))
            raise MapError(f"{where}.properties: role {_short(role)} is unknown (known: {known})")
        role = _ROLES[role.strip().lower()]
    for flag in _NOFLY_FLAGS:
        if flag in properties:
            value = properties[flag]
            if not isinstance(value, bool):
                raise MapError(f"{where}.properties: {flag} must be true or false, not {_short(value)}")
            if value:
                if role not in (None, "no-fly"):
                    raise MapError(f"{where}.properties: {flag} is true but role is {properties['role']!r}")
                role = "no-fly"
    return role


def _read_json(path: Path, where: str) -> Any:
    text = _read_text(path, where)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(f"{where}: bad JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise MapError(f"{where}: JSON nested too deeply") from None


def _read_text(path: Path, where: str) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MapError(f"{where}: no such file") from None
    except UnicodeDecodeError:
        raise MapError(f"{where}: not UTF-8 text") from None
    except OSError as exc:
        raise MapError(f"{where}: cannot be read ({exc.strerror or type(exc).__name__})") from None


# --- KML ----------------------------------------------------------------------------------------


def _read_kml(path: Path) -> Area:
    from lxml import etree

    where = f"map {path}"
    data = _read_text(path, where).encode("utf-8")
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False, remove_comments=True)
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as exc:
        raise MapError(f"{where}: bad XML at line {exc.lineno}: {_one_line(exc.msg)}") from None
    except ValueError as exc:  # an encoding declaration lxml will not take from a str/bytes mix
        raise MapError(f"{where}: bad XML: {_one_line(exc)}") from None
    for element in root.iter():
        if isinstance(element.tag, str):
            element.tag = etree.QName(element).localname
    if root.tag != "kml":
        raise MapError(f"{where}: not KML (its root element is <{root.tag}>, not <kml>)")
    parts: list = []
    zones: list = []
    launch = None
    for i, placemark in enumerate(root.iter("Placemark")):
        name = (placemark.findtext("name") or "").strip()
        here = f"{where}: Placemark {name!r}" if name else f"{where}: Placemark {i}"
        data_fields = _kml_data(placemark)
        nofly = _kml_nofly(name, data_fields, here)
        for k, polygon in enumerate(placemark.iter("Polygon")):
            at = f"{here} Polygon {k}"
            outer = polygon.find("outerBoundaryIs/LinearRing/coordinates")
            if outer is None:
                raise MapError(f"{at} has no outerBoundaryIs/LinearRing/coordinates")
            shell = _kml_ring(outer.text, f"{at} outer boundary")
            holes = [
                _kml_ring(inner.text, f"{at} inner boundary {j}")
                for j, inner in enumerate(polygon.findall("innerBoundaryIs/LinearRing/coordinates"))
            ]
            (zones if nofly else parts).append(_polygon(shell, holes, at))
        for k, point in enumerate(placemark.iter("Point")):
            at = f"{here} Point {k}"
            tuples = _kml_tuples(point.findtext("coordinates"), f"{at} coordinates")
            if len(tuples) != 1:
                raise MapError(f"{at} coordinates must hold one lon,lat position, not {len(tuples)}")
            lon, lat = _position(tuples[0], f"{at} coordinates", lat_first=False)
            if nofly:
                if "radius_m" not in data_fields:
                    raise MapError(f"{at}: a no-fly Point needs ExtendedData radius_m (metres)")
                zones.append(_circle(lon, lat, _kml_number(data_fields["radius_m"], f"{at} radius_m"), at))
            else:
                launch = _launch(launch, lon, lat, at)
    return _assemble(parts, zones, launch, where, "no Polygon in a Placemark that is not no-fly: no area to search")


def _kml_data(placemark: Any) -> dict[str, str]:
    fields = {}
    for data in placemark.iter("Data"):
        fields[(data.get("name") or "").strip().lower()] = (data.findtext("value") or "").strip()
    for data in placemark.iter("SimpleData"):
        fields[(data.get("name") or "").strip().lower()] = (data.text or "").strip()
    return fields


def _kml_nofly(name: str, fields: dict[str, str], where: str) -> bool:
    nofly = name.lower().startswith(_KML_NOFLY_NAMES)
    role = fields.get("role")
    if role:
        if role.lower() not in _ROLES:
            raise MapError(f"{where}: ExtendedData role {role!r} is unknown (known: {', '.join(sorted(_ROLES))})")
        nofly = nofly or _ROLES[role.lower()] == "no-fly"
    for flag in _NOFLY_FLAGS:
        if flag in fields:
            value = fields[flag].lower()
            if value not in ("true", "false", "1", "0", "yes", "no"):
                raise MapError(f"{where}: ExtendedData {flag} must be true or false, not {fields[flag]!r}")
            nofly = nofly or value in ("true", "1", "yes")
    return nofly


def _kml_tuples(text: str | None, where: str) -> list[list[float]]:
    tuples = []
    for i, token in enumerate((text or "").split()):
        try:
            values = [float(v) for v in token.split(",")]
        except ValueError:
            raise MapError(f"{where}[{i}]: {_short(token)} is not lon,lat[,alt]") from None
        if len(values) not in (2, 3):
            raise MapError(f"{where}[{i}]: {_short(token)} is not lon,lat[,alt]")
        tuples.append(values)
    return tuples


def _kml_ring(text: str | None, where: str) -> list[tuple[float, float]]:
    return _ring(_kml_tuples(text, where), where)


def _kml_number(text: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise MapError(f"{where}: {_short(text)} is not a number") from None


# --- QGroundControl .plan -----------------------------------------------------------------------


def _read_plan(path: Path) -> Area:
    where = f"map {path}"
    data = _read_json(path, where)
    if not isinstance(data, dict):
        raise MapError(f"{where}: not a QGroundControl plan (a JSON object with geoFence)")
    fence = data.get("geoFence")
    if not isinstance(fence, dict):
        raise MapError(f"{where}: no geoFence: a .plan area is its inclusion geofence")
    parts: list = []
    zones: list = []
    for i, item in enumerate(_plan_list(fence, "polygons", where)):
        here = f"{where}: geoFence.polygons[{i}]"
        inclusion = _plan_inclusion(item, here)
        ring = _ring(item.get("polygon"), f"{here}.polygon", lat_first=True, closed=False)
        (parts if inclusion else zones).append(_polygon(ring, [], here))
    for i, item in enumerate(_plan_list(fence, "circles", where)):
        here = f"{where}: geoFence.circles[{i}]"
        inclusion = _plan_inclusion(item, here)
        circle = item.get("circle")
        if not isinstance(circle, dict):
            raise MapError(f"{here}.circle must be a mapping {{center: [lat, lon], radius: metres}}")
        lon, lat = _position(circle.get("center"), f"{here}.circle.center", lat_first=True)
        (parts if inclusion else zones).append(_circle(lon, lat, circle.get("radius"), f"{here}.circle"))
    launch = None
    mission = data.get("mission")
    if isinstance(mission, dict) and mission.get("plannedHomePosition") is not None:
        lon, lat = _position(mission["plannedHomePosition"], f"{where}: mission.plannedHomePosition", lat_first=True)
        launch = (lat, lon)
    hint = "no inclusion geofence (geoFence.polygons[] or circles[] with inclusion true): no area to search"
    return _assemble(parts, zones, launch, where, hint)


def _plan_list(fence: dict, key: str, where: str) -> list:
    items = fence.get(key, [])
    if not isinstance(items, list) or not all(isinstance(item, dict) for item in items):
        raise MapError(f"{where}: geoFence.{key} must be a list of mappings")
    return items


def _plan_inclusion(item: dict, where: str) -> bool:
    inclusion = item.get("inclusion")
    if not isinstance(inclusion, bool):
        raise MapError(f"{where}.inclusion must be true or false, not {_short(inclusion)}")
    return inclusion


# --- raster -------------------------------------------------------------------------------------


def rasterise(
    area: Area,
    where: str,
    cell_m: float,
    altitude_m: float | None,
    check_grid: Callable[[int, int], None] | None,
    max_cells: int | None,
) -> AreaRaster:
    """The area on square cells of ``cell_m`` metres in its own frame (module docstring)."""
    min_lon, min_lat, max_lon, max_lat = area.area.bounds
    centre = ((min_lat + max_lat) / 2.0, (min_lon + max_lon) / 2.0)
    frame = local_frame(*centre)
    area_m = shapely.transform(area.area, lambda lonlat: _forward(frame, lonlat))
    zones_m = [shapely.transform(zone, lambda lonlat: _forward(frame, lonlat)) for zone in area.zones]
    x0, y0, x1, y1 = area_m.bounds
    reach = ZONE_REACH_CELLS * cell_m
    near = shapely.box(x0 - reach, y0 - reach, x1 + reach, y1 + reach)
    for zone in zones_m:
        clipped = zone.intersection(near)
        if not clipped.is_empty:
            zx0, zy0, zx1, zy1 = clipped.bounds
            x0, y0, x1, y1 = min(x0, zx0), min(y0, zy0), max(x1, zx1), max(y1, zy1)
    cols = max(1, math.ceil((x1 - x0) / cell_m - 1e-9))
    rows = max(1, math.ceil((y1 - y0) / cell_m - 1e-9))
    if check_grid is not None:
        check_grid(cols, rows)
    elif max_cells is not None and cols * rows > max_cells:
        raise MapError(f"{where}: {cols}x{rows} cells of {cell_m:g} m is too large (at most {max_cells:,} cells)")
    west = x0 - (cols * cell_m - (x1 - x0)) / 2.0  # the raster centred on the bounds
    north = y1 + (rows * cell_m - (y1 - y0)) / 2.0
    xs = west + (np.arange(cols) + 0.5) * cell_m
    mission = np.zeros((rows, cols), dtype=bool)
    shapely.prepare(area_m)
    strip = max(1, _STRIP_CELLS // cols)
    for r0 in range(0, rows, strip):
        ys = north - (np.arange(r0, min(rows, r0 + strip)) + 0.5) * cell_m
        mission[r0 : r0 + len(ys)] = shapely.contains_xy(area_m, xs[None, :], ys[:, None])
    forbidden = np.zeros((rows, cols), dtype=bool)
    for zone in zones_m:
        _mark_zone(forbidden, zone, west, north, cell_m)
    mission &= ~forbidden
    if not mission.any():
        raise MapError(f"{where}: no mission cells at {cell_m:g} m a cell (the area is smaller than a cell?)")
    nw_lon, nw_lat = frame.transform(west, north, direction=TransformDirection.INVERSE)
    altitude = {} if altitude_m is None else {"altitude_m": altitude_m}
    try:
        georef = Georef(
            float(nw_lat),
            float(nw_lon),
            cell_m,
            projection_centre_lat_deg=centre[0],
            projection_centre_lon_deg=centre[1],
            **altitude,
        )
    except GeorefError as exc:
        raise MapError(f"{where}: {exc}") from None
    for array in (mission, forbidden):
        array.flags.writeable = False
    return AreaRaster(mission, forbidden, georef, area)


def _mark_zone(forbidden: np.ndarray, zone: shapely.Geometry, west: float, north: float, cell_m: float) -> None:
    """Mark the cells whose square intersects ``zone`` (metres in the raster's frame)."""
    rows, cols = forbidden.shape
    zx0, zy0, zx1, zy1 = zone.bounds
    c0, c1 = max(0, math.floor((zx0 - west) / cell_m)), min(cols, math.floor((zx1 - west) / cell_m) + 1)
    r0, r1 = max(0, math.floor((north - zy1) / cell_m)), min(rows, math.floor((north - zy0) / cell_m) + 1)
    if c0 >= c1 or r0 >= r1:
        return
    shapely.prepare(zone)
    left = west + np.arange(c0, c1) * cell_m
    strip = max(1, _STRIP_CELLS // (c1 - c0))
    for s0 in range(r0, r1, strip):
        top = north - np.arange(s0, min(r1, s0 + strip)) * cell_m
        boxes = shapely.box(left[None, :], (top - cell_m)[:, None], (left + cell_m)[None, :], top[:, None])
        forbidden[s0 : s0 + len(top), c0:c1] |= shapely.intersects(zone, boxes)


# --- launch starts ------------------------------------------------------------------------------


def launch_starts(
    launch_cell: tuple[int, int], n: int, mission: np.ndarray, forbidden: np.ndarray | None
) -> list[tuple[int, int, int]]:
    """``n`` (col, row, heading) around the launch cell (module docstring); index i is sysid i + 1."""
    rows, cols = mission.shape
    lc = min(max(int(launch_cell[0]), 0), cols - 1)
    lr = min(max(int(launch_cell[1]), 0), rows - 1)
    blocked = np.zeros((rows, cols), dtype=bool) if forbidden is None else np.array(forbidden, dtype=bool)
    if blocked.all():
        raise MapError("every cell of the raster is forbidden: no start")
    mission_rows, mission_cols = np.nonzero(mission)
    towards = math.atan2(lr - mission_rows.mean(), mission_cols.mean() - lc)  # y north: rows grow south
    if mission_rows.mean() == lr and mission_cols.mean() == lc:
        towards = 0.0
    radius = max(2.0, n / math.pi)
    starts: list[tuple[int, int, int]] = []
    for i in range(n):
        angle = towards + 2.0 * math.pi * i / n
        col = min(max(round(lc + radius * math.cos(angle)), 0), cols - 1)
        row = min(max(round(lr - radius * math.sin(angle)), 0), rows - 1)
        col, row = _free_cell(col, row, blocked)
        away = angle if (col, row) == (lc, lr) else math.atan2(lr - row, col - lc)
        starts.append((col, row, round(away / (math.pi / 4.0)) % 8))  # headings: 0 E, counter-clockwise
        blocked[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2] = True  # no two starts adjacent (sd 1.5)
    return starts


def _free_cell(col: int, row: int, blocked: np.ndarray) -> tuple[int, int]:
    """The nearest cell (Euclidean, then row-major) to (col, row) that is not blocked."""
    if not blocked[row, col]:
        return col, row
    rows, cols = blocked.shape
    for radius in range(1, max(rows, cols) + 1):
        r0, r1, c0, c1 = (
            max(row - radius, 0),
            min(row + radius + 1, rows),
            max(col - radius, 0),
            min(col + radius + 1, cols),
        )
        free_r, free_c = np.nonzero(~blocked[r0:r1, c0:c1])
        if len(free_r):
            d2 = (free_r + r0 - row) ** 2 + (free_c + c0 - col) ** 2
            k = int(np.argmin(d2))
            if d2[k] <= radius * radius:  # nothing nearer can lie beyond this ring
                return int(free_c[k] + c0), int(free_r[k] + r0)
    free_r, free_c = np.nonzero(~blocked)
    if not len(free_r):
        raise MapError("too many starts for the raster: no free cell left (starts keep one cell apart)")
    k = int(np.argmin((free_r - row) ** 2 + (free_c - col) ** 2))
    return int(free_c[k]), int(free_r[k])


# --- text ---------------------------------------------------------------------------------------


def _fmt(lonlat: tuple[float, float]) -> str:
    return f"[{lonlat[0]:g}, {lonlat[1]:g}]"


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _one_line(value: Any) -> str:
    return " ".join(str(value).split())
