"""`planner serve` where users fly: beside other planners, over the connections users know, with a
ground station watching, a planner that dies, a full disk and a crash to resume from."""

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from mission_io.link import Link, mavlink2
from mission_io.logs import iter_log
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import load_map
from planner.serve.daemon import Daemon, serve
from sim_vehicle.launch import spawn_vehicle
from testing.hand_vehicles import HAND_STARTED_ARGS, start_vehicles

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")


def read_log(path):
    log = iter_log(path)
    messages = list(log)
    return messages


def test_four_planners_started_at_once_each_fly_their_own_vehicles(tmp_path):
    def command(i):
        return [
            sys.executable,
            "-m",
            "planner.cli",
            "serve",
            "--map",
            str(MAPS / "circle.yaml"),
            "--uavs",
            "2",
            "--stages",
            "3",
            "--log",
            str(tmp_path / f"p{i}.mcap"),
            "--json",
            str(tmp_path / f"p{i}.json"),
            "-q",
        ]

    lone = subprocess.run(command("lone"), capture_output=True, text=True, timeout=120)
    assert lone.returncode == 0, lone.stderr
    procs = [subprocess.Popen(command(i), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(4)]
    outs = [p.communicate(timeout=180) for p in procs]
    lone_result = json.loads((tmp_path / "plone.json").read_text())
    for i, (p, (out, err)) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, err
        result = json.loads((tmp_path / f"p{i}.json").read_text())
        assert len(result["coverage_per_stage"]) == 3 and result["vehicles_lost"] == 0
        assert result["upload_failures"] == 0 and result["uploads"] >= 6
        assert abs(result["coverage"] - lone_result["coverage"]) < 0.02
        # each planner talked to its own two vehicles only: one upload per plan, and nobody else's
        messages = read_log(tmp_path / f"p{i}.mcap")
        plans = Counter(m.data["sysid"] for m in messages if m.topic == "/planner/plan")
        acks = Counter(
            int(m.topic.split("/")[2])
            for m in messages
            if m.topic.endswith("/MISSION_ACK") and m.data.get("_direction") == "rx" and m.data["type"] == 0
        )
        assert set(plans) == {1, 2} and set(acks) == {1, 2}
        assert all(acks[s] >= plans[s] - 1 for s in plans)  # the last plan may be cut by the end


def test_a_killed_planner_leaves_its_vehicles_loitering_inside_the_flyable_area(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=50)
    vehicles, speedup = start_vehicles(CIRCLE, cfg, 2)
    log_path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "planner.cli",
            "serve",
            "--map",
            str(MAPS / "circle.yaml"),
            "--stages",
            "50",
            "--log",
            str(log_path),
            "-q",
            *[a for v in vehicles for a in ("--vehicle", v.url)],
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log_path.exists() or log_path.stat().st_size < 60_000):
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        grid = Grid.for_config(CIRCLE.mission, cfg)
        georef = CIRCLE.georef
        farthest = {}
        links = [Link(v.url) for v in vehicles]
        try:
            end = time.monotonic() + 150.0 / speedup  # 150 s of simulated flight after the planner died
            while time.monotonic() < end:
                for link in links:
                    link.send_heartbeat()
                    for msg in link.recv(0.05):
                        if msg.get_type() == "GLOBAL_POSITION_INT":
                            col, row = georef.latlon_to_cell(msg.lat / 1e7, msg.lon / 1e7)
                            assert grid.is_flyable(col, row), (msg.get_srcSystem(), col, row)
                            farthest[msg.get_srcSystem()] = farthest.get(msg.get_srcSystem(), 0) + 1
        finally:
            for link in links:
                link.close()
        assert set(farthest) == {1, 2} and all(n >= 5 for n in farthest.values())
        assert all(v.alive() for v in vehicles)
    finally:
        if proc.poll() is None:
            proc.kill()
        for v in vehicles:
            v.stop()


