"""sim_vehicle --count: many vehicles in one process, ArduPilot's multi-instance numbering, one clock."""

import json
import subprocess
import sys
import time

import pytest

from decsmu_base.clock import ClockFile, FollowerClock
from mission_io.client import MissionClient, upload_missions
from mission_io.link import Link
from mission_io.missions import MissionItem
from sim_vehicle.cli import build_parser, swarm_configs
from sim_vehicle.launch import spawn_swarm

LAT, LON = 47.0, 8.0


def configs(*argv):
    return swarm_configs(build_parser().parse_args(list(argv)))


def test_instances_sysids_and_ports_follow_ardupilot_multi_instance():
    vehicles = configs("-I", "2", "--count", "3")
    assert [(c.sysid, c.port) for c in vehicles] == [(3, 14580), (4, 14590), (5, 14600)]
    assert [c.port for c in configs("--count", "3", "--port", "0")] == [0, 0, 0]
    east = [c.lon_deg for c in configs("--count", "3", "--lat", str(LAT), "--lon", str(LON), "--spacing-m", "100")]
    assert east[0] == pytest.approx(LON) and east[1] - east[0] == pytest.approx(east[2] - east[1], rel=1e-6)
    assert (east[1] - east[0]) * 111_320 * 0.682 == pytest.approx(100.0, rel=0.01)  # 100 m east at 47 deg N


def test_bad_swarms_are_one_line_errors(tmp_path):
    starts = tmp_path / "starts.json"
    starts.write_text(json.dumps([{"lat_deg": LAT, "lon_deg": LON}] * 2))
    for argv, needle in (
        (["--count", "3", "--sysid", "254"], "past sysid 255"),
        (["--count", "0"], "--count 0"),
        (["--count", "3", "--starts", str(starts)], "--starts lists 2 vehicles, --count says 3"),
        (["--starts", str(tmp_path / "missing.json")], "missing.json"),
        (["--count", "2", "--serial", "/dev/null:57600"], "--serial carries one vehicle"),
        (["--count", "2", "--clock", str(starts), "--port", "0"], "not a clock file"),
    ):
        done = subprocess.run([sys.executable, "-m", "sim_vehicle", *argv], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, (argv, done.stderr)
        assert done.stderr.count("\n") == 1 and needle in done.stderr, (argv, done.stderr)
        assert done.stdout == ""  # nothing said listening: nothing was left bound


def test_a_swarm_process_flies_each_vehicle_as_its_own_autopilot():
    specs = [dict(sysid=11 + k, lat_deg=LAT, lon_deg=LON + 0.01 * k, heading_deg=90.0, uid=500 + k) for k in range(4)]
    swarm = spawn_swarm(specs, speedup=5.0)
    links = []
    try:
        members = swarm.members()
        assert [m.sysid for m in members] == [11, 12, 13, 14] and len({m.url for m in members}) == 4
        links = [Link(m.url) for m in members]
        for member, link in zip(members, links):
            beat = link.wait_heartbeat(timeout_s=10.0)
            assert beat is not None and beat.get_srcSystem() == member.sysid
        # one upload each, all at once, read back: each vehicle holds its own mission
        jobs = {
            MissionClient(link, m.sysid): [
                MissionItem.waypoint(i, LAT + 0.001 * i, LON + 0.01 * k, 100.0) for i in range(3 + k)
            ]
            for k, (m, link) in enumerate(zip(members, links))
        }
        assert upload_missions(jobs) == {11: None, 12: None, 13: None, 14: None}
        for client, items in jobs.items():
            assert len(client.download()) == len(items)
        assert swarm.exit_code is None
    finally:
        for link in links:
            link.close()
        summary = swarm.stop()
    assert summary.count("stopped after") == 4 and "paced time ran at" in summary


def test_serve_s_clock_holds_its_vehicles_while_serve_does_not_look():
    shared = ClockFile.create(0.05)
    swarm = None
    try:
        swarm = spawn_swarm(
            [dict(sysid=1, lat_deg=LAT, lon_deg=LON), dict(sysid=2, lat_deg=LAT, lon_deg=LON + 0.01)],
            speedup=20.0,
            clock=shared,
        )
        follower = FollowerClock(shared)
        time.sleep(0.5)  # free running until serve first looks
        first = follower.now()
        assert first > 0.2
        time.sleep(1.0)  # serve "busy": the vehicles may run 50 ms past its reading, no further
        assert shared.slot_s(0) == pytest.approx(first + 0.05, abs=0.002)
        for _ in range(50):  # serve looks again, often: the vehicles run on
            follower.now()
            time.sleep(0.01)
        assert follower.now() > first + 0.2
        assert swarm.exit_code is None
    finally:
        if swarm is not None:
            assert "in lockstep with" in swarm.stop()
        shared.close()


def test_sigterm_stops_a_swarm_still_waiting_for_its_ground_station():
    # nothing is due while it waits (--wait-for-gcs, no --out): the stop must not wait for a datagram
    swarm = spawn_swarm([dict(sysid=1), dict(sysid=2)], extra_args=["--wait-for-gcs"])
    time.sleep(0.3)
    swarm.process.terminate()
    swarm.process.wait(5)  # TimeoutExpired: it slept through the signal
    assert swarm.exit_code == 0 and swarm.stop().count("stopped after") == 2
