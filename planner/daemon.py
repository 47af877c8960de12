"""`planner serve`: DECSMU in closed loop over MAVLink, every frame recorded to MCAP.

The one planner module that does network I/O. One thread, one select loop over one UDP `Link`
per vehicle. Per vehicle, asynchronously (DMPC in its distributed form: vehicles drift apart in
time, since a diagonal cell is 1.41 times longer than a straight one, and a non-hoverable
vehicle cannot wait for the others):

1. When a vehicle has `upload_lead_waypoints` or fewer waypoints left, it plans its next stage
   from its predicted end state: the last waypoint of its mission and the heading it arrives
   with. If it is off its plan (more than 3 cells from its next waypoint, past its last one, or
   stuck: no waypoint reached within 8 diagonal cells of flight, e.g. its mission was cleared
   by another ground station) it plans from where it really is: the cell ahead of its reported
   position, along its reported heading.
2. The planner (the pure core's `plan_one`) sees what this vehicle knows: its map, built from
   the positions it reported (the view window around each reported cell) and fused with the
   maps of vehicles within cd of its real position; the not-yet-flown waypoints of those
   vehicles count as searched and are kept farther than sd, step by step.
3. The new mission is the not-yet-reached waypoints of the current one followed by the H new
   cells, so when the upload completes the vehicle keeps flying into the next stage without
   loitering. If it reached waypoints during the upload, MISSION_SET_CURRENT skips them. The
   gap of a stage is the time between reaching the previous stage's last waypoint and the
   upload that continues it: 0 when the upload came in time.

A vehicle's stage k ends when it reaches the last waypoint of its k-th plan; the swarm's stage k
ends when every live vehicle has ended its stage k (coverage per stage is sampled then).
"""

from __future__ import annotations

import math
import select
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission_io.georef import compass_deg_to_heading, heading_to_compass_deg
from mission_io.link import Link, SequenceCounter, mavlink2
from mission_io.missions import path_to_items
from mission_io.protocol import MissionClient, UploadTransfer
from mission_io.recorder import Recorder, mavlink_topic
from planner.config import MAX_SPEEDUP, PlannerConfig
from planner.decsmu import Grid, UavPlan, plan_one
from planner.errors import PlannerError
from planner.fusion import comm_matrix, fuse_maps
from planner.maps import MissionMap
from planner.motion import HEADING_VECTORS, mark_windows, straight_positions

__all__ = ["MASK_ATTACHMENT", "ServeResult", "serve"]

OFF_PLAN_CELLS = 3
STALL_CELLS = 8  # a vehicle that reaches no waypoint within 8 diagonal cells of flight is re-planned
MASK_ATTACHMENT = "mission_mask.png"
HEARTBEAT_PERIOD_S = 1.0
SITL_PORT_BASE, SITL_PORT_STRIDE = 14560, 10


class _Stop(Exception):
    """SIGTERM, turned into a clean stop like Ctrl-C."""


@dataclass
class _Pending:
    cells: list[tuple[int, int]]
    item_stage: list[int]
    item_ends_stage: list[bool]
    plan: UavPlan
    stage: int
    target_at_start: int | None  # where the vehicle was in its mission, when the prefix is its remaining waypoints
    transfer: UploadTransfer
    started_s: float
    retries: int = 0


@dataclass
class _Vehicle:
    index: int
    link: Link
    name: str
    process: Any = None  # sim_vehicle.launch.VehicleProcess when we started it
    sysid: int | None = None
    client: MissionClient | None = None
    last_heard_s: float = 0.0
    alive: bool = True
    lat_deg: float | None = None
    lon_deg: float | None = None
    heading_deg: float = 0.0
    cell: tuple[int, int] | None = None
    track: list[tuple[float, float]] = field(default_factory=list)
    cells: list[tuple[int, int]] = field(default_factory=list)  # the mission the vehicle holds
    item_stage: list[int] = field(default_factory=list)
    item_ends_stage: list[bool] = field(default_factory=list)
    end_heading: int = 0
    target: int = 0  # index of the item it flies to
    final_reached_s: float | None = None
    progress_s: float = 0.0  # when it last reached a waypoint or got a mission
    pending: _Pending | None = None
    stages_planned: int = 0
    stages_done: int = 0
    turns: int = 0


