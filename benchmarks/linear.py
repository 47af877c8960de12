"""`python -m benchmarks.linear`: planning cost in the fleet size (BENCHMARKS.md "Planning cost in the
fleet size"): the median stage of 4 UAVs on a map's own grid beside 16 UAVs on it resampled to
400 x 400 and 64 UAVs on it resampled to 1,000 x 1,000, in one process, so machine noise cancels.

Each case is what `planner run --map MAP [--grid-size SIDExSIDE] --uavs N --stages S --seed K`
plans: the map loaded and resampled as the CLI does (`load_map(grid_size=...)`), the default
config (territory fitness, exact optimiser, H = 7), the map's default starts
(`MissionMap.start_array`: its file's starts while it gives enough, else the corners, then
midpoints of the border's longest free stretches), through `run_offline`, the stage loop
`planner run` times. A stage is timed around `plan_stage` in CPU time of the planning thread
(time.thread_time): on a shared machine that is the honest figure, since other processes' load
inflates wall time and not it (the wall time is printed beside). The cases run --repeats times,
interleaved, and a case's figure is the median over all its stages. Linear cost in the fleet
means 16 times the UAVs take at most 16 times the 4-UAV stage, whatever the map's size.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import bench_main, machine
from decsmu_base.text import plural
from planner.config import PlannerConfig
from planner.core.decsmu import plan_stage
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.study.offline import run_offline

__all__ = ["CASES", "TARGET_RATIO", "build_parser", "main", "stage_times_s"]

CASES = ((4, None), (16, 400), (64, 1000))  # (UAVs, grid side in cells; None: the map's own grid)
TARGET_RATIO = 16.0  # 64 UAVs at 1,000^2 / 4 UAVs on the map's own grid: no more than the fleet's growth
DEFAULT_MAP = Path(__file__).resolve().parents[1] / "maps" / "generated" / "gran_canaria.png"


def stage_times_s(map_path: Path, n_uavs: int, side_cells: int | None, stages: int, seed: int) -> dict:
    """One `planner run`-like run: its stages' planning times (CPU of this thread, and wall), in seconds."""
    mission_map = load_map(map_path, grid_size=None if side_cells is None else (side_cells, side_cells))
    cfg = PlannerConfig(n_uavs=n_uavs, stages=stages, seed=seed)
    cpu_s: list[float] = []

    def timed(grid, state, cfg, rng):
        t0 = time.thread_time()
        stage = plan_stage(grid, state, cfg, rng)
        cpu_s.append(time.thread_time() - t0)
        return stage

    result = run_offline(mission_map, mission_map.start_array(n_uavs), cfg, plan=timed)
    return {
        "cpu_s": cpu_s,
        "wall_s": list(result.planning_time_per_stage_s),
        "shape": mission_map.shape,
        "mission_cells": result.mission_cells,
        "coverage": result.coverage,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.linear", description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=DEFAULT_MAP, help="the map (default maps/generated/gran_canaria.png)")
    p.add_argument("--stages", type=int, default=5, help="stages a run (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="runs a case, interleaved with the others' (default 3)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    return p


def _run(args: argparse.Namespace) -> int:
    if args.stages < 1 or args.repeats < 1:
        raise PlannerError(f"--stages {args.stages} and --repeats {args.repeats} must be >= 1")
    runs: dict[tuple[int, int | None], list[dict]] = {case: [] for case in CASES}
    started = time.perf_counter()
    for _ in range(args.repeats):
        for n_uavs, side in CASES:
            runs[n_uavs, side].append(stage_times_s(args.map, n_uavs, side, args.stages, args.seed))
    wall_s = time.perf_counter() - started
    print(
        f"planning cost in the fleet size: {machine()}; {time.strftime('%Y-%m-%d')}; one process, wall {wall_s:.0f} s"
    )
    print(
        f"map {args.map.name}, default config (territory, exact, H = 7), default starts, seed {args.seed}, "
        f"{plural(args.stages, 'stage')} x {plural(args.repeats, 'run')} a case (interleaved); "
        "medians over the stages; CPU: time.thread_time of the planning thread"
    )
    print("")
    print("| grid | mission cells | UAVs | stage ms CPU | stage ms wall | ms CPU a UAV | / 4 UAVs (CPU) |")
    print("|---|---|---|---|---|---|---|")
    medians = {}
    for case, case_runs in runs.items():
        medians[case] = 1000.0 * float(np.median([t for run in case_runs for t in run["cpu_s"]]))
    base = medians[CASES[0]]
    for (n_uavs, side), case_runs in runs.items():
        rows, cols = case_runs[0]["shape"]
        wall_ms = 1000.0 * float(np.median([t for run in case_runs for t in run["wall_s"]]))
        cpu_ms = medians[n_uavs, side]
        print(
            f"| {cols:,} x {rows:,} | {case_runs[0]['mission_cells']:,} | {n_uavs} | {cpu_ms:.1f} | {wall_ms:.1f} | "
            f"{cpu_ms / n_uavs:.2f} | {cpu_ms / base:.1f}x |"
        )
    ratio = medians[CASES[-1]] / base
    print("")
    print(
        f"64 UAVs on 1,000 x 1,000 / 4 UAVs on the map's own grid: {medians[CASES[-1]]:.1f} / {base:.2f} ms CPU = "
        f"{ratio:.1f}x (target <= {TARGET_RATIO:.0f}x: {'met' if ratio <= TARGET_RATIO else 'NOT met'})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
