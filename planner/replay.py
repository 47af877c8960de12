"""`planner replay`: read an MCAP log recorded by `planner serve` and say what happened.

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

Coverage is rebuilt as the daemon built it (planner/scheduler.py ``_position``): every received
GLOBAL_POSITION_INT whose source is the vehicle on that link marks the view window around the
cell that contains it. Per-stage coverage is the grid as it stood when the planner recorded each
``/planner/stage`` event, so it can be checked against the planner's own figure.

``python -m planner.replay LOG --times 3`` measures a summary: seconds each and peak RSS.
"""

from __future__ import annotations

import argparse
import base64
import csv
import io
import json
import math
import resource
import sys
import tempfile
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission_io.georef import Georef
from mission_io.logs import LogError, LogReader, LostRange, damage_text, iter_log, raw_frames, salvage, write_tlog
from mission_io.recorder import BAD_DATA_TOPIC
from planner.decsmu import covered_fraction
from planner.errors import PlannerError
from planner.maps import load_map
from planner.motion import mark_windows
from planner.outputs import check_output_path, write_json
from planner.serve_log import MASK_ATTACHMENT

__all__ = [
    "Cut",
    "ReplaySummary",
    "StreamLoss",
    "VehicleStats",
    "bench",
    "compare_text",
    "export_csv",
    "export_geojson",
    "export_tlog",
    "replay",
    "run_cli",
    "summary_text",
]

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
    coverage: float = 0.0
    positions_marked: int = 0
    planner_summary: dict[str, Any] | None = None
    uploads: int = 0
    upload_retries: int = 0
    upload_failures: int = 0
    gaps_s: list[float] = field(default_factory=list)
    upload_latency_s: list[float] = field(default_factory=list)
    vehicles_lost: list[int] = field(default_factory=list)
    mission: np.ndarray | None = None
    covered: np.ndarray | None = None
    georef: Georef | None = None
    planned: list[tuple[int, int, list[list[int]]]] = field(default_factory=list)  # (sysid, stage, cells) when kept
    area_geojson: str | None = None
    lost_ranges: list[LostRange] = field(default_factory=list)  # byte ranges the reader skipped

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
            "coverage": self.coverage,
            "planner_coverage": self.planner_summary.get("coverage") if self.planner_summary else None,
            "coverage_agrees": self.coverage_agrees,
            "turns_per_uav": self.turns_per_uav,
            "planner_turns_per_uav": self.planner_summary.get("turns_per_uav") if self.planner_summary else None,
            "uploads": self.uploads,
            "upload_retries": self.upload_retries,
            "upload_failures": self.upload_failures,
            "gaps_s": self.gaps_s,
            "upload_latency_s": self.upload_latency_s,
            "vehicles_lost": self.vehicles_lost,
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
    """The searched map, rebuilt from positions in the order the daemon recorded and applied them."""

    def __init__(self, mission: np.ndarray, view_radius_cells: int) -> None:
        self.mission = mission
        self.covered = np.zeros_like(mission)
        self.mission_cells = int(np.count_nonzero(mission))
        self.view_radius_cells = view_radius_cells

    def position(self, cell: tuple[int, int]) -> None:
        mark_windows(self.covered, self.mission, np.array([cell]), self.view_radius_cells)

    def coverage(self) -> float:
        # The core's one formula (the scheduler's too), so equal grids give bit-equal floats.
        return covered_fraction(self.mission, self.covered)


