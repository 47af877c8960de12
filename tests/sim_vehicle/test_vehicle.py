"""sim_vehicle as a process on real UDP loopback, driven by mission_io's Link and MissionClient."""

import math
import random
import socket
import subprocess
import sys
import time

import pytest
from conftest import START_LAT, START_LON

from mission_io.georef import Georef
from mission_io.link import Link
from mission_io.link import mavlink2 as M
from mission_io.missions import MissionItem, path_to_items
from mission_io.protocol import MissionClient, MissionUploadError, upload_missions
from sim_vehicle.launch import free_udp_port, spawn_vehicle, udp_port_is_free

HOME = Georef(START_LAT, START_LON, 1.0)
V = 25.0


def collect(link, seconds, kinds=None):
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for msg in link.recv(end - time.monotonic()):
            if kinds is None or msg.get_type() in kinds:
                out.append((time.monotonic(), msg))
    return out


def grid_near_start(cells):
    """A georef whose cell (0, 0) lies 1 km east of the start, so missions are short flights."""
    lat, lon = HOME.xy_m_to_latlon(1000.0, 400.0)
    return Georef(lat, lon, 800.0, 120.0), path_to_items(cells, Georef(lat, lon, 800.0, 120.0))


def test_identity_and_wall_clock_heartbeat(vehicles):
    vehicle, link = vehicles(sysid=6, speedup=50.0, extra_args=["--instance", "5"])
    beats = collect(link, 3.2, {"HEARTBEAT"})
    assert 3 <= len(beats) <= 5  # 1 Hz of wall time even at 50x
    msg = beats[0][1]
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (6, 1)
    assert msg.type == M.MAV_TYPE_FIXED_WING
    assert msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_instance_alone_gives_sysid_and_port():
    instance = next(i for i in range(137, 250) if udp_port_is_free(14560 + 10 * i))
    process = subprocess.Popen(
        [sys.executable, "-m", "sim_vehicle", "--instance", str(instance), "--speedup", "5"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        link = Link(f"udpout:127.0.0.1:{14560 + 10 * instance}")
        hb = link.wait_heartbeat(timeout_s=10.0)
        assert hb is not None and hb.get_srcSystem() == instance + 1
        link.close()
    finally:
        process.terminate()
        _, err = process.communicate(timeout=10)
    assert f"127.0.0.1:{14560 + 10 * instance}" in err


def test_position_stream_is_eq4_straight_flight_in_simulated_time(vehicles):
    vehicle, link = vehicles(speedup=20.0, heading_deg=90.0)
    msgs = collect(link, 2.0, {"GLOBAL_POSITION_INT", "ATTITUDE"})
    positions = [(t, m) for t, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    attitudes = [m for t, m in msgs if m.get_type() == "ATTITUDE"]
    assert len(positions) > 100 and len(attitudes) > 100  # 5 Hz simulated at 20x = 100/s
    for _, m in positions:
        t_s = m.time_boot_ms / 1000.0
        east_m, south_m = HOME.latlon_to_xy_m(m.lat / 1e7, m.lon / 1e7)
        assert east_m == pytest.approx(V * t_s, abs=V * 0.001 + 0.05)  # straight east: x = V t
        assert south_m == pytest.approx(0.0, abs=0.05)
        assert (m.hdg, m.vx, m.vy, m.vz, m.alt, m.relative_alt) == (9000, 0, 2500, 0, 120000, 120000)
    (w0, first), (w1, last) = positions[0], positions[-1]
    rate = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / (w1 - w0)
    assert rate == pytest.approx(20.0, rel=0.15)
    assert all(a.yaw == pytest.approx(math.pi / 2, abs=1e-6) and a.roll == 0.0 for a in attitudes)


def test_commands_answer_with_command_ack(vehicles):
    vehicle, link = vehicles(speedup=5.0)

    def command(cmd, p1=0.0, target=1):
        link.send(M.MAVLink_command_long_message(target, 1, cmd, 0, p1, 0, 0, 0, 0, 0, 0))

    command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION, target=77)
    msgs = [m for _, m in collect(link, 1.0, {"COMMAND_ACK", "AUTOPILOT_VERSION", "HOME_POSITION"})]
    acks = [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert acks == [
        (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_UNSUPPORTED),
    ]
    [version] = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"]
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    [home] = [m for m in msgs if m.get_type() == "HOME_POSITION"]
    assert (home.latitude, home.longitude) == (round(START_LAT * 1e7), round(START_LON * 1e7))


def test_set_message_interval_changes_the_position_rate(vehicles):
    vehicle, link = vehicles(speedup=10.0)
    link.send(
        M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6, 0, 0, 0, 0, 0
        )
    )
    ack = link.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 2.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    positions = collect(link, 2.0, {"GLOBAL_POSITION_INT"})
    assert 15 <= len(positions) <= 25  # 1 Hz simulated at 10x


def test_mission_is_flown_in_order_then_straight_on(vehicles):
    vehicle, link = vehicles(speedup=100.0, heading_deg=90.0, extra_args=["--attitude-rate-hz", "0"])
    _, items = grid_near_start([(0, 0), (1, 1), (2, 1), (3, 0)])
    MissionClient(link, 1).upload(items)
    reached, currents, positions = [], [], []
    end = time.monotonic() + 15.0
    while time.monotonic() < end and (len(reached) < 4 or len(positions) < 20):
        for msg in link.recv(0.2):
            if msg.get_type() == "MISSION_ITEM_REACHED":
                reached.append(msg.seq)
            elif msg.get_type() == "MISSION_CURRENT":
                currents.append((msg.seq, msg.total, msg.mission_state))
            elif msg.get_type() == "GLOBAL_POSITION_INT" and len(reached) == 4:
                positions.append(msg)
    assert reached == [0, 1, 2, 3]
    assert currents[-1] == (4, 4, M.MISSION_STATE_COMPLETE)
    assert len({p.hdg for p in positions[5:]}) == 1  # after the last waypoint: straight on


def test_new_mission_replaces_the_old_and_restarts_at_item_zero(vehicles):
    vehicle, link = vehicles(speedup=100.0, extra_args=["--attitude-rate-hz", "0"])
    client = MissionClient(link, 1)
    _, first = grid_near_start([(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)])
    _, second = grid_near_start([(2, 3), (2, 4), (2, 5)])
    client.upload(first)
    assert link.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == 1, 10.0) is not None
    client.upload(second)
    reached = link.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED", 10.0)
    assert reached.seq == 0
    assert all(a.same_as(b) for a, b in zip(client.download(), second))


def test_bad_input_never_stops_the_vehicle_and_the_last_good_mission_stays(vehicles):
    vehicle, link = vehicles(speedup=20.0, extra_args=["--mission-item-timeout-s", "0.2", "--mission-retries", "2"])
    client = MissionClient(link, 1, item_timeout_s=0.3, retries=3)
    _, good = grid_near_start([(30, 30), (31, 30), (32, 30)])
    client.upload(good)
    rng = random.Random(1234)
    raw_sock = link._sock
    frame = bytes(M.MAVLink_mission_count_message(1, 1, 3, 0).pack(M.MAVLink(None, 255, 190)))
    for _ in range(300):
        raw_sock.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), link._peer)
        raw_sock.sendto(frame[: rng.randint(1, len(frame) - 1)], link._peer)  # truncated frames
        raw_sock.sendto(b"\xfd" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40))), link._peer)
    time.sleep(0.5)  # let the vehicle drain the burst: UDP may drop what overflows its buffer
    # Another sysid's traffic is not answered.
    link.send(M.MAVLink_mission_count_message(99, 1, 3, 0))
    link.send(M.MAVLink_mission_clear_all_message(99, 1, 0))
    # Protocol errors carry the right MAV_MISSION_RESULT.
    link.send(M.MAVLink_mission_count_message(1, 1, 65535, 0))
    ack = link.wait_for(lambda m: m.get_type() == "MISSION_ACK", 2.0)
    assert ack.type == M.MAV_MISSION_NO_SPACE
    bad = [MissionItem.waypoint(0, 95.0, 10.0, 100.0)]
    with pytest.raises(MissionUploadError) as info:
        client.upload(bad)
    assert info.value.result == M.MAV_MISSION_INVALID_PARAM5_X
    # An upload abandoned half-way is cancelled by the vehicle.
    link.send(M.MAVLink_mission_count_message(1, 1, 5, 0))
    request = link.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", 2.0)
    assert request.seq == 0
    cancelled = link.wait_for(lambda m: m.get_type() == "MISSION_ACK", 3.0)
    assert cancelled.type == M.MAV_MISSION_OPERATION_CANCELLED
    # A client that disappears mid-upload: a second ground station is denied, then succeeds.
    ghost = Link(vehicle.url, source_system=200)
    ghost.send(M.MAVLink_mission_count_message(1, 1, 4, 0))
    time.sleep(0.1)
    ghost.close()
    with pytest.raises(MissionUploadError) as info:
        client.upload(bad)
    assert info.value.result == M.MAV_MISSION_DENIED
    time.sleep(1.0)
    # Still flying, still counting, still holding the last good mission.
    status = link.wait_for(lambda m: m.get_type() == "SYS_STATUS", 3.0)
    assert status.errors_comm > 100
    p0 = link.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 2.0)
    time.sleep(0.3)
    p1 = link.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 2.0)
    assert p1.time_boot_ms > p0.time_boot_ms and (p1.lat, p1.lon) != (p0.lat, p0.lon)
    assert all(a.same_as(b) for a, b in zip(client.download(), good)) and len(client.download()) == 3
    # MISSION_COUNT 0 clears.
    client.upload([])
    assert client.download() == []
    assert vehicle.alive()
    summary = vehicle.stop()
    assert "bad frames" in summary and "Traceback" not in summary


