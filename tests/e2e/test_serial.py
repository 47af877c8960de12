"""`planner serve` and `sim_vehicle` over a 57,600-baud radio: two pseudo-terminals joined by
`testing.pty_bridge` (5,760 bytes/s, both directions sharing it as on a SiK air link), each a real
process on its own end; and the one-line errors of a device that is not there."""

from __future__ import annotations

import base64
import json
import select
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from decsmu_base.headings import heading_to_compass_deg
from mission_io.logs import iter_log
from planner.cli import main as planner_main
from planner.core.maps import load_map
from sim_vehicle.cli import main as sim_vehicle_main
from testing.hand_vehicles import HAND_STARTED_ARGS
from testing.pty_bridge import PtyBridge

MAPS = Path(__file__).resolve().parents[2] / "maps"
BAUD = 57600
RATE = BAUD // 10  # 8N1
# A cell of 200 m takes 0.2 s of wall time at 40x: an upload of ~9 items (~0.13 s over the radio)
# fits in well under a stage (7 cells, 1.4 s). Positions at 0.6 Hz simulated are 24 a wall second
# (~1 KB/s), ATTITUDE is off: the telemetry leaves the radio most of its rate for the missions.
SPEEDUP = 40.0


def _start_vehicle(device: str) -> subprocess.Popen[str]:
    """sim_vehicle --serial DEVICE:57600 at the circle map's first start cell, once it says it listens."""
    circle = load_map(MAPS / "circle.yaml")
    start = circle.default_starts(1)[0]
    lat, lon = circle.georef.cell_to_latlon(start.col, start.row)
    # fmt: off
    command = [
        sys.executable, "-m", "sim_vehicle", "--serial", f"{device}:{BAUD}", "--sysid", "1",
        "--lat", repr(lat), "--lon", repr(lon), "--heading-deg", repr(heading_to_compass_deg(start.heading)),
        "--speedup", repr(SPEEDUP), *HAND_STARTED_ARGS, "--attitude-rate-hz", "0",
        "--wait-for-gcs", "--exit-with-parent", "--duration-s", "120",
    ]
    # fmt: on
    vehicle = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([vehicle.stdout], [], [], 15)
    line = vehicle.stdout.readline().strip() if ready else ""
    if line != f"sim_vehicle: sysid 1 listening on serial {device} at {BAUD} baud":
        vehicle.kill()
        raise AssertionError(f"sim_vehicle did not start: {line!r} {vehicle.communicate(5)[1]!r}")
    return vehicle


def _stop(vehicle: subprocess.Popen[str]) -> str:
    vehicle.terminate()
    try:
        return vehicle.communicate(timeout=10)[1]
    except subprocess.TimeoutExpired:
        vehicle.kill()
        return vehicle.communicate()[1]


