"""A test vehicle built on MAVSDK 4.1's server plugins: a MAVLink peer we did not write the protocol of.

    python -m testing.mavsdk_vehicle --port 0 --sysid 3 --lat 47.0 --lon 8.0 --heading-deg 90 \\
        --speedup 160 --airspeed-m-s 25 --max-turn-rate-deg-s 45 [--acceptance-radius-m 70] \\
        [--position-rate-hz 0.6] [--altitude-m 120] [--wait-for-gcs] [--exit-with-parent]

prints ``mavsdk_vehicle: sysid 3 listening on udp 127.0.0.1:PORT`` on stdout when it is ready
(a ground station then uses ``udpout:127.0.0.1:PORT``), runs until SIGTERM / SIGINT (or
``--duration-s``) and prints a one-line summary on stderr. Bad arguments: one line, exit 2.

MAVSDK does everything MAVLink: ``Mavsdk(Configuration(ComponentType.AUTOPILOT))`` with our sysid
and MAV_TYPE_FIXED_WING (set through the C library: the 4.1 Python API has no setter for it),
``add_any_connection("udpin://127.0.0.1:PORT")``, ``MissionRawServer`` for the mission protocol,
``TelemetryServer`` for positions. This module only flies.

Port 0: MAVSDK 4.1 refuses ``udpin://…:0`` (CONNECTION_URL_INVALID), and it binds with
SO_REUSEADDR, so a second MAVSDK can bind a port that one already holds without an error. The
vehicle therefore probes a free port (bind and close a socket), lets MAVSDK bind it, and then
counts the sockets bound to that port in /proc/net/udp; on BIND_ERROR, or if another socket holds
the port too, it drops the connection and tries another port (20 tries). The race that is left:
a process that binds the same port with SO_REUSEADDR after our check and does not check itself.

What a planner sees from it (sniffed with `mission_io.link.Link` as a udpout ground station):

- HEARTBEAT at 1 Hz (wall) from component 1: type 1 (FIXED_WING), autopilot 0 (GENERIC),
  base_mode 0, custom_mode 0, system_status 0. MAVSDK sends to a ground station only after it
  has heard it (udpin), and answers the address it heard last.
- GLOBAL_POSITION_INT, one per `publish_position` call: here ``--position-rate-hz`` in simulated
  time (lat, lon, alt = relative_alt, vx/vy in cm/s, hdg in cdeg). LOCAL_POSITION_NED (from
  `publish_position_velocity_ned`, metres from the start point) at 1 Hz of wall time.
- PING every 5 s; HOME_POSITION only when asked.
- Mission progress only as events, never periodic: `set_current_item_complete` sends
  MISSION_ITEM_REACHED(seq) and MISSION_CURRENT(seq + 1) (after the last item: MISSION_CURRENT
  seq = count); a completed or failed upload sends MISSION_CURRENT(0). MISSION_CURRENT has
  total = 0 ("not supported") and mission_state 0. A lost pair of them is not repeated, and
  REQUEST_MESSAGE(MISSION_CURRENT) gets no answer at all (not even a COMMAND_ACK): the planner
  learns of the waypoint only when a later one is reached, and of the last one never. Reports
  start as soon as MAVSDK has the last item, which may be before the ground station sees the
  (lost) final ACK: a planner that drops reports while its upload is unconfirmed loses them.
- Mission protocol as MAVSDK's MissionRawServer speaks it: it requests an item every 0.5 s
  (not the spec's 1.5 s), 5 requests in all (at 0, 0.5, 1.0, 1.5, 2.0 s), and gives up at 2.5 s
  without a cancel ACK; an out-of-sequence item (a ground station's re-send of the item before)
  is dropped without the re-request the spec asks for, but restarts that 0.5 s timer (measured
  2026-12-18); a download it serves re-sends its last message every 0.5 s, 5 sends, and ignores
  a MISSION_REQUEST_LIST while one is open; a MISSION_COUNT
  during an open transfer is ignored (the incoming-mission callback reports BUSY) and the open
  transfer goes on asking for ITS items, so a ground station that started a new upload and
  answers those requests with its new items splices two missions; MISSION_CLEAR_ALL ->
  MISSION_ACK(ACCEPTED); MISSION_SET_CURRENT with a bad seq -> STATUSTEXT "Unknown Mission seq
  id" and nothing else.
- On a failed transfer (TIMEOUT, ...) MAVSDK 4.1 keeps the partial items it received as its
  mission: a download then returns them (checked by downloading). This vehicle honours the
  result code and keeps flying the old mission, but MAVSDK's progress counter now runs on the
  partial one, so until the next complete upload the vehicle reports no progress at all (no
  MISSION_ITEM_REACHED: a wrong seq would be worse than none). A planner must re-upload.

Flight (simulated time = speed-up x wall time since start, or with ``--wait-for-gcs`` since
1.1 s after the first ground station was heard, time for one of MAVSDK's heartbeats; fixed steps of 1 / ``--sim-rate-hz``): constant airspeed,
turn-rate limited pursuit of the current item (sim_vehicle's Eq. 4 dynamics and guidance); an
item is reached inside ``--acceptance-radius-m``. NAV_WAYPOINT (16) is flown and completed;
NAV_LOITER_UNLIM (17) is flown to and orbited until a new mission or a MISSION_SET_CURRENT (it
never completes); any other item is completed at once. The current item is the one MAVSDK
reports (`subscribe_current_item_changed`), so a MISSION_SET_CURRENT moves it. After the last
item the vehicle orbits the last waypoint; after a MISSION_CLEAR_ALL it orbits where it was; with
no mission yet it orbits its start point (it starts along ``--heading-deg``; unlike sim_vehicle,
which flies straight on: at 640x on a 30 % link a first upload takes ~7 s, 140 cells of flight).
It never flies away. Altitude follows the item's z at
5 m/s (frames 0, 3, 6 all read as metres above home).
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from decsmu_base.georef import EARTH_RADIUS_M
from sim_vehicle.dynamics import State, compass_deg_to_theta, step, theta_to_compass_deg
from sim_vehicle.guidance import default_acceptance_radius_m, distance_m, turn_rate_command

__all__ = ["MavsdkVehicle", "MavsdkVehicleProcess", "VehicleOptions", "main", "spawn_mavsdk_vehicle"]

PROG = "mavsdk_vehicle"
MAV_TYPE_FIXED_WING = 1
NAV_WAYPOINT, NAV_LOITER_UNLIM = 16, 17
CLIMB_RATE_M_S = 5.0
PORT_TRIES = 20
MAX_STEPS_PER_WAKE = 2000
WAKE_S = 0.005
LOCAL_POSITION_PERIOD_S = 1.0
GCS_GRACE_S = 1.1


class VehicleError(Exception):
    """A bad option or a port that cannot be had: one line for the user."""


@dataclass(frozen=True)
class VehicleOptions:
    sysid: int = 1
    host: str = "127.0.0.1"
    port: int = 0
    lat_deg: float = 47.0
    lon_deg: float = 8.0
    heading_deg: float = 0.0
    altitude_m: float = 120.0
    speedup: float = 1.0
    airspeed_m_s: float = 25.0
    max_turn_rate_deg_s: float = 45.0
    acceptance_radius_m: float | None = None
    sim_rate_hz: float = 10.0
    position_rate_hz: float = 5.0
    wait_for_gcs: bool = False
    duration_s: float | None = None
    verbose: bool = False

    def validate(self) -> VehicleOptions:
        def need(ok: bool, option: str, text: str) -> None:
            if not ok:
                raise VehicleError(f"{option} {text}")

        def finite(value: float) -> bool:
            return isinstance(value, (int, float)) and math.isfinite(value)

        need(1 <= self.sysid <= 255, "--sysid", f"{self.sysid} is outside 1..255")
        need(0 <= self.port <= 65535, "--port", f"{self.port} is outside 0..65535")
        need(finite(self.lat_deg) and -89 <= self.lat_deg <= 89, "--lat", f"{self.lat_deg} is outside [-89, 89]")
        need(finite(self.lon_deg) and -180 <= self.lon_deg <= 180, "--lon", f"{self.lon_deg} is outside [-180, 180]")
        need(finite(self.heading_deg), "--heading-deg", f"{self.heading_deg} is not a number")
        need(finite(self.altitude_m) and -500 <= self.altitude_m <= 20000, "--altitude-m", "must be in [-500, 20000]")
        need(finite(self.speedup) and 0 < self.speedup <= 1000, "--speedup", f"{self.speedup} must be in (0, 1000]")
        need(finite(self.airspeed_m_s) and 0 < self.airspeed_m_s <= 400, "--airspeed-m-s", "must be in (0, 400]")
        need(
            finite(self.max_turn_rate_deg_s) and 0 < self.max_turn_rate_deg_s <= 360,
            "--max-turn-rate-deg-s",
            "must be in (0, 360]",
        )
        need(
            self.acceptance_radius_m is None or (finite(self.acceptance_radius_m) and self.acceptance_radius_m > 0),
            "--acceptance-radius-m",
            f"{self.acceptance_radius_m} must be > 0",
        )
        need(finite(self.sim_rate_hz) and 1 <= self.sim_rate_hz <= 1000, "--sim-rate-hz", "must be in [1, 1000]")
        need(
            finite(self.position_rate_hz) and 0 < self.position_rate_hz <= 100,
            "--position-rate-hz",
            "must be in (0, 100]",
        )
        need(
            self.duration_s is None or (finite(self.duration_s) and self.duration_s > 0),
            "--duration-s",
            f"{self.duration_s} must be > 0",
        )
        return self

    @property
    def effective_acceptance_radius_m(self) -> float:
        if self.acceptance_radius_m is not None:
            return self.acceptance_radius_m
        return default_acceptance_radius_m(self.airspeed_m_s, self.max_turn_rate_deg_s)


@dataclass(frozen=True)
class _Item:
    seq: int
    command: int
    east_m: float | None  # None: not a position (completed at once)
    north_m: float | None
    z_m: float


def _sockets_on_port(port: int) -> int | None:
    """How many IPv4 UDP sockets of this machine are bound to `port` (None: /proc/net/udp unreadable)."""
    try:
        lines = open("/proc/net/udp", encoding="ascii").read().splitlines()[1:]
    except OSError:
        return None
    return sum(1 for line in lines if len(line.split()) > 1 and int(line.split()[1].rsplit(":", 1)[1], 16) == port)


def _probe_free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def listen_udpin(system: Any, host: str, port: int = 0) -> int:
    """Make the MAVSDK `system` (a mavsdk.Mavsdk) listen on udp `host`:`port` and return the port;
    port 0: a free one, checked to be held by this socket alone (module docstring), up to
    PORT_TRIES tries. Raises VehicleError."""
    from mavsdk.exceptions import ConnectionError as MavsdkConnectionError

    tries = 1 if port else PORT_TRIES
    last = ""
    for _ in range(tries):
        candidate = port or _probe_free_port(host)
        try:
            handle = system.add_any_connection_with_handle(f"udpin://{host}:{candidate}")
        except MavsdkConnectionError as exc:
            last = str(exc)
            if "BIND_ERROR" in last:
                continue
            raise VehicleError(f"cannot listen on udp {host}:{candidate}: {last}") from None
        sharers = _sockets_on_port(candidate)
        if port or sharers is None or sharers <= 1:
            return candidate
        last = f"port {candidate} is shared with another socket"
        system.remove_connection(handle)
    raise VehicleError(f"no free UDP port on {host} after {tries} tries ({last})")



class _HomeFrame:
    """Metres east and south of home <-> lat/lon, the vehicle's own geodesy: flat earth around home,
    as an autopilot keeps it (ArduPilot's location offsets). A vehicle we did not write does not
    share the planner's georeference; and this one runs inside MAVSDK's callback threads, where a
    pyproj call stalled the server (uploads timed out, heartbeats stopped)."""

    def __init__(self, lat_deg: float, lon_deg: float) -> None:
        self.lat_deg, self.lon_deg = lat_deg, lon_deg
        self.m_per_deg_lat = EARTH_RADIUS_M * math.pi / 180.0
        self.m_per_deg_lon = self.m_per_deg_lat * math.cos(math.radians(lat_deg))

    def xy_m_to_latlon(self, east_m: float, south_m: float) -> tuple[float, float]:
        return self.lat_deg - south_m / self.m_per_deg_lat, self.lon_deg + east_m / self.m_per_deg_lon

    def latlon_to_xy_m(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return (lon_deg - self.lon_deg) * self.m_per_deg_lon, (self.lat_deg - lat_deg) * self.m_per_deg_lat


class MavsdkVehicle:
    """One vehicle: `open()` binds (see the module docstring), `run(stop)` flies, `close()` ends."""

    def __init__(self, options: VehicleOptions) -> None:
        self.options = options.validate()
        o = self.options
        self.home = _HomeFrame(o.lat_deg, o.lon_deg)
        self.radius_m = o.effective_acceptance_radius_m
        self.state = State(0.0, 0.0, compass_deg_to_theta(o.heading_deg))
        self.altitude_m = o.altitude_m
        self.sim_s = 0.0
        self.port = o.port
        self._lock = threading.Lock()
        self._gcs_heard = threading.Event()
        self._mission: list[_Item] = []
        self._target = 0
        self._synced = True  # MAVSDK's MissionRawServer holds the mission we fly
        self._completed: int | None = None  # the seq we reported complete and whose echo we await
        self._done = False
        # No mission yet: orbit the start point. Flying straight on (as sim_vehicle does) takes a
        # vehicle at 640x across a 100-cell map while a first upload struggles with a lossy link.
        self._loiter: tuple[float, float] | None = (0.0, 0.0)
        self.counts: Counter[str] = Counter()
        self._mavsdk = None
        self._server = None
        self._telemetry = None

    # --- MAVSDK ---------------------------------------------------------------------------

    def open(self) -> int:
        """Create MAVSDK, bind the UDP port, subscribe; -> the port."""
        from mavsdk import ComponentType, Configuration, LogLevel, Mavsdk, log_subscribe
        from mavsdk.cmavsdk_loader import _cmavsdk_lib
        from mavsdk.plugins.mission_raw_server.mission_raw_server import MissionRawServer
        from mavsdk.plugins.telemetry_server import telemetry_server as ts

        verbose = self.options.verbose

        def on_log(level, message, _file, _line):
            if verbose or level >= LogLevel.WARN:
                print(f"{PROG}: mavsdk {level.name.lower()}: {message}", file=sys.stderr, flush=True)
            return True

        log_subscribe(on_log)
        config = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
        config.system_id = self.options.sysid
        set_type = _cmavsdk_lib.mavsdk_configuration_set_mav_type
        set_type.argtypes, set_type.restype = [ctypes.c_void_p, ctypes.c_uint8], None
        set_type(config._handle, MAV_TYPE_FIXED_WING)
        self._mavsdk = Mavsdk(config)
        self._mavsdk.subscribe_on_new_system(lambda _ud: self._gcs_heard.set())
        self.port = listen_udpin(self._mavsdk, self.options.host, self.options.port)
        component = self._mavsdk.server_component()
        self._server = MissionRawServer(component)
        self._telemetry = ts.TelemetryServer(component)
        self._ts = ts
        self._server.subscribe_incoming_mission(self._on_incoming)
        self._server.subscribe_current_item_changed(self._on_current)
        self._server.subscribe_clear_all(self._on_clear)
        lat, lon = self.home.xy_m_to_latlon(0.0, 0.0)
        self._telemetry.publish_home(ts.Position(lat, lon, 0.0, 0.0))
        return self.port

    def close(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # --- callbacks (MAVSDK's threads) -----------------------------------------------------

    def _items(self, raw_items) -> list[_Item]:
        items = []
        for raw in raw_items:
            east = north = None
            if raw.command in (NAV_WAYPOINT, NAV_LOITER_UNLIM) and raw.frame in (0, 3, 5, 6):
                east, south = self.home.latlon_to_xy_m(raw.x / 1e7, raw.y / 1e7)
                north = -south
            items.append(_Item(raw.seq, raw.command, east, north, float(raw.z)))
        return items

    def _trace(self, text: str) -> None:
        if self.options.verbose:
            print(f"{PROG}: {time.monotonic():.3f} sim {self.sim_s:.1f} s: {text}", file=sys.stderr, flush=True)

    def _on_incoming(self, result, plan, _ud=None) -> None:
        self._trace(f"incoming mission {result.name}, {len(plan.mission_items)} items")
        with self._lock:
            self.counts[f"incoming_{result.name.lower()}"] += 1
            if result.name == "SUCCESS":
                self._mission = self._items(plan.mission_items)
                self._target, self._completed, self._done, self._synced = 0, None, False, True
                self._loiter = None if self._mission else (self.state.x_m, self.state.y_m)
            elif result.name != "BUSY":
                # MAVSDK now holds the partial items as its mission; we keep flying ours.
                self._synced = False

    def _on_current(self, item, _ud=None) -> None:
        self._trace(
            f"current item {item.seq} (synced {self._synced}, target {self._target}, completed {self._completed})"
        )
        with self._lock:
            if not self._synced or not self._mission:
                return  # about MAVSDK's partial mission, not the one we fly
            last = len(self._mission) - 1
            seq = min(max(int(item.seq), 0), last)
            if self._completed == last and seq == last:
                self._done = True  # the echo of completing the last item
                return
            if seq != self._target:
                self.counts["current_changed"] += 1
            self._target, self._done = seq, False
            if self._completed != seq:
                self._completed = None

    def _on_clear(self, _mission_type, _ud=None) -> None:
        with self._lock:
            self.counts["cleared"] += 1
            self._mission, self._target, self._completed, self._done = [], 0, None, False
            self._synced = True
            self._loiter = (self.state.x_m, self.state.y_m)

    # --- flight ---------------------------------------------------------------------------

    def _steer_point(self) -> tuple[float, float] | None:
        if self._mission and not self._done:
            item = self._mission[self._target]
            if item.east_m is not None:
                return item.east_m, item.north_m
        if self._mission:  # done (or an item that is not a place): orbit the last waypoint
            places = [it for it in self._mission[: self._target + 1] if it.east_m is not None]
            if places:
                return places[-1].east_m, places[-1].north_m
            return self._loiter or (self.state.x_m, self.state.y_m)
        return self._loiter

    def _step(self, dt_s: float) -> bool:
        """One simulation step; -> whether the current item was reached (to be reported)."""
        o = self.options
        max_rate = math.radians(o.max_turn_rate_deg_s)
        complete = False
        with self._lock:
            point = self._steer_point()
            s = self.state
            rate = 0.0 if point is None else turn_rate_command(s.x_m, s.y_m, s.theta_rad, *point, max_rate)
            self.state = step(s, rate, dt_s, o.airspeed_m_s, max_rate)
            if self._mission and not self._done:
                item = self._mission[self._target]
                z = item.z_m
                reached = item.east_m is None or (
                    item.command == NAV_WAYPOINT
                    and distance_m(self.state.x_m, self.state.y_m, item.east_m, item.north_m) <= self.radius_m
                )
                if reached and self._completed != self._target:
                    self.counts["reached"] += 1
                    if self._synced:
                        self._completed = self._target
                        complete = True  # MAVSDK reports it; its echo moves the target on
                    elif self._target + 1 < len(self._mission):
                        self._target += 1
                    else:
                        self._done = True
            elif self._mission:
                z = self._mission[-1].z_m
            else:
                z = self.altitude_m
            climb = max(-CLIMB_RATE_M_S * dt_s, min(CLIMB_RATE_M_S * dt_s, z - self.altitude_m))
            self.altitude_m += climb
        self.sim_s += dt_s
        return complete

    def _publish(self) -> None:
        ts, s = self._ts, self.state
        lat, lon = self.home.xy_m_to_latlon(s.x_m, -s.y_m)
        north = self.options.airspeed_m_s * math.sin(s.theta_rad)
        east = self.options.airspeed_m_s * math.cos(s.theta_rad)
        try:
            self._telemetry.publish_position(
                ts.Position(lat, lon, self.altitude_m, self.altitude_m),
                ts.VelocityNed(north, east, 0.0),
                ts.Heading(theta_to_compass_deg(s.theta_rad)),
            )
            self.counts["positions"] += 1
        except Exception:  # noqa: BLE001 - no ground station yet: MAVSDK may refuse; the next one goes
            self.counts["positions_refused"] += 1

    def _publish_local(self) -> None:
        ts, s = self._ts, self.state
        north_v = self.options.airspeed_m_s * math.sin(s.theta_rad)
        east_v = self.options.airspeed_m_s * math.cos(s.theta_rad)
        try:
            self._telemetry.publish_position_velocity_ned(
                ts.PositionVelocityNed(
                    ts.PositionNed(s.y_m, s.x_m, -(self.altitude_m - self.options.altitude_m)),
                    ts.VelocityNed(north_v, east_v, 0.0),
                )
            )
        except Exception:  # noqa: BLE001
            pass

    def run(self, stop: threading.Event) -> None:
        """Fly until `stop` is set (or duration_s of wall time)."""
        o = self.options
        dt = 1.0 / o.sim_rate_hz
        position_period = 1.0 / o.position_rate_hz
        next_position = 0.0
        if o.wait_for_gcs:
            while not stop.is_set() and not self._gcs_heard.wait(0.05):
                pass
            # MAVSDK sends its 1 Hz heartbeat on its own schedule: let one go out, so the ground
            # station has identified us before we move (a planner waits for heartbeat + position).
            stop.wait(GCS_GRACE_S)
        self._publish()
        start = time.monotonic()
        next_local = start
        while not stop.is_set():
            now = time.monotonic()
            if o.duration_s is not None and now - start >= o.duration_s:
                return
            steps = min(MAX_STEPS_PER_WAKE, int(((now - start) * o.speedup - self.sim_s) / dt))
            for _ in range(steps):
                if self._step(dt):
                    self._trace(f"reached item {self._completed}: set_current_item_complete")
                    self._server.set_current_item_complete()
                if self.sim_s >= next_position:
                    self._publish()
                    next_position += position_period
            if now >= next_local:
                self._publish_local()
                next_local = now + LOCAL_POSITION_PERIOD_S
            stop.wait(WAKE_S)

    def summary(self) -> str:
        c = self.counts
        lat, lon = self.home.xy_m_to_latlon(self.state.x_m, -self.state.y_m)
        others = [f"{v} {k[len('incoming_') :]}" for k, v in sorted(c.items()) if k.startswith("incoming_")]
        return (
            f"{PROG}: sysid {self.options.sysid} flew {self.sim_s:.1f} s (simulated), now at {lat:.6f}, {lon:.6f}; "
            f"incoming missions: {', '.join(others) or 'none'}; {c['reached']} items reached, {c['positions']} positions"
        )


# --------------------------------------------------------------------------------------------
# Starting it from Python (tests, benchmarks)

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class MavsdkVehicleProcess:
    """A running ``python -m testing.mavsdk_vehicle``; `url` is where a ground station sends."""

    process: subprocess.Popen
    sysid: int
    port: int
    host: str
    _stderr_file: Any
    _stderr: str | None = None

    @property
    def url(self) -> str:
        return f"udpout:{self.host}:{self.port}"

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 5.0) -> str:
        """SIGTERM (then SIGKILL); idempotent -> what it wrote on stderr (its summary last)."""
        if self._stderr is None:
            if self.process.poll() is None:
                self.process.terminate()
                try:
                    self.process.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait(timeout_s)
            if self.process.stdout is not None:
                self.process.stdout.close()
            self._stderr_file.seek(0)
            self._stderr = self._stderr_file.read().decode("utf-8", "replace")
            self._stderr_file.close()
        return self._stderr

    def __enter__(self) -> MavsdkVehicleProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def spawn_mavsdk_vehicle(
    *,
    sysid: int,
    lat_deg: float,
    lon_deg: float,
    heading_deg: float = 0.0,
    speedup: float = 1.0,
    extra_args: Sequence[str] = (),
    port: int = 0,
    host: str = "127.0.0.1",
    ready_timeout_s: float = 20.0,
) -> MavsdkVehicleProcess:
    """Start one vehicle process and wait for its 'listening on' line (its port)."""
    args = [
        sys.executable,
        "-m",
        "testing.mavsdk_vehicle",
        "--sysid",
        str(sysid),
        "--host",
        host,
        "--port",
        str(port),
        "--lat",
        repr(lat_deg),
        "--lon",
        repr(lon_deg),
        "--heading-deg",
        repr(heading_deg),
        "--speedup",
        repr(speedup),
        *extra_args,
    ]
    err = tempfile.TemporaryFile()  # a file, not a pipe: a chatty MAVSDK cannot block on a full pipe
    process = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL)
    vehicle = MavsdkVehicleProcess(process, sysid, 0, host, err)
    deadline = time.monotonic() + ready_timeout_s
    line = b""
    while not line.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        ready = select.select([process.stdout], [], [], max(0.0, remaining))[0] if remaining > 0 else []
        chunk = os.read(process.stdout.fileno(), 1) if ready else b""
        if not chunk:
            text = vehicle.stop()
            raise RuntimeError(f"{PROG} sysid {sysid} did not start: {text.strip()[-500:] or 'no message'}")
        line += chunk
    vehicle.port = int(line.decode().rsplit(":", 1)[1])
    return vehicle


# --------------------------------------------------------------------------------------------
# The command


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    d = VehicleOptions()
    p = _OneLineParser(
        prog=f"python -m testing.{PROG}",
        description="A fixed-wing test vehicle on MAVSDK 4.1's MissionRawServer and TelemetryServer.",
    )
    p.add_argument("--sysid", type=int, default=d.sysid, help="MAVLink system id (default %(default)s)")
    p.add_argument("--host", default=d.host, help="address to bind (default %(default)s)")
    p.add_argument("--port", type=int, default=d.port, help="UDP port; 0 = a free one (default %(default)s)")
    p.add_argument("--lat", type=float, default=d.lat_deg, help="start latitude, deg (default %(default)s)")
    p.add_argument("--lon", type=float, default=d.lon_deg, help="start longitude, deg (default %(default)s)")
    p.add_argument(
        "--heading-deg", type=float, default=d.heading_deg, help="start compass heading (default %(default)s)"
    )
    p.add_argument(
        "--altitude-m", type=float, default=d.altitude_m, help="start altitude above home (default %(default)s)"
    )
    p.add_argument("--speedup", type=float, default=d.speedup, help="simulated / wall time (default %(default)s)")
    p.add_argument("--airspeed-m-s", type=float, default=d.airspeed_m_s, help="constant airspeed (default %(default)s)")
    p.add_argument(
        "--max-turn-rate-deg-s", type=float, default=d.max_turn_rate_deg_s, help="turn-rate limit (default %(default)s)"
    )
    p.add_argument(
        "--acceptance-radius-m", type=float, default=None, help="waypoint acceptance radius (default 1.5 turn radii)"
    )
    p.add_argument(
        "--sim-rate-hz", type=float, default=d.sim_rate_hz, help="steps per simulated second (default %(default)s)"
    )
    p.add_argument(
        "--position-rate-hz",
        type=float,
        default=d.position_rate_hz,
        help="GLOBAL_POSITION_INT per simulated second (default %(default)s)",
    )
    p.add_argument("--wait-for-gcs", action="store_true", help="hold the clock until a ground station is heard")
    p.add_argument("--duration-s", type=float, default=None, help="exit after this many wall seconds")
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies (Linux)")
    p.add_argument("-v", "--verbose", action="store_true", help="show MAVSDK's own log lines")
    return p


def _exit_with_parent() -> None:
    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        options = VehicleOptions(
            sysid=args.sysid,
            host=args.host,
            port=args.port,
            lat_deg=args.lat,
            lon_deg=args.lon,
            heading_deg=args.heading_deg,
            altitude_m=args.altitude_m,
            speedup=args.speedup,
            airspeed_m_s=args.airspeed_m_s,
            max_turn_rate_deg_s=args.max_turn_rate_deg_s,
            acceptance_radius_m=args.acceptance_radius_m,
            sim_rate_hz=args.sim_rate_hz,
            position_rate_hz=args.position_rate_hz,
            wait_for_gcs=args.wait_for_gcs,
            duration_s=args.duration_s,
            verbose=args.verbose,
        )
        vehicle = MavsdkVehicle(options)
        if args.exit_with_parent:
            _exit_with_parent()
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        port = vehicle.open()
    except VehicleError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    try:
        print(f"{PROG}: sysid {options.sysid} listening on udp {options.host}:{port}", flush=True)
        vehicle.run(stop)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print(vehicle.summary(), file=sys.stderr, flush=True)
        vehicle.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
