"""One simulated fixed-wing vehicle: Eq. 4 dynamics, waypoint guidance, a MAVLink 2 UDP endpoint.

Network (SITL-style): the vehicle binds UDP host:port (default 127.0.0.1, port 14560 + 10 *
instance; port 0 lets the OS choose, `SimVehicle.port` is the port bound, and the command line
prints it on stdout as ``sim_vehicle: sysid N listening on udp HOST:PORT``). A ground station
connects with ``udpout:127.0.0.1:PORT`` (MAVSDK ``udpout://127.0.0.1:PORT``); with ``out`` the
vehicle also sends, from the same socket, to a listening ground station (``udpin`` on its side),
as SITL's --out. At most MAX_DATAGRAMS_PER_WAKE datagrams are read per wake, so a flood delays
the clock's catch-up by one batch, never stops it.

Who it listens to (times are wall seconds). Only a valid MAVLink frame (CRC good; `_accept`, the
per-frame check, also drops our own sysid) makes its sender a peer: a sender of junk is never
answered and takes no place.
- The owner: the first address that sends a valid frame (or the --out address, from the start),
  together with the (sysid, compid) of its first frame. It gets all telemetry and is never
  evicted by newcomers. It stops being the owner only when it is gone: silent (no frame with its
  sysid/compid from its address) for more than OWNER_TIMEOUT_S, or its port reported closed (Linux
  reads "port unreachable" from the socket's error queue: a ground station that exited or was
  killed, so a restarted one need not wait; not with --signing-key, as an ICMP report is not
  signed and could be forged: then only the timeout). The next sender of a valid frame then owns the
  vehicle (one stderr line says so); an upload the old owner left open is cancelled.
- Watchers: every other address, up to MAX_PEERS - 1 of them (MAX_PEERS counts the owner). They
  get all telemetry and the answers to their own requests. When the list is full, a watcher
  silent for more than PEER_TIMEOUT_S gives its place to a newcomer; otherwise the newcomer is
  refused: its frames are dropped unanswered, counted (`refused_frames`), and reported in one
  stderr line + STATUSTEXT at most every REFUSAL_REPORT_S.
- Frames from the owner's address with another sysid/compid (a router forwarding another
  ground station) and frames from watchers are read-only: they may read the mission
  (MISSION_REQUEST_LIST / MISSION_REQUEST_INT) and request messages (REQUEST_MESSAGE, ...).
- Writes: MISSION_COUNT (an upload; 0 clears), MISSION_CLEAR_ALL, MISSION_SET_CURRENT, PARAM_SET and
  the commands DO_SET_MISSION_CURRENT, MISSION_START, SET_MESSAGE_INTERVAL and DO_FENCE_ENABLE
  (with the autopilot life, below, also COMPONENT_ARM_DISARM, DO_SET_MODE, NAV_RETURN_TO_LAUNCH and
  the SET_MODE message). With gcs_writes
  "owner" (the default, --gcs-writes) only the owner writes; with "any" (stock autopilots, per
  mavlink.io) anyone does. Either way, while an upload is open only its partner (address +
  sysid/compid; MissionServer) writes. A refused write gets MISSION_ACK MAV_MISSION_DENIED
  (MISSION_COUNT, MISSION_CLEAR_ALL), COMMAND_ACK MAV_RESULT_DENIED (the commands), or the
  unchanged MISSION_CURRENT and a STATUSTEXT (MISSION_SET_CURRENT, which has no ACK), or the
  unchanged PARAM_VALUE and a STATUSTEXT (PARAM_SET); counted in `denied_writes`.
  MISSION_ITEM_INT / MISSION_ACK from anyone but the upload's partner are ignored.
- Answers (ACKs, requested items and messages) go to their asker only: an ACK meant for one
  ground station never reaches another that uses the same sysid. Telemetry, MISSION_CURRENT,
  MISSION_ITEM_REACHED and the PARAM_VALUE of a value set go to every peer (and --out).
An address is all the vehicle can check: a sender that forges the owner's source address is the
owner. MAVLink signing is the cure; `_accept` (a check on each received frame) and `_encode` /
`_decode` (the codecs) are where it goes.

Clocks: simulated time = speedup * wall time since start, advanced in fixed steps of
1 / sim_rate_hz simulated seconds. GLOBAL_POSITION_INT and ATTITUDE rates are in simulated time
(position_rate_hz, attitude_rate_hz), each capped at max_wall_rate_hz of WALL time
(--max-wall-rate-hz, default MAX_TELEMETRY_WALL_HZ = 100: at 160x a 5 Hz stream would be 800
msgs/s, it is 100; serve's own vehicles need exactly 100 positions/s at its default speed-up and
lift the cap when they need more), and time_boot_ms is simulated milliseconds. HEARTBEAT,
SYS_STATUS and MISSION_CURRENT go out at 1 Hz of WALL time, because ground stations judge
liveness on their own clock (MAVSDK drops a system after ~3 s without heartbeats). Mission
protocol timeouts are wall time too.

Sent: HEARTBEAT (component 1, MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC), GLOBAL_POSITION_INT,
ATTITUDE (roll = the coordinated-turn bank angle), SYS_STATUS (errors_comm = bad frames seen),
MISSION_CURRENT (seq = count, mission_state COMPLETE after the last waypoint; seq = the loiter
item, ACTIVE, while a NAV_LOITER_UNLIM is flown), MISSION_ITEM_REACHED, STATUSTEXT (loitering,
refused commands, refused parameter values), AUTOPILOT_VERSION (uid = --uid, so a planner can tell
the vehicle it started from another answering on the same port), PARAM_VALUE (Parameters, below).
COMMAND_LONG / COMMAND_INT: REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION and every message
above), REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION, SET_MESSAGE_INTERVAL (GLOBAL_POSITION_INT,
ATTITUDE in simulated time; a shorter interval than allowed is raised to the floor: no faster
than STREAM_RATE_FACTOR x the configured rate nor than MAX_STREAM_WALL_HZ of wall time, whichever
is lower, but never slower than the configured rate, and never above the wall cap;
GLOBAL_POSITION_INT and HEARTBEAT cannot be switched off: DENIED), DO_SET_MISSION_CURRENT and
MISSION_START (a seq outside the mission: MAV_RESULT_FAILED and a STATUSTEXT saying why);
anything else gets MAV_RESULT_UNSUPPORTED.

Parameters (mavlink.io's parameter protocol, component 1, all MAV_PARAM_TYPE_REAL32; an id is the
command-line option in capitals, units kept, within 16 characters; PARAMS lists them in index
order): AIRSPEED_M_S (--airspeed-m-s), TURN_RATE_DEG_S (--max-turn-rate-deg-s), ACCEPT_RADIUS_M
(--acceptance-radius-m: the radius in use, the default one if none was given), POSITION_RATE_HZ
and ATTITUDE_RATE_HZ (--position-rate-hz, --attitude-rate-hz: simulated Hz, still under the wall
cap). PARAM_REQUEST_LIST gets one PARAM_VALUE per parameter (param_count, param_index), paced
PARAM_LIST_INTERVAL_S of wall time apart rather than in one burst; a ground station re-reads the
ones a lossy link lost. PARAM_REQUEST_READ reads one by index, or by id for index -1; an unknown
one is ignored. Both are reads (anyone). PARAM_SET is a write (the rules above) and takes effect at
once: it is checked as the option is (VehicleConfig.validate; POSITION_RATE_HZ may not be 0, as
SET_MESSAGE_INTERVAL may not switch positions off; the type must be REAL32), then the new
PARAM_VALUE goes to every peer; a refused value gets, as autopilots answer, the unchanged
PARAM_VALUE and a STATUSTEXT saying why, to the sender; an unknown id a STATUSTEXT. A new airspeed,
turn rate or acceptance radius also resizes the orbit being flown (a loiter radius must stay
flyable); the acceptance radius keeps its value when the airspeed or turn rate changes. A rate set
replaces what SET_MESSAGE_INTERVAL had set for that stream.

Flight (sim_vehicle.flight.Flight, pure, which planner.served flies too): constant airspeed, turn
rate limited (Eq. 4); toward the current mission item.
- NAV_WAYPOINT (16): reached inside acceptance_radius_m (MISSION_ITEM_REACHED, then the next).
- NAV_LOITER_UNLIM (17): orbit the item's lat/lon at radius |param3|, clockwise for param3 >= 0
  (MAVLink: positive = clockwise; 0 takes the default radius, clockwise as ArduPilot), counter-
  clockwise for param3 < 0. A radius below the minimum turn radius V / omega_max (or 0) becomes
  the default loiter radius, max(1.5 V / omega_max, acceptance radius). The item never completes:
  it stays current (MISSION_CURRENT seq = its seq, ACTIVE); MISSION_ITEM_REACHED is sent once,
  when the vehicle is first on the orbit (within 5 % of the radius, at least 5 m).
- After the last item the vehicle never flies off: it orbits the last item's position at the
  default loiter radius (MISSION_CURRENT seq = count, COMPLETE). With no mission (at start, or
  after a clear) it orbits the point where it was when it ran out (MISSION_CURRENT NO_MISSION; a
  clear while it already loiters keeps that circle).
  Either way it sends one STATUSTEXT "loitering at LAT,LON r=Rm" when it starts, and turns the
  way that needs the smaller turn (clockwise from the centre itself). A new mission ends the
  loiter (a completed upload restarts at item 0).
autocontinue is not honoured: a fixed-wing cannot wait. Altitude follows the current item's z at
up to climb_rate_m_s (frames 0, 3 and 6 all read as metres above home; home is at sea level);
the loiter after the last item keeps the last item's z, the loiter without a mission the
altitude it had.

Geofence (always): a fence (mission_type 1: polygons 5001/5002, circles 5003/5004) is uploaded,
downloaded and cleared beside the mission, which it never touches (MissionServer(fence=True)).
MAV_CMD_DO_FENCE_ENABLE (param1 1 / 0; a write) or the FENCE_ENABLE parameter (with
--conventions ardupilot, below) switch it on and off. While it is on and the vehicle airborne, FENCE_STATUS goes out
at 1 Hz of wall time (breach_status, breach_count, breach_type FENCE_BREACH_BOUNDARY while outside
an inclusion polygon / circle or inside an exclusion one, breach_time = time_boot_ms of the last
breach, breach_mitigation NONE) and a breach that starts sends one STATUSTEXT "Fence breached"
(CRITICAL). It only reports: nothing is done about a breach.

Autopilot life (on with --start ground or --conventions ardupilot; off, the default, the vehicle
is born flying, armed, in its mission mode, and all of this is as before):
- --start ground: it stands at its position (relative altitude 0, speed 0), DISARMED, in MANUAL.
  It is "ready" PREARM_S (1 s) of simulated time after start: before, ARM fails (MAV_RESULT_FAILED
  and a CRITICAL STATUSTEXT "PreArm: ..."), SYS_STATUS health lacks MAV_SYS_STATUS_PREARM_CHECK
  (present and enabled have it), GPS_RAW_INT has fix_type 0 and lat/lon 0, GLOBAL_POSITION_INT
  lat/lon 0 (as ArduPlane before its EKF has an origin), HOME_POSITION is refused. Once ready:
  fix_type 3, HOME_POSITION at 1 Hz of wall time. --start air is ready from the start.
- HEARTBEAT: base_mode MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, + SAFETY_ARMED when armed, + AUTO_ENABLED
  in AUTO, + GUIDED_ENABLED in AUTO, RTL, LOITER, TAKEOFF, GUIDED; system_status STANDBY disarmed,
  ACTIVE armed; custom_mode ArduPlane's number with --conventions ardupilot (MANUAL 0, AUTO 10,
  RTL 11, LOITER 12, TAKEOFF 13, GUIDED 15), 0 with generic. A change of mode or arming sends one
  HEARTBEAT at once. GPS_RAW_INT goes with every GLOBAL_POSITION_INT.
- Commands (writes; COMMAND_ACK): COMPONENT_ARM_DISARM param1 1 arms once ready (STATUSTEXT
  "Arming motors"), param1 0 disarms on the ground only (else FAILED); DO_SET_MODE with
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1 and param2 an ArduPlane mode number above (either
  conventions; without the custom flag, MAV_MODE_FLAG_AUTO_ENABLED in param1 means AUTO), also as
  the SET_MODE message (COMMAND_ACK with command 11, as ArduPilot answers it); an unknown mode is
  FAILED; MISSION_START: AUTO (param1 > 0 also makes that item current; in AUTO already nothing
  changes); NAV_RETURN_TO_LAUNCH: RTL.
- Flight by mode: MANUAL straight and level (standing on the ground); AUTO the mission; RTL orbits
  home at its altitude, LOITER and GUIDED where the mode began (the default loiter radius);
  TAKEOFF climbs out to --altitude-m on its heading, then LOITER. Disarmed, or not in AUTO /
  TAKEOFF, or in AUTO without a NAV_TAKEOFF current, it stays on the ground.
  Mission items beside 16 and 17: NAV_TAKEOFF (22) takes off (on the ground, or climbs in the air)
  to its z at the climb angle param1 (0: 15 deg) along its heading (sim_vehicle.flight has the
  figures: a 100 m ground roll, then a straight climb), then MISSION_ITEM_REACHED and the next
  item; NAV_LAND (21) glides (4 deg) to its lat/lon, touches down (MISSION_ITEM_REACHED), rolls to
  a stop, disarms and says "Land complete". Waypoints are flown at their z.
- --conventions ardupilot (HEARTBEAT autopilot MAV_AUTOPILOT_ARDUPILOTMEGA; generic keeps
  MAV_AUTOPILOT_GENERIC): mission item 0 is home: an uploaded item 0 is replaced by the vehicle's
  home (NAV_WAYPOINT, frame 0, its start lat/lon, altitude 0: home is at sea level), which a
  download returns; the first item flown is 1; an upload keeps the current seq (at least 1), as
  ArduPlane does in flight: the new mission's item at that seq is flown next, or, when the upload
  is shorter, the item being flown is finished first (MISSION_CURRENT keeps its seq): a ground
  station that renumbers sends MISSION_SET_CURRENT after the upload. Parameters AIRSPEED_CRUISE
  (= AIRSPEED_M_S), ROLL_LIMIT_DEG (the bank of a coordinated turn at the turn-rate limit,
  tan(roll) = omega V / g; setting it sets the turn rate), WP_RADIUS (= ACCEPT_RADIUS_M) and
  FENCE_ENABLE (0 / 1) follow the others in the list.
"""

