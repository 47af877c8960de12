"""The vehicles of `planner serve`: start them or connect to them, tell them apart, notice when they go.

- Own vehicles: `sim_vehicle --count K` processes of at most `vehicles_per_process` UAVs each
  (sim_vehicle.swarm), every vehicle binding an OS-assigned UDP port that its process reports on
  stdout (no port races between planners on one machine), started with a random uid that it
  reports in AUTOPILOT_VERSION; only that sysid, on that port, is taken for it. They run on
  serve's lockstep clock (decsmu_base.clock): process k advances slot k of the clock file.
- Vehicles started elsewhere: ``udpout:HOST:PORT`` (one vehicle per URL, known by the sysid of the
  first autopilot heartbeat), ``tcp:HOST:PORT`` (SITL's 5760), ``serial:DEVICE:BAUD`` or
  ``DEVICE,BAUD`` (a telemetry radio or a USB autopilot: one vehicle per device; serve says the
  link's rate when it opens it) and ``udpin:HOST:PORT`` (one listening port for every vehicle that
  sends to it, told apart by sysid: SITL's --out and the ground-station convention). The URLs are
  read, and the serial devices checked (there, readable and writable), by `expected_vehicles`,
  before anything starts.
- Liveness: a vehicle whose process exited is lost with its exit code; the scheduler judges
  silence (no heartbeat for vehicle_timeout_s).
- Trust: a udpout link hears only its vehicle's address (a connected socket); on udpin a sysid
  keeps the address it speaks from (mission_io.link, "Trust"); with --signing-key every link
  signs and checks signatures. Frames of other sysids on a vehicle's link are logged, never
  taken for that vehicle.

`Fleet.poll()` yields (vehicle index or None, link, message) for every frame received; frames
of unknown systems on a udpin link become new vehicles while the fleet is still filling.
"""

from __future__ import annotations

import math
import random
import select
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from decsmu_base.clock import ClockFile
from decsmu_base.flight import MAX_TELEMETRY_WALL_HZ
from decsmu_base.georef import Georef
from decsmu_base.headings import heading_to_compass_deg
from decsmu_base.limits import ITEM_TIMEOUT_RANGE_S
from decsmu_base.text import plural
from mission_io.link import Link, check_serial_device, mavlink2, parse_endpoint
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import MissionMap
from planner.errors import PlannerError
from planner.serve.conventions import Autopilot
from planner.serve.fix import FixState

__all__ = ["Fleet", "FleetVehicle", "expected_vehicles", "own_vehicle_args", "own_vehicle_specs", "sim_vehicle_args"]

Message = mavlink2.MAVLink_message
START_TIMEOUT_S = 15.0
# At start, heartbeats (they tell a vehicle where serve is; serve's own vehicles start their clocks
# when they first hear it) and AUTOPILOT_VERSION requests are re-sent this often (wall): every
# 50 ms, 250 own vehicles' 10,000 frames a second starved the machine they were to start on.
START_RESEND_S = 0.5
OWN_READY_TIMEOUT_S = 30.0  # wall time a sim_vehicle process may take to bind its ports (a loaded machine)


@dataclass
class FleetVehicle:
    index: int
    name: str
    link: Link
    sysid: int | None = None  # None until its first heartbeat (connected vehicles)
    expected_sysid: int | None = None  # own vehicles: the sysid we gave it
    uid: int | None = None  # own vehicles: the uid we gave it (AUTOPILOT_VERSION.uid)
    process: Any = None  # sim_vehicle.launch.SwarmMember when we started it
    clock_slot: int | None = None  # own vehicles: its process's slot in the lockstep clock file
    early_positions: list[Message] = field(default_factory=list)  # reported before the fleet was complete
    uid_confirmed: bool = False
    identity_asked_s: float = -math.inf  # when AUTOPILOT_VERSION was last asked for (start)
    warned: set[str] = field(default_factory=set)
    heartbeat: Message | None = None  # its last autopilot HEARTBEAT
    fix: FixState = field(default_factory=lambda: FixState(needs_home=False))  # a position is a fix

    @property
    def own(self) -> bool:
        return self.process is not None

    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.exit_code


