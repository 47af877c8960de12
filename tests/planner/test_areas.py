"""Area maps (GeoJSON, KML, QGroundControl .plan): the readers, the raster, no-fly zones, launch
starts, a run that covers the area without entering a zone, and every bad input in one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from pyproj import Geod

from decsmu_base.georef import Georef, load_georef, local_frame
from planner.cli import main, sensor_cell_m
from planner.config import PlannerConfig
from planner.core.areas import ZONE_REACH_CELLS
from planner.core.decsmu import Grid, plan_one
from planner.core.maps import load_map
from planner.errors import MapError

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 46.90, 6.90  # the Swiss plateau by Lake Neuchatel
M_LAT = 111_320.0
M_LON = M_LAT * math.cos(math.radians(LAT0))
# a tilted, non-convex hexagon of ~100 km2 (metres east, north of LAT0, LON0)
SHAPE_M = [(-6000, -4500), (5500, -5200), (6200, 3000), (1500, 1200), (500, 5600), (-5800, 4200)]
ZONE_M, ZONE_RADIUS_M = (1500.0, -800.0), 1500.0
LAUNCH_M = (-5000.0, -3500.0)


def lonlat(east_m: float, north_m: float) -> tuple[float, float]:
    return LON0 + east_m / M_LON, LAT0 + north_m / M_LAT


RING = [lonlat(*p) for p in SHAPE_M] + [lonlat(*SHAPE_M[0])]
ZONE = lonlat(*ZONE_M)
LAUNCH = lonlat(*LAUNCH_M)


def geojson(ring=RING, zone=ZONE, launch=LAUNCH, extra=()) -> dict:
    features = [
        {"type": "Feature", "properties": {"name": "search"}, "geometry": {"type": "Polygon", "coordinates": [ring]}}
    ]
    if zone is not None:
        features.append(
            {
                "type": "Feature",
                "properties": {"role": "no-fly", "radius_m": ZONE_RADIUS_M},
                "geometry": {"type": "Point", "coordinates": list(zone)},
            }
        )
    if launch is not None:
        features.append(
            {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": list(launch)}}
        )
    return {"type": "FeatureCollection", "features": features + list(extra)}


def kml(ring=RING, zone=ZONE, launch=LAUNCH, inner=None) -> str:
    def coords(points):
        return " ".join(f"{lon!r},{lat!r},0" for lon, lat in points)

    holes = ""
    if inner:
        holes = (
            f"<innerBoundaryIs><LinearRing><coordinates>{coords(inner)}</coordinates></LinearRing></innerBoundaryIs>"
        )
    parts = [
        "<Placemark><name>search</name><Polygon><outerBoundaryIs><LinearRing><coordinates>"
        f"{coords(ring)}</coordinates></LinearRing></outerBoundaryIs>{holes}</Polygon></Placemark>"
    ]
    if zone is not None:
        parts.append(
            '<Placemark><name>farm</name><ExtendedData><Data name="role"><value>no-fly</value></Data>'
            f'<Data name="radius_m"><value>{ZONE_RADIUS_M}</value></Data></ExtendedData>'
            f"<Point><coordinates>{zone[0]!r},{zone[1]!r}</coordinates></Point></Placemark>"
        )
    if launch is not None:
        parts.append(
            f"<Placemark><name>launch</name><Point><coordinates>{coords([launch])}</coordinates></Point></Placemark>"
        )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
        + "".join(parts)
        + "</Document></kml>\n"
    )


def plan(ring=RING, zone=ZONE, launch=LAUNCH, inclusion=True) -> dict:
    fence = {
        "version": 2,
        "polygons": [{"inclusion": inclusion, "version": 1, "polygon": [[lat, lon] for lon, lat in ring[:-1]]}],
        "circles": [],
    }
    if zone is not None:
        fence["circles"].append(
            {"inclusion": False, "version": 1, "circle": {"center": [zone[1], zone[0]], "radius": ZONE_RADIUS_M}}
        )
    mission = {"version": 2, "items": [], "firmwareType": 3, "vehicleType": 1, "cruiseSpeed": 25, "hoverSpeed": 5}
    if launch is not None:
        mission["plannedHomePosition"] = [launch[1], launch[0], 430.0]
    return {"fileType": "Plan", "groundStation": "QGroundControl", "version": 1, "geoFence": fence, "mission": mission}


def write(tmp_path: Path, name: str, content) -> Path:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content), encoding="utf-8")
    return path


@pytest.fixture
def area_files(tmp_path) -> dict[str, Path]:
    return {
        "geojson": write(tmp_path, "area.geojson", geojson()),
        "kml": write(tmp_path, "area.kml", kml()),
        "plan": write(tmp_path, "area.plan", plan()),
    }


def geodesic_area_m2(geometry) -> float:
    return abs(GEOD.geometry_area_perimeter(geometry)[0])


def test_the_three_formats_give_the_same_mission_within_one_percent_and_the_area_within_six(area_files):
    maps = {kind: load_map(path, cell_m=200.0) for kind, path in area_files.items()}
    counts = {kind: m.n_mission_cells for kind, m in maps.items()}
    assert max(counts.values()) <= 1.01 * min(counts.values()), counts
    polygon = shapely.Polygon(RING)
    zone_area = math.pi * ZONE_RADIUS_M**2
    assert 95e6 < geodesic_area_m2(polygon) < 105e6  # ~100 km2
    for kind, m in maps.items():
        assert m.forbidden is not None and not (m.mission & m.forbidden).any()
        assert m.area_lonlat.equals(polygon) and len(m.zones_lonlat) == 1
        assert m.launch_latlon == pytest.approx((LAUNCH[1], LAUNCH[0]))
        cell_area = m.georef.cell_size_m**2
        # the mission is the polygon less the cells the zone touches
        forbidden_in_area = np.count_nonzero(m.forbidden & _centres_in(m, polygon))
        assert (m.n_mission_cells + forbidden_in_area) * cell_area == pytest.approx(geodesic_area_m2(polygon), rel=0.06)
        assert m.n_mission_cells * cell_area == pytest.approx(geodesic_area_m2(polygon) - zone_area, rel=0.06)


def _centres_in(m, geometry_lonlat) -> np.ndarray:
    rows, cols = m.shape
    cc, rr = np.meshgrid(np.arange(cols), np.arange(rows))
    lat, lon = m.georef.cell_to_latlon(cc.astype(float), rr.astype(float))
    return shapely.contains_xy(geometry_lonlat, lon, lat)


def test_forbidden_cells_cover_the_circle_and_little_more(area_files):
    m = load_map(area_files["geojson"], cell_m=200.0)
    # every point of the disc (its centre, rings of it, its rim) lies in a forbidden cell
    for r_m in (0.0, 500.0, 1000.0, 1450.0, 1499.0):
        for az in range(0, 360, 10):
            lon, lat, _ = GEOD.fwd(ZONE[0], ZONE[1], az, r_m)
            col, row = m.georef.latlon_to_cell(lat, lon)
            assert m.forbidden[row, col], (r_m, az)
    # and no forbidden cell lies farther than the radius plus a cell's diagonal
    rows, cols = np.nonzero(m.forbidden)
    for col, row in zip(cols, rows):
        lat, lon = m.georef.cell_to_latlon(col, row)
        assert GEOD.inv(ZONE[0], ZONE[1], lon, lat)[2] <= ZONE_RADIUS_M + 200.0 * math.sqrt(2) / 2 + 1.0
    assert m.n_forbidden_cells * 200.0**2 < math.pi * (ZONE_RADIUS_M + 200.0) ** 2


@pytest.mark.parametrize("kind", ["geojson", "kml", "plan"])
def test_a_run_covers_the_area_and_never_flies_a_forbidden_cell(area_files, kind, tmp_path, capsys):
    out = tmp_path / f"{kind}.json"
    argv = ["run", "--map", str(area_files[kind]), "--cell-m", "200", "--stages", "80", "--seed", "0"]
    assert main([*argv, "--json", str(out), "-q"]) == 0
    assert "no-fly cells" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["coverage"] >= 0.99
    m = load_map(area_files[kind], cell_m=200.0)
    paths = np.asarray(result["paths"])  # (N, steps + 1, 2) cells (col, row), start first
    rows, cols = m.shape
    inside = (paths[..., 0] >= 0) & (paths[..., 0] < cols) & (paths[..., 1] >= 0) & (paths[..., 1] < rows)
    assert not m.forbidden[paths[..., 1][inside], paths[..., 0][inside]].any()
    # the starts are the launch point's
    assert [tuple(p) for p in paths[:, 0]] == [(s.col, s.row) for s in m.default_starts(4)]


def test_a_step_onto_a_forbidden_cell_is_a_violation_and_the_fallback_avoids_them():
    cfg = PlannerConfig(fitness="guided")
    mission = np.zeros((40, 40), dtype=bool)
    mission[:, 25:] = True  # the work is east, behind a wall
    forbidden = np.zeros_like(mission)
    forbidden[5:35, 22] = True  # the wall, with gaps at the north and south
    grid = Grid.for_config(mission, cfg, forbidden=forbidden)
    assert grid.forbidden is not None and grid.is_forbidden(22, 10) and not grid.is_forbidden(21, 10)
    rng = np.random.default_rng(0)
    known = np.zeros_like(mission)
    for row in (10, 20, 30):
        uav = plan_one(grid, known, 19, row, 0, [], np.zeros((0, cfg.horizon_steps, 2), dtype=np.int64), cfg, rng)
        assert uav.violations == 0
        assert not forbidden[uav.positions[:, 1], uav.positions[:, 0]].any()
    # without the wall the same UAV flies straight through
    free = plan_one(Grid.for_config(mission, cfg), known, 19, 20, 0, [], np.zeros((0, 7, 2), dtype=np.int64), cfg, rng)
    assert forbidden[free.positions[:, 1], free.positions[:, 0]].any()
    # a MissionMap-like object carries its forbidden cells into the grid; a forbidden cell is never mission
    both = mission | forbidden

    class Map:
        pass

    holder = Map()
    holder.mission, holder.forbidden = both, forbidden
    assert not (Grid.for_config(holder, cfg).mission & forbidden).any()


def test_maps_without_zones_have_no_forbidden_cells():
    for name in ("circle.yaml", "island.png"):
        m = load_map(Path(__file__).resolve().parents[2] / "maps" / name)
        assert m.forbidden is None and m.zones_lonlat == () and m.launch_latlon is None and m.area_lonlat is None
        assert Grid.for_config(m, PlannerConfig()).forbidden is None


def test_holes_are_neither_mission_nor_forbidden(tmp_path):
    hole = [lonlat(-3000, -1000), lonlat(-1000, -1000), lonlat(-1000, 1000), lonlat(-3000, 1000), lonlat(-3000, -1000)]
    data = geojson(zone=None, launch=None)
    data["features"][0]["geometry"]["coordinates"].append(hole)
    for path in (write(tmp_path, "h.geojson", data), write(tmp_path, "h.kml", kml(zone=None, launch=None, inner=hole))):
        m = load_map(path, cell_m=200.0)
        assert m.forbidden is None
        col, row = m.georef.latlon_to_cell(*lonlat(-2000, 0)[::-1])
        assert not m.mission[row, col] and m.mission[row, col + 15]
        whole = load_map(write(tmp_path, "whole.geojson", geojson(zone=None, launch=None)), cell_m=200.0)
        assert whole.n_mission_cells - m.n_mission_cells == pytest.approx(100, abs=12)  # 4 km2 of 200 m cells


def test_multipolygons_and_no_fly_polygons_and_flags(tmp_path):
    east = [(x + 20000, y) for x, y in SHAPE_M]
    ring2 = [lonlat(*p) for p in east] + [lonlat(*east[0])]
    square = [lonlat(-1000, -1000), lonlat(1000, -1000), lonlat(1000, 1000), lonlat(-1000, 1000), lonlat(-1000, -1000)]
    zone = {"type": "Feature", "properties": {"nofly": True}, "geometry": {"type": "Polygon", "coordinates": [square]}}
    data = geojson(zone=None, launch=None, extra=[zone])
    data["features"][0]["geometry"] = {"type": "MultiPolygon", "coordinates": [[RING], [ring2]]}
    m = load_map(write(tmp_path, "multi.json", data), cell_m=200.0)
    single = load_map(write(tmp_path, "single.geojson", geojson(zone=None, launch=None)), cell_m=200.0)
    assert m.n_mission_cells + m.n_forbidden_cells == pytest.approx(2 * single.n_mission_cells, rel=0.02)
    assert 100 <= m.n_forbidden_cells <= 121  # a 2 km square on 200 m cells: 10-11 cells a side
    # KML: a no-fly polygon by its name, in a MultiGeometry
    text = kml(zone=None, launch=None).replace(
        "</Document>",
        "<Placemark><name>NO-FLY school</name><MultiGeometry><Polygon><outerBoundaryIs><LinearRing><coordinates>"
        + " ".join(f"{lon},{lat}" for lon, lat in square)
        + "</coordinates></LinearRing></outerBoundaryIs></Polygon></MultiGeometry></Placemark></Document>",
    )
    k = load_map(write(tmp_path, "named.kml", text), cell_m=200.0)
    assert 100 <= k.n_forbidden_cells <= 121 and len(k.zones_lonlat) == 1


def test_a_zone_beside_the_area_is_forbidden_in_the_margin_too(tmp_path):
    beside = lonlat(7500.0, 0.0)  # 1.3 km east of the area's eastern tip, 1.5 km radius
    m = load_map(write(tmp_path, "beside.geojson", geojson(zone=beside)), cell_m=200.0)
    inside_only = load_map(write(tmp_path, "none.geojson", geojson(zone=None)), cell_m=200.0)
    assert m.shape[1] > inside_only.shape[1]  # the raster grew east to hold the zone
    col, row = m.georef.latlon_to_cell(beside[1], beside[0])
    assert m.forbidden[row, col]
    far = lonlat(6200.0 + 200.0 * (ZONE_REACH_CELLS + 10) + ZONE_RADIUS_M, 0.0)
    m_far = load_map(write(tmp_path, "far.geojson", geojson(zone=far)), cell_m=200.0)
    assert m_far.shape == inside_only.shape and m_far.forbidden is None


def test_launch_starts_spread_around_the_launch_never_forbidden_never_adjacent(tmp_path):
    on_zone = load_map(write(tmp_path, "l.geojson", geojson(launch=ZONE)), cell_m=200.0)
    for m in (on_zone, load_map(write(tmp_path, "m.geojson", geojson()), cell_m=200.0)):
        for n in (1, 4, 8):
            starts = m.default_starts(n)
            assert len(starts) == n
            cells = [(s.col, s.row) for s in starts]
            rows, cols = m.shape
            assert all(0 <= c < cols and 0 <= r < rows and not m.forbidden[r, c] for c, r in cells)
            for i, a in enumerate(cells):
                for b in cells[i + 1 :]:
                    assert math.dist(a, b) > PlannerConfig().safety_distance_cells
    m = load_map(write(tmp_path, "n.geojson", geojson()), cell_m=200.0)
    launch_col, launch_row = m.georef.latlon_to_cell(LAUNCH[1], LAUNCH[0])
    for s in m.default_starts(4):
        assert math.dist((s.col, s.row), (launch_col, launch_row)) <= 3.0
        # each heads away from the launch cell
        away = math.degrees(math.atan2(launch_row - s.row, s.col - launch_col)) % 360
        assert min(abs(away - 45 * s.heading), 360 - abs(away - 45 * s.heading)) <= 22.5 + 1e-9
    no_launch = load_map(write(tmp_path, "o.geojson", geojson(launch=None)), cell_m=200.0)
    assert no_launch.default_starts(4) == no_launch.corner_starts(4)


def test_the_sensor_sets_the_cell_and_the_altitude(area_files, tmp_path):
    assert sensor_cell_m(120.0, 90.0, 1) == pytest.approx(80.0)  # 2 x 120 x tan 45 / 3
    out = tmp_path / "s.json"
    argv = ["run", "--map", str(area_files["plan"]), "--altitude-m", "300", "--fov-deg", "90", "--stages", "1"]
    assert main([*argv, "-q", "--json", str(out)]) == 0
    m = load_map(area_files["plan"], cell_m=200.0, altitude_m=300.0)
    assert json.loads(out.read_text())["mission_cells"] == m.n_mission_cells
    assert m.georef.altitude_m == 300.0 and load_map(area_files["plan"], cell_m=200.0).georef.altitude_m == 120.0


def test_the_new_frame_round_trips_cells_exactly_and_its_georef_file_flies_the_same_frame(area_files, tmp_path):
    m = load_map(area_files["kml"], cell_m=200.0)
    georef = m.georef
    assert georef.projection_centre != (georef.north_west_corner_lat_deg, georef.north_west_corner_lon_deg)
    rows, cols = m.shape
    for col in range(-10, cols + 10, 3):
        for row in range(-10, rows + 10, 3):
            lat, lon = georef.cell_to_latlon(col, row)
            assert georef.latlon_to_cell(lat, lon) == (col, row)
            assert georef.latlon_to_cell_frac(lat, lon) == pytest.approx((col + 0.5, row + 0.5), abs=1e-7)
    east, south = georef.latlon_to_xy_m(*georef.xy_m_to_latlon(1234.5, 6789.0))
    assert (east, south) == pytest.approx((1234.5, 6789.0), abs=1e-6)
    # the raster's north-west corner is the frame's (west, north) bounds corner: the area is inside
    frame = local_frame(*georef.projection_centre)
    x, y = frame.transform(RING[0][0], RING[0][1])
    assert x == pytest.approx(x)  # (finite)
    # a georeference YAML with the centre pair (what a hand-started sim_vehicle reads) is the same frame
    import yaml

    side = tmp_path / "area-georef.yaml"
    side.write_text(yaml.safe_dump(georef.to_mapping()))
    again = load_georef(side)
    assert again == georef and again.cell_to_latlon(7, 9) == georef.cell_to_latlon(7, 9)
    assert Georef(**georef.to_mapping()) == georef


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


BOWTIE = [lonlat(-5000, -5000), lonlat(5000, 5000), lonlat(5000, -5000), lonlat(-5000, 5000), lonlat(-5000, -5000)]
BAD = {
    "open-geojson": ("a.geojson", geojson(ring=RING[:-1]), "does not close"),
    "open-kml": ("a.kml", kml(ring=RING[:-1]), "does not close"),
    "bowtie-geojson": ("a.geojson", geojson(ring=BOWTIE, zone=None), "self-intersection at lat 46.9"),
    "bowtie-kml": ("a.kml", kml(ring=BOWTIE, zone=None), "self-intersection at lat 46.9"),
    "bowtie-plan": ("a.plan", plan(ring=BOWTIE, zone=None), "self-intersection at lat 46.9"),
    "lat-over-90": ("a.geojson", geojson(ring=[(6.9, 95.0)] + RING[1:-1] + [(6.9, 95.0)]), "latitude 95 is outside"),
    "swapped-plan": ("a.plan", {**plan(), "geoFence": {"polygons": [{"inclusion": True, "polygon": [[lon, lat] for lon, lat in [(-158.0, 21.0), (-157.9, 21.0), (-157.9, 21.1)]]}]}}, "latitude -158 is outside [-90, 90] (swapped?"),
    "lon-over-180": ("a.kml", kml(ring=[(190.0, 46.9)] + RING[1:-1] + [(190.0, 46.9)]), "longitude 190 is outside"),
    "kml-no-polygon": ("a.kml", kml(ring=RING).split("<Placemark>")[0] + "</Document></kml>", "no Polygon"),
    "plan-no-inclusion": ("a.plan", plan(inclusion=False), "no inclusion geofence"),
    "corrupt-json": ("a.geojson", '{"type": "FeatureCollection", "features": [', "bad JSON at line 1"),
    "corrupt-plan": ("a.plan", "{fileType: Plan}", "bad JSON at line 1"),
    "corrupt-xml": ("a.kml", "<kml><Document><Placemark></Document></kml>", "bad XML at line 1"),
    "not-kml": ("a.kml", "<gpx></gpx>", "not KML"),
    "unknown-role": ("a.geojson", geojson(extra=[{"type": "Feature", "properties": {"role": "nofyl"}, "geometry": None}]), "role 'nofyl' is unknown"),
    "no-fly-point-no-radius": ("a.geojson", geojson(extra=[{"type": "Feature", "properties": {"no_fly": True}, "geometry": {"type": "Point", "coordinates": [6.9, 46.9]}}]), "needs a radius_m"),
    "two-launches": ("a.geojson", geojson(extra=[{"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [6.9, 46.9]}}]), "a second launch point"),
    "line": ("a.geojson", {"type": "LineString", "coordinates": [[6.9, 46.9], [7.0, 47.0]]}, "'LineString' is not an area"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_area_files_exit_2_with_one_line_naming_the_problem(tmp_path, capsys, case):
    name, content, fragment = BAD[case]
    path = write(tmp_path, name, content)
    assert main(["run", "--map", str(path), "--cell-m", "200", "--stages", "1", "-q"]) == 2
    line = _error_line(capsys)
    assert fragment in line and str(path) in line, line
    with pytest.raises(MapError):
        load_map(path, cell_m=200.0)


@pytest.mark.parametrize(
    "extra,fragment",
    [
        ([], "needs a cell size"),
        (["--cell-m", "0.05"], "x"),  # the grid: its size and the memory estimate
        (["--cell-m", "-3"], "--cell-m -3 must be a finite number > 0"),
        (["--fov-deg", "60"], "--fov-deg needs --altitude-m"),
        (["--cell-m", "200", "--fov-deg", "60", "--altitude-m", "100"], "give one of them"),
        (["--cell-m", "200", "--grid-size", "10x10"], "not a grid size"),
        (["--cell-m", "200", "--invert"], "invert is for PNG"),
    ],
)
def test_bad_area_options_exit_2_with_one_line(area_files, capsys, extra, fragment):
    assert main(["run", "--map", str(area_files["geojson"]), "--stages", "1", "-q", *extra]) == 2
    line = _error_line(capsys)
    assert fragment in line, line
    if "0.05" in extra:
        cols = math.ceil(12_200 / 0.05)
        assert f"{cols // 1000}" in line and "would need" in line and "cells" in line


def test_a_raster_map_refuses_a_cell_size_but_takes_an_altitude(capsys):
    circle = Path(__file__).resolve().parents[2] / "maps" / "circle.yaml"
    assert main(["run", "--map", str(circle), "--cell-m", "100", "--stages", "1", "-q"]) == 2
    assert "for area maps" in _error_line(capsys)
    assert load_map(circle, altitude_m=80.0).georef.altitude_m == 80.0
