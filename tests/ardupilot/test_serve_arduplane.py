"""`planner serve --takeoff` flies the real ArduPlane SITL: from the ground, through the stages, and home.

Each test starts ArduPlane instances on the ground at the first start cells of maps/circle.yaml
(headings E, S, W), every one sending to one UDP port (`--serial0 udpclient:...`), runs `planner
serve` on that port as a user would (a subprocess), then listens to the autopilots itself: they
must be armed, in AUTO and up, with the fence left on board; or, with `--on-finish rtl`, back
over their home.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from decsmu_base.georef import load_georef
from mission_io.client import MissionClient
from mission_io.link import Link, mavlink2

from .sitl import free_udp_port

pytestmark = pytest.mark.arduplane

REPO = Path(__file__).resolve().parents[2]
CIRCLE = REPO / "maps" / "circle.yaml"
STARTS = [((30, 30), 90.0), ((70, 30), 180.0), ((70, 70), 270.0)]  # maps/circle.yaml's first three
ARDUPLANE_AUTO, ARDUPLANE_RTL = 10, 11
# ArduPlane runs its own protocol timers on its simulated clock: at speed-up 20 on a machine
# loaded with two test suites and a serve, it cancelled uploads whose items came 0.4 s of wall
# time late (8 s of its time). At 10 (the check; three SITLs hold 30 on a quiet machine,
# BENCHMARKS.md "ArduPlane SITL against sim_vehicle") it has twice the margin.
SPEEDUP = 10


def _homes(n: int) -> list[tuple[float, float, float, float]]:
    georef = load_georef(CIRCLE)
    return [(*georef.cell_to_latlon(*cell), 400.0, heading) for cell, heading in STARTS[:n]]


def _free_port() -> int:
    """A UDP port of the OS's choice, free again: serve listens there, the autopilots send there."""
    sock = free_udp_port()
    port = sock.getsockname()[1]
    sock.close()
    return port


