"""`planner serve`: DECSMU in closed loop over MAVLink, every frame recorded to MCAP.

The thin I/O shell around three parts that tests drive on their own:

- `planner.fleet`: the vehicles (started here on OS-assigned ports, or connected to by
  udpout / udpin / tcp URLs), told apart by sysid, their processes watched;
- `planner.scheduler`: the sans-IO DMPC loop (fed a vehicle, a message and the time; returns
  uploads, set-currents, log events and lines for the user);
- `mission_io.client`: the mission protocol's client transfers, one at a time per vehicle, with
  the vehicle's own timeout waited out after a cancelled one.

One thread, one select loop. Timeouts: for vehicles serve started, the mission protocol's item
timeout is scaled to the speed-up (they run their timers at it too); for every other vehicle it
is the spec's 1500 ms of wall time (`upload_item_timeout_s` to change it), whatever speed-up the
simulation runs at. Every mission ends with NAV_LOITER_UNLIM at its last cell, so a vehicle
whose planner falls behind or dies circles inside the flyable area; at the end (or Ctrl-C)
vehicles serve connected to are left loitering there, its own are stopped.

The live view (`foxglove_port`, `planner.live`) subscribes to the recorder: it gets every
location, GeoJSON and event message the log gets, as the same bytes, and its server runs on
threads of its own, so the loop never waits for a viewer.
"""

from __future__ import annotations

import signal
import sys
import time
from array import array
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission_io.headings import heading_to_compass_deg
from mission_io.link import GCS_COMPONENT_ID, GCS_SYSTEM_ID, Link, SequenceCounter, mavlink2, parse_endpoint, target_of
from mission_io.protocol import MissionClient, MissionTransfer
from mission_io.recorder import (
    GEOJSON_SCHEMA,
    LOCATION_FIX_SCHEMA,
    MAP_AREA_TOPIC,
    PLAN_PATHS_TOPIC,
    Recorder,
    RecorderError,
    location_topic,
    mavlink_topic,
)
from mission_io.signing import Signing
from mission_io.text import plural
from planner.config import MAX_SPEEDUP, PlannerConfig
from planner.decsmu import Grid
from planner.errors import PlannerError
from planner.fleet import Fleet, FleetVehicle, sim_vehicle_args
from planner.maps import MissionMap
from planner.scheduler import Record, Say, Scheduler, SetCurrent, Upload
from planner.serve_log import (
    SEARCHED_TOPIC,
    STATUS_TOPIC,
    read_resume_state,
    searched_geojson,
    write_header,
)

__all__ = ["Daemon", "ServeResult", "resolve_speedup", "serve"]

HEARTBEAT_PERIOD_S = 1.0
SPEC_ITEM_TIMEOUT_S = 1.5


class _Stop(Exception):
    """SIGTERM, turned into a clean stop like Ctrl-C."""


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
    uploads_verified: int = 0  # read back after the upload and found exactly as sent
    missions_mismatched: int = 0  # read back and found different (spliced): re-planned and replaced
    verifies_skipped: int = 0  # read-backs dropped because the next mission was ready first
    vehicles_lost: int = 0  # vehicles lost at least once
    vehicles_rejoined: int = 0
    interrupted: bool = False
    coverage: float = 0.0
    tracks: list[np.ndarray] = field(default_factory=list)  # (k, 2) fractional cells flown
    paths: list[list[tuple[int, int]]] = field(default_factory=list)  # the waypoints each vehicle was sent, in order
    covered: np.ndarray | None = None
    frames: Counter = field(default_factory=Counter)  # MAVLink frames sent and received, by topic
    # frames refused by the links, by reason: "foreign address", "unsigned", "bad signature", "replayed"
    frames_rejected: Counter = field(default_factory=Counter)
    signing: bool = False
    log_error: str | None = None  # the recording stopped (a full disk): why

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
            "uploads_verified": self.uploads_verified,
            "missions_mismatched": self.missions_mismatched,
            "verifies_skipped": self.verifies_skipped,
            "gaps_s": self.gaps_s,
            "gap_median_s": float(np.median(self.gaps_s)) if self.gaps_s else None,
            "gap_max_s": float(np.max(self.gaps_s)) if self.gaps_s else None,
            "upload_latency_median_s": float(np.median(self.upload_latency_s)) if self.upload_latency_s else None,
            "vehicles_lost": self.vehicles_lost,
            "vehicles_rejoined": self.vehicles_rejoined,
            "signing": self.signing,
            "frames_rejected": dict(sorted(self.frames_rejected.items())),
            "interrupted": self.interrupted,
            "paths": [[list(c) for c in p] for p in self.paths],
            "log": self.log_path,
            "log_error": self.log_error,
            "config": self.config.to_dict(),
        }