class _MapBounds:
    """The raster's extent, and how far (metres) a position lies outside it."""

    def __init__(self, georef: Georef, rows: int, cols: int) -> None:
        # Georef.latlon_to_xy_m, with its constants taken out of the per-position path.
        self.lat0, self.lon0 = georef.north_west_corner_lat_deg, georef.north_west_corner_lon_deg
        self.m_per_deg_lat = georef.latlon_to_xy_m(self.lat0 - 1.0, self.lon0)[1]
        self.m_per_deg_lon = georef.latlon_to_xy_m(self.lat0, self.lon0 + 1.0)[0]
        self.width_m, self.height_m = cols * georef.cell_size_m, rows * georef.cell_size_m

    def outside_m(self, lat: float, lon: float) -> float:
        """Distance from (lat, lon) to the raster's rectangle; 0 inside or on its edge."""
        east = (lon - self.lon0) * self.m_per_deg_lon
        south = (self.lat0 - lat) * self.m_per_deg_lat
        dx = -east if east < 0.0 else (east - self.width_m if east > self.width_m else 0.0)
        dy = -south if south < 0.0 else (south - self.height_m if south > self.height_m else 0.0)
        return math.hypot(dx, dy)


def _vehicle_of_link(link: str) -> int | None:
    """The sysid a link carries before any heartbeat: the daemon knows a vehicle it started
    ("vehicleN") as sysid N from the start, one it connected to ("linkN") from its first heartbeat."""
    if link.startswith("vehicle") and link[len("vehicle") :].isdigit():
        return int(link[len("vehicle") :])
    return None


def replay(path: str | Path, cut: Cut = Cut(), *, keep_tracks: bool = False) -> ReplaySummary:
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
                    georef = Georef(
                        *(
                            float(map_meta[k])
                            for k in (
                                "north_west_corner_lat_deg",
                                "north_west_corner_lon_deg",
                                "cell_size_m",
                                "altitude_m",
                            )
                        )
                    )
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
                # The daemon marks only the positions of a vehicle it knows (by sysid, any compid).
                if sysid == link_sysid[link]:
                    if grid is None:
                        raise PlannerError(
                            f"{path}: the log has positions but no map metadata (not recorded by planner serve?)"
                        )
                    col_f, row_f = georef.latlon_to_cell_frac(lat, lon)
                    grid.position((math.floor(col_f), math.floor(row_f)))
                    if counting:
                        s.positions_marked += 1
            elif topic == "/planner/stage":
                if counting:
                    s.stage_numbers.append(int(data["stage"]))
                    s.planner_coverage_per_stage.append(float(data["coverage"]))
                    s.coverage_per_stage.append(grid.coverage() if grid is not None else 0.0)
                if cut.at_stage is not None and data["stage"] >= cut.at_stage:
                    break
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
                if counting:
                    s.vehicles_lost.append(int(data["sysid"]))
            elif topic == "/planner/summary" and counting:
                s.planner_summary = data
            elif topic == "/map/area" and keep_tracks:
                s.area_geojson = data.get("geojson")
    if s is None:
        raise PlannerError(f"{path}: the log holds no messages" + (f" ({log.damage})" if log.damage else ""))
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


# --- text -----------------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f} %"


def _latlon(p: tuple[float, float] | None) -> str:
    return "-" if p is None else f"{p[0]:.6f}, {p[1]:.6f}"


def _sampled(n: int, k: int = 10) -> list[int]:
    """About k indices spread over 0..n-1, always the last."""
    if n <= k:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})


