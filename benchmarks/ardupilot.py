"""ArduPlane SITL against sim_vehicle: the same `planner serve` mission flown by the real autopilot
and by serve's own simulated vehicles (issue 22, item 7).

    python -m benchmarks.ardupilot                       # 20 stages at speed-up 10, about 3-4 min
    python -m benchmarks.ardupilot --speedups 10,20,30,40,50 --sweep-stages 8 --json out.json
    python -m benchmarks.ardupilot --no-comparison --speedups 30,40   # only the sweep

What it runs, each as a user would (a `planner serve` subprocess):

* ArduPlane: one ArduPlane SITL per UAV (``tests/ardupilot/sitl.py``), on the ground at the map's
  first start cells (maps/circle.yaml: (30,30) heading E, (70,30) S, (70,70) W), home altitude
  400 m, every instance sending to one UDP port; then ``planner serve --map M --uavs N --vehicle
  udpin:127.0.0.1:PORT --speedup X --stages S --takeoff --json J --log L``.
* sim_vehicle: ``planner serve --map M --uavs N --stages S --json J2 --log L2`` (serve's own
  simulated vehicles, born in the air at the same start cells, at serve's default speed-up).

What it measures, for both runs (from serve's --json and one pass over each MCAP log with
:func:`mission_io.logs.iter_log`):

* coverage per stage side by side, and the ratio ArduPlane / sim_vehicle at the end;
* track distance: the distance of every GLOBAL_POSITION_INT the vehicle reported from the polyline
  through the centres of the cells it was sent (the start cell and the H new cells of each
  /planner/plan whose upload succeeded, in order), in metres; median and 95th percentile. Only the
  positions between the vehicle's start of its first stage (the first item of its first mission
  reported reached: ArduPlane's NAV_TAKEOFF, done at the mission altitude; sim_vehicle, born in
  the air, the start cell) and its last waypoint reached: neither the ground roll and climb nor
  the final loiter count (a loiter while waiting for a late mission does). The nearest point on
  the vehicle's whole polyline is taken, so the figure is a lower bound where lanes lie closer
  than twice it (the grid's lanes are one 200 m cell apart at least);
* waypoint arrivals against the planner's Eq. 4 prediction: each MISSION_ITEM_REACHED is looked up
  in the mission on board at that moment (the items serve sent, committed by the vehicle's
  MISSION_ACK; so ArduPilot's numbering, item 0 = home and a NAV_TAKEOFF first in the first
  stage, and the renumbering of every upload are those the vehicle used). A leg is two successive
  reached waypoints one grid step apart; measured = the simulated time between them (the
  vehicle's own clock: each report lies between the time_boot_ms of the vehicle's messages just
  before and after it, placed by log time), predicted = the distance between the
  two waypoints / the vehicle's airspeed (serve's --json ``vehicles[i].airspeed_m_s``, the
  autopilot's AIRSPEED_CRUISE; sim_vehicle the config's ``airspeed_m_s``). The median and 95th
  percentile of measured / predicted, and their sums' ratio; the take-off legs (NAV_TAKEOFF
  reached -> first waypoint) apart;
* where a waypoint is reported reached: the distance from it of the vehicle's position at the
  report (its last GLOBAL_POSITION_INT moved on at its velocity), at waypoints where the path goes
  straight on and where it turns;
* uploads, retries, failures, gaps, wall time, and the speed-up each vehicle achieved
  (time_boot_ms over wall time); the machine's load average before and after (other jobs may
  share it), and the commit serve ran from with the files of planner/, mission_io/ and
  sim_vehicle/ that differed from it;
* with ``--speedups``: the ArduPlane run at each speed-up for ``--sweep-stages`` stages, and
  whether it holds: exit 0, every stage flown, no failed upload, coverage at least 0.85 of
  sim_vehicle's at the same stages; the highest speed-up that holds.

ArduPlane SITL is found as ``tests/ardupilot/sitl.py`` says (``ARDUPLANE_SITL``, PATH, or beside
the repository); without it the benchmark says why and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.georef import Georef, load_georef
from decsmu_base.headings import heading_to_compass_deg
from mission_io.logs import iter_log
from mission_io.missions import MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT
from planner.core.maps import load_map

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MAP = REPO / "maps" / "circle.yaml"
HOME_ALT_M = 400.0
COVERAGE_HOLDS = 0.85  # a sweep run holds when its coverage is at least this share of sim_vehicle's
GCS_SYSID = 255
MISSION = 0  # MAV_MISSION_TYPE_MISSION
MISSION_ACCEPTED = 0  # MAV_MISSION_ACCEPTED
#: what a sweep row keeps of each ArduPlane run
SWEEP_KEYS = ("returncode", "stages_flown", "upload_failures", "upload_retries", "coverage", "wall_s",
              "track_distance_m", "arrival_ratio", "log")  # fmt: skip


# ----------------------------------------------------------------------------- running serve


@dataclass
class Run:
    """One `planner serve` run: its command, exit code, wall time, --json and log."""

    kind: str  # "arduplane" or "sim_vehicle"
    command: list[str]
    returncode: int | None  # None: killed at the timeout
    wall_s: float
    result: dict[str, Any] | None  # serve's --json (None when it wrote none)
    log: Path
    stderr_tail: str = ""


def serve_command(map_path: Path, uavs: int, stages: int, json_out: Path, log: Path, extra: list[str]) -> list[str]:
    """`planner serve` as a user runs it (-q: no progress bar)."""
    return [
        sys.executable, "-m", "planner", "serve", "--map", str(map_path), "--uavs", str(uavs),
        "--stages", str(stages), *extra, "--json", str(json_out), "--log", str(log), "-q",
    ]  # fmt: skip


def run_serve(kind: str, command: list[str], json_out: Path, log: Path, timeout_s: float) -> Run:
    """Run one serve subprocess to its end (killed after ``timeout_s``), timed on the wall clock."""
    t0 = time.monotonic()
    try:
        proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
        returncode, stderr = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as e:  # subprocess.run has killed it
        stderr = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        returncode = None
    wall_s = time.monotonic() - t0
    result = json.loads(json_out.read_text()) if json_out.is_file() else None
    return Run(kind, command, returncode, wall_s, result, log, stderr[-2000:] if returncode != 0 else "")


def arduplane_homes(map_path: Path, uavs: int) -> list[tuple[float, float, float, float]]:
    """(lat, lon, alt, heading) of each ArduPlane: the centres of the start cells serve gives its own
    vehicles (the map's first starts; maps/circle.yaml: (30,30) E, (70,30) S, (70,70) W)."""
    mission_map = load_map(map_path)
    return [
        (*mission_map.georef.cell_to_latlon(s.col, s.row), HOME_ALT_M, heading_to_compass_deg(s.heading))
        for s in mission_map.default_starts(uavs)
    ]


def serve_timeout_s(stages: int, speedup: float) -> float:
    """A generous wall-clock limit: 5x the simulated flight (7 cells of 200 m a stage at 22 m/s, and
    the take-off) at the speed-up, plus 5 minutes."""
    return 300.0 + 5.0 * (stages * 7 * 200.0 / 22.0 + 60.0) / speedup


def fly_arduplanes(map_path: Path, uavs: int, stages: int, speedup: float, workdir: Path) -> Run:
    """Start the ArduPlanes on the ground, fly them with `serve --takeoff`, stop them."""
    from tests.ardupilot.sitl import free_udp_port, start_arduplanes

    tag = f"arduplane-x{speedup:g}-{stages}st"
    json_out, log = workdir / f"{tag}.json", workdir / f"{tag}.mcap"
    sock = free_udp_port()
    port = sock.getsockname()[1]
    sock.close()  # serve listens there, the autopilots send there
    extra = ["--vehicle", f"udpin:127.0.0.1:{port}", "--speedup", f"{speedup:g}", "--takeoff"]
    command = serve_command(map_path, uavs, stages, json_out, log, extra)
    with start_arduplanes(arduplane_homes(map_path, uavs), gcs_port=port, speedup=speedup):
        return run_serve("arduplane", command, json_out, log, serve_timeout_s(stages, speedup))


def fly_sim_vehicles(map_path: Path, uavs: int, stages: int, workdir: Path) -> Run:
    """The same mission with serve's own sim_vehicles (its default speed-up)."""
    json_out, log = workdir / f"sim_vehicle-{stages}st.json", workdir / f"sim_vehicle-{stages}st.mcap"
    command = serve_command(map_path, uavs, stages, json_out, log, [])
    return run_serve("sim_vehicle", command, json_out, log, serve_timeout_s(stages, 10.0))


# ----------------------------------------------------------------------------- reading a log


@dataclass
class Item:
    """A mission item as the vehicle holds it: command and position (metres east, south of the map's corner)."""

    command: int
    xy: tuple[float, float]


@dataclass
class Reached:
    """A MISSION_ITEM_REACHED: when (log ns, and the vehicle's clock just before and after it) and
    which item. The report carries no time of its own; the vehicle sent it after its last
    time-stamped message and before its next one (loopback UDP keeps the order)."""

    ns: int
    anchor: tuple[int, int]  # (log ns, time_boot_ms) of the vehicle's last time-stamped message
    item: Item | None  # None: the seq is not in the mission on board
    next_item: Item | None  # the item after it on board
    fix: tuple[int, float, float, float, float] | None  # its last position: time_boot_ms, x, y, v_east, v_south
    after: tuple[int, int] | None = None  # (log ns, time_boot_ms) of its next time-stamped message


@dataclass
class Flight:
    """What one vehicle (sysid) did, from the log."""

    sysid: int
    positions: list[tuple[int, float, float]] = field(default_factory=list)  # (ns, east_m, south_m)
    clock: list[tuple[int, int]] = field(default_factory=list)  # (ns, time_boot_ms), first and last
    reached: list[Reached] = field(default_factory=list)
    first_mission_ns: int | None = None  # its first mission accepted
    plans: dict[int, list[list[int]]] = field(default_factory=dict)  # stage -> its last plan's cells
    flown: list[list[list[int]]] = field(default_factory=list)  # the plans whose upload succeeded, in order

    @property
    def achieved_speedup(self) -> float | None:
        """Simulated seconds per wall second over the whole log (time_boot_ms against log time)."""
        if len(self.clock) < 2 or self.clock[-1][0] == self.clock[0][0]:
            return None
        (ns0, ms0), (ns1, ms1) = self.clock[0], self.clock[-1]
        return (ms1 - ms0) / 1e3 / ((ns1 - ns0) / 1e9)

    def sim_time_s(self, r: Reached) -> float:
        """The vehicle's clock at a report: between the time_boot_ms of the messages before and after
        it, placed by log time (serve may read a burst of frames at once: log times are not the
        vehicle's); after the last one, its last time_boot_ms plus the wall time since, at its pace."""
        (a_ns, a_ms), after = r.anchor, r.after
        if after is None:
            return a_ms / 1e3 + (r.ns - a_ns) / 1e9 * (self.achieved_speedup or 1.0)
        b_ns, b_ms = after
        share = min(1.0, max(0.0, (r.ns - a_ns) / (b_ns - a_ns))) if b_ns > a_ns else 0.5
        return (a_ms + share * (b_ms - a_ms)) / 1e3

    def reach_xy(self, r: Reached) -> tuple[float, float] | None:
        """Where the vehicle was at a report: its last position moved on at its velocity."""
        if r.fix is None:
            return None
        boot_ms, x, y, v_east, v_south = r.fix
        dt = self.sim_time_s(r) - boot_ms / 1e3
        return x + v_east * dt, y + v_south * dt

    def start_ns(self) -> int | None:
        """Its first stage starts: the first item of its first mission reported reached (ArduPlane:
        the NAV_TAKEOFF, at the stage's start cell's altitude; sim_vehicle: the start cell)."""
        return next((r.ns for r in self.reached if r.item is not None and r.ns >= (self.first_mission_ns or 0)), None)

    def end_ns(self) -> int | None:
        """Its last waypoint reached (then it loiters)."""
        waypoints = [r.ns for r in self.reached if r.item is not None and r.item.command == MAV_CMD_NAV_WAYPOINT]
        return waypoints[-1] if waypoints else None


class _MissionBook:
    """The missions serve sent one vehicle, and which one it holds: an upload (MISSION_COUNT, then
    the items, last copy of each seq kept) is on board once the vehicle's MISSION_ACK accepts it."""

    def __init__(self) -> None:
        self.sending: dict[int, Item] | None = None
        self.count = 0
        self.on_board: dict[int, Item] = {}

    def count_sent(self, count: int) -> None:
        self.sending, self.count = {}, count

    def item_sent(self, seq: int, item: Item) -> None:
        if self.sending is not None:
            self.sending[seq] = item

    def acked(self, accepted: bool) -> bool:
        """The vehicle's MISSION_ACK; True when it put a new mission on board."""
        done = accepted and self.sending is not None and len(self.sending) == self.count
        if done:
            self.on_board = self.sending
        self.sending = None  # accepted or refused, that transfer is over
        return done


def read_log(path: Path, georef: Georef) -> tuple[dict[int, Flight], int]:
    """One pass over a serve log: each vehicle's :class:`Flight`, and the planner's horizon H."""
    flights: dict[int, Flight] = {}
    books: dict[int, _MissionBook] = {}
    last_clock: dict[int, tuple[int, int]] = {}
    fixes: dict[int, tuple[int, float, float, float, float]] = {}
    waiting: dict[int, list[Reached]] = {}  # reports waiting for the vehicle's next time stamp
    horizon = 7
    log = iter_log(path)
    with log:
        for topic, _schema, ns, data in log:
            if not isinstance(data, dict):
                continue
            if not flights:  # the metadata comes before the first message
                horizon = int(dict(log.metadata).get("config", {}).get("horizon_steps", horizon))
            if topic.startswith("/planner/"):
                _planner_event(topic, data, flights)
                continue
            if not topic.startswith("/mavlink/"):
                continue
            _, _, src, comp, kind = topic.split("/", 4)
            src = int(src)
            if src == GCS_SYSID:
                _sent(kind, data, books, georef)
                continue
            if int(comp) != 1 or data.get("_direction") != "rx":
                continue
            flight = flights.setdefault(src, Flight(src))
            book = books.setdefault(src, _MissionBook())
            if "time_boot_ms" in data:
                last_clock[src] = (ns, int(data["time_boot_ms"]))
                for r in waiting.pop(src, []):
                    r.after = last_clock[src]
                if not flight.clock:
                    flight.clock.append(last_clock[src])
            if kind == "GLOBAL_POSITION_INT" and (data["lat"] or data["lon"]):
                xy = georef.latlon_to_xy_m(data["lat"] / 1e7, data["lon"] / 1e7)
                flight.positions.append((ns, *xy))
                fixes[src] = (int(data["time_boot_ms"]), *xy, data["vy"] / 100.0, -data["vx"] / 100.0)
            elif kind == "MISSION_ACK" and data.get("mission_type", MISSION) == MISSION:
                if book.acked(data["type"] == MISSION_ACCEPTED) and flight.first_mission_ns is None:
                    flight.first_mission_ns = ns
            elif kind == "MISSION_ITEM_REACHED" and src in last_clock:
                seq = int(data["seq"])
                item, next_item = book.on_board.get(seq), book.on_board.get(seq + 1)
                flight.reached.append(Reached(ns, last_clock[src], item, next_item, fixes.get(src)))
                waiting.setdefault(src, []).append(flight.reached[-1])
    for sysid, flight in flights.items():
        if sysid in last_clock:
            flight.clock.append(last_clock[sysid])
    for flight in flights.values():  # a plan's cells: the cells before its start cell, its start, H new
        flight.flown = [cells[-(horizon + 1) :] for cells in flight.flown]
    return flights, horizon


def _sent(kind: str, data: dict[str, Any], books: dict[int, _MissionBook], georef: Georef) -> None:
    """A frame serve sent: the mission uploads' counts and items."""
    if kind not in ("MISSION_COUNT", "MISSION_ITEM_INT") or data.get("mission_type", MISSION) != MISSION:
        return
    book = books.setdefault(int(data["target_system"]), _MissionBook())
    if kind == "MISSION_COUNT":
        book.count_sent(int(data["count"]))
    elif kind == "MISSION_ITEM_INT":
        xy = georef.latlon_to_xy_m(data["x"] / 1e7, data["y"] / 1e7)
        book.item_sent(int(data["seq"]), Item(int(data["command"]), xy))


def _planner_event(topic: str, data: dict[str, Any], flights: dict[int, Flight]) -> None:
    """/planner/plan (the cells) and /planner/upload (which plans were flown)."""
    if topic not in ("/planner/plan", "/planner/upload"):
        return
    flight = flights.setdefault(int(data["sysid"]), Flight(int(data["sysid"])))
    if topic == "/planner/plan":
        flight.plans[int(data["stage"])] = data["cells"]
    elif data.get("ok") and int(data["stage"]) in flight.plans:
        flight.flown.append(flight.plans.pop(int(data["stage"])))


# ----------------------------------------------------------------------------- the measures


def planned_polyline(flight: Flight, georef: Georef) -> np.ndarray:
    """(k, 2) metres (east, south): the centres of the cells the vehicle was sent, in order."""
    cells: list[tuple[int, int]] = []
    for plan in flight.flown:
        for cell in plan:
            if not cells or tuple(cell) != cells[-1]:
                cells.append(tuple(cell))
    size = georef.cell_size_m
    return np.array([((c + 0.5) * size, (r + 0.5) * size) for c, r in cells], dtype=float).reshape(-1, 2)


def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """The distance of each point (n, 2) to the nearest point of the polyline (k, 2), k >= 1."""
    if len(poly) == 1:
        return np.hypot(*(points - poly[0]).T)
    a, b = poly[:-1], poly[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / length2[None], 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.hypot(*(points[:, None, :] - nearest).transpose(2, 0, 1)).min(axis=1)


def track_distances_m(flight: Flight, georef: Georef) -> np.ndarray:
    """Distances (m) of the positions from its first stage's start to its last waypoint from the plan."""
    start, end = flight.start_ns(), flight.end_ns()
    poly = planned_polyline(flight, georef)
    if start is None or end is None or not len(poly):
        return np.empty(0)
    points = np.array([(x, y) for ns, x, y in flight.positions if start <= ns <= end], dtype=float).reshape(-1, 2)
    return distance_to_polyline(points, poly) if len(points) else np.empty(0)


@dataclass
class Leg:
    """From one reached waypoint to the next: simulated seconds measured and predicted."""

    sysid: int
    kind: str  # "waypoint" (two grid waypoints) or "takeoff" (NAV_TAKEOFF reached -> first waypoint)
    distance_m: float
    measured_s: float
    predicted_s: float

    @property
    def ratio(self) -> float:
        return self.measured_s / self.predicted_s


def arrival_legs(flight: Flight, airspeed_m_s: float, cell_size_m: float) -> tuple[list[Leg], int]:
    """The legs between successive reports one grid step apart (takeoff legs too), and how many
    successive pairs were left out (the same waypoint twice, a skipped one, an item not on board)."""
    legs, skipped = [], 0
    for prev, cur in zip(flight.reached, flight.reached[1:]):
        if prev.item is None or cur.item is None or cur.item.command != MAV_CMD_NAV_WAYPOINT:
            skipped += 1
            continue
        distance = math.dist(prev.item.xy, cur.item.xy)
        if not 0.5 * cell_size_m <= distance <= 1.5 * cell_size_m:  # one step: 1 or sqrt(2) cells
            skipped += 1
            continue
        kind = "takeoff" if prev.item.command == MAV_CMD_NAV_TAKEOFF else "waypoint"
        measured = flight.sim_time_s(cur) - flight.sim_time_s(prev)
        legs.append(Leg(flight.sysid, kind, distance, measured, distance / airspeed_m_s))
    return legs, skipped


def _bearing(a: tuple[float, float], b: tuple[float, float]) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def reach_distances_m(flight: Flight) -> dict[str, list[float]]:
    """How far from each waypoint the vehicle was when it reported it reached, split by what the
    path does there: "straight" on, a "turn" (the next leg's direction differs by more than 10
    degrees); the last waypoint of a mission (a loiter next) and the first report are left out."""
    out: dict[str, list[float]] = {"straight": [], "turn": []}
    for prev, cur in zip(flight.reached, flight.reached[1:]):
        items = (prev.item, cur.item, cur.next_item)
        xy = flight.reach_xy(cur)
        if None in items or xy is None or cur.item.command != MAV_CMD_NAV_WAYPOINT:
            continue
        legs = [math.dist(a.xy, b.xy) for a, b in zip(items, items[1:])]
        if cur.next_item.command != MAV_CMD_NAV_WAYPOINT or min(legs) < 1.0:
            continue
        change = _bearing(cur.item.xy, cur.next_item.xy) - _bearing(prev.item.xy, cur.item.xy)
        change = abs((change + math.pi) % (2 * math.pi) - math.pi)
        out["turn" if change > math.radians(10) else "straight"].append(math.dist(xy, cur.item.xy))
    return out


def spread(values: Any) -> dict[str, float | int | None]:
    """Median, 95th percentile and count of a sample (None when empty)."""
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": int(v.size)}


def airspeeds(result: dict[str, Any]) -> dict[int, float]:
    """Each sysid's airspeed as serve used it; the config's for serve's own vehicles (no entry)."""
    return {int(v["sysid"]): float(v["airspeed_m_s"]) for v in result.get("vehicles", [])}


def analyse(run: Run, georef: Georef) -> dict[str, Any]:
    """Every figure of one run (see the module docstring)."""
    result = run.result or {}
    out: dict[str, Any] = {
        "kind": run.kind,
        "command": " ".join(run.command),
        "returncode": run.returncode,
        "wall_s": run.wall_s,
        "log": str(run.log),
        "stages_flown": len(result.get("coverage_per_stage", [])),
        "coverage": result.get("coverage"),
        "coverage_per_stage": result.get("coverage_per_stage", []),
        **{k: result.get(k) for k in ("uploads", "upload_retries", "upload_failures", "gap_median_s", "gap_max_s")},
        "stderr_tail": run.stderr_tail,
    }
    if not run.log.is_file():
        return out
    flights, _ = read_log(run.log, georef)
    speeds = airspeeds(result)
    default_airspeed = float(result.get("config", {}).get("airspeed_m_s", 25.0))
    distances, legs, skipped, per_vehicle = [], [], 0, []
    reach: dict[str, list[float]] = {"straight": [], "turn": []}
    for sysid, flight in sorted(flights.items()):
        if not flight.positions:
            continue
        d = track_distances_m(flight, georef)
        airspeed = speeds.get(sysid, default_airspeed)
        vehicle_legs, vehicle_skipped = arrival_legs(flight, airspeed, georef.cell_size_m)
        distances.append(d)
        for where, values in reach_distances_m(flight).items():
            reach[where] += values
        legs += vehicle_legs
        skipped += vehicle_skipped
        per_vehicle.append(
            {
                "sysid": sysid,
                "airspeed_m_s": airspeed,
                "achieved_speedup": flight.achieved_speedup,
                "track_distance_m": spread(d),
                "track_distance_max_m": float(d.max()) if d.size else None,
                "waypoints_reached": len(flight.reached),
            }
        )
    waypoint_legs = [leg for leg in legs if leg.kind == "waypoint"]
    out.update(
        {
            "vehicles": per_vehicle,
            "track_distance_m": spread(np.concatenate(distances) if distances else []),
            "track_distance_max_m": max((v["track_distance_max_m"] or 0.0 for v in per_vehicle), default=None),
            "arrival_ratio": spread([leg.ratio for leg in waypoint_legs]),
            "arrival_ratio_of_sums": (
                sum(leg.measured_s for leg in waypoint_legs) / sum(leg.predicted_s for leg in waypoint_legs)
                if waypoint_legs
                else None
            ),
            "takeoff_legs": [
                {"sysid": leg.sysid, "measured_s": leg.measured_s, "predicted_s": leg.predicted_s, "ratio": leg.ratio}
                for leg in legs
                if leg.kind == "takeoff"
            ],
            "legs_left_out": skipped,
            "reach_distance_m": {where: spread(values) for where, values in reach.items()},
        }
    )
    return out


def coverage_ratio(ap: dict[str, Any], sim: dict[str, Any]) -> float | None:
    """ArduPlane's final coverage over sim_vehicle's (None when either has none)."""
    return ap["coverage"] / sim["coverage"] if ap.get("coverage") and sim.get("coverage") else None


def holds(ap: dict[str, Any], sim: dict[str, Any], stages: int) -> tuple[bool, str]:
    """A sweep run holds: exit 0, every stage, no failed upload, coverage >= 0.85 of sim_vehicle's."""
    if ap["returncode"] != 0:
        return False, "timed out" if ap["returncode"] is None else f"exit {ap['returncode']}"
    if ap["stages_flown"] != stages:
        return False, f"{ap['stages_flown']} of {stages} stages"
    if ap["upload_failures"]:
        return False, f"{ap['upload_failures']} failed uploads"
    if not sim.get("coverage") or ap["coverage"] < COVERAGE_HOLDS * sim["coverage"]:
        return False, f"coverage {ap['coverage']:.4f} < {COVERAGE_HOLDS} x {sim.get('coverage')}"
    return True, "holds"


# ----------------------------------------------------------------------------- the report


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f} %"


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def print_comparison(ap: dict[str, Any], sim: dict[str, Any]) -> None:
    """Coverage per stage side by side, then each figure of both runs."""
    print("stage  ArduPlane  sim_vehicle")
    a, s = ap["coverage_per_stage"], sim["coverage_per_stage"]
    for i in range(max(len(a), len(s))):
        print(f"{i + 1:5d}  {_pct(a[i] if i < len(a) else None):>9}  {_pct(s[i] if i < len(s) else None):>11}")
    ratio = coverage_ratio(ap, sim)
    print(f"coverage ratio ArduPlane / sim_vehicle at the end: {_fmt(ratio, 3)}")
    for run in (ap, sim):
        t, r = run.get("track_distance_m", {}), run.get("arrival_ratio", {})
        speeds = ", ".join(_fmt(v["achieved_speedup"]) for v in run.get("vehicles", []))
        print(f"\n{run['kind']}: exit {run['returncode']}, {run['stages_flown']} stages, wall {run['wall_s']:.1f} s")
        print(
            f"  uploads {run['uploads']}, retries {run['upload_retries']}, failed {run['upload_failures']}; "
            f"gaps median {_fmt(run['gap_median_s'], 2)} s, max {_fmt(run['gap_max_s'], 2)} s (simulated)"
        )
        print(f"  achieved speed-up per vehicle: {speeds}")
        print(
            f"  track from the planned grid path: median {_fmt(t.get('median'))} m, "
            f"95th percentile {_fmt(t.get('p95'))} m ({t.get('n', 0)} positions)"
        )
        print(
            f"  waypoint arrival, measured / Eq. 4 predicted: median {_fmt(r.get('median'), 3)}, "
            f"95th percentile {_fmt(r.get('p95'), 3)}, sums {_fmt(run.get('arrival_ratio_of_sums'), 3)} "
            f"({r.get('n', 0)} legs, {run.get('legs_left_out', 0)} pairs left out)"
        )
        for where, d in run.get("reach_distance_m", {}).items():
            print(
                f"  reported reached at a {where} waypoint: median {_fmt(d['median'])} m, "
                f"95th percentile {_fmt(d['p95'])} m from it ({d['n']} waypoints)"
            )
        for leg in run.get("takeoff_legs", []):
            print(
                f"  take-off leg sysid {leg['sysid']}: {leg['measured_s']:.1f} s against "
                f"{leg['predicted_s']:.1f} s predicted ({leg['ratio']:.2f})"
            )
        if run["stderr_tail"]:
            print("  stderr: " + run["stderr_tail"].strip().splitlines()[-1])


def print_sweep(rows: list[dict[str, Any]], best: float | None) -> None:
    print("\nspeed-up sweep (ArduPlane against sim_vehicle at the same stages)")
    print("speed-up  achieved  exit  stages  failed  coverage  / sim  wall s  verdict")
    for row in rows:
        print(
            f"{row['speedup']:8g}  {row['achieved_speedup']:>8}  {row['returncode']!s:>4}  {row['stages_flown']:6d}  "
            f"{row['upload_failures']!s:>6}  {_pct(row['coverage']):>8}  {_fmt(row['coverage_ratio'], 2):>5}  "
            f"{row['wall_s']:6.1f}  {row['verdict']}"
        )
    print(f"highest speed-up that holds: {best if best is not None else 'none'}")


# ----------------------------------------------------------------------------- the command


def sweep(map_path: Path, uavs: int, stages: int, speedups: list[float], workdir: Path, georef: Georef) -> dict:
    """The ArduPlane run at each speed-up, against one sim_vehicle run of the same stages."""
    sim = analyse(fly_sim_vehicles(map_path, uavs, stages, workdir), georef)
    rows = []
    for speedup in speedups:
        ap = analyse(fly_arduplanes(map_path, uavs, stages, speedup, workdir), georef)
        ok, verdict = holds(ap, sim, stages)
        achieved = [v["achieved_speedup"] for v in ap.get("vehicles", []) if v["achieved_speedup"]]
        rows.append(
            {
                "speedup": speedup,
                "achieved_speedup": f"{min(achieved):.1f}-{max(achieved):.1f}" if achieved else "-",
                "holds": ok,
                "verdict": verdict,
                "coverage_ratio": coverage_ratio(ap, sim),
                **{k: ap[k] for k in SWEEP_KEYS},
            }
        )
        print(f"  speed-up {speedup:g}: {verdict}, wall {ap['wall_s']:.1f} s", file=sys.stderr)
    best = max((r["speedup"] for r in rows if r["holds"]), default=None)
    return {"stages": stages, "sim_vehicle": sim, "runs": rows, "highest_speedup_that_holds": best}


def code_state() -> dict[str, Any]:
    """The commit serve ran from, and the files of the working tree it ran with that differ from it."""

    def git(*args: str) -> str:
        proc = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True)
        return proc.stdout.strip() if proc.returncode == 0 else ""

    modified = git("status", "--porcelain", "--", "planner", "mission_io", "sim_vehicle").splitlines()
    return {"commit": git("rev-parse", "--short", "HEAD"), "modified": [line[3:] for line in modified]}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.ardupilot",
        description="planner serve flying ArduPlane SITL (--takeoff) against serve's own sim_vehicles: "
        "coverage, track distance from the grid path, waypoint arrivals against Eq. 4, uploads, "
        "wall time, and a speed-up sweep (issue 22 item 7).",
    )
    p.add_argument("--map", type=Path, default=DEFAULT_MAP, help="map (default maps/circle.yaml)")
    p.add_argument("--stages", type=int, default=20, help="stages of the comparison (default 20)")
    p.add_argument("--speedup", type=float, default=10.0, help="ArduPlane speed-up of the comparison (default 10)")
    p.add_argument("--uavs", type=int, default=3, help="vehicles (default 3)")
    p.add_argument(
        "--speedups",
        help="comma-separated speed-ups for the sweep, e.g. 10,20,30,40,50 (default: no sweep)",
    )
    p.add_argument("--sweep-stages", type=int, default=8, help="stages of each sweep run (default 8)")
    p.add_argument("--no-comparison", action="store_true", help="only the sweep")
    p.add_argument("--workdir", type=Path, help="where the logs and serve's --json go (default: a new temp dir)")
    p.add_argument("--json", type=Path, help="write every figure to this JSON file (default: none)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from tests.ardupilot.sitl import missing_reason

    reason = missing_reason()
    if reason:
        print(f"benchmarks.ardupilot: {reason}", file=sys.stderr)
        return 2
    args.map = args.map.resolve()  # serve runs in the repository
    georef = load_georef(args.map)
    workdir = (args.workdir or Path(tempfile.mkdtemp(prefix="bench-ardupilot-"))).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "map": str(args.map),
        "uavs": args.uavs,
        "workdir": str(workdir),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "cpus": os.cpu_count(),
        "load_average_start": os.getloadavg(),
        "code": code_state(),
    }
    if not args.no_comparison:
        ap = analyse(fly_arduplanes(args.map, args.uavs, args.stages, args.speedup, workdir), georef)
        sim = analyse(fly_sim_vehicles(args.map, args.uavs, args.stages, workdir), georef)
        report["comparison"] = {
            "stages": args.stages,
            "speedup": args.speedup,
            "arduplane": ap,
            "sim_vehicle": sim,
            "coverage_ratio": coverage_ratio(ap, sim),
        }
        print_comparison(ap, sim)
    if args.speedups:
        speedups = [float(s) for s in args.speedups.replace(" ", "").split(",") if s]
        report["sweep"] = sweep(args.map, args.uavs, args.sweep_stages, speedups, workdir, georef)
        print_sweep(report["sweep"]["runs"], report["sweep"]["highest_speedup_that_holds"])
    report["load_average_end"] = os.getloadavg()
    print(
        f"\n{os.cpu_count()} CPUs, load average {report['load_average_start'][0]:.2f} at the start, "
        f"{report['load_average_end'][0]:.2f} at the end (other jobs may share the machine)"
    )
    print(f"logs and serve's --json in {workdir}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
