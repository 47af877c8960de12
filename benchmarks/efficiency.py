"""Coverage efficiency: DECSMU's modes beside the baselines (planner.core.baselines) and the lower
bound of straight lanes (docs/design/algorithm.md), on every map.

    python -m benchmarks.efficiency [--maps ...] [--budget 100] [--extend 200] [--jobs N] [--out FILE] [--config FILE]
    python -m benchmarks.baselines  [same options]     # coverage at the budget, stages to 95 and 99 %

One run per map and planner, seed cfg.seed (0), cfg.n_uavs (4) UAVs from the starts the Table 1
benchmark uses (the map file's, else the raster's corners), flown for `--extend` stages (200) so that the
stages to 95 / 99 / 99.9 % are found beyond the budget; the coverage, turns, planning time and sd
figures are those of the first `--budget` stages (100). The planners:
  - every DECSMU mode: each value of planner.config.FITNESSES with each optimiser of
    planner.config.OPTIMIZERS (the exact one only where H allows), read when the bench runs, so a
    new fitness shows up by itself;
  - every baseline of planner.core.baselines.BASELINES, flown by the same `run_offline` loop;
  - the lower bound: straight 3-wide lanes, K(9 + 3S) cells in S moves, and the diagonal one,
    K(9 + 5S) (`baselines.lower_bound_stages`); its coverage at k stages is min(1, cells / M).
Turns per UAV count the heading changes of the paths flown in the budget (after the area is covered
a UAV flies on, and turns: DECSMU's circle, the boustrophedon shuttles on its last lanes), and
until the stage that reached 99 % (the work itself); "sd conflicts" counts
(step, pair of UAVs) closer than sd in the paths flown, whatever the UAVs knew of each other.
The runs go to planner.study.engine (a process pool, or a Dask cluster with --scheduler). The planning time per stage is the mean over the
budget; the boustrophedon plans its whole mission in its first stage.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import bench_main, machine
from decsmu_base.text import plural
from planner import config
from planner.catalogue import DEFAULT_MAPS, resolve_map
from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig, load_config
from planner.core.baselines import BASELINES, lower_bound_stages
from planner.core.maps import load_map
from planner.core.motion import HEADING_VECTORS
from planner.errors import PlannerError
from planner.outputs import check_output_path
from planner.study.engine import add_engine_options, check_jobs, check_scheduler, run_tasks
from planner.study.offline import run_offline

__all__ = [
    "THRESHOLDS",
    "baselines_main",
    "efficiency_main",
    "planners",
    "sd_conflicts",
    "stages_to",
    "turns_in",
]

THRESHOLDS = (0.95, 0.99, 0.999)


def planners(base: PlannerConfig) -> list[str]:
    """Every planner the benches compare: DECSMU's modes ("fitness+optimizer", from the config's
    FITNESSES and OPTIMIZERS as they are when called), then the baselines."""
    modes = [
        f"{fitness}+{optimizer}"
        for fitness in config.FITNESSES
        for optimizer in config.OPTIMIZERS
        if optimizer != "exact" or base.horizon_steps <= EXACT_MAX_HORIZON_STEPS
    ]
    return modes + list(BASELINES)


def stages_to(coverage_per_stage: Iterable[float], fraction: float) -> int | None:
    """The first stage (1-based) whose coverage is at least `fraction`; None if none is."""
    cov = np.asarray(list(coverage_per_stage))
    reached = np.flatnonzero(cov >= fraction - 1e-12)
    return int(reached[0]) + 1 if len(reached) else None


def _headings(path: np.ndarray) -> np.ndarray:
    steps = np.diff(path, axis=0)
    return (steps[:, None, :] == HEADING_VECTORS[None, :, :]).all(axis=2).argmax(axis=1)


def turns_in(paths: np.ndarray, start_headings: np.ndarray, moves: int) -> np.ndarray:
    """Per UAV: the heading changes in the first `moves` moves of `paths` (N, 1 + moves.., 2)."""
    out = []
    for path, heading in zip(paths, start_headings):
        headings = np.concatenate([[int(heading) % 8], _headings(path[: moves + 1])])
        out.append(int(np.count_nonzero(np.diff(headings))))
    return np.array(out, dtype=np.int64)


def sd_conflicts(paths: np.ndarray, sd: float, moves: int) -> int:
    """(step, pair) with the two UAVs closer than or at sd, in the first `moves` moves."""
    p = np.asarray(paths[:, 1 : moves + 1], dtype=np.float64)
    gaps = p[:, None] - p[None, :]
    close = (gaps * gaps).sum(axis=3) <= sd * sd
    return int(np.count_nonzero(np.triu(np.ones(len(p), dtype=bool), 1)[:, :, None] & close))


@dataclass(frozen=True)
class _Outcome:
    map_name: str
    planner: str
    mission_cells: int
    coverage_per_stage: tuple[float, ...]
    turns_per_uav: float
    turns_to_99: float | None  # per UAV, until the stage that reached 99 % (None: never)
    stage_time_ms: float
    sd_conflicts: int


def _one(task: tuple[str, str, PlannerConfig, int]) -> _Outcome:
    map_name, planner, base, budget = task
    mission_map = load_map(resolve_map(map_name))
    starts = mission_map.start_array(base.n_uavs)
    if planner in BASELINES:
        cfg, plan = base, BASELINES[planner]()
        result = run_offline(mission_map.mission, starts, cfg, plan=plan)
    else:
        fitness, optimizer = planner.split("+")
        cfg = base.replace(fitness=fitness, optimizer=optimizer)
        result = run_offline(mission_map.mission, starts, cfg)
    moves = budget * cfg.horizon_steps
    s99 = stages_to(result.coverage_per_stage, 0.99)
    return _Outcome(
        map_name,
        planner,
        result.mission_cells,
        tuple(result.coverage_per_stage),
        float(turns_in(result.paths, starts[:, 2], moves).mean()),
        float(turns_in(result.paths, starts[:, 2], s99 * cfg.horizon_steps).mean()) if s99 else None,
        1000.0 * float(np.mean(result.planning_time_per_stage_s[:budget])),
        sd_conflicts(result.paths, cfg.safety_distance_cells, moves),
    )


def _measure(args: argparse.Namespace, desc: str) -> tuple[PlannerConfig, list[_Outcome], float, int]:
    budget, extend = args.budget, args.extend
    if budget < 1:
        raise PlannerError(f"--budget {budget} must be >= 1")
    if extend < budget:
        raise PlannerError(f"--extend {extend} must be >= --budget ({budget})")
    check_jobs(args.jobs)
    check_output_path(args.out, option="--out")
    for name in args.maps:
        resolve_map(name)
    base = load_config(args.config).replace(stages=extend)
    names = planners(base)
    # DE first: the longest runs start first, so the pool's last minutes are not one DE run alone
    tasks = sorted(
        ((m, p, base, budget) for m in args.maps for p in names), key=lambda t: (not t[1].endswith("+de"), t[0])
    )
    scheduler = getattr(args, "scheduler", None)
    check_scheduler(scheduler)
    jobs = args.jobs or os.cpu_count() or 1
    t0 = time.perf_counter()
    outcomes = run_tasks(_one, tasks, jobs=args.jobs, scheduler=scheduler, desc=desc)
    wall_s = time.perf_counter() - t0
    order = {(m, p): k for k, (m, p) in enumerate((m, p) for m in args.maps for p in names)}
    outcomes.sort(key=lambda o: order[(o.map_name, o.planner)])
    return base, outcomes, wall_s, jobs


def _stages_text(stages: int | None, extend: int) -> str:
    return str(stages) if stages is not None else f"> {extend}"


def _bound_coverage(cells: int, stages: int, base: PlannerConfig, per_move: int) -> float:
    side = 2 * base.view_radius_cells + 1
    return min(1.0, base.n_uavs * (side * side + per_move * stages * base.horizon_steps) / cells)


def _bounds(cells: int, base: PlannerConfig) -> list[tuple[str, bool, int]]:
    side = 2 * base.view_radius_cells + 1
    return [
        (f"lower bound, straight lanes K({side * side} + {side}S)", False, side),
        (f"lower bound, diagonal K({side * side} + {2 * side - 1}S)", True, 2 * side - 1),
    ]


def _header(what: str, args: argparse.Namespace, base: PlannerConfig, wall_s: float, jobs: int) -> str:
    return (
        f"{what}: {plural(base.n_uavs, 'UAV')}, seed {base.seed}, H={base.horizon_steps}, budget "
        f"{plural(args.budget, 'stage')} extended to {args.extend} for the stages to X; "
        f"{plural(jobs, 'worker process', 'worker processes')}; {machine()}; {time.strftime('%Y-%m-%d')}; "
        f"wall {wall_s:.0f} s" + (f"; config {args.config}" if args.config else "")
    )


def _write(text: str, out: str) -> None:
    print(text)
    try:
        Path(out).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise PlannerError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"table written to {out}")


def baselines_main(args: argparse.Namespace) -> int:
    """Coverage after the budget and stages to 95 % and 99 %: DECSMU's modes, baselines, lower bound."""
    base, outcomes, wall_s, jobs = _measure(args, "benchmarks.baselines")
    budget, extend = args.budget, args.extend
    lines = [
        _header("Baselines", args, base, wall_s, jobs),
        "",
        f"| map | planner | coverage at {budget} stages % | stages to 95 % | stages to 99 % |",
        "|---|---|---|---|---|",
    ]
    for m in args.maps:
        rows = [o for o in outcomes if o.map_name == m]
        for o in rows:
            cov = o.coverage_per_stage
            lines.append(
                f"| {m} | {o.planner} | {100 * cov[budget - 1]:.2f} | "
                f"{_stages_text(stages_to(cov, 0.95), extend)} | {_stages_text(stages_to(cov, 0.99), extend)} |"
            )
        cells = rows[0].mission_cells
        for label, diagonal, per_move in _bounds(cells, base):
            s95, s99 = (
                lower_bound_stages(cells, x, base.n_uavs, base.horizon_steps, base.view_radius_cells, diagonal)
                for x in (0.95, 0.99)
            )
            lines.append(
                f"| {m} | {label} | {100 * _bound_coverage(cells, budget, base, per_move):.2f} | {s95} | {s99} |"
            )
    _write("\n".join(lines) + "\n", args.out)
    return 0