def test_udpin_one_port_for_every_vehicle_told_apart_by_sysid(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=3)
    daemon = Daemon(CIRCLE, cfg, log_path=tmp_path / "udpin.mcap", vehicle_urls=["udpin:127.0.0.1:0"])
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("r", daemon.run()))
    thread.start()
    vehicles = []
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not daemon.fleet.links:
            time.sleep(0.01)
        with socket.fromfd(daemon.fleet.links[0].fileno(), socket.AF_INET, socket.SOCK_DGRAM) as sock:
            port = sock.getsockname()[1]
        # SITL's --out: the vehicles send to the planner's one listening port
        vehicles, _ = start_vehicles(CIRCLE, cfg, 2, extra=["--out", f"udpout:127.0.0.1:{port}"], sysid0=5)
        thread.join(120)
        assert not thread.is_alive()
    finally:
        for v in vehicles:
            v.stop()
    r = result["r"]
    assert len(r.coverage_per_stage) == 3 and r.upload_failures == 0 and r.uploads >= 6
    plans = Counter(m.data["sysid"] for m in read_log(tmp_path / "udpin.mcap") if m.topic == "/planner/plan")
    assert set(plans) == {5, 6}


def test_out_forwards_the_flight_to_a_ground_station_which_can_talk_to_the_vehicles(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=4)
    gcs = Link("udpin:127.0.0.1:0")  # a ground station listening, as QGroundControl does on 14550
    with socket.fromfd(gcs.fileno(), socket.AF_INET, socket.SOCK_DGRAM) as sock:
        port = sock.getsockname()[1]
    seen = Counter()
    answered = {}
    served = threading.Event()

    def watch():  # the whole flight (until serve returns), not only until its answer came
        deadline = time.monotonic() + 60
        asked = False
        while time.monotonic() < deadline:
            msgs = gcs.recv(0.05)
            if served.is_set() and not msgs:
                break  # serve is done and its relay quiet
            for msg in msgs:
                seen[(msg.get_srcSystem(), msg.get_type())] += 1
                if msg.get_type() == "MISSION_COUNT" and msg.target_system == 255:
                    answered["count"] = msg.count
            if not asked and seen[(1, "MISSION_ITEM_REACHED")] > 0:  # it holds a mission from serve
                gcs.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 0))
                asked = True

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        result = serve(CIRCLE, cfg, log_path=tmp_path / "out.mcap", out_urls=[f"udpout:127.0.0.1:{port}"])
    finally:
        served.set()
    watcher.join(70)
    gcs.close()
    assert len(result.coverage_per_stage) == 4
    assert seen[(1, "HEARTBEAT")] > 0 and seen[(2, "GLOBAL_POSITION_INT")] > 3
    assert answered.get("count", 0) >= 2  # the vehicle answered the ground station's download through serve


def fill_the_disk(daemon, after_bytes=20_000):
    """The log's file fails with ENOSPC once `after_bytes` reached it -> [stages done when it first failed]."""
    import errno

    stream = daemon.recorder._stream
    written, failed_at_stage = [0], []
    real_write = stream.write

    def write(data):
        written[0] += len(data)
        if written[0] > after_bytes:
            if not failed_at_stage:
                failed_at_stage.append(len(daemon.scheduler.stages) if daemon.scheduler is not None else 0)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(data)

    stream.write = write
    return failed_at_stage


def test_a_full_disk_stops_the_log_with_one_warning_and_the_mission_goes_on(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=4)
    said = []
    daemon = Daemon(CIRCLE, cfg, log_path=tmp_path / "full.mcap", on_message=said.append)
    failed_at_stage = fill_the_disk(daemon)
    result = daemon.run()
    # the disk filled before the last stage ended (not only at the log's close), and the mission went on
    assert failed_at_stage and failed_at_stage[0] < 4
    assert len(result.coverage_per_stage) == 4 and not result.interrupted
    assert result.log_error and "No space left" in result.log_error
    warnings = [s for s in said if "recording stopped" in s]
    assert len(warnings) == 1
    assert "coverage" in result.to_json()