def test_serve_flies_three_stages_over_a_57600_baud_radio(tmp_path):
    json_path, log_path = tmp_path / "serial.json", tmp_path / "serial.mcap"
    with PtyBridge(BAUD, half_duplex=True) as bridge:
        vehicle = _start_vehicle(bridge.device_b)
        try:
            t0 = time.monotonic()
            # fmt: off
            serve = subprocess.run(
                [
                    sys.executable, "-m", "planner.cli", "serve", "--map", str(MAPS / "circle.yaml"), "--uavs", "1",
                    "--vehicle", f"serial:{bridge.device_a}:{BAUD}", "--stages", "3", "--speedup", repr(SPEEDUP),
                    "--json", str(json_path), "--log", str(log_path), "-v",
                ],
                capture_output=True, text=True, timeout=150,
            )
            # fmt: on
            wall_s = time.monotonic() - t0
        finally:
            vehicle_stderr = _stop(vehicle)
        forwarded, peak = bridge.bytes_forwarded(), bridge.max_bytes_per_s()
        assert bridge.error is None
    assert serve.returncode == 0, serve.stderr
    # the status line says what the link carries (serve's lines go to stdout, beside its progress)
    assert f"link1: serial {bridge.device_a} at 57600 baud (5,760 bytes/s)" in serve.stdout.splitlines()

    result = json.loads(json_path.read_text())
    assert len(result["coverage_per_stage"]) == 3 and result["uploads"] == 3
    assert result["upload_failures"] == 0 and result["vehicles_lost"] == 0
    assert result["coverage"] > 0.01

    messages = list(iter_log(log_path))
    topics = Counter(m.topic for m in messages)
    assert topics["/mavlink/1/1/GLOBAL_POSITION_INT"] > 20 and topics["/mavlink/1/1/HEARTBEAT"] > 3
    assert topics["/vehicle/1/location"] == topics["/mavlink/1/1/GLOBAL_POSITION_INT"]

    # the radio's rate held, and the missions went through it: an upload takes at least its items'
    # bytes over 5,760 bytes/s
    assert 0 < peak <= RATE and forwarded["a->b"] > 0 and forwarded["b->a"] > 0
    assert sum(forwarded.values()) <= RATE * (wall_s + 1)
    item_bytes: Counter[int] = Counter()
    upload = 0
    for m in messages:
        if m.data.get("_direction") != "tx":
            continue
        if m.topic.endswith("/MISSION_COUNT") and m.data.get("mission_type") == 0:
            upload += 1
        elif m.topic.endswith("/MISSION_ITEM_INT"):
            item_bytes[upload] += len(base64.b64decode(m.data["_raw_base64"]))
    uploads = [n for k, n in item_bytes.items() if k > 0]
    assert uploads and result["upload_latency_median_s"] >= min(uploads) / RATE
    assert " 0 bad frames" in vehicle_stderr, vehicle_stderr
    print(
        f"serial {BAUD} baud, --speedup {SPEEDUP:g}: {result['uploads']} uploads, {result['upload_failures']} failed, "
        f"{result['upload_retries']} retries, upload median {1000 * result['upload_latency_median_s']:.0f} ms "
        f"({min(uploads)}..{max(uploads)} item bytes each); radio {sum(forwarded.values()) / wall_s:.0f} bytes/s "
        f"on average (a->b {forwarded['a->b']}, b->a {forwarded['b->a']} bytes in {wall_s:.1f} s), "
        f"peak {peak} in one second of {RATE}"
    )


def test_a_missing_device_is_one_line_and_exit_2_before_anything_starts(tmp_path, capsys):
    log_path = tmp_path / "never.mcap"
    for url in ("serial:/dev/nonexistent:57600", "/dev/nonexistent,57600"):
        code = planner_main(["serve", "--map", str(MAPS / "circle.yaml"), "--vehicle", url, "--log", str(log_path)])
        out, err = capsys.readouterr()
        assert code == 2 and out == ""
        assert err.strip() == (
            "planner: error: cannot open serial device /dev/nonexistent (serial:/dev/nonexistent:57600): "
            "No such file or directory"
        )
        assert not log_path.exists()  # refused before the log was made


def test_sim_vehicle_serial_errors_are_one_line_and_exit_2(capsys):
    assert sim_vehicle_main(["--serial", "/dev/nonexistent:57600"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.strip() == (
        "sim_vehicle: error: --serial cannot open serial device /dev/nonexistent (serial:/dev/nonexistent:57600): "
        "No such file or directory"
    )
    for args, fragment in (
        (["--serial", "/dev/ttyUSB0"], "--serial endpoint 'serial:/dev/ttyUSB0' is not serial:DEVICE:BAUD"),
        (["--serial", "/dev/ttyUSB0:57600", "--port", "0"], "give either --port (UDP) or --serial"),
        (["--serial", "/dev/ttyUSB0:57600", "--out", "udpout:127.0.0.1:14550"], "--out is a UDP output"),
    ):
        assert sim_vehicle_main(args) == 2
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1 and fragment in err, err
