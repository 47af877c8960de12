"""`planner serve` on a lat/lon area with a no-fly circle: its own vehicles never fly into the zone,
and the fence it uploads carries the zone as an exclusion polygon."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

from pyproj import Geod

from mission_io.logs import iter_log

ROOT = Path(__file__).resolve().parents[2]
AREA = ROOT / "maps" / "example-area.geojson"


def _zone() -> tuple[float, float, float]:
    """(lon, lat, radius_m) of the example area's no-fly circle, read from the file."""
    (zone,) = [f for f in json.loads(AREA.read_text())["features"] if f["properties"].get("role") == "no-fly"]
    lon, lat = zone["geometry"]["coordinates"]
    return lon, lat, zone["properties"]["radius_m"]


def test_no_reported_position_enters_the_no_fly_circle(tmp_path):
    log, out = tmp_path / "area.mcap", tmp_path / "area.json"
    command = [sys.executable, "-m", "planner", "serve", "--map", str(AREA), "--cell-m", "200", "--stages", "40"]
    done = subprocess.run(
        command + ["--fence", "--log", str(log), "--json", str(out), "-q"], capture_output=True, text=True, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert "2311 mission cells" in done.stdout
    result = json.loads(out.read_text())
    assert result["upload_failures"] == 0 and result["coverage"] > 0.9
    lon0, lat0, radius_m = _zone()
    geod = Geod(ellps="WGS84")
    fence, closest_m = Counter(), float("inf")
    for m in iter_log(log):
        if m.topic.endswith("/GLOBAL_POSITION_INT") and m.data["_direction"] == "rx" and m.data["lat"]:
            closest_m = min(closest_m, geod.inv(lon0, lat0, m.data["lon"] / 1e7, m.data["lat"] / 1e7)[2])
        elif m.topic.endswith("/MISSION_ITEM_INT") and m.data["_direction"] == "tx" and m.data["mission_type"] == 1:
            fence[m.data["command"]] += 1
    # measured 1,672-1,693 m from the centre (170-190 m outside the 1,500 m circle) over three runs
    assert closest_m > radius_m, closest_m
    assert fence[5001] == 4 * 4  # each vehicle: the flyable area's 4 corners, inclusion
    assert fence[5002] >= 4 * 32  # and the zone as an exclusion polygon (a circle as a 64-gon)
