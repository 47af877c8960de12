"""`python -m benchmarks.scheduler`: `planner serve`'s scheduler (planner.serve.scheduler, sans-IO)
on bit-packed maps fused incrementally, beside the dense maps fused whole it kept before
(BENCHMARKS.md "Serve's scheduler on packed maps").

No sockets and no simulator: N synthetic vehicles fly the missions the scheduler uploads, waypoint
by waypoint in straight lines (a diagonal cell takes 1.41 times a straight one, so the vehicles
drift apart in time as in serve), and report `positions_per_cell` GLOBAL_POSITION_INT a cell of
flight and a MISSION_ITEM_REACHED at each waypoint, real MAVLink messages with each vehicle's
sysid. The scheduler ticks after every round of reports; an upload is done at once. Each cell
(fleet size x scheduler) runs in a fresh child process, so its peak RSS (os.wait4's ru_maxrss)
is its own. The scheduler's CPU time (process time of its calls: messages and ticks) is split
into marking (the reported windows into the vehicles' maps), fusion (Eq. 7 before each plan),
planning (`plan_one`, the scheduler's own planning_time_s) and the rest (message decoding,
geodesy, plausibility, the communication graph, missions). Both schedulers must upload the same
missions (a digest of every upload and the stages' coverage): the table says so.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import bench_main, child_json, machine
from decsmu_base.headings import heading_to_compass_deg
from decsmu_base.text import plural
from mission_io.link import mavlink2, new_codec
from planner.catalogue import resolve_map
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.fusion import comm_matrix, fuse_maps
from planner.core.maps import load_map
from planner.core.motion import mark_windows
from planner.errors import PlannerError
from planner.serve import scheduler as scheduler_module
from planner.serve.daemon import resolve_speedup
from planner.serve.scheduler import Record, Scheduler, Upload

__all__ = ["DenseScheduler", "build_parser", "main", "run_scheduler"]

DEFAULT_MAP = Path(__file__).resolve().parents[1] / "maps" / "generated" / "gran_canaria.png"
SCHEDULERS = ("packed", "dense")


class DenseScheduler(Scheduler):
    """serve's scheduler as it was before packed maps (planner/serve/tracking.py and scheduler.py
    at 15f894d), kept as the reference: a dense (n_vehicles, rows, cols) bool map per vehicle, each
    reported window marked in it and in `covered` at once (`mark_windows`), and before each plan
    the communication graph computed and the maps of every live vehicle fused whole
    (`fusion.fuse_maps`); planning reads the vehicle's dense map."""

    def __init__(self, grid: Grid, *args: Any, **kwargs: Any) -> None:
        super().__init__(grid, *args, **kwargs)
        self.dense = np.zeros((len(self.vehicles),) + grid.mission.shape, dtype=bool)

    def _mark(self, index: int, col: int, row: int) -> None:
        cell = np.array([[col, row]])
        mark_windows(self._covered, self.grid.mission, cell, self.cfg.view_radius_cells)
        if index >= 0:
            mark_windows(self.dense[index], self.grid.mission, cell, self.cfg.view_radius_cells)

    def _comm_graph(self, indices: list[int], cells: list[tuple[int, int]]) -> np.ndarray:
        return comm_matrix(np.array(cells), self.cfg.comm_distance_cells)  # before each plan

    @property
    def local(self) -> np.ndarray:  # type: ignore[override]
        return self.dense

    def fuse(self, indices: list[int], linked: np.ndarray) -> None:
        self.dense[indices] = fuse_maps(self.dense[indices], linked, self.cfg.multi_hop_fusion)

    def map_of(self, index: int) -> np.ndarray:  # type: ignore[override]
        return self.dense[index]