def efficiency_main(args: argparse.Namespace) -> int:
    """Stages to 95 / 99 / 99.9 %, coverage at half the budget and at the budget, turns, planning
    time and sd conflicts: every mode and baseline on every map, beside the lower bound."""
    base, outcomes, wall_s, jobs = _measure(args, "benchmarks.efficiency")
    budget, extend = args.budget, args.extend
    half = max(budget // 2, 1)
    lines = [
        _header("Coverage efficiency", args, base, wall_s, jobs),
        "",
        f"| map | planner | stages to 95 % | stages to 99 % | stages to 99.9 % | coverage at {half} stages % | "
        f"coverage at {budget} stages % | turns per UAV ({budget} stages) | turns per UAV to 99 % | planning ms/stage | "
        "sd conflicts |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in args.maps:
        rows = [o for o in outcomes if o.map_name == m]
        for o in rows:
            cov = o.coverage_per_stage
            reach = " | ".join(_stages_text(stages_to(cov, x), extend) for x in THRESHOLDS)
            lines.append(
                f"| {m} | {o.planner} | {reach} | {100 * cov[half - 1]:.2f} | {100 * cov[budget - 1]:.2f} | "
                f"{o.turns_per_uav:.1f} | {'-' if o.turns_to_99 is None else f'{o.turns_to_99:.1f}'} | "
                f"{o.stage_time_ms:.2f} | {o.sd_conflicts} |"
            )
        cells = rows[0].mission_cells
        for label, diagonal, per_move in _bounds(cells, base):
            reach = " | ".join(
                str(lower_bound_stages(cells, x, base.n_uavs, base.horizon_steps, base.view_radius_cells, diagonal))
                for x in THRESHOLDS
            )
            lines.append(
                f"| {m} | {label} | {reach} | {100 * _bound_coverage(cells, half, base, per_move):.2f} | "
                f"{100 * _bound_coverage(cells, budget, base, per_move):.2f} | - | - | - | - |"
            )
    _write("\n".join(lines) + "\n", args.out)
    return 0


def build_parser(prog: str, out: str) -> argparse.ArgumentParser:
    """The options of both tables (this module's and benchmarks.baselines')."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--config", help="YAML config the modes start from (default: the defaults)")
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS), help="map names in maps/ or paths (default: all five)")
    p.add_argument("--budget", type=int, default=100, help="the stage budget (default 100)")
    p.add_argument("--extend", type=int, default=200, help="stages flown to find the stages to 95 / 99 / 99.9 %% (default 200)")
    p.add_argument("--out", default=out, help=f"write the table here too (default {out})")
    add_engine_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser("python -m benchmarks.efficiency", "bench-efficiency.md"), efficiency_main, argv)


if __name__ == "__main__":
    sys.exit(main())
