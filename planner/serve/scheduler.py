"""The brain of `planner serve`, without I/O: fed a vehicle, a message and the time, it returns actions.

`Scheduler` holds what the planner knows of each vehicle (position, the mission it holds, its
progress, its map) and decides, per vehicle and asynchronously (DMPC in its distributed form:
vehicles drift apart in time since a diagonal cell is 1.41 times longer than a straight one, and
a non-hoverable vehicle cannot wait for the others):

1. When a vehicle has `lead_waypoints` or fewer waypoints left (`upload_lead_waypoints`, raised
   to cover `min_lead_wall_s` of flight at the speed-up, so an upload on a loaded machine still
   comes before the vehicle runs out, at most H), it plans its next stage
   from its predicted end state: the last waypoint of its mission and the heading it arrives
   with. If it is off its plan (more than 3 cells from its next waypoint, past its last one,
   stuck: no waypoint reached within 8 diagonal cells of flight, or just rejoined) it plans from
   where it really is: the cell ahead of its reported position, along its reported heading.
2. The planner (the pure core's `plan_one`) sees what this vehicle knows: its map, built from
   the positions it reported and fused (the core's `fuse_maps`) with the maps of vehicles within
   cd of its real position; the not-yet-flown waypoints of those vehicles count as searched and
   are kept farther than sd, step by step, at the same times: if the vehicle still has k
   waypoints to fly before its new stage starts, a neighbour's track starts k waypoints later.
3. The new mission is the not-yet-reached waypoints of the current one, the H new cells, and a
   NAV_LOITER_UNLIM at the last cell (`Upload` action): a vehicle whose next mission does not
   come circles instead of flying away. If it reached waypoints during the upload, a
   `SetCurrent` action skips them. The gap of a stage is the time between reaching the previous
   stage's last waypoint and the upload that continues it: 0 when the upload came in time.
4. A failed upload is retried with a fresh plan after a back-off (0.25 s, doubling, at most 8 s
   of wall time, scaled by `backoff_scale`), never in a tight loop.

A vehicle's stage k ends when it reaches the last waypoint of its k-th plan; the swarm's stage k
ends when every live vehicle has ended its stage k. Stage k's coverage is the coverage at the
moment the last live vehicle ended it (`ended_s`), even when that is only known later (a stalled
vehicle declared lost): such a stage is logged with `late: true`.

A vehicle is lost once, with a cause (`vehicle_lost`), and rejoins when it is heard again: it is
re-planned from the position it reports, and does not hold back the stages of the others.

Time is wall time in seconds (monotonic); gaps are reported in simulated seconds (x speedup).
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from decsmu_base.georef import Georef
from decsmu_base.headings import compass_deg_to_heading
from decsmu_base.text import plural
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, path_to_mission
from planner.config import PlannerConfig
from planner.core.decsmu import Grid, UavPlan, covered_fraction, plan_one
from planner.core.fusion import comm_matrix, fuse_maps
from planner.core.motion import HEADING_VECTORS, mark_windows, straight_positions
from planner.serve.conventions import vehicle_items
from planner.serve.plausibility import PositionGate, mission_distance_m, progress_refusal

__all__ = ["Record", "Say", "Scheduler", "SetCurrent", "Upload", "VehicleState"]

OFF_PLAN_CELLS = 3
STALL_CELLS = 8  # a vehicle that reaches no waypoint within 8 diagonal cells of flight is re-planned
BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.25, 8.0

Message = mavlink2.MAVLink_message


# --- actions ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Upload:
    """Upload `items` to vehicle `index` (its stage `stage`); report the end with `upload_finished`."""

    index: int
    stage: int
    items: list[MissionItem]


@dataclass(frozen=True)
class SetCurrent:
    """Make item `seq` the vehicle's current one (it passed the ones before during the upload)."""

    index: int
    seq: int


@dataclass(frozen=True)
class Record:
    """An event for the log."""

    topic: str
    data: dict[str, Any]
    schema: str


@dataclass(frozen=True)
class Say:
    """A line for the user: warnings always, details with -v."""

    text: str
    detail: bool = False


Action = Upload | SetCurrent | Record | Say


# --- state --------------------------------------------------------------------------------------


