"""The paper's Table 1 protocol: seeds 0..runs-1 per map and variant, coverage after 100 stages
(mean, std, best), mean planning time per stage, and the share of UAV-stages where DE's path scored
as the exact optimum. Canonical maps use the paper-protocol starts in their files; the islands use
their corner starts.

    python -m benchmarks.table1 [--runs 30] [--maps circle rectangle nonconvex island malta]
        [--jobs N | --scheduler tcp://HOST:PORT] [--out bench-table1.md] [--config FILE] [--stages N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import bench_main, machine
from decsmu_base.text import plural
from planner.catalogue import DEFAULT_MAPS, resolve_map
from planner.config import PlannerConfig, load_config
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.outputs import check_output_path
from planner.study.engine import add_engine_options
from planner.study.offline import run_offline

__all__ = ["PAPER_TABLE1", "VARIANTS", "build_parser", "main", "table1_main"]

# Paper Table 1 (Matlab, i7-7700K): mean %, std, best %, planning time per stage (s).
PAPER_TABLE1 = {
    "circle": (98.9, 0.11, 99.3, 1.1),
    "rectangle": (97.5, 0.12, 98.1, 1.3),
    "nonconvex": (94.4, 0.15, 95.6, 1.4),
}
# The paper's UAVs fly inside its 100 x 100 map, so its protocol has no flyable margin; ours
# (margin H, the default) is shown beside it. The paper gives no cd: both use our default.
VARIANTS = {
    "paper+DE": {"fitness": "paper", "optimizer": "de", "margin_cells": 0},
    "paper+DE margin=H": {"fitness": "paper", "optimizer": "de"},
    "guided+exact": {"fitness": "guided", "optimizer": "exact"},
    "guided+DE": {"fitness": "guided", "optimizer": "de"},
}



@dataclass(frozen=True)
class _Outcome:
    map_name: str
    variant: str
    seed: int
    coverage: float
    stage_time_s: float
    de_optimum: int
    de_checked: int


def _one_run(task: tuple[str, str, int, PlannerConfig, np.ndarray, np.ndarray]) -> _Outcome:
    """One Table 1 run: (map name, variant, seed, base config, mission mask, starts); the map
    travels with the task, so a worker (a process or a cluster's) reads no file."""
    map_name, variant, seed, base, mission, starts = task
    cfg = base.replace(seed=seed, **VARIANTS[variant])
    result = run_offline(mission, starts, cfg)
    return _Outcome(
        map_name,
        variant,
        seed,
        result.coverage,
        float(np.mean(result.planning_time_per_stage_s)),
        result.de_optimum_stages,
        result.de_checked_stages,
    )


def table1_main(args: argparse.Namespace) -> int:
    from planner.study.engine import check_jobs, check_scheduler, run_tasks

    if args.runs < 1:
        raise PlannerError(f"--runs {args.runs} must be >= 1")
    check_jobs(args.jobs)
    check_output_path(args.out, option="--out")
    scheduler = getattr(args, "scheduler", None)
    base = load_config(args.config, stages=getattr(args, "stages", None))
    maps = {name: load_map(resolve_map(name)) for name in args.maps}
    starts = {name: m.start_array(base.n_uavs) for name, m in maps.items()}
    tasks = [
        (m, v, seed, base, maps[m].mission, starts[m]) for m in args.maps for v in VARIANTS for seed in range(args.runs)
    ]
    check_scheduler(scheduler)
    jobs = args.jobs or os.cpu_count() or 1
    started = time.perf_counter()
    outcomes: list[_Outcome] = run_tasks(_one_run, tasks, jobs=args.jobs, scheduler=scheduler, desc="bench")
    wall_s = time.perf_counter() - started
    where = "in process" if jobs == 1 else plural(jobs, "worker process", "worker processes")
    if scheduler:
        where = f"Dask cluster at {scheduler}"
    lines = [
        f"Table 1 protocol: {plural(args.runs, 'run')} (seeds 0-{args.runs - 1}) x {plural(base.stages, 'stage')}, "
        f"{plural(base.n_uavs, 'UAV')}, "
        f"NP={base.population_size}, T={base.generations}, H={base.horizon_steps}; "
        f"{where}; {machine()}; {time.strftime('%Y-%m-%d')}; wall {wall_s:.0f} s"
        + (f"; config {args.config}" if args.config else ""),
        "",
        "| map | variant | mean % | std | best % | planning ms/stage | DE = exact optimum | paper mean / std / best / s per stage |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in args.maps:
        for v in VARIANTS:
            rows = [o for o in outcomes if o.map_name == m and o.variant == v]
            cov = 100.0 * np.array([o.coverage for o in rows])
            checked = sum(o.de_checked for o in rows)
            share = f"{100.0 * sum(o.de_optimum for o in rows) / checked:.1f} %" if checked else "-"
            paper = PAPER_TABLE1.get(m)
            paper_text = f"{paper[0]} / {paper[1]} / {paper[2]} / {paper[3]}" if paper and v == "paper+DE" else ""
            lines.append(
                f"| {m} | {v} | {cov.mean():.2f} | {cov.std(ddof=1) if len(cov) > 1 else 0.0:.2f} | {cov.max():.2f} | "
                f"{1000.0 * np.mean([o.stage_time_s for o in rows]):.2f} | {share} | {paper_text} |"
            )
    text = "\n".join(lines) + "\n"
    print(text)
    try:
        Path(args.out).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise PlannerError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(f"table written to {args.out}")
    return 0



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.table1", description="the paper's Table 1 protocol")
    p.add_argument("--config", help="YAML config the variants start from (default: the defaults)")
    p.add_argument("--runs", type=int, default=30, help="seeds 0..runs-1 per map and variant (default 30)")
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS), help="map names in maps/ or paths (default: all five)")
    p.add_argument("--stages", type=int, help="stages of each run (default: the config's, 100)")
    p.add_argument("--out", default="bench-table1.md", help="write the table here too (default bench-table1.md)")
    add_engine_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), table1_main, argv)


if __name__ == "__main__":
    sys.exit(main())
