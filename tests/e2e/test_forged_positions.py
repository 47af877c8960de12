"""A forger at the vehicle's own address (what source-address spoofing on the host gives, signing
off): positions 13.5 km from where the vehicle is, one second of its clock later, are refused by the plausibility gate, counted in
serve's --json, the log's summary and replay, logged as refused, and never searched."""

import select
import socket
import threading
from pathlib import Path

import numpy as np

from mission_io.link import mavlink2, new_codec, parse_datagram
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.daemon import UNSIGNED_WARNING, Daemon
from testing.hand_vehicles import start_vehicles
from tests.e2e.test_replay_agrees import assert_replay_agrees

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
FORGED = 10


class ForgingRelay:
    """Relays serve <-> one vehicle both ways; once `go` is set, sends FORGED positions at `cell`,
    with the vehicle's sysid, one second of its clock after its last report, from the address serve
    hears the vehicle at."""

    def __init__(self, vehicle_port, sysid, cell):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # serve talks to this
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.bind(("127.0.0.1", 0))
        self.up.connect(("127.0.0.1", vehicle_port))
        self.sysid, self.cell = sysid, cell
        self.go = threading.Event()
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        serve_addr, last_boot = None, 0
        reader, codec = new_codec(255, 190), new_codec(self.sysid, 1)
        lat, lon = CIRCLE.georef.cell_to_latlon(*self.cell)
        while not self._stop.is_set():
            ready, _, _ = select.select([self.sock, self.up], [], [], 0.02)
            if self.sock in ready:
                data, serve_addr = self.sock.recvfrom(65536)
                self.up.send(data)
            if self.up in ready:
                data = self.up.recv(65536)
                for msg in parse_datagram(reader, data)[0]:
                    if msg.get_type() == "GLOBAL_POSITION_INT":
                        last_boot = msg.time_boot_ms
                if serve_addr is not None:
                    self.sock.sendto(data, serve_addr)
            if self.go.is_set() and self.sent < FORGED and serve_addr is not None and last_boot:
                forged = mavlink2.MAVLink_global_position_int_message(
                    last_boot + 1000, round(lat * 1e7), round(lon * 1e7), 120_000, 120_000, 0, 0, 0, 0
                )
                self.sock.sendto(bytes(forged.pack(codec)), serve_addr)
                self.sent += 1

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.sock.close()
        self.up.close()


def test_positions_13_km_away_are_refused_counted_and_never_searched(tmp_path):
    cfg = PlannerConfig(n_uavs=1, stages=4)
    start = CIRCLE.default_starts(1)[0]
    # the mission cell farthest from the start, 13.5 km (the vehicle flies ~30 cells, 6 km, in 4 stages)
    rows, cols = np.nonzero(CIRCLE.mission)
    far = np.hypot(cols - start.col, rows - start.row) * CIRCLE.georef.cell_size_m
    k = int(np.argmax(far))
    assert far[k] > 13_000
    cell = (int(cols[k]), int(rows[k]))
    [vehicle], _ = start_vehicles(CIRCLE, cfg, 1)
    relay = ForgingRelay(vehicle.port, vehicle.sysid, cell)
    said = []
    log = tmp_path / "forged.mcap"

    def on_status(text, stage):
        if stage >= 1:
            relay.go.set()

    daemon = Daemon(
        CIRCLE,
        cfg,
        log_path=log,
        vehicle_urls=[f"udpout:127.0.0.1:{relay.port}"],
        on_status=on_status,
        on_message=said.append,
    )
    try:
        result = daemon.run()
    finally:
        relay.close()
        vehicle.stop()
    assert relay.sent == FORGED and len(result.coverage_per_stage) == 4
    assert result.positions_refused == FORGED  # every forged one, and nothing the vehicle really flew
    assert not result.covered[cell[1], cell[0]]  # never searched
    assert said.count(UNSIGNED_WARNING) == 1 and "docs/security.md" in UNSIGNED_WARNING
    refusals = [line for line in said if "position refused" in line]
    assert len(refusals) == 1 and "m/s it can fly" in refusals[0]
    s = assert_replay_agrees(result, log)  # replay leaves them out too, and counts them
    assert s.positions_refused == FORGED
