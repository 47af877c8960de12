"""Each vehicle's lifecycle (planner.serve.lifecycle) driven over its link, before the first stage and
after the last: its parameters, fix, fence and readiness (takeoff) or flight (no takeoff), then
what --on-finish says. Serve's own airborne vehicles need none of it (no lifecycle: None).

The daemon's stage loop feeds the lifecycles too (`poll`, `on_message`, `mission_uploaded`):
a takeoff arms once its first mission is on board.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from decsmu_base.georef import Georef
from decsmu_base.headings import compass_deg_to_heading
from mission_io.client import MissionClient
from mission_io.recorder import Recorder
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.errors import PlannerError
from planner.serve.actions import Record, Say
from planner.serve.fleet import FleetVehicle
from planner.serve.lifecycle import VehicleLife, climb_out_m, fence_items
from planner.serve.relay import Message, Relay
from planner.serve.report import ServeResult
from planner.serve.scheduler import Scheduler
from planner.serve.uplinks import Send, Uplinks

__all__ = ["HEARTBEAT_PERIOD_S", "Lives"]

HEARTBEAT_PERIOD_S = 1.0


class Lives:
    """The vehicles' lifecycles, by vehicle index (None: one of serve's own airborne vehicles).
    `say` prints a line for the user; `check_stop` raises when the run is to stop (a signal)."""

    def __init__(
        self,
        cfg: PlannerConfig,
        grid: Grid,
        georef: Georef,
        relay: Relay,
        recorder: Recorder,
        result: ServeResult,
        *,
        say: Callable[..., None],
        check_stop: Callable[[], None],
        zones_lonlat: Sequence[Any] = (),
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.now = now  # the loop's clock (the daemon's); deadlines of ready_timeout_s are wall time
        self.zones_lonlat = zones_lonlat  # the map's no-fly zones: exclusion polygons of the fence
        self.grid = grid
        self.georef = georef
        self.relay = relay
        self.fleet = relay.fleet
        self.recorder = recorder
        self.result = result
        self._say = say
        self._check_stop = check_stop
        self.by_index: list[VehicleLife | None] = []
        self.scheduler: Scheduler | None = None  # told when a vehicle starts flying its mission (`configure`)

    def of(self, index: int) -> VehicleLife | None:
        return self.by_index[index] if self.by_index else None

    def active(self) -> list[VehicleLife]:
        return [life for life in self.by_index if life is not None]

    # --- before the first stage ---------------------------------------------------------------

    def prepare(self, client_of: Callable[[FleetVehicle], MissionClient]) -> None:
        """Each vehicle's parameters, fix, fence and readiness (takeoff) or flight (no takeoff),
        before the first stage is planned; `client_of(v)` is vehicle v's one mission client."""
        cfg = self.cfg
        fence = fence_items(self.grid, self.georef, self.zones_lonlat) if cfg.fence_on else None
        for v in self.fleet.vehicles:
            if v.own and not cfg.takeoff and fence is None:
                self.by_index.append(None)
                continue
            life = VehicleLife(
                v.index, v.name, v.sysid, v.heartbeat, cfg, self.georef,
                takeoff=cfg.takeoff, read_params=not v.own, fence_items=fence, client=client_of(v), fix=v.fix,
            )  # fmt: skip
            life.position = v.early_positions[-1]
            self.by_index.append(life)
        lives = self.active()

        def waiting() -> list[VehicleLife]:
            for v, code in self.fleet.exited():
                raise PlannerError(f"{v.name} exited with code {code} before its mission")
            return [life for life in lives if not life.prepared]

        late = self.run(lives, waiting)
        if late:
            raise PlannerError(
                f"{late[0].name} (sysid {late[0].sysid}): not ready within {cfg.ready_timeout_s:g} s: "
                f"waiting for {late[0].waiting_for()}"
            )
        for life in lives:
            v = self.fleet.vehicles[life.index]
            # Where it stands or what it flew before serve took it over is not the search.
            v.early_positions = [] if cfg.takeoff else [life.position]
            self.result.vehicles.append(self._describe(life))

    def _describe(self, life: VehicleLife) -> dict[str, Any]:
        """The start line of one vehicle (what it is, what it flies and where each figure came from), logged."""
        frame = "fixed wing" if life.autopilot.fixed_wing else f"MAV_TYPE {life.heartbeat.type}"
        self._say(f"{life.name} (sysid {life.sysid}): {life.autopilot.name}, {frame}; {life.airframe.describe()}")
        turn_radius_m, cell_m = life.airframe.turn_radius_m, self.georef.cell_size_m
        if turn_radius_m * math.tan(math.radians(22.5)) > 0.5 * cell_m:
            self._say(
                f"warning: {life.name} turns on a radius of {turn_radius_m:.0f} m: a 45-degree grid turn needs more "
                f"than half a {cell_m:g} m cell"
            )
        data = {"sysid": life.sysid, "autopilot": life.autopilot.name, "fixed_wing": life.autopilot.fixed_wing}
        data.update(life.airframe.to_json())
        self.recorder.record_event("/planner/vehicle", data, time.time_ns())
        return data

    def configure(self, scheduler: Scheduler) -> None:
        """The lifecycle's figures and conventions into the scheduler, and the takeoffs' first stages;
        from now on the scheduler hears when a vehicle starts flying its mission."""
        self.scheduler = scheduler
        for life in self.by_index:
            if life is None:
                continue
            scheduler.set_airspeed(life.index, life.airframe.airspeed_m_s)
            scheduler.set_conventions(
                life.index,
                home_is_item0=life.autopilot.home_is_item0,
                keeps_current=life.autopilot.keeps_current_on_upload,
                home=life.home,
            )
            if self.cfg.takeoff:
                col, row, heading = self._climb_out(life)
                scheduler.set_launch(life.index, col, row, heading)

    def _climb_out(self, life: VehicleLife) -> tuple[int, int, int]:
        """Where a takeoff along the vehicle's heading levels off at the mission's altitude (the cell
        and the grid heading its first stage starts with)."""
        p = life.position
        compass_deg = p.hdg / 100.0 if p.hdg != 65535 else 0.0
        col_f, row_f = self.georef.latlon_to_cell_frac(p.lat / 1e7, p.lon / 1e7)
        d_cells = climb_out_m(self.georef.altitude_m) / self.georef.cell_size_m
        col_f += d_cells * math.sin(math.radians(compass_deg))
        row_f -= d_cells * math.cos(math.radians(compass_deg))
        col, row = self.grid.clamp_flyable(math.floor(col_f), math.floor(row_f))
        return col, row, compass_deg_to_heading(compass_deg)

    # --- during the stages (the daemon's loop) ------------------------------------------------

    def apply(self, life: VehicleLife, actions: list) -> None:
        now_ns = time.time_ns()
        for action in actions:
            if isinstance(action, Send):
                life.client.send_all(action.messages)
            elif isinstance(action, Record):
                self.recorder.record_event(action.topic, action.data, now_ns, schema_name=action.schema)
                if action.topic == "/planner/vehicle_auto" and self.scheduler is not None:
                    self.scheduler.progress(life.index, self.now())  # it starts flying its mission now
                if action.topic == "/planner/fence_breach":
                    self.result.fence_breaches += 1
            elif isinstance(action, Say):
                self._say(action.text, action.detail)

    def poll(self, now: float) -> None:
        for life in self.by_index:
            if life is not None:
                self.apply(life, life.poll(now))

    def on_message(self, index: int, msg: Message, now: float) -> None:
        life = self.of(index)
        if life is not None:
            self.apply(life, life.on_message(msg, now))

    def mission_uploaded(self, index: int) -> None:
        life = self.of(index)
        if life is not None:  # its first mission (the takeoff) is on board: arm it
            self.apply(life, life.mission_uploaded(self.now()))

    # --- after the last stage -----------------------------------------------------------------

    def finish(self, uplinks: Uplinks) -> None:
        """After the last stage: each vehicle with a lifecycle does what --on-finish says, until done."""
        lives = self.active()
        how = self.cfg.on_finish
        if how == "loiter" or not lives:
            return
        now = self.now()
        for send in uplinks.cancel(now):  # a read-back still running: the vehicle holds its mission
            uplinks[send.index].client.send_all(send.messages)
        for life in lives:
            self.apply(life, life.finish(how, now))

        late = self.run(lives, lambda: [life for life in lives if life.phase != "done"])
        if late:
            names = ", ".join(life.name for life in late)
            self._say(f"warning: --on-finish {how}: {names} not done within {self.cfg.ready_timeout_s:g} s")
            return
        self._say(f"--on-finish {how}: every vehicle done", detail=True)

    def run(self, lives: list[VehicleLife], waiting: Callable[[], list[VehicleLife]]) -> list[VehicleLife]:
        """Feed the lifecycles the vehicles' frames (recorded, forwarded) and the time until
        `waiting()` is empty, or ready_timeout_s of wall time passed: those still waiting then."""
        deadline = time.monotonic() + self.cfg.ready_timeout_s
        next_beat = 0.0
        now = self.relay.wait(0.0)
        while late := waiting():
            self._check_stop()
            if time.monotonic() > deadline:
                return late
            if now >= next_beat:
                self.fleet.heartbeat()
                next_beat = now + HEARTBEAT_PERIOD_S
            for life in lives:
                self.apply(life, life.poll(now))
            now = self.relay.wait(0.01)  # then every frame received by this time (Relay.wait)
            for v, msg in self.relay.frames():
                life = self.by_index[v.index] if v is not None else None
                if life is not None:
                    self.apply(life, life.on_message(msg, now))
        return []
