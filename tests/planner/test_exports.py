"""`planner run --export DIR` and `planner replay LOG --export DIR`: the files are read back with
parsers this project did not write (pymavlink's mavwp, fastkml, json + a schema of QGC's layout)."""

import json
import os
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import numpy as np
import pytest
import shapely
from fastkml import kml
from mcap.reader import make_reader
from PIL import Image
from pymavlink import mavwp
from shapely.geometry import LinearRing, Point, Polygon

from mission_io.missions import MissionItem
from planner.cli import main
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.replay.export import sent_routes
from planner.serve.daemon import serve
from planner.study import export

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = MAPS / "circle.yaml"
STAGES, UAVS = 5, 3

# QGroundControl's plan layout (docs.qgroundcontrol.com, "Plan File Format"), the keys it documents.
_LATLON = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
PLAN_SCHEMA = {
    "type": "object",
    "required": ["fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints"],
    "properties": {
        "fileType": {"const": "Plan"},
        "version": {"const": 1},
        "groundStation": {"type": "string"},
        "mission": {
            "type": "object",
            "required": [
                "version", "firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed", "plannedHomePosition", "items",
            ],
            "properties": {
                "version": {"const": 2},
                "firmwareType": {"type": "integer"},
                "vehicleType": {"const": 1},
                "cruiseSpeed": {"type": "number", "exclusiveMinimum": 0},
                "hoverSpeed": {"type": "number"},
                "plannedHomePosition": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                "items": {
                    "type": "array",
                    "minItems": 1,
                    "items": {
                        "type": "object",
                        "required": ["type", "autoContinue", "command", "doJumpId", "frame", "params"],
                        "properties": {
                            "type": {"const": "SimpleItem"},
                            "autoContinue": {"type": "boolean"},
                            "command": {"const": 16},
                            "doJumpId": {"type": "integer", "minimum": 1},
                            "frame": {"const": 3},
                            "params": {
                                "type": "array",
                                "minItems": 7,
                                "maxItems": 7,
                                "items": {"type": ["number", "null"]},
                            },
                        },
                    },
                },
            },
        },
        "geoFence": {
            "type": "object",
            "required": ["version", "polygons", "circles"],
            "properties": {
                "version": {"const": 2},
                "polygons": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "required": ["inclusion", "polygon", "version"],
                        "properties": {
                            "inclusion": {"type": "boolean"},
                            "polygon": {"type": "array", "minItems": 3, "items": _LATLON},
                            "version": {"const": 1},
                        },
                    },
                },
                "circles": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "required": ["circle", "inclusion", "version"],
                        "properties": {
                            "circle": {
                                "type": "object",
                                "required": ["center", "radius"],
                                "properties": {"center": _LATLON, "radius": {"type": "number", "exclusiveMinimum": 0}},
                            },
                            "inclusion": {"type": "boolean"},
                            "version": {"const": 1},
                        },
                    },
                },
            },
        },
        "rallyPoints": {
            "type": "object",
            "required": ["version", "points"],
            "properties": {"version": {"const": 2}, "points": {"type": "array"}},
        },
    },
}  # fmt: skip


def run_cli(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def waypoints(path):
    loader = mavwp.MAVWPLoader()
    count = loader.load(str(path))
    return count, [loader.wp(i) for i in range(count)]


def kml_placemarks(path):
    document = kml.KML.from_string(Path(path).read_bytes()).features[0]
    return {placemark.name: placemark.geometry for placemark in document.features}


@pytest.fixture(scope="module")
def circle():
    return load_map(CIRCLE)


@pytest.fixture(scope="module")
def ran(tmp_path_factory, circle):
    """One offline run exported: (folder, paths (N, k, 2), stdout)."""
    base = tmp_path_factory.mktemp("run")
    out, data = base / "exports", base / "run.json"
    code = main(
        ["run", "--map", str(CIRCLE), "--stages", str(STAGES), "--uavs", str(UAVS), "-q"]
        + ["--json", str(data), "--export", str(out)]
    )
    assert code == 0
    return out, np.array(json.loads(data.read_text())["paths"])


def flyable_bounds(mission_map, margin=PlannerConfig().flyable_margin_cells):
    rows, cols = mission_map.shape
    return -margin, -margin, cols - 1 + margin, rows - 1 + margin


def test_run_writes_a_plan_and_waypoints_per_vehicle_and_one_kml(ran):
    out, paths = ran
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"uav{i}.{ext}" for i in range(1, UAVS + 1) for ext in ("plan", "waypoints")] + ["mission.kml"]
    )
    assert paths.shape == (UAVS, STAGES * PlannerConfig().horizon_steps + 1, 2)


