"""A vehicle's life around the stage loop, without I/O: what it is, what it can fly, when it may fly, how it ends.

`planner serve` flies two kinds of vehicle. Its own sim_vehicles are born in the air by default,
armed and flying. A real autopilot (ArduPilot's SITL, a PX4 or ArduPilot aircraft) starts on the
ground, disarmed, in a manual mode, and flies nothing until a ground station uploads a flight,
arms it and switches it to its mission mode. `VehicleLife` takes one vehicle from its first
HEARTBEAT to the stage loop and, at the end, to what `on_finish` says:

1. *What it is* (`Autopilot.from_heartbeat`): ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA: mission
   item 0 is its home, ArduPlane's mode numbers, its parameter names), PX4 (its mode encoding
   and parameter names) or generic (sim_vehicle: MAV_CMD_MISSION_START, its own parameter names).
2. *What it can fly* (`Airframe`): the airspeed, turn rate and acceptance radius read from its
   parameters (ArduPlane: AIRSPEED_CRUISE, ROLL_LIMIT_DEG, WP_RADIUS; the turn rate of a
   coordinated turn at the roll limit, omega = g tan(phi) / v), the config's figure for any it
   does not answer within `PARAM_TRIES` requests; `Airframe.sources` says which came from where.
3. *A position is a fix* (`FixState`): GLOBAL_POSITION_INT at (0, 0), or while the vehicle's own
   GPS_RAW_INT says less than a 3D fix, or its EKF_STATUS_REPORT lacks an absolute horizontal
   position, or (ArduPilot) before it has sent HOME_POSITION, is not a position.
4. *Ready*: with `takeoff`, until its SYS_STATUS reports the pre-arm check healthy (where it
   reports that check at all); each distinct STATUSTEXT of warning severity or worse (ArduPilot's
   "PreArm: ...") is shown once meanwhile. Without `takeoff` serve arms nothing: it waits until
   the vehicle is armed and flying (someone else's decision), says so once, and takes it over in
   the air. A generic vehicle that reports no state at all (base_mode 0) counts as armed.
5. *Fence*: the flyable area as an inclusion polygon (MAV_MISSION_TYPE_FENCE), then
   MAV_CMD_DO_FENCE_ENABLE; FENCE_STATUS breaches are reported and logged.
6. *Takeoff* (after the first stage's upload, which starts with NAV_TAKEOFF): arm, then the
   mission mode, each command repeated every `COMMAND_INTERVAL_S` of wall time until the
   vehicle's HEARTBEAT shows it (a lost COMMAND_ACK is no failure); it then climbs.
7. *Finish*: loiter (the mission's NAV_LOITER_UNLIM: nothing to do), rtl (the RTL mode until it
   orbits within `HOME_REACHED_CELLS` of home) or land (a mission [home, approach, NAV_LAND]).

Every method takes `now_s` (wall time, monotonic) and returns actions: `Send` (frames for the
vehicle) and the scheduler's `Record` and `Say`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, fence_polygon_items
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.errors import PlannerError
from planner.serve.actions import Record, Say
from planner.serve.conventions import Autopilot, vehicle_items
from planner.serve.fix import FixState
from planner.serve.uplinks import Send

__all__ = [
    "Airframe",
    "VehicleLife",
    "climb_out_m",
    "fence_items",
]

Message = mavlink2.MAVLink_message

GRAVITY_M_S2 = 9.80665
PARAM_INTERVAL_S = 0.5  # a PARAM_REQUEST_READ without an answer is sent again after this (wall time)
PARAM_TRIES = 6
COMMAND_INTERVAL_S = 1.0  # arm / mode / fence commands are repeated until the vehicle shows the result
AIRBORNE_M = 20.0  # relative altitude above which an armed vehicle is flying (never above half the mission's)
HOME_REACHED_CELLS = 2.0
SYS_STATUS_WAIT_S = 3.0
FENCE_TRIES = 3  # a failed fence upload is tried again this many times before serve gives up  # a vehicle that sends no SYS_STATUS is taken as ready to arm after this
# Climb-out of a fixed-wing takeoff: a ground roll, then a straight climb. Measured on ArduPlane
# SITL's plane model (docs/ardupilot.md): a 37 m roll, the takeoff item reached at 299 m from home
# at 99.5 m, i.e. about 21 degrees of flight path.
GROUND_ROLL_M = 40.0
CLIMB_ANGLE_DEG = 21.0
PREARM_CHECK = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM_MODE = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
FENCE_TYPE = 1  # MAV_MISSION_TYPE_FENCE


@dataclass(frozen=True)
class Airframe:
    """What one vehicle can fly, and where each figure came from (a parameter id, or "config")."""

    airspeed_m_s: float
    turn_rate_deg_s: float
    acceptance_radius_m: float
    sources: dict[str, str] = field(default_factory=dict)

    @staticmethod
    def from_params(autopilot: Autopilot, values: dict[str, float], cfg: PlannerConfig, cell_size_m: float) -> Airframe:
        """The figures the vehicle answered, the config's for the others (and any it answered out of range)."""
        sources = {}
        airspeed = values.get(autopilot.airspeed_param or "")
        if airspeed is not None and 1.0 <= airspeed <= 400.0:
            sources["airspeed"] = f"{autopilot.airspeed_param} {airspeed:g}"
        else:
            airspeed, sources["airspeed"] = cfg.airspeed_m_s, "config"
        turn = None
        roll = values.get(autopilot.roll_param or "")
        if roll is not None and 1.0 <= roll < 89.0:
            turn = math.degrees(GRAVITY_M_S2 * math.tan(math.radians(roll)) / airspeed)
            sources["turn_rate"] = f"{autopilot.roll_param} {roll:g}"
        rate = values.get(autopilot.turn_rate_param or "")
        if turn is None and rate is not None and 0.0 < rate <= 360.0:
            turn, sources["turn_rate"] = rate, f"{autopilot.turn_rate_param} {rate:g}"
        if turn is None:
            turn, sources["turn_rate"] = cfg.max_turn_rate_deg_s, "config"
        radius = values.get(autopilot.radius_param or "")
        if radius is not None and 0.0 < radius <= 10 * cell_size_m:
            sources["acceptance_radius"] = f"{autopilot.radius_param} {radius:g}"
        else:
            radius, sources["acceptance_radius"] = cfg.acceptance_radius_cells * cell_size_m, "config"
        return Airframe(float(airspeed), float(turn), float(radius), sources)

    @staticmethod
    def of_config(cfg: PlannerConfig, cell_size_m: float, why: str = "config") -> Airframe:
        return Airframe(
            cfg.airspeed_m_s,
            cfg.max_turn_rate_deg_s,
            cfg.acceptance_radius_cells * cell_size_m,
            {"airspeed": why, "turn_rate": why, "acceptance_radius": why},
        )

    @property
    def turn_radius_m(self) -> float:
        return self.airspeed_m_s / math.radians(self.turn_rate_deg_s)

    def describe(self) -> str:
        s = self.sources
        return (
            f"airspeed {self.airspeed_m_s:g} m/s ({s.get('airspeed', '?')}), turn rate {self.turn_rate_deg_s:.1f} deg/s "
            f"({s.get('turn_rate', '?')}), acceptance radius {self.acceptance_radius_m:g} m ({s.get('acceptance_radius', '?')})"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "airspeed_m_s": self.airspeed_m_s,
            "turn_rate_deg_s": self.turn_rate_deg_s,
            "acceptance_radius_m": self.acceptance_radius_m,
            "turn_radius_m": self.turn_radius_m,
            "sources": dict(self.sources),
        }


