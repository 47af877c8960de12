"""What the vehicle tells its peers unasked, and the messages a request may ask for: how each is
built from the vehicle's state, and how often the streams go out.

Sent: HEARTBEAT (component 1, MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC), GLOBAL_POSITION_INT,
ATTITUDE (roll = the coordinated-turn bank angle), SYS_STATUS (errors_comm = bad frames seen),
MISSION_CURRENT (seq = count, mission_state COMPLETE after the last waypoint; seq = the loiter item,
ACTIVE, while a NAV_LOITER_UNLIM is flown), MISSION_ITEM_REACHED, STATUSTEXT (loitering, refused
commands, refused parameter values), AUTOPILOT_VERSION (uid = --uid, so a planner can tell the
vehicle it started from another answering on the same port), PARAM_VALUE (sim_vehicle.params).
With the autopilot life also GPS_RAW_INT (with every GLOBAL_POSITION_INT) and HOME_POSITION (1 Hz of
wall time once ready); FENCE_STATUS while the fence is on and the vehicle airborne (sim_vehicle.fence).

Rates: GLOBAL_POSITION_INT and ATTITUDE rates are in simulated time (position_rate_hz,
attitude_rate_hz), each capped at max_wall_rate_hz of WALL time (--max-wall-rate-hz, default
MAX_TELEMETRY_WALL_HZ = 100: at 160x a 5 Hz stream would be 800 msgs/s, it is 100; serve's own
vehicles need exactly 100 positions/s at its default speed-up and lift the cap when they need more).
HEARTBEAT, SYS_STATUS and MISSION_CURRENT go out at 1 Hz of WALL time, because ground stations judge
liveness on their own clock (MAVSDK drops a system after ~3 s without heartbeats).

SET_MESSAGE_INTERVAL (GLOBAL_POSITION_INT, ATTITUDE in simulated time): a shorter interval than
allowed is raised to the floor: no faster than STREAM_RATE_FACTOR x the configured rate (or x the
default rate, for a stream configured off) nor than MAX_STREAM_WALL_HZ of wall time, whichever is
lower, but never slower than the configured rate, never faster than every MIN_STREAM_INTERVAL_S
simulated seconds, and never above the wall cap. GLOBAL_POSITION_INT and HEARTBEAT cannot be
switched off (DENIED), and positions go out at least every MAX_POSITION_WALL_INTERVAL_S of wall time.

HEARTBEAT with the autopilot life: base_mode MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, + SAFETY_ARMED when
armed, + AUTO_ENABLED in AUTO, + GUIDED_ENABLED in AUTO, RTL, LOITER, TAKEOFF, GUIDED; system_status
STANDBY disarmed, ACTIVE armed; custom_mode ArduPlane's number with --conventions ardupilot (MANUAL
0, AUTO 10, RTL 11, LOITER 12, TAKEOFF 13, GUIDED 15; autopilot MAV_AUTOPILOT_ARDUPILOTMEGA), 0 with
generic. Before the vehicle is ready (--start ground, PREARM_S) GPS_RAW_INT has fix_type 0 and
lat/lon 0, GLOBAL_POSITION_INT lat/lon 0 (as ArduPlane before its EKF has an origin), and SYS_STATUS
health lacks MAV_SYS_STATUS_PREARM_CHECK (present and enabled have it).
"""

from __future__ import annotations

import math

from mission_io.link import mavlink2
from sim_vehicle.dynamics import theta_to_compass_deg
from sim_vehicle.flight import Flight
from sim_vehicle.state import VehicleState

__all__ = [
    "ARDUPLANE_MODES",
    "GRAVITY_M_S2",
    "REQUESTABLE",
    "WARNING",
    "Telemetry",
    "position_message",
    "statustext",
]