from __future__ import annotations

import errno
import math
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, replace

from decsmu_base.flight import AIRSPEED_M_S, MAX_TELEMETRY_WALL_HZ, MAX_TURN_RATE_DEG_S
from decsmu_base.georef import Georef
from mission_io.link import LinkError, mavlink2, new_codec, parse_datagram, parse_endpoint
from mission_io.missions import (
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    fence_circles,
    fence_polygons,
    fence_problem,
    home_item,
)
from mission_io.protocol import MissionServer, _addressed_to
from mission_io.signing import Signing
from sim_vehicle.dynamics import State, compass_deg_to_theta, theta_to_compass_deg
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.flight import Flight, Orbit, mission_targets
from sim_vehicle.guidance import default_acceptance_radius_m

__all__ = [
    "ARDUPLANE_MODES",
    "CONVENTIONS",
    "DEFAULT_PORT_BASE",
    "MAV_CMD_NAV_LOITER_UNLIM",
    "MAV_CMD_NAV_WAYPOINT",
    "PORT_STRIDE",
    "PREARM_S",
    "STARTS",
    "Orbit",
    "SimVehicle",
    "VehicleConfig",
    "position_message",
]

DEFAULT_PORT_BASE = 14560
PORT_STRIDE = 10
COMPONENT_ID = 1
GRAVITY_M_S2 = 9.80665
# Peers (rules: the module docstring). Times are wall seconds.
MAX_PEERS = 8  # addresses telemetry goes to: the owner and up to MAX_PEERS - 1 watchers
OWNER_TIMEOUT_S = 5.0  # an owner silent this long may be replaced by the next sender of valid MAVLink
PEER_TIMEOUT_S = 5.0  # a watcher silent this long gives its place to a newcomer when the list is full
REFUSAL_REPORT_S = 10.0  # refused newcomers: at most one stderr line + STATUSTEXT per this period
GCS_WRITES = ("owner", "any")  # who may write the mission, the current item and stream intervals
STARTS = ("air", "ground")  # --start
CONVENTIONS = ("generic", "ardupilot")  # --conventions
PREARM_S = 1.0  # --start ground: simulated seconds until the vehicle is ready to arm (GPS fix, home)
ARDUPLANE_MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "TAKEOFF": 13, "GUIDED": 15}
_MODE_NAMES = {number: name for name, number in ARDUPLANE_MODES.items()}
_GUIDED_MODES = {"AUTO", "RTL", "LOITER", "TAKEOFF", "GUIDED"}
_LIFE_COMMANDS = (
    mavlink2.MAV_CMD_NAV_WAYPOINT,
    mavlink2.MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
)
# A flood of datagrams is read in batches, with simulation steps between them.
MAX_DATAGRAMS_PER_WAKE = 200
# Timers closer together than this are batched, so a vehicle at high speed-up wakes at most
# ~100 times a second instead of once per simulation step.
MIN_WAKE_S = 0.01
# Catch-up is bounded per wake so the socket is served even when the CPU cannot keep up.
MAX_STEPS_PER_WAKE = 2000
MAV_CMD_NAV_WAYPOINT = mavlink2.MAV_CMD_NAV_WAYPOINT  # 16
MAV_CMD_NAV_LOITER_UNLIM = mavlink2.MAV_CMD_NAV_LOITER_UNLIM  # 17
# SET_MESSAGE_INTERVAL: no stream faster than STREAM_RATE_FACTOR x its configured rate (or x the
# default rate, for a stream configured off) nor than MAX_STREAM_WALL_HZ of wall time, whichever
# is lower; never below the configured rate itself, and never faster than every
# MIN_STREAM_INTERVAL_S simulated seconds.
MAX_POSITION_WALL_INTERVAL_S = 1.0  # positions at least once a second of wall time, whatever is asked
MIN_STREAM_INTERVAL_S = 0.01
STREAM_RATE_FACTOR = 4.0
MAX_STREAM_WALL_HZ = 50.0
DEFAULT_STREAM_HZ = 5.0
UINT64_MAX = (1 << 64) - 1
# Parameters (the parameter protocol; every one MAV_PARAM_TYPE_REAL32): id -> VehicleConfig field.
# An id is the command-line option in capitals, units kept, within MAVLink's 16 characters.
PARAMS = (
    ("AIRSPEED_M_S", "airspeed_m_s"),
    ("TURN_RATE_DEG_S", "max_turn_rate_deg_s"),
    ("ACCEPT_RADIUS_M", "acceptance_radius_m"),
    ("POSITION_RATE_HZ", "position_rate_hz"),
    ("ATTITUDE_RATE_HZ", "attitude_rate_hz"),
)
# With --conventions ardupilot, ArduPlane's names follow (ROLL_LIMIT_DEG stands for the turn rate; FENCE_ENABLE 0 / 1).
ARDUPILOT_PARAMS = (
    ("AIRSPEED_CRUISE", "airspeed_m_s"),
    ("ROLL_LIMIT_DEG", "roll_limit_deg"),
    ("WP_RADIUS", "acceptance_radius_m"),
    ("FENCE_ENABLE", "fence_enable"),
)
PARAM_LIST_INTERVAL_S = 0.02  # PARAM_REQUEST_LIST: one PARAM_VALUE per this many wall seconds, not a burst
_PARAM_MESSAGES = {"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"}
_WARNING = mavlink2.MAV_SEVERITY_WARNING

