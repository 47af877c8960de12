"""sim_vehicle as a process on real UDP loopback, driven by mission_io's Link and MissionClient."""

import math
import random
import socket
import subprocess
import sys
import time
from collections import Counter

import pytest
from conftest import START_LAT, START_LON

from decsmu_base.georef import Georef
from mission_io.client import MissionClient, upload_missions
from mission_io.link import Link
from mission_io.link import mavlink2 as M
from mission_io.missions import MissionItem, path_to_items
from mission_io.protocol import MissionUploadError
from sim_vehicle.launch import VehicleProcess, VehicleStartError, spawn_vehicle, udp_port_is_free

HOME = Georef(START_LAT, START_LON, 1.0)
V = 25.0
W = math.radians(10.0)
R_MIN = V / W  # 143 m: the tightest circle at the default airspeed and turn rate
LOITER_R = 1.5 * R_MIN  # the default loiter radius (= the default acceptance radius, 215 m)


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
    # A SITL-style fixed port may be taken by another job between the check and the bind: the
    # vehicle then exits with code 2 before its "listening" line, and the next instance is tried.
    for instance in (i for i in range(137, 250) if udp_port_is_free(14560 + 10 * i)):
        process = subprocess.Popen(
            [sys.executable, "-m", "sim_vehicle", "--instance", str(instance), "--speedup", "5"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        vehicle = VehicleProcess(process, instance + 1, 0)
        try:
            vehicle.wait_ready()
        except VehicleStartError as exc:
            assert exc.exit_code == 2 and "cannot bind" in exc.stderr
            continue
        break
    try:
        assert vehicle.port == 14560 + 10 * instance
        link = Link(f"udpout:127.0.0.1:{14560 + 10 * instance}")
        hb = link.wait_heartbeat(timeout_s=10.0)
        assert hb is not None and hb.get_srcSystem() == instance + 1
        link.close()
    finally:
        err = vehicle.stop()
    assert f"127.0.0.1:{14560 + 10 * instance}" in err


def test_port_zero_is_reported_once_bound_and_uid_identifies_the_vehicle():
    with spawn_vehicle(sysid=7, speedup=5.0, uid=2**64 - 2) as vehicle:
        assert vehicle.ready and vehicle.port != 0 and vehicle.exit_code is None
        assert not udp_port_is_free(vehicle.port)  # it is bound, by the vehicle
        link = Link(vehicle.url)
        try:
            link.send(
                M.MAVLink_command_long_message(
                    7, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
                )
            )
            version = link.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION", 5.0)
            assert version is not None and version.get_srcSystem() == 7 and version.uid == 2**64 - 2
        finally:
            link.close()
    assert vehicle.exit_code is not None and not vehicle.alive()


def test_a_vehicle_that_cannot_start_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        taken = sock.getsockname()[1]
        with pytest.raises(VehicleStartError) as info:
            spawn_vehicle(sysid=4, port=taken)
    assert info.value.exit_code == 2 and info.value.sysid == 4
    assert "sysid 4" in str(info.value) and "exited with code 2" in str(info.value) and str(taken) in str(info.value)
    with pytest.raises(VehicleStartError) as info:
        spawn_vehicle(sysid=5, extra_args=["--speedup", "0"])
    assert "--speedup" in str(info.value)


def test_position_stream_is_eq4_flight_in_simulated_time(vehicles):
    # No mission: the vehicle orbits its start (test_loiter checks x = V t on a straight leg exactly).
    vehicle, link = vehicles(speedup=40.0, heading_deg=90.0)
    msgs = collect(link, 2.0, {"GLOBAL_POSITION_INT", "ATTITUDE"})
    positions = [(t, m) for t, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    attitudes = [m for t, m in msgs if m.get_type() == "ATTITUDE"]
    # 5 Hz simulated at 40x would be 200/s: each stream is capped at 100/s of wall time
    assert 150 < len(positions) <= 215 and 150 < len(attitudes) <= 215
    xy = [HOME.latlon_to_xy_m(m.lat / 1e7, m.lon / 1e7) for _, m in positions]
    for (_, a), (_, b), pa, pb in zip(positions, positions[1:], xy, xy[1:]):
        dt_s = (b.time_boot_ms - a.time_boot_ms) / 1000.0
        # Constant speed V along the track (a chord of an arc of <= 1 deg is the arc to 1e-5).
        assert math.dist(pa, pb) == pytest.approx(V * dt_s, abs=0.05)
    for _, m in positions:
        assert math.hypot(m.vx, m.vy) == pytest.approx(2500, abs=2)  # cm/s
        assert m.hdg == pytest.approx(math.degrees(math.atan2(m.vy, m.vx)) * 100 % 36000, abs=5)
        assert (m.vz, m.alt, m.relative_alt) == (0, 120000, 120000)
    assert max(math.hypot(*p) for p in xy) < 2 * R_MIN + 5  # it stays near its start
    (w0, first), (w1, last) = positions[0], positions[-1]
    rate = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / (w1 - w0)
    assert rate == pytest.approx(40.0, rel=0.15)
    for a in attitudes:  # coordinated turn: roll = atan(V * yaw rate / g), |yaw rate| <= the limit
        assert abs(a.yawspeed) <= W + 1e-6
        assert a.roll == pytest.approx(math.atan(V * a.yawspeed / 9.80665), abs=1e-6)
    # Out of the centre it swings to 2 turn radii, then settles on the circle: V / r, clockwise.
    steady = [a for a in attitudes if a.time_boot_ms > 65_000]
    assert steady and all(a.yawspeed == pytest.approx(V / LOITER_R, rel=0.01) for a in steady)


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


def fly_mission(link, items, sim_s_after_last, speedup):
    """Upload, then record until `sim_s_after_last` simulated seconds after the last item is reached
    -> (reached seqs, MISSION_CURRENT tuples, positions after the last, STATUSTEXT texts)."""
    MissionClient(link, 1).upload(items)
    reached, currents, positions, texts = [], [], [], []
    end = time.monotonic() + 20.0 + sim_s_after_last / speedup
    t_last_ms = None
    while time.monotonic() < end:
        for msg in link.recv(0.2):
            kind = msg.get_type()
            if kind == "MISSION_ITEM_REACHED":
                reached.append(msg.seq)
            elif kind == "MISSION_CURRENT":
                currents.append((msg.seq, msg.total, msg.mission_state))
            elif kind == "STATUSTEXT":
                texts.append(msg.text)
            elif kind == "GLOBAL_POSITION_INT" and len(reached) >= len(items):
                t_last_ms = msg.time_boot_ms if t_last_ms is None else t_last_ms
                positions.append(msg)
        if positions and positions[-1].time_boot_ms - t_last_ms >= sim_s_after_last * 1000:
            break
    return reached, currents, positions, texts


def test_mission_is_flown_in_order_then_loiters_at_the_last_waypoint(vehicles):
    vehicle, link = vehicles(speedup=100.0, heading_deg=90.0, extra_args=["--attitude-rate-hz", "0"])
    _, items = grid_near_start([(0, 0), (1, 1), (2, 1), (3, 0)])
    reached, currents, positions, texts = fly_mission(link, items, 30.0, 100.0)
    assert reached == [0, 1, 2, 3]
    assert currents[-1] == (4, 4, M.MISSION_STATE_COMPLETE)
    last = HOME.latlon_to_xy_m(items[-1].lat_deg, items[-1].lon_deg)
    assert max(math.dist(HOME.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7), last) for p in positions) < LOITER_R + 5
    assert len({p.hdg for p in positions}) > 10  # turning, not straight on
    assert [t for t in texts if t.startswith("loitering at")] == [
        f"loitering at {items[-1].lat_deg:.6f},{items[-1].lon_deg:.6f} r={LOITER_R:.0f}m"
    ]


def test_two_waypoint_mission_then_120_s_within_the_orbit_of_the_last(vehicles):
    vehicle, link = vehicles(speedup=100.0, heading_deg=90.0, extra_args=["--attitude-rate-hz", "0"])
    _, items = grid_near_start([(0, 0), (1, 1)])
    reached, currents, positions, texts = fly_mission(link, items, 120.0, 100.0)
    assert reached == [0, 1] and currents[-1] == (2, 2, M.MISSION_STATE_COMPLETE)
    assert positions[-1].time_boot_ms - positions[0].time_boot_ms >= 120_000
    last = HOME.latlon_to_xy_m(items[-1].lat_deg, items[-1].lon_deg)
    distances = [math.dist(HOME.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7), last) for p in positions]
    assert max(distances) < LOITER_R + 5.0
    assert min(distances[len(distances) // 2 :]) > LOITER_R - 5.0  # on the circle, not inside it
    assert sum(t.startswith("loitering at") for t in texts) == 1


def test_no_mission_stays_near_its_start(vehicles):
    vehicle, link = vehicles(speedup=100.0, heading_deg=30.0, extra_args=["--attitude-rate-hz", "0"])
    positions = [m for _, m in collect(link, 2.5, {"GLOBAL_POSITION_INT"})]
    assert positions[-1].time_boot_ms - positions[0].time_boot_ms > 150_000  # straight on: 3.7 km away
    assert max(math.hypot(*HOME.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7)) for p in positions) < 2 * R_MIN + 5.0
    current = link.wait_for(lambda m: m.get_type() == "MISSION_CURRENT", 3.0)
    assert current.mission_state == M.MISSION_STATE_NO_MISSION


def test_loiter_unlim_item_orbits_its_centre_for_ever(vehicles):
    vehicle, link = vehicles(speedup=100.0, heading_deg=90.0, extra_args=["--attitude-rate-hz", "0"])
    georef, items = grid_near_start([(0, 0), (1, 0)])
    lat, lon = georef.cell_to_latlon(2, 1)
    loiter = MissionItem(2, 6, 17, 0, 1, 0.0, 0.0, -300.0, 0.0, round(lat * 1e7), round(lon * 1e7), 150.0)
    try:
        reached, currents, positions, texts = fly_mission(link, [*items, loiter], 120.0, 100.0)
    except MissionUploadError as exc:
        if exc.result == M.MAV_MISSION_UNSUPPORTED:
            pytest.skip("MissionServer does not accept NAV_LOITER_UNLIM (17) yet")
        raise
    assert reached == [0, 1, 2]  # the loiter item once, when the vehicle is on its circle
    assert currents[-1] == (2, 3, M.MISSION_STATE_ACTIVE)  # it never completes
    assert all(seq <= 2 and state == M.MISSION_STATE_ACTIVE for seq, _, state in currents[1:])
    centre = HOME.latlon_to_xy_m(loiter.lat_deg, loiter.lon_deg)
    distances = [math.dist(HOME.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7), centre) for p in positions]
    assert all(abs(d - 300.0) < 16.0 for d in distances)  # reached = within 5 % of the radius
    assert all(abs(d - 300.0) < 1.0 for d in distances[len(distances) // 4 :])
    assert positions[-1].relative_alt == 150000
    # param3 < 0: counter-clockwise seen from above, i.e. the bearing from the centre grows westward.
    (e0, s0), (e1, s1) = (HOME.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7) for p in positions[-2:])
    cross = (e0 - centre[0]) * (-(s1 - centre[1])) - (-(s0 - centre[1])) * (e1 - centre[0])
    assert cross > 0
    assert not any(t.startswith("loitering at") for t in texts)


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
    # A second ground station that starts an upload and disappears: it is not the owner, so its
    # MISSION_COUNT is denied and opens nothing; the owner's next upload is answered at once.
    ghost = Link(vehicle.url, source_system=200)
    ghost.send(M.MAVLink_mission_count_message(1, 1, 4, 0))
    denied = ghost.wait_for(lambda m: m.get_type() == "MISSION_ACK", 2.0)
    ghost.close()
    assert denied is not None and denied.type == M.MAV_MISSION_DENIED
    with pytest.raises(MissionUploadError) as info:
        client.upload(bad)
    assert info.value.result == M.MAV_MISSION_INVALID_PARAM5_X  # its own refusal, not DENIED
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
    station = Link("udpin:127.0.0.1:0")  # OS-assigned, like the vehicle's own port
    listen_port = station.local_address[1]
    vehicle = spawn_vehicle(sysid=9, speedup=10.0, extra_args=["--out", f"udpout:127.0.0.1:{listen_port}"])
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
    # the upload may be over before the first position (a few ms at this speed-up): wait for one
    assert link.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 5.0) is not None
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
    for command in (M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_MISSION_START):
        link.send(M.MAVLink_command_long_message(1, 1, command, 0, 99, 0, 0, 0, 0, 0, 0))
        msgs = [m for _, m in collect(link, 1.0, {"COMMAND_ACK", "STATUSTEXT"})]
        assert [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"] == [
            (command, M.MAV_RESULT_FAILED)  # not DENIED: the command is fine, the seq is not
        ]
        [text] = [m for m in msgs if m.get_type() == "STATUSTEXT" and m.severity <= M.MAV_SEVERITY_WARNING]
        assert "99" in text.text and "0..4" in text.text


def test_wait_for_gcs_holds_the_clock_until_first_contact():
    with spawn_vehicle(
        sysid=3,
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


def test_telemetry_is_capped_in_wall_time_at_high_speedups(vehicles):
    """At 160x a 5 Hz (simulated) stream would be 800 messages/s: each is capped at 100/s of wall time
    (--max-wall-rate-hz), SET_MESSAGE_INTERVAL cannot lift it, the option can."""
    vehicle, link = vehicles(speedup=160.0)
    link.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, 1e4, 0, 0, 0, 0, 0))
    collect(link, 0.3)
    counts = Counter(m.get_type() for _, m in collect(link, 2.0, {"GLOBAL_POSITION_INT", "ATTITUDE"}))
    assert 160 <= counts["GLOBAL_POSITION_INT"] <= 215 and 160 <= counts["ATTITUDE"] <= 215, counts
    vehicle, link = vehicles(sysid=2, speedup=160.0, extra_args=["--max-wall-rate-hz", "400"])
    counts = Counter(m.get_type() for _, m in collect(link, 2.0, {"GLOBAL_POSITION_INT", "ATTITUDE"}))
    assert 640 <= counts["GLOBAL_POSITION_INT"] <= 830 and 640 <= counts["ATTITUDE"] <= 830, counts