GRAVITY_M_S2 = 9.80665
ARDUPLANE_MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "TAKEOFF": 13, "GUIDED": 15}
_GUIDED_MODES = {"AUTO", "RTL", "LOITER", "TAKEOFF", "GUIDED"}
WARNING = mavlink2.MAV_SEVERITY_WARNING
# SET_MESSAGE_INTERVAL's floor (the module docstring).
MAX_POSITION_WALL_INTERVAL_S = 1.0  # positions at least once a second of wall time, whatever is asked
MIN_STREAM_INTERVAL_S = 0.01
STREAM_RATE_FACTOR = 4.0
MAX_STREAM_WALL_HZ = 50.0
DEFAULT_STREAM_HZ = 5.0
BEAT_INTERVAL_S = 1.0  # wall: HEARTBEAT, SYS_STATUS, MISSION_CURRENT (and HOME_POSITION, FENCE_STATUS)
# REQUEST_MESSAGE answers these (`Telemetry.message_by_id`).
REQUESTABLE = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT,
    mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
}


def statustext(text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> mavlink2.MAVLink_message:
    return mavlink2.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


def position_message(flight: Flight, lat_deg: float, lon_deg: float, time_boot_ms: int) -> mavlink2.MAVLink_message:
    """The GLOBAL_POSITION_INT of a flight at (lat, lon): velocity from its speed (the airspeed in the
    air) and heading, altitude above home as both altitudes (home is at sea level), heading in centidegrees."""
    v = flight.speed_m_s
    theta = flight.state.theta_rad
    hdg = int(round(theta_to_compass_deg(theta) * 100)) % 36000
    alt_mm = int(round(flight.altitude_m * 1000))
    return mavlink2.MAVLink_global_position_int_message(
        time_boot_ms,
        int(round(lat_deg * 1e7)),
        int(round(lon_deg * 1e7)),
        alt_mm,
        alt_mm,
        int(round(v * math.sin(theta) * 100)),
        int(round(v * math.cos(theta) * 100)),
        int(round(-flight.climb_m_s * 100)),
        hdg,
    )


class Telemetry:
    """The messages built from `state`, and the streams' intervals (simulated s) and timers."""

    def __init__(self, state: VehicleState) -> None:
        self.state = state
        c = state.config
        self.position_interval_s = self.position_interval(self.stream_interval_s(c.position_rate_hz))
        self.attitude_interval_s = self.stream_interval_s(c.attitude_rate_hz)
        self._next_position_s = 0.0  # simulated
        self._next_attitude_s = 0.0  # simulated
        self.next_beat_s = 0.0  # wall

    # -- messages ------------------------------------------------------------------------------

    def heartbeat(self) -> mavlink2.MAVLink_message:
        s = self.state
        if not s.life:
            base_mode = (
                mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
                | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            )
            return mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, base_mode, 0, mavlink2.MAV_STATE_ACTIVE, 3
            )
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if s.armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if s.mode == "AUTO":
            base_mode |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        if s.mode in _GUIDED_MODES:
            base_mode |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        ardupilot = s.config.conventions == "ardupilot"
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_FIXED_WING,
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA if ardupilot else mavlink2.MAV_AUTOPILOT_GENERIC,
            base_mode,
            ARDUPLANE_MODES[s.mode] if ardupilot else 0,
            mavlink2.MAV_STATE_ACTIVE if s.armed else mavlink2.MAV_STATE_STANDBY,
            3,
        )

    def global_position_int(self) -> mavlink2.MAVLink_message:
        s = self.state
        lat, lon = s.latlon() if s.ready else (0.0, 0.0)  # no origin yet: ArduPlane sends 0, 0
        return position_message(s.flight, lat, lon, s.time_boot_ms())

    def gps_raw_int(self) -> mavlink2.MAVLink_message:
        """GPS_RAW_INT (autopilot life): a 3D fix once ready, none (fix_type 0, lat/lon 0) before."""
        s = self.state
        f, ready = s.flight, s.ready
        lat, lon = s.latlon() if ready else (0.0, 0.0)
        return mavlink2.MAVLink_gps_raw_int_message(
            round(s.sim_time_s * 1e6),
            mavlink2.GPS_FIX_TYPE_3D_FIX if ready else mavlink2.GPS_FIX_TYPE_NO_GPS,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(f.altitude_m * 1000)),
            121 if ready else 65535,
            200 if ready else 65535,
            int(round(f.speed_m_s * 100)),
            int(round(theta_to_compass_deg(f.state.theta_rad) * 100)) % 36000,
            10 if ready else 0,
        )

    def attitude(self) -> mavlink2.MAVLink_message:
        s = self.state
        yaw = math.radians(theta_to_compass_deg(s.flight.state.theta_rad))
        yaw = yaw - 2 * math.pi if yaw > math.pi else yaw
        # Compass yaw turns clockwise, Eq. 4 theta counter-clockwise: a left turn is negative yaw rate.
        yaw_rate = -s.flight.turn_rate_rad_s
        roll = math.atan(s.config.airspeed_m_s * yaw_rate / GRAVITY_M_S2)
        return mavlink2.MAVLink_attitude_message(s.time_boot_ms(), roll, 0.0, yaw, 0.0, 0.0, yaw_rate)

    def sys_status(self) -> mavlink2.MAVLink_message:
        s = self.state
        present = health = 0
        if s.life:  # as ArduPilot: the pre-arm check is present and enabled, healthy once ready
            present = mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
            health = present if s.ready else 0
        enabled = present
        if s.server.fence:
            present |= mavlink2.MAV_SYS_STATUS_GEOFENCE
            enabled |= mavlink2.MAV_SYS_STATUS_GEOFENCE if s.fence.enabled else 0
            health |= 0 if s.fence.breached else mavlink2.MAV_SYS_STATUS_GEOFENCE
        return mavlink2.MAVLink_sys_status_message(
            present, enabled, health, 0, 12600, -1, -1, 0, min(s.bad_frames, 65535), 0, 0, 0, 0
        )

    def autopilot_version(self) -> mavlink2.MAVLink_message:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        )
        return mavlink2.MAVLink_autopilot_version_message(
            caps, 0x00010000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.state.config.uid
        )

    def home_position(self) -> mavlink2.MAVLink_message:
        c = self.state.config
        return mavlink2.MAVLink_home_position_message(
            int(round(c.lat_deg * 1e7)),
            int(round(c.lon_deg * 1e7)),
            0,
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            0,
        )

    def message_by_id(self, msg_id: int) -> mavlink2.MAVLink_message:
        """The message REQUEST_MESSAGE asks for (an id in REQUESTABLE)."""
        return {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: self.state.server.mission_current,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
        }[msg_id]()

    # -- when they go out ----------------------------------------------------------------------

    def streams(self) -> list[mavlink2.MAVLink_message]:
        """After a simulation step: the position (+ GPS_RAW_INT with the autopilot life) and attitude due."""
        s = self.state
        t = s.sim_time_s
        out = []
        if t >= self._next_position_s:
            out.append(self.global_position_int())
            if s.life:
                out.append(self.gps_raw_int())
            self._next_position_s = max(self._next_position_s + self.position_interval_s, t - self.position_interval_s)
        if t >= self._next_attitude_s:
            out.append(self.attitude())
            self._next_attitude_s = max(self._next_attitude_s + self.attitude_interval_s, t - self.attitude_interval_s)
        return out

    def beat(self, now_s: float) -> list[mavlink2.MAVLink_message]:
        """Every BEAT_INTERVAL_S of wall time (`now_s`): HEARTBEAT, SYS_STATUS, MISSION_CURRENT, then
        HOME_POSITION once ready (autopilot life) and FENCE_STATUS while the fence is on and airborne."""
        if now_s < self.next_beat_s:
            return []
        s = self.state
        out = [self.heartbeat(), self.sys_status(), s.server.mission_current()]
        if s.life and s.ready:
            out.append(self.home_position())
        if s.fence.enabled and not s.flight.on_ground:
            out.append(s.fence.status_message())
        self.next_beat_s = max(self.next_beat_s + BEAT_INTERVAL_S, now_s + 0.5)
        return out

    # -- intervals -----------------------------------------------------------------------------

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL -> MAV_RESULT (the module docstring)."""
        if not math.isfinite(interval_us):
            return mavlink2.MAV_RESULT_DENIED
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            # Heartbeats go out at 1 Hz of wall time, always: ground stations judge liveness by them.
            return mavlink2.MAV_RESULT_ACCEPTED if interval_us in (0.0, 1e6) else mavlink2.MAV_RESULT_DENIED
        c = self.state.config
        defaults = {
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: c.position_rate_hz,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: c.attitude_rate_hz,
        }
        if msg_id not in defaults:
            return mavlink2.MAV_RESULT_UNSUPPORTED
        if interval_us < 0:
            if msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                return mavlink2.MAV_RESULT_DENIED  # a vehicle nobody can see is one a planner loses
            interval_s = math.inf
        elif interval_us == 0:
            interval_s = self.stream_interval_s(defaults[msg_id])
        else:
            interval_s = max(interval_us / 1e6, self.min_stream_interval_s(defaults[msg_id]))
        if msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self.position_interval_s = self.position_interval(interval_s)
            self._next_position_s = self.state.sim_time_s
        else:
            self.attitude_interval_s = interval_s
            self._next_attitude_s = self.state.sim_time_s
        return mavlink2.MAV_RESULT_ACCEPTED

    def set_position_rate(self, rate_hz: float) -> None:
        """A new POSITION_RATE_HZ: replaces what SET_MESSAGE_INTERVAL had set; the next one goes out now."""
        self.position_interval_s = self.position_interval(self.stream_interval_s(rate_hz))
        self._next_position_s = self.state.sim_time_s

    def set_attitude_rate(self, rate_hz: float) -> None:
        """A new ATTITUDE_RATE_HZ: replaces what SET_MESSAGE_INTERVAL had set; the next one goes out now."""
        self.attitude_interval_s, self._next_attitude_s = self.stream_interval_s(rate_hz), self.state.sim_time_s

    @property
    def wall_floor_s(self) -> float:
        """The shortest interval (simulated s) of any telemetry stream: max_wall_rate_hz of wall time."""
        c = self.state.config
        return c.speedup / c.max_wall_rate_hz

    def position_interval(self, interval_s: float) -> float:
        """Positions cannot be switched off, nor slowed to nothing: at least one every
        MAX_POSITION_WALL_INTERVAL_S of wall time, whatever interval or rate was asked for."""
        return min(interval_s, MAX_POSITION_WALL_INTERVAL_S * self.state.config.speedup)

    def stream_interval_s(self, rate_hz: float) -> float:
        """A stream configured at `rate_hz` (simulated; 0 = off) -> its interval, simulated s, capped
        at max_wall_rate_hz of wall time."""
        return max(1.0 / rate_hz, self.wall_floor_s) if rate_hz > 0 else math.inf

    def min_stream_interval_s(self, configured_hz: float) -> float:
        """The shortest interval (simulated s) SET_MESSAGE_INTERVAL may set for a stream configured at
        `configured_hz` (simulated): the rules above MIN_STREAM_INTERVAL_S, within the wall cap."""
        base_s = 1.0 / (configured_hz if configured_hz > 0 else DEFAULT_STREAM_HZ)
        floor_s = max(
            base_s / STREAM_RATE_FACTOR, self.state.config.speedup / MAX_STREAM_WALL_HZ, MIN_STREAM_INTERVAL_S
        )
        return max(min(base_s, floor_s), self.wall_floor_s)