def sim_vehicle_args(cfg: PlannerConfig, georef: Georef, speedup: float | None = None) -> list[str]:
    """The sim_vehicle options that make it fly as the config says (serve's own vehicles, benches).

    sim_vehicle caps each telemetry stream at MAX_TELEMETRY_WALL_HZ of wall time; serve's default
    (5 positions per cell, 50 ms of wall time per cell) is exactly 100/s. With `speedup`, a position
    stream that needs more lifts the cap to what it needs."""
    position_rate_hz = cfg.positions_per_cell * cfg.airspeed_m_s / georef.cell_size_m
    if position_rate_hz > 100.0:
        raise PlannerError(
            f"config key 'positions_per_cell': {cfg.positions_per_cell:g} per {georef.cell_size_m:g} m cell at "
            f"{cfg.airspeed_m_s:g} m/s is {position_rate_hz:.0f} positions/s, over sim_vehicle's 100"
        )
    return [
        "--airspeed-m-s",
        repr(cfg.airspeed_m_s),
        "--max-turn-rate-deg-s",
        repr(cfg.max_turn_rate_deg_s),
        "--acceptance-radius-m",
        repr(cfg.acceptance_radius_cells * georef.cell_size_m),
        "--sim-rate-hz",
        repr(cfg.sim_rate_hz),
        "--altitude-m",
        repr(georef.altitude_m),
        "--position-rate-hz",
        repr(position_rate_hz),
    ] + (
        ["--max-wall-rate-hz", repr(position_rate_hz * speedup)]
        if speedup is not None and position_rate_hz * speedup > MAX_TELEMETRY_WALL_HZ
        else []
    )


def own_vehicle_args(
    cfg: PlannerConfig, georef: Georef, speedup: float, *, item_timeout_s: float, signing_key: Path | None = None
) -> list[str]:
    """The sim_vehicle options every one of serve's own vehicles gets: its flight (sim_vehicle_args),
    mission protocol timers at `item_timeout_s`, signing with `signing_key` if given."""
    protocol = [
        "--attitude-rate-hz",
        "0",
        "--mission-item-timeout-s",
        repr(max(ITEM_TIMEOUT_RANGE_S[0], item_timeout_s)),
    ]
    if cfg.takeoff:  # on the ground, disarmed: serve's lifecycle takes it up (planner.serve.lifecycle)
        protocol += ["--start", "ground"]
    signing = ["--signing-key", str(signing_key)] if signing_key is not None else []
    return sim_vehicle_args(cfg, georef, speedup) + protocol + ["--wait-for-gcs", "--exit-with-parent"] + signing


def own_vehicle_specs(mission_map: MissionMap, cfg: PlannerConfig) -> list[dict[str, Any]]:
    """`Fleet.start_own` specs (sysid, start) for cfg.n_uavs sim_vehicles at the map's default starts."""
    georef = mission_map.georef
    specs = []
    for i, start in enumerate(mission_map.default_starts(cfg.n_uavs)):
        lat, lon = georef.cell_to_latlon(start.col, start.row)
        specs.append(dict(sysid=i + 1, lat_deg=lat, lon_deg=lon, heading_deg=heading_to_compass_deg(start.heading)))
    return specs


def expected_vehicles(vehicle_urls: Sequence[str], n_uavs: int) -> int:
    """How many vehicles serve waits for: one per direct URL (or n_uavs of its own, without URLs);
    a listening URL brings as many as send to it, so with one serve waits for n_uavs in all.

    LinkError (one line) for a bad URL, or a serial device that is missing or not readable and
    writable: serve calls this first, so that fails before a log is made or anything starts."""
    endpoints = [parse_endpoint(u) for u in vehicle_urls]
    for endpoint in endpoints:
        check_serial_device(endpoint)
    n_listening = sum(1 for e in endpoints if e.listens)
    n_direct = len(vehicle_urls) - n_listening
    return max(n_uavs, n_direct) if n_listening else (n_direct or n_uavs)