def fence_items(grid: Grid, georef: Georef, zones_lonlat: Sequence[Any] = ()) -> list[MissionItem]:
    """The flyable area (the raster plus its margin), its outer cell edges, as an inclusion polygon
    (MAV_MISSION_TYPE_FENCE, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1 the vertex count),
    then each no-fly zone (shapely, lon/lat; a circle comes as a polygon) as an exclusion polygon."""
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    cs = georef.cell_size_m
    corners = [(c0, r0), (c1 + 1, r0), (c1 + 1, r1 + 1), (c0, r1 + 1)]
    vertices = [georef.xy_m_to_latlon(c * cs, r * cs) for c, r in corners]
    items = fence_polygon_items(vertices, inclusion=True)
    for zone in zones_lonlat:
        for part in getattr(zone, "geoms", [zone]):  # a MultiPolygon: each of its polygons
            ring = list(part.exterior.coords)[:-1]  # shapely closes the ring; a fence polygon does not
            items += fence_polygon_items([(lat, lon) for lon, lat in ring], inclusion=False, seq0=len(items))
    return items


def climb_out_m(altitude_m: float) -> float:
    """Ground distance from the start of a fixed-wing takeoff to where it levels off at `altitude_m`."""
    return GROUND_ROLL_M + altitude_m / math.tan(math.radians(CLIMB_ANGLE_DEG))


