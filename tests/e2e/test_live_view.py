"""`planner serve --foxglove`: a Foxglove WebSocket client watches a mission fly, on real sockets on
127.0.0.1 with OS-assigned ports; what it sees is what the log holds."""

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mission_io.logs import iter_log
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.serve.daemon import Daemon

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("websockets.sync.client")
ConnectionClosed = pytest.importorskip("websockets.exceptions").ConnectionClosed

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
# foxglove-sdk speaks foxglove.sdk.v1, the renamed foxglove.websocket.v1 (the same protocol)
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32), log time (u64), payload


def flyable_bounds(cfg):
    """(lat_min, lat_max, lon_min, lon_max) of the flyable area, half a cell beyond."""
    grid = Grid.for_config(CIRCLE.mission, cfg)
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    corners = [
        CIRCLE.georef.cell_to_latlon(c + dc, r + dr)
        for c, r in ((c0, r0), (c1, r1))
        for dc in (-1, 1)
        for dr in (-1, 1)
    ]
    lats, lons = zip(*corners)
    return min(lats), max(lats), min(lons), max(lons)


class Watcher:
    """A Foxglove WebSocket client: subscribes to every channel whose topic `wanted` accepts as it is
    advertised, and keeps each message (decoded JSON) by topic until the server closes."""

    def __init__(self, port, wanted, *, read=True):
        self.port = port
        self.ws = None
        self.connected = threading.Event()
        self.wanted = wanted
        self.read = read
        self.topics = {}  # channel id -> topic
        self.schemas = {}  # topic -> schema name
        self.by_subscription = {}
        self.messages = {}  # topic -> [decoded]
        self.ops = []
        self.closed = threading.Event()
        self.error = None

    def run(self):
        url = f"ws://127.0.0.1:{self.port}"
        try:
            with ws_client.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=5) as self.ws:
                self.connected.set()
                self._read()
        except ConnectionClosed:  # the server stopped at the end of the mission
            pass
        except Exception as exc:
            self.error = exc
        finally:
            self.closed.set()

    def _read(self):
        while True:
            frame = self.ws.recv(timeout=30)
            if isinstance(frame, str):
                self._control(json.loads(frame))
            elif frame[0] == MESSAGE_DATA:
                subscription, _log_time_ns = struct.unpack_from("<IQ", frame, 1)
                topic = self.by_subscription[subscription]
                self.messages.setdefault(topic, []).append(json.loads(frame[13:]))
            if not self.read and self.by_subscription:  # a client that stops reading after it subscribed
                self.closed.wait(30)
                return

    def _control(self, op):
        self.ops.append(op["op"])
        if op["op"] != "advertise":
            return
        subscriptions = []
        for channel in op["channels"]:
            self.topics[channel["id"]] = channel["topic"]
            self.schemas[channel["topic"]] = channel["schemaName"]
            if self.wanted(channel["topic"]):
                subscription = len(self.by_subscription) + 1
                self.by_subscription[subscription] = channel["topic"]
                subscriptions.append({"id": subscription, "channelId": channel["id"]})
        if subscriptions:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))


