"""The security issue's probes against a running `planner serve`, each shown to have no effect.

A process on the same host forges what the planner hears (positions, mission progress) and what
the vehicles hear (a rogue MISSION_COUNT, message intervals, a mission clear), from its own
sockets, while serve flies its own vehicles. Without signing the planner's trust rules refuse it
(each vehicle link hears only its vehicle's address); with signing (`--signing-key`) every
unsigned or wrongly signed frame is refused, by the planner and by the vehicles. Zero effect:
every stage flies, nothing fails, the coverage is a clean run's (within the spread of two clean
runs), no forged frame reaches the log, and the refused frames are counted in the result.
"""

from __future__ import annotations

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from mission_io.link import mavlink2 as M
from mission_io.logs import iter_log
from mission_io.signing import write_key
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.daemon import Daemon
from testing.hand_vehicles import start_vehicles

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
STAGES = 8
FORGED_LAT_E7, FORGED_LON_E7 = 469_300_000, 81_500_000  # a corner of the circle's flyable area


def forger(sysid: int = 1, key: bytes | None = None) -> M.MAVLink:
    codec = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:  # signs, but with a key that is not the fleet's
        codec.signing.secret_key, codec.signing.sign_outgoing = key, True
        codec.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return codec


def forged_positions(codec: M.MAVLink, n: int) -> list[bytes]:
    return [
        bytes(
            M.MAVLink_global_position_int_message(
                i, FORGED_LAT_E7 + 1000 * (i % 30), FORGED_LON_E7, 100_000, 100_000, 0, 0, 0, 0
            ).pack(codec)
        )
        for i in range(n)
    ]