def test_log_errors_stop_ends_the_mission_when_the_disk_fills(tmp_path):
    import pytest

    from mission_io.recorder import RecorderError

    cfg = PlannerConfig(n_uavs=2, stages=40)
    daemon = Daemon(CIRCLE, cfg, log_path=tmp_path / "full.mcap", log_errors="stop")
    failed_at_stage = fill_the_disk(daemon)
    with pytest.raises(RecorderError, match="No space left"):
        daemon.run()
    assert failed_at_stage and failed_at_stage[0] < 40
    assert len(daemon.scheduler.stages) < 40  # stopped there, not flown to the end
    assert all(v.process.exit_code is not None for v in daemon.fleet.vehicles)  # its vehicles stopped


def test_resume_continues_a_crashed_mission_from_its_log(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=3)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 2)
    try:
        first = serve(CIRCLE, cfg, log_path=tmp_path / "a.mcap", vehicle_urls=[v.url for v in vehicles])
        assert len(first.coverage_per_stage) == 3
        more = cfg.replace(stages=5)
        second = serve(
            CIRCLE,
            more,
            log_path=tmp_path / "b.mcap",
            vehicle_urls=[v.url for v in vehicles],
            resume_log=tmp_path / "a.mcap",
        )
    finally:
        for v in vehicles:
            v.stop()
    assert len(second.coverage_per_stage) == 5
    assert second.coverage_per_stage[:3] == first.coverage_per_stage
    assert second.coverage > first.coverage  # the searched map was rebuilt, then grew
    stages = [m.data["stage"] for m in read_log(tmp_path / "b.mcap") if m.topic == "/planner/plan"]
    assert min(stages) == 4 and max(stages) == 5


class TcpBridge:
    """SITL's TCP port, in small: one TCP client <-> a vehicle's UDP port, bytes relayed as they come."""

    def __init__(self, vehicle_port):
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.port = self.server.getsockname()[1]
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        import select

        self.server.settimeout(10)
        conn, _ = self.server.accept()
        with conn:
            while self.running:
                ready, _, _ = select.select([conn, self.udp], [], [], 0.05)
                if conn in ready:
                    try:
                        data = conn.recv(65536)
                    except OSError:  # the planner closed its end (a reset at shutdown)
                        return
                    if not data:
                        return
                    self.udp.sendto(data, self.vehicle)  # a ground station sends whole frames per write here
                if self.udp in ready:
                    data, _ = self.udp.recvfrom(65536)
                    try:
                        conn.sendall(data)
                    except OSError:
                        return

    def close(self):
        self.running = False
        self.thread.join(2)
        self.server.close()
        self.udp.close()


def test_tcp_vehicle_like_sitl_port_5760(tmp_path):
    cfg = PlannerConfig(n_uavs=1, stages=3)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 1)
    bridge = TcpBridge(vehicles[0].port)
    try:
        result = serve(CIRCLE, cfg, log_path=tmp_path / "tcp.mcap", vehicle_urls=[f"tcp:127.0.0.1:{bridge.port}"])
    finally:
        bridge.close()
        for v in vehicles:
            v.stop()
    assert len(result.coverage_per_stage) == 3 and result.upload_failures == 0 and result.uploads >= 3