@dataclass
class ServeResult:
    config: PlannerConfig
    mission_cells: int
    log_path: str
    coverage_per_stage: list[float] = field(default_factory=list)
    planning_time_per_stage_s: list[float] = field(default_factory=list)
    turns_per_uav: list[int] = field(default_factory=list)
    uploads: int = 0
    upload_retries: int = 0
    upload_failures: int = 0
    gaps_s: list[float] = field(default_factory=list)  # simulated seconds, one per vehicle-stage
    upload_latency_s: list[float] = field(default_factory=list)
    vehicles_lost: int = 0
    interrupted: bool = False
    coverage: float = 0.0
    tracks: list[np.ndarray] = field(default_factory=list)  # (k, 2) fractional cells flown
    covered: np.ndarray | None = None
    frames: Counter = field(default_factory=Counter)  # MAVLink frames sent and received, by topic

    def to_json(self) -> dict[str, Any]:
        return {
            "coverage": self.coverage,
            "coverage_per_stage": self.coverage_per_stage,
            "planning_time_per_stage_s": self.planning_time_per_stage_s,
            "turns_per_uav": self.turns_per_uav,
            "mission_cells": self.mission_cells,
            "uploads": self.uploads,
            "upload_retries": self.upload_retries,
            "upload_failures": self.upload_failures,
            "gaps_s": self.gaps_s,
            "gap_median_s": float(np.median(self.gaps_s)) if self.gaps_s else None,
            "upload_latency_median_s": float(np.median(self.upload_latency_s)) if self.upload_latency_s else None,
            "vehicles_lost": self.vehicles_lost,
            "interrupted": self.interrupted,
            "log": self.log_path,
            "config": self.config.to_dict(),
        }


def resolve_speedup(cfg: PlannerConfig, cell_size_m: float) -> float:
    """The configured speed-up, or (None) the one that makes a cell of flight take 50 ms of wall time
    (at most what sim_vehicle runs)."""
    if cfg.speedup is not None:
        return cfg.speedup
    return min(MAX_SPEEDUP, cell_size_m / cfg.airspeed_m_s / 0.05)


def _area_geojson(mission_map: MissionMap) -> dict[str, Any]:
    """The mission area's outline as a GeoJSON FeatureCollection (lon/lat), for Foxglove's Map."""
    import shapely

    georef = mission_map.georef
    rows, cols = np.nonzero(mission_map.mission)
    cells = shapely.union_all(shapely.box(cols, rows, cols + 1, rows + 1))
    size = georef.cell_size_m

    def to_lonlat(xy: np.ndarray) -> np.ndarray:
        lat, lon = georef.xy_m_to_latlon(xy[:, 0] * size, xy[:, 1] * size)
        return np.column_stack([lon, lat])

    area = shapely.transform(cells, to_lonlat)
    return {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"name": f"{mission_map.name} mission area"},
                "geometry": shapely.geometry.mapping(area),
            }
        ],
    }


