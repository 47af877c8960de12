"""`planner replay`'s exports: one log's MAVLink messages as CSV tables, its tracks and plans as
GeoJSON, its frames as a tlog, the missions it sent as ground-station files (--export), and
--recover (a valid MCAP from a damaged one).

What --export calls sent (`sent_missions`): a mission transfer the planner sent (its
MISSION_COUNT, mission_type 0, and the MISSION_ITEM_INT frames it sent for every seq, the last
copy of each counting) that the vehicle accepted (its MISSION_ACK, MAV_MISSION_ACCEPTED), in the
log's window. A transfer the vehicle refused or never acknowledged, a superseded one and a fence
upload are not missions sent. `sent_routes` joins each vehicle's missions stage after stage: a
mission that begins with the last waypoints of the route so far (serve re-sends the cells still
ahead of the vehicle) adds only what follows them; the home item of an ArduPilot-style vehicle
(item 0, frame 0) gives the route's home (else the vehicle's HOME_POSITION, else its first fix), and the NAV_LOITER_UNLIM that ends each mission is
left out (the files hold the route; loading one, the vehicle flies it to its end)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.text import plural
from mission_io.logs import iter_log, salvage, write_tlog
from mission_io.missions import (
    FRAME_GLOBAL,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MISSION_TYPE_MISSION,
    MissionItem,
)
from planner.errors import PlannerError
from planner.replay.analysis import Cut, ReplaySummary

__all__ = ["export_csv", "export_geojson", "export_missions", "export_tlog", "recover", "sent_missions", "sent_routes"]

MAV_MISSION_ACCEPTED = 0
_ROUTE_COMMANDS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_TAKEOFF)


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
    """The recorded frames as a tlog: the whole log, or the frames of the cut's window."""
    if cut.whole:
        return write_tlog(s.path, out)
    return write_tlog(s.path, out, start_ns=s.window_start_ns, end_ns=s.window_end_ns)


def recover(damaged: str | Path, out: str | Path) -> str:
    """`planner replay --recover IN OUT`: a valid MCAP of what IN holds readable; one line saying what."""
    if Path(out).exists() and Path(damaged).exists() and Path(out).samefile(damaged):
        raise PlannerError(f"--recover {damaged} {out}: OUT must be a new file, not the log being recovered")
    result = salvage(damaged, out)
    state = "was complete" if result.complete else f"was damaged ({result.damage})"
    return (
        f"{damaged} {state}: wrote {out} with {plural(result.messages, 'message')}, "
        f"{plural(result.channels, 'channel')}, {result.metadata} metadata, {plural(result.attachments, 'attachment')}"
    )


def _item(kind: str, data: dict[str, Any]) -> MissionItem:
    x, y = data["x"], data["y"]
    if kind == "MISSION_ITEM":  # the legacy item: float degrees
        x, y = round(x * 1e7), round(y * 1e7)
    return MissionItem(
        int(data["seq"]), int(data["frame"]), int(data["command"]), int(data["current"]), int(data["autocontinue"]),
        float(data["param1"]), float(data["param2"]), float(data["param3"]), float(data["param4"]),
        int(x), int(y), float(data["z"]), int(data.get("mission_type", 0)),
    )  # fmt: skip


def sent_missions(s: ReplaySummary) -> tuple[dict[int, list[list[MissionItem]]], dict[int, tuple[float, float]]]:
    """sysid -> the missions sent to it and accepted, in order (see the module docstring); and
    sysid -> where the vehicle said its home is (its last HOME_POSITION in the window, else its first
    position with a fix: GLOBAL_POSITION_INT (0, 0) is none)."""
    open_transfers: dict[tuple[str, int], tuple[int, dict[int, MissionItem]]] = {}
    missions: dict[int, list[list[MissionItem]]] = {}
    reported: dict[int, tuple[float, float]] = {}
    first_fix: dict[int, tuple[float, float]] = {}
    with iter_log(s.path) as log:
        for topic, _schema, ns, data in log:
            if not topic.startswith("/mavlink/") or not isinstance(data, dict) or ns > s.window_end_ns:
                continue
            kind = topic.rsplit("/", 1)[-1]
            direction, link = data.get("_direction"), str(data.get("_link", ""))
            if kind in ("HOME_POSITION", "GLOBAL_POSITION_INT") and direction == "rx":
                sysid = int(topic.split("/")[2])
                lat, lon = (
                    (data["latitude"], data["longitude"]) if kind == "HOME_POSITION" else (data["lat"], data["lon"])
                )
                if (lat, lon) != (0, 0):
                    if kind == "HOME_POSITION":
                        reported[sysid] = (lat / 1e7, lon / 1e7)
                    else:
                        first_fix.setdefault(sysid, (lat / 1e7, lon / 1e7))
                continue
            if kind not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"):
                continue
            if int(data.get("mission_type", 0)) != MISSION_TYPE_MISSION:
                continue
            if direction == "tx" and kind == "MISSION_COUNT":
                open_transfers[(link, int(data["target_system"]))] = (int(data["count"]), {})
            elif direction == "tx" and kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                transfer = open_transfers.get((link, int(data["target_system"])))
                if transfer is not None and 0 <= int(data["seq"]) < transfer[0]:
                    transfer[1][int(data["seq"])] = _item(kind, data)
            elif direction == "rx" and kind == "MISSION_ACK":
                sysid = int(topic.split("/")[2])
                transfer = open_transfers.pop((link, sysid), None)
                if transfer is None or int(data.get("type", -1)) != MAV_MISSION_ACCEPTED:
                    continue
                count, items = transfer
                if count and len(items) == count and s.window_start_ns <= ns:
                    missions.setdefault(sysid, []).append([items[i] for i in range(count)])
    return missions, {**first_fix, **reported}


