"""sim_vehicle's autopilot life (--start ground, --conventions ardupilot) and its geofence, as a
process on real UDP loopback (OS-assigned ports), driven by mission_io's Link and MissionClient.
Waits are bounded by messages (a state reached), never by sleeps that assume a speed."""

import math
import time

import pytest
from conftest import START_LAT, START_LON

from decsmu_base.georef import Georef
from mission_io.client import MissionClient
from mission_io.link import Link
from mission_io.link import mavlink2 as M
from mission_io.missions import (
    MissionItem,
    fence_circle_items,
    fence_polygon_items,
    fence_polygons,
    home_item,
    path_to_items,
    same_mission,
)
from mission_io.protocol import MissionUploadError
from sim_vehicle.launch import spawn_vehicle

HOME = Georef(START_LAT, START_LON, 1.0)
GROUND = ["--start", "ground", "--conventions", "ardupilot"]
ALT_M = 80.0
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
AUTO, RTL = 10, 11


def latlon(east_m, north_m):
    return HOME.xy_m_to_latlon(east_m, -north_m)


def local(msg):
    east, south = HOME.latlon_to_xy_m(msg.lat / 1e7, msg.lon / 1e7)
    return east, -south


_PENDING = {}  # link -> messages received but not yet looked at (a recv returns several at once)


def wait(link, predicate, timeout_s=30.0, seen=None):
    """The first message for which predicate holds; every message meanwhile goes to `seen`."""
    pending = _PENDING.setdefault(link, [])
    end = time.monotonic() + timeout_s
    while True:
        while pending:
            msg = pending.pop(0)
            if seen is not None:
                seen.append(msg)
            if predicate(msg):
                return msg
        if time.monotonic() >= end:
            raise AssertionError("not within the timeout")
        pending.extend(link.recv(max(0.0, end - time.monotonic())))


def command(link, cmd, p1=0.0, p2=0.0):
    link.send(M.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))
    return wait(link, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 5.0).result


def heartbeat_where(link, predicate):
    return wait(link, lambda m: m.get_type() == "HEARTBEAT" and predicate(m), 10.0)


def takeoff_mission(waypoints_m):
    """[home, NAV_TAKEOFF to ALT_M, waypoints, NAV_LOITER_UNLIM at the last]: what ArduPlane holds."""
    items = [home_item(START_LAT, START_LON)]
    items.append(MissionItem(1, 6, M.MAV_CMD_NAV_TAKEOFF, 0, 1, 15.0, 0, 0, 0, 0, 0, ALT_M))
    for east, north in waypoints_m:
        items.append(MissionItem.waypoint(len(items), *latlon(east, north), ALT_M))
    items.append(MissionItem.loiter_unlimited(len(items), items[-1].lat_deg, items[-1].lon_deg, ALT_M))
    return items