def _command(sysid: int, command: int, *params: float, confirmation: int = 0) -> Message:
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink2.MAVLink_command_long_message(sysid, 1, command, confirmation, *p)


class _Repeat:
    """A command repeated every COMMAND_INTERVAL_S until its owner sees the vehicle do it; the
    result of the last COMMAND_ACK for `command` is kept (a refusal may be temporary: it is retried)."""

    def __init__(self, build: Any, command: int | None = None) -> None:
        self.build = build
        self.command = command
        self.next_s = 0.0
        self.sent = 0
        self.last_result: int | None = None

    def poll(self, now_s: float) -> list[Message]:
        if now_s < self.next_s:
            return []
        self.next_s = now_s + COMMAND_INTERVAL_S
        self.sent += 1
        return [self.build(min(255, self.sent - 1))]


class VehicleLife:
    """One vehicle from its first HEARTBEAT to the stage loop and its end (see the module docstring).

    Phases: "params" -> "fix" -> "fence" -> "ready" (takeoff) or "airborne" (no takeoff) ->
    "prepared" (the daemon may start the stage loop; with takeoff, until its first mission is
    on board) -> "arm" -> "auto" -> "climb" -> "flying"; at the end "finishing" -> "done".
    """

    def __init__(
        self,
        index: int,
        name: str,
        sysid: int,
        heartbeat: Message,
        cfg: PlannerConfig,
        georef: Georef,
        *,
        takeoff: bool,
        read_params: bool,
        fence_items: list[MissionItem] | None,
        client: Any,
        fix: FixState | None = None,
    ) -> None:
        self.index, self.name, self.sysid = index, name, sysid
        self.cfg, self.georef = cfg, georef
        self.autopilot = Autopilot.from_heartbeat(heartbeat)
        self.takeoff = takeoff
        # what the fleet already learnt while it waited for the vehicle (its home, its GPS fix), if given
        self.fix = fix or FixState(needs_home=self.autopilot.home_is_item0)
        self.client = client
        self.fence_items = fence_items
        self.params: dict[str, float] = {}
        self._param_tries = 0 if read_params else PARAM_TRIES
        self._param_next_s = 0.0
        self.airframe: Airframe | None = None
        self.heartbeat = heartbeat
        self.position: Message | None = None  # the last GLOBAL_POSITION_INT that was a position
        self.phase = "params"
        self.statustexts: list[str] = []  # every distinct warning it sent, in order
        self._said_waiting = False
        self._fence_transfer: Any = None
        self._fence_failures = 0
        self._fence_enable: _Repeat | None = None
        self.fence_uploaded = False
        self.fence_breaches = 0
        self._breached = False
        self._repeat: _Repeat | None = None
        self.finish_how: str | None = None
        self.finish_error: str | None = None
        self.landing_transfer: Any = None
        self.phase_since_s = 0.0
        self._prearm_reported = False
        self._prearm_ok = False
        self._sys_status_seen = False

    # --- state ------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        hb = self.heartbeat
        if self.autopilot.name == "generic" and hb.base_mode == 0:
            return True  # reports no state (a MAVSDK vehicle): take its word for flying
        return bool(hb.base_mode & ARMED)

    @property
    def relative_alt_m(self) -> float | None:
        return None if self.position is None else self.position.relative_alt / 1000.0

    @property
    def flying(self) -> bool:
        alt = self.relative_alt_m
        return self.armed and alt is not None and alt >= min(AIRBORNE_M, 0.5 * self.georef.altitude_m)

    @property
    def home(self) -> tuple[float, float, float] | None:
        if self.fix.home is not None:
            return self.fix.home
        if self.position is not None:
            p = self.position
            return (p.lat / 1e7, p.lon / 1e7, (p.alt - p.relative_alt) / 1000.0)
        return None

    @property
    def prepared(self) -> bool:
        return self.phase not in ("params", "fix", "fence", "ready", "airborne")

    def _enter(self, phase: str, now_s: float) -> None:
        self.phase, self.phase_since_s = phase, now_s

    def waiting_for(self) -> str:
        """What it waits for now (for an error when it never comes)."""
        if self.phase == "params":
            return "its parameters"
        if self.phase == "fix":
            return f"a position fix ({self.fix.why_not() or 'no GLOBAL_POSITION_INT'})"
        if self.phase == "fence":
            return "the fence upload"
        if self.phase == "ready":
            last = f"; it said: {self.statustexts[-1]}" if self.statustexts else ""
            return f"ready to arm (pre-arm checks){last}"
        if self.phase == "airborne":
            return "being armed and flying (serve arms nothing without --takeoff)"
        return self.phase

    # --- messages -----------------------------------------------------------------------------

    def on_message(self, msg: Message, now_s: float) -> list[Any]:
        if msg.get_srcSystem() != self.sysid:
            return []
        kind = msg.get_type()
        out: list[Any] = []
        self.fix.update(msg)
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.heartbeat = msg
        elif kind == "GLOBAL_POSITION_INT" and self.fix.is_position(msg):
            self.position = msg
        elif kind == "PARAM_VALUE":
            pid = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
            if pid in self.autopilot.params:
                self.params[pid] = float(msg.param_value)
        elif kind == "SYS_STATUS":
            self._sys_status_seen = True
            self._prearm_reported = bool(msg.onboard_control_sensors_present & PREARM_CHECK)
            self._prearm_ok = bool(msg.onboard_control_sensors_health & PREARM_CHECK)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            if msg.severity <= mavlink2.MAV_SEVERITY_WARNING and text not in self.statustexts:
                self.statustexts.append(text)
                if not self.prepared or self.phase in ("arm", "auto"):
                    out.append(Say(f"{self.name}: {text}"))
                out.append(Record("/planner/vehicle_text", {"sysid": self.sysid, "text": text}, "decsmu.Event"))
        elif kind == "FENCE_STATUS":
            if msg.breach_status and not self._breached:
                self.fence_breaches += 1
                out += [
                    Say(f"{self.name}: fence breached (breach {msg.breach_count}, type {msg.breach_type})"),
                    Record(
                        "/planner/fence_breach",
                        {"sysid": self.sysid, "breach_count": msg.breach_count, "breach_type": msg.breach_type},
                        "decsmu.Event",
                    ),
                ]
            self._breached = bool(msg.breach_status)
        elif kind == "COMMAND_ACK":
            for repeat in (self._repeat, self._fence_enable):
                if repeat is not None and repeat.command == msg.command:
                    repeat.last_result = msg.result
        elif kind == "MISSION_CURRENT" and self.finish_how == "land" and self.landing_transfer is None:
            # Exactly the item set: a vehicle that keeps its index over an upload still reports its old one.
            if self._repeat is not None and msg.seq == (1 if self.autopilot.home_is_item0 else 0):
                self._repeat.next_s = math.inf  # the landing mission is current: stop sending, wait for the touchdown
        for transfer in (self._fence_transfer, self.landing_transfer):
            if transfer is not None:
                out.append(Send(self.index, transfer.handle(msg, now_s)))
        return out + self._advance(now_s)

    def poll(self, now_s: float) -> list[Any]:
        out: list[Any] = []
        if self.phase == "params" and self._param_tries < PARAM_TRIES and now_s >= self._param_next_s:
            self._param_tries += 1
            self._param_next_s = now_s + PARAM_INTERVAL_S
            out.append(
                Send(
                    self.index,
                    [
                        mavlink2.MAVLink_param_request_read_message(self.sysid, 1, pid.encode(), -1)
                        for pid in self.autopilot.params
                        if pid not in self.params
                    ],
                )
            )
        for transfer in (self._fence_transfer, self.landing_transfer):
            if transfer is not None:
                out.append(Send(self.index, transfer.poll(now_s)))
        for repeat in (self._fence_enable, self._repeat):
            if repeat is not None:
                out.append(Send(self.index, repeat.poll(now_s)))
        return out + self._advance(now_s)

    # --- phases -------------------------------------------------------------------------------

    def _advance(self, now_s: float) -> list[Any]:
        out: list[Any] = []
        if self.phase == "params":
            if all(p in self.params for p in self.autopilot.params) or (
                self._param_tries >= PARAM_TRIES and now_s >= self._param_next_s
            ):
                self.airframe = Airframe.from_params(self.autopilot, self.params, self.cfg, self.georef.cell_size_m)
                self._enter("fix", now_s)
        if self.phase == "fix" and self.position is not None:
            self._enter("fence", now_s)
            if self.fence_items:
                self._fence_transfer = self.client.begin_upload(self.fence_items)
                out.append(Send(self.index, self._fence_transfer.start(now_s)))
        if self.phase == "fence":
            out += self._fence_step(now_s)
        if self.phase == "ready" and self._ready_to_arm(now_s):
            self._enter("prepared", now_s)
        if self.phase == "airborne":
            if self.flying:
                self._enter("prepared", now_s)
            elif not self._said_waiting:
                self._said_waiting = True
                out.append(
                    Say(f"{self.name}: waiting for it to be armed and flying (serve arms nothing without --takeoff)")
                )
        if self.phase == "arm" and self.heartbeat.base_mode & ARMED:
            self._repeat = self._mode_repeat(self.autopilot.auto_mode)
            self._enter("auto", now_s)
            out.append(Record("/planner/vehicle_armed", {"sysid": self.sysid}, "decsmu.Event"))
        if self.phase == "auto" and self.autopilot.in_mode(self.heartbeat, self.autopilot.auto_mode):
            self._repeat = None
            self._enter("climb", now_s)
            out.append(Say(f"{self.name}: armed, in its mission mode: taking off", detail=True))
            out.append(Record("/planner/vehicle_auto", {"sysid": self.sysid}, "decsmu.Event"))
        if self.phase == "finishing":
            out += self._finish_step(now_s)
        return out

    def _ready_to_arm(self, now_s: float) -> bool:
        """Its SYS_STATUS says the pre-arm checks pass; a vehicle that reports no such check is ready
        with its fix, one that sends no SYS_STATUS at all after SYS_STATUS_WAIT_S."""
        if self._prearm_reported:
            return self._prearm_ok
        return self._sys_status_seen or now_s - self.phase_since_s > SYS_STATUS_WAIT_S

    def _fence_step(self, now_s: float) -> list[Any]:
        out: list[Any] = []
        t = self._fence_transfer
        if t is not None and t.done:
            self._fence_transfer = None
            if t.error is not None:
                self._fence_failures += 1
                if self._fence_failures > FENCE_TRIES:
                    raise PlannerError(f"{self.name} (sysid {self.sysid}): fence upload failed: {t.error}")
                # A lossy link, or an autopilot whose own timers ran out (they run at its speed-up):
                # again, after the vehicle's own timeout if it said it was busy.
                self._fence_transfer = self.client.begin_upload(self.fence_items)
                return [Say(f"{self.name}: fence upload failed ({t.error}); again", detail=True),
                        Send(self.index, self._fence_transfer.start(now_s))]  # fmt: skip
            self.fence_uploaded = True
            self._fence_enable = _Repeat(
                lambda c: _command(self.sysid, mavlink2.MAV_CMD_DO_FENCE_ENABLE, 1.0, confirmation=c),
                mavlink2.MAV_CMD_DO_FENCE_ENABLE,
            )
            out.append(
                Record(
                    "/planner/fence",
                    {"sysid": self.sysid, "items": len(self.fence_items or [])},
                    "decsmu.Event",
                )
            )
        if self._fence_transfer is None and self._fence_enable is not None:
            result = self._fence_enable.last_result
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._fence_enable = None
            elif self._fence_enable.sent > 10:
                answer = "no answer" if result is None else f"refused (MAV_RESULT {result})"
                raise PlannerError(f"{self.name} (sysid {self.sysid}): MAV_CMD_DO_FENCE_ENABLE {answer}, 10 times")
        if self._fence_transfer is None and self._fence_enable is None:
            self._enter("ready" if self.takeoff else "airborne", now_s)
        return out

    def _mode_repeat(self, mode: tuple[int, int] | None) -> _Repeat:
        if mode is None:
            return _Repeat(
                lambda c: _command(self.sysid, mavlink2.MAV_CMD_MISSION_START, 0.0, 0.0, confirmation=c),
                mavlink2.MAV_CMD_MISSION_START,
            )
        main, sub = mode
        return _Repeat(
            lambda c: _command(
                self.sysid, mavlink2.MAV_CMD_DO_SET_MODE, float(CUSTOM_MODE), float(main), float(sub), confirmation=c
            ),
            mavlink2.MAV_CMD_DO_SET_MODE,
        )

    def mission_uploaded(self, now_s: float) -> list[Any]:
        """Its first mission (the takeoff) is on board: arm it."""
        if self.phase != "prepared" or not self.takeoff:
            return []
        self._repeat = _Repeat(
            lambda c: _command(self.sysid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, confirmation=c),
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
        )
        self._enter("arm", now_s)
        return [Say(f"{self.name}: arming", detail=True)] + self._advance(now_s)

    def took_off(self, now_s: float) -> None:
        if self.phase == "climb":
            self._enter("flying", now_s)

    # --- the end ------------------------------------------------------------------------------

    def finish(self, how: str, now_s: float) -> list[Any]:
        """After the last stage: loiter (nothing to do), rtl or land."""
        self.finish_how = how
        never_flew = self.takeoff and self.phase in ("prepared", "arm", "auto")
        if how == "loiter" or not self.prepared or never_flew:
            self._enter("done", now_s)
            return []
        self._enter("finishing", now_s)
        if how == "rtl":
            if self.autopilot.rtl_mode is None:
                self._repeat = _Repeat(
                    lambda c: _command(self.sysid, mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, confirmation=c),
                    mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                )
            else:
                self._repeat = self._mode_repeat(self.autopilot.rtl_mode)
            return [Say(f"{self.name}: returning home", detail=True)]
        self.landing_transfer = self.client.begin_upload(self.landing_items())
        return [Send(self.index, self.landing_transfer.start(now_s)), Say(f"{self.name}: landing at home", detail=True)]

    def landing_items(self) -> list[MissionItem]:
        """[home,] an approach waypoint on the vehicle's side of home, NAV_LAND at home."""
        home = self.home
        assert home is not None and self.position is not None
        lat0, lon0, _ = home
        alt = self.georef.altitude_m
        approach_m = alt / math.tan(math.radians(4.0))  # a 4-degree glide from the approach point
        p = self.position
        home_xy = self.georef.latlon_to_xy_m(lat0, lon0)  # metres east and south of the map's corner
        east, south = (a - b for a, b in zip(self.georef.latlon_to_xy_m(p.lat / 1e7, p.lon / 1e7), home_xy))
        norm = math.hypot(east, south) or 1.0
        lat, lon = self.georef.xy_m_to_latlon(
            home_xy[0] + east / norm * approach_m, home_xy[1] + south / norm * approach_m
        )
        approach = MissionItem.waypoint(0, lat, lon, alt)
        land = replace(MissionItem.waypoint(1, lat0, lon0, 0.0), command=mavlink2.MAV_CMD_NAV_LAND)
        return vehicle_items([approach, land], home=home, home_is_item0=self.autopilot.home_is_item0, takeoff=False)

    def _finish_step(self, now_s: float) -> list[Any]:
        out: list[Any] = []
        if self.finish_how == "rtl":
            if (
                self._repeat is not None
                and self.autopilot.rtl_mode is not None
                and self.autopilot.in_mode(self.heartbeat, self.autopilot.rtl_mode)
            ):
                self._repeat = None
            elif (
                self._repeat is not None
                and self._repeat.last_result == mavlink2.MAV_RESULT_ACCEPTED
                and (self.autopilot.rtl_mode is None)
            ):
                self._repeat = None
            if self._repeat is None and self._near_home():
                self._enter("done", now_s)
                out.append(Record("/planner/vehicle_home", {"sysid": self.sysid}, "decsmu.Event"))
        elif self.finish_how == "land":
            t = self.landing_transfer
            if t is not None and t.done:
                self.landing_transfer = None
                if t.error is not None:
                    self.finish_error = f"landing mission upload failed: {t.error}"
                    self._enter("done", now_s)
                    return [Say(f"{self.name}: {self.finish_error}")]
                first = 1 if self.autopilot.home_is_item0 else 0
                self._repeat = _Repeat(lambda c: mavlink2.MAVLink_mission_set_current_message(self.sysid, 1, first))
            if self._repeat is not None and self.landing_transfer is None and not self.heartbeat.base_mode & ARMED:
                self._repeat = None
                self._enter("done", now_s)
                out.append(Record("/planner/vehicle_landed", {"sysid": self.sysid}, "decsmu.Event"))
        return out

    def _near_home(self) -> bool:
        home, p = self.home, self.position
        if home is None or p is None:
            return False
        col, row = self.georef.latlon_to_cell_frac(p.lat / 1e7, p.lon / 1e7)
        hc, hr = self.georef.latlon_to_cell_frac(home[0], home[1])
        return math.hypot(col - hc, row - hr) <= HOME_REACHED_CELLS
