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
  the commands DO_SET_MISSION_CURRENT, MISSION_START and SET_MESSAGE_INTERVAL. With gcs_writes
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

from mission_io.georef import Georef
from mission_io.link import LinkError, mavlink2, new_codec, parse_datagram, parse_endpoint
from mission_io.protocol import MissionServer, _addressed_to
from mission_io.signing import Signing
from sim_vehicle.defaults import AIRSPEED_M_S, MAX_TELEMETRY_WALL_HZ, MAX_TURN_RATE_DEG_S
from sim_vehicle.dynamics import State, compass_deg_to_theta, theta_to_compass_deg
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.flight import Flight, Orbit, mission_targets
from sim_vehicle.guidance import default_acceptance_radius_m

__all__ = [
    "DEFAULT_PORT_BASE",
    "MAV_CMD_NAV_LOITER_UNLIM",
    "MAV_CMD_NAV_WAYPOINT",
    "PORT_STRIDE",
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
    def effective_acceptance_radius_m(self) -> float:
        if self.acceptance_radius_m is not None:
            return self.acceptance_radius_m
        return default_acceptance_radius_m(self.airspeed_m_s, self.max_turn_rate_deg_s)


def _out_address(url: str) -> tuple[str, int]:
    """--out accepts udp:H:P, udpout:H:P, udpin:H:P and their :// forms: all mean 'send there'."""
    endpoint = parse_endpoint(url)
    return socket.gethostbyname(endpoint.host), endpoint.port


def position_message(flight: Flight, lat_deg: float, lon_deg: float, time_boot_ms: int) -> mavlink2.MAVLink_message:
    """The GLOBAL_POSITION_INT of a flight at (lat, lon): velocity from its airspeed and heading,
    altitude above home as both altitudes (home is at sea level), heading in centidegrees."""
    v = flight.airspeed_m_s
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
        self.server = MissionServer(
            c.sysid,
            COMPONENT_ID,
            item_timeout_s=c.mission_item_timeout_s,
            retries=c.mission_retries,
            max_items=c.max_mission_items,
        )
        self.home = Georef(c.lat_deg, c.lon_deg, 1.0, c.altitude_m)
        self.dt_s = 1.0 / c.sim_rate_hz
        self.flight = Flight(
            State(0.0, 0.0, compass_deg_to_theta(c.heading_deg)),
            c.altitude_m,
            airspeed_m_s=c.airspeed_m_s,
            max_turn_rate_rad_s=math.radians(c.max_turn_rate_deg_s),
            acceptance_radius_m=c.effective_acceptance_radius_m,
            climb_rate_m_s=c.climb_rate_m_s,
            dt_s=self.dt_s,
        )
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

    def heartbeat(self) -> mavlink2.MAVLink_message:
        base_mode = (
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
            | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
            | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        )
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, base_mode, 0, mavlink2.MAV_STATE_ACTIVE, 3
        )

    def global_position_int(self) -> mavlink2.MAVLink_message:
        return position_message(self.flight, *self.latlon(), self._time_boot_ms())

    def attitude(self) -> mavlink2.MAVLink_message:
        yaw = math.radians(theta_to_compass_deg(self.flight.state.theta_rad))
        yaw = yaw - 2 * math.pi if yaw > math.pi else yaw
        # Compass yaw turns clockwise, Eq. 4 theta counter-clockwise: a left turn is negative yaw rate.
        yaw_rate = -self.flight.turn_rate_rad_s
        roll = math.atan(self.config.airspeed_m_s * yaw_rate / GRAVITY_M_S2)
        return mavlink2.MAVLink_attitude_message(self._time_boot_ms(), roll, 0.0, yaw, 0.0, 0.0, yaw_rate)

    def sys_status(self) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_sys_status_message(
            0, 0, 0, 0, 12600, -1, -1, 0, min(self.bad_frames, 65535), 0, 0, 0, 0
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
        elif command in _WRITE_COMMANDS and not self._may_write(msg, addr, owner):
            self.denied_writes += 1
            result = mavlink2.MAV_RESULT_DENIED
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(msg.param1), msg.param2)
        elif command in (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink2.MAV_CMD_MISSION_START):
            result, replies = self._set_current(command, msg.param1)
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._reply([ack, *replies], addr)

    # -- parameters ----------------------------------------------------------------------

    def param(self, index: int) -> float:
        attr = PARAMS[index][1]
        return self.flight.acceptance_radius_m if attr == "acceptance_radius_m" else getattr(self.config, attr)

    def param_value(self, index: int) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_param_value_message(
            PARAMS[index][0].encode("ascii"), self.param(index), mavlink2.MAV_PARAM_TYPE_REAL32, len(PARAMS), index
        )

    def _on_param(self, msg: mavlink2.MAVLink_message, addr: Address | None, owner: bool) -> None:
        """PARAM_REQUEST_LIST (answered paced, `run`), PARAM_REQUEST_READ (by index, or by id for index
        -1; an unknown one is ignored, as mavlink.io says) and PARAM_SET (a write: `_may_write`)."""
        if not _addressed_to(msg, self.config.sysid, COMPONENT_ID):
            return
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":  # a repeated request restarts that asker's list
            self._param_queue = [q for q in self._param_queue if q[0] != addr] + [(addr, i) for i in range(len(PARAMS))]
            return
        index = msg.param_index if kind == "PARAM_REQUEST_READ" and msg.param_index != -1 else None
        if index is None:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            name = name.rstrip("\x00")
            index = next((i for i, (n, _) in enumerate(PARAMS) if n == name), None)
            if index is None:
                if kind == "PARAM_SET":
                    self._reply([self.statustext(f"Param set: no parameter {name[:16]}", _WARNING)], addr)
                return
        if not 0 <= index < len(PARAMS):
            return
        if kind == "PARAM_REQUEST_READ":
            self._reply([self.param_value(index)], addr)
            return
        if not self._may_write(msg, addr, owner):
            self.denied_writes += 1
            refusal = f"Param set {PARAMS[index][0]} denied: not the owner"
        else:
            refusal = self._set_param(index, msg.param_value, msg.param_type)
        if refusal is not None:  # as autopilots do: the unchanged value, and why
            self._reply([self.param_value(index), self.statustext(refusal, _WARNING)], addr)
            return
        self.send(self.param_value(index))  # the vehicle's new state: every peer hears it

    def _set_param(self, index: int, value: float, param_type: int) -> str | None:
        """Validate (VehicleConfig's rules) and apply at once -> None, or why the value is refused."""
        name, attr = PARAMS[index]
        if param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            return f"{name}: type {param_type} refused, REAL32 only"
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
        self.flight.set_targets(mission_targets(self.server.items, self.home))

    # -- flying ----------------------------------------------------------------------------

    def _update_plan(self) -> None:
        """What to fly whenever the mission or its current item changed (Flight.update_plan)."""
        self._sync_mission()
        orbit = self.flight.update_plan(self._mission_version, self.server.current_seq)
        if orbit is not None:
            lat, lon = self.home.xy_m_to_latlon(orbit.x_m, -orbit.y_m)
            self.send(self.statustext(f"loitering at {lat:.6f},{lon:.6f} r={orbit.radius_m:.0f}m"))

    def _step(self) -> None:
        self._update_plan()
        self.steps += 1
        reached = self.flight.step(self.server.current_seq)
        if reached is not None:
            seq, waypoint = reached
            self.send(mavlink2.MAVLink_mission_item_reached_message(seq))
            if waypoint:
                self.server.current_seq = seq + 1
            self.send(self.server.mission_current())
        t = self.sim_time_s
        if t >= self._next_position_s:
            self.send(self.global_position_int())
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


def install_signal_handlers(vehicle: SimVehicle) -> None:
    signal.signal(signal.SIGTERM, vehicle.stop)
    signal.signal(signal.SIGINT, vehicle.stop)


def main_loop(vehicle: SimVehicle) -> None:
    install_signal_handlers(vehicle)
    vehicle.run()
    print(vehicle.summary(), file=sys.stderr, flush=True)