def test_many_vehicles_each_addressed_by_sysid_on_its_own_endpoint(vehicles):
    fleet = [vehicles(sysid=sysid, speedup=20.0) for sysid in (1, 2, 3)]
    clients = [MissionClient(link, vehicle.sysid) for vehicle, link in fleet]
    missions = {c: grid_near_start([(c.target_system * 5, 0), (c.target_system * 5 + 1, 1)])[1] for c in clients}
    results = upload_missions(missions)
    assert results == {1: None, 2: None, 3: None}
    for client in clients:
        held = client.download()
        assert all(a.same_as(b) for a, b in zip(held, missions[client])) and len(held) == 2
    for vehicle, link in fleet:
        assert {m.get_srcSystem() for _, m in collect(link, 0.3)} == {vehicle.sysid}


def test_out_sends_to_a_listening_ground_station():
    listen_port = free_udp_port()
    station = Link(f"udpin:127.0.0.1:{listen_port}")
    vehicle = spawn_vehicle(
        sysid=9, port=free_udp_port(), speedup=10.0, extra_args=["--out", f"udpout:127.0.0.1:{listen_port}"]
    )
    try:
        hb = station.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
        assert hb is not None and hb.get_srcSystem() == 9
        client = MissionClient(station, 9)
        _, items = grid_near_start([(0, 0), (1, 1)])
        client.upload(items)
        assert len(client.download()) == 2
    finally:
        station.close()
        vehicle.stop()


