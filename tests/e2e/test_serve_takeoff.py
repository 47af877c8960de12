"""`planner serve --takeoff` with its own simulated vehicles on the ground (sim_vehicle --start ground):
fence, arming, mission mode, the climb, the stages, and --on-finish rtl / land. Real processes,
real UDP on loopback, the MCAP log read back."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from mission_io.logs import iter_log

MAPS = Path(__file__).resolve().parents[2] / "maps"


def _serve(tmp_path: Path, *args: str) -> tuple[dict, Counter, list]:
    out, log = tmp_path / "serve.json", tmp_path / "serve.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "planner", "serve", "--map", str(MAPS / "circle.yaml"), "-q", "-v",
         "--json", str(out), "--log", str(log), *args],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    messages = list(iter_log(log))
    events = Counter(m.topic for m in messages if m.topic.startswith("/planner/"))
    return json.loads(out.read_text()), events, messages


@pytest.mark.parametrize("finish", ["rtl", "land"])
def test_own_vehicles_take_off_fly_their_stages_and_finish(tmp_path, finish):
    result, events, messages = _serve(tmp_path, "--uavs", "2", "--stages", "3", "--takeoff", "--on-finish", finish)
    assert len(result["coverage_per_stage"]) == 3 and result["upload_failures"] == 0
    assert events["/planner/fence"] == 2 and events["/planner/vehicle_armed"] == 2
    assert events["/planner/vehicle_auto"] == 2 and events["/planner/climbed"] == 2
    assert events["/planner/vehicle_home" if finish == "rtl" else "/planner/vehicle_landed"] == 2
    assert [v["sources"]["airspeed"] for v in result["vehicles"]] == ["config", "config"]
    # The first mission each vehicle got starts with the takeoff, at the map's altitude.
    first_items = {}
    for m in messages:
        if m.topic.endswith("/MISSION_ITEM_INT") and m.data.get("_direction") == "tx" and m.data["mission_type"] == 0:
            first_items.setdefault(m.data["target_system"], m.data)
    assert {d["command"] for d in first_items.values()} == {22}  # MAV_CMD_NAV_TAKEOFF
    # Nothing was covered from the ground: the first stage's coverage comes from the air.
    assert 0 < result["coverage_per_stage"][0] < result["coverage_per_stage"][-1]


def test_a_fence_can_be_asked_for_without_takeoff(tmp_path):
    result, events, _ = _serve(tmp_path, "--uavs", "1", "--stages", "2", "--fence")
    assert events["/planner/fence"] == 1 and events.get("/planner/vehicle_armed", 0) == 0
    assert len(result["coverage_per_stage"]) == 2
