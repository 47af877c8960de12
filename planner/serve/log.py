"""What `planner serve` writes into its MCAP log: the frames of its links (`FrameRecorder`), the
header, the map, the mission area, the searched area; and the resume reader that rebuilds a crashed
run's state from its log."""

from __future__ import annotations

import base64
import io
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission_io.link import Link, SequenceCounter, mavlink2
from mission_io.recorder import Recorder, mavlink_topic
from mission_io.signing import Signing
from planner.config import PlannerConfig
from planner.core.maps import MissionMap
from planner.errors import PlannerError
from planner.serve.scheduler import Scheduler

__all__ = [
    "COUNTERS",
    "FrameRecorder",
    "MASK_ATTACHMENT",
    "SEARCHED_TOPIC",
    "STATUS_TOPIC",
    "VEHICLES_TOPIC",
    "ResumeState",
    "area_geojson",
    "mask_geojson",
    "pack_mask",
    "read_resume_state",
    "searched_geojson",
    "unpack_mask",
    "write_header",
]

# The counters serve's --json, the log's /planner/summary and replay's --json share, by name and
# meaning (each is an attribute of ServeResult and of ReplaySummary).
COUNTERS = (
    "uploads",
    "upload_retries",
    "upload_failures",
    "uploads_verified",
    "missions_mismatched",
    "verifies_skipped",
    "uploads_superseded",
    "vehicles_lost",
    "vehicles_lost_sysids",
    "vehicles_rejoined",
    "positions_refused",
    "progress_refused",
)

MASK_ATTACHMENT = "mission_mask.png"
SEARCHED_TOPIC = "/map/searched"  # foxglove.GeoJSON, once per stage: the searched part of the mission area
STATUS_TOPIC = "/planner/status"  # decsmu.Status, once per stage: vehicles alive, uploads, retries
# decsmu.Event, once when planning starts: the vehicles planned for, by sysid and the name their
# frames are recorded under (`_link`), with the positions heard before planning that serve applies
# then (`early`). Every position received from one of them after it is applied to the maps.
VEHICLES_TOPIC = "/planner/vehicles"


@dataclass(eq=False)
class FrameRecorder:
    """Opens serve's links and records every frame they carry, counted by topic in `frames`.

    Received frames are recorded as they are handled, sent ones as they go out, so the log's
    order is the order the planner saw and did things. One ground station: every link numbers its
    frames from one sequence, so a tlog of the whole run reads as one GCS stream to mavloss."""

    recorder: Recorder
    frames: Counter
    cfg: PlannerConfig
    signing: Signing | None
    warn: Callable[[str], None]
    closing: bool = False  # set when serve shuts down: see `record`
    _sequence: SequenceCounter = field(default_factory=SequenceCounter, init=False)
    _links_opened: int = field(default=0, init=False)

    def open_link(self, url: str, name: str) -> Link:
        """A link to `url`, its frames recorded as `name`, with the config's loss injection."""
        self._links_opened += 1
        return Link(
            url,
            on_send=lambda msg, raw: self.record(msg, "tx", name, raw),
            sequence=self._sequence,
            loss_rate=self.cfg.link_loss_rate,
            loss_seed=self.cfg.seed * 1000 + self._links_opened - 1,
            signing=self.signing,
            link_id=(self._links_opened - 1) % 256,
            on_warning=lambda text: self.warn(f"warning: {text}"),
        )

    def record(self, msg: mavlink2.MAVLink_message, direction: str, link: str, raw: bytes) -> None:
        self.frames[mavlink_topic(msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())] += 1
        if self.closing and self.recorder.stopped:
            # --log-errors stop: the mission is ending because the log failed; the cancels sent now
            # must still go out (the recorder would raise before the Link sends), unrecorded
            return
        self.recorder.record_mavlink(msg, direction=direction, link=link, log_time_ns=time.time_ns(), raw=raw)


def mask_geojson(mask: np.ndarray, georef: Any, name: str) -> dict[str, Any]:
    """The outline of a boolean cell mask (rows, cols) as a GeoJSON FeatureCollection (lon/lat),
    for Foxglove's Map: one Feature, a (Multi)Polygon, with properties ``name`` and ``cells``.

    The cells are merged row run by row run first (a few hundred boxes, not thousands): about
    4 ms for a 100 x 100 map, so serve can afford one per stage."""
    import shapely

    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    steps = np.diff(padded, axis=1)
    rows, starts = np.nonzero(steps == 1)
    _, ends = np.nonzero(steps == -1)  # row-major order: the n-th end closes the n-th start
    cells = shapely.union_all(shapely.box(starts, rows, ends, rows + 1))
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
                "properties": {"name": name, "cells": int(np.count_nonzero(mask))},
                "geometry": shapely.geometry.mapping(area),
            }
        ],
    }