def test_a_foxglove_client_sees_the_vehicles_fly_what_the_log_records(tmp_path):
    cfg = PlannerConfig(stages=6, n_uavs=2)
    said = []
    log_path = tmp_path / "live.mcap"
    daemon = Daemon(CIRCLE, cfg, log_path=log_path, foxglove_port=0, on_message=said.append)
    port = daemon.live.port
    assert port != 0 and daemon.live.host == "127.0.0.1"
    # bound to this host only
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.2", port), timeout=1).close()

    def wanted(topic):
        return topic.startswith("/vehicle/") or topic in ("/planner/stage", "/planner/status", "/map/area")

    watcher = Watcher(port, wanted)
    stalled = Watcher(port, lambda topic: True, read=False)  # subscribes to everything, then reads nothing
    threads = [threading.Thread(target=w.run, daemon=True) for w in (watcher, stalled)]
    for t in threads:
        t.start()
    assert watcher.connected.wait(10) and stalled.connected.wait(10)
    result_box = []
    serve = threading.Thread(target=lambda: result_box.append(daemon.run()), daemon=True)
    t0 = time.monotonic()
    serve.start()
    deadline = time.monotonic() + 30
    while "/planner/stage" not in watcher.messages and serve.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    # a client that connects mid-mission gets the area and the paths published before it came
    late = Watcher(port, lambda topic: topic in ("/map/area", "/plan/paths"))
    threads.append(threading.Thread(target=late.run, daemon=True))
    threads[-1].start()
    serve.join(60)
    assert not serve.is_alive(), "serve did not finish"
    wall_s = time.monotonic() - t0
    result = result_box[0]
    assert not result.interrupted and len(result.coverage_per_stage) == 6 and result.upload_failures == 0
    assert any(f"ws://127.0.0.1:{port}" in line for line in said)
    watcher.closed.wait(10)
    stalled.closed.set()
    assert watcher.closed.is_set(), "the server did not close the connection at the end of the mission"
    late.closed.wait(10)
    assert watcher.error is None and stalled.error is None and late.error is None
    assert wall_s < 30

    assert watcher.ops[0] == "serverInfo" and "advertise" in watcher.ops
    assert watcher.schemas["/vehicle/1/location"] == "foxglove.LocationFix"
    assert watcher.schemas["/map/area"] == watcher.schemas["/map/searched"] == "foxglove.GeoJSON"
    assert not any(topic.startswith("/mavlink/") for topic in watcher.schemas)  # the frames stay in the log
    lat_min, lat_max, lon_min, lon_max = flyable_bounds(cfg)
    for sysid in (1, 2):
        fixes = watcher.messages[f"/vehicle/{sysid}/location"]
        assert len(fixes) > 10
        for fix in fixes:
            assert lat_min <= fix["latitude"] <= lat_max and lon_min <= fix["longitude"] <= lon_max
            assert fix["frame_id"] == f"vehicle{sysid}"
    coverage = [m["coverage"] for m in watcher.messages["/planner/stage"]]
    assert coverage == result.coverage_per_stage
    status = watcher.messages["/planner/status"]
    assert status[-1]["vehicles_alive"] == 2 and max(s["uploads"] for s in status) >= 10
    assert json.loads(watcher.messages["/map/area"][0]["geojson"])["type"] == "FeatureCollection"

    # what the client saw is what the log holds, message for message (a late subscriber may get one twice)
    logged, logged_paths = {}, []
    for m in iter_log(log_path):
        if wanted(m.topic):
            logged.setdefault(m.topic, []).append(m.data)
        elif m.topic == "/plan/paths":
            logged_paths.append(m.data)
    for topic, seen in watcher.messages.items():
        assert all(message in logged[topic] for message in seen), topic
    assert set(logged) - set(watcher.messages) == set()
    assert late.messages["/map/area"] == logged["/map/area"]
    assert late.messages["/plan/paths"] and all(p in logged_paths for p in late.messages["/plan/paths"])


def test_a_port_in_use_is_one_line_and_exit_2_before_any_vehicle_starts(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(PlannerError, match=f"--foxglove 127.0.0.1:{port}: cannot listen there"):
            Daemon(CIRCLE, PlannerConfig(stages=1, n_uavs=1), log_path=tmp_path / "a.mcap", foxglove_port=port)
        assert not (tmp_path / "a.mcap").exists()
        started = time.monotonic()
        proc = subprocess.run(
            [sys.executable, "-m", "planner.cli", "serve", "--map", str(MAPS / "circle.yaml"), "--uavs", "1"]
            + ["--stages", "1", "--log", str(tmp_path / "b.mcap"), "--foxglove", str(port), "-q"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot listen there" in lines[0] and "in use" in lines[0], proc.stderr
    assert not (tmp_path / "b.mcap").exists() and time.monotonic() - started < 30


def test_the_shipped_layout_is_the_generated_one_and_shows_the_live_topics():
    from planner.serve.live import layout_json

    shipped = json.loads((MAPS.parent / "foxglove" / "decsmu-layout.json").read_text())
    assert shipped == json.loads(layout_json())
    text = json.dumps(shipped)
    for topic in ("/vehicle/1/location", "/map/area", "/map/searched", "/plan/paths", "/planner/stage.coverage"):
        assert topic in text