@dataclass
class _Pending:
    cells: list[tuple[int, int]]
    item_stage: list[int]
    item_ends_stage: list[bool]
    plan: UavPlan
    stage: int
    target_at_start: int | None  # where the vehicle was in its mission, when the prefix is its remaining waypoints
    started_s: float
    takeoff: bool = False  # its first item is the NAV_TAKEOFF (the first mission of a vehicle on the ground)
    started_boot_ms: int | None = None  # the vehicle's clock then (its last accepted position's time_boot_ms)


@dataclass
class VehicleState:
    index: int
    name: str
    sysid: int | None = None
    alive: bool = True
    lost_cause: str | None = None
    last_heard_s: float = 0.0
    lat_deg: float | None = None
    lon_deg: float | None = None
    heading_deg: float = 0.0
    cell: tuple[int, int] | None = None
    track: array = field(default_factory=lambda: array("d"))  # col, row, col, row, ... fractional cells
    cells: list[tuple[int, int]] = field(default_factory=list)  # the waypoints of the mission it holds
    item_stage: list[int] = field(default_factory=list)
    item_ends_stage: list[bool] = field(default_factory=list)
    end_heading: int = 0
    target: int = 0  # index of the waypoint it flies to
    final_reached_s: float | None = None
    progress_s: float = 0.0  # when it last reached a waypoint or got a mission
    mission_planned_s: float = 0.0  # when the mission it holds was planned (it was near its first waypoint)
    mission_planned_boot_ms: int | None = None  # and its clock then
    boot_ms: int | None = None  # time_boot_ms of its last accepted position
    pending: _Pending | None = None
    next_attempt_s: float = 0.0  # no new upload before this (back-off after a failure)
    failures_in_row: int = 0
    replan_from_position: bool = False  # rejoined or resumed: its mission is unknown
    relaunch: bool = False  # its first stage is planned again after the climb (it replaces, not ends, stage 1)
    stages_planned: int = 0
    stages_done: int = 0
    # stage -> (time, positions applied then, coverage then): see Scheduler.positions_applied
    stage_ends: dict[int, tuple[float, int, float]] = field(default_factory=dict)
    turns: int = 0
    airspeed_m_s: float = 0.0  # what it flies (its own parameter, or the config's)
    stall_s: float = math.inf  # no waypoint reached for this long (wall time): it cannot follow its plan
    # Vehicle conventions (planner.serve.lifecycle): its mission seq = our item index + seq_offset (1 where
    # item 0 is its home); keeps_current: a new mission keeps its current index, so every upload is
    # followed by a set-current, and its progress reports count only once that is confirmed.
    seq_offset: int = 0
    keeps_current: bool = False
    home: tuple[float, float, float] | None = None  # lat, lon (deg), altitude AMSL (m): item 0 where seq_offset is 1
    awaiting_current: int | None = None  # the item index a set-current must confirm
    launch: tuple[int, int, int] | None = None  # takeoff: the first stage starts at this cell and heading
    launched_at: tuple[int, int] | None = None  # takeoff: the predicted climb-out cell, until it is reached

    def tracks_array(self) -> np.ndarray:
        return np.frombuffer(self.track, dtype=np.float64).reshape(-1, 2).copy()


@dataclass(slots=True)
class StageRecord:
    stage: int
    coverage: float
    ended_s: float
    planning_time_s: float
    late: bool
    positions: int | None = None  # Scheduler.positions_applied when it ended; None: a resumed stage