def summary_text(s: ReplaySummary) -> str:
    size = Path(s.path).stat().st_size
    lines = [f"log            {s.path} ({size / 1e6:.1f} MB, {s.messages_read} messages)"]
    if s.complete is None:
        lines.append("               read up to the cut only")
        if s.damage:
            lines.append(f"DAMAGED        {s.damage}")
    elif not s.complete:
        lines.append(f"DAMAGED        {s.damage}")
        lines.append(f"               recovered {s.messages_read} messages from every readable chunk; analysing those")
    lines.append(f"map            {s.map_name} ({s.map_source}), {s.mission_cells} mission cells")
    start_s, end_s = (s.window_start_ns - s.start_ns) / 1e9, (s.window_end_ns - s.start_ns) / 1e9
    simulated = f" ({s.duration_s * s.speedup:.0f} s simulated at speed-up {s.speedup:g})" if s.speedup else ""
    lines.append(
        f"duration       {s.duration_s:.1f} s of wall time{simulated}, from {start_s:.1f} s to {end_s:.1f} s of the log"
    )
    lines.append(f"vehicles       {len(s.vehicles)}")
    lines.append(
        f"  {'sysid':>5}  {'link':<10} {'messages':>8} {'rate/s':>7} {'positions':>9} {'pos/s':>6}  "
        f"{'first position (lat, lon)':<25}  last position (lat, lon)"
    )
    for _, v in sorted(s.vehicles.items()):
        lines.append(
            f"  {v.sysid:>5}  {v.link:<10} {v.messages:>8} {v.rate_hz:>7.1f} {v.positions:>9} {v.position_rate_hz:>6.1f}  "
            f"{_latlon(v.first_position):<25}  {_latlon(v.last_position)}"
        )
    if s.max_outside_map_m is not None:
        per_vehicle = ", ".join(f"{v.sysid}: {v.max_outside_map_m:.1f}" for _, v in sorted(s.vehicles.items()))
        lines.append(
            f"outside map    max {s.max_outside_map_m:.1f} m beyond the raster's edge (per sysid, m: {per_vehicle})"
        )
    of = f" of {s.stages_planned}" if s.stages_planned else ""
    lines.append(f"stages         {s.stage_numbers[-1] if s.stage_numbers else 0}{of}")
    planner_final = s.planner_summary.get("coverage") if s.planner_summary else None
    stages_same = sum(a == b for a, b in zip(s.coverage_per_stage, s.planner_coverage_per_stage))
    verdict = "agree exactly" if s.coverage_agrees else "DISAGREE"
    lines.append(
        f"coverage       {_pct(s.coverage)} from {s.positions_marked} reported positions; "
        f"planner {_pct(planner_final)}; per stage {stages_same}/{len(s.coverage_per_stage)} equal: {verdict}"
    )
    if s.coverage_per_stage:
        picks = _sampled(len(s.coverage_per_stage))
        lines.append("  stage        " + " ".join(f"{s.stage_numbers[i]:>6}" for i in picks))
        lines.append("  replay %     " + " ".join(f"{100 * s.coverage_per_stage[i]:>6.2f}" for i in picks))
        lines.append("  planner %    " + " ".join(f"{100 * s.planner_coverage_per_stage[i]:>6.2f}" for i in picks))
    planner_turns = s.planner_summary.get("turns_per_uav") if s.planner_summary else None
    turns_note = (
        ""
        if planner_turns is None
        else (
            "; planner: the same"
            if planner_turns == s.turns_per_uav
            else f"; planner: {' '.join(map(str, planner_turns))}"
        )
    )
    lines.append(f"turns per UAV  {' '.join(map(str, s.turns_per_uav))}{turns_note}")
    latency = f"; upload median {1000 * float(np.median(s.upload_latency_s)):.1f} ms" if s.upload_latency_s else ""
    lines.append(
        f"missions       {s.uploads} uploaded, {s.upload_retries} retries, {s.upload_failures} failed{latency}"
    )
    rejected = (s.planner_summary or {}).get("frames_rejected") or {}
    if rejected or (s.planner_summary or {}).get("signing"):
        refused = ", ".join(f"{n} {why}" for why, n in sorted(rejected.items())) or "none"
        on = " (signing on)" if (s.planner_summary or {}).get("signing") else " (signing off)"
        lines.append(f"frames refused {refused}{on}: not in the log, counted by serve")
    if s.gaps_s:
        gaps = np.asarray(s.gaps_s)
        lines.append(
            f"gaps           median {np.median(gaps):.2f} s, max {gaps.max():.2f} s (simulated), "
            f"{np.count_nonzero(gaps > 0)} of {len(gaps)} stage changes waited for their mission"
        )
    if s.vehicles_lost:
        lines.append(f"vehicles lost  {' '.join(map(str, s.vehicles_lost))}")
    lines.append("lost packets   (MAVLink sequence gaps of received frames, as mavloss counts them)")
    for _, st in sorted(s.streams.items()):
        lines.append(
            f"  {st.link:<10} {st.sysid:>3}/{st.compid:<3} {st.lost:>6} lost of {st.received + st.lost:>7} ({st.loss_pct:.2f} %)"
        )
    return "\n".join(lines)


