"""One simulated fixed-wing vehicle on a MAVLink 2 UDP endpoint (or a serial device): the socket loop around VehicleCore.

Network (SITL-style): the vehicle binds UDP host:port (default 127.0.0.1, port 14560 + 10 *
instance; port 0 lets the OS choose, `SimVehicle.port` is the port bound, and the command line
prints it on stdout as ``sim_vehicle: sysid N listening on udp HOST:PORT``). A ground station
connects with ``udpout:127.0.0.1:PORT`` (MAVSDK ``udpout://127.0.0.1:PORT``); with ``out`` the
vehicle also sends, from the same socket, to a listening ground station (``udpin`` on its side),
as SITL's --out. At most MAX_DATAGRAMS_PER_WAKE datagrams are read per wake, so a flood delays
the clock's catch-up by one batch, never stops it. On Linux the socket's error queue tells which
peer's port is closed (sim_vehicle.peers: its owner is released at once; not with a signing key).
What is sent is signed with --signing-key (mission_io.signing), and what is received must be.

Serial (--serial DEVICE:BAUD): the vehicle speaks on a serial device (a pty, a radio) instead of
its UDP port; nothing is bound. The device is a `mission_io.link.SerialLink` (pyserial, non-blocking;
the byte stream is parsed into frames by the TCP stream parser; a device that goes away is opened
again after a back-off) and the one peer, at the address ``(DEVICE, BAUD)``: as --out's, it is
sent to from the start (heartbeats while --wait-for-gcs waits) and owns the vehicle until someone
speaks. The stdout line is ``sim_vehicle: sysid N listening on serial DEVICE at BAUD baud``.

The parts, each with its rules in its docstring:
- sim_vehicle.core: VehicleCore, the vehicle without a socket (handle / receive / tick), and how it flies;
- sim_vehicle.peers: who it listens to, who hears it, who may write;
- sim_vehicle.telemetry: what it sends and how often; sim_vehicle.params: its parameters;
- sim_vehicle.commands: the commands, arming and modes; sim_vehicle.fence: the geofence;
- sim_vehicle.config: VehicleConfig; sim_vehicle.state: the state they share.

Clocks: simulated time = speedup * paced time since start (sim_vehicle.state); paced time is wall
time that yields (decsmu_base.clock.SimClock): a wake that comes late because the CPU was elsewhere
counts at most 20 ms of its lateness, so a starved vehicle slows down instead of timing out, and
serve's own vehicles run in lockstep with serve. Telemetry rates are simulated, capped in paced
time; HEARTBEAT, SYS_STATUS and MISSION_CURRENT, peer and mission protocol timeouts are paced time.
`run()` is sim_vehicle.swarm's loop with this one vehicle (--count runs many in one process).
"""

from __future__ import annotations

import errno
import math
import socket
import sys
import time

from decsmu_base.clock import SimClock
from decsmu_base.georef import Georef
from mission_io.link import SerialLink, mavlink2, new_codec, parse_endpoint
from mission_io.server import MissionServer
from mission_io.signing import Signing
from sim_vehicle.config import (
    COMPONENT_ID,
    CONVENTIONS,
    DEFAULT_PORT_BASE,
    GCS_WRITES,
    PORT_STRIDE,
    PREARM_S,
    STARTS,
    VehicleConfig,
    serial_endpoint,
)
from sim_vehicle.core import Outgoing, VehicleCore
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.flight import Flight, Orbit
from sim_vehicle.params import PARAM_LIST_INTERVAL_S, PARAMS
from sim_vehicle.peers import MAX_PEERS, OWNER_TIMEOUT_S, PEER_TIMEOUT_S
from sim_vehicle.state import Address
from sim_vehicle.telemetry import ARDUPLANE_MODES, position_message, statustext

__all__ = [
    "ARDUPLANE_MODES",
    "COMPONENT_ID",
    "CONVENTIONS",
    "DEFAULT_PORT_BASE",
    "GCS_WRITES",
    "MAV_CMD_NAV_LOITER_UNLIM",
    "MAV_CMD_NAV_WAYPOINT",
    "MAX_PEERS",
    "OWNER_TIMEOUT_S",
    "PARAMS",
    "PARAM_LIST_INTERVAL_S",
    "PEER_TIMEOUT_S",
    "PORT_STRIDE",
    "PREARM_S",
    "STARTS",
    "Orbit",
    "SimVehicle",
    "VehicleConfig",
    "position_message",
]