class Scheduler:
    """Per-vehicle DMPC over reported positions (see the module docstring). No sockets, no clock:
    every method takes `now_s`; the caller performs the returned actions."""

    def __init__(
        self,
        grid: Grid,
        georef: Georef,
        cfg: PlannerConfig,
        n_vehicles: int,
        *,
        speedup: float,
        names: list[str] | None = None,
        backoff_scale: float = 1.0,
        keep_tracks: bool = True,
        min_lead_wall_s: float = 0.25,
    ) -> None:
        self.grid = grid
        self.georef = georef
        self.cfg = cfg
        self.speedup = speedup
        self.backoff_scale = backoff_scale
        self.keep_tracks = keep_tracks  # every reported position, for plots (16 bytes each)
        cell_wall_s = georef.cell_size_m / cfg.airspeed_m_s / speedup
        self.lead_waypoints = min(
            cfg.horizon_steps, max(cfg.upload_lead_waypoints, math.ceil(min_lead_wall_s / cell_wall_s))
        )
        self.rng = np.random.default_rng(cfg.seed)
        shape = grid.mission.shape
        self.local = np.zeros((n_vehicles,) + shape, dtype=bool)
        self.covered = np.zeros(shape, dtype=bool)
        self.vehicles = [
            VehicleState(i, (names or [f"vehicle{k + 1}" for k in range(n_vehicles)])[i]) for i in range(n_vehicles)
        ]
        # No waypoint reached for this long (wall time) means the vehicle cannot follow its plan
        # (at the config's airspeed; `set_airspeed` gives a vehicle its own).
        self.stall_s = self._stall_s(cfg.airspeed_m_s)
        for v in self.vehicles:
            self.set_airspeed(v.index, cfg.airspeed_m_s)
        self.stages: list[StageRecord] = []
        self._stage_plan_time: dict[int, float] = {}
        self.uploads = 0
        self.upload_retries = 0
        self.upload_failures = 0
        self.upload_latency_s = array("d")
        self.gaps_s = array("d")  # simulated seconds, one per vehicle-stage after its first
        self.vehicles_lost: set[int] = set()
        self.rejoins = 0
        self.t0_s: float | None = None
        # Reported positions applied to the maps so far (not those of --resume): a stage's coverage
        # is the searched map after its first `positions` positions, which replay rebuilds exactly.
        self.positions_applied = 0
        # planner.serve.plausibility: reports a vehicle cannot have flown are refused, counted, logged
        self.positions_refused = 0
        self.progress_refused = 0
        self._gates = [PositionGate() for _ in range(n_vehicles)]
        self._warned_refused: set[tuple[int, str]] = set()
        self._planning_started = False  # the first tick: positions before it were heard at start-up

    # --- identity, liveness -------------------------------------------------------------------

    def set_airspeed(self, index: int, airspeed_m_s: float) -> None:
        """What vehicle `index` flies (its own parameter): its stall time follows."""
        v = self.vehicles[index]
        v.airspeed_m_s = airspeed_m_s
        v.stall_s = self._stall_s(airspeed_m_s)

    def _stall_s(self, airspeed_m_s: float) -> float:
        """No waypoint reached for this long (wall time): the vehicle cannot follow its plan."""
        return STALL_CELLS * math.sqrt(2.0) * self.georef.cell_size_m / airspeed_m_s / self.speedup

    def set_conventions(
        self, index: int, *, home_is_item0: bool, keeps_current: bool, home: tuple[float, float, float] | None
    ) -> None:
        """How vehicle `index` numbers its mission (planner.serve.conventions)."""
        v = self.vehicles[index]
        v.seq_offset, v.keeps_current, v.home = int(home_is_item0), keeps_current, home

    def set_launch(self, index: int, col: int, row: int, heading: int) -> None:
        """Takeoff: vehicle `index` levels off at cell (col, row) flying `heading`; its first stage
        starts there (the mission's first item, a NAV_TAKEOFF, is that cell)."""
        v = self.vehicles[index]
        v.launch = (col, row, heading)
        v.cell = v.cell or (col, row)

    def progress(self, index: int, now_s: float) -> None:
        """The vehicle starts flying its mission now (armed, in its mission mode): stall time counts from here."""
        self.vehicles[index].progress_s = now_s

    def current_confirmed(self, index: int) -> None:
        """The set-current after its upload arrived: its progress reports count again."""
        self.vehicles[index].awaiting_current = None

    def identify(self, index: int, sysid: int, now_s: float) -> None:
        v = self.vehicles[index]
        v.sysid, v.last_heard_s = sysid, now_s
        if self.t0_s is None:
            self.t0_s = now_s

    def index_of(self, sysid: int) -> int:
        return next(v.index for v in self.vehicles if v.sysid == sysid)

    def alive(self) -> list[VehicleState]:
        return [v for v in self.vehicles if v.alive and v.sysid is not None]

    def vehicle_lost(self, index: int, cause: str, now_s: float) -> list[Action]:
        """The vehicle is gone (its process exited, or it was silent too long): once per loss."""
        v = self.vehicles[index]
        if not v.alive:
            return []
        v.alive, v.pending, v.lost_cause = False, None, cause
        self.vehicles_lost.add(index)
        actions: list[Action] = [
            Say(f"{v.name} (sysid {v.sysid}) lost: {cause}"),
            Record("/planner/vehicle_lost", {"sysid": v.sysid, "cause": cause}, "decsmu.Event"),
        ]
        return actions + self._stage_progress(now_s)

    def check_silence(self, now_s: float) -> list[Action]:
        actions: list[Action] = []
        for v in self.vehicles:
            silent = now_s - v.last_heard_s
            if v.alive and v.sysid is not None and silent > self.cfg.vehicle_timeout_s:
                actions += self.vehicle_lost(v.index, f"no heartbeat for {silent:.1f} s", now_s)
        return actions

    def _rejoin(self, v: VehicleState, now_s: float) -> list[Action]:
        v.alive, cause, v.lost_cause = True, v.lost_cause, None
        v.replan_from_position, v.progress_s, v.next_attempt_s, v.failures_in_row = True, now_s, now_s, 0
        v.cells, v.item_stage, v.item_ends_stage, v.target, v.final_reached_s = [], [], [], 0, None
        v.cell = None  # where it was before it went is no start: wait for the position it reports now
        self._gates[v.index].reset()  # nor for the plausibility gate: its first position now is
        # It does not hold back the others: it joins at the swarm's stage.
        swarm = len(self.stages)
        v.stages_done = max(v.stages_done, swarm)
        v.stages_planned = max(v.stages_planned, v.stages_done)
        self.rejoins += 1
        return [
            Say(f"{v.name} (sysid {v.sysid}) rejoined (was lost: {cause}); re-planned from where it is"),
            Record("/planner/vehicle_rejoined", {"sysid": v.sysid, "was": cause}, "decsmu.Event"),
        ]

    # --- messages -----------------------------------------------------------------------------

    def on_message(self, index: int, msg: Message, now_s: float) -> list[Action]:
        """One message from vehicle `index` (already identified by sysid)."""
        v = self.vehicles[index]
        if v.sysid is None or msg.get_srcSystem() != v.sysid:
            return []
        actions: list[Action] = []
        kind = msg.get_type()
        v.last_heard_s = now_s
        if not v.alive:  # heard again: it is back
            actions += self._rejoin(v, now_s)
        if kind == "GLOBAL_POSITION_INT":
            if msg.lat or msg.lon:  # (0, 0): a vehicle without a fix
                refused = self._refused_position(v, msg, now_s)
                if refused:
                    actions += refused
                else:
                    v.boot_ms = int(msg.time_boot_ms)
                    self._position(v, msg)
        elif v.awaiting_current is not None and kind in ("MISSION_ITEM_REACHED", "MISSION_CURRENT"):
            pass  # about the numbering before the set-current that follows its upload
        elif kind == "MISSION_ITEM_REACHED":
            actions += self._reached(v, msg.seq - v.seq_offset, now_s)
        elif kind == "MISSION_CURRENT" and v.pending is None and msg.seq - v.seq_offset > v.target:
            # it flies to seq: a lost MISSION_ITEM_REACHED
            actions += self._reached(v, msg.seq - v.seq_offset - 1, now_s)
        return actions

    def see(self, index: int | None, col_f: float, row_f: float) -> None:
        """Vehicle `index` was at this (fractional) cell: mark its view window. index None (--resume:
        a vehicle of the crashed run that is not here): what it searched counts for coverage only."""
        cell = np.array([[int(np.floor(col_f)), int(np.floor(row_f))]])
        mark_windows(self.covered, self.grid.mission, cell, self.cfg.view_radius_cells)
        if index is None:
            return
        v = self.vehicles[index]
        v.cell = (int(cell[0, 0]), int(cell[0, 1]))
        if self.keep_tracks:
            v.track.extend((col_f, row_f))
        mark_windows(self.local[v.index], self.grid.mission, cell, self.cfg.view_radius_cells)

    def _position(self, v: VehicleState, msg: Message) -> None:
        v.lat_deg, v.lon_deg = msg.lat / 1e7, msg.lon / 1e7
        if msg.hdg != 65535:
            v.heading_deg = msg.hdg / 100.0
        col_f, row_f = self.georef.latlon_to_cell_frac(v.lat_deg, v.lon_deg)
        self.see(v.index, col_f, row_f)
        self.positions_applied += 1

    def _refused_position(self, v: VehicleState, msg: Message, now_s: float) -> list[Action]:
        """planner.serve.plausibility's position gate: [] when the position is plausible, else the refusal."""
        why = self._gates[v.index].check(
            msg.lat / 1e7,
            msg.lon / 1e7,
            int(msg.time_boot_ms),
            now_s if self._planning_started else None,
            airspeed_m_s=v.airspeed_m_s,
            speedup=self.speedup,
        )
        if why is None:
            return []
        self.positions_refused += 1
        data = {"sysid": v.sysid, "lat": msg.lat, "lon": msg.lon, "time_boot_ms": int(msg.time_boot_ms), "why": why}
        return self._refusal(v, "position", why, Record("/planner/position_refused", data, "decsmu.Event"))

    def _refusal(self, v: VehicleState, what: str, why: str, record: Record) -> list[Action]:
        actions: list[Action] = [record]
        if (v.index, what) not in self._warned_refused:  # said once per vehicle and kind; every one is counted
            self._warned_refused.add((v.index, what))
            actions.append(
                Say(f"warning: {v.name} (sysid {v.sysid}): {what} refused, {why}; further ones are counted, not said")
            )
        return actions

    def _implausible_progress(self, v: VehicleState, seq: int, now_s: float) -> str | None:
        """Why reaching waypoint `seq` now is more than the vehicle can have flown (None: it can)."""
        size = self.georef.cell_size_m
        slack_m = (OFF_PLAN_CELLS * math.sqrt(2.0) + 1.0 + self.cfg.acceptance_radius_cells) * size
        elapsed_s = (now_s - v.mission_planned_s) * self.speedup
        if v.boot_ms is not None and v.mission_planned_boot_ms is not None and v.boot_ms >= v.mission_planned_boot_ms:
            # its own clock, when it says more: a vehicle that lagged at the plan catches up after it
            elapsed_s = max(elapsed_s, (v.boot_ms - v.mission_planned_boot_ms) / 1000.0)
        return progress_refusal(
            mission_distance_m(v.cells, seq, size),
            elapsed_s,
            airspeed_m_s=v.airspeed_m_s,
            start_slack_m=slack_m,
        )

    def _reached(self, v: VehicleState, seq: int, now_s: float) -> list[Action]:
        if not 0 <= seq < len(v.cells) or seq < v.target - 1:
            return []  # a duplicate, the loiter at the end, or a report about a mission it no longer holds
        if seq >= v.target:
            why = self._implausible_progress(v, seq, now_s)
            if why is not None:
                self.progress_refused += 1
                record = Record("/planner/progress_refused", {"sysid": v.sysid, "seq": seq, "why": why}, "decsmu.Event")
                return self._refusal(v, "mission progress", why, record)
        # Every item up to seq is behind it, including those whose reports the link lost.
        ends = [v.item_stage[k] for k in range(v.target, seq + 1) if v.item_ends_stage[k]]
        actions: list[Action] = []
        if v.launched_at is not None and v.target == 0:  # the takeoff item: it is up
            actions = self._climbed(v)
        v.target = max(v.target, seq + 1)
        v.progress_s = now_s
        if seq == len(v.cells) - 1 and v.final_reached_s is None:
            v.final_reached_s = now_s
        return actions + self._end_stages(v, ends, now_s)

    def _climbed(self, v: VehicleState) -> list[Action]:
        """The takeoff item is reached: compare where it levelled off with the prediction; more than a
        cell away, its first stage is planned again from where it really is."""
        predicted, v.launched_at = v.launched_at, None
        assert predicted is not None
        off_cells = max(abs(a - b) for a, b in zip(predicted, v.cell)) if v.cell is not None else 0
        replan = off_cells > 1
        if replan:
            v.replan_from_position, v.relaunch = True, True
        return [
            Record(
                "/planner/climbed",
                {
                    "sysid": v.sysid,
                    "predicted_cell": list(predicted),
                    "reported_cell": list(v.cell) if v.cell is not None else None,
                    "off_cells": off_cells,
                    "replanned": replan,
                },
                "decsmu.Event",
            ),
            Say(
                f"{v.name}: up at cell {v.cell} (predicted {predicted})"
                + ("; first stage re-planned from there" if replan else ""),
                detail=True,
            ),
        ]

    def _end_stages(self, v: VehicleState, stages: Iterable[int], now_s: float) -> list[Action]:
        stages = list(stages)
        if not stages:
            return []
        coverage = self.coverage()
        for stage in stages:
            v.stage_ends.setdefault(stage, (now_s, self.positions_applied, coverage))
        v.stages_done = max(v.stages_done, *stages)
        return self._stage_progress(now_s)

    # --- stages -------------------------------------------------------------------------------

    def coverage(self) -> float:
        return covered_fraction(self.grid.mission, self.covered)

    def _stage_progress(self, now_s: float) -> list[Action]:
        alive = self.alive()
        swarm_stage = min((v.stages_done for v in alive), default=0)
        actions: list[Action] = []
        while len(self.stages) < min(swarm_stage, self.cfg.stages):
            k = len(self.stages) + 1
            # The stage ended when its last live vehicle ended it: its coverage then.
            ends = [v.stage_ends.get(k) for v in alive]
            if any(e is None for e in ends):  # ended without a report (rejoined, resumed): now
                ended_s, positions, coverage = now_s, self.positions_applied, self.coverage()
            else:  # messages of one batch share a time: the later snapshot has applied more positions
                ended_s, positions, coverage = max(ends, key=lambda e: (e[1], e[0]))
            for v in self.vehicles:
                v.stage_ends.pop(k, None)  # memory stays flat over long runs
            record = StageRecord(
                k, coverage, ended_s, self._stage_plan_time.pop(k, 0.0), now_s - ended_s > 0.5, positions
            )
            self.stages.append(record)
            actions.append(
                Record(
                    "/planner/stage",
                    {
                        "stage": k,
                        "coverage": record.coverage,
                        "vehicles_alive": len(alive),
                        "stages_done": {str(v.sysid): v.stages_done for v in self.vehicles},
                        "planning_time_s": record.planning_time_s,
                        "ended_s": ended_s - (ended_s if self.t0_s is None else self.t0_s),
                        "late": record.late,
                        "positions": positions,
                    },
                    "decsmu.Stage",
                )
            )
        return actions

    @property
    def finished(self) -> bool:
        return len(self.stages) >= self.cfg.stages

    # --- planning -----------------------------------------------------------------------------

    def _track_of(self, j: VehicleState, offset: int) -> tuple[np.ndarray, np.ndarray]:
        """Vehicle j's not-yet-flown cells (its next stage too, if being uploaded), and its H positions
        after `offset` more waypoints (the own vehicle's remaining waypoints before its new stage)."""
        cells = j.pending.cells if j.pending is not None else j.cells[j.target :]
        heading = j.pending.plan.headings[-1] if j.pending is not None else j.end_heading
        if not cells:
            heading = compass_deg_to_heading(j.heading_deg)
        remaining = np.array(cells, dtype=np.int64).reshape(-1, 2)
        horizon = self.cfg.horizon_steps
        need = offset + horizon
        if len(remaining) < need:
            last = remaining[-1] if len(remaining) else np.array(j.cell)
            more = straight_positions(int(last[0]), int(last[1]), int(heading), need - len(remaining))
            track = np.vstack([remaining, more])
        else:
            track = remaining
        return remaining, track[offset : offset + horizon]

    def tick(self, now_s: float) -> list[Action]:
        """Plan whoever is due (see the module docstring)."""
        self._planning_started = True
        actions: list[Action] = []
        for v in self.vehicles:
            actions += self._maybe_plan(v, now_s)
        return actions

    def _maybe_plan(self, v: VehicleState, now_s: float) -> list[Action]:
        cfg = self.cfg
        if not v.alive or v.sysid is None or v.pending is not None or v.cell is None or now_s < v.next_attempt_s:
            return []
        if v.awaiting_current is not None:
            return []
        remaining = len(v.cells) - v.target
        stalled = v.stages_planned and now_s - v.progress_s > v.stall_s
        if v.stages_planned >= cfg.stages:
            # Its last stage: nothing more to plan, but a stage-end report that never comes (lost, and
            # a vehicle circling at its end repeats none) must not keep the mission from ending.
            if stalled and v.stages_done < v.stages_planned:
                return self._end_stages(v, range(v.stages_done + 1, v.stages_planned + 1), now_s)
            return []
        if v.stages_planned and not v.replan_from_position and remaining > self.lead_waypoints and not stalled:
            return []
        on_plan = (
            not stalled
            and not v.replan_from_position
            and remaining > 0
            and max(abs(a - b) for a, b in zip(v.cells[v.target], v.cell)) <= OFF_PLAN_CELLS
        )
        ended: list[Action] = []
        takeoff = v.launch is not None
        if v.launch is not None:  # takeoff: from where the climb ends, not from where it stands
            col, row, heading = v.launch
            prefix, prefix_stage, prefix_ends = [(col, row)], [0], [False]
        elif v.relaunch:  # up, but not where predicted: stage 1 again, from the cell ahead of it
            v.relaunch = False
            heading = compass_deg_to_heading(v.heading_deg)
            col, row = self.grid.clamp_flyable(*(np.array(v.cell) + HEADING_VECTORS[heading]).tolist())
            prefix, prefix_stage, prefix_ends = [(col, row)], [v.stages_done], [False]
            v.stages_planned = v.stages_done
        elif on_plan:
            prefix = v.cells[v.target :]
            prefix_stage, prefix_ends = v.item_stage[v.target :], v.item_ends_stage[v.target :]
            (col, row), heading = prefix[-1], v.end_heading
        else:  # first stage, late, blown off course, stuck or rejoined: from the cell ahead of where it is
            heading = compass_deg_to_heading(v.heading_deg)
            col, row = self.grid.clamp_flyable(*(np.array(v.cell) + HEADING_VECTORS[heading]).tolist())
            prefix, prefix_stage, prefix_ends = [(col, row)], [v.stages_planned], [False]
            # The waypoints it leaves behind end their stages now: a report that never came (lost,
            # or about a mission it switched to meanwhile) must not hold the swarm's stages back.
            ended = self._end_stages(v, range(v.stages_done + 1, v.stages_planned + 1), now_s)
        alive = [u for u in self.alive() if u.cell is not None]
        linked = comm_matrix(np.array([u.cell for u in alive]), cfg.comm_distance_cells)
        indices = [u.index for u in alive]
        self.local[indices] = fuse_maps(self.local[indices], linked, cfg.multi_hop_fusion)
        me = alive.index(v)
        published = [np.array(prefix, dtype=np.int64)]
        tracks = []
        # Our new stage starts after the prefix: the neighbours' positions at those same times.
        offset = len(prefix) if on_plan else 1
        for k in np.flatnonzero(linked[me]):
            remaining_cells, track = self._track_of(alive[k], offset)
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
        planning_s = time.perf_counter() - t0
        stage = v.stages_planned + 1
        self._stage_plan_time[stage] = self._stage_plan_time.get(stage, 0.0) + planning_s
        cells = [(int(c), int(r)) for c, r in prefix] + [(int(c), int(r)) for c, r in plan.positions]
        v.pending = _Pending(
            cells,
            list(prefix_stage) + [stage] * cfg.horizon_steps,
            list(prefix_ends) + [False] * (cfg.horizon_steps - 1) + [True],
            plan,
            stage,
            v.target if on_plan else None,
            now_s,
            takeoff,
            v.boot_ms,
        )
        return ended + [
            Record(
                "/planner/plan",
                {
                    "sysid": v.sysid,
                    "stage": stage,
                    "start_cell": [int(col), int(row)],
                    "start_heading": int(heading),
                    "on_plan": bool(on_plan),
                    "turns": plan.turns.tolist(),
                    "cells": [list(c) for c in cells],
                    "new_cells": plan.new_cells,
                    "violations": plan.violations,
                    "planning_time_s": planning_s,
                },
                "decsmu.Plan",
            ),
            Upload(
                v.index,
                stage,
                vehicle_items(
                    path_to_mission(cells, self.georef),
                    home=v.home,
                    home_is_item0=v.seq_offset == 1,
                    takeoff=takeoff,
                ),
            ),
        ]

    def transfer_abandoned(self, retries: int) -> None:
        """A transfer of a plan given up (its vehicle was lost) ended or was cancelled: its retries count."""
        self.upload_retries += retries

    def upload_finished(
        self,
        index: int,
        now_s: float,
        *,
        retries: int = 0,
        error: str | None = None,
        verified_by_download: bool = False,
    ) -> list[Action]:
        """The transfer of the vehicle's pending mission ended (error None: the vehicle holds it)."""
        v = self.vehicles[index]
        pending, v.pending = v.pending, None
        if pending is None:  # given up when the vehicle was lost
            self.transfer_abandoned(retries)
            return [
                Record(
                    "/planner/upload_abandoned",
                    {"sysid": v.sysid, "retries": retries, "error": error},
                    "decsmu.Upload",
                )
            ]
        self.upload_retries += retries
        if error is not None:
            self.upload_failures += 1
            v.failures_in_row += 1
            backoff_s = min(BACKOFF_MAX_S, BACKOFF_FIRST_S * 2 ** (v.failures_in_row - 1)) * self.backoff_scale
            v.next_attempt_s = now_s + backoff_s
            return [
                Record(
                    "/planner/upload",
                    {
                        "sysid": v.sysid,
                        "stage": pending.stage,
                        "ok": False,
                        "retries": retries,
                        "error": error,
                        "retry_in_s": backoff_s,
                    },
                    "decsmu.Upload",
                ),
                Say(
                    f"{v.name}: upload of stage {pending.stage} failed: {error}; re-planned in {backoff_s:.2f} s",
                    detail=True,
                ),
            ]
        v.failures_in_row = 0
        if pending.takeoff and v.launch is not None:  # on board: the climb-out cell is what it must reach
            v.launched_at, v.launch = v.launch[:2], None
        # Waypoints of the prefix it reached while the upload ran are behind it now.
        skipped = 0
        if pending.target_at_start is not None:
            skipped = min(max(0, v.target - pending.target_at_start), len(pending.cells) - 1)
        gap_s = 0.0 if v.final_reached_s is None else (now_s - v.final_reached_s) * self.speedup
        if v.stages_planned and not v.replan_from_position:
            self.gaps_s.append(gap_s)
        v.cells, v.item_stage, v.item_ends_stage = pending.cells, pending.item_stage, pending.item_ends_stage
        v.end_heading = int(pending.plan.headings[-1])
        v.target, v.final_reached_s, v.progress_s = skipped, None, now_s
        v.mission_planned_s, v.mission_planned_boot_ms = pending.started_s, pending.started_boot_ms
        v.replan_from_position = False
        v.stages_planned = pending.stage
        v.turns += int(np.count_nonzero(pending.plan.turns))
        self.uploads += 1
        latency_s = now_s - pending.started_s
        self.upload_latency_s.append(latency_s)
        actions: list[Action] = [SetCurrent(index, skipped)] if skipped or v.keeps_current else []
        if v.keeps_current:  # its reports count again once the vehicle says it flies to item `skipped`
            v.awaiting_current = skipped
        return actions + [
            Say(
                f"{v.name} stage {pending.stage}: {plural(len(pending.cells), 'waypoint')} in {1000 * latency_s:.1f} ms, "
                f"{retries} {'retry' if retries == 1 else 'retries'}, gap {gap_s:.2f} s"
                + (f", skipped {plural(skipped, 'passed waypoint')}" if skipped else "")
                + (", confirmed by download (final ACK lost)" if verified_by_download else ""),
                detail=True,
            ),
            Record(
                "/planner/upload",
                {
                    "sysid": v.sysid,
                    "stage": pending.stage,
                    "ok": True,
                    "items": len(pending.cells),
                    "latency_s": latency_s,
                    "retries": retries,
                    "skipped": skipped,
                    "gap_s": gap_s,
                    "verified_by_download": verified_by_download,
                },
                "decsmu.Upload",
            ),
        ]

    def mission_mismatch(self, index: int, now_s: float, why: str) -> list[Action]:
        """The mission read back from the vehicle is not the one uploaded: re-plan it from where it is."""
        v = self.vehicles[index]
        v.replan_from_position = True
        return [
            Say(f"{v.name}: the mission it holds is not the one sent ({why}); re-planned from where it is"),
            Record("/planner/mission_mismatch", {"sysid": v.sysid, "why": why}, "decsmu.Event"),
        ]

    # --- resume -------------------------------------------------------------------------------

    def resume(self, stages: list[tuple[int, float]], now_s: float) -> None:
        """Continue a mission a crashed planner recorded: `stages` [(stage, coverage)] were flown;
        the maps were rebuilt with `see`; every vehicle is re-planned from where it is."""
        for k, cov in stages:
            self.stages.append(StageRecord(k, cov, now_s, 0.0, False))
        for v in self.vehicles:
            v.stages_done = v.stages_planned = len(self.stages)
            v.replan_from_position = True

    def paths_geojson(self) -> dict[str, Any]:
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
        return {"type": "FeatureCollection", "features": features}
