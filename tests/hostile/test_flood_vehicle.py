"""10,000 hostile datagrams at a running sim_vehicle from a socket that is not its ground station's.

The ground station (a Link + MissionClient on its own socket) uploads a mission, watches the
positions through the flood, then checks: the vehicle is alive and kept its position rate, the
mission is the one it uploaded, a new upload works at once in its normal time, and the vehicle
counts the rejected frames (SYS_STATUS.errors_comm and the summary line on stderr)."""

from __future__ import annotations

import re
import socket
import threading
import time

from mission_io.client import MissionClient
from mission_io.link import Link, mavlink2
from sim_vehicle.launch import spawn_vehicle
from testing.hostile import conversation_frames, hostile_datagrams, reference_parse, sample_mission

SYSID = 1
SPEEDUP = 20.0  # 5 Hz simulated positions -> 100 per wall second
BATCH, PAUSE_S = 40, 0.004  # ~10,000 datagrams/s: the vehicle reads them all, the kernel drops none


def fire(datagrams, address, done: threading.Event) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        for i, d in enumerate(datagrams):
            attacker.sendto(d.data, address)
            if i % BATCH == BATCH - 1:
                time.sleep(PAUSE_S)
    done.set()


def watch(link: Link, seconds: float | None = None, until: threading.Event | None = None) -> list[float]:
    """Arrival times of the vehicle's GLOBAL_POSITION_INT, for `seconds` or until `until` is set."""
    times = []
    end = time.monotonic() + seconds if seconds is not None else None
    while (end is None or time.monotonic() < end) and (until is None or not until.is_set()):
        for msg in link.recv(0.02):
            if msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == SYSID:
                times.append(time.monotonic())
    return times


def latest_errors_comm(link: Link, at_least: int, timeout_s: float = 4.0) -> int:
    """The vehicle's SYS_STATUS.errors_comm, once it has reached `at_least` (or after timeout_s)."""
    value = -1
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = link.wait_for(lambda m: m.get_type() == "SYS_STATUS" and m.get_srcSystem() == SYSID, 1.5)
        if msg is not None:
            value = msg.errors_comm
            if value >= at_least:
                break
    return value


def test_a_flood_from_another_socket_leaves_the_vehicle_flying_its_mission():
    vehicle = spawn_vehicle(sysid=SYSID, lat_deg=21.5, lon_deg=-158.0, heading_deg=90.0, speedup=SPEEDUP)
    captured: list[bytes] = []
    link = Link(
        vehicle.url, on_receive=lambda m, raw: captured.append(raw), on_send=lambda m, raw: captured.append(raw)
    )
    try:
        assert link.wait_heartbeat(SYSID, timeout_s=10.0) is not None
        client = MissionClient(link, SYSID)
        mission = sample_mission()
        t0 = time.monotonic()
        client.upload(mission, verify=False)
        normal_upload_s = time.monotonic() - t0
        assert all(a.same_as(b) for a, b in zip(client.download(), mission))
        # the flood: mutations of the frames this very exchange put on the wire, and of packed ones
        frames = [f for f in captured if f and f[0] in (0xFD, 0xFE)] + conversation_frames()
        datagrams = hostile_datagrams(10_000, seed=1, frames=frames, vehicle_sysid=SYSID)
        valid, rejected, _ = reference_parse(datagrams)
        assert rejected > 6000
        assert latest_errors_comm(link, 0) == 0
        before = watch(link, 1.0)

        done = threading.Event()
        started = time.monotonic()
        thread = threading.Thread(target=fire, args=(datagrams, ("127.0.0.1", vehicle.port), done))
        thread.start()
        during = watch(link, until=done)
        thread.join()
        flood_s = time.monotonic() - started
        after = watch(link, 1.0)

        assert vehicle.alive()
        rate_before, rate_after = len(before) / 1.0, len(after) / 1.0
        rate_during = len(during) / flood_s
        gaps = [b - a for a, b in zip(during, during[1:])]
        assert rate_before > 50
        assert rate_during > 0.5 * rate_before, (rate_before, rate_during)
        assert max(gaps) < 0.5, max(gaps)  # never silent: no hang
        assert rate_after > 0.8 * rate_before, (rate_before, rate_after)

        # the mission is the one the ground station uploaded, and the next upload works at once
        held = client.download()
        assert len(held) == len(mission) and all(a.same_as(b) for a, b in zip(held, mission))
        replacement = sample_mission(21.51, -158.01, n=8)
        t0 = time.monotonic()
        transfer = client.upload(replacement, verify=False)
        upload_s = time.monotonic() - t0
        assert transfer.retries == 0 and upload_s < max(1.0, 5 * normal_upload_s), (upload_s, normal_upload_s)
        held = client.download()
        assert len(held) == 8 and all(a.same_as(b) for a, b in zip(held, replacement))

        # the rejected frames are counted: every one parse_datagram rejects, plus valid frames
        # the vehicle cannot use (NaN seq, ...), never more than the frames it got
        errors = latest_errors_comm(link, rejected)
        assert rejected <= errors <= rejected + len(valid), (errors, rejected, len(valid))
        assert link.bad_frames == 0  # nothing of it reached the ground station
    finally:
        link.close()
        summary = vehicle.stop()
    match = re.search(r"(\d+) bad frames", summary)
    assert match is not None, summary
    assert int(match.group(1)) >= errors
    print(
        f"\nvehicle flood: {len(datagrams)} datagrams in {flood_s:.2f} s, {rejected} frames rejected by "
        f"parse_datagram, errors_comm {errors}, summary {match.group(0)!r}; positions/s before "
        f"{rate_before:.0f}, during {rate_during:.0f}, after {rate_after:.0f}; upload {normal_upload_s * 1000:.0f} ms "
        f"before, {upload_s * 1000:.0f} ms right after"
    )


def test_a_huge_position_interval_from_a_stranger_does_not_silence_the_vehicle():
    """SET_MESSAGE_INTERVAL(GLOBAL_POSITION_INT, 1e30 us) from another ground station must not silence
    the vehicle's positions (switching them off, -1, is DENIED: a vehicle nobody sees is lost)."""
    vehicle = spawn_vehicle(sysid=SYSID, lat_deg=21.5, lon_deg=-158.0, speedup=SPEEDUP)
    link = Link(vehicle.url)
    try:
        assert link.wait_heartbeat(SYSID, timeout_s=10.0) is not None
        before = len(watch(link, 0.5))
        stranger = Link(f"udpout:127.0.0.1:{vehicle.port}", source_system=77)
        try:
            stranger.send(
                mavlink2.MAVLink_command_long_message(
                    SYSID, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 1e30, 0, 0, 0, 0, 0
                )
            )
            assert stranger.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 2.0) is not None
        finally:
            stranger.close()
        watch(link, 0.2)
        after = len(watch(link, 0.5))
        assert before > 30 and after >= 0.5 * before, (before, after)
    finally:
        link.close()
        vehicle.stop()
