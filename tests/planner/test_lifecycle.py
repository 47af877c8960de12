"""The vehicle lifecycle without sockets: what a vehicle is, what it flies, when it may fly (planner.serve.lifecycle)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, fence_polygons, path_to_mission
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.serve.conventions import Autopilot, vehicle_items
from planner.serve.fix import FixState
from planner.serve.lifecycle import Airframe, VehicleLife, climb_out_m, fence_items
from planner.serve.scheduler import Record, Say, Scheduler, SetCurrent, Upload
from planner.serve.uplinks import Send

GEOREF = Georef(47.0, 8.0, 200.0, 120.0)
CFG = PlannerConfig(n_uavs=1, stages=3)


def heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode=0, custom_mode=0, sysid=1):
    msg = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, autopilot, base_mode, custom_mode, 3, 3)
    return _from(msg, sysid)


def _from(msg, sysid=1, compid=1):
    """A message as received from (sysid, compid)."""
    codec = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return codec.parse_char(msg.pack(codec))


def position(lat, lon, relative_alt_m=0.0, hdg_cdeg=9000):
    return _from(mavlink2.MAVLink_global_position_int_message(0, round(lat * 1e7), round(lon * 1e7),
                                                               int(relative_alt_m * 1000), int(relative_alt_m * 1000),
                                                               0, 0, 0, hdg_cdeg))  # fmt: skip


def test_the_autopilot_is_known_by_its_heartbeat():
    ardupilot = Autopilot.from_heartbeat(heartbeat())
    assert ardupilot.home_is_item0 and ardupilot.keeps_current_on_upload and ardupilot.fixed_wing
    assert ardupilot.params == ["AIRSPEED_CRUISE", "ROLL_LIMIT_DEG", "WP_RADIUS"]
    px4 = Autopilot.from_heartbeat(heartbeat(mavlink2.MAV_AUTOPILOT_PX4))
    assert not px4.home_is_item0 and px4.in_mode(
        heartbeat(mavlink2.MAV_AUTOPILOT_PX4, custom_mode=(4 << 16) | (4 << 24)), px4.auto_mode
    )
    generic = Autopilot.from_heartbeat(heartbeat(mavlink2.MAV_AUTOPILOT_GENERIC))
    assert generic.auto_mode is None and generic.params == ["AIRSPEED_M_S", "TURN_RATE_DEG_S", "ACCEPT_RADIUS_M"]
    assert generic.in_mode(heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_AUTO_ENABLED), None)


def test_the_airframe_comes_from_the_parameters_and_says_which():
    ap = Autopilot.from_heartbeat(heartbeat())
    frame = Airframe.from_params(ap, {"AIRSPEED_CRUISE": 22.0, "ROLL_LIMIT_DEG": 65.0}, CFG, 200.0)
    assert frame.airspeed_m_s == 22.0
    # a coordinated turn at the roll limit: omega = g tan(phi) / v
    assert frame.turn_rate_deg_s == pytest.approx(math.degrees(9.80665 * math.tan(math.radians(65)) / 22.0))
    assert frame.acceptance_radius_m == CFG.acceptance_radius_cells * 200.0  # WP_RADIUS not answered
    assert frame.sources == {
        "airspeed": "AIRSPEED_CRUISE 22",
        "turn_rate": "ROLL_LIMIT_DEG 65",
        "acceptance_radius": "config",
    }
    silly = Airframe.from_params(ap, {"AIRSPEED_CRUISE": 0.0, "WP_RADIUS": -3.0}, CFG, 200.0)
    assert silly.sources["airspeed"] == "config" and silly.sources["acceptance_radius"] == "config"


def test_a_position_before_a_fix_is_not_a_position():
    fix = FixState(needs_home=True)
    here = position(47.0, 8.0)
    assert not fix.is_position(position(0.0, 0.0))
    assert not fix.is_position(here) and fix.why_not() == "no HOME_POSITION yet"
    fix.update(_from(mavlink2.MAVLink_gps_raw_int_message(0, 1, 0, 0, 0, 65535, 65535, 0, 0, 0)))
    assert "GPS fix type 1" in fix.why_not()
    fix.update(_from(mavlink2.MAVLink_gps_raw_int_message(0, 3, 470000000, 80000000, 0, 100, 100, 0, 0, 9)))
    fix.update(
        _from(mavlink2.MAVLink_home_position_message(470000000, 80000000, 400000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
    )
    assert fix.is_position(here) and fix.home == (47.0, 8.0, 400.0)
    assert FixState(needs_home=False).is_position(here)  # a vehicle that sends none of it: its word


def test_an_ardupilot_mission_has_its_home_first_and_a_takeoff():
    items = path_to_mission([(30, 30), (31, 30), (32, 30)], GEOREF)
    held = vehicle_items(items, home=(47.0, 8.0, 400.0), home_is_item0=True, takeoff=True)
    assert [i.seq for i in held] == list(range(5))
    assert held[0].command == mavlink2.MAV_CMD_NAV_WAYPOINT and (held[0].lat_deg, held[0].lon_deg) == (47.0, 8.0)
    assert held[1].command == mavlink2.MAV_CMD_NAV_TAKEOFF and held[1].z == GEOREF.altitude_m and held[1].param1 > 0
    assert [i.command for i in held[2:]] == [16, 16, 17]
    assert vehicle_items(items, home=None, home_is_item0=False, takeoff=False) == items


def test_the_fence_is_the_flyable_area():
    grid = Grid.for_config(np.ones((20, 30), dtype=bool), CFG)
    [(inclusion, vertices)] = fence_polygons(fence_items(grid, GEOREF))
    fence = Polygon([(lon, lat) for lat, lon in vertices])
    assert inclusion and len(vertices) == 4
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    for col, row in [(c0, r0), (c1, r1), (c0, r1), (15, 10)]:  # every flyable cell centre is inside
        lat, lon = GEOREF.cell_to_latlon(col, row)
        assert fence.contains(Point(lon, lat))
    lat, lon = GEOREF.cell_to_latlon(c1 + 1, r1)
    assert not fence.contains(Point(lon, lat))


def test_the_climb_out_grows_with_the_altitude():
    assert climb_out_m(100.0) == pytest.approx(300.0, abs=15.0)  # ArduPlane SITL: reached at 299 m
    assert climb_out_m(200.0) > climb_out_m(100.0)


def _life(takeoff=True, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, read_params=True):
    return VehicleLife(0, "sysid1", 1, heartbeat(autopilot), CFG, GEOREF, takeoff=takeoff,
                       read_params=read_params, fence_items=None, client=None)  # fmt: skip


def _sent(actions):
    return [m for a in actions if isinstance(a, Send) for m in a.messages]


def _ready(life, now=0.0):
    """Answer its parameters, give it a home, a fix and a position."""
    out = life.poll(now)
    ids = {m.param_id for m in _sent(out) if m.get_type() == "PARAM_REQUEST_READ"}
    assert ids == {"AIRSPEED_CRUISE", "ROLL_LIMIT_DEG", "WP_RADIUS"}
    for pid, value in [("AIRSPEED_CRUISE", 22.0), ("ROLL_LIMIT_DEG", 65.0), ("WP_RADIUS", 50.0)]:
        life.on_message(_from(mavlink2.MAVLink_param_value_message(pid.encode(), value, 9, 1392, 0)), now)
    life.on_message(
        _from(mavlink2.MAVLink_home_position_message(470000000, 80000000, 400000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)), now
    )
    return life.on_message(position(47.0, 8.0), now)


def test_with_takeoff_it_waits_for_the_prearm_checks_and_shows_why():
    life = _life()
    _ready(life)
    assert life.airframe.sources["acceptance_radius"] == "WP_RADIUS 50"
    status = mavlink2.MAVLink_sys_status_message(0x10000000, 0x10000000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    life.on_message(_from(status), 1.0)
    assert life.phase == "ready"
    text = _from(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_CRITICAL, b"PreArm: Accels inconsistent"))
    said = life.on_message(text, 1.1)
    assert Say("sysid1: PreArm: Accels inconsistent") in said
    assert life.on_message(text, 1.2) == []  # once
    assert "PreArm: Accels inconsistent" in life.waiting_for()
    status.onboard_control_sensors_health = 0x10000000
    life.on_message(_from(status), 2.0)
    assert life.prepared and life.phase == "prepared"


def test_it_arms_and_switches_to_auto_only_after_its_first_mission_and_repeats_until_it_shows():
    life = _life()
    _ready(life)
    healthy = mavlink2.MAVLink_sys_status_message(0x10000000, 0x10000000, 0x10000000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    life.on_message(_from(healthy), 0.5)
    assert life.prepared and not any(m.get_type() == "COMMAND_LONG" for m in _sent(life.poll(3.0)))
    [arm] = [m for m in _sent(life.mission_uploaded(3.0)) + _sent(life.poll(3.0)) if m.get_type() == "COMMAND_LONG"]
    assert arm.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and arm.param1 == 1
    assert _sent(life.poll(3.5)) == []  # not before COMMAND_INTERVAL_S
    [again] = _sent(life.poll(4.1))
    assert again.command == arm.command and again.confirmation == 1
    life.on_message(heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_SAFETY_ARMED), 4.2)
    assert life.phase == "auto"
    [mode] = _sent(life.poll(4.3))
    assert mode.command == mavlink2.MAV_CMD_DO_SET_MODE and (mode.param1, mode.param2) == (1, 10)
    out = life.on_message(heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, custom_mode=10), 4.4)
    assert life.phase == "climb" and any(isinstance(a, Record) and a.topic == "/planner/vehicle_auto" for a in out)


def test_without_takeoff_it_arms_nothing_and_waits_for_a_flying_vehicle():
    life = _life(takeoff=False)
    out = _ready(life)
    assert life.phase == "airborne" and any(
        "serve arms nothing without --takeoff" in a.text for a in out if isinstance(a, Say)
    )
    assert life.mission_uploaded(1.0) == []
    assert not any(m.get_type() == "COMMAND_LONG" for m in _sent(life.poll(5.0)))
    life.on_message(heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_SAFETY_ARMED), 6.0)
    life.on_message(position(47.0, 8.0, relative_alt_m=5.0), 6.0)
    assert life.phase == "airborne"  # armed but on the runway
    life.on_message(position(47.0, 8.0, relative_alt_m=80.0), 7.0)
    assert life.prepared


def test_a_fence_breach_is_reported_and_logged_once_per_breach():
    life = _life(takeoff=False)
    breach = _from(mavlink2.MAVLink_fence_status_message(1, 1, mavlink2.FENCE_BREACH_BOUNDARY, 0))
    out = life.on_message(breach, 1.0)
    assert any(isinstance(a, Record) and a.topic == "/planner/fence_breach" for a in out)
    assert not any(isinstance(a, Record) for a in life.on_message(breach, 2.0))
    life.on_message(_from(mavlink2.MAVLink_fence_status_message(0, 1, 0, 0)), 3.0)
    life.on_message(_from(mavlink2.MAVLink_fence_status_message(1, 2, mavlink2.FENCE_BREACH_BOUNDARY, 0)), 4.0)
    assert life.fence_breaches == 2


def _flying_scheduler():
    grid = Grid.for_config(np.ones((40, 40), dtype=bool), CFG)
    s = Scheduler(grid, GEOREF, CFG, 1, speedup=10.0)
    s.identify(0, 1, 0.0)
    s.set_conventions(0, home_is_item0=True, keeps_current=True, home=(47.0, 8.0, 400.0))
    s.set_launch(0, 12, 10, 0)
    return s


def test_an_ardupilot_upload_is_followed_by_a_set_current_and_old_numbering_is_ignored_meanwhile():
    s = _flying_scheduler()
    [up] = [a for a in s.tick(0.0) if isinstance(a, Upload)]
    assert up.items[0].command == mavlink2.MAV_CMD_NAV_WAYPOINT and up.items[1].command == mavlink2.MAV_CMD_NAV_TAKEOFF
    out = s.upload_finished(0, 0.1)
    assert SetCurrent(0, 0) in out and s.vehicles[0].awaiting_current == 0
    # Before the set-current lands, the vehicle still reports its old index: not progress.
    s.on_message(0, _from(mavlink2.MAVLink_mission_current_message(5)), 0.2)
    s.on_message(0, _from(mavlink2.MAVLink_mission_item_reached_message(4)), 0.2)
    assert s.vehicles[0].target == 0 and s.tick(0.3) == []
    s.current_confirmed(0)
    s.on_message(0, _from(mavlink2.MAVLink_mission_item_reached_message(1)), 0.4)  # seq 1: the takeoff (item 0)
    v = s.vehicles[0]
    assert v.target == 1 and v.launched_at is None


def test_a_climb_that_ends_far_from_the_prediction_replans_the_first_stage_without_ending_it():
    s = _flying_scheduler()
    [up] = [a for a in s.tick(0.0) if isinstance(a, Upload)]
    s.upload_finished(0, 0.1)
    s.current_confirmed(0)
    lat, lon = GEOREF.cell_to_latlon(12, 14)  # 4 cells south of the predicted (12, 10)
    s.on_message(0, position(lat, lon, 120.0, hdg_cdeg=9000), 0.5)
    out = s.on_message(0, _from(mavlink2.MAVLink_mission_item_reached_message(1)), 0.5)
    [climbed] = [a for a in out if isinstance(a, Record) and a.topic == "/planner/climbed"]
    assert climbed.data["replanned"] and climbed.data["off_cells"] == 4
    [again] = [a for a in s.tick(0.6) if isinstance(a, Upload)]
    assert again.stage == 1 and not s.stages  # stage 1 planned again, not ended
    assert all(i.command != mavlink2.MAV_CMD_NAV_TAKEOFF for i in again.items)
    assert isinstance(again.items[0], MissionItem) and again.items[0].seq == 0


def test_frames_outside_our_dialect_are_told_apart_by_the_sysid_in_the_frame():
    # ArduPilot's own messages (AHRS 163, EKF_STATUS_REPORT 193) decode as UNKNOWN_<id> without a
    # header: read from the frame, they are logged under their vehicle, not as "unknown".
    from pymavlink.dialects.v20 import ardupilotmega

    from mission_io.link import new_codec
    from planner.serve.fleet import _source_system

    sender = ardupilotmega.MAVLink(None, 7, 1)
    raw = ardupilotmega.MAVLink_ahrs_message(0, 0, 0, 0, 0, 0, 0).pack(sender)
    raw += ardupilotmega.MAVLink_heartbeat_message(1, 3, 0, 0, 0, 3).pack(sender)
    ahrs, hb = new_codec(255, 190).parse_buffer(raw)
    assert ahrs.get_type() == "UNKNOWN_163" and _source_system(ahrs) == 7 and _source_system(hb) == 7


class _FakeTransfer:
    def __init__(self, error):
        self.error, self.done = error, False

    def start(self, now_s):
        return []

    def poll(self, now_s):
        self.done = True
        return []

    def handle(self, msg, now_s):
        return []


class _FakeClient:
    """Fence uploads that fail `failures` times, then succeed."""

    def __init__(self, failures):
        self.failures, self.uploads = failures, 0

    def begin_upload(self, items):
        self.uploads += 1
        return _FakeTransfer(
            "upload refused: MAV_MISSION_OPERATION_CANCELLED" if self.uploads <= self.failures else None
        )


def test_a_failed_fence_upload_is_tried_again_then_is_an_error():
    from planner.errors import PlannerError

    def life_with(client):
        life = VehicleLife(0, "sysid1", 1, heartbeat(mavlink2.MAV_AUTOPILOT_GENERIC), CFG, GEOREF, takeoff=False,
                           read_params=False, fence_items=["item"], client=client)  # fmt: skip
        life.on_message(position(47.0, 8.0), 0.0)
        return life

    client = _FakeClient(failures=2)
    life = life_with(client)
    for t in range(4):
        life.poll(float(t))
    assert client.uploads == 3 and life.fence_uploaded
    life = life_with(_FakeClient(failures=10))
    with pytest.raises(PlannerError, match="fence upload failed"):
        for t in range(10):
            life.poll(float(t))


def test_landing_sets_the_current_item_until_the_vehicle_reports_exactly_that_item():
    # ArduPlane keeps its index over an upload: after the 3-item landing mission it still reports
    # MISSION_CURRENT 10 (its old loiter); that is no confirmation of the set-current to item 1.
    class _Done(_FakeTransfer):
        def __init__(self):
            super().__init__(None)
            self.done = True

    class _Client:
        def begin_upload(self, items):
            return _Done()

    life = _life(takeoff=False)
    _ready(life)
    life.client = _Client()
    life.on_message(heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_SAFETY_ARMED), 1.0)
    life.on_message(position(47.0, 8.05, relative_alt_m=120.0), 1.0)
    assert life.prepared
    life.finish("land", 2.0)
    life.poll(2.0)  # the landing upload is done: set the current item
    life.on_message(_from(mavlink2.MAVLink_mission_current_message(10)), 2.1)
    [again] = [m for m in _sent(life.poll(3.2)) if m.get_type() == "MISSION_SET_CURRENT"]
    assert again.seq == 1
    life.on_message(_from(mavlink2.MAVLink_mission_current_message(1)), 3.3)
    assert not any(m.get_type() == "MISSION_SET_CURRENT" for m in _sent(life.poll(10.0)))
