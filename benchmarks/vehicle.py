"""Benchmark: `python -m benchmarks.vehicle` prints the figures that go into BENCHMARKS.md.

1. Kinematics: a vehicle process flies a 7-cell grid mission (800 m cells, 45 deg turns); its
   GLOBAL_POSITION_INT / ATTITUDE stream is compared with a direct Eq. 4 integration started from
   the first reported state (error printed); speed from the stream, and turn rate between
   samples, against their limits.
2. Mission upload of a 7-item mission on loopback with MissionClient: median and p99 latency.
3. CPU cost (from /proc/PID/stat) of one vehicle at 1x, and the highest speed-up that N = 4 and
   N = 16 vehicles sustain: pinned to one core, and free on every core. A run sustains a speed-up
   when, over the measuring window, each vehicle's simulated clock (time_boot_ms of its position
   stream) advances at >= 99 % of speedup x wall time and never drifts more than 0.1 s of wall
   time behind (a vehicle batches steps into wakes of >= 10 ms wall, so at 200x its clock
   legitimately jumps by 2 s simulated). Each vehicle streams to the benchmark, which reads the frames without decoding
   all of them (a 4-byte read of time_boot_ms) so the measurer costs little.
4. `--flood` (only this part): a vehicle at 20x under a flood of N datagrams/s from another
   socket (a separate process: half valid frames from sysid 255 — HEARTBEAT, MISSION_COUNT,
   MISSION_REQUEST_LIST — half junk), against the same window without it: the vehicle's CPU
   (/proc/PID/stat), the owner's position rate, the simulated clock's rate, the owner's upload
   latency, and the vehicle's max lag (its exit summary).
"""

from __future__ import annotations

import argparse
import math
import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

from decsmu_base.georef import Georef
from mission_io.client import MissionClient
from mission_io.link import Link, mavlink2
from mission_io.missions import path_to_items
from sim_vehicle.dynamics import compass_deg_to_theta
from sim_vehicle.guidance import default_acceptance_radius_m, distance_m, turn_rate_command
from sim_vehicle.launch import VehicleProcess, spawn_vehicle

__all__ = ["main"]

START_LAT, START_LON = 21.5, -158.0
AIRSPEED_M_S = 25.0
MAX_TURN_RATE_DEG_S = 10.0
SIM_RATE_HZ = 50.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# -- 1. kinematics ----------------------------------------------------------------------------