def resolve_speedup(cfg: PlannerConfig, cell_size_m: float) -> float:
    """The configured speed-up, or (None) the one that makes a cell of flight take 50 ms of wall time
    (at most what sim_vehicle runs)."""
    if cfg.speedup is not None:
        return cfg.speedup
    return min(MAX_SPEEDUP, cell_size_m / cfg.airspeed_m_s / 0.05)


class _Uplink:
    """One vehicle's mission client: at most one transfer at a time, the next one queued (an upload
    holds its MISSION_COUNT back by itself until the vehicle's own timeout is waited out)."""

    def __init__(self, client: MissionClient) -> None:
        self.client = client
        self.transfer: MissionTransfer | None = None
        self.queued: Upload | None = None
        self.verifying: list | None = None  # the items the running download must find
        self.sent_paths = array("i")  # col, row, col, row, ...: the new cells of each mission sent


class Daemon:
    """The closed loop. `run()` returns a ServeResult; vehicles we started are stopped at the end."""

    def __init__(
        self,
        mission_map: MissionMap,
        cfg: PlannerConfig,
        *,
        log_path: Path,
        vehicle_urls: list[str] | None = None,
        out_urls: list[str] | None = None,
        resume_log: str | Path | None = None,
        log_errors: str = "warn",
        keep_tracks: bool = True,
        on_status: Callable[[str, int], None] | None = None,
        verbose: bool = False,
        on_message: Callable[[str], None] | None = None,
        signing_key: str | Path | None = None,
        foxglove_port: int | None = None,
        foxglove_host: str | None = None,
    ) -> None:
        if mission_map.georef is None:
            raise PlannerError(
                f"map {mission_map.source}: serve needs a georeference (a YAML beside the map, see README)"
            )
        if log_errors not in ("warn", "stop"):
            raise PlannerError(f"--log-errors {log_errors!r}: expected warn or stop")
        self.map = mission_map
        self.georef = mission_map.georef
        self.cfg = cfg
        self.grid = Grid.for_config(mission_map.mission, cfg)
        self.speedup = resolve_speedup(cfg, self.georef.cell_size_m)
        cell_wall_s = self.georef.cell_size_m / cfg.airspeed_m_s / self.speedup
        # Our own vehicles run their protocol timers at the speed-up; everyone else on the wall clock.
        self.own_item_timeout_s = cfg.upload_item_timeout_s or min(SPEC_ITEM_TIMEOUT_S, max(0.05, 0.5 * cell_wall_s))
        self.other_item_timeout_s = cfg.upload_item_timeout_s or SPEC_ITEM_TIMEOUT_S
        self.on_status = on_status
        self.verbose = verbose
        self.on_message = on_message
        self.vehicle_urls = vehicle_urls or []
        self.out_urls = out_urls or []
        self.resume_log = resume_log
        self.keep_tracks = keep_tracks
        if resume_log is not None and not self.vehicle_urls:
            raise PlannerError("--resume continues with the vehicles of the crashed run: give them with --vehicle URL")
        self.resume_state = read_resume_state(resume_log) if resume_log is not None else None
        # One signing state for every link: the ground station's one timestamp clock and stream set.
        self.signing_key = Path(signing_key).resolve() if signing_key is not None else None
        self.signing = (
            Signing.from_key_file(signing_key, sysid=GCS_SYSTEM_ID, component=GCS_COMPONENT_ID)
            if signing_key is not None
            else None
        )
        self.result = ServeResult(cfg, mission_map.n_mission_cells, str(log_path))
        self._heard_any = False
        self._closing = False  # in _shutdown: a failed recording (--log-errors stop) no longer raises
        self._sequence = SequenceCounter()
        n_listening = sum(1 for u in self.vehicle_urls if parse_endpoint(u).listens)
        n_direct = len(self.vehicle_urls) - n_listening
        # A listening URL brings as many vehicles as send to it: serve waits for --uavs in all.
        expected = max(cfg.n_uavs, n_direct) if n_listening else (n_direct or cfg.n_uavs)
        self._links_opened = 0
        self.fleet = Fleet(self._open_link, expected=expected, warn=self._say)
        self.gcs: list[Link] = []
        self.scheduler: Scheduler | None = None
        self.uplinks: list[_Uplink] = []
        self._reported_stages = 0
        self._searched_worker: ThreadPoolExecutor | None = None
        self._searched_job: Future | None = None
        # The live view first: a port in use fails here, before a vehicle starts or a log is made.
        self.live = None
        if foxglove_port is not None:
            from planner.live import DEFAULT_HOST, LiveView

            own = [] if self.vehicle_urls else range(1, cfg.n_uavs + 1)  # others' sysids: known when heard
            self.live = LiveView(
                foxglove_host or DEFAULT_HOST,
                foxglove_port,
                name=f"planner serve {mission_map.name}",
                topics={
                    MAP_AREA_TOPIC: GEOJSON_SCHEMA,
                    SEARCHED_TOPIC: GEOJSON_SCHEMA,
                    PLAN_PATHS_TOPIC: GEOJSON_SCHEMA,
                    "/planner/stage": "decsmu.Stage",
                    STATUS_TOPIC: "decsmu.Status",
                    **{location_topic(sysid): LOCATION_FIX_SCHEMA for sysid in own},
                },
            )
        try:
            self.recorder = Recorder(
                log_path,
                profile="decsmu",
                on_error=self._log_failed if log_errors == "warn" else None,
                on_record=self.live.publish if self.live is not None else None,
            )
        except BaseException:
            if self.live is not None:
                self.live.close()
            raise

    # --- recording ----------------------------------------------------------------------------

    def _log_failed(self, error: RecorderError) -> None:
        self.result.log_error = str(error)
        self._say(f"warning: recording stopped, the mission goes on: {error}")

    def _record(self, msg: mavlink2.MAVLink_message, direction: str, link: str, raw: bytes) -> None:
        self.result.frames[mavlink_topic(msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())] += 1
        if self._closing and self.recorder.stopped:
            # --log-errors stop: the mission is ending because the log failed; the cancels sent now
            # must still go out (the recorder would raise before the Link sends), unrecorded
            return
        self.recorder.record_mavlink(msg, direction=direction, link=link, log_time_ns=time.time_ns(), raw=raw)

    def _open_link(self, url: str, name: str) -> Link:
        # Received frames are recorded as they are handled, sent ones as they go out, so the log's
        # order is the order the planner saw and did things. One ground station: every link numbers
        # its frames from one sequence, so a tlog of the whole run reads as one GCS stream to mavloss.
        self._links_opened += 1
        return Link(
            url,
            on_send=lambda msg, raw: self._record(msg, "tx", name, raw),
            sequence=self._sequence,
            loss_rate=self.cfg.link_loss_rate,
            loss_seed=self.cfg.seed * 1000 + self._links_opened - 1,
            signing=self.signing,
            link_id=(self._links_opened - 1) % 256,
            on_warning=lambda text: self._say(f"warning: {text}"),
        )

    def _say(self, text: str, detail: bool = False) -> None:
        """A line for the user: warnings always, details with -v."""
        if detail and not self.verbose:
            return
        if self.on_message is not None:
            self.on_message(text)
        else:
            print(text, file=sys.stderr)

    # --- start-up -----------------------------------------------------------------------------

    def _own_vehicle_specs(self) -> list[dict[str, Any]]:
        flight = sim_vehicle_args(self.cfg, self.georef, self.speedup)
        protocol = ["--attitude-rate-hz", "0", "--mission-item-timeout-s", repr(max(0.01, self.own_item_timeout_s))]
        signing = ["--signing-key", str(self.signing_key)] if self.signing_key is not None else []
        specs = []
        for i, start in enumerate(self.map.default_starts(self.cfg.n_uavs)):
            lat, lon = self.georef.cell_to_latlon(start.col, start.row)
            specs.append(
                dict(
                    sysid=i + 1,
                    lat_deg=lat,
                    lon_deg=lon,
                    heading_deg=heading_to_compass_deg(start.heading),
                    speedup=self.speedup,
                    extra_args=flight + protocol + ["--wait-for-gcs", "--exit-with-parent"] + signing,
                )
            )
        return specs

    def _wait_for_vehicles(self, timeout_s: float = 15.0) -> None:
        # Our own vehicles report positions in simulated time: at a low speed-up they come slowly.
        position_interval_s = (
            self.georef.cell_size_m / self.cfg.airspeed_m_s / self.cfg.positions_per_cell / self.speedup
        )
        timeout_s = max(timeout_s, 5 * position_interval_s)
        deadline = time.monotonic() + timeout_s
        next_beat = 0.0
        unclaimed: list[tuple[Link, mavlink2.MAVLink_message]] = []
        while not self.fleet.complete():
            now = time.monotonic()
            for v, code in self.fleet.exited():
                raise PlannerError(
                    f"{v.name} exited at start with code {code}: {v.process.stop().strip() or 'no message'}"
                )
            if now > deadline:
                raise PlannerError(f"no heartbeat and position within {timeout_s:.0f} s from {self.fleet.missing()}")
            if now >= next_beat:
                self.fleet.heartbeat()  # vehicles start their clocks when they first hear us
                self.fleet.request_identity()
                next_beat = now + 0.05
            self.fleet.select(0.05)
            for v, link, msg in self.fleet.poll():
                self._received(v, msg)
                if v is None:
                    if msg.get_type() == "GLOBAL_POSITION_INT" and len(unclaimed) < 1000:
                        unclaimed.append((link, msg))  # before its heartbeat said who it is
                    continue
                if msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == v.sysid:
                    v.early_positions.append(msg)  # they count for coverage once planning starts
                self.fleet.confirm_identity(v, msg)
        for link, msg in unclaimed:  # they are in the log: they count for coverage too
            for v in self.fleet.vehicles:
                if v.link is link and v.sysid == msg.get_srcSystem():
                    v.early_positions.insert(0, msg)
        sysids = [v.sysid for v in self.fleet.vehicles]
        if len(set(sysids)) != len(sysids):
            raise PlannerError(f"two vehicles share a sysid: {sysids}")
        for v in self.fleet.vehicles:
            msg = v.early_positions[-1]  # where it is now
            col, row = self.georef.latlon_to_cell(msg.lat / 1e7, msg.lon / 1e7)
            if not self.grid.is_flyable(col, row):
                raise PlannerError(
                    f"{v.name} (sysid {v.sysid}) is at {msg.lat / 1e7:.6f}, {msg.lon / 1e7:.6f}, cell {(col, row)}: "
                    f"outside the map's flyable area (the raster plus {plural(self.grid.margin_cells, 'cell')}); start it over the map"
                )

    def _make_scheduler(self, now: float) -> None:
        vehicles = self.fleet.vehicles
        own = all(v.own for v in vehicles)
        self.scheduler = Scheduler(
            self.grid,
            self.georef,
            self.cfg,
            len(vehicles),
            speedup=self.speedup,
            names=[v.name for v in vehicles],
            # a back-off long enough for a vehicle's own transfer timeout
            backoff_scale=1.0 if not own else max(0.05, self.own_item_timeout_s / SPEC_ITEM_TIMEOUT_S),
            keep_tracks=self.keep_tracks,
        )
        for v in vehicles:
            self.scheduler.identify(v.index, v.sysid, now)
            timeout = self.own_item_timeout_s if v.own else self.other_item_timeout_s
            client = MissionClient(v.link, v.sysid, item_timeout_s=timeout, retries=self.cfg.upload_retries)
            self.uplinks.append(_Uplink(client))
        if self.resume_state is not None:
            self._resume(now)
        for v in vehicles:
            for msg in v.early_positions:
                self._apply(self.scheduler.on_message(v.index, msg, now))
            v.early_positions = []

    def _resume(self, now: float) -> None:
        state, scheduler = self.resume_state, self.scheduler
        by_sysid = {v.sysid: v.index for v in self.fleet.vehicles}
        unknown = sorted(set(by_sysid) - set(state.positions))
        if unknown:
            self._say(f"--resume: sysid {unknown} flew nothing in {self.resume_log}; it starts with an empty map")
        for sysid, positions in state.positions.items():
            index = by_sysid.get(sysid)
            for lat, lon in positions:  # a vehicle of the crashed run that is not here: its search still counts
                scheduler.see(index, *self.georef.latlon_to_cell_frac(lat, lon))
        scheduler.resume(state.stages, now)
        self.result.coverage_per_stage = [c for _, c in state.stages]
        self.result.planning_time_per_stage_s = [0.0] * len(state.stages)
        self._reported_stages = len(state.stages)
        self.recorder.record_event(
            "/planner/resume",
            {"log": str(self.resume_log), "stages": len(state.stages), "coverage": scheduler.coverage()},
            time.time_ns(),
            schema_name="decsmu.Event",
        )
        self._say(
            f"resumed {self.resume_log}: {plural(len(state.stages), 'stage')} flown, coverage {100 * scheduler.coverage():.2f} %"
        )

    # --- the loop -----------------------------------------------------------------------------

    def _apply(self, actions: list) -> None:
        now_ns = time.time_ns()
        for action in actions:
            if isinstance(action, Upload):
                self.uplinks[action.index].queued = action
            elif isinstance(action, SetCurrent):
                v = self.fleet.vehicles[action.index]
                v.link.send(mavlink2.MAVLink_mission_set_current_message(v.sysid, 1, action.seq))
            elif isinstance(action, Record):
                self.recorder.record_event(action.topic, action.data, now_ns, schema_name=action.schema)
                if action.topic == "/planner/upload" and action.data.get("ok"):
                    self.recorder.record_geojson("/plan/paths", self.scheduler.paths_geojson(), now_ns)
            elif isinstance(action, Say):
                self._say(action.text, action.detail)
        self._report_stages()

    def _report_stages(self) -> None:
        scheduler = self.scheduler
        if self._reported_stages < len(scheduler.stages):
            now_ns = time.time_ns()
            self._record_searched(now_ns)
            self._record_status(now_ns, len(scheduler.stages))
        while self._reported_stages < len(scheduler.stages):
            record = scheduler.stages[self._reported_stages]
            self._reported_stages += 1
            self.result.coverage_per_stage.append(record.coverage)
            self.result.planning_time_per_stage_s.append(record.planning_time_s)
            if self.on_status is not None:
                last = scheduler.upload_latency_s[-1] * 1000 if scheduler.upload_latency_s else 0.0
                alive = len(scheduler.alive())
                rejected = sum(sum(link.rejected.values()) for link in [*self.fleet.links, *self.gcs])
                self.on_status(
                    f"coverage {100 * record.coverage:.2f} %, vehicles alive {alive}/{len(scheduler.vehicles)}, "
                    f"last upload {last:.0f} ms"
                    + (f", {plural(rejected, 'frame')} rejected" if rejected else "")
                    + (" (logged late: a vehicle stalled)" if record.late else ""),
                    record.stage,
                )

    def _record_searched(self, now_ns: int) -> None:
        """`SEARCHED_TOPIC`, built on a worker thread: shapely releases the GIL, and the 5-40 ms a
        stage takes (100 x 100 cells, 2 cores) are not the loop's. A stage that ends while the last
        one is still being built is skipped (the next has it); the end of the mission always has one."""
        if self._searched_job is not None and not self._searched_job.done():
            return
        if self._searched_worker is None:
            self._searched_worker = ThreadPoolExecutor(1, thread_name_prefix="searched-area")
        self._searched_job = self._searched_worker.submit(self._build_searched, self.scheduler.covered.copy(), now_ns)

    def _build_searched(self, covered: np.ndarray, now_ns: int) -> None:
        self.recorder.record_geojson(SEARCHED_TOPIC, searched_geojson(covered, self.grid.mission, self.georef), now_ns)

    def _record_status(self, now_ns: int, stage: int) -> None:
        """`STATUS_TOPIC`: each stage and each heartbeat period, for the live view and the log."""
        s = self.scheduler
        self.recorder.record_event(
            STATUS_TOPIC,
            {
                "stage": stage,
                "stages": self.cfg.stages,
                "coverage": s.coverage(),
                "vehicles_alive": len(s.alive()),
                "vehicles": len(s.vehicles),
                "uploads": s.uploads,
                "upload_retries": s.upload_retries,
                "upload_failures": s.upload_failures,
                "last_upload_ms": s.upload_latency_s[-1] * 1000 if s.upload_latency_s else None,
                "frames_rejected": sum(sum(link.rejected.values()) for link in [*self.fleet.links, *self.gcs]),
                "log_error": self.result.log_error,
            },
            now_ns,
            schema_name="decsmu.Status",
        )

    def _transfers(self, now: float) -> None:
        for v, up in zip(self.fleet.vehicles, self.uplinks):
            if up.verifying is not None and up.queued is not None and up.transfer is not None:
                # The next mission replaces the one being read back: it must not wait for the check.
                # The read-back is dropped with the ACK that ends a download, not cancelled through
                # the client, whose cancel would hold the next upload for the vehicle's timeout.
                up.client.send_all(
                    [mavlink2.MAVLink_mission_ack_message(v.sysid, 1, mavlink2.MAV_MISSION_OPERATION_CANCELLED, 0)]
                )
                up.transfer = up.verifying = None
                self.result.verifies_skipped += 1
            if up.transfer is None and up.queued is not None:
                up.transfer = up.client.begin_upload(up.queued.items)
                up.client.send_all(up.transfer.start(now))
            if up.transfer is not None:
                up.client.send_all(up.transfer.poll(now))
                self._finish_transfer(v, up, now)

    def _finish_transfer(self, v: FleetVehicle, up: _Uplink, now: float) -> None:
        transfer = up.transfer
        if transfer is None or not transfer.done:
            return
        up.transfer = None
        if up.verifying is not None:
            self._verified(v, up, transfer, now)
            return
        upload, up.queued = up.queued, None
        error = None if transfer.error is None else str(transfer.error)
        pending = self.scheduler.vehicles[v.index].pending
        if error is None and pending is not None:
            up.sent_paths.extend(x for cell in pending.cells[-self.cfg.horizon_steps :] for x in cell)
        self._apply(
            self.scheduler.upload_finished(
                v.index, now, retries=transfer.retries, error=error, verified_by_download=transfer.verified_by_download
            )
        )
        if error is None and self.cfg.upload_verify and not transfer.verified_by_download:
            # Read it back while the vehicle flies it: a mission spliced by a late duplicate on a
            # lossy link (MAVLink items carry no transfer id) is caught and replaced.
            up.verifying = upload.items
            up.transfer = up.client.begin_download()
            up.client.send_all(up.transfer.start(now))

    def _verified(self, v: FleetVehicle, up: _Uplink, download: MissionTransfer, now: float) -> None:
        items, up.verifying = up.verifying, None
        if download.error is not None:
            return  # could not read it back (a lossy link): the ACK said it holds it
        held = download.items
        if len(held) == len(items) and all(a.same_as(b) for a, b in zip(held, items)):
            self.result.uploads_verified += 1
            return
        self.result.missions_mismatched += 1
        self._apply(
            self.scheduler.mission_mismatch(
                v.index, now, f"holds {plural(len(held), 'item')} unlike the {len(items)} sent"
            )
        )

    def _pump(self, timeout_s: float) -> None:
        self.fleet.select(timeout_s, also=self.gcs)
        now = time.monotonic()
        for v, link, msg in self.fleet.poll():
            self._received(v, msg)
            if v is None:
                continue
            up = self.uplinks[v.index]
            if up.transfer is not None:
                up.client.send_all(up.transfer.handle(msg, now))
                self._finish_transfer(v, up, now)
            self._apply(self.scheduler.on_message(v.index, msg, now))
        self._pump_gcs()

    def _received(self, v: FleetVehicle | None, msg: mavlink2.MAVLink_message) -> None:
        """Every frame received from a vehicle link: logged, forwarded to the ground stations (--out)."""
        raw = bytes(msg.get_msgbuf())
        self._record(msg, "rx", v.name if v else "unknown", raw)
        for gcs in self.gcs:
            gcs.send_raw(raw, target_system=0)  # a watching ground station sees everything
        if v is not None and msg.get_srcSystem() == v.sysid:
            self._heard_any = True
            if msg.get_type() == "GLOBAL_POSITION_INT":
                self.recorder.record_location(v.sysid, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, time.time_ns())

    def _pump_gcs(self) -> None:
        """Frames from a watching ground station (--out) go to the vehicle they are for."""
        for gcs in self.gcs:
            for msg in gcs.poll():
                raw = bytes(msg.get_msgbuf())
                self._record(msg, "rx", "gcs", raw)
                target = target_of(msg)
                for link in {id(v.link): v.link for v in self.fleet.vehicles if target in (0, v.sysid)}.values():
                    link.send_raw(raw, target_system=target)

    def _check_liveness(self, now: float) -> None:
        scheduler = self.scheduler
        for v, code in self.fleet.exited():
            self._apply(scheduler.vehicle_lost(v.index, f"its process exited with code {code}", now))
        self._apply(scheduler.check_silence(now))
        if not scheduler.alive():
            raise PlannerError("every vehicle is lost")

    def _loop(self) -> None:
        next_beat = 0.0
        while True:
            now = time.monotonic()
            if now >= next_beat:
                self.fleet.heartbeat()
                for gcs in self.gcs:
                    gcs.send_heartbeat()
                self._check_liveness(now)
                self._record_status(time.time_ns(), len(self.scheduler.stages))
                next_beat = now + HEARTBEAT_PERIOD_S
            self._transfers(now)
            self._apply(self.scheduler.tick(now))
            self._transfers(now)
            if self.scheduler.finished:
                return
            self._pump(0.005)

    def run(self) -> ServeResult:
        handlers = (
            (signal.getsignal(signal.SIGINT), signal.signal(signal.SIGTERM, self._on_sigterm))
            if _main_thread()
            else None
        )
        try:
            if self.live is not None:
                self._say(f"live view: {self.live.url} (Foxglove: Open connection, Foxglove WebSocket)")
            write_header(self.recorder, self.map, self.cfg, self.speedup, time.time_ns())
            # the key's public fingerprint only: the key itself never reaches the log
            self.recorder.add_metadata(
                "signing", {"enabled": str(self.signing is not None), "key_fingerprint": self._fingerprint()}
            )
            for url in self.out_urls:
                self.gcs.append(self._open_link(url, "gcs"))
            if self.vehicle_urls:
                self.fleet.connect(self.vehicle_urls)
            else:
                self.fleet.start_own(self._own_vehicle_specs())
            self._wait_for_vehicles()
            self._make_scheduler(time.monotonic())
            self._loop()
        except (KeyboardInterrupt, _Stop):
            self.result.interrupted = True
        finally:
            try:
                self._shutdown()
            finally:
                if self.live is not None:  # after the summary: a viewer sees it
                    self.live.close()
            if handlers is not None:
                signal.signal(signal.SIGINT, handlers[0])
                signal.signal(signal.SIGTERM, handlers[1])
        return self.result

    def _fingerprint(self) -> str:
        return self.signing.fingerprint if self.signing is not None else ""

    def _on_sigterm(self, *_: object) -> None:
        raise _Stop()

    def _shutdown(self) -> None:
        self._closing = True
        if _main_thread():  # a second Ctrl-C must not leave vehicles running or the log unfinished
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        r, s = self.result, self.scheduler
        if s is not None:
            r.coverage = s.coverage()
            r.turns_per_uav = [v.turns for v in s.vehicles]
            r.tracks = [v.tracks_array() for v in s.vehicles]
            r.covered = s.covered.copy()
            r.uploads, r.upload_retries, r.upload_failures = s.uploads, s.upload_retries, s.upload_failures
            r.gaps_s, r.upload_latency_s = list(s.gaps_s), list(s.upload_latency_s)
            r.vehicles_lost, r.vehicles_rejoined = len(s.vehicles_lost), s.rejoins
            r.paths = [list(zip(up.sent_paths[0::2], up.sent_paths[1::2])) for up in self.uplinks]
            # Cancel a transfer still running: the vehicle keeps the mission it holds (ending in a loiter).
            for up in self.uplinks:
                if up.transfer is not None:
                    up.client.send_all(up.transfer.cancel(time.monotonic()))
        for link in [*self.fleet.links, *self.gcs]:
            r.frames_rejected.update(link.rejected)
        r.signing = self.signing is not None
        if self.signing is not None:
            self.signing.save()
            for text in self.signing.warnings:
                self._say(f"warning: {text}")
        self.fleet.close()
        for gcs in self.gcs:
            gcs.close()
        try:
            if self._searched_worker is not None:
                self._searched_worker.shutdown(wait=True)
                if s is not None:  # where the mission ended
                    self._build_searched(s.covered, time.time_ns())
            self.recorder.record_event(
                "/planner/summary",
                {k: val for k, val in r.to_json().items() if k not in ("config", "paths")},
                time.time_ns(),
                schema_name="decsmu.Summary",
            )
            self.recorder.close()
        except RecorderError as exc:  # --log-errors stop: the mission stopped with the log
            r.log_error = str(exc)
        if not self._heard_any:  # nobody ever answered: a log of our own heartbeats helps no one
            Path(self.result.log_path).unlink(missing_ok=True)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def serve(mission_map: MissionMap, cfg: PlannerConfig, **options: Any) -> ServeResult:
    """Run the closed loop (see the module docstring) and return what happened; `options` are Daemon's."""
    return Daemon(mission_map, cfg, **options).run()
