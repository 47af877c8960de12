"""SimVehicle in-process, stepped by hand (no clock, no peers): loiter, commands, stream intervals."""

import math
import time

import pytest

from mission_io.link import mavlink2 as M
from mission_io.missions import MissionItem
from sim_vehicle.vehicle import SimVehicle, VehicleConfig

START_LAT, START_LON = 21.5, -158.0
V = 25.0
W = math.radians(10.0)
R_MIN = V / W
LOITER_R = 1.5 * R_MIN


class Flight:
    """A vehicle, what it sent, and the track it flew (x east, y north, turn rate) per step."""

    def __init__(self, **config):
        config = {"max_turn_rate_deg_s": math.degrees(W), **config}  # the geometry below is worked out for W
        self.vehicle = SimVehicle(VehicleConfig(port=0, lat_deg=START_LAT, lon_deg=START_LON, **config))
        self.sent = []
        self.track = []
        self.gcs = M.MAVLink(None, 255, 190)

    def close(self):
        self.vehicle.sock.close()

    def item(self, seq, east_m, north_m, command=16, param3=0.0, z=120.0):
        lat, lon = self.vehicle.home.xy_m_to_latlon(east_m, -north_m)
        return MissionItem(seq, 6, command, 0, 1, 0.0, 0.0, param3, 0.0, round(lat * 1e7), round(lon * 1e7), z)

    def set_mission(self, items):
        """As a completed upload does (MissionServer's public state), whatever commands it accepts."""
        server = self.vehicle.server
        server.items, server.current_seq, server.version = tuple(items), 0, server.version + 1

    def receive(self, msg):
        msg.pack(self.gcs)  # gives it a header: source system 255
        self.sent += [out.msg for out in self.vehicle.core.handle(msg, time.monotonic())]

    def command(self, command, p1=0.0, p2=0.0):
        mark = len(self.sent)
        self.receive(M.MAVLink_command_long_message(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0))
        return self.sent[mark:]

    def fly(self, seconds):
        v = self.vehicle
        for _ in range(round(seconds / v.dt_s)):
            self.sent += [out.msg for out in v.core.step()]
            self.track.append((v.flight.state.x_m, v.flight.state.y_m, v.flight.turn_rate_rad_s))

    def sent_of(self, kind):
        return [m for m in self.sent if m.get_type() == kind]

    def reached(self):
        return [m.seq for m in self.sent_of("MISSION_ITEM_REACHED")]

    def loiter_texts(self):
        return [m.text for m in self.sent_of("STATUSTEXT") if m.text.startswith("loitering at")]


@pytest.fixture
def flight():
    flights = []

    def make(**config):
        flights.append(Flight(**config))
        return flights[-1]

    yield make
    for f in flights:
        f.close()


def test_a_straight_leg_is_eq4_exactly(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 100_000.0, 0.0)])
    f.fly(60.0)
    for i, (x, y, rate) in enumerate(f.track, start=1):
        # rate: the waypoint's 1e-7 deg (~1 cm) rounding, 100 km off, bends the leg by < 1e-6 deg/s
        assert (x, y, rate) == (
            pytest.approx(V * i * f.vehicle.dt_s, abs=0.02),
            pytest.approx(0.0, abs=0.02),
            pytest.approx(0.0, abs=1e-6),
        )


def test_after_the_last_waypoint_it_orbits_it_for_120_s(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 1500.0, 0.0), f.item(1, 2500.0, 800.0)])
    for _ in range(300):
        f.fly(1.0)
        if f.reached() == [0, 1]:
            break
    assert f.reached() == [0, 1]
    start = len(f.track)
    f.fly(120.0)
    after = f.track[start:]
    distances = [math.hypot(x - 2500.0, y - 800.0) for x, y, _ in after]
    assert max(distances) < LOITER_R + 1.0  # radius = default acceptance radius: it is on the circle already
    assert abs(distances[-1] - LOITER_R) < 0.5
    assert all(abs(rate) <= W for _, _, rate in f.track)  # within the turn-rate limit throughout
    current = f.vehicle.server.mission_current()
    assert (current.seq, current.total, current.mission_state) == (2, 2, M.MISSION_STATE_COMPLETE)
    lat, lon = f.vehicle.home.xy_m_to_latlon(2500.0, -800.0)
    assert f.loiter_texts() == [f"loitering at {lat:.6f},{lon:.6f} r={LOITER_R:.0f}m"]
    assert f.reached() == [0, 1]


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 200.0])
def test_without_a_mission_it_orbits_where_it_is(flight, heading_deg):
    f = flight(heading_deg=heading_deg)
    f.fly(600.0)
    distances = [math.hypot(x, y) for x, y, _ in f.track]
    # From the centre a circle of 1.5 turn radii cannot be joined without swinging out to 2 turn radii.
    assert max(distances) < 2 * R_MIN + 1.0
    assert all(abs(d - LOITER_R) < 0.5 for d in distances[-5000:])  # the last 100 s: on the circle
    assert all(abs(rate) <= W for _, _, rate in f.track)
    lat, lon = f.vehicle.home.xy_m_to_latlon(0.0, 0.0)
    assert f.loiter_texts() == [f"loitering at {lat:.6f},{lon:.6f} r={LOITER_R:.0f}m"]
    assert f.vehicle.flight.orbit.clockwise  # from the centre itself: clockwise, as ArduPilot's default