class Daemon:
    """The closed loop. `run()` returns a ServeResult; vehicles we started are stopped at the end."""

    def __init__(
        self,
        mission_map: MissionMap,
        cfg: PlannerConfig,
        *,
        log_path: Path,
        vehicle_urls: list[str] | None = None,
        on_status: Callable[[str, int], None] | None = None,
        verbose: bool = False,
        on_message: Callable[[str], None] | None = None,
    ) -> None:
        if mission_map.georef is None:
            raise PlannerError(
                f"map {mission_map.source}: serve needs a georeference (a YAML beside the map, see README)"
            )
        self.map = mission_map
        self.georef = mission_map.georef
        self.cfg = cfg
        self.grid = Grid.for_config(mission_map.mission, cfg)
        self.speedup = resolve_speedup(cfg, self.georef.cell_size_m)
        cell_wall_s = self.georef.cell_size_m / cfg.airspeed_m_s / self.speedup
        self.item_timeout_s = cfg.upload_item_timeout_s or min(1.5, max(0.05, 0.5 * cell_wall_s))
        # No waypoint reached for this long (wall time) means the vehicle cannot follow its plan.
        self.stall_s = STALL_CELLS * math.sqrt(2.0) * self.georef.cell_size_m / cfg.airspeed_m_s / self.speedup
        self.rng = np.random.default_rng(cfg.seed)
        self.on_status = on_status
        self.verbose = verbose
        self.on_message = on_message
        self.vehicle_urls = vehicle_urls or []
        n = len(self.vehicle_urls) or cfg.n_uavs
        self.local = np.zeros((n,) + mission_map.mission.shape, dtype=bool)
        self.covered = np.zeros(mission_map.mission.shape, dtype=bool)
        self.recorder = Recorder(log_path, profile="decsmu")
        self.result = ServeResult(cfg, mission_map.n_mission_cells, str(log_path))
        self.vehicles: list[_Vehicle] = []
        self._stage_plan_time: dict[int, float] = {}
        self._heard_any = False
        self._sequence = SequenceCounter()

    # --- start-up ---------------------------------------------------------------------------

    def _record(self, msg: mavlink2.MAVLink_message, direction: str, link: str, raw: bytes) -> None:
        self.result.frames[mavlink_topic(msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())] += 1
        self.recorder.record_mavlink(msg, direction=direction, link=link, log_time_ns=time.time_ns(), raw=raw)

    def _open_link(self, url: str, name: str) -> Link:
        # Received frames are recorded as they are handled (in _pump), sent ones as they go out,
        # so the log's order is the order the planner saw and did things.
        # One ground station: every link numbers its frames from one sequence, so a tlog of the
        # whole run reads as one GCS stream to mavloss.
        return Link(
            url,
            on_send=lambda msg, raw: self._record(msg, "tx", name, raw),
            sequence=self._sequence,
            loss_rate=self.cfg.link_loss_rate,
            loss_seed=self.cfg.seed * 1000 + len(self.vehicles),
        )

    def _start_vehicles(self) -> None:
        from sim_vehicle.launch import free_udp_port, spawn_vehicle, udp_port_is_free

        cfg, georef = self.cfg, self.georef
        starts = self.map.default_starts(cfg.n_uavs)
        for i, start in enumerate(starts):
            port = SITL_PORT_BASE + SITL_PORT_STRIDE * i
            if not udp_port_is_free(port):
                port = free_udp_port()
            lat, lon = georef.cell_to_latlon(start.col, start.row)
            position_rate_hz = cfg.positions_per_cell * cfg.airspeed_m_s / georef.cell_size_m
            if position_rate_hz > 100.0:
                raise PlannerError(
                    f"config key 'positions_per_cell': {cfg.positions_per_cell:g} per {georef.cell_size_m:g} m cell at "
                    f"{cfg.airspeed_m_s:g} m/s is {position_rate_hz:.0f} positions/s, over sim_vehicle's 100"
                )
            extra = [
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
                "--attitude-rate-hz",
                "0",
                "--wait-for-gcs",
                "--exit-with-parent",
            ]
            process = spawn_vehicle(
                sysid=i + 1,
                port=port,
                lat_deg=lat,
                lon_deg=lon,
                heading_deg=heading_to_compass_deg(start.heading),
                speedup=self.speedup,
                extra_args=extra,
            )
            name = f"vehicle{i + 1}"
            vehicle = _Vehicle(i, self._open_link(process.url, name), name, process=process)
            self._identify(vehicle, i + 1)
            self.vehicles.append(vehicle)

    def _connect_vehicles(self) -> None:
        for i, url in enumerate(self.vehicle_urls):
            name = f"link{i + 1}"
            self.vehicles.append(_Vehicle(i, self._open_link(url, name), name))

    def _wait_for_vehicles(self, timeout_s: float = 15.0) -> None:
        # Our own vehicles report positions in simulated time: at a low speed-up they come slowly.
        position_interval_s = (
            self.georef.cell_size_m / self.cfg.airspeed_m_s / self.cfg.positions_per_cell / self.speedup
        )
        timeout_s = max(timeout_s, 5 * position_interval_s)
        deadline = time.monotonic() + timeout_s
        next_beat = 0.0
        while any(v.sysid is None or v.cell is None for v in self.vehicles):
            now = time.monotonic()
            for v in self.vehicles:
                if v.process is not None and not v.process.alive():
                    raise PlannerError(f"{v.name} exited at start: {v.process.stop().strip() or 'no message'}")
            if now > deadline:
                missing = ", ".join(v.name for v in self.vehicles if v.sysid is None or v.cell is None)
                raise PlannerError(f"no heartbeat and position within {timeout_s:.0f} s from {missing}")
            if now >= next_beat:
                for v in self.vehicles:
                    v.link.send_heartbeat()
                next_beat = now + 0.05  # vehicles start their clocks when they first hear us
            self._pump(0.05)
        sysids = [v.sysid for v in self.vehicles]
        if len(set(sysids)) != len(sysids):
            raise PlannerError(f"two vehicles share a sysid: {sysids}")
        for v in self.vehicles:
            if not self.grid.is_flyable(*v.cell):
                raise PlannerError(
                    f"{v.name} (sysid {v.sysid}) is at {v.lat_deg:.6f}, {v.lon_deg:.6f}, cell {v.cell}: outside the "
                    f"map's flyable area (the raster plus {self.grid.margin_cells} cells); start it over the map"
                )

    # --- messages ---------------------------------------------------------------------------

    def _pump(self, timeout_s: float) -> None:
        links = [v.link for v in self.vehicles]
        select.select(links, [], [], timeout_s)
        now = time.monotonic()
        for v in self.vehicles:
            for msg in v.link.poll():
                self._record(msg, "rx", v.name, bytes(msg.get_msgbuf()))
                self._handle(v, msg, now)

    def _identify(self, v: _Vehicle, sysid: int) -> None:
        v.sysid = sysid
        v.client = MissionClient(v.link, sysid, item_timeout_s=self.item_timeout_s, retries=self.cfg.upload_retries)
        v.last_heard_s = time.monotonic()

    def _handle(self, v: _Vehicle, msg: mavlink2.MAVLink_message, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != mavlink2.MAV_TYPE_GCS:
            if v.sysid is None:
                self._identify(v, msg.get_srcSystem())
            if msg.get_srcSystem() == v.sysid:
                v.last_heard_s = now
                v.alive = True
                self._heard_any = True
            return
        if v.sysid is None or msg.get_srcSystem() != v.sysid:
            return
        v.last_heard_s = now
        self._heard_any = True
        if v.pending is not None:
            v.client.send_all(v.pending.transfer.handle(msg, now))
            if v.pending.transfer.done:
                self._upload_done(v, now)
        if kind == "GLOBAL_POSITION_INT":
            self._position(v, msg)
        elif kind == "MISSION_ITEM_REACHED":
            self._reached(v, msg.seq, now)
        elif kind == "MISSION_CURRENT" and msg.seq > v.target:
            self._reached(v, msg.seq - 1, now)  # it flies to seq: a lost MISSION_ITEM_REACHED

    def _position(self, v: _Vehicle, msg: mavlink2.MAVLink_message) -> None:
        v.lat_deg, v.lon_deg = msg.lat / 1e7, msg.lon / 1e7
        if msg.hdg != 65535:
            v.heading_deg = msg.hdg / 100.0
        col_f, row_f = self.georef.latlon_to_cell_frac(v.lat_deg, v.lon_deg)
        v.cell = (int(np.floor(col_f)), int(np.floor(row_f)))
        v.track.append((col_f, row_f))
        cell = np.array([v.cell])
        mark_windows(self.local[v.index], self.grid.mission, cell, self.cfg.view_radius_cells)
        mark_windows(self.covered, self.grid.mission, cell, self.cfg.view_radius_cells)
        self.recorder.record_location(v.sysid, v.lat_deg, v.lon_deg, msg.alt / 1000.0, time.time_ns())

    def _reached(self, v: _Vehicle, seq: int, now: float) -> None:
        if not 0 <= seq < len(v.cells) or seq < v.target - 1:
            return  # a duplicate, or a report about a mission it no longer holds
        # Every item up to seq is behind it, including those whose reports the link lost.
        ends = [v.item_stage[k] for k in range(v.target, seq + 1) if v.item_ends_stage[k]]
        v.target = max(v.target, seq + 1)
        v.progress_s = now
        if ends:
            v.stages_done = max(v.stages_done, *ends)
            self._stage_progress()
        if seq == len(v.cells) - 1 and v.final_reached_s is None:
            v.final_reached_s = now

    # --- planning and uploads ---------------------------------------------------------------

    def _tracks_of(self, j: _Vehicle) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle j's not-yet-flown cells (its next stage too, if being uploaded), and its next H positions."""
        cells = j.pending.cells if j.pending is not None else j.cells[j.target :]
        heading = j.pending.plan.headings[-1] if j.pending is not None else j.end_heading
        remaining = np.array(cells, dtype=np.int64).reshape(-1, 2)
        horizon = self.cfg.horizon_steps
        if len(remaining) < horizon:
            last = remaining[-1] if len(remaining) else np.array(j.cell)
            more = straight_positions(int(last[0]), int(last[1]), int(heading), horizon - len(remaining))
            track = np.vstack([remaining, more])
        else:
            track = remaining[:horizon]
        return remaining, track

    def _maybe_plan(self, v: _Vehicle, now: float) -> None:
        cfg = self.cfg
        if not v.alive or v.pending is not None or v.stages_planned >= cfg.stages or v.cell is None:
            return
        remaining = len(v.cells) - v.target
        stalled = v.stages_planned and now - v.progress_s > self.stall_s
        if v.stages_planned and remaining > min(cfg.upload_lead_waypoints, cfg.horizon_steps) and not stalled:
            return
        on_plan = (
            not stalled
            and remaining > 0
            and max(abs(a - b) for a, b in zip(v.cells[v.target], v.cell)) <= OFF_PLAN_CELLS
        )
        if on_plan:
            prefix = v.cells[v.target :]
            prefix_stage, prefix_ends = v.item_stage[v.target :], v.item_ends_stage[v.target :]
            (col, row), heading = prefix[-1], v.end_heading
        else:  # first stage, late, blown off course or stuck: from the cell ahead of where it is
            heading = compass_deg_to_heading(v.heading_deg)
            col, row = self.grid.clamp_flyable(*(np.array(v.cell) + HEADING_VECTORS[heading]).tolist())
            prefix, prefix_stage, prefix_ends = [(col, row)], [v.stages_planned], [False]
        alive = [u for u in self.vehicles if u.alive and u.cell is not None]
        linked = comm_matrix(np.array([u.cell for u in alive]), cfg.comm_distance_cells)
        fused = fuse_maps(self.local[[u.index for u in alive]], linked, cfg.multi_hop_fusion)
        self.local[[u.index for u in alive]] = fused
        me = alive.index(v)
        published = [np.array(prefix, dtype=np.int64)]
        tracks = []
        for k in np.flatnonzero(linked[me]):
            remaining_cells, track = self._tracks_of(alive[k])
            published.append(remaining_cells)
            tracks.append(track)
        t0 = time.perf_counter()
        plan = plan_one(
            self.grid,
            self.local[v.index],
            int(col),
            int(row),
            int(heading),
            published,
            np.array(tracks, dtype=np.int64).reshape(-1, cfg.horizon_steps, 2),
            cfg,
            self.rng,
        )
        stage = v.stages_planned + 1
        self._stage_plan_time[stage] = self._stage_plan_time.get(stage, 0.0) + time.perf_counter() - t0
        cells = [tuple(int(x) for x in c) for c in prefix] + [tuple(int(x) for x in p) for p in plan.positions]
        transfer = v.client.begin_upload(path_to_items(cells, self.georef))
        v.pending = _Pending(
            cells,
            list(prefix_stage) + [stage] * cfg.horizon_steps,
            list(prefix_ends) + [False] * (cfg.horizon_steps - 1) + [True],
            plan,
            stage,
            v.target if on_plan else None,
            transfer,
            now,
        )
        v.client.send_all(transfer.start(now))
        self.recorder.record_event(
            "/planner/plan",
            {
                "sysid": v.sysid,
                "stage": stage,
                "start_cell": [int(col), int(row)],
                "start_heading": int(heading),
                "on_plan": on_plan,
                "turns": plan.turns.tolist(),
                "cells": [list(c) for c in cells],
                "new_cells": plan.new_cells,
                "violations": plan.violations,
                "planning_time_s": time.perf_counter() - t0,
            },
            time.time_ns(),
            schema_name="decsmu.Plan",
        )

    def _upload_done(self, v: _Vehicle, now: float) -> None:
        pending, v.pending = v.pending, None
        transfer = pending.transfer
        self.result.upload_retries += pending.retries
        if transfer.error is not None:
            self.result.upload_failures += 1
            self.recorder.record_event(
                "/planner/upload",
                {
                    "sysid": v.sysid,
                    "stage": pending.stage,
                    "ok": False,
                    "retries": pending.retries,
                    "error": str(transfer.error),
                },
                time.time_ns(),
                schema_name="decsmu.Upload",
            )
            self._say(f"{v.name}: upload of stage {pending.stage} failed: {transfer.error}", detail=True)
            return
        # Waypoints of the prefix it reached while the upload ran are behind it now.
        skipped = 0
        if pending.target_at_start is not None:
            skipped = min(max(0, v.target - pending.target_at_start), len(pending.cells) - 1)
        gap_s = 0.0 if v.final_reached_s is None else (now - v.final_reached_s) * self.speedup
        if v.stages_planned:
            self.result.gaps_s.append(gap_s)
        v.cells, v.item_stage, v.item_ends_stage = pending.cells, pending.item_stage, pending.item_ends_stage
        v.end_heading = int(pending.plan.headings[-1])
        v.target, v.final_reached_s, v.progress_s = skipped, None, now
        if skipped:
            v.link.send(mavlink2.MAVLink_mission_set_current_message(v.sysid, 1, skipped))
        v.stages_planned = pending.stage
        v.turns += int(np.count_nonzero(pending.plan.turns))
        self.result.uploads += 1
        self.result.upload_latency_s.append(now - pending.started_s)
        self._say(
            f"{v.name} stage {pending.stage}: {len(pending.cells)} waypoints in {1000 * (now - pending.started_s):.1f} ms, "
            f"{pending.retries} retries, gap {gap_s:.2f} s"
            + (f", skipped {skipped} passed waypoints" if skipped else ""),
            detail=True,
        )
        self.recorder.record_event(
            "/planner/upload",
            {
                "sysid": v.sysid,
                "stage": pending.stage,
                "ok": True,
                "items": len(pending.cells),
                "latency_s": now - pending.started_s,
                "retries": pending.retries,
                "skipped": skipped,
                "gap_s": gap_s,
            },
            time.time_ns(),
            schema_name="decsmu.Upload",
        )
        self._record_paths()

    def _say(self, text: str, detail: bool = False) -> None:
        """A line for the user: warnings always, details with -v."""
        if detail and not self.verbose:
            return
        if self.on_message is not None:
            self.on_message(text)
        else:
            print(text, file=sys.stderr)

    def _record_paths(self) -> None:
        features = []
        for u in self.vehicles:
            if len(u.cells) < 2:
                continue
            coords = [list(reversed(self.georef.cell_to_latlon(c, r))) for c, r in u.cells]
            features.append(
                {
                    "type": "Feature",
                    "properties": {"sysid": u.sysid, "stage": u.stages_planned},
                    "geometry": {"type": "LineString", "coordinates": coords},
                }
            )
        self.recorder.record_geojson("/plan/paths", {"type": "FeatureCollection", "features": features}, time.time_ns())

    # --- stages, liveness, the loop -----------------------------------------------------------

    def _coverage(self) -> float:
        return float(np.count_nonzero(self.covered & self.grid.mission)) / self.result.mission_cells

    def _stage_progress(self) -> None:
        alive = [v for v in self.vehicles if v.alive]
        swarm_stage = min((v.stages_done for v in alive), default=0)
        while len(self.result.coverage_per_stage) < min(swarm_stage, self.cfg.stages):
            k = len(self.result.coverage_per_stage) + 1
            coverage = self._coverage()
            self.result.coverage_per_stage.append(coverage)
            self.result.planning_time_per_stage_s.append(self._stage_plan_time.get(k, 0.0))
            self.recorder.record_event(
                "/planner/stage",
                {
                    "stage": k,
                    "coverage": coverage,
                    "vehicles_alive": len(alive),
                    "stages_done": {str(v.sysid): v.stages_done for v in self.vehicles},
                    "planning_time_s": self._stage_plan_time.get(k, 0.0),
                },
                time.time_ns(),
                schema_name="decsmu.Stage",
            )
            if self.on_status is not None:
                last = self.result.upload_latency_s[-1] * 1000 if self.result.upload_latency_s else 0.0
                self.on_status(
                    f"coverage {100 * coverage:.2f} %, vehicles alive {len(alive)}/{len(self.vehicles)}, "
                    f"last upload {last:.0f} ms",
                    k,
                )

    def _check_liveness(self, now: float) -> None:
        for v in self.vehicles:
            dead = (
                v.process is not None and not v.process.alive()
            ) or now - v.last_heard_s > self.cfg.vehicle_timeout_s
            if v.alive and dead:
                v.alive, v.pending = False, None
                self.result.vehicles_lost += 1
                self._say(f"{v.name} (sysid {v.sysid}) lost: no heartbeat for {now - v.last_heard_s:.1f} s")
                self.recorder.record_event(
                    "/planner/vehicle_lost", {"sysid": v.sysid}, time.time_ns(), schema_name="decsmu.Event"
                )
                self._stage_progress()
        if not any(v.alive for v in self.vehicles):
            raise PlannerError("every vehicle is lost")

    def run(self) -> ServeResult:
        handlers = (
            (signal.getsignal(signal.SIGINT), signal.signal(signal.SIGTERM, self._on_sigterm))
            if _main_thread()
            else None
        )
        try:
            self.recorder.add_metadata("config", {k: str(v) for k, v in self.cfg.to_dict().items()})
            self.recorder.add_metadata(
                "map",
                {
                    "source": self.map.source,
                    "name": self.map.name,
                    "mission_cells": str(self.map.n_mission_cells),
                    "speedup": str(self.speedup),
                    "rows": str(self.map.shape[0]),
                    "cols": str(self.map.shape[1]),
                    **{k: str(v) for k, v in vars(self.georef).items()},
                },
            )
            self.recorder.add_attachment(
                Path(self.map.source).name, _media_type(self.map.source), Path(self.map.source).read_bytes()
            )
            self.recorder.add_attachment(MASK_ATTACHMENT, "image/png", _mask_png(self.map.mission))
            self.recorder.record_geojson("/map/area", _area_geojson(self.map), time.time_ns())
            if self.vehicle_urls:
                self._connect_vehicles()
            else:
                self._start_vehicles()
            self._wait_for_vehicles()
            self._loop()
        except (KeyboardInterrupt, _Stop):
            self.result.interrupted = True
        finally:
            self._shutdown()
            if handlers is not None:
                signal.signal(signal.SIGINT, handlers[0])
                signal.signal(signal.SIGTERM, handlers[1])
        return self.result

    def _on_sigterm(self, *_: object) -> None:
        raise _Stop()

    def _loop(self) -> None:
        next_beat = 0.0
        while True:
            now = time.monotonic()
            if now >= next_beat:
                for v in self.vehicles:
                    v.link.send_heartbeat()
                self._check_liveness(now)
                next_beat = now + HEARTBEAT_PERIOD_S
            for v in self.vehicles:
                if v.pending is not None:
                    resent = v.pending.transfer.poll(now)
                    v.pending.retries += bool(resent)
                    v.client.send_all(resent)
                    if v.pending.transfer.done:
                        self._upload_done(v, now)
                self._maybe_plan(v, now)
            if len(self.result.coverage_per_stage) >= self.cfg.stages:
                return
            self._pump(0.005)

    def _shutdown(self) -> None:
        if _main_thread():  # a second Ctrl-C must not leave vehicles running or the log unfinished
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        r = self.result
        r.coverage = self._coverage()
        r.turns_per_uav = [v.turns for v in self.vehicles]
        r.tracks = [np.array(v.track).reshape(-1, 2) for v in self.vehicles]
        r.covered = self.covered.copy()
        for v in self.vehicles:
            if v.process is not None:
                v.process.stop()
            v.link.close()
        self.recorder.record_event(
            "/planner/summary",
            {k: val for k, val in r.to_json().items() if k != "config"},
            time.time_ns(),
            schema_name="decsmu.Summary",
        )
        self.recorder.close()
        if not self._heard_any:  # nobody ever answered: a log of our own heartbeats helps no one
            Path(self.result.log_path).unlink(missing_ok=True)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _mask_png(mission: np.ndarray) -> bytes:
    """The mission mask exactly as planned on (after threshold, invert, resampling): black = mission."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.where(mission, 0, 255).astype(np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _media_type(path: str) -> str:
    return "image/png" if path.lower().endswith(".png") else "application/yaml"


def serve(mission_map: MissionMap, cfg: PlannerConfig, **options: Any) -> ServeResult:
    """Run the closed loop (see the module docstring) and return what happened; `options` are Daemon's."""
    return Daemon(mission_map, cfg, **options).run()