def test_waypoints_load_in_pymavlink_one_per_cell_at_the_cell_centres(ran, circle):
    out, paths = ran
    georef = circle.georef
    c0, r0, c1, r1 = flyable_bounds(circle)
    lat_min, _ = georef.cell_to_latlon(0, r1)
    lat_max, _ = georef.cell_to_latlon(0, r0)
    for i, path in enumerate(paths):
        count, wps = waypoints(out / f"uav{i + 1}.waypoints")
        assert count == len(path) + 1  # item 0 is home
        home = wps[0]
        assert (home.seq, home.frame, home.command) == (0, 0, 16)
        assert (home.x, home.y) == pytest.approx(georef.cell_to_latlon(*path[0]), abs=1e-6)  # the start cell
        for wp, (col, row) in zip(wps[1:], path):
            assert (wp.frame, wp.command, wp.z) == (3, 16, georef.altitude_m)
            assert (wp.x, wp.y) == pytest.approx(georef.cell_to_latlon(col, row), abs=1e-6)
            assert lat_min <= wp.x <= lat_max  # x is the latitude: lat/lon not swapped
            cell = georef.latlon_to_cell(wp.x, wp.y)
            assert cell == (col, row) and c0 <= cell[0] <= c1 and r0 <= cell[1] <= r1


def test_plan_has_qgroundcontrols_layout_and_the_waypoints_positions(ran, circle):
    out, paths = ran
    for i in range(len(paths)):
        plan = json.loads((out / f"uav{i + 1}.plan").read_text())
        jsonschema.validate(plan, PLAN_SCHEMA)
        items = plan["mission"]["items"]
        _, wps = waypoints(out / f"uav{i + 1}.waypoints")
        assert len(items) == len(wps) - 1
        assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
        for item, wp in zip(items, wps[1:]):
            p = item["params"]
            assert p[3] is None and (p[4], p[5]) == pytest.approx((wp.x, wp.y), abs=1e-6) and p[6] == wp.z
        assert plan["mission"]["plannedHomePosition"][:2] == pytest.approx([wps[0].x, wps[0].y], abs=1e-6)
        fence = plan["geoFence"]
        inclusion = [p for p in fence["polygons"] if p["inclusion"]]
        assert len(inclusion) == 1 and fence["circles"] == []
        ring = [(lon, lat) for lat, lon in inclusion[0]["polygon"]]
        assert ring[0] != ring[-1] and not LinearRing(ring).is_ccw  # open, clockwise on the map (QGC's winding)
        polygon = Polygon(ring)
        assert all(polygon.covers(Point(it["params"][5], it["params"][4])) for it in items)