def arm_when_ready(link):
    wait(
        link,
        lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK,
    )
    assert command(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == M.MAV_RESULT_ACCEPTED
    heartbeat_where(link, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def fly_up(link, waypoints_m=((1500.0, 0.0), (1500.0, 1500.0))):
    """Arm, upload a takeoff mission, AUTO: -> (items, messages until the loiter item is reached)."""
    arm_when_ready(link)
    items = takeoff_mission(waypoints_m)
    MissionClient(link, 1).upload(items)  # item 0 is the vehicle's own home: the read-back matches
    assert command(link, M.MAV_CMD_DO_SET_MODE, CUSTOM, AUTO) == M.MAV_RESULT_ACCEPTED
    seen = []
    wait(link, lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == len(items) - 1, 60.0, seen)
    return items, seen


def test_ground_start_refuses_to_arm_before_ready_then_arms():
    # --wait-for-gcs holds the clock at 0 until our first frame, the ARM itself: it comes before ready.
    with spawn_vehicle(
        sysid=1, lat_deg=START_LAT, lon_deg=START_LON, speedup=2.0, extra_args=[*GROUND, "--wait-for-gcs"]
    ) as vehicle:
        link = Link(vehicle.url)
        try:
            seen = []
            link.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = wait(link, lambda m: m.get_type() == "COMMAND_ACK", 5.0, seen)
            assert ack.result == M.MAV_RESULT_FAILED
            text = wait(link, lambda m: m.get_type() == "STATUSTEXT", 5.0, seen)
            assert text.text.startswith("PreArm: ") and text.severity == M.MAV_SEVERITY_CRITICAL
            beat = wait(link, lambda m: m.get_type() == "HEARTBEAT", 5.0, seen)
            assert not beat.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and beat.base_mode & CUSTOM
            assert (beat.autopilot, beat.custom_mode, beat.system_status) == (
                M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                0,
                M.MAV_STATE_STANDBY,
            )
            first = wait(link, lambda m: m.get_type() == "SYS_STATUS", 5.0, seen)
            assert first.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK
            assert not first.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
            gps = wait(link, lambda m: m.get_type() == "GPS_RAW_INT", 5.0, seen)
            assert (gps.fix_type, gps.lat, gps.lon) == (0, 0, 0)
            position = next(m for m in seen if m.get_type() == "GLOBAL_POSITION_INT")
            assert (position.lat, position.lon, position.relative_alt) == (0, 0, 0)
            arm_when_ready(link)  # ready 1 s of simulated time after start
            gps = wait(link, lambda m: m.get_type() == "GPS_RAW_INT", 5.0)
            assert gps.fix_type == 3 and gps.lat == round(START_LAT * 1e7)
            home = wait(link, lambda m: m.get_type() == "HOME_POSITION", 5.0)
            assert (home.latitude, home.longitude) == (round(START_LAT * 1e7), round(START_LON * 1e7))
            beat = heartbeat_where(link, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            assert beat.system_status == M.MAV_STATE_ACTIVE
        finally:
            link.close()


def test_armed_in_manual_it_stays_on_the_ground_then_takes_off_in_auto(vehicles):
    vehicle, link = vehicles(speedup=40.0, extra_args=GROUND)
    arm_when_ready(link)
    items = takeoff_mission([(1500.0, 0.0), (1500.0, 1500.0)])
    MissionClient(link, 1).upload(items)
    start = wait(link, lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.lat != 0)
    for _ in range(20):  # armed, MANUAL: it stands
        m = wait(link, lambda m: m.get_type() == "GLOBAL_POSITION_INT")
        assert (m.lat, m.lon, m.relative_alt, m.vx, m.vy) == (start.lat, start.lon, 0, 0, 0)
    assert m.time_boot_ms - start.time_boot_ms >= 3000
    assert command(link, M.MAV_CMD_DO_SET_MODE, CUSTOM, AUTO) == M.MAV_RESULT_ACCEPTED
    beat = heartbeat_where(link, lambda m: m.custom_mode == AUTO)
    assert beat.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED
    seen = []
    wait(link, lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == len(items) - 1, 60.0, seen)
    reached = [m.seq for m in seen if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [1, 2, 3, 4]  # home (0) is never flown; the takeoff is reached, then the waypoints
    positions = [m for m in seen if m.get_type() == "GLOBAL_POSITION_INT"]
    # A ground roll (on the ground, speeding up), then the climb, level at the takeoff altitude.
    rolling = [m for m in positions if m.relative_alt == 0 and math.hypot(m.vx, m.vy) > 0]
    assert rolling and all(math.hypot(m.vx, m.vy) <= 2500 for m in rolling)
    assert max(math.dist(local(m), local(start)) for m in rolling) <= 101.0
    assert max(m.relative_alt for m in positions) == pytest.approx(ALT_M * 1000, abs=1)
    assert all(m.alt == m.relative_alt for m in positions)
    wp = [local(m) for m in positions if m.relative_alt == ALT_M * 1000]
    assert min(math.dist(p, (1500.0, 1500.0)) for p in wp) < 300.0  # it went to the last waypoint


def test_rtl_brings_it_back_to_orbit_home(vehicles):
    vehicle, link = vehicles(speedup=40.0, extra_args=GROUND)
    fly_up(link)
    assert command(link, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    heartbeat_where(link, lambda m: m.custom_mode == RTL)
    near = wait(link, lambda m: m.get_type() == "GLOBAL_POSITION_INT" and math.hypot(*local(m)) < 300.0, 60.0)
    assert near.relative_alt == ALT_M * 1000  # at its altitude
    later = [wait(link, lambda m: m.get_type() == "GLOBAL_POSITION_INT") for _ in range(100)]
    assert all(math.hypot(*local(m)) < 300.0 for m in later)  # orbiting home (radius 215 m)


def test_nav_land_lands_stops_and_disarms_and_set_current_moves_the_index(vehicles):
    vehicle, link = vehicles(speedup=40.0, extra_args=GROUND)
    fly_up(link)
    _PENDING[link].clear()
    current = wait(link, lambda m: m.get_type() == "MISSION_CURRENT")
    assert current.seq == 4  # the loiter item
    land = latlon(-1000.0, 0.0)
    landing = [home_item(START_LAT, START_LON), MissionItem(1, 6, M.MAV_CMD_NAV_LAND, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)]
    landing[1] = MissionItem(
        1, 6, M.MAV_CMD_NAV_LAND, 0, 1, 0, 0, 0, 0, round(land[0] * 1e7), round(land[1] * 1e7), 0.0
    )
    client = MissionClient(link, 1)
    client.upload(landing)
    # ArduPlane: an upload shorter than the current index keeps it (the loiter goes on)
    _PENDING[link].clear()
    assert wait(link, lambda m: m.get_type() == "MISSION_CURRENT").seq == 4
    client.set_current(1)
    seen = []
    wait(link, lambda m: m.get_type() == "STATUSTEXT" and m.text == "Land complete", 120.0, seen)
    assert [m.seq for m in seen if m.get_type() == "MISSION_ITEM_REACHED"] == [1]
    beat = heartbeat_where(link, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert beat.system_status == M.MAV_STATE_STANDBY
    rest = [wait(link, lambda m: m.get_type() == "GLOBAL_POSITION_INT") for _ in range(10)]
    assert all((m.relative_alt, m.vx, m.vy) == (0, 0, 0) for m in rest)
    assert len({(m.lat, m.lon) for m in rest}) == 1
    assert math.dist(local(rest[0]), (-1000.0, 0.0)) < 400.0  # down near the landing point
    positions = [m for m in seen if m.get_type() == "GLOBAL_POSITION_INT"]
    assert all(m.vz >= -501 for m in positions)  # it glides: never faster down than the climb rate


def test_ardupilot_upload_keeps_the_current_index_and_set_current_moves_it(vehicles):
    vehicle, link = vehicles(speedup=5.0, extra_args=["--conventions", "ardupilot"])  # born in the air
    beat = heartbeat_where(link, lambda m: True)
    assert (beat.autopilot, beat.custom_mode) == (M.MAV_AUTOPILOT_ARDUPILOTMEGA, AUTO)
    assert beat.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and beat.system_status == M.MAV_STATE_ACTIVE
    far = [(20000.0 + 1000.0 * i, 0.0) for i in range(4)]  # never reached during the test
    items = [home_item(START_LAT, START_LON)] + [
        MissionItem.waypoint(i + 1, *latlon(*p), 120.0) for i, p in enumerate(far)
    ]
    client = MissionClient(link, 1)
    client.upload(items)
    assert client.download()[0].same_as(home_item(START_LAT, START_LON))

    def current():
        _PENDING[link].clear()  # what came before the last transfer
        return wait(link, lambda m: m.get_type() == "MISSION_CURRENT").seq

    assert current() == 1  # the first item flown
    client.set_current(3)
    client.upload(items)
    assert current() == 3  # kept, as ArduPlane does
    client.upload(items[:2])
    assert current() == 3
    client.upload(items)
    client.set_current(2)
    assert current() == 2
    _PENDING[link].clear()
    link.send(M.MAVLink_mission_set_current_message(1, 1, 0))  # home: the mission restarts at 1
    assert wait(link, lambda m: m.get_type() == "MISSION_CURRENT" and m.seq != 2).seq == 1


def test_ardupilot_parameters(vehicles):
    vehicle, link = vehicles(speedup=5.0, extra_args=["--conventions", "ardupilot", "--acceptance-radius-m", "90"])
    values = {}
    for name in ("AIRSPEED_CRUISE", "ROLL_LIMIT_DEG", "WP_RADIUS", "FENCE_ENABLE", "AIRSPEED_M_S"):
        link.send(M.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        values[name] = wait(link, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 5.0).param_value
    roll = math.degrees(math.atan(math.radians(10.0) * 25.0 / 9.80665))  # conftest's 10 deg/s at 25 m/s
    assert values == {
        "AIRSPEED_CRUISE": 25.0,
        "ROLL_LIMIT_DEG": pytest.approx(roll, rel=1e-5),
        "WP_RADIUS": 90.0,
        "FENCE_ENABLE": 0.0,
        "AIRSPEED_M_S": 25.0,
    }
    link.send(M.MAVLink_param_set_message(1, 1, b"ROLL_LIMIT_DEG", 45.0, M.MAV_PARAM_TYPE_REAL32))
    wait(link, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "ROLL_LIMIT_DEG", 5.0)
    link.send(M.MAVLink_param_request_read_message(1, 1, b"TURN_RATE_DEG_S", -1))
    rate = wait(link, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "TURN_RATE_DEG_S", 5.0)
    assert rate.param_value == pytest.approx(math.degrees(9.80665 / 25.0), rel=1e-5)  # tan 45 = 1
    link.send(M.MAVLink_param_set_message(1, 1, b"FENCE_ENABLE", 1.0, M.MAV_PARAM_TYPE_REAL32))
    assert wait(link, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FENCE_ENABLE", 5.0).param_value == 1
    link.send(M.MAVLink_param_set_message(1, 1, b"FENCE_ENABLE", 2.0, M.MAV_PARAM_TYPE_REAL32))
    refused = wait(link, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FENCE_ENABLE", 5.0)
    assert refused.param_value == 1.0  # unchanged: 0 or 1 only


def test_fence_round_trip_leaves_the_mission_and_a_breach_is_reported(vehicles):
    vehicle, link = vehicles(speedup=5.0)  # the default vehicle: in the air, generic
    client = MissionClient(link, 1)
    geo = Georef(*latlon(500.0, 500.0), 400.0, 120.0)
    mission = path_to_items([(0, 0), (1, 0), (1, 1)], geo)
    client.upload(mission)
    # An inclusion square 10 km east of the vehicle (outside it) and an exclusion circle.
    square = [latlon(10000.0 + dx, dy) for dx, dy in ((0, 0), (1000, 0), (1000, 1000), (0, 1000))]
    fence = fence_polygon_items(square) + fence_circle_items(*latlon(0.0, 0.0), 50.0, inclusion=False, seq0=4)
    transfer = client.upload(fence)
    assert transfer.mission_type == 1
    held = client.download(mission_type=1)
    assert same_mission(held, fence) and fence_polygons(held) == fence_polygons(fence)
    assert same_mission(client.download(), mission)  # the mission untouched
    bad = fence_polygon_items(square)[:3]  # a polygon of 4 vertices with 3
    with pytest.raises(MissionUploadError) as info:
        client.upload(bad)
    assert info.value.result == M.MAV_MISSION_INVALID
    assert same_mission(client.download(mission_type=1), fence)
    assert command(link, M.MAV_CMD_DO_FENCE_ENABLE, 1.0) == M.MAV_RESULT_ACCEPTED
    seen = []
    status = wait(link, lambda m: m.get_type() == "FENCE_STATUS", 5.0, seen)
    assert (status.breach_status, status.breach_count, status.breach_type) == (1, 1, M.FENCE_BREACH_BOUNDARY)
    texts = [m for m in seen if m.get_type() == "STATUSTEXT" and m.text == "Fence breached"]
    assert len(texts) == 1 and texts[0].severity == M.MAV_SEVERITY_CRITICAL
    assert status.breach_time > 0
    client.clear(mission_type=1)
    assert client.download(mission_type=1) == [] and same_mission(client.download(), mission)
    with pytest.raises(MissionUploadError) as info:
        client.upload([], mission_type=2)  # rally: unsupported
    assert info.value.result == M.MAV_MISSION_UNSUPPORTED


def test_generic_ground_start_takes_off_on_mission_start(vehicles):
    vehicle, link = vehicles(speedup=40.0, extra_args=["--start", "ground"])
    beat = heartbeat_where(link, lambda m: True)
    assert (beat.autopilot, beat.custom_mode, beat.system_status) == (M.MAV_AUTOPILOT_GENERIC, 0, M.MAV_STATE_STANDBY)
    assert beat.base_mode == CUSTOM  # disarmed, not in AUTO
    arm_when_ready(link)
    items = takeoff_mission([(1500.0, 0.0)])[1:]  # generic: no home item, the mission starts at 0
    MissionClient(link, 1).upload(items)
    assert command(link, M.MAV_CMD_MISSION_START) == M.MAV_RESULT_ACCEPTED
    beat = heartbeat_where(link, lambda m: m.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED)
    assert beat.custom_mode == 0 and beat.system_status == M.MAV_STATE_ACTIVE
    seen = []
    wait(link, lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == len(items) - 1, 60.0, seen)
    assert [m.seq for m in seen if m.get_type() == "MISSION_ITEM_REACHED"] == [0, 1, 2]
    assert max(m.relative_alt for m in seen if m.get_type() == "GLOBAL_POSITION_INT") == ALT_M * 1000
    # LOITER by ArduPlane's number (generic accepts them too), and a disarm in the air is refused
    assert command(link, M.MAV_CMD_DO_SET_MODE, CUSTOM, 12) == M.MAV_RESULT_ACCEPTED
    beat = heartbeat_where(link, lambda m: not m.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED)
    assert beat.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert command(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == M.MAV_RESULT_FAILED
    assert command(link, M.MAV_CMD_DO_SET_MODE, CUSTOM, 99) == M.MAV_RESULT_FAILED