def test_hooks_see_every_frame_in_and_out(vehicles):
    received, sent = [], []
    vehicle, link = vehicles(
        speedup=10.0,
        link_kwargs=dict(
            on_receive=lambda m, raw: received.append((m, raw)), on_send=lambda m, raw: sent.append((m, raw))
        ),
    )
    _, items = grid_near_start([(0, 0), (1, 1)])
    MissionClient(link, 1).upload(items)
    kinds = {m.get_type() for m, _ in received}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_COUNT"} <= kinds
    assert all(raw[0] == 0xFD and bytes(m.get_msgbuf()) == raw for m, raw in received)  # MAVLink 2 frames
    sent_kinds = [m.get_type() for m, _ in sent]
    assert sent_kinds.count("MISSION_ITEM_INT") == 2 and sent_kinds.count("MISSION_REQUEST_INT") == 2  # + verify
    assert all(raw[0] == 0xFD for _, raw in sent)


def test_set_current_skips_ahead_in_flight(vehicles):
    vehicle, link = vehicles(speedup=50.0, extra_args=["--attitude-rate-hz", "0"])
    client = MissionClient(link, 1)
    _, items = grid_near_start([(0, 0), (1, 0), (2, 0), (3, 0), (4, 0)])
    client.upload(items)
    client.set_current(3)
    reached = link.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED", 15.0)
    assert reached is not None and reached.seq == 3
    link.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 99, 0, 0, 0, 0, 0, 0))
    ack = link.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 2.0)
    assert (ack.command, ack.result) == (M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_RESULT_DENIED)


