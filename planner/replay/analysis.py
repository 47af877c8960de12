"""`planner replay`'s analysis: read an MCAP log recorded by `planner serve` and say what happened.

One streaming pass over :func:`mission_io.logs.iter_log` rebuilds the coverage grid from the
positions the vehicles reported, and keeps per-vehicle, per-stream and per-stage aggregates only,
so memory stays flat with the log's length (tracks and planned paths are kept only when an
export or a plot asks for them). A cut or damaged log is read past its damage: every chunk that
reads back whole is used, and the byte ranges skipped are reported (``lost_ranges``; one line in
the summary, e.g. ``damaged: bytes 123456-130000 unreadable (1 chunk skipped, 412 messages lost:
...)``).

How far the vehicles strayed off the map: ``max_outside_map_m`` is the largest distance, in
metres, from a reported position to the raster's bounds (the mission grid's rows x columns of
``cell_size_m`` from its north-west corner, in the georeference's local projection); 0 when every
position lay over the raster. Per vehicle, and the largest of them.

Coverage is rebuilt as the daemon built it (planner/serve/scheduler.py ``_position``): every received
GLOBAL_POSITION_INT from one of the vehicles serve planned for (``/planner/vehicles``: link and
sysid, any compid; of those heard before planning started, the ones it lists) marks the view window around the
cell that contains it, unless the planner refused it (``/planner/position_refused``, recorded
right after the frame). A stage's coverage is serve's definition: the searched map after the
first ``positions`` positions the planner had applied when the stage's last vehicle ended it
(the ``/planner/stage`` event says how many), not when it was logged, which is later for a late
stage. A resumed run starts from the searched map its ``/planner/resume`` event holds, and its
first stages are those of the log it continues (rebuilt from that log when it is there). Where
replay cannot rebuild a stage as serve knew it (an older log, positions lost to damage, a
continued log not found) ``stages_not_rebuilt`` says which and why.

The rest of the command lives beside it: planner/replay/report.py (the text report, the
comparison, the command), planner/replay/export.py (csv, geojson, tlog, --recover),
planner/replay/plot.py (the figures), benchmarks/replay.py (`--times`: seconds and peak RSS).
"""

from __future__ import annotations

import base64
import bisect
import math
import tempfile
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.georef import GEOREF_KEYS, GEOREF_OPTIONAL_KEYS, Georef, GeorefError, georef_from_mapping
from mission_io.logs import LogReader, LostRange, damage_text, iter_log
from mission_io.recorder import BAD_DATA_TOPIC
from planner.core.decsmu import covered_fraction
from planner.core.maps import load_map
from planner.core.motion import window_offsets
from planner.errors import PlannerError
from planner.serve.log import COUNTERS, MASK_ATTACHMENT, VEHICLES_TOPIC, unpack_mask

__all__ = ["Cut", "ReplaySummary", "StreamLoss", "VehicleStats", "replay"]

MAV_TYPE_GCS = 6
# pymavlink's mavloss leaves out the SiK radio's own reports (sysid '3', compid 'D').
RADIO_SOURCE = (ord("3"), ord("D"))


@dataclass(frozen=True)
class Cut:
    """Which part of a log to analyse: up to a stage's end, and/or a window in seconds from the log start."""

    at_stage: int | None = None
    from_s: float | None = None
    to_s: float | None = None

    def __post_init__(self) -> None:
        for option, value in (("--from-s", self.from_s), ("--to-s", self.to_s)):
            if value is not None and not math.isfinite(value):
                raise PlannerError(f"{option} {value} must be a finite number of seconds")
        if self.at_stage is not None and self.at_stage < 1:
            raise PlannerError(f"--at {self.at_stage}: a stage number is >= 1")
        if self.from_s is not None and self.to_s is not None and self.from_s >= self.to_s:
            raise PlannerError(f"--from-s {self.from_s} must be before --to-s {self.to_s}")

    @property
    def whole(self) -> bool:
        return self.at_stage is None and self.from_s is None and self.to_s is None