def compare_text(a: ReplaySummary, b: ReplaySummary) -> str:
    n = max(len(a.coverage_per_stage), len(b.coverage_per_stage))
    lines = [
        f"A  {a.path}: {a.map_name}, {len(a.vehicles)} vehicles, {len(a.coverage_per_stage)} stages",
        f"B  {b.path}: {b.map_name}, {len(b.vehicles)} vehicles, {len(b.coverage_per_stage)} stages",
        f"{'stage':>6} {'A %':>8} {'B %':>8} {'B - A':>8}",
    ]

    def at(s: ReplaySummary, i: int) -> float | None:
        return s.coverage_per_stage[i] if i < len(s.coverage_per_stage) else None

    for i in _sampled(n):
        ca, cb = at(a, i), at(b, i)
        diff = f"{100 * (cb - ca):>+8.2f}" if ca is not None and cb is not None else f"{'-':>8}"
        lines.append(
            f"{i + 1:>6} {'-' if ca is None else f'{100 * ca:.2f}':>8} {'-' if cb is None else f'{100 * cb:.2f}':>8} {diff}"
        )
    lines.append(
        f"{'final':>6} {100 * a.coverage:>8.2f} {100 * b.coverage:>8.2f} {100 * (b.coverage - a.coverage):>+8.2f}"
    )
    lines.append(
        f"turns per UAV   A {' '.join(map(str, a.turns_per_uav))} (total {sum(a.turns_per_uav)}); "
        f"B {' '.join(map(str, b.turns_per_uav))} (total {sum(b.turns_per_uav)})"
    )
    lines.append(
        f"missions        A {a.uploads} uploaded, {a.upload_retries} retries; B {b.uploads} uploaded, {b.upload_retries} retries"
    )
    return "\n".join(lines)


# --- figures and exports --------------------------------------------------------------------------


def plot_summary(s: ReplaySummary, out: str | Path) -> Path:
    from planner.plot import plot_mission

    try:
        # plot_mission draws cell (c, r) at its centre c + 0.5; a fractional track is already there.
        return plot_mission(
            out,
            s.mission,
            s.covered,
            [t - 0.5 for t in s.tracks_cells()],
            s.coverage_per_stage,
            s.turns_per_uav,
            title=f"{s.map_name}: flown by the vehicles (replay of {Path(s.path).name})",
        )
    except OSError as error:
        raise PlannerError(f"cannot write {out}: {error.strerror or error}") from None


def plot_compare(a: ReplaySummary, b: ReplaySummary, out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for label, s in (("A", a), ("B", b)):
        axes[0].plot(s.stage_numbers, 100 * np.asarray(s.coverage_per_stage), label=f"{label}: {Path(s.path).name}")
    axes[0].set(xlabel="stage", ylabel="coverage (%)", ylim=(0, 100), title="coverage per stage")
    axes[0].grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    n = max(len(a.turns_per_uav), len(b.turns_per_uav))
    x = np.arange(n)
    for offset, label, s in ((-0.2, "A", a), (0.2, "B", b)):
        axes[1].bar(x[: len(s.turns_per_uav)] + offset, s.turns_per_uav, width=0.4, label=label)
    axes[1].set(xticks=x, xticklabels=[f"UAV{i + 1}" for i in x], ylabel="turns", title="turns per UAV")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=110)
    except OSError as error:
        raise PlannerError(f"cannot write {out}: {error.strerror or error}") from None
    finally:
        plt.close(fig)
    return Path(out)