def _timed(base: type[Scheduler]) -> type[Scheduler]:
    """`base` with its marking and fusion timed (CPU time of the thread: the process has one; a
    single queued mark by wall time)."""

    class Timed(base):  # type: ignore[valid-type, misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.mark_s = 0.0
            self.fuse_s = 0.0
            self.plan_s = 0.0

        def _mark(self, index: int, col: int, row: int) -> None:
            # perf_counter: thread_time's own cost (1.5 us) is more than a queued mark's
            before, t0 = self.mark_s, time.perf_counter()
            super()._mark(index, col, row)  # (a batch marked inside it is counted once)
            self.mark_s = before + time.perf_counter() - t0

        def _mark_unmarked(self) -> None:
            t0 = time.thread_time()
            super()._mark_unmarked()
            self.mark_s += time.thread_time() - t0

        def fuse(self, indices: list[int], linked: np.ndarray) -> None:
            self._mark_unmarked()  # the queued windows (packed) are marking, not fusion
            t1 = time.thread_time()
            super().fuse(indices, linked)
            t2 = time.thread_time()
            self.fuse_s += t2 - t1

    return Timed


def _timed_plan_one(scheduler: Any) -> Any:
    """planner.serve.scheduler's plan_one, its CPU time added to scheduler.plan_s."""
    real = scheduler_module.plan_one

    def plan_one(*args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time()
        try:
            return real(*args, **kwargs)
        finally:
            scheduler.plan_s += time.thread_time() - t0

    return plan_one


class _Vehicle:
    """A synthetic vehicle: flies the cells of its mission in straight lines at one cell (straight)
    per `steps_per_cell` rounds, circles (stays) at its last one."""

    def __init__(self, sysid: int, col: int, row: int, heading: int) -> None:
        self.sysid = sysid
        self.codec = new_codec(sysid, 1)
        self.x, self.y = col + 0.5, row + 0.5
        self.heading_deg = heading_to_compass_deg(heading)
        self.cells: list[tuple[int, int]] = []
        self.seq = 0

    def load(self, cells: list[tuple[int, int]], seq: int = 0) -> None:
        self.cells, self.seq = cells, seq

    def step(self, distance: float) -> int | None:
        """Fly `distance` cells along the mission; the waypoint reached, if one was."""
        if self.seq >= len(self.cells):
            return None
        tx, ty = self.cells[self.seq][0] + 0.5, self.cells[self.seq][1] + 0.5
        dx, dy = tx - self.x, ty - self.y
        gap = math.hypot(dx, dy)
        if gap > 1e-9:
            self.heading_deg = math.degrees(math.atan2(dx, -dy)) % 360.0
        if gap <= distance + 1e-9:
            self.x, self.y = tx, ty
            self.seq += 1
            return self.seq - 1
        self.x, self.y = self.x + dx * distance / gap, self.y + dy * distance / gap
        return None

    def send(self, msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
        msg.pack(self.codec)  # the header: our sysid, as the scheduler checks
        return msg


def run_scheduler(mission_map: Any, cfg: PlannerConfig, n_vehicles: int, kind: str, *, stages: int) -> dict[str, Any]:
    """Fly `stages` stages of `n_vehicles` synthetic vehicles under scheduler `kind` ("packed":
    planner.serve.scheduler's, "dense": DenseScheduler): figures and a digest of the uploads."""
    cfg = cfg.replace(n_uavs=n_vehicles, stages=stages)
    georef = mission_map.georef
    grid = Grid.for_config(mission_map, cfg)
    speedup = resolve_speedup(cfg, georef.cell_size_m)
    base = Scheduler if kind == "packed" else DenseScheduler
    scheduler = _timed(base)(grid, georef, cfg, n_vehicles, speedup=speedup, keep_tracks=False)
    starts = mission_map.start_array(n_vehicles)
    vehicles = [_Vehicle(i + 1, int(c), int(r), int(h)) for i, (c, r, h) in enumerate(starts)]
    for i, v in enumerate(vehicles):
        scheduler.identify(i, v.sysid, 0.0)
    real_plan_one, scheduler_module.plan_one = scheduler_module.plan_one, _timed_plan_one(scheduler)
    try:
        return _fly(scheduler, vehicles, georef, cfg, kind, stages, speedup)
    finally:
        scheduler_module.plan_one = real_plan_one


def _fly(
    scheduler: Any, vehicles: list[_Vehicle], georef: Any, cfg: PlannerConfig, kind: str, stages: int, speedup: float
) -> dict[str, Any]:
    n_vehicles = len(vehicles)
    per_cell = max(1, round(cfg.positions_per_cell))
    cell_s = georef.cell_size_m / cfg.airspeed_m_s
    round_s = cell_s / per_cell  # simulated seconds a round of reports
    digest = hashlib.sha256()
    cpu = {"messages": 0.0, "tick": 0.0}
    plans = 0
    limit = 40 * per_cell * cfg.horizon_steps * (stages + 2)
    rounds = 0
    while not scheduler.finished:
        if rounds > limit:
            raise PlannerError(f"{kind} scheduler, {n_vehicles} vehicles: stage {len(scheduler.stages) + 1} not ended")
        t_sim = rounds * round_s
        now_s = t_sim / speedup
        boot_ms = int(1000 * t_sim)
        inbox = []
        for i, v in enumerate(vehicles):
            reached = v.step(1.0 / per_cell) if rounds else None
            lat, lon = georef.xy_m_to_latlon(v.x * georef.cell_size_m, v.y * georef.cell_size_m)
            position = mavlink2.MAVLink_global_position_int_message(
                boot_ms, round(lat * 1e7), round(lon * 1e7), 120000, 120000, 0, 0, 0, round(v.heading_deg * 100) % 36000
            )
            inbox.append((i, v.send(position)))
            if reached is not None:
                inbox.append((i, v.send(mavlink2.MAVLink_mission_item_reached_message(reached))))
        c0 = time.thread_time()
        for i, msg in inbox:
            scheduler.on_message(i, msg, now_s)
        c1 = time.thread_time()
        actions = scheduler.tick(now_s)
        done = []
        while actions:  # an upload is done at once (what it skipped, SetCurrent: none)
            action = actions.pop(0)
            if isinstance(action, Upload):
                cells = [tuple(c) for c in scheduler.vehicles[action.index].pending.cells]
                done.append((action.index, cells))
                digest.update(repr((action.index, action.stage, cells)).encode())
                actions += scheduler.upload_finished(action.index, now_s)
            elif isinstance(action, Record) and action.topic == "/planner/plan":
                plans += 1
            elif isinstance(action, Record) and action.topic == "/planner/stage":
                digest.update(repr(action.data["coverage"]).encode())
        c2 = time.thread_time()
        for index, cells in done:
            vehicles[index].load(cells)
        cpu["messages"] += c1 - c0
        cpu["tick"] += c2 - c1
        rounds += 1
    total = cpu["messages"] + cpu["tick"]
    planning_s = scheduler.plan_s
    n = len(scheduler.stages)
    return {
        "kind": kind,
        "vehicles": n_vehicles,
        "stages": n,
        "plans": plans,
        "positions": scheduler.positions_applied,
        "refused": scheduler.positions_refused + scheduler.progress_refused,
        "coverage": scheduler.coverage(),
        "cpu_ms": 1000 * total / n,
        "mark_ms": 1000 * scheduler.mark_s / n,
        "fuse_ms": 1000 * scheduler.fuse_s / n,
        "plan_ms": 1000 * planning_s / n,
        "other_ms": 1000 * (total - scheduler.mark_s - scheduler.fuse_s - planning_s) / n,
        "maps_mb": (scheduler.dense.nbytes if kind == "dense" else scheduler.maps.bits.nbytes) / 2**20,
        "digest": digest.hexdigest()[:16],
    }


def _run_cell(
    map_path: str, n_vehicles: int, kind: str, stages: int, config: str | None, repeat: int, trace: bool = False
) -> dict[str, Any]:
    """One cell in a fresh child; its peak RSS from os.wait4 (that child's own); with `trace`, the
    peak of what Python allocated while the scheduler ran (tracemalloc: the maps, the transients)."""
    argv = [sys.executable, "-m", "benchmarks.scheduler", "--child", map_path, str(n_vehicles), kind, str(stages)]
    argv += ["--repeat", str(repeat)] + (["--memory"] if trace else [])
    if config:
        argv += ["--config", config]
    return child_json(argv, f"{kind} scheduler, {n_vehicles} vehicles")


def _load(map_arg: str) -> Any:
    """A map file, or "square:SIZE": an all-mission square of SIZE x SIZE cells of 100 m."""
    if map_arg.startswith("square:"):
        from decsmu_base.georef import Georef
        from planner.core.maps import MissionMap

        size = int(map_arg.split(":", 1)[1])
        mission = np.ones((size, size), dtype=bool)
        return MissionMap(f"square {size} x {size}", mission, Georef(28.0, -15.8, 100.0), (), map_arg)
    return load_map(map_arg)


def _config(path: str | None) -> PlannerConfig:
    from planner.config import load_config

    return load_config(path) if path else PlannerConfig()


def scheduler_main(args: argparse.Namespace) -> int:
    if args.child:
        map_path, n, kind, stages = args.child
        mission_map, cfg = _load(map_path), _config(args.config)
        if args.memory:
            import tracemalloc

            tracemalloc.start()
            row = run_scheduler(mission_map, cfg, int(n), kind, stages=int(stages))
            row["traced_peak_b"] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            print(json.dumps(row))
            return 0
        runs = [run_scheduler(mission_map, cfg, int(n), kind, stages=int(stages)) for _ in range(args.repeat)]
        if len({r["digest"] for r in runs}) > 1:
            raise PlannerError(f"{kind} scheduler, {n} vehicles: the runs uploaded different missions")
        row = dict(runs[0])  # each time a median over the runs
        row.update({k: float(np.median([r[k] for r in runs])) for k in row if k.endswith("_ms")})
        print(json.dumps(row))
        return 0
    if args.stages < 1 or args.repeat < 1 or min(args.vehicles) < 1:
        raise PlannerError(f"--stages {args.stages}, --repeat {args.repeat}, --vehicles {args.vehicles}: need >= 1")
    if args.square:
        map_path = f"square:{args.square}"
    else:
        map_path = str(resolve_map(args.map)) if args.map else str(DEFAULT_MAP)
    mission_map = _load(map_path)
    cfg = _config(args.config)
    if args.memory:
        return _memory_table(mission_map, map_path, cfg, args)
    kinds = ("packed",) if args.no_dense else SCHEDULERS
    started = time.perf_counter()
    results = {}
    for n in args.vehicles:
        for kind in kinds:
            results[n, kind] = _run_cell(map_path, n, kind, args.stages, args.config, args.repeat)
            print(f"  {kind} {n} vehicles: {results[n, kind]['cpu_ms']:.1f} ms a stage", file=sys.stderr, flush=True)
    wall_s = time.perf_counter() - started
    rows, cols = mission_map.mission.shape
    print(
        f"serve's scheduler: {machine()}; {time.strftime('%Y-%m-%d')}; load average {os.getloadavg()[0]:.1f} "
        f"at the end; wall {wall_s:.0f} s"
    )
    print(
        f"map {mission_map.name} ({cols} x {rows}, {int(mission_map.mission.sum())} mission cells), config "
        f"{args.config or 'defaults'} ({cfg.fitness} + {cfg.optimizer}, H = {cfg.horizon_steps}, cd = "
        f"{cfg.comm_distance_cells:g}), seed {cfg.seed}, {args.stages} stages, synthetic vehicles at the map's "
        f"starts, {cfg.positions_per_cell:g} positions a cell; scheduler CPU ms a stage (mean over the stages, "
        f"median of {args.repeat} runs)"
    )
    print("")
    print(
        "| vehicles | scheduler | CPU ms a stage | marking | fusion | planning | rest | maps MB | peak RSS MB "
        "| CPU dense / packed | same plans |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.vehicles:
        packed, dense = results[n, "packed"], results.get((n, "dense"))
        for row in (packed, dense):
            if row is None:
                continue
            ratio = same = ""
            if dense is not None and row is packed:
                ratio = f"{dense['cpu_ms'] / packed['cpu_ms']:.1f}x"
                same = "yes" if dense["digest"] == packed["digest"] else "NO"
            print(
                f"| {n} | {row['kind']} | {row['cpu_ms']:.1f} | {row['mark_ms']:.1f} | {row['fuse_ms']:.1f} | "
                f"{row['plan_ms']:.1f} | {row['other_ms']:.1f} | {row['maps_mb']:.2f} | {row['rss_mb']:.0f} | "
                f"{ratio} | {same} |"
            )
    print("")
    for n in args.vehicles:
        row = results[n, "packed"]
        print(
            f"{n} vehicles: {plural(row['stages'], 'stage')}, {plural(row['plans'], 'plan')}, {row['positions']} positions "
            f"({row['refused']} refused), coverage {100 * row['coverage']:.2f} %"
        )
    if any(results[n, "packed"]["digest"] != results[n, "dense"]["digest"] for n in args.vehicles if not args.no_dense):
        raise PlannerError("the packed scheduler uploaded other missions than the dense one")
    return 0


def _memory_table(mission_map: Any, map_path: str, cfg: PlannerConfig, args: argparse.Namespace) -> int:
    """--memory: the packed scheduler's traced peak against planner.budget's formula; what is over
    it does not grow with the map (budget.PROCESS_BYTES holds it)."""
    from planner import budget

    rows, cols = mission_map.mission.shape
    padded = budget.padded_cells(cols, rows, cfg)
    print(
        f"serve's scheduler, memory: {machine()}; {time.strftime('%Y-%m-%d')}; map {mission_map.name} ({cols} x {rows}, "
        f"{padded:,} padded cells), {args.stages} stages; tracemalloc's peak while the scheduler ran"
    )
    print("")
    print(
        "| vehicles | traced peak MB | bytes a padded cell | formula MB (n / 8 + 4.5 B a cell) | peak - formula MB | peak RSS MB |"
    )
    print("|---|---|---|---|---|---|")
    for n in args.vehicles:
        row = _run_cell(map_path, n, "packed", args.stages, args.config, 1, trace=True)
        peak_mb, formula_mb = row["traced_peak_b"] / 1e6, padded * budget.bytes_per_cell(n) / 1e6
        print(
            f"| {n} | {peak_mb:.1f} | {row['traced_peak_b'] / padded:.2f} | {formula_mb:.1f} | "
            f"{peak_mb - formula_mb:+.1f} | {row['rss_mb']:.0f} |",
            flush=True,
        )
    return 0


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.scheduler", description=__doc__.splitlines()[0])
    p.add_argument("--map", help="map name in maps/ or a path (default maps/generated/gran_canaria.png)")
    p.add_argument("--square", type=int, metavar="SIZE", help="instead: an all-mission square of SIZE^2 cells")
    p.add_argument("--vehicles", type=_ints, default=[16, 64, 250], help="fleet sizes (default 16,64,250)")
    p.add_argument("--stages", type=int, default=6, help="stages a run (default 6)")
    p.add_argument("--repeat", type=int, default=3, help="runs a cell, the figures their medians (default 3)")
    p.add_argument("--config", help="YAML config (default: the defaults)")
    p.add_argument("--no-dense", action="store_true", help="skip the dense reference scheduler")
    p.add_argument(
        "--memory", action="store_true", help="instead: the packed scheduler's traced peak a cell (planner.budget)"
    )
    p.add_argument("--child", nargs=4, metavar=("MAP", "N", "KIND", "STAGES"), help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), scheduler_main, argv)


if __name__ == "__main__":
    sys.exit(main())