@dataclass
class VehicleStats:
    sysid: int
    link: str
    messages: int = 0
    positions: int = 0
    first_ns: int = 0
    last_ns: int = 0
    first_position: tuple[float, float] | None = None  # (lat_deg, lon_deg)
    last_position: tuple[float, float] | None = None
    turns: int = 0
    max_outside_map_m: float | None = None  # None: the log has no map to measure against
    track: array = field(default_factory=lambda: array("d"))  # lat, lon, lat, lon ... when kept

    @property
    def rate_hz(self) -> float:
        span_s = (self.last_ns - self.first_ns) / 1e9
        return self.messages / span_s if span_s > 0 else 0.0

    @property
    def position_rate_hz(self) -> float:
        span_s = (self.last_ns - self.first_ns) / 1e9
        return self.positions / span_s if span_s > 0 else 0.0


@dataclass
class StreamLoss:
    """One (link, source sysid, source compid) stream of received frames, counted as mavloss does."""

    link: str
    sysid: int
    compid: int
    received: int = 0
    lost: int = 0
    last_seq: int = -1

    @property
    def loss_pct(self) -> float:
        return 100.0 * self.lost / (self.received + self.lost) if self.received else 0.0


@dataclass
class ReplaySummary:
    path: str
    complete: bool | None  # None: the cut ended the pass before the end of the file
    damage: str | None
    messages_read: int
    start_ns: int = 0  # the first message of the log
    window_start_ns: int = 0  # the first and last message analysed
    window_end_ns: int = 0
    map_name: str = ""
    map_source: str = ""
    mission_cells: int = 0
    speedup: float | None = None
    stages_planned: int | None = None
    vehicles: dict[int, VehicleStats] = field(default_factory=dict)
    streams: dict[tuple[str, int, int], StreamLoss] = field(default_factory=dict)
    stage_numbers: list[int] = field(default_factory=list)
    coverage_per_stage: list[float] = field(default_factory=list)  # rebuilt from positions
    planner_coverage_per_stage: list[float] = field(default_factory=list)  # the planner's /planner/stage
    # stages whose coverage replay could not rebuild as serve knew it: [{"stages": [...], "why": ...}]
    stages_not_rebuilt: list[dict[str, Any]] = field(default_factory=list)
    resumed_from: str | None = None  # the log a resumed run continued
    coverage: float = 0.0
    positions_marked: int = 0
    planner_summary: dict[str, Any] | None = None
    uploads: int = 0
    upload_retries: int = 0
    upload_failures: int = 0
    gaps_s: list[float] = field(default_factory=list)
    upload_latency_s: list[float] = field(default_factory=list)
    # The counters of serve's --json (planner/serve/report.py ServeResult), from the planner's
    # events, with the same meaning: uploads and failures are /planner/upload events, retries those
    # of every transfer (given-up and superseded ones too), vehicles lost those lost at least once.
    uploads_verified: int = 0
    missions_mismatched: int = 0
    verifies_skipped: int = 0
    uploads_superseded: int = 0
    vehicles_lost_sysids: list[int] = field(default_factory=list)
    vehicles_rejoined: int = 0
    positions_refused: int = 0
    progress_refused: int = 0
    mission: np.ndarray | None = None
    covered: np.ndarray | None = None
    georef: Georef | None = None
    planned: list[tuple[int, int, list[list[int]]]] = field(default_factory=list)  # (sysid, stage, cells) when kept
    area_geojson: str | None = None
    lost_ranges: list[LostRange] = field(default_factory=list)  # byte ranges the reader skipped

    @property
    def vehicles_lost(self) -> int:
        return len(self.vehicles_lost_sysids)

    def counters(self) -> dict[str, Any]:
        """The counters serve's --json and the log's /planner/summary have, by the same names."""
        return {name: getattr(self, name) for name in COUNTERS}

    @property
    def counters_disagree(self) -> dict[str, tuple[Any, Any]]:
        """Counter -> (replay's, the summary's) where the log's /planner/summary says otherwise."""
        if not self.planner_summary:
            return {}
        return {
            k: (v, self.planner_summary[k])
            for k, v in self.counters().items()
            if k in self.planner_summary and self.planner_summary[k] != v
        }

    @property
    def max_outside_map_m(self) -> float | None:
        """The farthest any vehicle went outside the map's raster, in metres (None: no map)."""
        values = [v.max_outside_map_m for v in self.vehicles.values() if v.max_outside_map_m is not None]
        return max(values) if values else None

    @property
    def duration_s(self) -> float:
        return (self.window_end_ns - self.window_start_ns) / 1e9

    @property
    def turns_per_uav(self) -> list[int]:
        return [v.turns for _, v in sorted(self.vehicles.items())]

    @property
    def coverage_agrees(self) -> bool:
        same_stages = self.coverage_per_stage == self.planner_coverage_per_stage
        final = self.planner_summary.get("coverage") if self.planner_summary else None
        return same_stages and (final is None or final == self.coverage)

    def tracks_cells(self) -> list[np.ndarray]:
        """Each vehicle's flown track, (k, 2) fractional (col, row) cells, in sysid order."""
        tracks = []
        for _, v in sorted(self.vehicles.items()):
            latlon = np.frombuffer(v.track, dtype=float).reshape(-1, 2)
            tracks.append(np.array([self.georef.latlon_to_cell_frac(lat, lon) for lat, lon in latlon]).reshape(-1, 2))
        return tracks

    def to_json(self) -> dict[str, Any]:
        """The figures of the summary and of the plot, as data."""
        return {
            "log": self.path,
            "complete": self.complete,
            "damage": self.damage,
            "lost_ranges": [
                {
                    "start": r.start,
                    "end": r.end,
                    "chunks": r.chunks,
                    "chunks_exact": r.chunks_exact,
                    "messages": r.messages,
                    "reason": r.reason,
                }
                for r in self.lost_ranges
            ],
            "messages_read": self.messages_read,
            "window_s": [(self.window_start_ns - self.start_ns) / 1e9, (self.window_end_ns - self.start_ns) / 1e9],
            "duration_s": self.duration_s,
            "map": self.map_source,
            "mission_cells": self.mission_cells,
            "vehicles": [
                {
                    "sysid": v.sysid,
                    "link": v.link,
                    "messages": v.messages,
                    "rate_hz": v.rate_hz,
                    "positions": v.positions,
                    "position_rate_hz": v.position_rate_hz,
                    "first_position_deg": v.first_position,
                    "last_position_deg": v.last_position,
                    "turns": v.turns,
                    "max_outside_map_m": v.max_outside_map_m,
                    "track_lat_lon_deg": np.frombuffer(v.track, dtype=float).reshape(-1, 2).tolist(),
                }
                for _, v in sorted(self.vehicles.items())
            ],
            "stages": self.stage_numbers,
            "coverage_per_stage": self.coverage_per_stage,
            "planner_coverage_per_stage": self.planner_coverage_per_stage,
            "stages_not_rebuilt": self.stages_not_rebuilt,
            "resumed_from": self.resumed_from,
            "coverage": self.coverage,
            "planner_coverage": self.planner_summary.get("coverage") if self.planner_summary else None,
            "coverage_agrees": self.coverage_agrees,
            "turns_per_uav": self.turns_per_uav,
            "planner_turns_per_uav": self.planner_summary.get("turns_per_uav") if self.planner_summary else None,
            **self.counters(),
            "counters_disagree": {k: list(v) for k, v in self.counters_disagree.items()},
            "gaps_s": self.gaps_s,
            "upload_latency_s": self.upload_latency_s,
            "signing": self.planner_summary.get("signing") if self.planner_summary else None,
            "frames_rejected": self.planner_summary.get("frames_rejected", {}) if self.planner_summary else {},
            "max_outside_map_m": self.max_outside_map_m,
            "lost_packets": [
                {
                    "link": s.link,
                    "sysid": s.sysid,
                    "compid": s.compid,
                    "received": s.received,
                    "lost": s.lost,
                    "loss_pct": s.loss_pct,
                }
                for _, s in sorted(self.streams.items())
            ],
        }