def _serve(tmp_path: Path, args: list[str], timeout_s: float = 600.0) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / f"serve-{time.monotonic_ns()}.json"
    proc = subprocess.run(
        [sys.executable, "-m", "planner", "serve", "--map", str(CIRCLE), "-q", "--json", str(out),
         "--log", str(tmp_path / f"serve-{time.monotonic_ns()}.mcap"), *args],
        cwd=tmp_path, capture_output=True, text=True, timeout=timeout_s,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc, json.loads(out.read_text())


def _listen(port: int, sysids: list[int], seconds: float) -> dict[int, dict]:
    """What each autopilot says of itself for a while: last heartbeat, last position, its fence."""
    link = Link(f"udpin:127.0.0.1:{port}")
    state: dict[int, dict] = {s: {} for s in sysids}
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not all("hb" in s and "pos" in s for s in state.values()):
            link.send_heartbeat()
            for msg in link.poll():
                s = state.get(msg.get_srcSystem())
                if s is None:
                    continue
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    s["hb"] = msg
                elif msg.get_type() == "GLOBAL_POSITION_INT":
                    s["pos"] = msg
            time.sleep(0.02)
        for sysid in sysids:
            # the spec's 1.5 s a step, and patience: the lossy test reads it through its lossy radio
            client = MissionClient(link, sysid, item_timeout_s=1.5, retries=20)
            state[sysid]["fence"] = client.download(mission_type=1)
    finally:
        link.close()
    return state


def test_three_arduplanes_take_off_search_and_stay_up_in_auto(arduplanes, tmp_path):
    stages = 8
    port = _free_port()
    arduplanes(_homes(3), gcs_port=port, speedup=SPEEDUP)
    _, flown = _serve(
        tmp_path,
        [
            "--uavs",
            "3",
            "--vehicle",
            f"udpin:127.0.0.1:{port}",
            "--speedup",
            str(SPEEDUP),
            "--stages",
            str(stages),
            "--takeoff",
        ],
    )
    assert flown["upload_failures"] == 0
    assert len(flown["coverage_per_stage"]) == stages
    kinds = {v["sysid"]: v for v in flown["vehicles"]}
    assert set(kinds) == {1, 2, 3}
    for v in kinds.values():  # the airframe came from the autopilot's own parameters
        assert v["autopilot"].startswith("ArduPilot") and v["fixed_wing"]
        assert v["sources"]["airspeed"].startswith("AIRSPEED_CRUISE") and v["airspeed_m_s"] == pytest.approx(22.0)
        assert v["sources"]["acceptance_radius"].startswith("WP_RADIUS")
    state = _listen(port, [1, 2, 3], seconds=20.0)
    for sysid, s in state.items():
        hb, pos = s["hb"], s["pos"]
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, f"sysid {sysid} is not armed"
        assert hb.custom_mode == ARDUPLANE_AUTO, f"sysid {sysid} is in mode {hb.custom_mode}, not AUTO"
        assert pos.relative_alt / 1000.0 > 50.0, f"sysid {sysid} is at {pos.relative_alt / 1000.0} m"
        assert len(s["fence"]) >= 3 and all(item.command == 5001 for item in s["fence"])
    # the same mission with serve's own simulated vehicles, born in the air
    _, simulated = _serve(tmp_path, ["--uavs", "3", "--stages", str(stages)])
    assert flown["coverage"] >= 0.85 * simulated["coverage"], (flown["coverage"], simulated["coverage"])


def test_on_finish_rtl_brings_an_arduplane_home(arduplanes, tmp_path):
    port = _free_port()
    home = _homes(1)[0]
    arduplanes([home], gcs_port=port, speedup=SPEEDUP)
    _serve(
        tmp_path,
        ["--uavs", "1", "--vehicle", f"udpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--stages", "2", "--takeoff",
         "--on-finish", "rtl"],
    )  # fmt: skip
    state = _listen(port, [1], seconds=20.0)[1]
    assert state["hb"].custom_mode == ARDUPLANE_RTL
    georef = load_georef(CIRCLE)
    here = georef.latlon_to_cell_frac(state["pos"].lat / 1e7, state["pos"].lon / 1e7)
    there = georef.latlon_to_cell_frac(home[0], home[1])
    assert math.dist(here, there) <= 2.5, f"{math.dist(here, there):.1f} cells from home"


def _command(link: Link, sysid: int, command: int, *params: float) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    link.send(mavlink2.MAVLink_command_long_message(sysid, 1, command, 0, *p))


def test_without_takeoff_serve_arms_nothing_it_waits_and_says_why(arduplanes, tmp_path):
    port = _free_port()
    arduplanes(_homes(1), gcs_port=port, speedup=SPEEDUP)
    config = tmp_path / "impatient.yaml"
    config.write_text("ready_timeout_s: 6\n")
    proc = subprocess.run(
        [sys.executable, "-m", "planner", "serve", "--map", str(CIRCLE), "-q", "--uavs", "1", "--config", str(config),
         "--vehicle", f"udpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--stages", "2",
         "--log", str(tmp_path / "waited.mcap")],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "waiting for it to be armed and flying (serve arms nothing without --takeoff)" in proc.stdout + proc.stderr
    assert "not ready within 6 s: waiting for being armed and flying" in proc.stderr.splitlines()[-1]
    hb = _listen(port, [1], seconds=10.0)[1]["hb"]
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 0  # disarmed, MANUAL


def test_an_arduplane_flown_up_by_its_operator_is_taken_over_in_the_air(arduplanes, tmp_path):
    from mission_io.missions import MissionItem, home_item
    from planner.serve.conventions import takeoff_item

    port = _free_port()
    home = _homes(1)[0]
    arduplanes([home], gcs_port=port, speedup=SPEEDUP)
    # The operator: a takeoff and a loiter ahead, armed when ready, AUTO.
    link = Link(f"udpin:127.0.0.1:{port}")
    try:
        lat, lon = home[0], home[1] + 0.01
        mission = [
            home_item(home[0], home[1]),
            takeoff_item(1, lat, lon, 120.0),
            MissionItem.loiter_unlimited(2, lat, lon, 120.0),
        ]
        deadline = time.monotonic() + 60
        ready = False
        while not ready and time.monotonic() < deadline:
            link.send_heartbeat()
            for msg in link.poll():
                if msg.get_type() == "SYS_STATUS" and msg.onboard_control_sensors_health & 0x10000000:
                    ready = True
            time.sleep(0.05)
        assert ready
        MissionClient(link, 1).upload(mission, verify=False)
        armed = up = False
        while not up and time.monotonic() < deadline:
            link.send_heartbeat()
            if not armed:
                _command(link, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            _command(link, 1, mavlink2.MAV_CMD_DO_SET_MODE, 1.0, float(ARDUPLANE_AUTO))
            t = time.monotonic() + 0.5
            while time.monotonic() < t:
                for msg in link.poll():
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                    if msg.get_type() == "GLOBAL_POSITION_INT" and msg.relative_alt > 60_000:
                        up = True
                time.sleep(0.02)
        assert up, "the operator's takeoff did not get it up"
    finally:
        link.close()
    proc, flown = _serve(
        tmp_path, ["--uavs", "1", "--vehicle", f"udpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--stages", "3"]
    )
    assert "waiting for it to be armed and flying" not in proc.stdout + proc.stderr  # it was: taken over at once
    assert flown["upload_failures"] == 0 and len(flown["coverage_per_stage"]) == 3
    state = _listen(port, [1], seconds=10.0)[1]
    assert state["hb"].custom_mode == ARDUPLANE_AUTO and state["pos"].relative_alt > 50_000


def test_two_arduplanes_through_a_lossy_radio_take_off_and_fly_every_stage(arduplanes, tmp_path):
    """10 % of the datagrams lost each way between each autopilot and serve: a radio per plane (a
    proxy each: its plane sends to it, it forwards to serve's port, serve answers each sysid
    through the proxy it heard it from); ArduPlane's protocol timers run at its own speed-up.

    One proxy for both planes would be a different link: it sends what serve says back to the last
    plane it heard, so half of each plane's replies would go to the other plane."""
    from contextlib import ExitStack

    from mission_io.proxy import Impairment, LossyProxy

    port = _free_port()
    with ExitStack() as radios:
        proxies = [
            radios.enter_context(LossyProxy(("127.0.0.1", port), impairment=Impairment(drop=0.1), seed=3 + i))
            for i in range(2)
        ]
        for i, (home, proxy) in enumerate(zip(_homes(2), proxies, strict=True)):
            arduplanes([home], gcs_port=proxy.port, speedup=SPEEDUP, first_sysid=i + 1)
        _, flown = _serve(
            tmp_path,
            ["--uavs", "2", "--vehicle", f"udpin:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--stages", "4", "--takeoff",
             "-v"],
        )  # fmt: skip
        assert len(flown["coverage_per_stage"]) == 4
        for proxy in proxies:
            assert proxy.stats.up.dropped > 0 and proxy.stats.down.dropped > 0
        state = _listen(port, [1, 2], seconds=30.0)
    for sysid, s in state.items():
        assert s["hb"].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and s["hb"].custom_mode == ARDUPLANE_AUTO
        assert s["pos"].relative_alt / 1000.0 > 50.0