def angular_direction(track, cx, cy):
    """+1 counter-clockwise, -1 clockwise (seen from above) over the last steps."""
    (x0, y0, _), (x1, y1, _) = track[-2], track[-1]
    return math.copysign(1.0, (x0 - cx) * (y1 - cy) - (y0 - cy) * (x1 - cx))


@pytest.mark.parametrize("param3,radius,direction", [(300.0, 300.0, -1), (-300.0, 300.0, 1), (0.0, LOITER_R, -1)])
def test_loiter_unlim_orbits_the_item_for_ever(flight, param3, radius, direction):
    f = flight(heading_deg=0.0)
    f.set_mission([f.item(0, 1200.0, 2000.0, command=17, param3=param3, z=150.0)])
    f.fly(600.0)
    assert f.reached() == [0]  # once
    assert f.vehicle.server.current_seq == 0
    current = f.vehicle.server.mission_current()
    assert (current.seq, current.total, current.mission_state) == (0, 1, M.MISSION_STATE_ACTIVE)
    assert all(abs(math.hypot(x - 1200.0, y - 2000.0) - radius) < 0.5 for x, y, _ in f.track[-10000:])
    assert angular_direction(f.track, 1200.0, 2000.0) == direction  # param3 > 0 (and 0): clockwise
    assert f.vehicle.flight.altitude_m == pytest.approx(150.0)
    assert f.loiter_texts() == []  # the mission is not over: no "loitering at"
    assert all(abs(rate) <= W for _, _, rate in f.track)


def test_loiter_item_is_reported_reached_when_the_vehicle_is_on_its_circle(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 3000.0, 0.0, command=17, param3=400.0)])
    while not f.reached():
        f.fly(0.02)
        assert len(f.track) < 50 * 600
    x, y, _ = f.track[-1]
    assert abs(math.hypot(x - 3000.0, y) - 400.0) <= 0.05 * 400.0
    [current] = [m for m in f.sent_of("MISSION_CURRENT")]
    assert (current.seq, current.mission_state) == (0, M.MISSION_STATE_ACTIVE)


@pytest.mark.parametrize(
    "param3,acceptance,expected",
    [
        (50.0, None, LOITER_R),  # under the minimum turn radius: the default
        (-50.0, None, LOITER_R),
        (R_MIN + 1.0, None, R_MIN + 1.0),  # flyable: kept
        (1000.0, None, 1000.0),
        (0.0, 400.0, 400.0),  # the default is the acceptance radius when that is larger
        (float("nan"), None, LOITER_R),
    ],
)
def test_loiter_radius(flight, param3, acceptance, expected):
    f = flight(acceptance_radius_m=acceptance)
    f.set_mission([f.item(0, 5000.0, 0.0, command=17, param3=param3)])
    f.fly(0.02)
    assert f.vehicle.flight.orbit.radius_m == pytest.approx(expected)


def test_a_clear_while_loitering_keeps_the_circle_and_a_new_mission_ends_it(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 1000.0, 0.0)])
    f.fly(120.0)
    orbit = f.vehicle.flight.orbit
    assert orbit is not None and (orbit.x_m, orbit.y_m) == (
        pytest.approx(1000.0, abs=0.02),
        pytest.approx(0.0, abs=0.02),
    )
    f.receive(M.MAVLink_mission_clear_all_message(1, 1, 0))
    f.fly(10.0)
    assert f.vehicle.flight.orbit == orbit and len(f.loiter_texts()) == 1
    f.set_mission([f.item(0, -3000.0, 0.0)])
    f.fly(0.02)
    assert f.vehicle.flight.orbit is None  # off to the new item 0
    f.fly(300.0)
    assert f.reached() == [0, 0] and len(f.loiter_texts()) == 2