def test_kml_has_the_area_and_one_linestring_per_vehicle_in_lon_lat_order(ran, circle):
    out, paths = ran
    georef = circle.georef
    placemarks = kml_placemarks(out / "mission.kml")
    area = placemarks["mission area"]
    assert area.geom_type == "Polygon"
    lon_lat = np.array([xyz[:2] for xyz in area.exterior.coords])
    # coordinates are lon,lat: the map lies at 8.0-8.3 deg E, 46.8-47.0 deg N
    assert np.all((lon_lat[:, 0] > 7.9) & (lon_lat[:, 0] < 8.4)) and np.all((lon_lat[:, 1] > 46.7) & (lon_lat[:, 1] < 47.1))
    outline = shapely.Polygon(lon_lat)
    rows, cols = np.nonzero(circle.mission)
    centres = [Point(*georef.cell_to_latlon(c, r)[::-1]) for r, c in zip(rows, cols)]
    assert sum(outline.covers(p) for p in centres) >= 0.999 * len(centres)
    lines = {name: g for name, g in placemarks.items() if g.geom_type == "LineString"}
    assert sorted(lines) == [f"uav{i}" for i in range(1, UAVS + 1)]
    for i, path in enumerate(paths):
        coords = np.array(lines[f"uav{i + 1}"].coords)
        expected = np.array([georef.cell_to_latlon(c, r)[::-1] for c, r in path])
        np.testing.assert_allclose(coords[:, :2], expected, atol=1e-6)
        assert np.all(coords[:, 2] == georef.altitude_m)


def test_an_area_map_exports_its_area_zones_circles_and_launch(circle):
    """A map with area_lonlat, zones_lonlat and launch_latlon (lat/lon area maps): the area is the
    fence, each polygon zone an exclusion polygon, a (Point, radius) zone a circle."""
    georef = circle.georef
    (lat0, lon0), (lat1, lon1) = georef.cell_to_latlon(-7, -7), georef.cell_to_latlon(106, 106)
    area = shapely.box(lon0, lat1, lon1, lat0).difference(shapely.box(8.15, 46.9, 8.16, 46.91))  # with a hole
    square = shapely.box(8.05, 46.85, 8.06, 46.86)
    circle_zone = (Point(8.2, 46.95), 300.0)
    mission_map = SimpleNamespace(
        name="area", source="area.yaml", mission=circle.mission, georef=georef,
        area_lonlat=area, zones_lonlat=[square, circle_zone], launch_latlon=(46.99, 8.01),
    )  # fmt: skip
    path = np.array([[30, 30], [31, 30], [32, 30]])
    files, warnings = export.run_exports(mission_map, np.array([path]), margin_cells=7, cruise_speed_m_s=25.0)
    plan = json.loads(files["uav1.plan"])
    jsonschema.validate(plan, PLAN_SCHEMA)
    polygons = plan["geoFence"]["polygons"]
    assert [p["inclusion"] for p in polygons] == [True, False, False]  # the area, its hole, the square
    assert Polygon([(lon, lat) for lat, lon in polygons[2]["polygon"]]).equals(square)
    assert plan["geoFence"]["circles"] == [
        {"circle": {"center": [46.95, 8.2], "radius": 300.0}, "inclusion": False, "version": 1}
    ]
    assert plan["mission"]["plannedHomePosition"] == [46.99, 8.01, 0.0]
    assert warnings == []
    placemarks = kml_placemarks_text(files["mission.kml"])
    assert {"mission area", "no-fly zone 1", "no-fly zone 2", "no-fly zone 3", "uav1"} <= set(placemarks)
    assert "flyable area (geofence)" not in placemarks  # the area is the fence
    ring = placemarks["no-fly zone 3"].exterior.coords  # the circle, drawn as a polygon
    assert all(abs(export._distance_m(lat, lon, 46.95, 8.2) - 300.0) < 1.0 for lon, lat, _ in ring)


def kml_placemarks_text(text):
    document = kml.KML.from_string(text.encode()).features[0]
    return {placemark.name: placemark.geometry for placemark in document.features}


def test_a_waypoint_in_a_zone_is_warned_of(circle):
    lat, lon = circle.georef.cell_to_latlon(31, 30)
    mission_map = SimpleNamespace(
        name="z", source="z.yaml", mission=circle.mission, georef=circle.georef,
        zones_lonlat=[Point(lon, lat).buffer(0.001)],
    )  # fmt: skip
    _, warnings = export.run_exports(
        mission_map, np.array([[[30, 30], [31, 30], [32, 30]]]), margin_cells=7, cruise_speed_m_s=25.0
    )
    assert warnings == ["uav1: 1 of 3 waypoints outside the exported geofence"]