def area_geojson(mission_map: MissionMap) -> dict[str, Any]:
    """The mission area's outline as a GeoJSON FeatureCollection (lon/lat), for Foxglove's Map."""
    return mask_geojson(mission_map.mission, mission_map.georef, f"{mission_map.name} mission area")


def searched_geojson(covered: np.ndarray, mission: np.ndarray, georef: Any) -> dict[str, Any]:
    """The searched part of the mission area (``covered & mission``) as GeoJSON, for `SEARCHED_TOPIC`."""
    return mask_geojson(np.asarray(covered, dtype=bool) & mission, georef, "searched")


def pack_mask(mask: np.ndarray) -> dict[str, Any]:
    """A boolean (rows, cols) mask as JSON: its shape and its bits, packed, in base64."""
    mask = np.asarray(mask, dtype=bool)
    return {"shape": list(mask.shape), "bits_base64": base64.b64encode(np.packbits(mask).tobytes()).decode("ascii")}


def unpack_mask(packed: dict[str, Any]) -> np.ndarray:
    rows, cols = (int(n) for n in packed["shape"])
    bits = np.frombuffer(base64.b64decode(packed["bits_base64"]), dtype=np.uint8)
    return np.unpackbits(bits, count=rows * cols).astype(bool).reshape(rows, cols)


def mask_png(mission: np.ndarray) -> bytes:
    """The mission mask exactly as planned on (after threshold, invert, resampling): black = mission."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.where(mission, 0, 255).astype(np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _media_type(path: str) -> str:
    return "image/png" if path.lower().endswith(".png") else "application/yaml"


def write_header(recorder: Recorder, mission_map: MissionMap, cfg: PlannerConfig, speedup: float, now_ns: int) -> None:
    """Config and map as metadata, the map file and the mask as attachments, the area as GeoJSON."""
    georef = mission_map.georef
    recorder.add_metadata("config", {k: str(v) for k, v in cfg.to_dict().items()})
    recorder.add_metadata(
        "map",
        {
            "source": mission_map.source,
            "name": mission_map.name,
            "mission_cells": str(mission_map.n_mission_cells),
            "speedup": str(speedup),
            "rows": str(mission_map.shape[0]),
            "cols": str(mission_map.shape[1]),
            **{k: str(v) for k, v in georef.to_mapping().items()},
        },
    )
    recorder.add_attachment(
        Path(mission_map.source).name, _media_type(mission_map.source), Path(mission_map.source).read_bytes()
    )
    recorder.add_attachment(MASK_ATTACHMENT, "image/png", mask_png(mission_map.mission))
    recorder.record_geojson("/map/area", area_geojson(mission_map), now_ns)


@dataclass
class ResumeState:
    """What a crashed run's log says: the positions each sysid reported and the stages completed."""

    positions: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # sysid -> [(lat, lon)]
    stages: list[tuple[int, float]] = field(default_factory=list)  # (stage, coverage)

    def apply(self, scheduler: Scheduler, georef: Any, index_of_sysid: dict[int, int], now_s: float) -> None:
        """Rebuild `scheduler`'s maps from the positions (a sysid not in `index_of_sysid`, a vehicle
        of the crashed run that is not here: its search still counts) and continue after the stages."""
        for sysid, positions in self.positions.items():
            index = index_of_sysid.get(sysid)
            for lat, lon in positions:
                scheduler.see(index, *georef.latlon_to_cell_frac(lat, lon))
        scheduler.resume(self.stages, now_s)


def read_resume_state(path: str | Path) -> ResumeState:
    """Read a serve log (damaged ones too: what can be read) for `planner serve --resume`."""
    from mission_io.logs import LogError, iter_log

    state = ResumeState()
    try:
        log = iter_log(path)
        for m in log:
            topic, data = m.topic, m.data
            if not isinstance(data, dict):
                continue
            if topic.endswith("/GLOBAL_POSITION_INT") and data.get("_direction") == "rx":
                sysid = int(topic.split("/")[2])
                state.positions.setdefault(sysid, []).append((data["lat"] / 1e7, data["lon"] / 1e7))
            elif topic == "/planner/stage":
                state.stages.append((int(data["stage"]), float(data["coverage"])))
    except LogError as exc:
        raise PlannerError(f"--resume {path}: {exc}") from None
    except OSError as exc:
        raise PlannerError(f"--resume {path}: cannot read ({exc.strerror or exc})") from None
    if not state.positions:
        raise PlannerError(f"--resume {path}: the log holds no vehicle positions")
    return state