Address = tuple[str, int]
# Linux reports "port unreachable" for a peer whose socket closed (a ground station that exited) in
# the socket's error queue; the vehicle reads it to release that peer at once (elsewhere: timeouts only).
_LINUX = sys.platform.startswith("linux")
_IP_RECVERR = 11  # <linux/in.h>; Python's socket module does not name it
_MSG_ERRQUEUE = 0x2000
# Writes (`_may_write`): mission messages that change the mission, its current item or an upload ...
_MISSION_WRITES = {"MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT"}
# ... and commands. (MISSION_ITEM / MISSION_ACK count only from the upload's partner: MissionServer.)
_WRITE_COMMANDS = {
    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
    mavlink2.MAV_CMD_MISSION_START,
    mavlink2.MAV_CMD_DO_FENCE_ENABLE,
}
_LIFE_WRITE_COMMANDS = {
    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink2.MAV_CMD_DO_SET_MODE,
    mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
}

_REQUESTABLE = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT,
    mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
}


@dataclass
class VehicleConfig:
    """Everything one vehicle needs; `validate()` raises VehicleConfigError naming the option."""

    sysid: int = 1
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT_BASE
    out: str | None = None
    lat_deg: float = -35.363262
    lon_deg: float = 149.165237
    heading_deg: float = 0.0
    altitude_m: float = 120.0
    airspeed_m_s: float = AIRSPEED_M_S
    max_turn_rate_deg_s: float = MAX_TURN_RATE_DEG_S
    acceptance_radius_m: float | None = None
    climb_rate_m_s: float = 5.0
    sim_rate_hz: float = 50.0
    speedup: float = 1.0
    position_rate_hz: float = 5.0
    attitude_rate_hz: float = 5.0
    max_wall_rate_hz: float = MAX_TELEMETRY_WALL_HZ  # each telemetry stream at most this often per wall second
    duration_s: float | None = None
    max_mission_items: int = 1000
    mission_item_timeout_s: float = 1.5
    mission_retries: int = 5
    wait_for_gcs: bool = False  # hold the clock until the first MAVLink frame (a planner starting many vehicles)
    uid: int = 0  # AUTOPILOT_VERSION.uid: lets a planner check that whoever answers is the vehicle it started
    signing_key: str | None = None  # a key file: sign what is sent, refuse what is not signed with it
    gcs_writes: str = "owner"  # "owner": only the owner writes; "any": any ground station (stock autopilots)
    start: str = "air"  # "air": born flying, armed (as before); "ground": standing, disarmed, MANUAL
    conventions: str = "generic"  # "ardupilot": item 0 is home, ArduPlane's modes and parameter names

    def validate(self) -> VehicleConfig:
        def need(ok: bool, option: str, text: str) -> None:
            if not ok:
                raise VehicleConfigError(f"{option} {text}")

        need(1 <= self.sysid <= 255, "--sysid", f"{self.sysid} is outside 1..255")
        need(0 <= self.port <= 65535, "--port", f"{self.port} is outside 0..65535 (0 = chosen by the OS)")
        need(0 <= self.uid <= UINT64_MAX, "--uid", f"{self.uid} is outside 0..{UINT64_MAX} (uint64)")
        need(
            math.isfinite(self.lat_deg) and -89.0 <= self.lat_deg <= 89.0,
            "--lat",
            f"{self.lat_deg} is outside [-89, 89]",
        )
        need(
            math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0,
            "--lon",
            f"{self.lon_deg} is outside [-180, 180]",
        )
        need(math.isfinite(self.heading_deg), "--heading-deg", f"{self.heading_deg} is not a number")
        need(
            math.isfinite(self.altitude_m) and -500.0 <= self.altitude_m <= 20000.0,
            "--altitude-m",
            f"{self.altitude_m} is outside [-500, 20000]",
        )
        need(
            math.isfinite(self.airspeed_m_s) and 0.0 < self.airspeed_m_s <= 400.0,
            "--airspeed-m-s",
            f"{self.airspeed_m_s} must be in (0, 400]",
        )
        need(
            math.isfinite(self.max_turn_rate_deg_s) and 0.0 < self.max_turn_rate_deg_s <= 360.0,
            "--max-turn-rate-deg-s",
            f"{self.max_turn_rate_deg_s} must be in (0, 360]",
        )
        need(
            self.acceptance_radius_m is None
            or (math.isfinite(self.acceptance_radius_m) and self.acceptance_radius_m > 0),
            "--acceptance-radius-m",
            f"{self.acceptance_radius_m} must be > 0",
        )
        need(
            math.isfinite(self.sim_rate_hz) and 1.0 <= self.sim_rate_hz <= 1000.0,
            "--sim-rate-hz",
            f"{self.sim_rate_hz} must be in [1, 1000]",
        )
        need(
            math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0,
            "--speedup",
            f"{self.speedup} must be in (0, 1000]",
        )
        need(
            math.isfinite(self.position_rate_hz) and 0.0 <= self.position_rate_hz <= 100.0,
            "--position-rate-hz",
            f"{self.position_rate_hz} must be in [0, 100]",
        )
        need(
            math.isfinite(self.attitude_rate_hz) and 0.0 <= self.attitude_rate_hz <= 100.0,
            "--attitude-rate-hz",
            f"{self.attitude_rate_hz} must be in [0, 100]",
        )
        need(
            math.isfinite(self.max_wall_rate_hz) and 0.0 < self.max_wall_rate_hz <= 1e6,
            "--max-wall-rate-hz",
            f"{self.max_wall_rate_hz} must be in (0, 1e6]",
        )
        need(
            math.isfinite(self.mission_item_timeout_s) and 0.01 <= self.mission_item_timeout_s <= 60.0,
            "--mission-item-timeout-s",
            f"{self.mission_item_timeout_s} must be in [0.01, 60]",
        )
        need(
            self.gcs_writes in GCS_WRITES, "--gcs-writes", f"{self.gcs_writes!r} is not one of {', '.join(GCS_WRITES)}"
        )
        need(self.start in STARTS, "--start", f"{self.start!r} is not one of {', '.join(STARTS)}")
        need(
            self.conventions in CONVENTIONS,
            "--conventions",
            f"{self.conventions!r} is not one of {', '.join(CONVENTIONS)}",
        )
        need(0 <= self.mission_retries <= 100, "--mission-retries", f"{self.mission_retries} must be in 0..100")
        need(
            self.duration_s is None or (math.isfinite(self.duration_s) and self.duration_s > 0),
            "--duration-s",
            f"{self.duration_s} must be > 0",
        )
        if self.out is not None:
            try:
                endpoint = parse_endpoint(self.out)
            except LinkError as exc:
                raise VehicleConfigError(f"--out {exc}") from None
            need(
                endpoint.transport == "udp",
                "--out",
                f"{self.out!r}: the vehicle speaks UDP only (udp:, udpout:, udpin: H:P)",
            )
        return self

    @property
    def autopilot_life(self) -> bool:
        """Arming, modes, takeoff and landing (the module docstring): --start ground or ardupilot conventions."""
        return self.start == "ground" or self.conventions == "ardupilot"

    @property
    def effective_acceptance_radius_m(self) -> float:
        if self.acceptance_radius_m is not None:
            return self.acceptance_radius_m
        return default_acceptance_radius_m(self.airspeed_m_s, self.max_turn_rate_deg_s)