def _in_window(s: ReplaySummary, ns: int) -> bool:
    return s.window_start_ns <= ns <= s.window_end_ns


def export_csv(s: ReplaySummary, out_dir: str | Path, cut: Cut = Cut()) -> dict[str, int]:
    """One CSV per MAVLink message type, like mavlogdump's: timestamp, sysid, compid, direction, fields."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise PlannerError(f"cannot make {out_dir}: {error.strerror}") from None
    files: dict[str, tuple[io.TextIOBase, Any, list[str]]] = {}
    rows: dict[str, int] = {}
    try:
        with iter_log(s.path) as log:
            for topic, _schema, ns, data in log:
                if not topic.startswith("/mavlink/") or not isinstance(data, dict) or not _in_window(s, ns):
                    continue
                _, _, sysid, compid, kind = topic.split("/", 4)
                entry = files.get(kind)
                if entry is None:
                    fields = [k for k in data if not k.startswith("_")]
                    f = open(out_dir / f"{kind}.csv", "w", newline="", encoding="utf-8")
                    writer = csv.writer(f)
                    writer.writerow(["timestamp", "sysid", "compid", "direction", *fields])
                    entry = files[kind] = (f, writer, fields)
                _, writer, fields = entry
                writer.writerow(
                    [
                        f"{ns / 1e9:.6f}",
                        sysid,
                        compid,
                        data.get("_direction", ""),
                        *(
                            json.dumps(data.get(k)) if isinstance(data.get(k), (list, dict)) else data.get(k)
                            for k in fields
                        ),
                    ]
                )
                rows[kind] = rows.get(kind, 0) + 1
    except OSError as error:
        raise PlannerError(f"cannot write csv in {out_dir}: {error.strerror}") from None
    finally:
        for f, _, _ in files.values():
            f.close()
    return rows


def export_geojson(s: ReplaySummary, out: str | Path) -> dict[str, Any]:
    """Flown tracks and planned paths as LineStrings ([lon, lat]), and the mission area, one FeatureCollection."""
    features: list[dict[str, Any]] = []
    if s.area_geojson:
        features.extend(json.loads(s.area_geojson).get("features", []))
    for _, v in sorted(s.vehicles.items()):
        latlon = np.frombuffer(v.track, dtype=float).reshape(-1, 2)
        if len(latlon) >= 2:
            features.append(
                {
                    "type": "Feature",
                    "properties": {"kind": "flown", "sysid": v.sysid},
                    "geometry": {"type": "LineString", "coordinates": latlon[:, ::-1].tolist()},
                }
            )
    for sysid, stage, cells in s.planned:
        if len(cells) >= 2:
            coords = [list(reversed(s.georef.cell_to_latlon(c, r))) for c, r in cells]
            features.append(
                {
                    "type": "Feature",
                    "properties": {"kind": "planned", "sysid": sysid, "stage": stage},
                    "geometry": {"type": "LineString", "coordinates": coords},
                }
            )
    collection = {"type": "FeatureCollection", "features": features}
    try:
        Path(out).write_text(json.dumps(collection) + "\n", encoding="utf-8")
    except OSError as error:
        raise PlannerError(f"cannot write {out}: {error.strerror}") from None
    return collection


def export_tlog(s: ReplaySummary, out: str | Path, cut: Cut = Cut()) -> int:
    """The recorded frames as a tlog; the whole log via write_tlog, or the frames of the cut."""
    if cut.whole:
        return write_tlog(s.path, out)
    written = 0
    try:
        with open(out, "wb") as f:
            for frame in raw_frames(s.path):
                if _in_window(s, frame.log_time_ns):
                    f.write((frame.log_time_ns // 1000).to_bytes(8, "big") + frame.raw)
                    written += 1
    except OSError as error:
        raise LogError(f"cannot write tlog {out}: {error.strerror}") from error
    return written


# --- the command ------------------------------------------------------------------------------------


def run_cli(args: argparse.Namespace) -> int:
    """`planner replay` (planner/cli.py parses; this does the work)."""
    logs: list[str] = args.logs
    if args.recover:
        if len(logs) != 2:
            raise PlannerError("--recover takes IN OUT: the damaged log and the MCAP file to write")
        if Path(logs[1]).exists() and Path(logs[0]).exists() and Path(logs[1]).samefile(logs[0]):
            raise PlannerError(f"--recover {logs[0]} {logs[1]}: OUT must be a new file, not the log being recovered")
        result = salvage(logs[0], logs[1])
        state = "was complete" if result.complete else f"was damaged ({result.damage})"
        print(
            f"{logs[0]} {state}: wrote {logs[1]} with {result.messages} messages, {result.channels} channels, "
            f"{result.metadata} metadata, {result.attachments} attachments"
        )
        return 0
    if len(logs) > 2:
        raise PlannerError(f"replay takes one log, or two to compare, not {len(logs)}")
    check_output_path(args.plot, option="--plot", suffix=".png")
    check_output_path(args.json, option="--json")
    check_output_path(args.geojson, option="--geojson")
    check_output_path(args.tlog, option="--tlog")
    if args.csv and Path(args.csv).exists() and not Path(args.csv).is_dir():
        raise PlannerError(f"--csv {args.csv}: exists and is not a folder")
    cut = Cut(args.at, args.from_s, args.to_s)
    exports = [flag for flag in ("csv", "geojson", "tlog") if getattr(args, flag)]
    if len(logs) == 2:
        if exports:
            raise PlannerError(f"--{exports[0]} exports one log; compare two logs without it")
        a, b = (replay(p, cut) for p in logs)
        for s in (a, b):
            if s.complete is False:
                print(f"{s.path}: DAMAGED ({s.damage}); recovered {s.messages_read} messages, comparing those")
        print(compare_text(a, b))
        if args.plot:
            plot_compare(a, b, args.plot)
        if args.json:
            write_json(args.json, {"a": a.to_json(), "b": b.to_json()})
        return 0
    s = replay(logs[0], cut, keep_tracks=bool(args.plot or args.json or args.geojson))
    print(summary_text(s))
    if args.plot:
        plot_summary(s, args.plot)
        print(f"plot           {args.plot}")
    if args.json:
        write_json(args.json, s.to_json())
        print(f"json           {args.json}")
    if args.csv:
        rows = export_csv(s, args.csv, cut)
        print(f"csv            {args.csv}: {len(rows)} tables, {sum(rows.values())} rows")
    if args.geojson:
        collection = export_geojson(s, args.geojson)
        print(f"geojson        {args.geojson}: {len(collection['features'])} features")
    if args.tlog:
        print(f"tlog           {args.tlog}: {export_tlog(s, args.tlog, cut)} frames")
    return 0


def bench(argv: Sequence[str] | None = None) -> int:
    """`python -m planner.replay LOG --times N`: seconds per summary, and the process's peak RSS."""
    parser = argparse.ArgumentParser(prog="python -m planner.replay", description=bench.__doc__)
    parser.add_argument("log")
    parser.add_argument("--times", type=int, default=3)
    args = parser.parse_args(argv)
    rss_before_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    seconds = []
    for _ in range(args.times):
        t0 = time.perf_counter()
        s = replay(args.log)
        seconds.append(time.perf_counter() - t0)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{args.log}: {s.messages_read} messages, {s.stage_numbers[-1] if s.stage_numbers else 0} stages, "
        f"{len(s.vehicles)} vehicles, coverage {100 * s.coverage:.2f} % (agrees with planner: {s.coverage_agrees})"
    )
    print(f"summary        {' '.join(f'{x:.2f}' for x in seconds)} s (best {min(seconds):.2f} s)")
    print(f"peak RSS       {peak_mb:.1f} MB (after imports, before the first summary: {rss_before_mb:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(bench())