def test_a_restarted_vehicle_is_lost_once_then_rejoins_where_it_is(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=20, vehicle_timeout_s=1.0)
    vehicles, speedup = start_vehicles(CIRCLE, cfg, 2)
    said = []
    state = {}
    daemon = None

    def on_status(text, stage):
        if stage == 2 and "killed" not in state:
            victim = vehicles[1]
            state["killed"] = victim.port
            victim.process.kill()
            victim.process.wait(5)
        if stage >= 2 and "restarted" not in state and daemon.scheduler.vehicles[1].alive is False:
            lat, lon = CIRCLE.georef.cell_to_latlon(50, 50)
            vehicles.append(
                spawn_vehicle(
                    sysid=2,
                    port=state["killed"],
                    lat_deg=lat,
                    lon_deg=lon,
                    heading_deg=0.0,
                    speedup=speedup,
                    extra_args=HAND_STARTED_ARGS,
                )
            )
            state["restarted"] = True

    daemon = Daemon(
        CIRCLE,
        cfg,
        log_path=tmp_path / "rejoin.mcap",
        vehicle_urls=[v.url for v in vehicles],
        on_status=on_status,
        on_message=said.append,
    )
    try:
        # the swarm's stages wait for nobody while vehicle 2 is away: watch for its loss from the loop
        import planner.serve.daemon as d

        real = d.Daemon._check_liveness

        def check(self, now):
            real(self, now)
            on_status("", len(self.scheduler.stages))

        d.Daemon._check_liveness = check
        try:
            result = daemon.run()
        finally:
            d.Daemon._check_liveness = real
    finally:
        for v in vehicles:
            v.stop()
    assert state.get("restarted")
    assert result.vehicles_lost == 1 and result.vehicles_rejoined == 1
    assert len(result.coverage_per_stage) == 20
    lost = [s for s in said if "lost:" in s and "rejoined" not in s]
    assert len(lost) == 1 and "no heartbeat for" in lost[0]
    messages = read_log(tmp_path / "rejoin.mcap")
    assert sum(m.topic == "/planner/vehicle_lost" for m in messages) == 1
    assert sum(m.topic == "/planner/vehicle_rejoined" for m in messages) == 1
    # re-planned from where it came back (cell 50, 50 heading north), not from its old mission
    replans = [
        m.data for m in messages if m.topic == "/planner/plan" and m.data["sysid"] == 2 and not m.data["on_plan"]
    ]
    assert any(abs(p["start_cell"][0] - 50) <= 2 and abs(p["start_cell"][1] - 49) <= 2 for p in replans)


def test_mavsdk_ground_station_watches_through_out_and_downloads_the_planned_mission(tmp_path):
    """A ground station we did not write (MAVSDK 4.1) on serve's --out: it discovers the vehicles
    and downloads, through serve, the mission the planner uploaded."""
    import pytest

    pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw.mission_raw import MissionRaw

    cfg = PlannerConfig(n_uavs=2, stages=12)
    daemon = Daemon(CIRCLE, cfg, log_path=tmp_path / "mavsdk.mcap", out_urls=["udpin:127.0.0.1:0"])
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("r", daemon.run()))
    thread.start()
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    downloaded = None
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not daemon.gcs:
            time.sleep(0.01)
        port = daemon.gcs[0].local_address[1]
        assert int(gcs.add_any_connection(f"udpout://127.0.0.1:{port}")) == 0
        system = gcs.first_autopilot(10.0)
        assert system is not None, "MAVSDK saw no vehicle through serve's --out"
        while thread.is_alive() and downloaded is None:
            try:
                items = MissionRaw(system).download_mission()
            except Exception:  # a download can lose to the planner's own upload: try again
                time.sleep(0.1)
                continue
            if len(items) > 1:
                downloaded = (system, items)
    finally:
        thread.join(120)
        gcs.destroy()
    r = result["r"]
    assert len(r.coverage_per_stage) == 12 and r.upload_failures == 0
    assert downloaded is not None
    _, items = downloaded
    # what MAVSDK read is one of the missions serve uploaded (to the vehicle it discovered first)
    messages = read_log(tmp_path / "mavsdk.mcap")
    sysids = {int(m.topic.split("/")[2]) for m in messages if m.topic.endswith("/MISSION_ACK")} - {255}
    georef = CIRCLE.georef
    got = [georef.latlon_to_cell(i.x / 1e7, i.y / 1e7) for i in items]
    plans = [
        [tuple(c) for c in m.data["cells"]]
        for m in messages
        if m.topic == "/planner/plan" and m.data["sysid"] in sysids
    ]
    assert any(got == cells + [cells[-1]] for cells in plans)
    assert items[-1].command == 17  # the loiter that ends it


