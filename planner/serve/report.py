"""What a `planner serve` run reports: its `ServeResult` (the --json), and per stage the status
record, the searched map and the user's status line (`StageReporter`)."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.text import plural
from mission_io.recorder import Recorder
from planner.config import PlannerConfig
from planner.serve.log import COUNTERS, SEARCHED_TOPIC, STATUS_TOPIC, pack_mask, searched_geojson
from planner.serve.scheduler import Scheduler
from planner.serve.uplinks import Uplinks
from planner.study.offline import run_figures

__all__ = ["ServeResult", "StageReporter"]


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
    uploads_superseded: int = 0  # uploads cancelled for a newer plan (the vehicle was lost and rejoined)
    vehicles_lost: int = 0  # vehicles lost at least once
    vehicles_lost_sysids: list[int] = field(default_factory=list)  # their sysids, sorted
    vehicles_rejoined: int = 0
    positions_refused: int = 0  # positions a vehicle cannot have flown to (planner.serve.plausibility): not used
    progress_refused: int = 0  # mission progress it cannot have flown: not used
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
    # planner.serve.lifecycle: each vehicle's autopilot and airframe (and where each figure came from)
    vehicles: list[dict[str, Any]] = field(default_factory=list)
    fence_breaches: int = 0
    # serve's own vehicles run on a lockstep clock (decsmu_base.clock): the speed-up they reached
    clock: str = "wall"  # "lockstep" (own vehicles) or "wall" (vehicles serve connected to)
    speedup: float | None = None  # the speed-up asked for (a ceiling)
    effective_speedup: float | None = None

    def take(self, s: Scheduler, uplinks: Uplinks) -> None:
        """The figures of the scheduler and the transfers, at the end of the run."""
        self.coverage = s.coverage()
        self.turns_per_uav = [v.turns for v in s.vehicles]
        self.tracks = [v.tracks_array() for v in s.vehicles]
        self.covered = s.covered.copy()
        self.uploads, self.upload_retries, self.upload_failures = s.uploads, s.upload_retries, s.upload_failures
        self.gaps_s, self.upload_latency_s = list(s.gaps_s), list(s.upload_latency_s)
        self.vehicles_lost, self.vehicles_rejoined = len(s.vehicles_lost), s.rejoins
        self.vehicles_lost_sysids = sorted(s.vehicles[i].sysid for i in s.vehicles_lost)
        self.positions_refused, self.progress_refused = s.positions_refused, s.progress_refused
        self.paths = uplinks.paths()
        self.uploads_verified = uplinks.uploads_verified
        self.missions_mismatched = uplinks.missions_mismatched
        self.verifies_skipped = uplinks.verifies_skipped
        self.uploads_superseded = uplinks.uploads_superseded

    def to_json(self) -> dict[str, Any]:
        return {
            **run_figures(self),
            **{name: getattr(self, name) for name in COUNTERS},
            "gaps_s": self.gaps_s,
            "gap_median_s": float(np.median(self.gaps_s)) if self.gaps_s else None,
            "gap_max_s": float(np.max(self.gaps_s)) if self.gaps_s else None,
            "upload_latency_median_s": float(np.median(self.upload_latency_s)) if self.upload_latency_s else None,
            "vehicles": self.vehicles,
            "fence_breaches": self.fence_breaches,
            "clock": self.clock,
            "speedup": self.speedup,
            "effective_speedup": self.effective_speedup,
            "signing": self.signing,
            "frames_rejected": dict(sorted(self.frames_rejected.items())),
            "interrupted": self.interrupted,
            "paths": [[list(c) for c in p] for p in self.paths],
            "log": self.log_path,
            "log_error": self.log_error,
            "config": self.config.to_dict(),
        }


@dataclass(eq=False)
class StageReporter:
    """Each stage the scheduler completes: the searched map and a status record in the log (and so
    the live view), its coverage and planning time in the result, a line for `on_status`.
    `frames_rejected()`: how many frames the links refused so far."""

    scheduler: Scheduler
    recorder: Recorder
    result: ServeResult
    frames_rejected: Callable[[], int]
    on_status: Callable[[str, int], None] | None = None
    _reported_stages: int = field(default=0, init=False)
    _searched_worker: ThreadPoolExecutor | None = field(default=None, init=False)
    _searched_job: Future | None = field(default=None, init=False)

    def resumed(self, log: str | Path, stages: list[tuple[int, float]], now_ns: int) -> None:
        """`planner serve --resume log`: the crashed run's stages (stage, coverage) are in the result,
        not reported again; the resume is in the log."""
        self.result.coverage_per_stage = [c for _, c in stages]
        self.result.planning_time_per_stage_s = [0.0] * len(stages)
        self._reported_stages = len(stages)
        self.recorder.record_event(
            "/planner/resume",
            {
                "log": str(log),
                "stages": len(stages),
                "coverage": self.scheduler.coverage(),
                # the continued log's stages as serve counts them, and the searched map it starts
                # from: replay of this log starts where serve did (planner.replay.analysis)
                "stage_numbers": [k for k, _ in stages],
                "coverage_per_stage": [c for _, c in stages],
                "searched": pack_mask(self.scheduler.covered & self.scheduler.grid.mission),
            },
            now_ns,
            schema_name="decsmu.Event",
        )

    def report(self) -> None:
        """The stages completed since the last call."""
        scheduler = self.scheduler
        if self._reported_stages < len(scheduler.stages):
            now_ns = time.time_ns()
            self._record_searched(now_ns)
            self.record_status(now_ns)
        while self._reported_stages < len(scheduler.stages):
            record = scheduler.stages[self._reported_stages]
            self._reported_stages += 1
            self.result.coverage_per_stage.append(record.coverage)
            self.result.planning_time_per_stage_s.append(record.planning_time_s)
            if self.on_status is not None:
                last = scheduler.upload_latency_s[-1] * 1000 if scheduler.upload_latency_s else 0.0
                alive = len(scheduler.alive())
                rejected = self.frames_rejected()
                self.on_status(
                    f"coverage {100 * record.coverage:.2f} %, vehicles alive {alive}/{len(scheduler.vehicles)}, "
                    f"last upload {last:.0f} ms"
                    + (f", {plural(rejected, 'frame')} rejected" if rejected else "")
                    + (" (logged late: a vehicle stalled)" if record.late else ""),
                    record.stage,
                )

    def record_status(self, now_ns: int) -> None:
        """`STATUS_TOPIC`: each stage and each heartbeat period, for the live view and the log."""
        s = self.scheduler
        self.recorder.record_event(
            STATUS_TOPIC,
            {
                "stage": len(s.stages),
                "stages": s.cfg.stages,
                "coverage": s.coverage(),
                "vehicles_alive": len(s.alive()),
                "vehicles": len(s.vehicles),
                "uploads": s.uploads,
                "upload_retries": s.upload_retries,
                "upload_failures": s.upload_failures,
                "last_upload_ms": s.upload_latency_s[-1] * 1000 if s.upload_latency_s else None,
                "frames_rejected": self.frames_rejected(),
                "log_error": self.result.log_error,
            },
            now_ns,
            schema_name="decsmu.Status",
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
        self.recorder.record_geojson(
            SEARCHED_TOPIC, searched_geojson(covered, self.scheduler.grid.mission, self.scheduler.georef), now_ns
        )

    def close(self, now_ns: int) -> None:
        """The searched map where the mission ended (once one was recorded), the worker stopped."""
        if self._searched_worker is not None:
            self._searched_worker.shutdown(wait=True)
            self._build_searched(self.scheduler.covered, now_ns)
