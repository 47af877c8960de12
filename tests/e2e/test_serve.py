"""`planner serve` end to end: real sim_vehicle processes, real UDP on loopback, a real MCAP log."""

import os
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from decsmu_base.headings import heading_to_compass_deg
from mission_io.logs import iter_log
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.replay.analysis import replay
from planner.serve.daemon import resolve_speedup, serve
from sim_vehicle.launch import spawn_vehicle

MAPS = Path(__file__).resolve().parents[2] / "maps"


def read_log(path):
    log = iter_log(path)
    messages = list(log)
    assert log.complete, log.damage
    return messages


def uploads_from_frames(messages):
    """Per target sysid, the item lists our client sent, one per upload. A MISSION_COUNT sent
    again before any item (the spec's retry when no request came in time, as under load) is the
    same upload, not a new one."""
    uploads = defaultdict(list)
    for m in messages:
        if m.data.get("_direction") != "tx" if isinstance(m.data, dict) else True:
            continue
        name = m.topic.rsplit("/", 1)[-1]
        if name == "MISSION_COUNT":
            sent = uploads[m.data["target_system"]]
            if not sent or sent[-1]:
                sent.append({})
        elif name == "MISSION_ITEM_INT":
            uploads[m.data["target_system"]][-1][m.data["seq"]] = (m.data["x"], m.data["y"])
    return uploads