def test_resume_after_the_planner_was_killed(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=40)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 2)
    log_a = tmp_path / "crashed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "planner.cli", "serve", "--map", str(MAPS / "circle.yaml"), "--stages", "40"]
        + ["--log", str(log_a), "-q"]
        + [a for v in vehicles for a in ("--vehicle", v.url)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log_a.exists() or log_a.stat().st_size < 150_000):
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)  # a crash: no summary, the open chunk lost
        proc.wait(10)
        crashed = [m.data for m in read_log(log_a) if m.topic == "/planner/stage"]
        assert crashed and not any(m.topic == "/planner/summary" for m in read_log(log_a))
        more = PlannerConfig(n_uavs=2, stages=len(crashed) + 3)
        result = serve(
            CIRCLE, more, log_path=tmp_path / "resumed.mcap", vehicle_urls=[v.url for v in vehicles], resume_log=log_a
        )
    finally:
        if proc.poll() is None:
            proc.kill()
        for v in vehicles:
            v.stop()
    assert len(result.coverage_per_stage) == len(crashed) + 3
    assert result.coverage_per_stage[: len(crashed)] == [d["coverage"] for d in crashed]
    assert result.coverage > crashed[-1]["coverage"] and result.upload_failures == 0
    # replay of the resumed log counts the crashed run's stages, rebuilt from the crashed log
    from tests.e2e.test_replay_agrees import assert_replay_agrees

    assert_replay_agrees(result, tmp_path / "resumed.mcap")


def test_an_own_vehicle_that_answers_with_another_uid_is_refused():
    """serve checks that whoever answers on its vehicle's port is the sim_vehicle it started (the uid
    it gave it, read back from AUTOPILOT_VERSION): another program on that port ends serve."""
    import pytest

    from planner.errors import PlannerError
    from planner.serve.fleet import Fleet, FleetVehicle

    vehicle = spawn_vehicle(sysid=1, uid=4242, extra_args=["--wait-for-gcs"])
    try:
        for expected_uid, refused in ((4242, False), (4243, True)):
            fleet = Fleet(lambda url, name: Link(url), expected=1, warn=print)
            v = FleetVehicle(
                0, "vehicle1", Link(vehicle.url), sysid=1, expected_sysid=1, uid=expected_uid, process=vehicle
            )
            fleet.vehicles.append(v)
            try:
                deadline = time.monotonic() + 10
                version = None
                while version is None and time.monotonic() < deadline:
                    fleet.request_identity(time.monotonic())
                    version = v.link.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION", 0.5)
                assert version is not None and version.uid == 4242
                if refused:
                    with pytest.raises(PlannerError, match="has uid 4242, not the 4243 serve started it with"):
                        fleet.confirm_identity(v, version)
                    assert not v.uid_confirmed
                else:
                    fleet.confirm_identity(v, version)
                    assert v.uid_confirmed
            finally:
                v.link.close()
    finally:
        vehicle.stop()


def test_protocol_timeouts_are_the_specs_wall_time_for_others_and_scaled_only_for_own_vehicles(tmp_path):
    """Vehicles serve did not start run their protocol timers on their own (wall) clock: the spec's
    1500 ms, whatever the speed-up; its own sim_vehicles run them at the speed-up."""
    from planner.serve.fleet import FleetVehicle

    for speedup, config_timeout in ((160.0, None), (1.0, None), (160.0, 0.6)):
        cfg = PlannerConfig(n_uavs=2, speedup=speedup, upload_item_timeout_s=config_timeout)
        log = tmp_path / f"t-{speedup:g}-{config_timeout}.mcap"  # one log per run: a log is never reused
        daemon = Daemon(CIRCLE, cfg, log_path=log)
        try:
            links = [Link("udpout:127.0.0.1:9"), Link("udpout:127.0.0.1:9")]
            own, other = (
                FleetVehicle(0, "vehicle1", links[0], sysid=1, process=object()),
                FleetVehicle(1, "link2", links[1], sysid=2),
            )
            daemon.fleet.vehicles[:] = [own, other]
            daemon._make_scheduler(0.0)
            own_s, other_s = (up.client.item_timeout_s for up in daemon.uplinks)
            if config_timeout is not None:
                assert own_s == other_s == config_timeout
            else:
                assert other_s == 1.5
                cell_wall_s = CIRCLE.georef.cell_size_m / cfg.airspeed_m_s / speedup
                assert own_s == min(1.5, max(0.05, 0.5 * cell_wall_s))
                assert (own_s < 1.5) == (speedup > 1.0 and 0.5 * cell_wall_s < 1.5)
        finally:
            for link in links:
                link.close()
            daemon.recorder.close()