def _frame_seq(raw_base64: str) -> int | None:
    """The sequence byte of a MAVLink frame: byte 4 of a v2 frame (0xFD), byte 2 of a v1 frame (0xFE)."""
    frame = base64.b64decode(raw_base64[:8])  # 8 base64 characters are the first 6 bytes
    if len(frame) > 4 and frame[0] == 0xFD:
        return frame[4]
    if len(frame) > 2 and frame[0] == 0xFE:
        return frame[2]
    return None


def _load_mission(log: LogReader, meta: dict[str, str]) -> np.ndarray:
    """The mask planned on: the daemon's mask attachment (after threshold, invert, resampling)."""
    attachment = next((a for a in log.attachments if a.name == MASK_ATTACHMENT), None)
    if attachment is None:
        raise PlannerError(f"{log.path}: the log holds no mission mask (not recorded by planner serve?)")
    with tempfile.TemporaryDirectory() as tmp:
        # load_map knows a file by its suffix, so the attachment keeps its name.
        map_file = Path(tmp) / attachment.name
        map_file.write_bytes(attachment.data)
        mission = load_map(map_file).mission
    return mission


class _CoverageGrid:
    """The searched map, rebuilt from positions in the order the daemon recorded and applied them.

    It also keeps how many mission cells were searched after each position that searched a new
    one (at most one entry per mission cell: memory is the map's, not the log's), so the coverage
    after the first p positions (a stage's end, `coverage_at`) is known after the fact too."""

    def __init__(self, mission: np.ndarray, view_radius_cells: int) -> None:
        self.mission = mission
        self.covered = np.zeros_like(mission)
        self.mission_cells = int(np.count_nonzero(mission))
        self.view_radius_cells = view_radius_cells
        self._offsets = window_offsets(view_radius_cells)
        self.positions = 0  # positions marked
        self.searched = 0  # mission cells marked
        self._change_p = array("q", [0])  # after this many positions ...
        self._change_n = array("q", [0])  # ... this many mission cells were searched

    def position(self, cell: tuple[int, int]) -> None:
        cells = np.asarray(cell) + self._offsets
        rows, cols = self.mission.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] >= 0) & (cells[:, 1] < rows)
        c, r = cells[inside, 0], cells[inside, 1]
        new = self.mission[r, c] & ~self.covered[r, c]  # a window's cells are distinct
        self.positions += 1
        n = int(np.count_nonzero(new))
        if n:
            self.covered[r[new], c[new]] = True
            self.searched += n
            self._change_p.append(self.positions)
            self._change_n.append(self.searched)

    def add_base(self, searched: np.ndarray) -> None:
        """A resumed run's searched map (serve's, when it started), under every position of this log."""
        self.covered |= searched & self.mission
        self.searched = int(np.count_nonzero(self.covered))
        self._change_p, self._change_n = array("q", [self.positions]), array("q", [self.searched])

    def coverage(self) -> float:
        # The core's one formula (the scheduler's too), so equal grids give bit-equal floats.
        return covered_fraction(self.mission, self.covered)

    def coverage_at(self, positions: int) -> float:
        """The coverage after the first `positions` positions (covered_fraction's float, exactly)."""
        k = bisect.bisect_right(self._change_p, positions) - 1
        return float(self._change_n[max(k, 0)]) / float(self.mission_cells)


