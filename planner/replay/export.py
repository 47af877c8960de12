"""`planner replay`'s exports: one log's MAVLink messages as CSV tables, its tracks and plans as
GeoJSON, its frames as a tlog, and --recover (a valid MCAP from a damaged one)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.text import plural
from mission_io.logs import iter_log, salvage, write_tlog
from planner.errors import PlannerError
from planner.replay.analysis import Cut, ReplaySummary

__all__ = ["export_csv", "export_geojson", "export_tlog", "recover"]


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