def _out_address(url: str) -> tuple[str, int]:
    """--out accepts udp:H:P, udpout:H:P, udpin:H:P and their :// forms: all mean 'send there'."""
    endpoint = parse_endpoint(url)
    return socket.gethostbyname(endpoint.host), endpoint.port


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


class SimVehicle:
    """The vehicle process body; `run()` loops until duration_s (wall) or SIGINT / SIGTERM."""

    def __init__(self, config: VehicleConfig) -> None:
        self.config = config.validate()
        c = self.config
        self.codec = new_codec(c.sysid, COMPONENT_ID)  # encodes what we send (`_encode`)
        self._rx_codec = new_codec(0, 0)  # decodes what we receive (`_decode`); never holds the key
        # Signing: the key's state (timestamps, streams) is kept beside it, per sysid (mission_io.signing).
        self.signing = Signing.from_key_file(c.signing_key, sysid=c.sysid) if c.signing_key else None
        self.life = c.autopilot_life  # arming, modes, takeoff, landing (the module docstring)
        ardupilot = c.conventions == "ardupilot"
        self.server = MissionServer(
            c.sysid,
            COMPONENT_ID,
            item_timeout_s=c.mission_item_timeout_s,
            retries=c.mission_retries,
            max_items=c.max_mission_items,
            fence=True,
            commands=_LIFE_COMMANDS
            if self.life
            else (mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_LOITER_UNLIM),
            home_item=(lambda: home_item(c.lat_deg, c.lon_deg, 0.0)) if ardupilot else None,
            keep_current=ardupilot,
        )
        self.home = Georef(c.lat_deg, c.lon_deg, 1.0, c.altitude_m)
        self.dt_s = 1.0 / c.sim_rate_hz
        ground = c.start == "ground"
        self.flight = Flight(
            State(0.0, 0.0, compass_deg_to_theta(c.heading_deg)),
            0.0 if ground else c.altitude_m,
            airspeed_m_s=c.airspeed_m_s,
            max_turn_rate_rad_s=math.radians(c.max_turn_rate_deg_s),
            acceptance_radius_m=c.effective_acceptance_radius_m,
            climb_rate_m_s=c.climb_rate_m_s,
            dt_s=self.dt_s,
            phase="ground" if ground else "air",
        )
        self.params = PARAMS + ARDUPILOT_PARAMS if ardupilot else PARAMS
        self.armed = not ground
        self.mode = "MANUAL" if ground else "AUTO"
        self._life_changed = False  # a mode or arming change: one HEARTBEAT at once
        # Geofence (the module docstring): its polygons / circles in local metres, and the breach state.
        self.fence_enabled = False
        self._fence_version = -1
        self._fence_shapes: list[tuple[bool, list[tuple[float, float]] | tuple[float, float, float]]] = []
        self.breached = False
        self.breach_count = 0
        self._breach_time_ms = 0
        self.steps = 0
        self.bad_frames = 0
        self.max_lag_s = 0.0
        self.position_interval_s = self.position_interval(self.stream_interval_s(c.position_rate_hz))
        self.attitude_interval_s = self.stream_interval_s(c.attitude_rate_hz)
        self._next_position_s = 0.0
        self._next_attitude_s = 0.0
        self._param_queue: list[tuple[Address | None, int]] = []  # PARAM_REQUEST_LIST answers still to send
        self._next_param_s = 0.0  # wall
        self._mission_version = -1
        try:
            self._fixed_peer = _out_address(c.out) if c.out else None
        except OSError as exc:
            raise VehicleConfigError(f"--out {c.out}: cannot resolve: {exc}") from None
        self._running = True
        self._wall0 = time.monotonic()
        # Peers (the module docstring): one owner, watchers up to the bound, newcomers beyond it refused.
        self._owner_addr: Address | None = self._fixed_peer  # --out: that ground station owns the vehicle
        self._owner_id: tuple[int, int] | None = None  # (sysid, compid), pinned by its first frame
        self._owner_heard_s = self._wall0
        self._watchers: dict[Address, float] = {}  # address -> when last heard (wall)
        self._send_to: list[Address] = []
        self._update_send_to()
        self.contacted = False  # a valid MAVLink frame was heard from someone
        self.owner_changes = 0
        self.refused_frames = 0  # frames from newcomers refused because the peer list was full
        self.denied_writes = 0  # writes refused because the sender may not write
        self._refused_since_report = 0
        self._refusal_reported_s = -math.inf
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # A burst from a ground station (or a fuzzer) must not drop the frames behind it.
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind((c.host, c.port))
        except OSError as exc:
            self.sock.close()
            raise VehicleConfigError(f"--port cannot bind UDP {c.host}:{c.port}: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        self._port_reports = _LINUX and self.signing is None  # an unsigned ICMP report never ends a signed owner
        if self._port_reports:
            try:
                self.sock.setsockopt(socket.IPPROTO_IP, _IP_RECVERR, 1)
            except OSError:
                pass
        self.port: int = self.sock.getsockname()[1]  # the port bound (the OS's choice for --port 0)

    def listening_line(self) -> str:
        """The one stdout line a launcher waits for (sim_vehicle.launch reads it)."""
        return f"sim_vehicle: sysid {self.config.sysid} listening on udp {self.config.host}:{self.port}"

    # -- time ------------------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        return self.steps * self.dt_s

    def _time_boot_ms(self) -> int:
        return round(self.sim_time_s * 1000.0) & 0xFFFFFFFF

    # -- sending ---------------------------------------------------------------------------

    def _encode(self, msg: mavlink2.MAVLink_message) -> bytes:
        """One message -> its MAVLink 2 frame, signed when the vehicle has a key."""
        if self.signing is not None:
            self.signing.stamp(self.codec)
        raw = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        return raw

    def send(self, msg: mavlink2.MAVLink_message, to: Address | None = None) -> None:
        """To one address (a reply to its sender), or with `to` None to every peer (telemetry)."""
        raw = self._encode(msg)
        for addr in self._send_to if to is None else (to,):
            for _ in range(2):
                try:
                    self.sock.sendto(raw, addr)
                except ConnectionRefusedError:
                    continue  # a pending port-unreachable report (some peer's), not this frame's fate: again
                except OSError:
                    pass  # UDP: a peer that went away is a lost frame, never a reason to stop flying
                break

    def _reply(self, msgs: list[mavlink2.MAVLink_message], to: Address | None) -> None:
        """Answers go to their asker only (an ACK for one ground station must not reach another that
        uses the same sysid); MISSION_CURRENT, the vehicle's state, goes to every peer."""
        for msg in msgs:
            self.send(msg, None if msg.get_type() == "MISSION_CURRENT" else to)

    def latlon(self) -> tuple[float, float]:
        return self.home.xy_m_to_latlon(self.flight.state.x_m, -self.flight.state.y_m)

    @property
    def ready(self) -> bool:
        """Ready to arm (GPS fix, home known): at once in the air, PREARM_S after a ground start."""
        return self.config.start == "air" or self.sim_time_s >= PREARM_S

    def heartbeat(self) -> mavlink2.MAVLink_message:
        if not self.life:
            base_mode = (
                mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
                | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            )
            return mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, base_mode, 0, mavlink2.MAV_STATE_ACTIVE, 3
            )
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == "AUTO":
            base_mode |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        if self.mode in _GUIDED_MODES:
            base_mode |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        ardupilot = self.config.conventions == "ardupilot"
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_FIXED_WING,
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA if ardupilot else mavlink2.MAV_AUTOPILOT_GENERIC,
            base_mode,
            ARDUPLANE_MODES[self.mode] if ardupilot else 0,
            mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY,
            3,
        )

    def global_position_int(self) -> mavlink2.MAVLink_message:
        lat, lon = self.latlon() if self.ready else (0.0, 0.0)  # no origin yet: ArduPlane sends 0, 0
        return position_message(self.flight, lat, lon, self._time_boot_ms())

    def gps_raw_int(self) -> mavlink2.MAVLink_message:
        """GPS_RAW_INT (autopilot life): a 3D fix once ready, none (fix_type 0, lat/lon 0) before."""
        f, ready = self.flight, self.ready
        lat, lon = self.latlon() if ready else (0.0, 0.0)
        return mavlink2.MAVLink_gps_raw_int_message(
            round(self.sim_time_s * 1e6),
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

    def fence_status(self) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_fence_status_message(
            int(self.breached),
            min(self.breach_count, 65535),
            mavlink2.FENCE_BREACH_BOUNDARY if self.breached else mavlink2.FENCE_BREACH_NONE,
            self._breach_time_ms,
            mavlink2.FENCE_MITIGATE_NONE,
        )

    def attitude(self) -> mavlink2.MAVLink_message:
        yaw = math.radians(theta_to_compass_deg(self.flight.state.theta_rad))
        yaw = yaw - 2 * math.pi if yaw > math.pi else yaw
        # Compass yaw turns clockwise, Eq. 4 theta counter-clockwise: a left turn is negative yaw rate.
        yaw_rate = -self.flight.turn_rate_rad_s
        roll = math.atan(self.config.airspeed_m_s * yaw_rate / GRAVITY_M_S2)
        return mavlink2.MAVLink_attitude_message(self._time_boot_ms(), roll, 0.0, yaw, 0.0, 0.0, yaw_rate)

    def sys_status(self) -> mavlink2.MAVLink_message:
        present = health = 0
        if self.life:  # as ArduPilot: the pre-arm check is present and enabled, healthy once ready
            present = mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
            health = present if self.ready else 0
        enabled = present
        if self.server.fence:
            present |= mavlink2.MAV_SYS_STATUS_GEOFENCE
            enabled |= mavlink2.MAV_SYS_STATUS_GEOFENCE if self.fence_enabled else 0
            health |= 0 if self.breached else mavlink2.MAV_SYS_STATUS_GEOFENCE
        return mavlink2.MAVLink_sys_status_message(
            present, enabled, health, 0, 12600, -1, -1, 0, min(self.bad_frames, 65535), 0, 0, 0, 0
        )

    def autopilot_version(self) -> mavlink2.MAVLink_message:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        )
        return mavlink2.MAVLink_autopilot_version_message(
            caps, 0x00010000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.config.uid
        )

    def statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)

    def home_position(self) -> mavlink2.MAVLink_message:
        c = self.config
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

    def _message_by_id(self, msg_id: int) -> mavlink2.MAVLink_message:
        return {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: self.server.mission_current,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
        }[msg_id]()

    # -- receiving -------------------------------------------------------------------------

    def _update_send_to(self) -> None:
        targets = [] if self._owner_addr is None else [self._owner_addr]
        targets += [a for a in self._watchers if a != self._owner_addr]
        if self._fixed_peer is not None and self._fixed_peer not in targets:
            targets.append(self._fixed_peer)  # --out is always sent to, as SITL's, owner or not
        self._send_to = targets

    @property
    def owner(self) -> tuple[Address, tuple[int, int] | None] | None:
        """(address, (sysid, compid)) of the owner ground station; None before anyone spoke."""
        return None if self._owner_addr is None else (self._owner_addr, self._owner_id)

    @property
    def watchers(self) -> list[Address]:
        return list(self._watchers)

    def _set_owner(self, addr: Address, ident: tuple[int, int], now_s: float) -> None:
        old, silent_s = self._owner_addr, now_s - self._owner_heard_s
        self._owner_addr, self._owner_id, self._owner_heard_s = addr, ident, now_s
        self._watchers.pop(addr, None)
        if old is None:
            return
        self.owner_changes += 1
        if old != addr and len(self._watchers) < MAX_PEERS - 1:
            self._watchers[old] = now_s - silent_s  # it may still listen: it watches, first to give way
        # An upload of the old owner still open must not hold off the new one.
        partner = self.server.transfer_source  # read first: the cancel ends the transfer
        self._reply(self.server.cancel_upload(), partner)
        print(
            f"sim_vehicle: sysid {self.config.sysid}: owner {old[0]}:{old[1]} silent {silent_s:.1f} s, "
            f"now owned by {addr[0]}:{addr[1]} (sysid {ident[0]}, compid {ident[1]})",
            file=sys.stderr,
            flush=True,
        )

    def _admit(self, addr: Address, msg: mavlink2.MAVLink_message, now_s: float) -> bool | None:
        """Peer bookkeeping for one accepted frame -> True from the owner, False from a watcher (or
        another system behind the owner's address), None refused (a newcomer when the list is full)."""
        ident = (msg.get_srcSystem(), msg.get_srcComponent())
        self.contacted = True
        if addr == self._owner_addr and self._owner_id in (None, ident):
            self._owner_id, self._owner_heard_s = ident, now_s  # None: the --out ground station's first frame
            return True
        if self._owner_addr is None or now_s - self._owner_heard_s > OWNER_TIMEOUT_S:
            self._set_owner(addr, ident, now_s)
            self._update_send_to()
            return True
        if addr == self._owner_addr:
            return False  # another system behind the owner's address (a router): it reads, it hears all
        if addr not in self._watchers and len(self._watchers) >= MAX_PEERS - 1:
            for silent in [a for a, heard in self._watchers.items() if now_s - heard > PEER_TIMEOUT_S]:
                del self._watchers[silent]
            if len(self._watchers) >= MAX_PEERS - 1:
                self._refuse(addr, now_s)
                return None
        if addr not in self._watchers:
            self._watchers[addr] = now_s
            self._update_send_to()
        self._watchers[addr] = now_s
        return False

    def _refuse(self, addr: Address, now_s: float) -> None:
        self.refused_frames += 1
        self._refused_since_report += 1
        if now_s - self._refusal_reported_s < REFUSAL_REPORT_S:
            return
        text = f"peer list full: refused {self._refused_since_report} frames, e.g. from {addr[0]}:{addr[1]}"
        print(f"sim_vehicle: sysid {self.config.sysid}: {text}", file=sys.stderr, flush=True)
        self.send(self.statustext(text, _WARNING))
        self._refusal_reported_s, self._refused_since_report = now_s, 0

    def _decode(self, data: bytes) -> tuple[list[mavlink2.MAVLink_message], int]:
        """One datagram -> (good messages, bad frames) (where a signing codec would go)."""
        return parse_datagram(self._rx_codec, data)

    def _accept(self, msg: mavlink2.MAVLink_message, addr: Address) -> bool:
        """The check on each received frame before anything else sees it. With a key, only frames
        signed with it and new get past (mission_io.signing; counted in signing.rejected). Our own
        sysid is an echo or a clash, never a ground station."""
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return False  # an id outside the dialect has no CRC to check: never a peer, never dispatched
        if self.signing is not None and self.signing.check(msg) is not None:
            return False
        return msg.get_srcSystem() != self.config.sysid

    def _read_port_closed(self, now_s: float) -> None:
        """Drain the socket's error queue (Linux): a peer whose port is closed is gone at once."""
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                _, ancillary, _, addr = self.sock.recvmsg(1, 512, _MSG_ERRQUEUE)
            except OSError:
                return
            refused = any(
                len(data) >= 4 and int.from_bytes(data[:4], sys.byteorder) == errno.ECONNREFUSED
                for _, _, data in ancillary
            )
            if refused and isinstance(addr, tuple):
                self._peer_gone((addr[0], addr[1]), now_s)

    def _peer_gone(self, addr: Address, now_s: float) -> None:
        if self._watchers.pop(addr, None) is not None:
            self._update_send_to()
        if addr != self._owner_addr:
            return
        self._owner_addr, self._owner_id = None, None  # the next sender of valid MAVLink owns the vehicle
        self.owner_changes += 1
        self._reply(self.server.cancel_upload(), None)  # its partner is gone: nobody to tell but the watchers
        self._update_send_to()
        print(
            f"sim_vehicle: sysid {self.config.sysid}: owner {addr[0]}:{addr[1]} closed its port; "
            "the next ground station heard owns the vehicle",
            file=sys.stderr,
            flush=True,
        )

    def _receive(self, now_s: float) -> None:
        if self._port_reports:
            self._read_port_closed(now_s)
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # a port-unreachable report (read above); datagrams may follow
                continue
            except OSError:
                return
            msgs, bad = self._decode(data)
            self.bad_frames += bad
            for msg in msgs:
                if not self._accept(msg, addr):
                    continue
                owner = self._admit(addr, msg, now_s)
                if owner is None:
                    continue
                try:
                    self._dispatch(msg, now_s, addr, owner)
                except Exception:  # a message pymavlink decoded but we cannot use must not stop the flight
                    self.bad_frames += 1

    def _may_write(self, msg: mavlink2.MAVLink_message, addr: Address | None, owner: bool) -> bool:
        """Mission writes, current-item changes and stream intervals: while an upload is open only
        its partner; otherwise the owner (gcs_writes "owner") or anyone ("any")."""
        if self.server.receiving:
            return (addr, msg.get_srcSystem(), msg.get_srcComponent()) == (
                self.server.transfer_source,
                *self.server.transfer_partner,
            )
        return owner or self.config.gcs_writes == "any"

    def _dispatch(
        self, msg: mavlink2.MAVLink_message, now_s: float, addr: Address | None = None, owner: bool = True
    ) -> None:
        """One accepted frame from `addr` (None: in-process, as the owner)."""
        if msg.get_srcSystem() == self.config.sysid:
            return
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg, addr, owner)
            return
        if kind in _PARAM_MESSAGES:
            self._on_param(msg, addr, owner)
            return
        if kind == "SET_MODE":
            self._on_set_mode(msg, addr, owner)
            return
        if kind in _MISSION_WRITES and not self._may_write(msg, addr, owner):
            self._reply(self._write_refusal(msg), addr)
            return
        self._reply(self.server.handle(msg, now_s, addr), addr)
        self._sync_mission()

    def _write_refusal(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        """What a sender that may not write gets: MISSION_ACK DENIED (MISSION_COUNT, MISSION_CLEAR_ALL;
        mavlink.io's answer to a busy vehicle), or, for MISSION_SET_CURRENT (which has no ACK), the
        unchanged MISSION_CURRENT and a STATUSTEXT."""
        if not _addressed_to(msg, self.config.sysid, COMPONENT_ID):
            return []
        self.denied_writes += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_SET_CURRENT":
            return [
                self.server.mission_current(),
                self.statustext("Mission set current denied: not the owner", _WARNING),
            ]
        return [mavlink2.MAVLink_mission_ack_message(*src, mavlink2.MAV_MISSION_DENIED, msg.mission_type)]

    def _on_command(self, msg: mavlink2.MAVLink_message, addr: Address | None = None, owner: bool = True) -> None:
        if msg.target_system not in (0, self.config.sysid) or msg.target_component not in (0, COMPONENT_ID):
            return
        replies: list[mavlink2.MAVLink_message] = []
        command = msg.command
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1)
            if msg_id in _REQUESTABLE:
                result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self._message_by_id(msg_id)]
        elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self.autopilot_version()]
        elif command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self.home_position()]
        elif (command in _WRITE_COMMANDS or self.life and command in _LIFE_WRITE_COMMANDS) and not self._may_write(
            msg, addr, owner
        ):
            self.denied_writes += 1
            result = mavlink2.MAV_RESULT_DENIED
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(msg.param1), msg.param2)
        elif command == mavlink2.MAV_CMD_DO_FENCE_ENABLE:
            result = self._enable_fence(msg.param1)
        elif self.life and command in _LIFE_WRITE_COMMANDS | {mavlink2.MAV_CMD_MISSION_START}:
            result, replies = self._life_command(command, msg.param1, msg.param2)
        elif command in (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink2.MAV_CMD_MISSION_START):
            result, replies = self._set_current(command, msg.param1)
        if (
            command == mavlink2.MAV_CMD_REQUEST_MESSAGE
            and int(msg.param1) == mavlink2.MAVLINK_MSG_ID_HOME_POSITION
            or (command == mavlink2.MAV_CMD_GET_HOME_POSITION)
        ):
            if not self.ready:  # no home before the GPS fix
                result, replies = mavlink2.MAV_RESULT_FAILED, []
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._reply([ack, *replies], addr)
        self._send_life_heartbeat()

    # -- the autopilot's life: arming, modes (the module docstring) --------------------------

    def _life_command(self, command: int, param1: float, param2: float) -> tuple[int, list[mavlink2.MAVLink_message]]:
        """ARM_DISARM, DO_SET_MODE, NAV_RETURN_TO_LAUNCH, MISSION_START -> (MAV_RESULT, messages after the ACK)."""
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(param1)
        if command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode("RTL")
        if command == mavlink2.MAV_CMD_MISSION_START:
            if self.mode == "AUTO":
                return mavlink2.MAV_RESULT_ACCEPTED, []  # a repeated start changes nothing
            replies: list[mavlink2.MAVLink_message] = []
            if math.isfinite(param1) and int(param1) > 0:
                result, replies = self._set_current(mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, param1)
                if result != mavlink2.MAV_RESULT_ACCEPTED:
                    return result, replies
            result, more = self._set_mode("AUTO")
            return result, replies + more
        return self._set_mode_from(param1, param2)

    def _set_mode_from(self, base_mode: float, custom_mode: float) -> tuple[int, list[mavlink2.MAVLink_message]]:
        """DO_SET_MODE's param1 / param2, SET_MODE's base_mode / custom_mode -> (MAV_RESULT, messages)."""
        if not (math.isfinite(base_mode) and math.isfinite(custom_mode)):
            return mavlink2.MAV_RESULT_FAILED, []
        if int(base_mode) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            name = _MODE_NAMES.get(int(custom_mode))
            if name is None:
                return mavlink2.MAV_RESULT_FAILED, [self.statustext(f"Unknown mode {int(custom_mode)}", _WARNING)]
            return self._set_mode(name)
        if int(base_mode) & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED:
            return self._set_mode("AUTO")
        return mavlink2.MAV_RESULT_UNSUPPORTED, []

    def _set_mode(self, name: str) -> tuple[int, list[mavlink2.MAVLink_message]]:
        if name == self.mode:
            return mavlink2.MAV_RESULT_ACCEPTED, []
        self.mode, self._life_changed = name, True
        f = self.flight
        if not f.on_ground:
            if name == "RTL":
                f.hold_orbit(0.0, 0.0)
            elif name in ("LOITER", "GUIDED"):
                f.hold_orbit(f.state.x_m, f.state.y_m)
            elif name == "AUTO":
                f.phase = "air" if f.phase in ("land", "flare") else f.phase
        return mavlink2.MAV_RESULT_ACCEPTED, [self.statustext(f"Mode {name}")]

    def _arm(self, param1: float) -> tuple[int, list[mavlink2.MAVLink_message]]:
        if param1 == 1.0:
            if self.armed:
                return mavlink2.MAV_RESULT_ACCEPTED, []
            if not self.ready:
                text = "PreArm: AHRS: waiting for home"
                return mavlink2.MAV_RESULT_FAILED, [self.statustext(text, mavlink2.MAV_SEVERITY_CRITICAL)]
            self.armed, self._life_changed = True, True
            return mavlink2.MAV_RESULT_ACCEPTED, [self.statustext("Arming motors")]
        if param1 == 0.0:
            if not self.armed:
                return mavlink2.MAV_RESULT_ACCEPTED, []
            if not self.flight.on_ground:
                return mavlink2.MAV_RESULT_FAILED, [self.statustext("Disarm refused: flying", _WARNING)]
            self._disarm()
            return mavlink2.MAV_RESULT_ACCEPTED, [self.statustext("Disarming motors")]
        return mavlink2.MAV_RESULT_FAILED, []

    def _disarm(self) -> None:
        self.armed, self._life_changed = False, True
        self.flight.step_still()

    def _send_life_heartbeat(self) -> None:
        if self._life_changed:
            self._life_changed = False
            self.send(self.heartbeat())

    def _on_set_mode(self, msg: mavlink2.MAVLink_message, addr: Address | None, owner: bool) -> None:
        """The SET_MODE message (autopilot life): as DO_SET_MODE, answered as ArduPilot does (COMMAND_ACK 11)."""
        if not self.life or msg.target_system != self.config.sysid:
            return
        if not self._may_write(msg, addr, owner):
            self.denied_writes += 1
            result, replies = mavlink2.MAV_RESULT_DENIED, []
        else:
            result, replies = self._set_mode_from(msg.base_mode, msg.custom_mode)
        ack = mavlink2.MAVLink_command_ack_message(
            mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self._reply([ack, *replies], addr)
        self._send_life_heartbeat()

    # -- the geofence ----------------------------------------------------------------------

    def _enable_fence(self, param1: float) -> int:
        if param1 not in (0.0, 1.0):
            return mavlink2.MAV_RESULT_FAILED
        self.fence_enabled = param1 == 1.0
        return mavlink2.MAV_RESULT_ACCEPTED

    def _fence_shapes_now(self) -> list:
        """The fence's polygons and circles in local metres (x east, y north), worked out once per upload."""
        if self._fence_version != self.server.fence_version:
            self._fence_version = self.server.fence_version
            items = list(self.server.fence)
            shapes: list = []
            if fence_problem(items) is None:
                for inclusion, vertices in fence_polygons(items):
                    local = [self.home.latlon_to_xy_m(lat, lon) for lat, lon in vertices]
                    shapes.append((inclusion, [(east, -south) for east, south in local]))
                for inclusion, lat, lon, radius_m in fence_circles(items):
                    east, south = self.home.latlon_to_xy_m(lat, lon)
                    shapes.append((inclusion, (east, -south, radius_m)))
            self._fence_shapes = shapes
        return self._fence_shapes

    def _outside_fence(self) -> bool:
        x, y = self.flight.state.x_m, self.flight.state.y_m
        for inclusion, shape in self._fence_shapes_now():
            if isinstance(shape, tuple):
                inside = math.hypot(x - shape[0], y - shape[1]) <= shape[2]
            else:
                inside = _inside_polygon(x, y, shape)
            if inside != inclusion:
                return True
        return False

    def _check_fence(self) -> None:
        """One breach check per step while the fence is on and the vehicle airborne."""
        if not self.fence_enabled or self.flight.on_ground or not self.server.fence:
            self.breached = False
            return
        breached = self._outside_fence()
        if breached and not self.breached:
            self.breach_count += 1
            self._breach_time_ms = self._time_boot_ms()
            self.send(self.statustext("Fence breached", mavlink2.MAV_SEVERITY_CRITICAL))
        self.breached = breached

    # -- parameters ----------------------------------------------------------------------

    def param(self, index: int) -> float:
        attr = self.params[index][1]
        if attr == "roll_limit_deg":
            return _roll_limit_deg(self.config.max_turn_rate_deg_s, self.config.airspeed_m_s)
        if attr == "fence_enable":
            return float(self.fence_enabled)
        return self.flight.acceptance_radius_m if attr == "acceptance_radius_m" else getattr(self.config, attr)

    def param_value(self, index: int) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_param_value_message(
            self.params[index][0].encode("ascii"),
            self.param(index),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(self.params),
            index,
        )

    def _on_param(self, msg: mavlink2.MAVLink_message, addr: Address | None, owner: bool) -> None:
        """PARAM_REQUEST_LIST (answered paced, `run`), PARAM_REQUEST_READ (by index, or by id for index
        -1; an unknown one is ignored, as mavlink.io says) and PARAM_SET (a write: `_may_write`)."""
        if not _addressed_to(msg, self.config.sysid, COMPONENT_ID):
            return
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":  # a repeated request restarts that asker's list
            self._param_queue = [q for q in self._param_queue if q[0] != addr] + [
                (addr, i) for i in range(len(self.params))
            ]
            return
        index = msg.param_index if kind == "PARAM_REQUEST_READ" and msg.param_index != -1 else None
        if index is None:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            name = name.rstrip("\x00")
            index = next((i for i, (n, _) in enumerate(self.params) if n == name), None)
            if index is None:
                if kind == "PARAM_SET":
                    self._reply([self.statustext(f"Param set: no parameter {name[:16]}", _WARNING)], addr)
                return
        if not 0 <= index < len(self.params):
            return
        if kind == "PARAM_REQUEST_READ":
            self._reply([self.param_value(index)], addr)
            return
        if not self._may_write(msg, addr, owner):
            self.denied_writes += 1
            refusal = f"Param set {self.params[index][0]} denied: not the owner"
        else:
            refusal = self._set_param(index, msg.param_value, msg.param_type)
        if refusal is not None:  # as autopilots do: the unchanged value, and why
            self._reply([self.param_value(index), self.statustext(refusal, _WARNING)], addr)
            return
        self.send(self.param_value(index))  # the vehicle's new state: every peer hears it

    def _set_param(self, index: int, value: float, param_type: int) -> str | None:
        """Validate (VehicleConfig's rules) and apply at once -> None, or why the value is refused."""
        name, attr = self.params[index]
        if param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            return f"{name}: type {param_type} refused, REAL32 only"
        if attr == "fence_enable":
            if value not in (0.0, 1.0):
                return f"{name} {value:g}: 0 or 1"
            self.fence_enabled = value == 1.0
            return None
        if attr == "roll_limit_deg":
            if not (math.isfinite(value) and 0.0 < value < 89.0):
                return f"{name} {value:g} must be in (0, 89)"
            attr = "max_turn_rate_deg_s"
            value = math.degrees(GRAVITY_M_S2 * math.tan(math.radians(value)) / self.config.airspeed_m_s)
        if attr == "position_rate_hz" and value == 0:
            return f"{name} 0: positions cannot be off"
        try:
            replace(self.config, **{attr: value}).validate()
        except VehicleConfigError as exc:
            return f"{name} {str(exc).split(' ', 1)[1]}"
        setattr(self.config, attr, value)
        if attr == "airspeed_m_s":
            self.flight.airspeed_m_s = value
        elif attr == "max_turn_rate_deg_s":
            self.flight.max_turn_rate_rad_s = math.radians(value)
        elif attr == "acceptance_radius_m":
            self.flight.acceptance_radius_m = value
        elif attr == "position_rate_hz":
            self.position_interval_s = self.position_interval(self.stream_interval_s(value))
            self._next_position_s = self.sim_time_s
        elif attr == "attitude_rate_hz":
            self.attitude_interval_s, self._next_attitude_s = self.stream_interval_s(value), self.sim_time_s
        if attr != "position_rate_hz" and attr != "attitude_rate_hz":
            self.flight.refit_orbit()  # the circle being flown must stay flyable with the new airspeed / turn rate
        return None

    def _send_param_list(self, now: float) -> None:
        """One queued PARAM_REQUEST_LIST answer per PARAM_LIST_INTERVAL_S of wall time."""
        if self._param_queue and now >= self._next_param_s:
            addr, index = self._param_queue.pop(0)
            self.send(self.param_value(index), addr)
            self._next_param_s = now + PARAM_LIST_INTERVAL_S

    def _set_current(self, command: int, param1: float) -> tuple[int, list[mavlink2.MAVLink_message]]:
        """DO_SET_MISSION_CURRENT / MISSION_START -> (MAV_RESULT, messages to send after the ACK).

        A seq outside the mission: MAV_RESULT_FAILED and a STATUSTEXT (MissionServer.set_current_command)."""
        if not math.isfinite(param1):
            return mavlink2.MAV_RESULT_FAILED, [
                self.statustext(f"Mission seq {param1} rejected: not a number", _WARNING)
            ]
        seq = int(param1)
        if command == mavlink2.MAV_CMD_MISSION_START and seq == 0 and not self.server.items:
            return mavlink2.MAV_RESULT_ACCEPTED, []
        if command == mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT and seq == -1:
            return mavlink2.MAV_RESULT_ACCEPTED, [self.server.mission_current()]  # -1: keep the current item
        result, msgs = self.server.set_current_command(seq)
        return result, list(msgs)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if not math.isfinite(interval_us):
            return mavlink2.MAV_RESULT_DENIED
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            # Heartbeats go out at 1 Hz of wall time, always: ground stations judge liveness by them.
            return mavlink2.MAV_RESULT_ACCEPTED if interval_us in (0.0, 1e6) else mavlink2.MAV_RESULT_DENIED
        defaults = {
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.config.position_rate_hz,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self.config.attitude_rate_hz,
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
            self._next_position_s = self.sim_time_s
        else:
            self.attitude_interval_s = interval_s
            self._next_attitude_s = self.sim_time_s
        return mavlink2.MAV_RESULT_ACCEPTED

    @property
    def wall_floor_s(self) -> float:
        """The shortest interval (simulated s) of any telemetry stream: max_wall_rate_hz of wall time."""
        return self.config.speedup / self.config.max_wall_rate_hz

    def position_interval(self, interval_s: float) -> float:
        """Positions cannot be switched off, nor slowed to nothing: at least one every
        MAX_POSITION_WALL_INTERVAL_S of wall time, whatever interval or rate was asked for."""
        return min(interval_s, MAX_POSITION_WALL_INTERVAL_S * self.config.speedup)

    def stream_interval_s(self, rate_hz: float) -> float:
        """A stream configured at `rate_hz` (simulated; 0 = off) -> its interval, simulated s, capped
        at max_wall_rate_hz of wall time."""
        return max(1.0 / rate_hz, self.wall_floor_s) if rate_hz > 0 else math.inf

    def min_stream_interval_s(self, configured_hz: float) -> float:
        """The shortest interval (simulated s) SET_MESSAGE_INTERVAL may set for a stream configured at
        `configured_hz` (simulated): the rules above MIN_STREAM_INTERVAL_S, within the wall cap."""
        base_s = 1.0 / (configured_hz if configured_hz > 0 else DEFAULT_STREAM_HZ)
        floor_s = max(base_s / STREAM_RATE_FACTOR, self.config.speedup / MAX_STREAM_WALL_HZ, MIN_STREAM_INTERVAL_S)
        return max(min(base_s, floor_s), self.wall_floor_s)

    def _sync_mission(self) -> None:
        if self.server.version == self._mission_version:
            return
        self._mission_version = self.server.version
        targets = mission_targets(list(self.server.items), self.home)
        seq, old = self.server.current_seq, self.flight.targets
        if self.server.keep_current and len(targets) <= seq < len(old):
            # ArduPlane: an upload shorter than the current index changes nothing it flies (it ends that item first)
            targets += old[len(targets) : seq + 1]
        self.flight.set_targets(targets)

    # -- flying ----------------------------------------------------------------------------

    def _update_plan(self) -> None:
        """What to fly whenever the mission or its current item changed (Flight.update_plan)."""
        self._sync_mission()
        orbit = self.flight.update_plan(self._mission_version, self.server.current_seq)
        if orbit is not None:
            lat, lon = self.home.xy_m_to_latlon(orbit.x_m, -orbit.y_m)
            self.send(self.statustext(f"loitering at {lat:.6f},{lon:.6f} r={orbit.radius_m:.0f}m"))

    def _reached(self, reached: tuple[int, bool] | None) -> None:
        if reached is not None:
            seq, waypoint = reached
            self.send(mavlink2.MAVLink_mission_item_reached_message(seq))
            if waypoint:
                self.server.current_seq = seq + 1
            self.send(self.server.mission_current())

    def _step_life(self) -> None:
        """One step with the autopilot life (the module docstring, "Flight by mode")."""
        f, mode = self.flight, self.mode
        self._sync_mission()
        self.steps += 1
        if f.phase == "rollout":  # whatever the mode: it rolls to a stop, then disarms
            if f.step_rollout():
                self._disarm()
                self.send(self.statustext("Land complete"))
                self._send_life_heartbeat()
        elif not self.armed or (f.on_ground and mode not in ("AUTO", "TAKEOFF")):
            f.step_still()
        elif mode == "AUTO":
            self._step_auto()
        elif mode == "TAKEOFF":
            if f.step_takeoff(self.config.altitude_m):
                self._set_mode("LOITER")
                self._send_life_heartbeat()
        elif mode == "MANUAL":
            f.step_straight()
        else:  # RTL, LOITER, GUIDED: the orbit taken when the mode began
            if f.orbit is None or f.orbit.seq is not None:
                f.hold_orbit(*((0.0, 0.0) if mode == "RTL" else (f.state.x_m, f.state.y_m)))
            f.step(self.server.current_seq)

    def _step_auto(self) -> None:
        f, seq = self.flight, self.server.current_seq
        target = f.targets[seq] if seq < len(f.targets) else None
        command = None if target is None else target.command
        if command == MAV_CMD_NAV_TAKEOFF:
            if f.step_takeoff(target.z_m, target.param1):
                self._reached((seq, True))
        elif f.on_ground:
            f.step_still()  # AUTO on the ground flies nothing but a takeoff
        elif command == MAV_CMD_NAV_LAND:
            if f.step_land(target):
                self._reached((seq, True))
        else:
            self._update_plan()
            self._reached(f.step(seq))

    def _step(self) -> None:
        if self.life:
            self._step_life()
        else:
            self._update_plan()
            self.steps += 1
            self._reached(self.flight.step(self.server.current_seq))
        self._check_fence()
        t = self.sim_time_s
        if t >= self._next_position_s:
            self.send(self.global_position_int())
            if self.life:
                self.send(self.gps_raw_int())
            self._next_position_s = max(self._next_position_s + self.position_interval_s, t - self.position_interval_s)
        if t >= self._next_attitude_s:
            self.send(self.attitude())
            self._next_attitude_s = max(self._next_attitude_s + self.attitude_interval_s, t - self.attitude_interval_s)

    def stop(self, *_args: object) -> None:
        self._running = False

    def _wait_for_gcs(self) -> None:
        """Block until someone speaks MAVLink to us, so a vehicle does not fly off before its planner is there.
        With --out, heartbeats go there meanwhile (1 Hz), so a listening planner (udpin) hears us first."""
        next_beat = 0.0
        while self._running and not self.contacted:
            now = time.monotonic()
            if self._fixed_peer is not None and now >= next_beat:
                self.send(self.heartbeat())
                next_beat = now + 1.0
            ready, _, _ = select.select([self.sock], [], [], 0.1)
            if ready:
                self._receive(time.monotonic())

    def run(self) -> None:
        c = self.config
        if c.wait_for_gcs:
            self._wait_for_gcs()
        self._wall0 = wall0 = time.monotonic()
        next_beat = wall0
        end = wall0 + c.duration_s if c.duration_s is not None else math.inf
        self._sync_mission()
        while self._running:
            now = time.monotonic()
            if now >= end:
                break
            target_steps = int(c.speedup * (now - wall0) / self.dt_s)
            # How far behind the wall clock it woke (simulated s): what a loaded machine costs.
            self.max_lag_s = max(self.max_lag_s, (target_steps - self.steps - 1) * self.dt_s)
            for _ in range(min(target_steps - self.steps, MAX_STEPS_PER_WAKE)):
                self._step()
            if now >= next_beat:
                self.send(self.heartbeat())
                self.send(self.sys_status())
                self.send(self.server.mission_current())
                if self.life and self.ready:
                    self.send(self.home_position())
                if self.fence_enabled and not self.flight.on_ground:
                    self.send(self.fence_status())
                next_beat = max(next_beat + 1.0, now + 0.5)
            partner = self.server.transfer_source
            self._reply(self.server.poll(now), partner)
            self._send_param_list(now)
            due = min(wall0 + (self.steps + 1) * self.dt_s / c.speedup, next_beat, end)
            if self._param_queue:
                due = min(due, self._next_param_s)
            wait = max(0.0, due - time.monotonic())
            if 0.0 < wait < MIN_WAKE_S:
                wait = MIN_WAKE_S
            ready, _, _ = select.select([self.sock], [], [], wait)
            if ready:
                self._receive(time.monotonic())
        self.sock.close()
        if self.signing is not None:
            self.signing.save()
            for text in self.signing.warnings:
                print(f"sim_vehicle: warning: {text}", file=sys.stderr, flush=True)

    def summary(self) -> str:
        wall = time.monotonic() - self._wall0
        return (
            f"sim_vehicle: sysid {self.config.sysid} stopped after {wall:.1f} s wall, {self.sim_time_s:.1f} s "
            f"simulated, max lag {self.max_lag_s:.3f} s simulated, {self.bad_frames} bad frames, "
            f"{self.refused_frames} refused frames, {self.denied_writes} denied writes, {self.owner_changes} owner changes"
            + (
                ", signing refused " + ", ".join(f"{n} {why}" for why, n in self.signing.rejected.items())
                if self.signing is not None
                else ""
            )
        )


def _roll_limit_deg(turn_rate_deg_s: float, airspeed_m_s: float) -> float:
    """The bank angle of a coordinated turn at turn_rate_deg_s and airspeed_m_s: tan(roll) = omega V / g."""
    return math.degrees(math.atan(math.radians(turn_rate_deg_s) * airspeed_m_s / GRAVITY_M_S2))


def _inside_polygon(x: float, y: float, vertices: list[tuple[float, float]]) -> bool:
    """Even-odd rule (a ray to +x)."""
    inside = False
    for (x1, y1), (x2, y2) in zip(vertices, vertices[1:] + vertices[:1]):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def install_signal_handlers(vehicle: SimVehicle) -> None:
    signal.signal(signal.SIGTERM, vehicle.stop)
    signal.signal(signal.SIGINT, vehicle.stop)


def main_loop(vehicle: SimVehicle) -> None:
    install_signal_handlers(vehicle)
    vehicle.run()
    print(vehicle.summary(), file=sys.stderr, flush=True)