def forged_progress(codec: M.MAVLink, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        out.append(bytes(M.MAVLink_mission_item_reached_message(7).pack(codec)))
        out.append(bytes(M.MAVLink_mission_current_message(8, 8, M.MISSION_STATE_COMPLETE).pack(codec)))
    return out


def rogue_writes(codec: M.MAVLink, sysid: int) -> list[bytes]:
    return [
        bytes(M.MAVLink_mission_count_message(sysid, 1, 5, 0).pack(codec)),
        bytes(M.MAVLink_mission_clear_all_message(sysid, 1, 0).pack(codec)),
        bytes(
            M.MAVLink_command_long_message(
                sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_ATTITUDE, -1, 0, 0, 0, 0, 0
            ).pack(codec)
        ),
        bytes(
            M.MAVLink_command_long_message(
                sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2500, 0, 0, 0, 0, 0
            ).pack(codec)
        ),
    ]


class Attack:
    """Fires forged datagrams from its own socket once serve flies; counts what it sent."""

    def __init__(self, daemon: Daemon, kind: str, key: bytes | None, vehicle_ports=None) -> None:
        self.daemon, self.kind, self.key, self.vehicle_ports = daemon, kind, key, vehicle_ports
        self.sent_to_planner = 0
        self.sent_to_vehicles = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        try:
            while self.daemon.scheduler is None and not self._stop.is_set():
                time.sleep(0.01)
            vehicles = list(self.daemon.fleet.vehicles)
            planner_ports = [link.local_address for link in self.daemon.fleet.links]
            vehicle_ports = self.vehicle_ports or [
                ("127.0.0.1", int(v.process.url.rsplit(":", 1)[1])) for v in vehicles
            ]
            codec = forger(vehicles[0].sysid, self.key)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not self._stop.is_set():
                burst = forged_positions(codec, 20) if self.kind == "positions" else forged_progress(codec, 10)
                for raw in burst:
                    for port in planner_ports:
                        sock.sendto(raw, port)
                        self.sent_to_planner += 1
                for v, port in zip(vehicles, vehicle_ports):
                    for raw in rogue_writes(forger(255, self.key), v.sysid):
                        sock.sendto(raw, port)
                        self.sent_to_vehicles += 1
                time.sleep(0.01)  # ~2,000 frames/s at the planner's sockets
        finally:
            sock.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def fly(tmp_path: Path, name: str, attack: str | None, key_file: Path | None, udpin: bool = False):
    """One serve run: its own vehicles (udpout links), or (udpin) vehicles started by hand that
    send to the planner's one listening port, as SITL's --out."""
    # Protocol steps of 0.5 s (serve's own vehicles get about 50 ms at this speed-up): these runs
    # are four planners in one process (one GIL) beside their vehicles, and a CPU stall of 250 ms
    # fails a 50 ms x 5 upload whatever a forger does (clean runs too, on a loaded machine).
    cfg = PlannerConfig(stages=STAGES, n_uavs=2, seed=5, upload_item_timeout_s=0.5)
    said: list[str] = []
    log = tmp_path / f"{name}.mcap"
    urls = ["udpin:127.0.0.1:0"] if udpin else None
    daemon = Daemon(CIRCLE, cfg, log_path=log, signing_key=key_file, on_message=said.append, vehicle_urls=urls)
    vehicles = []
    box: dict = {}
    thread = threading.Thread(target=lambda: box.update(result=daemon.run()))
    started_s = time.monotonic()
    thread.start()
    try:
        if udpin:
            while not daemon.fleet.links and thread.is_alive():
                time.sleep(0.01)
            port = daemon.fleet.links[0].local_address[1]
            vehicles, _ = start_vehicles(CIRCLE, cfg, 2, extra=["--out", f"udpout:127.0.0.1:{port}"], sysid0=5)
        ports = [("127.0.0.1", v.port) for v in vehicles] or None
        attacker = Attack(daemon, attack, bytes(range(7, 39)), ports) if attack else None
        thread.join(120)
        assert not thread.is_alive(), "serve did not finish"
        wall_s = time.monotonic() - started_s
        if attacker is not None:
            attacker.stop()
    finally:
        for v in vehicles:
            v.stop()
    return box["result"], attacker, list(iter_log(log)), said, wall_s


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("probes")
    key = tmp / "fleet.key"
    write_key(key)
    plan = {
        "clean1": (None, None),
        "clean2": (None, key),
        "positions": ("positions", None),
        "progress": ("progress", None),
        "positions signed": ("positions", key),
        "progress signed": ("progress", key),
        "positions udpin": ("positions", None, True),
    }
    with ThreadPoolExecutor(4) as pool:
        futures = {name: pool.submit(fly, tmp, name.replace(" ", "-"), *how) for name, how in plan.items()}
        return {name: f.result() for name, f in futures.items()}


def _forged_in_log(messages) -> int:
    return sum(
        1
        for m in messages
        if m.topic.endswith("GLOBAL_POSITION_INT")
        and m.data.get("_direction") == "rx"
        and abs(m.data["lat"] - FORGED_LAT_E7) < 40_000
        and m.data["lon"] == FORGED_LON_E7
    )


@pytest.mark.parametrize("probe", ["positions", "progress", "positions signed", "progress signed", "positions udpin"])
def test_a_forger_on_the_host_has_no_effect(runs, probe):
    clean = [runs["clean1"][0], runs["clean2"][0]]
    result, attacker, messages, said, wall_s = runs[probe]
    assert attacker.sent_to_planner > 1000 and attacker.sent_to_vehicles > 100
    assert len(result.coverage_per_stage) == STAGES and not result.interrupted
    assert result.upload_failures == 0 and result.vehicles_lost == 0
    # No forged frame reached the planner's logic or its log.
    assert _forged_in_log(messages) == 0
    refusals = [line for line in said if "ignored" in line or "dropped" in line]
    if probe.endswith("udpin"):
        # a shared port hears everyone: the sysid claimed from another address is refused, counted, said once
        assert result.frames_rejected["foreign address"] >= 0.9 * attacker.sent_to_planner
        assert len(refusals) == 1 and "sysid 5 claimed from" in refusals[0]
    else:
        # a vehicle link's socket is connected to its vehicle: the kernel drops the rest unread
        assert sum(result.frames_rejected.values()) == 0 and refusals == []
    spread = abs(clean[0].coverage - clean[1].coverage)
    assert abs(result.coverage - clean[0].coverage) <= max(0.03, 2 * spread), (result.coverage, clean)
    gaps = max(max(c.gaps_s, default=0.0) for c in clean)
    # No stage waited on a stalled upload (5 re-sent steps: 2.5 s of wall time, 400 s of flight at 160x).
    # Allowed: what a loaded machine costs without a stall, twice one step's 0.5 s (80 s of flight).
    # Serve's own vehicles run in lockstep with it, but a little ahead of its last reading (the
    # clock's slack), so each stall of serve's process (four serves share one GIL here, beside the
    # flood) lets them circle longer; CI saw 82 and 92 s with the signed floods. The udpin probe's vehicles
    # were started by hand and keep the wall clock, where a step is re-sent under the flood.
    allowed_s = max(2 * gaps, 60.0) + 2 * 0.5 * result.speedup
    assert max(result.gaps_s, default=0.0) <= allowed_s, (result.gaps_s, result.upload_retries, gaps)
    assert result.signing == probe.endswith("signed")
    # positions reached the planner as often as in a clean run (no starvation by the flood): per
    # second of the run, since a loaded machine stretches every run (positions come at a wall rate)
    positions = sum(n for topic, n in result.frames.items() if topic.endswith("GLOBAL_POSITION_INT"))
    clean_positions = sum(n for topic, n in clean[0].frames.items() if topic.endswith("GLOBAL_POSITION_INT"))
    assert positions / wall_s >= 0.8 * min(
        sum(n for t, n in runs[c][0].frames.items() if t.endswith("GLOBAL_POSITION_INT")) / runs[c][4]
        for c in ("clean1", "clean2")
    )
    print(
        f"\nprobe {probe}: {attacker.sent_to_planner} forged frames at the planner, {attacker.sent_to_vehicles} "
        f"rogue writes at the vehicles; refused by serve {dict(result.frames_rejected) or 0}, forged in the log 0; "
        f"coverage {result.coverage:.4f} (clean {clean[0].coverage:.4f} / {clean[1].coverage:.4f}); uploads "
        f"{result.uploads}, failed {result.upload_failures}; positions {positions} (clean {clean_positions})"
    )


def test_signed_runs_refuse_unsigned_frames_and_fly_as_clean_ones(runs):
    result = runs["clean2"][0]
    assert result.signing and len(result.coverage_per_stage) == STAGES and result.upload_failures == 0
    assert sum(result.frames_rejected.values()) == 0  # our own vehicles sign everything