MAV_CMD_NAV_WAYPOINT = mavlink2.MAV_CMD_NAV_WAYPOINT  # 16
MAV_CMD_NAV_LOITER_UNLIM = mavlink2.MAV_CMD_NAV_LOITER_UNLIM  # 17
# A flood of datagrams is read in batches, with simulation steps between them.
MAX_DATAGRAMS_PER_WAKE = 200
# Timers closer together than this are batched, so a vehicle at high speed-up wakes at most
# ~100 times a second instead of once per simulation step.
MIN_WAKE_S = 0.01
# Linux reports "port unreachable" for a peer whose socket closed (a ground station that exited) in
# the socket's error queue; the vehicle reads it to release that peer at once (elsewhere: timeouts only).
_LINUX = sys.platform.startswith("linux")
_IP_RECVERR = 11  # <linux/in.h>; Python's socket module does not name it
_MSG_ERRQUEUE = 0x2000


def _out_address(url: str) -> tuple[str, int]:
    """--out accepts udp:H:P, udpout:H:P, udpin:H:P and their :// forms: all mean 'send there'."""
    endpoint = parse_endpoint(url)
    return socket.gethostbyname(endpoint.host), endpoint.port


class SimVehicle:
    """The vehicle process body: its socket and clock around `core`; `run()` loops until duration_s
    (wall) or SIGINT / SIGTERM."""

    def __init__(self, config: VehicleConfig, clock: SimClock | None = None) -> None:
        self.config = config.validate()
        c = self.config
        self.clock = clock if clock is not None else SimClock()  # paced time (decsmu_base.clock)
        self.codec = new_codec(c.sysid, COMPONENT_ID)  # encodes what we send (`_encode`)
        # Signing: the key's state (timestamps, streams) is kept beside it, per sysid (mission_io.signing).
        self.signing = Signing.from_key_file(c.signing_key, sysid=c.sysid) if c.signing_key else None
        try:
            self._fixed_peer = _out_address(c.out) if c.out else None
        except OSError as exc:
            raise VehicleConfigError(f"--out {c.out}: cannot resolve: {exc}") from None
        self._running = True
        self.started = False  # simulated time runs (`begin`)
        self._next_beat_s = 0.0  # before the start, with --out: the next heartbeat there
        self.serial: SerialLink | None = None  # --serial: the device, instead of the UDP socket
        self.port: int = 0
        self._port_reports = False
        if c.serial is not None:
            self._open_serial()
            return
        self.core = VehicleCore(c, now_s=self.clock.now(), fixed_peer=self._fixed_peer, signing=self.signing)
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
        self.port = self.sock.getsockname()[1]  # the port bound (the OS's choice for --port 0)

    def _open_serial(self) -> None:
        """--serial: open the device (VehicleConfigError naming it and the OS's reason if it cannot)."""
        endpoint = serial_endpoint(self.config.serial or "")
        try:
            self.serial = SerialLink(str(endpoint), source_system=self.config.sysid, source_component=COMPONENT_ID)
        except OSError as exc:
            raise VehicleConfigError(f"--serial {exc}") from None
        self.serial_address: Address = (endpoint.device, endpoint.baud)
        self._fixed_peer = self.serial_address  # the wire's other end: sent to from the start
        self._serial_bad = 0
        self.core = VehicleCore(self.config, now_s=self.clock.now(), fixed_peer=self._fixed_peer, signing=self.signing)

    def listening_line(self) -> str:
        """The one stdout line a launcher waits for (sim_vehicle.launch reads it)."""
        if self.serial is not None:
            e = self.serial.endpoint
            return f"sim_vehicle: sysid {self.config.sysid} listening on serial {e.device} at {e.baud} baud"
        return f"sim_vehicle: sysid {self.config.sysid} listening on udp {self.config.host}:{self.port}"

    def where(self) -> str:
        """What it speaks on, for its start line: "UDP 127.0.0.1:14560", "serial /dev/ttyUSB0 at 57600 baud ..."."""
        if self.serial is not None:
            return self.serial.describe()
        return f"UDP {self.config.host}:{self.port}" + (f", sending to {self.config.out}" if self.config.out else "")

    def _channel(self) -> socket.socket | SerialLink:
        """What select waits on: the UDP socket or the serial link."""
        return self.serial if self.serial is not None else self.sock

    # -- sending -------------------------------------------------------------------------------

    def _encode(self, msg: mavlink2.MAVLink_message) -> bytes:
        """One message -> its MAVLink 2 frame, signed when the vehicle has a key."""
        if self.signing is not None:
            self.signing.stamp(self.codec)
        raw = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        return raw

    def _transmit(self, outgoing: list[Outgoing]) -> None:
        for msg, addrs in outgoing:
            raw = self._encode(msg)  # encoded (its seq taken) even when it goes to nobody
            if self.serial is not None:
                if addrs:
                    self.serial.send_raw(raw)  # one wire: once, whoever it is for
                continue
            for addr in addrs:
                for _ in range(2):
                    try:
                        self.sock.sendto(raw, addr)
                    except ConnectionRefusedError:
                        continue  # a pending port-unreachable report (some peer's), not this frame's fate: again
                    except OSError:
                        pass  # UDP: a peer that went away is a lost frame, never a reason to stop flying
                    break

    def send(self, msg: mavlink2.MAVLink_message, to: Address | None = None) -> None:
        """To one address (a reply to its sender), or with `to` None to every peer (telemetry)."""
        self._transmit([Outgoing(msg, self.core.peers.destinations(to))])

    # -- receiving -----------------------------------------------------------------------------

    def _read_port_closed(self) -> None:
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
                self._transmit(self.core.peer_gone((addr[0], addr[1])))

    def _receive(self, now_s: float) -> None:
        if self.serial is not None:
            self._receive_serial(now_s)
            return
        if self._port_reports:
            self._read_port_closed()
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # a port-unreachable report (read above); datagrams may follow
                continue
            except OSError:
                return
            self._transmit(self.core.receive(data, now_s, addr))

    def _receive_serial(self, now_s: float) -> None:
        """The frames that arrived on the device (parsed from its byte stream), each from the device."""
        assert self.serial is not None
        for msg in self.serial.poll():
            self._transmit(self.core.handle(msg, now_s, self.serial_address))
        self.core.state.bad_frames += self.serial.bad_frames - self._serial_bad
        self._serial_bad = self.serial.bad_frames

    # -- the loop ------------------------------------------------------------------------------

    def stop(self, *_args: object) -> None:
        self._running = False

    def begin(self, now_s: float) -> None:
        """Simulated time 0 is paced time `now_s` (at once, or when a ground station first speaks: --wait-for-gcs)."""
        self.started = True
        self.core.start(now_s)

    def due_s(self) -> float:
        """The paced time this vehicle next needs `service` (before its start: the next heartbeat to --out)."""
        if self.started:
            return self.core.next_tick_s()
        if self.core.peers.contacted:
            return -math.inf  # it starts now
        return self._next_beat_s if self._fixed_peer is not None else math.inf

    def service(self, now_s: float) -> None:
        """What is due at paced time `now_s`. Before the start (--wait-for-gcs) the clock is held at 0
        until someone speaks MAVLink to it, so a vehicle does not fly off before its planner is
        there; with --out, heartbeats go there meanwhile (1 Hz), so a listening planner hears it first."""
        if not self.started:
            if self.core.peers.contacted:
                self.begin(now_s)
            elif self._fixed_peer is not None and now_s >= self._next_beat_s:
                self.send(self.heartbeat())
                self._next_beat_s = now_s + 1.0
            if not self.started:
                return
        self._transmit(self.core.tick(now_s))

    def close(self) -> None:
        self._channel().close()
        if self.signing is not None:
            self.signing.save()
            for text in self.signing.warnings:
                print(f"sim_vehicle: warning: {text}", file=sys.stderr, flush=True)

    def run(self) -> None:
        """Until duration_s (wall) or stop(): the one-vehicle swarm (sim_vehicle.swarm)."""
        from sim_vehicle.swarm import Swarm

        Swarm([self], self.clock, duration_s=self.config.duration_s).run()

    def summary(self) -> str:
        wall = time.monotonic() - self.clock.wall0_s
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

    # -- the core's state, as read in-process (tests, tools) -----------------------------------

    @property
    def server(self) -> MissionServer:
        return self.core.state.server

    @property
    def flight(self) -> Flight:
        return self.core.state.flight

    @property
    def home(self) -> Georef:
        return self.core.state.home

    @property
    def dt_s(self) -> float:
        return self.core.state.dt_s

    @property
    def sim_time_s(self) -> float:
        return self.core.state.sim_time_s

    @property
    def max_lag_s(self) -> float:
        return self.core.max_lag_s

    @property
    def bad_frames(self) -> int:
        return self.core.state.bad_frames

    @property
    def denied_writes(self) -> int:
        return self.core.state.denied_writes

    @property
    def refused_frames(self) -> int:
        return self.core.peers.refused_frames

    @property
    def owner_changes(self) -> int:
        return self.core.peers.owner_changes

    @property
    def owner(self) -> tuple[Address, tuple[int, int] | None] | None:
        return self.core.peers.owner

    @property
    def watchers(self) -> list[Address]:
        return self.core.peers.watchers

    @property
    def contacted(self) -> bool:
        return self.core.peers.contacted

    @property
    def position_interval_s(self) -> float:
        return self.core.telemetry.position_interval_s

    @property
    def attitude_interval_s(self) -> float:
        return self.core.telemetry.attitude_interval_s

    def heartbeat(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.heartbeat()

    def global_position_int(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.global_position_int()

    def attitude(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.attitude()

    def sys_status(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.sys_status()

    def autopilot_version(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.autopilot_version()

    def home_position(self) -> mavlink2.MAVLink_message:
        return self.core.telemetry.home_position()

    def statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> mavlink2.MAVLink_message:
        return statustext(text, severity)