def kinematics() -> None:
    home = Georef(START_LAT, START_LON, 1.0)
    corner_lat, corner_lon = home.xy_m_to_latlon(600.0, 400.0)
    georef = Georef(corner_lat, corner_lon, 800.0, 120.0)
    items = path_to_items([(0, 0), (1, 1), (2, 2), (3, 2), (4, 2), (5, 1), (6, 0)], georef)
    vehicle = spawn_vehicle(
        sysid=1,
        lat_deg=START_LAT,
        lon_deg=START_LON,
        heading_deg=135.0,
        speedup=50.0,
        # the reference integration below flies at MAX_TURN_RATE_DEG_S: the vehicle must too
        extra_args=[
            "--position-rate-hz",
            "10",
            "--attitude-rate-hz",
            "10",
            "--max-turn-rate-deg-s",
            repr(MAX_TURN_RATE_DEG_S),
        ],
    )
    samples: dict[int, list[float]] = {}
    try:
        with Link(vehicle.url) as link:
            if link.wait_heartbeat(1, 10.0) is None:
                raise SystemExit("bench: the vehicle did not answer")
            MissionClient(link, 1).upload(items, verify=False)
            reached = 0
            end = time.monotonic() + 30.0
            while reached < len(items) and time.monotonic() < end:
                for msg in link.recv(0.2):
                    kind = msg.get_type()
                    if kind == "GLOBAL_POSITION_INT":
                        samples.setdefault(msg.time_boot_ms, [math.nan] * 5)[0:3] = [
                            msg.lat / 1e7,
                            msg.lon / 1e7,
                            math.hypot(msg.vx, msg.vy) / 100,
                        ]
                    elif kind == "ATTITUDE":
                        samples.setdefault(msg.time_boot_ms, [math.nan] * 5)[3:5] = [msg.yaw, msg.yawspeed]
                    elif kind == "MISSION_ITEM_REACHED":
                        reached = msg.seq + 1
    finally:
        vehicle.stop()
    times = sorted(t for t, s in samples.items() if not any(math.isnan(v) for v in s))
    # Samples are recorded only once the upload has completed, so the reference starts on item 0.
    t0 = times[0]
    lat, lon, _, yaw, _ = samples[t0]
    x, y = home.latlon_to_xy_m(lat, lon)
    x, y, theta = x, -y, compass_deg_to_theta(math.degrees(yaw))
    targets = []
    for item in items:
        e, s = home.latlon_to_xy_m(item.lat_deg, item.lon_deg)
        targets.append((e, -s))
    dt = 1.0 / SIM_RATE_HZ
    w_max = math.radians(MAX_TURN_RATE_DEG_S)
    accept = default_acceptance_radius_m(AIRSPEED_M_S, MAX_TURN_RATE_DEG_S)
    seq, step_ms, errors = 0, t0, []
    for t in times[1:]:
        while step_ms < t:
            rate = turn_rate_command(x, y, theta, *targets[seq], w_max) if seq < len(targets) else 0.0
            # Eq. 4, written out here rather than calling sim_vehicle.dynamics
            x, y = x + dt * AIRSPEED_M_S * math.cos(theta), y + dt * AIRSPEED_M_S * math.sin(theta)
            theta += dt * max(-w_max, min(w_max, rate))
            step_ms += round(dt * 1000)
            if seq < len(targets) and distance_m(x, y, *targets[seq]) <= accept:
                seq += 1
        e, s = home.latlon_to_xy_m(samples[t][0], samples[t][1])
        errors.append(math.hypot(e - x, -s - y))
    speeds = [samples[t][2] for t in times]
    yaws = [samples[t][3] for t in times]
    rates = [
        abs(math.remainder(b - a, 2 * math.pi)) / ((tb - ta) / 1000)
        for a, b, ta, tb in zip(yaws, yaws[1:], times, times[1:])
    ]
    track = []
    for ta, tb in zip(times, times[1:]):
        ea, sa = home.latlon_to_xy_m(*samples[ta][:2])
        eb, sb = home.latlon_to_xy_m(*samples[tb][:2])
        track.append(math.hypot(eb - ea, sb - sa) / ((tb - ta) / 1000))
    print(
        f"kinematics: {len(times)} samples over {(times[-1] - t0) / 1000:.0f} s simulated, "
        f"{len(items)} waypoints reached: {seq == len(items)}"
    )
    print(
        f"  position error vs direct Eq. 4 integration: max {max(errors):.3f} m, mean {statistics.fmean(errors):.3f} m"
    )
    print(
        f"  speed (GLOBAL_POSITION_INT vx, vy): min {min(speeds):.2f} max {max(speeds):.2f} m/s "
        f"(airspeed {AIRSPEED_M_S:g}); along-track between samples: min {min(track):.2f} max {max(track):.2f} m/s"
    )
    print(f"  turn rate between samples: max {math.degrees(max(rates)):.3f} deg/s (limit {MAX_TURN_RATE_DEG_S:g})")


# -- 2. upload latency ------------------------------------------------------------------------


