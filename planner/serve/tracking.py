"""What `planner serve` knows of each vehicle, without I/O: fed a vehicle, a message and the time.

`VehicleTracker` holds, per vehicle, its identity and liveness, the positions it reported (its map
and the swarm's searched map), the mission it holds and its progress along it (MISSION_ITEM_REACHED,
and MISSION_CURRENT for a lost one), the set-current a new mission waits for, and the swarm's stages.
`planner.serve.scheduler.Scheduler` builds on it: when each vehicle plans its next stage and what
it uploads.

Reports a vehicle cannot have flown (planner.serve.plausibility) are refused, counted and logged:
a position farther from its last one than it can have flown, or a waypoint reached sooner than its
mission allows.

A vehicle's stage k ends when it reaches the last waypoint of its k-th plan; the swarm's stage k
ends when every live vehicle has ended its stage k. Stage k's coverage is the coverage at the
moment the last live vehicle ended it (`ended_s`), even when that is only known later (a stalled
vehicle declared lost): such a stage is logged with `late: true`.

A vehicle is lost once, with a cause (`vehicle_lost`), and rejoins when it is heard again: it is
re-planned from the position it reports, and does not hold back the stages of the others.

Time is wall time in seconds (monotonic).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from planner.config import PlannerConfig
from planner.core.decsmu import Grid, MapView, UavPlan, UnpackedMaps, covered_fraction
from planner.core.fusion import PackedMaps
from planner.core.motion import window_pairs
from planner.serve.actions import Action, Record, Say
from planner.serve.plausibility import PositionGate, mission_distance_m, progress_refusal

__all__ = [
    "OFF_PLAN_CELLS",
    "STALL_CELLS",
    "Message",
    "PendingMission",
    "StageRecord",
    "VehicleState",
    "VehicleTracker",
]

OFF_PLAN_CELLS = 3  # farther than this from its next waypoint, a vehicle is off its plan
STALL_CELLS = 8  # a vehicle that reaches no waypoint within 8 diagonal cells of flight is re-planned
MARK_BATCH = 4096  # reported positions queued before their windows are marked in the maps (at most)

Message = mavlink2.MAVLink_message


# --- state --------------------------------------------------------------------------------------


@dataclass
class PendingMission:
    """A stage planned for a vehicle, its mission on its way up (the scheduler's Upload)."""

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
    pending: PendingMission | None = None
    next_attempt_s: float = 0.0  # no new upload before this (back-off after a failure)
    failures_in_row: int = 0
    replan_from_position: bool = False  # rejoined or resumed: its mission is unknown
    relaunch: bool = False  # its first stage is planned again after the climb (it replaces, not ends, stage 1)
    stages_planned: int = 0
    stages_done: int = 0
    # stage -> (time, positions applied then, coverage then): see VehicleTracker.positions_applied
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
    positions: int | None = None  # VehicleTracker.positions_applied when it ended; None: a resumed stage


class VehicleTracker:
    """What the planner knows of each vehicle and of the swarm's stages (see the module docstring).
    No sockets, no clock: every method takes `now_s`; the caller performs the returned actions."""

    def __init__(
        self,
        grid: Grid,
        georef: Georef,
        cfg: PlannerConfig,
        n_vehicles: int,
        *,
        speedup: float,
        names: list[str] | None = None,
        keep_tracks: bool = True,
    ) -> None:
        self.grid = grid
        self.georef = georef
        self.cfg = cfg
        self.speedup = speedup
        self.keep_tracks = keep_tracks  # every reported position, for plots (16 bytes each)
        shape = grid.mission.shape
        # Each vehicle's map at a bit a cell, fused incrementally (planner.core.fusion.PackedMaps, as
        # `planner run` keeps them), and the swarm's searched map: the windows of reported positions
        # are marked in them in batches (`_unmarked`: vehicle or -1, col, row), before anything
        # reads them (`maps`, `covered`).
        self._maps = PackedMaps(n_vehicles, shape)
        self._covered = np.zeros(shape, dtype=bool)
        self._unmarked = array("q")
        self.vehicles = [
            VehicleState(i, (names or [f"vehicle{k + 1}" for k in range(n_vehicles)])[i]) for i in range(n_vehicles)
        ]
        # No waypoint reached for this long (wall time) means the vehicle cannot follow its plan
        # (at the config's airspeed; `set_airspeed` gives a vehicle its own).
        self.stall_s = self._stall_s(cfg.airspeed_m_s)
        for v in self.vehicles:
            self.set_airspeed(v.index, cfg.airspeed_m_s)
        self.stages: list[StageRecord] = []
        self._stage_plan_time: dict[int, float] = {}  # stage -> planning time so far (s), until the stage ends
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
        col, row = math.floor(col_f), math.floor(row_f)
        if index is None:
            self._mark(-1, col, row)
            return
        v = self.vehicles[index]
        v.cell = (col, row)
        if self.keep_tracks:
            v.track.extend((col_f, row_f))
        self._mark(v.index, col, row)

    # --- maps ---------------------------------------------------------------------------------

    def _mark(self, index: int, col: int, row: int) -> None:
        """Vehicle `index` (-1: none, coverage only) saw the window around (col, row): marked in its
        map and in `covered` before either is read."""
        self._unmarked.extend((index, col, row))
        if len(self._unmarked) >= 3 * MARK_BATCH:  # bounded memory when nothing is read for a while
            self._mark_unmarked()

    def _mark_unmarked(self) -> None:
        """Eq. 5 for the windows queued by `_mark`, all at once (a union: the order does not matter)."""
        if not self._unmarked:
            return
        queued = np.array(self._unmarked, dtype=np.int64).reshape(-1, 3)
        self._unmarked = array("q")
        uavs, flat = window_pairs(self.grid.mission, queued[:, 0], queued[:, 1:], self.cfg.view_radius_cells)
        self._covered.reshape(-1)[flat] = True
        own = uavs >= 0
        self._maps.mark(uavs[own], flat[own])

    @property
    def covered(self) -> np.ndarray:
        """The swarm's searched map (rows, cols) bool: the union of every window reported (what
        coverage counts), every position reported so far marked."""
        self._mark_unmarked()
        return self._covered

    @property
    def maps(self) -> PackedMaps:
        """Every vehicle's map (bit-packed), with every position reported so far marked."""
        self._mark_unmarked()
        return self._maps

    @property
    def local(self) -> UnpackedMaps:
        """Every vehicle's map as dense (rows, cols) bool, read-only and on demand: local[i] unpacks
        vehicle i's (tests, plots); np.asarray(local) gives (n_vehicles, rows, cols)."""
        return UnpackedMaps(self.maps)

    def map_of(self, index: int) -> MapView:
        """Vehicle `index`'s map as planning reads it (a box at a time)."""
        return MapView(self.maps, index)

    def fuse(self, indices: list[int], linked: np.ndarray) -> None:
        """Eq. 7 among vehicles `indices` (linked: their (k, k) communication graph), in place and
        incrementally (only what changed since two vehicles last shared); the others keep their maps.
        The same maps as fusion.fuse_maps on the dense maps of `indices`."""
        n = len(self.vehicles)
        if list(indices) == list(range(n)):
            graph = np.asarray(linked, dtype=bool)
        else:
            graph = np.zeros((n, n), dtype=bool)
            graph[np.ix_(indices, indices)] = linked
        self.maps.fuse(graph, self.cfg.multi_hop_fusion)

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

    # --- resume -------------------------------------------------------------------------------

    def resume(self, stages: list[tuple[int, float]], now_s: float) -> None:
        """Continue a mission a crashed planner recorded: `stages` [(stage, coverage)] were flown;
        the maps were rebuilt with `see`; every vehicle is re-planned from where it is."""
        for k, cov in stages:
            self.stages.append(StageRecord(k, cov, now_s, 0.0, False))
        for v in self.vehicles:
            v.stages_done = v.stages_planned = len(self.stages)
            v.replan_from_position = True