def test_a_zone_that_is_no_area_is_one_line(circle):
    with pytest.raises(PlannerError, match="no-fly zone 1: a Point is no area"):
        export.make_geofence(shapely.box(0, 0, 1, 1), [Point(0.5, 0.5)])


# --- replay: what was sent ------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    log_path = tmp_path_factory.mktemp("served") / "run.mcap"
    result = serve(load_map(CIRCLE), PlannerConfig(stages=3, n_uavs=2), log_path=log_path)
    assert not result.interrupted
    return log_path


def log_missions(log_path):
    """sysid -> the cells of each plan whose upload succeeded, in order (the planner's events,
    read with the mcap library), and sysid -> the positions of every MISSION_ITEM_INT sent."""
    plans, accepted, sent = {}, {}, {}
    with open(log_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic not in ("/planner/plan", "/planner/upload", "/mavlink/255/190/MISSION_ITEM_INT"):
                continue
            data = json.loads(message.data)
            if channel.topic == "/planner/plan":
                plans[(data["sysid"], data["stage"])] = data["cells"]
            elif channel.topic == "/planner/upload" and data["ok"]:
                accepted.setdefault(data["sysid"], []).append(plans[(data["sysid"], data["stage"])])
            elif data.get("_direction") == "tx" and data["mission_type"] == 0:
                sent.setdefault(data["target_system"], set()).add((data["x"], data["y"]))
    return accepted, sent


def test_replay_exports_the_missions_sent_joined_stage_after_stage(served, circle, tmp_path, capsys):
    out = tmp_path / "sent"
    code, stdout, err = run_cli(["replay", served, "--export", out], capsys)
    assert code == 0, err
    assert "the missions sent" in stdout
    accepted, sent = log_missions(served)
    assert sorted(accepted) == [1, 2]
    georef = circle.georef
    for sysid, missions in accepted.items():
        count, wps = waypoints(out / f"uav{sysid}.waypoints")
        home = wps[0]
        assert (home.frame, home.command) == (0, 16)
        c0, r0, c1, r1 = flyable_bounds(circle)
        col, row = georef.latlon_to_cell(home.x, home.y)
        assert c0 <= col <= c1 and r0 <= row <= r1  # on the map: a vehicle with no fix yet reports 0, 0
        route = [(round(wp.x * 1e7), round(wp.y * 1e7)) for wp in wps[1:]]
        assert set(route) <= sent[sysid]  # every waypoint is one the planner sent this vehicle
        # each accepted mission lies in the route whole and in order, the next one starting no later
        # than the one before ended: the route is the missions joined where they overlap
        start = end = 0
        for cells in missions:
            mission = [tuple(round(v * 1e7) for v in georef.cell_to_latlon(c, r)) for c, r in cells]
            k = next(k for k in range(start, end + 1) if route[k : k + len(mission)] == mission)
            start, end = k, k + len(mission)
        assert end == len(route) and count == len(route) + 1  # the last mission sent ends it
        assert route[: len(missions[0])] == [tuple(round(v * 1e7) for v in georef.cell_to_latlon(c, r)) for c, r in missions[0]]
        plan = json.loads((out / f"uav{sysid}.plan").read_text())
        jsonschema.validate(plan, PLAN_SCHEMA)
        assert [(round(i["params"][4] * 1e7), round(i["params"][5] * 1e7)) for i in plan["mission"]["items"]] == route
    lines = {n: g for n, g in kml_placemarks(out / "mission.kml").items() if g.geom_type == "LineString"}
    assert sorted(lines) == ["uav1", "uav2"]


def test_sent_missions_are_joined_where_they_overlap_and_a_home_item_is_home():
    def wp(seq, cell, command=16, frame=6):
        return MissionItem(seq, frame, command, 0, 1, 0.0, 0.0, 0.0, 0.0, cell[0], cell[1], 120.0)

    home = wp(0, (470000000, 80000000), frame=0)  # ArduPilot's item 0
    first = [home, wp(1, (1, 1), command=22), wp(2, (2, 2)), wp(3, (3, 3)), wp(4, (3, 3), command=17)]
    second = [home, wp(1, (2, 2)), wp(2, (3, 3)), wp(3, (4, 4)), wp(4, (4, 4), command=17)]
    apart = [wp(0, (9, 9)), wp(1, (10, 10))]  # no overlap (a vehicle lost and back): appended whole
    [(sysid, route, got_home)] = sent_routes({5: [first, second, apart]})
    assert sysid == 5 and got_home == (47.0, 8.0)
    assert [(i.x, i.y) for i in route] == [(1, 1), (2, 2), (3, 3), (4, 4), (9, 9), (10, 10)]
    assert [i.command for i in route] == [22, 16, 16, 16, 16, 16]  # the takeoff kept, the loiters left out


def test_replay_export_refuses_an_existing_file_and_two_logs(served, tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "uav2.plan").write_text("mine\n")
    code, _, err = run_cli(["replay", served, "--export", out], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "uav2.plan exists" in err
    assert sorted(p.name for p in out.iterdir()) == ["uav2.plan"] and (out / "uav2.plan").read_text() == "mine\n"
    code, _, err = run_cli(["replay", served, served, "--export", tmp_path / "two"], capsys)
    assert code == 2 and "--export exports one log" in err


# --- bad input ------------------------------------------------------------------------------


def test_a_map_without_georeference_is_refused_before_the_run(tmp_path, capsys):
    png = tmp_path / "plain.png"
    Image.new("L", (20, 20), 0).save(png)
    code, out, err = run_cli(["run", "--map", png, "--stages", 1, "--uavs", 1, "--export", tmp_path / "x"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "has no georeference" in err and not (tmp_path / "x").exists()


def test_an_existing_file_is_never_overwritten_and_nothing_is_written(tmp_path, capsys):
    out = tmp_path / "e"
    out.mkdir()
    (out / "uav2.waypoints").write_text("keep\n")
    code, stdout, err = run_cli(["run", "--map", CIRCLE, "--stages", 1, "-q", "--export", out], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "uav2.waypoints exists" in err
    assert "coverage" not in stdout  # refused before the run
    assert sorted(p.name for p in out.iterdir()) == ["uav2.waypoints"]
    assert (out / "uav2.waypoints").read_text() == "keep\n"


def test_an_unwritable_dir_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    for where in (blocker, blocker / "sub"):
        code, _, err = run_cli(["run", "--map", CIRCLE, "--stages", 1, "-q", "--export", where], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and "--export" in err, err
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        code, _, err = run_cli(["run", "--map", CIRCLE, "--stages", 1, "-q", "--export", locked / "out"], capsys)
        assert code == 2 and "not writable" in err


def test_a_name_taken_while_writing_rolls_the_export_back(tmp_path, monkeypatch):
    out = tmp_path / "race"
    out.mkdir()
    real_link = os.link

    def link(src, dst):  # another writer takes b.txt between the check and the write
        if Path(dst).name == "b.txt":
            Path(dst).write_text("theirs\n")
        real_link(src, dst)

    monkeypatch.setattr(export.os, "link", link)
    with pytest.raises(PlannerError, match="b.txt exists"):
        export.write_export_dir(out, {"a.txt": "1\n", "b.txt": "2\n", "c.txt": "3\n"})
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"] and (out / "b.txt").read_text() == "theirs\n"


def test_a_missing_dir_is_made_and_a_failed_write_leaves_none(tmp_path, monkeypatch):
    out = tmp_path / "new" / "deeper"
    written = export.write_export_dir(out, {"a.txt": "1\n"})
    assert written == [out / "a.txt"] and (out / "a.txt").read_text() == "1\n"
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]  # no temporary folder left
    fresh = tmp_path / "fresh"

    def link(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(export.os, "link", link)
    monkeypatch.setattr(export.os, "rename", link)
    with pytest.raises(PlannerError, match="No space left on device"):
        export.write_export_dir(fresh, {"a.txt": "1\n"})
    assert not fresh.exists()