def upload_latency(runs: int) -> None:
    georef = Georef(START_LAT, START_LON, 800.0, 120.0)
    items = path_to_items([(0, 0), (1, 1), (2, 2), (3, 2), (4, 2), (5, 1), (6, 0)], georef)
    vehicle = spawn_vehicle(sysid=1, lat_deg=START_LAT, lon_deg=START_LON, speedup=1.0)
    try:
        with Link(vehicle.url) as link:
            link.wait_heartbeat(1, 10.0)
            client = MissionClient(link, 1)
            for label, verify in (("upload", False), ("upload + verify (download back)", True)):
                latencies = []
                for _ in range(runs):
                    started = time.perf_counter()
                    client.upload(items, verify=verify)
                    latencies.append((time.perf_counter() - started) * 1000)
                latencies.sort()
                p99 = latencies[min(len(latencies) - 1, math.ceil(0.99 * len(latencies)) - 1)]
                print(
                    f"mission {label}, 7 items, loopback, {runs} runs: median {statistics.median(latencies):.2f} ms, "
                    f"p99 {p99:.2f} ms, max {latencies[-1]:.2f} ms"
                )
    finally:
        vehicle.stop()


# -- 4. flood ------------------------------------------------------------------------------------

_FLOODER = """
import random, socket, sys, time
from pymavlink.dialects.v20 import common as M
port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
codec = M.MAVLink(None, 255, 190)
frames = [bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(codec)),
          bytes(M.MAVLink_mission_count_message(1, 1, 9, 0).pack(codec)),
          bytes(M.MAVLink_mission_request_list_message(1, 1, 0).pack(codec))]
rng = random.Random(3)
frames += [bytes(rng.getrandbits(8) for _ in range(rng.randint(20, 120))) for _ in range(3)]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setblocking(False)
print("flooding", flush=True)
t0 = time.monotonic()
sent = 0
while (now := time.monotonic()) < t0 + seconds:
    due = int((now - t0) * rate)
    while sent < due:
        try:
            sock.sendto(frames[sent % len(frames)], ("127.0.0.1", port))
        except OSError:
            pass
        sent += 1
    time.sleep(0.0005)
print(sent, flush=True)
"""


@dataclass
class FloodWindow:
    cpu_pct: float
    positions_per_s: float
    clock_ratio: float  # simulated s / (speedup x wall s)
    upload_ms: list[float]
    sent_per_s: float