def _join(route: list[MissionItem], mission: list[MissionItem]) -> None:
    """Append `mission` to `route`, less the longest head of it that repeats the route's tail."""
    where = [(i.x, i.y) for i in mission]
    tail = [(i.x, i.y) for i in route[-len(mission) :]] if route else []
    overlap = next((k for k in range(min(len(tail), len(where)), 0, -1) if tail[-k:] == where[:k]), 0)
    route.extend(mission[overlap:])


def sent_routes(
    missions: dict[int, list[list[MissionItem]]],
) -> list[tuple[int, list[MissionItem], tuple[float, float] | None]]:
    """Per vehicle (sysid order): (sysid, the route's items, the home it was sent, if any)."""
    routes = []
    for sysid, sent in sorted(missions.items()):
        route: list[MissionItem] = []
        home = None
        for mission in sent:
            if mission and mission[0].seq == 0 and mission[0].frame == FRAME_GLOBAL:
                home = (mission[0].lat_deg, mission[0].lon_deg)
                mission = mission[1:]
            _join(route, [i for i in mission if i.command in _ROUTE_COMMANDS])
        if route:
            routes.append((sysid, route, home))
    return routes


def _log_map(s: ReplaySummary) -> tuple[dict[str, str], Any]:
    """The log's config metadata, and its YAML map file loaded again (None: a PNG, or a map that
    does not load alone)."""
    import tempfile

    from planner.core.maps import load_map
    from planner.serve.log import MASK_ATTACHMENT

    with iter_log(s.path) as log:
        config: dict[str, str] = {}
        mission_map = None
        for _ in log:  # metadata and attachments are read before the first message
            config = dict(log.metadata).get("config", {})
            attachment = next((a for a in log.attachments if a.name != MASK_ATTACHMENT), None)
            # Only a YAML map can carry an area and zones; a PNG is not decoded again for nothing.
            if attachment is not None and Path(attachment.name).suffix.lower() in (".yaml", ".yml"):
                with tempfile.TemporaryDirectory() as tmp:
                    map_file = Path(tmp) / Path(attachment.name).name
                    map_file.write_bytes(attachment.data)
                    try:
                        mission_map = load_map(map_file)
                    except (PlannerError, ValueError, OSError):
                        mission_map = None  # a map that needs its neighbours (a sidecar, zone files)
            break
    return config, mission_map


def export_missions(s: ReplaySummary, out_dir: str | Path) -> tuple[list[str], list[str]]:
    """`planner replay LOG --export DIR`: the missions the log says were sent, per vehicle, as
    uav{sysid}.plan and uav{sysid}.waypoints, and one mission.kml (planner/study/export.py's
    layouts). The area is the outline of the mask planned on (the map's `area_lonlat` when the log's
    map file loads alone and has one), the geofence the flyable area (the raster and the margin of
    the log's config), the zones the map's; home the one sent, else the one the vehicle reported
    (HOME_POSITION), else its first position with a fix. Returns (the names written, warnings)."""
    from planner.study.export import (
        VehicleRoute,
        Waypoint,
        breach_warnings,
        check_export_dir,
        export_files,
        export_geometry,
        export_names,
        write_export_dir,
    )

    if s.georef is None or s.mission is None:
        raise PlannerError(f"--export {out_dir}: {s.path} holds no georeferenced map")
    routes = []
    missions, reported_homes = sent_missions(s)
    for sysid, items, home in sent_routes(missions):
        home = home if home is not None else reported_homes.get(sysid)
        waypoints = tuple(
            Waypoint(i.lat_deg, i.lon_deg, i.z, i.command, i.param1 if i.command == MAV_CMD_NAV_TAKEOFF else 0.0)
            for i in items
        )
        lat, lon = home if home is not None else (waypoints[0].lat_deg, waypoints[0].lon_deg)
        routes.append(VehicleRoute(sysid, waypoints, lat, lon))
    if not routes:
        raise PlannerError(f"--export {out_dir}: {s.path} holds no mission a vehicle accepted")
    check_export_dir(out_dir, export_names(r.sysid for r in routes))
    config, mission_map = _log_map(s)
    try:
        margin = int(config["margin_cells"]) if config.get("margin_cells", "None") != "None" else None
        margin = int(config.get("horizon_steps", 0)) if margin is None else margin
    except ValueError:
        raise PlannerError(f"{s.path}: the log's config metadata: margin_cells is not a number") from None
    area, fence = export_geometry(s.mission, s.georef, margin, mission_map)
    try:
        cruise = float(config.get("airspeed_m_s", 0.0))
    except ValueError:
        cruise = 0.0
    files = export_files(routes, name=s.map_name or Path(s.path).stem, area=area, fence=fence, cruise_speed_m_s=cruise)
    write_export_dir(out_dir, files)
    return list(files), breach_warnings(routes, fence)
