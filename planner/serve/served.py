"""A served run without sockets: `planner serve`'s scheduler flying sim_vehicle's flight, in-process.

`planner serve` plans asynchronously (planner.serve.scheduler: each vehicle plans its next stage when
its mission nears its end, from the end it is predicted to reach, over the map its reported
positions built), and its vehicles fly Eq. 4 with waypoint guidance (sim_vehicle.flight), so they
cut the corners of the grid path they are sent. The offline loop (planner.study.offline) does neither:
every UAV plans at each stage boundary, in a fixed order, and flies its grid path exactly. A
weight set tuned offline can therefore be worse in serve (BENCHMARKS.md, "Coverage mode territory"). This loop is
serve's: the same Scheduler, fed real MAVLink messages (GLOBAL_POSITION_INT, MISSION_ITEM_REACHED,
MISSION_CURRENT, encoded with each vehicle's sysid) from the same Flight sim_vehicle steps, at
the same simulation rate, position rate, acceptance radius, speed-up and upload lead.

What it leaves out is the radio. An upload is done after a latency drawn from a seeded generator
(0.05-1 cell of flight: what planning and an upload take in serve, idle to loaded); the vehicle
flies on meanwhile, and the waypoints it passed are skipped, as in serve. No upload is lost.
Time is simulated, so a run takes what its planning takes (1.6 s for Malta's 60 stages) and the
seeds fix it. What serve adds on top is measured by serve itself (`planner serve --json`).

`served_run(mission_map, cfg, starts)` -> ServedRun: coverage per stage (the scheduler's stage
records, as `planner serve --json` has them), turns, uploads, planning times, the gaps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from decsmu_base.georef import Georef
from decsmu_base.headings import heading_to_compass_deg
from mission_io.link import mavlink2, new_codec
from mission_io.missions import MissionItem
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import MissionMap
from planner.errors import PlannerError
from planner.serve.daemon import resolve_speedup
from planner.serve.scheduler import Scheduler, SetCurrent, Upload
from sim_vehicle.config import COMPONENT_ID, VehicleConfig
from sim_vehicle.dynamics import State, compass_deg_to_theta
from sim_vehicle.flight import Flight, mission_targets
from sim_vehicle.telemetry import position_message

__all__ = ["ServedRun", "served_run"]

# An upload is done this long after it is asked for, in cells of flight (drawn uniformly): in serve,
# planning plus an upload and its read-back took a median 7 ms (idle) to 33-47 ms (loaded) of wall
# time, at most 45-360 ms (BENCHMARKS.md, "Long runs"), against 50 ms a cell at serve's default speed-up.
# The vehicles circle until their first mission comes, so its latency sets their phases.
UPLOAD_LATENCY_CELLS = (0.05, 1.0)
# A run that has not ended its stages after this many simulated seconds per planned cell has stalled.
STALL_FACTOR = 20.0


@dataclass(frozen=True)
class ServedRun:
    coverage_per_stage: list[float]
    turns_per_uav: list[int]
    uploads: int
    planning_time_per_stage_s: list[float]
    gaps_s: list[float]  # simulated seconds a vehicle circled between two stages (0: its mission came in time)
    skipped_waypoints: int  # waypoints passed while their upload ran (SetCurrent skipped them)
    sim_time_s: float


class _Vehicle:
    """One vehicle as sim_vehicle is one, without its socket: home, Flight, mission, current item."""

    def __init__(self, sysid: int, home: Georef, flight: Flight) -> None:
        self.sysid = sysid
        self.home = home
        self.flight = flight
        self.codec = new_codec(sysid, COMPONENT_ID)
        self.version = 0  # of its mission, as MissionServer counts them
        self.seq = 0

    def load(self, items: list[MissionItem]) -> None:
        """A completed upload: the mission replaced, item 0 current (as MissionServer does)."""
        self.version, self.seq = self.version + 1, 0
        self.flight.set_targets(mission_targets(items, self.home))

    def message(self, msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
        msg.pack(self.codec)  # the header: our sysid, as the scheduler checks
        return msg

    def step(self) -> list[mavlink2.MAVLink_message]:
        """One simulation step -> the mission messages it sends (sim_vehicle.core.VehicleCore.step's)."""
        self.flight.update_plan(self.version, self.seq)
        reached = self.flight.step(self.seq)
        if reached is None:
            return []
        seq, waypoint = reached
        if waypoint:
            self.seq = seq + 1
        current = mavlink2.MAVLink_mission_current_message(min(self.seq, 65535))
        return [self.message(mavlink2.MAVLink_mission_item_reached_message(seq)), self.message(current)]


def served_run(
    mission_map: MissionMap,
    cfg: PlannerConfig,
    starts: np.ndarray | None = None,
    *,
    upload_latency_cells: tuple[float, float] = UPLOAD_LATENCY_CELLS,
    latency_seed: int = 0,
) -> ServedRun:
    """Fly cfg.stages stages the way `planner serve` does (the module docstring); `starts` (n, 3)
    (col, row, heading) default to the map's (mission_map.start_array). Each upload is done after
    a latency drawn uniformly from `upload_latency_cells` (cells of flight; (0, 0): at once) by a
    generator seeded with `latency_seed`."""
    georef = mission_map.georef
    grid = Grid.for_config(mission_map, cfg)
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
    cell_s = georef.cell_size_m / cfg.airspeed_m_s
    position_interval_s = cell_s / cfg.positions_per_cell
    limit_s = STALL_FACTOR * cell_s * math.sqrt(2.0) * cfg.horizon_steps * (cfg.stages + 1)
    link = _Link(scheduler, vehicles, np.random.default_rng(latency_seed), upload_latency_cells, cell_s / speedup)
    steps, next_position_s = 0, 0.0
    while not scheduler.finished:
        t_s = steps * dt_s  # simulated; the scheduler's clock is wall time: t / speed-up
        now_s = t_s / speedup
        link.deliver(now_s)
        if steps:
            for i, v in enumerate(vehicles):
                for msg in v.step():
                    link.apply(scheduler.on_message(i, msg, now_s), now_s)
        if t_s >= next_position_s:
            for i, v in enumerate(vehicles):
                lat, lon = v.home.xy_m_to_latlon(v.flight.state.x_m, -v.flight.state.y_m)
                msg = v.message(position_message(v.flight, lat, lon, int(1000 * t_s)))
                link.apply(scheduler.on_message(i, msg, now_s), now_s)
            next_position_s += position_interval_s
        link.apply(scheduler.tick(now_s), now_s)
        if t_s > limit_s:
            raise PlannerError(f"served run: stage {len(scheduler.stages) + 1} not ended after {t_s:.0f} simulated s")
        steps += 1
    return ServedRun(
        [s.coverage for s in scheduler.stages],
        [v.turns for v in scheduler.vehicles],
        scheduler.uploads,
        [s.planning_time_s for s in scheduler.stages],
        list(scheduler.gaps_s),
        link.skipped_waypoints,
        steps * dt_s,
    )


class _Link:
    """The uplink, without a radio: an upload is done `latency` later (the vehicle flies its old
    mission meanwhile, as it does in serve), then the scheduler hears of it (upload_finished) and
    a SetCurrent skips what the vehicle passed during the upload."""

    def __init__(
        self,
        scheduler: Scheduler,
        vehicles: list[_Vehicle],
        rng: np.random.Generator,
        latency_cells: tuple[float, float],
        cell_wall_s: float,
    ) -> None:
        self.scheduler, self.vehicles, self.rng = scheduler, vehicles, rng
        self.latency_cells, self.cell_wall_s = latency_cells, cell_wall_s
        self.in_flight: list[tuple[float, Upload]] = []
        self.skipped_waypoints = 0

    def apply(self, actions: list, now_s: float) -> None:
        for action in actions:
            if isinstance(action, Upload):
                latency_s = self.rng.uniform(*self.latency_cells) * self.cell_wall_s
                self.in_flight.append((now_s + latency_s, action))
            elif isinstance(action, SetCurrent):
                self.vehicles[action.index].seq = action.seq
                self.skipped_waypoints += action.seq

    def deliver(self, now_s: float) -> None:
        """Finish the uploads whose time has come (each vehicle has at most one in flight)."""
        done = [u for t, u in self.in_flight if t <= now_s]
        if done:
            self.in_flight = [(t, u) for t, u in self.in_flight if t > now_s]
            for upload in done:
                self.vehicles[upload.index].load(upload.items)
                self.apply(self.scheduler.upload_finished(upload.index, now_s), now_s)