def _flood_window(
    vehicle: VehicleProcess, link: Link, seen: list[int], rate: float, window_s: float, speedup: float
) -> FloodWindow:
    flooder = None
    if rate > 0:
        flooder = subprocess.Popen(
            [sys.executable, "-c", _FLOODER, str(vehicle.port), repr(rate), repr(window_s + 1.0)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert flooder.stdout is not None
        if flooder.stdout.readline().strip() != "flooding":
            raise SystemExit("bench: the flooder did not start")
        time.sleep(0.5)  # the vehicle's socket buffer fills
    link.poll()
    georef = Georef(START_LAT, START_LON, 800.0, 120.0)
    items = path_to_items([(0, 0), (1, 1), (2, 2), (3, 2), (4, 2), (5, 1), (6, 0)], georef)
    client = MissionClient(link, 1, item_timeout_s=0.3, retries=5)
    cpu0, wall0 = _cpu_s(vehicle.pid), time.monotonic()
    seen.clear()  # time_boot_ms of every position the owner's link receives (uploads' reads too)
    uploads: list[float] = []
    next_beat, next_upload = 0.0, wall0 + 0.25
    while (now := time.monotonic()) < wall0 + window_s:
        if now >= next_beat:
            link.send_heartbeat()
            next_beat = now + 1.0
        if now >= next_upload:
            t = time.perf_counter()
            client.upload(items, verify=False)
            uploads.append((time.perf_counter() - t) * 1000)
            next_upload = time.monotonic() + 0.5
            continue
        link.recv(0.05)
    wall = time.monotonic() - wall0
    cpu = _cpu_s(vehicle.pid) - cpu0
    positions = list(seen)
    sent_per_s = 0.0
    if flooder is not None:
        out, _ = flooder.communicate(timeout=window_s + 10)
        sent_per_s = int(out.split()[-1]) / (window_s + 1.0)
    sim_s = (positions[-1] - positions[0]) / 1000.0 if positions else 0.0
    return FloodWindow(100.0 * cpu / wall, len(positions) / wall, sim_s / (speedup * wall), uploads, sent_per_s)


def flood(rates: Sequence[float], window_s: float, speedup: float = 20.0) -> None:
    vehicle = spawn_vehicle(sysid=1, lat_deg=START_LAT, lon_deg=START_LON, speedup=speedup)
    try:
        seen: list[int] = []

        def on_receive(msg: mavlink2.MAVLink_message, _raw: bytes) -> None:
            if msg.get_type() == "GLOBAL_POSITION_INT":
                seen.append(msg.time_boot_ms)

        with Link(vehicle.url, on_receive=on_receive) as link:
            if link.wait_heartbeat(1, 10.0) is None:
                raise SystemExit("bench: the vehicle did not answer")
            print(
                f"flood: one vehicle at {speedup:g}x (5 positions/s simulated = {5 * speedup:g}/s wall to the owner), "
                f"{window_s:g} s windows; the owner uploads a 7-item mission every 0.5 s"
            )
            for rate in [0.0, *rates]:
                w = _flood_window(vehicle, link, seen, rate, window_s, speedup)
                ups = sorted(w.upload_ms)
                print(
                    f"  flood {rate:>7.0f}/s asked ({w.sent_per_s:>7.0f}/s sent): vehicle CPU {w.cpu_pct:5.1f} %, "
                    f"owner positions {w.positions_per_s:5.1f}/s, clock {w.clock_ratio:.3f} x speed-up, "
                    f"uploads {len(ups)}: median {statistics.median(ups):.1f} ms max {ups[-1]:.1f} ms"
                )
                time.sleep(1.0)
    finally:
        summary = vehicle.stop()
    print("  " + (summary.strip().splitlines() or [""])[-1])


# -- 3. CPU cost and sustainable speed-up -------------------------------------------------------


@dataclass
class FleetResult:
    cpu_per_vehicle_pct: float
    worst_rate_ratio: float
    worst_drift_wall_s: float

    @property
    def sustained(self) -> bool:
        return self.worst_rate_ratio >= 0.99 and self.worst_drift_wall_s <= 0.1


_GPI_ID = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


def run_fleet(n: int, speedup: float, *, pin_core: int | None, warmup_s: float, window_s: float) -> FleetResult:
    fleet: list[VehicleProcess] = []
    socks: list[socket.socket] = []
    codec = mavlink2.MAVLink(None, 255, 190)
    hello = bytes(
        mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(
            codec
        )
    )
    try:
        for i in range(n):
            vehicle = spawn_vehicle(
                sysid=i + 1,
                lat_deg=START_LAT,
                lon_deg=START_LON + 0.01 * i,
                heading_deg=90.0,
                speedup=speedup,
            )
            if pin_core is not None:
                os.sched_setaffinity(vehicle.pid, {pin_core})
            fleet.append(vehicle)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            socks.append(sock)
        # (wall, time_boot_ms) per vehicle
        track: list[list[tuple[float, int]]] = [[] for _ in fleet]
        started = time.monotonic()
        next_hello = started
        cpu0: list[float] | None = None
        measure_from = started + warmup_s
        while time.monotonic() < measure_from + window_s:
            now = time.monotonic()
            if now >= next_hello:
                for sock, vehicle in zip(socks, fleet):
                    sock.sendto(hello, ("127.0.0.1", vehicle.port))
                next_hello = now + 1.0
            if cpu0 is None and now >= measure_from:
                cpu0 = [_cpu_s(v.pid) for v in fleet]
                cpu_started = now
            ready, _, _ = select.select(socks, [], [], 0.05)
            now = time.monotonic()
            for sock in ready:
                index = socks.index(sock)
                while True:
                    try:
                        data = sock.recv(2048)
                    except BlockingIOError:
                        break
                    if len(data) >= 14 and data[0] == 0xFD and int.from_bytes(data[7:10], "little") == _GPI_ID:
                        if now >= measure_from:
                            track[index].append((now, struct.unpack_from("<I", data, 10)[0]))
        cpu1 = [_cpu_s(v.pid) for v in fleet]
        elapsed = time.monotonic() - cpu_started
    finally:
        for vehicle in fleet:
            vehicle.stop()
        for sock in socks:
            sock.close()
    ratios, drifts = [], []
    for samples in track:
        if len(samples) < 2:
            ratios.append(0.0)
            drifts.append(math.inf)
            continue
        (w0, b0), (w1, b1) = samples[0], samples[-1]
        ratios.append((b1 - b0) / 1000 / (speedup * (w1 - w0)))
        lags = [speedup * (w - w0) - (b - b0) / 1000 for w, b in samples]
        drifts.append(max(lags) / speedup)
    cpu = statistics.fmean((c1 - c0) / elapsed * 100 for c0, c1 in zip(cpu0 or cpu1, cpu1))
    return FleetResult(cpu, min(ratios), max(drifts))


def scaling(speedups: Sequence[float], warmup_s: float, window_s: float) -> None:
    one = run_fleet(1, 1.0, pin_core=None, warmup_s=warmup_s, window_s=window_s * 2)
    print(
        f"cpu: one vehicle at 1x (50 Hz steps, 5 Hz position + 5 Hz attitude, 1 Hz heartbeat): "
        f"{one.cpu_per_vehicle_pct:.2f} % of one core"
    )
    cores = len(os.sched_getaffinity(0))
    for pin, label in ((0, "pinned to one core"), (None, f"free on {cores} cores")):
        for n in (4, 16):
            best = None
            for speedup in speedups:
                result = run_fleet(n, speedup, pin_core=pin, warmup_s=warmup_s, window_s=window_s)
                mark = "ok" if result.sustained else "FALLS BEHIND"
                print(
                    f"  {n:2d} vehicles {label}, {speedup:g}x: {result.cpu_per_vehicle_pct:.1f} % core per vehicle, "
                    f"clock rate {result.worst_rate_ratio * 100:.1f} % of target, worst drift {result.worst_drift_wall_s * 1000:.0f} ms wall: {mark}"
                )
                if not result.sustained:
                    break
                best = speedup
            print(
                f"max sustained speed-up, {n} vehicles {label}: {best:g}x"
                if best
                else f"max sustained speed-up, {n} vehicles {label}: below {speedups[0]:g}x"
            )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vehicle", description=__doc__.splitlines()[0])
    parser.add_argument("--uploads", type=int, default=200, help="uploads to time (default %(default)s)")
    parser.add_argument(
        "--speedups",
        type=float,
        nargs="+",
        default=[10, 20, 50, 100, 200, 500, 1000],
        help="speed-ups to try, ascending (default %(default)s)",
    )
    parser.add_argument(
        "--window-s", type=float, default=5.0, help="measuring window per run, wall s (default %(default)s)"
    )
    parser.add_argument("--skip", choices=["kinematics", "upload", "scaling"], nargs="*", default=[])
    parser.add_argument("--flood", action="store_true", help="only the flood benchmark (part 4)")
    parser.add_argument(
        "--flood-rates",
        type=float,
        nargs="+",
        default=[5000, 20000],
        help="datagrams/s to flood with, after a window without (default %(default)s)",
    )
    args = parser.parse_args(argv)
    print(
        f"sim_vehicle benchmark: python {sys.version.split()[0]}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    if args.flood:
        flood(args.flood_rates, args.window_s)
        return 0
    if "kinematics" not in args.skip:
        kinematics()
    if "upload" not in args.skip:
        upload_latency(args.uploads)
    if "scaling" not in args.skip:
        scaling(args.speedups, warmup_s=2.0, window_s=args.window_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