def test_a_clear_in_flight_loiters_where_the_vehicle_is(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 100_000.0, 0.0)])
    f.fly(20.0)
    f.receive(M.MAVLink_mission_clear_all_message(1, 1, 0))
    f.fly(0.02)
    orbit = f.vehicle.flight.orbit
    assert (orbit.x_m, orbit.y_m) == (pytest.approx(V * 20.0, abs=1.0), pytest.approx(0.0, abs=0.1))


def test_set_current_back_to_a_loiter_item_reports_it_reached_again(flight):
    f = flight(heading_deg=90.0)
    f.set_mission([f.item(0, 2000.0, 0.0, command=17, param3=300.0), f.item(1, 2000.0, 3000.0)])
    f.fly(300.0)
    assert f.reached() == [0]
    assert [m.result for m in f.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 1) if m.get_type() == "COMMAND_ACK"] == [
        M.MAV_RESULT_ACCEPTED
    ]
    f.fly(300.0)
    assert f.reached() == [0, 1]  # then the loiter after the last item
    f.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 0)
    f.fly(300.0)
    assert f.reached() == [0, 1, 0]


@pytest.mark.parametrize("command", [M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_MISSION_START])
def test_set_current_out_of_range_fails_with_a_statustext(flight, command):
    f = flight()
    f.set_mission([f.item(0, 1000.0, 0.0), f.item(1, 2000.0, 0.0)])
    out = f.command(command, 2)
    assert [(m.command, m.result) for m in out if m.get_type() == "COMMAND_ACK"] == [(command, M.MAV_RESULT_FAILED)]
    [text] = [m for m in out if m.get_type() == "STATUSTEXT"]
    assert "2" in text.text and "0..1" in text.text and text.severity == M.MAV_SEVERITY_WARNING
    assert f.vehicle.server.current_seq == 0
    f.set_mission([])
    out = f.command(command, 0)
    expected = M.MAV_RESULT_ACCEPTED if command == M.MAV_CMD_MISSION_START else M.MAV_RESULT_FAILED
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [expected]


def test_set_current_minus_one_keeps_the_current_item(flight):
    f = flight()
    f.set_mission([f.item(0, 1000.0, 0.0), f.item(1, 2000.0, 0.0)])
    f.vehicle.server.current_seq = 1
    out = f.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, -1)
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    assert f.vehicle.server.current_seq == 1


def interval_result(f, msg_id, interval_us):
    [ack] = [m for m in f.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us) if m.get_type() == "COMMAND_ACK"]
    return ack.result


def test_set_message_interval_cannot_silence_position_or_heartbeat(flight):
    f = flight()
    v = f.vehicle
    assert interval_result(f, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == M.MAV_RESULT_DENIED
    assert v.position_interval_s == pytest.approx(0.2)
    assert interval_result(f, M.MAVLINK_MSG_ID_HEARTBEAT, -1) == M.MAV_RESULT_DENIED
    assert interval_result(f, M.MAVLINK_MSG_ID_HEARTBEAT, 1e6) == M.MAV_RESULT_ACCEPTED
    assert interval_result(f, M.MAVLINK_MSG_ID_HEARTBEAT, 5e4) == M.MAV_RESULT_DENIED
    assert interval_result(f, M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
    assert v.attitude_interval_s == math.inf
    assert interval_result(f, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1) == M.MAV_RESULT_ACCEPTED
    assert v.position_interval_s == pytest.approx(0.05)  # the floor: 4 x the configured 5 Hz (50 Hz wall at 1x)
    assert interval_result(f, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) == M.MAV_RESULT_ACCEPTED
    assert v.position_interval_s == pytest.approx(0.2)  # 0: back to the default
    assert interval_result(f, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, math.nan) == M.MAV_RESULT_DENIED
    assert interval_result(f, M.MAVLINK_MSG_ID_SYS_STATUS, 1e6) == M.MAV_RESULT_UNSUPPORTED


def test_autopilot_version_carries_the_uid(flight):
    f = flight(uid=2**64 - 1)
    out = f.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    [version] = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"]
    assert version.uid == 2**64 - 1
    assert f.vehicle.port != 0 and f.vehicle.listening_line() == (
        f"sim_vehicle: sysid 1 listening on udp 127.0.0.1:{f.vehicle.port}"
    )