class _MapBounds:
    """The raster's extent, and how far (metres) a position lies outside it."""

    def __init__(self, georef: Georef, rows: int, cols: int) -> None:
        self.to_xy_m = georef.latlon_to_xy_m  # the map's frame, exactly (a few us a position)
        self.width_m, self.height_m = cols * georef.cell_size_m, rows * georef.cell_size_m

    def outside_m(self, lat: float, lon: float) -> float:
        """Distance from (lat, lon) to the raster's rectangle; 0 inside or on its edge."""
        east, south = self.to_xy_m(lat, lon)
        dx = -east if east < 0.0 else (east - self.width_m if east > self.width_m else 0.0)
        dy = -south if south < 0.0 else (south - self.height_m if south > self.height_m else 0.0)
        return math.hypot(dx, dy)


def _vehicle_of_link(link: str) -> int | None:
    """The sysid a link carries before any heartbeat: the daemon knows a vehicle it started
    ("vehicleN") as sysid N from the start, one it connected to ("linkN") from its first heartbeat."""
    if link.startswith("vehicle") and link[len("vehicle") :].isdigit():
        return int(link[len("vehicle") :])
    return None


def replay(path: str | Path, cut: Cut = Cut(), *, keep_tracks: bool = False, _depth: int = 0) -> ReplaySummary:
    """Summarise one log in one streaming pass (see the module docstring).

    Raises
    ------
    mission_io.logs.LogError
        The file is missing, empty or not MCAP.
    PlannerError
        The log has no vehicles, no map, or fewer stages than ``cut.at_stage``.
    """
    log = iter_log(path)
    s: ReplaySummary | None = None
    link_sysid: dict[str, int | None] = {}
    grid: _CoverageGrid | None = None
    georef: Georef | None = None
    bounds: _MapBounds | None = None
    view_radius = 1
    horizon = 0
    pending_turns: dict[tuple[int, int], int] = {}
    turns_per_sysid: dict[int, int] = {}
    senders: dict[tuple[str, int], VehicleStats] = {}
    from_ns = to_ns = None
    ranges_seen = 0
    identified: set[tuple[str, int]] | None = None  # VEHICLES_TOPIC: the (link, sysid) pairs serve applies
    planning = False  # past the start-up (VEHICLES_TOPIC or a stage)
    # positions before planning started: (link, sysid, lat, lon, time_boot_ms, old rule, counting)
    early: list[tuple[str, int, float, float, int, bool, bool]] = []
    early_chosen = False  # VEHICLES_TOPIC came: `early` holds those serve applies, until refusals follow
    pending: tuple[float, float, bool] | None = None  # the last position, until no refusal follows it
    pending_sysid = None
    notes: dict[str, list[int]] = {}  # why -> stages whose coverage is not rebuilt as serve knew it

    def mark(lat: float, lon: float, counting: bool) -> None:
        if grid is None:
            raise PlannerError(f"{path}: the log has positions but no map metadata (not recorded by planner serve?)")
        col_f, row_f = georef.latlon_to_cell_frac(lat, lon)
        grid.position((math.floor(col_f), math.floor(row_f)))
        if counting:
            s.positions_marked += 1

    def flush_pending() -> None:
        nonlocal pending
        if pending is not None:
            mark(*pending)
            pending = None

    def choose_early(pairs: set[tuple[str, int]]) -> None:
        """Serve's start-up positions (planner/serve/fleet.py wait_until_complete): its vehicles', and
        the first UNCLAIMED_POSITIONS heard before a heartbeat said whose they are ("unknown")."""
        nonlocal early_chosen
        sysids = {sysid for _, sysid in pairs}
        unknown = 0
        chosen = []
        for entry in early:
            link, sysid = entry[0], entry[1]
            if link == "unknown":
                unknown += 1
                if unknown <= UNCLAIMED_POSITIONS and sysid in sysids:
                    chosen.append(entry)
            elif (link, sysid) in pairs:
                chosen.append(entry)
        early[:] = chosen
        early_chosen = True

    def flush_early() -> None:
        """Mark the start-up positions: those serve chose (no refusal follows any more), or (a log
        without VEHICLES_TOPIC) those of each link's vehicle."""
        nonlocal early_chosen
        for _link, _sysid, lat, lon, _boot, old_rule, counting in early:
            if (early_chosen or old_rule) and (lat or lon):  # (0, 0): no fix, not applied by serve
                mark(lat, lon, counting)
        early.clear()
        early_chosen = False

    def refuse_early(data: dict[str, Any]) -> bool:
        key = (data.get("sysid"), data.get("lat"), data.get("lon"), data.get("time_boot_ms"))
        for k, entry in enumerate(early):
            if (entry[1], round(entry[2] * 1e7), round(entry[3] * 1e7), entry[4]) == key:
                del early[k]
                return True
        return False

    def stage_coverage(stage: int, positions: Any) -> float:
        """Serve's definition (planner/serve/scheduler.py): the searched map after the positions the
        planner had applied when the stage's last vehicle ended it (`positions`)."""
        if grid is None:
            return 0.0
        why = None
        if positions is None:
            why = "the log records no stage ends (an older serve): the coverage when the stage was logged"
        elif log.lost_ranges:
            why = "positions lost with the log's damaged bytes before it: rebuilt from those that remain"
        elif int(positions) > grid.positions:
            why = f"the planner had applied {int(positions)} positions, the log holds {grid.positions}"
        if why is not None:
            notes.setdefault(why, []).append(stage)
            return grid.coverage()
        return grid.coverage_at(int(positions))

    with log:
        for topic, _schema, ns, data in log:
            if len(log.lost_ranges) != ranges_seen:
                # Frames were lost with a damaged chunk: a sequence gap across it is not radio loss.
                ranges_seen = len(log.lost_ranges)
                for stream in s.streams.values() if s is not None else ():
                    stream.last_seq = -1
            if s is None:  # metadata and attachments come before the first message
                s = ReplaySummary(str(path), False, None, 0, start_ns=ns, window_start_ns=ns, window_end_ns=ns)
                meta = dict(log.metadata)
                config, map_meta = meta.get("config", {}), meta.get("map")
                view_radius = int(config.get("view_radius_cells", 1))
                horizon = int(config.get("horizon_steps", 0))
                s.stages_planned = int(config["stages"]) if "stages" in config else None
                if map_meta is not None:
                    s.map_name, s.map_source = map_meta.get("name", ""), map_meta.get("source", "")
                    s.speedup = float(map_meta["speedup"]) if "speedup" in map_meta else None
                    # serve_log.write_header records the Georef's fields as text.
                    georef = _log_georef(path, map_meta)
                    grid = _CoverageGrid(_load_mission(log, map_meta), view_radius)
                    s.mission_cells = grid.mission_cells
                    bounds = _MapBounds(georef, *grid.mission.shape)
                from_ns = ns + int(cut.from_s * 1e9) if cut.from_s is not None else None
                to_ns = ns + int(cut.to_s * 1e9) if cut.to_s is not None else None
            if to_ns is not None and ns > to_ns:
                break
            # Before the window only the state moves on (the searched map, who is who, turns so far).
            counting = from_ns is None or ns >= from_ns
            last_ns = ns
            if counting:
                if s.window_start_ns < (from_ns or 0):
                    s.window_start_ns = ns
                s.window_end_ns = ns
            if topic.startswith("/mavlink/"):
                if not isinstance(data, dict) or data.get("_direction") != "rx" or topic == BAD_DATA_TOPIC:
                    continue
                flush_pending()  # the planner handles each frame before it records the next one
                if early_chosen:
                    flush_early()
                _, _, sys_text, comp_text, kind = topic.split("/", 4)
                sysid, compid = int(sys_text), int(comp_text)
                link = data.get("_link", "")
                if link not in link_sysid:
                    link_sysid[link] = _vehicle_of_link(link)
                if (
                    link_sysid[link] is None
                    and kind == "HEARTBEAT"
                    and compid == 1
                    and data.get("type") != MAV_TYPE_GCS
                ):
                    link_sysid[link] = sysid
                if counting and (sysid, compid) != RADIO_SOURCE:
                    seq = _frame_seq(data.get("_raw_base64", ""))
                    if seq is not None:
                        stream = s.streams.get((link, sysid, compid))
                        if stream is None:
                            stream = s.streams[(link, sysid, compid)] = StreamLoss(link, sysid, compid)
                        if stream.last_seq >= 0:
                            stream.lost += (seq - stream.last_seq - 1) % 256
                        stream.last_seq = seq
                        stream.received += 1
                # Counted per (link, source) from the first frame: which source is the link's vehicle
                # may be known only at its first heartbeat; the others are dropped at the end.
                sender = senders.get((link, sysid))
                if sender is None:
                    sender = senders[(link, sysid)] = VehicleStats(sysid, link)
                    if bounds is not None:
                        sender.max_outside_map_m = 0.0
                if counting:
                    sender.messages += 1
                    sender.first_ns = sender.first_ns or ns
                    sender.last_ns = ns
                if kind != "GLOBAL_POSITION_INT":
                    continue
                lat, lon = data["lat"] / 1e7, data["lon"] / 1e7
                if counting:
                    sender.positions += 1
                    sender.first_position = sender.first_position or (lat, lon)
                    sender.last_position = (lat, lon)
                    if bounds is not None:
                        outside = bounds.outside_m(lat, lon)
                        if outside > sender.max_outside_map_m:
                            sender.max_outside_map_m = outside
                    if keep_tracks:
                        sender.track.extend((lat, lon))
                # The daemon applies the positions of the vehicles it knows (by link and sysid, any
                # compid), those heard before planning started too: VEHICLES_TOPIC says which they
                # are (a log without it: the link's vehicle as its first autopilot heartbeat says).
                old_rule = sysid == link_sysid[link]
                if data["lat"] == 0 and data["lon"] == 0:
                    continue  # (0, 0): a vehicle without a fix, which serve does not apply (planner/serve/scheduler.py)
                if identified is None and not planning:
                    early.append((link, sysid, lat, lon, int(data.get("time_boot_ms", 0)), old_rule, counting))
                elif (link, sysid) in identified if identified is not None else old_rule:
                    flush_pending()
                    pending = (lat, lon, counting)  # marked unless the planner refused it (next event)
                    pending_sysid = sysid
            elif topic == "/planner/stage":
                flush_pending()
                flush_early()
                planning = True
                if counting:
                    s.stage_numbers.append(int(data["stage"]))
                    s.planner_coverage_per_stage.append(float(data["coverage"]))
                    s.coverage_per_stage.append(stage_coverage(int(data["stage"]), data.get("positions")))
                if cut.at_stage is not None and data["stage"] >= cut.at_stage:
                    break
            elif topic == VEHICLES_TOPIC:
                vehicles = data.get("vehicles", [])
                identified = {(str(v["link"]), int(v["sysid"])) for v in vehicles}
                if all("early" in v for v in vehicles):  # the start-up positions serve applies, as it says
                    early[:] = [
                        (str(v["link"]), int(v["sysid"]), lat_e7 / 1e7, lon_e7 / 1e7, int(boot), True, counting)
                        for v in vehicles
                        for lat_e7, lon_e7, boot in v["early"]
                    ]
                    early_chosen = True
                else:
                    choose_early(identified)
                planning = True
            elif topic == "/planner/resume":
                flush_pending()
                resumed = _resumed_stages(path, data, _depth)
                if grid is not None and "searched" in data:
                    grid.add_base(unpack_mask(data["searched"]))
                s.resumed_from = str(data.get("log"))
                if counting and resumed is not None:
                    numbers, planner_cov, rebuilt, why = resumed
                    s.stage_numbers += numbers
                    s.planner_coverage_per_stage += planner_cov
                    s.coverage_per_stage += rebuilt
                    if why:
                        s.stages_not_rebuilt.append({"stages": numbers, "why": why})
                elif counting:
                    s.stages_not_rebuilt.append(
                        {
                            "stages": list(range(1, int(data.get("stages", 0)) + 1)),
                            "why": "resumed stages not recorded in the resume event (an older log)",
                        }
                    )
            elif topic == "/planner/plan":
                # The daemon counts a plan's turns when its upload succeeds.
                pending_turns[(data["sysid"], data["stage"])] = sum(1 for t in data["turns"] if t)
                if keep_tracks and counting:
                    s.planned.append((data["sysid"], data["stage"], data["cells"][-(horizon + 1) :]))
            elif topic == "/planner/upload":
                turns = pending_turns.pop((data["sysid"], data["stage"]), 0)
                if data.get("ok"):
                    turns_per_sysid[data["sysid"]] = turns_per_sysid.get(data["sysid"], 0) + turns
                    if counting:
                        s.uploads += 1
                        s.upload_retries += int(data.get("retries", 0))
                        s.upload_latency_s.append(float(data["latency_s"]))
                        if data["stage"] > 1:  # the daemon has no gap before a vehicle's first stage
                            s.gaps_s.append(float(data["gap_s"]))
                elif counting:
                    s.upload_failures += 1
                    s.upload_retries += int(data.get("retries", 0))
            elif topic == "/planner/vehicle_lost":
                if counting and int(data["sysid"]) not in s.vehicles_lost_sysids:
                    s.vehicles_lost_sysids = sorted([*s.vehicles_lost_sysids, int(data["sysid"])])
            elif topic == "/planner/vehicle_rejoined":
                s.vehicles_rejoined += counting
            elif topic in ("/planner/upload_abandoned", "/planner/upload_superseded"):
                if counting:  # a transfer given up (its vehicle lost) or replaced: its retries count
                    s.upload_retries += int(data.get("retries", 0))
                    s.uploads_superseded += topic == "/planner/upload_superseded"
            elif topic == "/planner/verify":
                if counting:
                    s.uploads_verified += data.get("result") == "verified"
                    s.verifies_skipped += data.get("result") == "skipped"
            elif topic == "/planner/mission_mismatch":
                s.missions_mismatched += counting
            elif topic == "/planner/position_refused":
                if early_chosen and refuse_early(data):
                    pass  # a start-up position, refused when planning started
                elif pending is not None and pending_sysid == data.get("sysid"):
                    pending = None  # the position just recorded: never applied
                s.positions_refused += counting
            elif topic == "/planner/progress_refused":
                s.progress_refused += counting
            elif topic == "/planner/summary" and counting:
                s.planner_summary = data
            elif topic == "/map/area" and keep_tracks:
                s.area_geojson = data.get("geojson")
    if s is None:
        raise PlannerError(f"{path}: the log holds no messages" + (f" ({log.damage})" if log.damage else ""))
    flush_pending()
    flush_early()
    s.stages_not_rebuilt += [{"stages": stages, "why": why} for why, stages in notes.items()]
    s.messages_read = log.message_count
    s.lost_ranges = list(log.lost_ranges)
    # A cut ends the pass early: what was skipped before it is still reported, but not as the whole story.
    s.complete, s.damage = (log.complete, log.damage) if log.finished else (None, damage_text(s.lost_ranges, False))
    s.vehicles = {sysid: senders[(link, sysid)] for link, sysid in link_sysid.items() if (link, sysid) in senders}
    for sysid, vehicle in s.vehicles.items():
        vehicle.turns = turns_per_sysid.get(sysid, 0)
    if not s.vehicles:
        raise PlannerError(f"{path}: no vehicles in the log (no HEARTBEAT from a vehicle on any link)")
    if from_ns is not None and s.window_end_ns < from_ns:
        raise PlannerError(
            f"--from-s {cut.from_s:g}: the log ends {(last_ns - s.start_ns) / 1e9:.1f} s after its start"
        )
    if cut.at_stage is not None and (not s.stage_numbers or s.stage_numbers[-1] < cut.at_stage):
        raise PlannerError(
            f"{path}: --at {cut.at_stage}, but the log has {s.stage_numbers[-1] if s.stage_numbers else 0} stages"
        )
    if grid is not None:
        s.coverage = grid.coverage()
        s.mission, s.covered = grid.mission, grid.covered
    s.georef = georef
    return s


