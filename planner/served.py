"""A served run without sockets: `planner serve`'s scheduler flying sim_vehicle's flight, in-process.

`planner serve` plans asynchronously (planner.scheduler: each vehicle plans its next stage when
its mission nears its end, from the end it is predicted to reach, over the map its reported
positions built), and its vehicles fly Eq. 4 with waypoint guidance (sim_vehicle.flight), so they
cut the corners of the grid path they are sent. The offline loop (planner.offline) does neither:
every UAV plans at each stage boundary, in a fixed order, and flies its grid path exactly. A
weight set tuned offline can therefore be worse in serve (BENCHMARKS.md Sec. 19). This loop is
serve's: the same Scheduler, fed real MAVLink messages (GLOBAL_POSITION_INT, MISSION_ITEM_REACHED,
MISSION_CURRENT, encoded with each vehicle's sysid) from the same Flight sim_vehicle steps, at
the same simulation rate, position rate, acceptance radius, speed-up and upload lead. What it
leaves out is the radio: an upload is done the moment it is asked for (no latency, no loss), and
time is simulated, so a run takes what its planning takes, about 1 s for Malta, and a seed fixes
it. What serve adds on top is measured by serve itself (`planner serve --json`).

`served_run(mission_map, cfg, starts)` -> ServedRun: coverage per stage (the scheduler's stage
records, as `planner serve --json` has them), turns, uploads, the median planning time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission_io.georef import Georef
from mission_io.headings import heading_to_compass_deg
from mission_io.link import mavlink2, new_codec
from mission_io.missions import MissionItem
from planner.config import PlannerConfig
from planner.daemon import resolve_speedup
from planner.decsmu import Grid
from planner.errors import PlannerError
from planner.maps import MissionMap
from planner.scheduler import Scheduler, SetCurrent, Upload
from sim_vehicle.dynamics import State, compass_deg_to_theta
from sim_vehicle.flight import Flight, Target
from sim_vehicle.vehicle import COMPONENT_ID, VehicleConfig, position_message

__all__ = ["ServedRun", "served_run"]

# A run that has not ended its stages after this many simulated seconds per planned cell has stalled.
STALL_FACTOR = 20.0


@dataclass(frozen=True)
class ServedRun:
    coverage_per_stage: list[float]
    turns_per_uav: list[int]
    uploads: int
    planning_time_per_stage_s: list[float]
    sim_time_s: float


class _Vehicle:
    """One vehicle as sim_vehicle is one, without its socket: home, Flight, mission, current item."""

    def __init__(self, sysid: int, home: Georef, flight: Flight) -> None:
        self.sysid = sysid
        self.home = home
        self.flight = flight
        self.codec = new_codec(sysid, COMPONENT_ID)
        self.items: list[MissionItem] = []
        self.version = 0
        self.seq = 0

    def load(self, items: list[MissionItem]) -> None:
        """A completed upload: the mission replaced, item 0 current (as MissionServer does)."""
        self.items, self.version, self.seq = items, self.version + 1, 0
        targets = []
        for item in items:
            east_m, south_m = self.home.latlon_to_xy_m(item.lat_deg, item.lon_deg)
            targets.append(Target(east_m, -south_m, item.z, item.command, item.param3))
        self.flight.set_targets(targets)

    def message(self, msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
        msg.pack(self.codec)  # the header: our sysid, as the scheduler checks
        return msg

    def step(self) -> list[mavlink2.MAVLink_message]:
        """One simulation step -> the mission messages it sends (SimVehicle._step's)."""
        self.flight.update_plan(self.version, self.seq)
        reached = self.flight.step(self.seq)
        if reached is None:
            return []
        seq, waypoint = reached
        if waypoint:
            self.seq = seq + 1
        current = mavlink2.MAVLink_mission_current_message(min(self.seq, 65535))
        return [self.message(mavlink2.MAVLink_mission_item_reached_message(seq)), self.message(current)]


def served_run(mission_map: MissionMap, cfg: PlannerConfig, starts: np.ndarray | None = None) -> ServedRun:
    """Fly cfg.stages stages the way `planner serve` does (the module docstring); `starts` (n, 3)
    (col, row, heading) default to the map's (mission_map.start_array)."""
    georef = mission_map.georef
    grid = Grid.for_config(mission_map.mission, cfg)
    speedup = resolve_speedup(cfg, georef.cell_size_m)
    starts = mission_map.start_array(cfg.n_uavs) if starts is None else np.asarray(starts)
    scheduler = Scheduler(grid, georef, cfg, len(starts), speedup=speedup, keep_tracks=False)
    climb_rate_m_s = VehicleConfig.climb_rate_m_s
    dt_s = 1.0 / cfg.sim_rate_hz
    vehicles = []
    for i, (col, row, heading) in enumerate(starts.tolist()):
        lat, lon = georef.cell_to_latlon(col, row)
        flight = Flight(
            State(0.0, 0.0, compass_deg_to_theta(heading_to_compass_deg(heading))),
            georef.altitude_m,
            airspeed_m_s=cfg.airspeed_m_s,
            max_turn_rate_rad_s=math.radians(cfg.max_turn_rate_deg_s),
            acceptance_radius_m=cfg.acceptance_radius_cells * georef.cell_size_m,
            climb_rate_m_s=climb_rate_m_s,
            dt_s=dt_s,
        )
        vehicles.append(_Vehicle(i + 1, Georef(lat, lon, 1.0, georef.altitude_m), flight))
        scheduler.identify(i, i + 1, 0.0)
    position_interval_s = georef.cell_size_m / cfg.airspeed_m_s / cfg.positions_per_cell
    cell_s = georef.cell_size_m / cfg.airspeed_m_s
    limit_s = STALL_FACTOR * cell_s * math.sqrt(2.0) * cfg.horizon_steps * (cfg.stages + 1)
    steps, next_position_s = 0, 0.0
    while not scheduler.finished:
        t_s = steps * dt_s  # simulated; the scheduler's clock is wall time: t / speed-up
        now_s = t_s / speedup
        if steps:
            for i, v in enumerate(vehicles):
                for msg in v.step():
                    _apply(scheduler, vehicles, scheduler.on_message(i, msg, now_s), now_s)
        if t_s >= next_position_s:
            for i, v in enumerate(vehicles):
                lat, lon = v.home.xy_m_to_latlon(v.flight.state.x_m, -v.flight.state.y_m)
                msg = v.message(position_message(v.flight, lat, lon, int(1000 * t_s)))
                _apply(scheduler, vehicles, scheduler.on_message(i, msg, now_s), now_s)
            next_position_s += position_interval_s
        _apply(scheduler, vehicles, scheduler.tick(now_s), now_s)
        if t_s > limit_s:
            raise PlannerError(f"served run: stage {len(scheduler.stages) + 1} not ended after {t_s:.0f} simulated s")
        steps += 1
    return ServedRun(
        [s.coverage for s in scheduler.stages],
        [v.turns for v in scheduler.vehicles],
        scheduler.uploads,
        [s.planning_time_s for s in scheduler.stages],
        steps * dt_s,
    )


def _apply(scheduler: Scheduler, vehicles: list[_Vehicle], actions: list, now_s: float) -> None:
    """Perform the scheduler's actions at once: an upload is done the moment it is asked for."""
    for action in actions:
        if isinstance(action, Upload):
            vehicles[action.index].load(action.items)
            _apply(scheduler, vehicles, scheduler.upload_finished(action.index, now_s), now_s)
        elif isinstance(action, SetCurrent):
            vehicles[action.index].seq = action.seq