def _source_system(msg: Message) -> int:
    """The sender's sysid; for a message id outside our dialect (ArduPilot's AHRS, EKF_STATUS_REPORT
    ... decode as UNKNOWN_<id>, without a header) read from the frame itself."""
    if isinstance(msg, mavlink2.MAVLink_unknown):
        raw = msg.get_msgbuf()
        index = 5 if raw[:1] == bytes([mavlink2.PROTOCOL_MARKER_V2]) else 3
        return raw[index] if len(raw) > index else 0
    return msg.get_srcSystem()


def _is_autopilot_heartbeat(msg: Message) -> bool:
    return msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != mavlink2.MAV_TYPE_GCS


class Fleet:
    """The links and the vehicles on them (see the module docstring)."""

    def __init__(self, open_link: Callable[[str, str], Link], *, expected: int, warn: Callable[[str], None]) -> None:
        self._open_link = open_link
        self.expected = expected
        self.warn = warn
        self.vehicles: list[FleetVehicle] = []
        self.links: list[Link] = []
        self._multi: list[Link] = []  # udpin links: many vehicles each

    # --- building -----------------------------------------------------------------------------

    def start_own(
        self,
        specs: Sequence[dict[str, Any]],
        *,
        speedup: float,
        extra_args: Sequence[str],
        per_process: int,
        clock: ClockFile | None = None,
    ) -> None:
        """Start the vehicles of `specs` (sysid, lat_deg, lon_deg, heading_deg) in sim_vehicle
        processes of at most `per_process` each, all at once (each binds ports of the OS's choice),
        process k on slot k of the lockstep `clock`."""
        from sim_vehicle.launch import VehicleStartError, spawn_swarm

        rng = random.SystemRandom()
        specs = [{**spec, "uid": rng.getrandbits(63) or 1} for spec in specs]
        groups = [specs[i : i + per_process] for i in range(0, len(specs), per_process)]
        processes = []
        try:
            for slot, group in enumerate(groups):
                processes.append(
                    spawn_swarm(
                        group,
                        speedup=speedup,
                        extra_args=extra_args,
                        clock=clock,
                        clock_slot=slot,
                        wait=False,
                    )
                )
            for process in processes:
                process.wait_ready(OWN_READY_TIMEOUT_S)
        except VehicleStartError as exc:
            for process in processes:
                process.stop()
            raise PlannerError(f"vehicle{exc.sysid}: cannot start sim_vehicle: {exc}") from None
        for slot, (group, process) in enumerate(zip(groups, processes)):
            for spec, member in zip(group, process.members()):
                name = f"vehicle{spec['sysid']}"
                vehicle = FleetVehicle(
                    len(self.vehicles),
                    name,
                    self._open_link(member.url, name),
                    expected_sysid=spec["sysid"],
                    uid=spec["uid"],
                    process=member,
                    clock_slot=slot,
                )
                self.vehicles.append(vehicle)
                self.links.append(vehicle.link)

    def connect(self, urls: Sequence[str]) -> None:
        for i, url in enumerate(urls):
            link = self._open_link(url, f"link{i + 1}")
            self.links.append(link)
            if link.rate_text is not None:  # a slow link (a radio): what it carries bounds telemetry and uploads
                self.warn(f"link{i + 1}: {link.describe()}")
            if link.endpoint.listens:
                self._multi.append(link)
            else:
                self.vehicles.append(FleetVehicle(len(self.vehicles), f"link{i + 1}", link))

    # --- receiving ----------------------------------------------------------------------------

    def select(self, timeout_s: float, also: Sequence[Link] = ()) -> None:
        """Wait until a link (or one of `also`) has something, at most timeout_s."""
        select.select([*self.links, *also], [], [], timeout_s)

    def poll(self) -> Iterator[tuple[FleetVehicle | None, Link, Message]]:
        for link in self.links:
            for msg in link.poll():
                yield self._demux(link, msg), link, msg

    def _demux(self, link: Link, msg: Message) -> FleetVehicle | None:
        src = _source_system(msg)
        for v in self.vehicles:
            if v.link is not link:
                continue
            if v.sysid == src:
                return v
            if v.sysid is None and _is_autopilot_heartbeat(msg) and link not in self._multi:
                if v.expected_sysid is not None and src != v.expected_sysid:
                    self._warn_once(
                        v, f"sysid {src}", f"{v.name}: sysid {src} answered, expected {v.expected_sysid}: ignored"
                    )
                    return None
                v.sysid = src
                return v
        if link in self._multi and _is_autopilot_heartbeat(msg) and len(self.vehicles) < self.expected:
            if any(v.sysid == src for v in self.vehicles):
                return None  # a known sysid claimed on another link: not this one
            name = f"sysid{src}"
            vehicle = FleetVehicle(len(self.vehicles), name, link, sysid=src)
            self.vehicles.append(vehicle)
            return vehicle
        return None

    def observe(self, v: FleetVehicle, msg: Message) -> None:
        """What a vehicle's own frame says of its state: its last heartbeat, its fix."""
        if _is_autopilot_heartbeat(msg):
            v.heartbeat = msg
            v.fix.needs_home = Autopilot.from_heartbeat(msg).home_is_item0  # its home before a position
        v.fix.update(msg)

    def _warn_once(self, v: FleetVehicle, key: str, text: str) -> None:
        if key not in v.warned:
            v.warned.add(key)
            self.warn(text)

    # --- state --------------------------------------------------------------------------------

    def complete(self) -> bool:
        """Every expected vehicle identified and positioned."""
        return len(self.vehicles) >= self.expected and all(
            v.sysid is not None and v.early_positions and (v.uid_confirmed or not v.own) for v in self.vehicles
        )

    def confirm_identity(self, v: FleetVehicle, msg: Message) -> None:
        """AUTOPILOT_VERSION from an own vehicle: its uid must be the one we started it with."""
        if v.own and msg.get_type() == "AUTOPILOT_VERSION" and msg.get_srcSystem() == v.sysid:
            if msg.uid != v.uid:
                raise PlannerError(
                    f"{v.name}: the vehicle answering on {v.link.endpoint} has uid {msg.uid}, not the {v.uid} "
                    "serve started it with: another program took its port"
                )
            v.uid_confirmed = True

    def request_identity(self, now_s: float) -> None:
        """AUTOPILOT_VERSION, asked of each own vehicle not confirmed yet, at most every START_RESEND_S."""
        for v in self.vehicles:
            if v.own and v.sysid is not None and not v.uid_confirmed and now_s - v.identity_asked_s >= START_RESEND_S:
                v.identity_asked_s = now_s
                v.link.send(
                    mavlink2.MAVLink_command_long_message(
                        v.sysid,
                        1,
                        mavlink2.MAV_CMD_REQUEST_MESSAGE,
                        0,
                        mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )

    def request_home(self) -> None:
        """Ask for HOME_POSITION where a position waits for it (an ArduPilot sends it unasked only
        around its start: a vehicle found later must be asked)."""
        for v in self.vehicles:
            if v.sysid is not None and v.fix.needs_home and v.fix.home is None:
                v.link.send(
                    mavlink2.MAVLink_command_long_message(
                        v.sysid,
                        1,
                        mavlink2.MAV_CMD_REQUEST_MESSAGE,
                        0,
                        mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )

    def missing(self) -> str:
        names = [
            v.name + (f" ({v.fix.why_not()})" if v.sysid is not None and v.fix.why_not() else "")
            for v in self.vehicles
            if v.sysid is None or not v.early_positions or (v.own and not v.uid_confirmed)
        ]
        if len(self.vehicles) < self.expected:
            names.append(
                f"{self.expected - len(self.vehicles)} more on {', '.join(str(k.endpoint) for k in self._multi)}"
            )
        return ", ".join(names)

    def exited(self) -> Iterator[tuple[FleetVehicle, int]]:
        for v in self.vehicles:
            code = v.exit_code()
            if code is not None:
                yield v, code

    def wait_until_complete(
        self,
        on_frame: Callable[[FleetVehicle | None, Message], None],
        *,
        position_interval_s: float,
        fix_timeout_s: float = START_TIMEOUT_S,
        follow_clock: Callable[[], float] | None = None,
    ) -> None:
        """Heartbeat, ask for identities and read until `complete()`; `on_frame` sees every frame;
        `follow_clock` (serve's lockstep clock) is read every turn, so that its own vehicles run
        only as fast as serve reads what they send, from the start (free running, 250 of them
        flooded it: none was heard within the start timeout).

        Positions count for coverage once planning starts (`early_positions`), those heard before
        their vehicle's heartbeat said who it is too. PlannerError: a vehicle exited, two share a
        sysid, or START_TIMEOUT_S (five position intervals if longer: serve's own vehicles report
        in simulated time, slowly at a low speed-up) passed."""
        timeout_s = max(START_TIMEOUT_S, 5 * position_interval_s)
        deadline = time.monotonic() + timeout_s
        # A vehicle that answers but has no fix yet (a real GPS, a SITL starting) may take longer.
        fix_deadline = time.monotonic() + max(timeout_s, fix_timeout_s)
        next_beat = next_home = 0.0
        unclaimed: list[tuple[Link, Message]] = []
        while not self.complete():
            if follow_clock is not None:
                follow_clock()
            now = time.monotonic()
            for v, code in self.exited():
                raise PlannerError(
                    f"{v.name} exited at start with code {code}: {v.process.stop().strip() or 'no message'}"
                )
            heard = len(self.vehicles) >= self.expected and all(v.sysid is not None for v in self.vehicles)
            if now > (fix_deadline if heard else deadline):
                waited = max(timeout_s, fix_timeout_s) if heard else timeout_s
                raise PlannerError(f"no heartbeat and position fix within {waited:.0f} s from {self.missing()}")
            if now >= next_beat:
                self.heartbeat()  # vehicles start their clocks when they first hear us
                next_beat = now + START_RESEND_S
            self.request_identity(now)  # each as soon as its heartbeat said who it is, then again
            if now >= next_home:
                self.request_home()
                next_home = now + 1.0
            self.select(0.05)
            for v, link, msg in self.poll():
                on_frame(v, msg)
                if v is None:
                    if msg.get_type() == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon) and len(unclaimed) < 1000:
                        unclaimed.append((link, msg))  # before its heartbeat said who it is
                    continue
                if msg.get_srcSystem() == v.sysid:
                    self.observe(v, msg)
                    if v.fix.is_position(msg):
                        v.early_positions.append(msg)
                self.confirm_identity(v, msg)
        for link, msg in unclaimed:  # they are in the log: they count for coverage too
            for v in self.vehicles:
                if v.link is link and v.sysid == msg.get_srcSystem() and not v.fix.needs_home:
                    v.early_positions.insert(0, msg)
        sysids = [v.sysid for v in self.vehicles]
        if len(set(sysids)) != len(sysids):
            raise PlannerError(f"two vehicles share a sysid: {sysids}")

    def check_starts(self, grid: Grid, georef: Georef) -> None:
        """PlannerError for a vehicle whose last reported position is outside the flyable area."""
        for v in self.vehicles:
            msg = v.early_positions[-1]  # where it is now
            col, row = georef.latlon_to_cell(msg.lat / 1e7, msg.lon / 1e7)
            if not grid.is_flyable(col, row):
                raise PlannerError(
                    f"{v.name} (sysid {v.sysid}) is at {msg.lat / 1e7:.6f}, {msg.lon / 1e7:.6f}, cell {(col, row)}: "
                    f"outside the map's flyable area (the raster plus {plural(grid.margin_cells, 'cell')}); start it over the map"
                )

    def heartbeat(self) -> None:
        for link in self.links:
            link.send_heartbeat()

    def close(self) -> None:
        for v in self.vehicles:
            if v.process is not None:
                v.process.stop()
        for link in self.links:
            link.close()
