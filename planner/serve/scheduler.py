"""The brain of `planner serve`, without I/O: fed a vehicle, a message and the time, it returns actions.

`Scheduler` builds on what the planner knows of each vehicle (planner.serve.tracking's
`VehicleTracker`: its position, the mission it holds, its progress, its map) and decides, per vehicle and
asynchronously (DMPC in its distributed form: vehicles drift apart in time since a diagonal cell
is 1.41 times longer than a straight one, and a non-hoverable vehicle cannot wait for the others):

1. When a vehicle has `lead_waypoints` or fewer waypoints left (`upload_lead_waypoints`, raised
   to cover `min_lead_wall_s` of flight at the speed-up, so an upload on a loaded machine still
   comes before the vehicle runs out, at most H), it plans its next stage
   from its predicted end state: the last waypoint of its mission and the heading it arrives
   with. If it is off its plan (more than 3 cells from its next waypoint, past its last one,
   stuck: no waypoint reached within 8 diagonal cells of flight, or just rejoined) it plans from
   where it really is: the cell ahead of its reported position, along its reported heading.
2. The planner (the pure core's `plan_one`) sees what this vehicle knows: its map, built from
   the positions it reported and fused with the maps of vehicles within cd of its real position
   (Eq. 7 on bit-packed maps, incrementally: the core's `PackedMaps`, as `planner run` keeps
   them); the not-yet-flown waypoints of those vehicles count as searched and are kept farther
   than sd, step by step, at the same times: if the vehicle still has k waypoints to fly before
   its new stage starts, a neighbour's track starts k waypoints later.
3. The new mission is the not-yet-reached waypoints of the current one, the H new cells, and a
   NAV_LOITER_UNLIM at the last cell (`Upload` action): a vehicle whose next mission does not
   come circles instead of flying away. If it reached waypoints during the upload, a
   `SetCurrent` action skips them. The gap of a stage is the time between reaching the previous
   stage's last waypoint and the upload that continues it: 0 when the upload came in time.
4. A failed upload is retried with a fresh plan after a back-off (0.25 s, doubling, at most 8 s
   of wall time, scaled by `backoff_scale`), never in a tight loop.

Stages, losses and rejoins are the tracker's (planner.serve.tracking). Time is wall time in seconds
(monotonic); gaps are reported in simulated seconds (x speedup).
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Any

import numpy as np

from decsmu_base.georef import Georef
from decsmu_base.headings import compass_deg_to_heading
from decsmu_base.text import plural
from mission_io.missions import path_to_mission
from planner.config import PlannerConfig
from planner.core.decsmu import Grid, plan_one
from planner.core.fusion import comm_matrix
from planner.core.motion import HEADING_VECTORS, straight_positions
from planner.serve.actions import Action, Record, Say, SetCurrent, Upload
from planner.serve.conventions import vehicle_items
from planner.serve.tracking import OFF_PLAN_CELLS, PendingMission, StageRecord, VehicleState, VehicleTracker

__all__ = ["Action", "Record", "Say", "Scheduler", "SetCurrent", "StageRecord", "Upload", "VehicleState"]

BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.25, 8.0


class Scheduler(VehicleTracker):
    """Per-vehicle DMPC over reported positions (see the module docstring): the tracker's knowledge,
    and when each vehicle plans its next stage, what it uploads, and what the end of an upload means.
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
        backoff_scale: float = 1.0,
        keep_tracks: bool = True,
        min_lead_wall_s: float = 0.25,
    ) -> None:
        super().__init__(grid, georef, cfg, n_vehicles, speedup=speedup, names=names, keep_tracks=keep_tracks)
        self.backoff_scale = backoff_scale
        cell_wall_s = georef.cell_size_m / cfg.airspeed_m_s / speedup
        self.lead_waypoints = min(
            cfg.horizon_steps, max(cfg.upload_lead_waypoints, math.ceil(min_lead_wall_s / cell_wall_s))
        )
        self.rng = np.random.default_rng(cfg.seed)
        self.uploads = 0
        self.upload_retries = 0
        self.upload_failures = 0
        self.upload_latency_s = array("d")
        self.gaps_s = array("d")  # simulated seconds, one per vehicle-stage after its first
        self._linked: tuple[tuple, np.ndarray] | None = None  # (live vehicles and cells, their comm_matrix)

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

    def _comm_graph(self, indices: list[int], cells: list[tuple[int, int]]) -> np.ndarray:
        """comm_matrix of the live vehicles' cells; the last one again while none has moved (the
        vehicles planned in one tick)."""
        key = (tuple(indices), tuple(cells))
        if self._linked is None or self._linked[0] != key:
            self._linked = (
                key,
                comm_matrix(np.array(cells, dtype=np.int64).reshape(-1, 2), self.cfg.comm_distance_cells),
            )
        return self._linked[1]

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
        indices = [u.index for u in alive]
        linked = self._comm_graph(indices, [u.cell for u in alive])
        self.fuse(indices, linked)
        me = indices.index(v.index)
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
            self.map_of(v.index),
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
        v.pending = PendingMission(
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