def test_serve_few_stages_plans_uploads_and_records(tmp_path):
    mission_map = load_map(MAPS / "circle.yaml")
    cfg = PlannerConfig(stages=4, n_uavs=3)
    log_path = tmp_path / "run.mcap"
    result = serve(mission_map, cfg, log_path=log_path)
    assert not result.interrupted
    assert len(result.coverage_per_stage) == 4 and len(result.planning_time_per_stage_s) == 4
    assert result.uploads >= 12 and result.upload_failures == 0
    # 3 vehicles x 4 stages x 7 cells with 3x3 windows: clearly more than the start windows
    assert 0.03 < result.coverage <= 1.0
    assert result.coverage_per_stage == sorted(result.coverage_per_stage)
    # coverage comes from the reported positions: rebuilding it from the positions in the log gives it exactly
    rebuilt = replay(log_path)
    assert rebuilt.coverage == result.coverage and rebuilt.coverage_per_stage == result.coverage_per_stage

    messages = read_log(log_path)
    topics = Counter(m.topic for m in messages)
    for sysid in (1, 2, 3):
        assert topics[f"/mavlink/{sysid}/1/HEARTBEAT"] > 0
        assert topics[f"/mavlink/{sysid}/1/GLOBAL_POSITION_INT"] > 10
        assert topics[f"/mavlink/{sysid}/1/MISSION_ITEM_REACHED"] > 0
        assert topics[f"/vehicle/{sysid}/location"] == topics[f"/mavlink/{sysid}/1/GLOBAL_POSITION_INT"]
    assert topics["/map/area"] == 1 and topics["/plan/paths"] == result.uploads
    assert topics["/planner/stage"] == 4 and topics["/planner/summary"] == 1
    upload_events = [m.data for m in messages if m.topic == "/planner/upload"]
    assert sum(e["ok"] for e in upload_events) == result.uploads

    # every uploaded mission is exactly its plan, then a loiter at its last cell: the frames sent hold them
    georef = mission_map.georef
    plans = defaultdict(list)
    for m in messages:
        if m.topic == "/planner/plan":
            plans[m.data["sysid"]].append(m.data["cells"])
    sent = uploads_from_frames(messages)
    for sysid, plan_cells in plans.items():
        assert len(sent[sysid]) == len(plan_cells)
        for items, cells in zip(sent[sysid], plan_cells):
            got = [georef.latlon_to_cell(items[s][0] / 1e7, items[s][1] / 1e7) for s in sorted(items)]
            assert got == [tuple(c) for c in cells] + [tuple(cells[-1])]

    # the summary section agrees with what a linear read found, topic by topic
    with open(log_path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_channel = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert by_channel == dict(topics)
    scan = iter_log(log_path).scan()
    metadata = dict(scan.metadata)
    assert metadata["config"]["stages"] == "4" and metadata["map"]["mission_cells"] == "5024"
    assert [a.name for a in scan.attachments] == ["circle.yaml", "mission_mask.png"]
    assert scan.counts == dict(topics)


def test_serve_connects_to_vehicles_started_elsewhere(tmp_path):
    mission_map = load_map(MAPS / "rectangle.yaml")
    cfg = PlannerConfig(stages=3)
    speedup = resolve_speedup(cfg, mission_map.georef.cell_size_m)
    vehicles = []
    try:
        for sysid, start in ((7, mission_map.starts[0]), (9, mission_map.starts[2])):
            lat, lon = mission_map.georef.cell_to_latlon(start.col, start.row)
            vehicles.append(
                spawn_vehicle(
                    sysid=sysid,
                    lat_deg=lat,
                    lon_deg=lon,
                    heading_deg=heading_to_compass_deg(start.heading),
                    speedup=speedup,
                    extra_args=[
                        "--acceptance-radius-m",
                        "70",
                        "--max-turn-rate-deg-s",
                        "45",
                        "--position-rate-hz",
                        "0.6",
                    ],
                )
            )
        result = serve(mission_map, cfg, log_path=tmp_path / "ext.mcap", vehicle_urls=[v.url for v in vehicles])
        assert len(result.coverage_per_stage) == 3 and result.uploads >= 6
        assert result.coverage > 0.01
        assert all(v.alive() for v in vehicles)  # not ours: left flying
        topics = Counter(m.topic for m in read_log(tmp_path / "ext.mcap"))
        assert topics["/mavlink/7/1/MISSION_ACK"] >= 3 and topics["/mavlink/9/1/MISSION_ACK"] >= 3
    finally:
        for v in vehicles:
            v.stop()


def test_sigint_mid_run_leaves_a_complete_log(tmp_path):
    log_path = tmp_path / "cut.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "planner.cli", "serve", "--map", str(MAPS / "island.png"), "--log", str(log_path), "-q"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"},
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log_path.exists() or log_path.stat().st_size < 200_000):
            time.sleep(0.2)
        size = log_path.stat().st_size if log_path.exists() else None
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:  # a hang: SIGABRT makes faulthandler print every thread's stack
            proc.send_signal(signal.SIGABRT)
            out, err = proc.communicate(timeout=30)
            pytest.fail(f"serve still running 30 s after SIGINT (log {size} bytes then); its stacks:\n{err[-6000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted after" in out and str(log_path) in out
    messages = read_log(log_path)
    assert any(m.topic == "/planner/summary" for m in messages)
    assert sum(m.topic.endswith("GLOBAL_POSITION_INT") for m in messages) > 20


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped interrupt
def test_a_ctrl_c_that_lands_in_a_finalizer_still_stops_serve(tmp_path):
    """Python prints and drops an exception raised while it runs a finalizer (__del__, a weakref
    callback), a KeyboardInterrupt from Ctrl-C's handler too. That once left serve running 30 s
    after SIGINT (test_sigint_mid_run_leaves_a_complete_log, 2026-12-23: the stacks showed its loop
    running on). The handler also sets a flag the loop checks, so the stop is not lost."""
    from planner.serve.daemon import Daemon

    class InterruptedFinalizer:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:  # the handler runs here, between two bytecodes
                pass

    mission_map = load_map(MAPS / "circle.yaml")
    cfg = PlannerConfig(stages=40, n_uavs=2)

    def on_status(text, stage):
        if stage == 2:
            InterruptedFinalizer()  # made and dropped: its __del__ runs now, and swallows the interrupt

    daemon = Daemon(mission_map, cfg, log_path=tmp_path / "cut.mcap", on_status=on_status)
    result = daemon.run()
    assert result.interrupted
    assert len(result.coverage_per_stage) < 10, len(result.coverage_per_stage)
    assert any(m.topic == "/planner/summary" for m in read_log(tmp_path / "cut.mcap"))


def test_a_dead_vehicle_and_garbage_packets_do_not_stop_the_daemon(tmp_path):
    import os as _os
    import socket

    from planner.serve.daemon import Daemon

    mission_map = load_map(MAPS / "circle.yaml")
    cfg = PlannerConfig(stages=5, n_uavs=2, vehicles_per_process=1)  # a process each: one can die alone
    daemon = None

    def on_status(text, stage):
        if stage == 1:
            with socket.fromfd(daemon.fleet.vehicles[0].link.fileno(), socket.AF_INET, socket.SOCK_DGRAM) as ours:
                port = ours.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                for size in (1, 7, 280, 2000):
                    sock.sendto(_os.urandom(size), ("127.0.0.1", port))
                sock.sendto(b"\xfd\x09\x00\x00", ("127.0.0.1", port))  # a truncated MAVLink 2 frame
        if stage == 2:
            daemon.fleet.vehicles[1].process.process.kill()

    daemon = Daemon(mission_map, cfg, log_path=tmp_path / "lost.mcap", on_status=on_status)
    result = daemon.run()
    assert result.vehicles_lost == 1
    assert len(result.coverage_per_stage) == 5  # the survivor finished the mission
    # the link's socket is connected to its vehicle: garbage from another socket never reaches serve
    # (garbage that does, on a shared udpin port: tests/hostile/test_flood_serve.py)
    assert daemon.fleet.vehicles[0].link.bad_frames == 0
    messages = read_log(tmp_path / "lost.mcap")
    topics = Counter(m.topic for m in messages)
    assert topics["/planner/vehicle_lost"] == 1
    [lost] = [m.data for m in messages if m.topic == "/planner/vehicle_lost"]
    assert lost == {"sysid": 2, "cause": "its process exited with code -9"}


def test_a_vehicle_whose_mission_is_cleared_elsewhere_is_replanned_from_where_it_is(tmp_path, monkeypatch):
    import planner.serve.fleet
    from mission_io.link import Link, mavlink2
    from planner.serve.daemon import Daemon

    # sim_vehicle takes mission writes from its owner only (here serve); a stock autopilot takes
    # them from any ground station, which is what this test needs.
    flight_args = planner.serve.fleet.sim_vehicle_args
    monkeypatch.setattr(planner.serve.fleet, "sim_vehicle_args", lambda *a: flight_args(*a) + ["--gcs-writes", "any"])

    mission_map = load_map(MAPS / "circle.yaml")
    cfg = PlannerConfig(stages=6, n_uavs=2)
    cleared = {}

    def on_status(text, stage):
        if stage == 2 and not cleared:
            other_gcs = Link(daemon.fleet.vehicles[0].process.url, source_system=250)
            other_gcs.send(mavlink2.MAVLink_mission_clear_all_message(1, 1, 0))
            cleared["ack"] = other_gcs.wait_for(lambda m: m.get_type() == "MISSION_ACK", 2.0)
            other_gcs.close()

    daemon = Daemon(mission_map, cfg, log_path=tmp_path / "cleared.mcap", on_status=on_status)
    result = daemon.run()
    assert cleared["ack"] is not None and cleared["ack"].type == mavlink2.MAV_MISSION_ACCEPTED
    assert len(result.coverage_per_stage) == 6 and result.vehicles_lost == 0
    replans = [m.data for m in read_log(tmp_path / "cleared.mcap") if m.topic == "/planner/plan"]
    assert any(p["sysid"] == 1 and p["stage"] > 2 and not p["on_plan"] for p in replans)


def _children(pid):
    kids = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids |= {int(k) for k in (task / "children").read_text().split()}
    return kids


def _running(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_a_killed_planner_leaves_no_vehicles_flying(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "planner.cli",
            "serve",
            "--map",
            str(MAPS / "circle.yaml"),
            "--log",
            str(tmp_path / "k.mcap"),
            "-q",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        kids = set()
        while time.monotonic() < deadline and len(kids) < 1:
            time.sleep(0.2)
            kids = _children(proc.pid)
        assert len(kids) == 1  # its four vehicles fly in one sim_vehicle process (vehicles_per_process 64)
        time.sleep(1.0)
        proc.kill()  # SIGKILL: no chance to stop them itself
        proc.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(_running(k) for k in kids):
            time.sleep(0.1)
        assert not any(_running(k) for k in kids)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_survives_a_lossy_link(tmp_path):
    # 20 % of the datagrams lost each way: uploads are retried, lost progress reports are recovered
    # from MISSION_CURRENT, and every stage still completes.
    mission_map = load_map(MAPS / "circle.yaml")
    cfg = PlannerConfig(stages=5, n_uavs=2, link_loss_rate=0.2, upload_lead_waypoints=4)
    log_path = tmp_path / "lossy.mcap"
    result = serve(mission_map, cfg, log_path=log_path)
    assert len(result.coverage_per_stage) == 5 and result.vehicles_lost == 0
    assert result.upload_retries > 0 and result.uploads >= 10
    rebuilt = replay(log_path)
    assert rebuilt.coverage == result.coverage and rebuilt.upload_retries == result.upload_retries
    lost = sum(stream.lost for stream in rebuilt.streams.values())
    received = sum(stream.received for stream in rebuilt.streams.values())
    assert 0.1 < lost / (lost + received) < 0.3  # the loss shows up as MAVLink sequence gaps