def test_wait_for_gcs_holds_the_clock_until_first_contact():
    port = free_udp_port()
    with spawn_vehicle(
        sysid=3,
        port=port,
        lat_deg=START_LAT,
        lon_deg=START_LON,
        heading_deg=90.0,
        speedup=100.0,
        extra_args=["--wait-for-gcs", "--position-rate-hz", "2"],
    ) as vehicle:
        time.sleep(1.5)  # at 100x an unheld vehicle would be 3.7 km away by now
        link = Link(vehicle.url)
        link.send_heartbeat()
        first = link.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 5.0)
        assert first is not None
        east_m, south_m = HOME.latlon_to_xy_m(first.lat / 1e7, first.lon / 1e7)
        assert math.hypot(east_m, south_m) < 100.0 and first.time_boot_ms < 5000
        link.close()


def junk(rng: random.Random, size: int) -> bytes:
    """Bytes with no MAVLink start marker, so no frame can be found in them."""
    return bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)]) for _ in range(size))


def test_junk_from_ten_ports_does_not_push_the_ground_station_out(vehicles):
    vehicle, link = vehicles(speedup=20.0)
    rng = random.Random(99)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(10)]
    try:
        for sender in senders:  # each from its own ephemeral port, after the GCS was last heard
            sender.sendto(junk(rng, 60), link._peer)
            sender.setblocking(False)
        time.sleep(0.3)
        link.poll()
        telemetry = collect(link, 1.5, {"HEARTBEAT", "GLOBAL_POSITION_INT"})
        answered = []
        for sender in senders:
            try:
                answered.append(sender.recv(65535))
            except BlockingIOError:
                pass
    finally:
        for sender in senders:
            sender.close()
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for _, m in telemetry) > 30  # 5 Hz at 20x: 150 in 1.5 s
    assert any(m.get_type() == "HEARTBEAT" for _, m in telemetry)
    assert answered == []  # a sender of junk is not a peer
    status = link.wait_for(lambda m: m.get_type() == "SYS_STATUS", 3.0)
    assert status is not None and status.errors_comm >= 10


FLOODER = """
import socket, sys, time
from pymavlink.dialects.v20 import common as M
port, seconds = int(sys.argv[1]), float(sys.argv[2])
# Another ground station's heartbeat: a valid frame that needs no answer.
frame = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(M.MAVLink(None, 200, 1)))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("flooding", flush=True)
end = time.monotonic() + seconds
while time.monotonic() < end:
    for _ in range(200):
        try:
            sock.sendto(frame, ("127.0.0.1", port))
        except OSError:
            pass
"""


def test_a_flood_of_valid_frames_does_not_stop_the_simulation_clock(vehicles):
    vehicle, link = vehicles(speedup=20.0)
    flooder = subprocess.Popen(
        [sys.executable, "-c", FLOODER, str(link._peer[1]), "3.0"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert flooder.stdout.readline().strip() == "flooding"
        time.sleep(0.5)  # the vehicle's receive buffer is full by now
        link.poll()
        wall0 = time.monotonic()
        positions = [m for _, m in collect(link, 1.5, {"GLOBAL_POSITION_INT"})]
        wall_s = time.monotonic() - wall0
    finally:
        flooder.kill()
        flooder.wait(timeout=10)
    assert len(positions) >= 2
    sim_s = (positions[-1].time_boot_ms - positions[0].time_boot_ms) / 1000.0
    assert sim_s > 0.25 * 20.0 * wall_s  # without a bound per wake the clock stands still
    assert vehicle.alive()