MAX_RESUME_DEPTH = 8
UNCLAIMED_POSITIONS = 1000  # planner/serve/fleet.py keeps this many positions heard before their vehicle's heartbeat


def _resumed_stages(
    path: str | Path, event: dict[str, Any], depth: int
) -> tuple[list[int], list[float], list[float], str | None] | None:
    """A resumed run's first stages (serve's --json starts with them): their numbers, serve's
    coverage, replay's coverage (rebuilt from the log they continue when it is there) and, when
    not rebuilt, why. None: the event is an older serve's, without them."""
    if "stage_numbers" not in event:
        return None
    numbers = [int(k) for k in event["stage_numbers"]]
    planner = [float(c) for c in event["coverage_per_stage"]]
    continued = Path(str(event.get("log", "")))
    if not continued.is_absolute() and not continued.exists():
        continued = Path(path).parent / continued.name  # moved beside this log
    if not continued.is_file():
        return numbers, planner, list(planner), f"resumed from {event.get('log')}, not found: serve's figures"
    if depth >= MAX_RESUME_DEPTH:
        return numbers, planner, list(planner), f"resumed from {continued}: more than {MAX_RESUME_DEPTH} resumes deep"
    try:
        before = replay(continued, _depth=depth + 1)
    except (PlannerError, OSError, ValueError) as exc:
        return numbers, planner, list(planner), f"resumed from {continued}, unreadable ({exc}): serve's figures"
    rebuilt = dict(zip(before.stage_numbers, before.coverage_per_stage))
    if any(k not in rebuilt for k in numbers):
        return numbers, planner, list(planner), f"resumed from {continued}, which lacks some of them: serve's figures"
    missing = [st for note in before.stages_not_rebuilt for st in note["stages"] if st in numbers]
    why = f"resumed from {continued}, where they are not rebuilt either" if missing else None
    return numbers, planner, [rebuilt[k] for k in numbers], why


def _log_georef(path: str | Path, map_meta: dict[str, str]) -> Georef:
    """The georeference serve_log.write_header recorded (its fields as text) -> Georef; PlannerError
    in one line when the log's map metadata lacks it or holds something else than numbers."""
    try:
        keys = (*GEOREF_KEYS, *GEOREF_OPTIONAL_KEYS)  # serve records None for a centre not given
        georef = georef_from_mapping({k: float(v) for k, v in map_meta.items() if k in keys and v != "None"})
    except (ValueError, GeorefError) as exc:
        raise PlannerError(f"{path}: the log's map metadata: {exc}") from None
    if georef is None:
        raise PlannerError(f"{path}: the log's map metadata has no georeference (not a log of planner serve?)")
    return georef
