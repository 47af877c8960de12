"""`planner bench`: the paper's Table 1 protocol, and (--speed) timing, memory and scaling.

Table 1 protocol (DECSMU.md Sec. 7): seeds 0..runs-1 per map and variant, coverage after 100
stages: mean, std, best; mean planning time per stage; the share of UAV-stages where DE's path
scored as the exact optimum. Canonical maps use the paper-protocol starts in their files; the
islands use their corner starts.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from planner.config import PlannerConfig, load_config
from planner.errors import PlannerError
from planner.maps import load_map
from planner.offline import run_offline
from planner.outputs import check_output_path

__all__ = ["PAPER_TABLE1", "VARIANTS", "speed_main", "table1_main"]

MAPS_DIR = Path(__file__).resolve().parent.parent / "maps"
DEFAULT_MAPS = ("circle", "rectangle", "nonconvex", "island", "malta")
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


def resolve_map(name: str) -> Path:
    """A name of maps/ ('circle', 'island') or a path."""
    path = Path(name)
    if path.exists():
        return path
    for suffix in (".png", ".yaml"):  # a PNG's georeference sidecar is a .yaml of the same stem
        candidate = MAPS_DIR / f"{name}{suffix}"
        if candidate.exists():
            return candidate
    raise PlannerError(f"map {name!r}: not a file and not a map in {MAPS_DIR}")


@dataclass(frozen=True)
class _Outcome:
    map_name: str
    variant: str
    seed: int
    coverage: float
    stage_time_s: float
    de_optimum: int
    de_checked: int


def _one_run(task: tuple[str, str, int, PlannerConfig]) -> _Outcome:
    map_name, variant, seed, base = task
    path = resolve_map(map_name)
    cfg = base.replace(seed=seed, **VARIANTS[variant])
    mission_map = load_map(path)
    result = run_offline(mission_map.mission, mission_map.start_array(cfg.n_uavs), cfg)
    return _Outcome(
        map_name,
        variant,
        seed,
        result.coverage,
        float(np.mean(result.planning_time_per_stage_s)),
        result.de_optimum_stages,
        result.de_checked_stages,
    )


def _machine() -> str:
    return f"{os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}"


def table1_main(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise PlannerError(f"--runs {args.runs} must be >= 1")
    if args.jobs < 0:
        raise PlannerError(f"--jobs {args.jobs} must be >= 1 (0: every core)")
    check_output_path(args.out, option="--out")
    for name in args.maps:
        resolve_map(name)
    jobs = args.jobs or os.cpu_count() or 1
    base = load_config(args.config)
    tasks = [(m, v, seed, base) for m in args.maps for v in VARIANTS for seed in range(args.runs)]
    outcomes: list[_Outcome] = []
    started = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for outcome in tqdm(
            pool.map(_one_run, tasks, chunksize=2), total=len(tasks), desc="bench", unit="run", file=sys.stderr
        ):
            outcomes.append(outcome)
    wall_s = time.perf_counter() - started
    lines = [
        f"Table 1 protocol: {args.runs} runs (seeds 0-{args.runs - 1}) x {base.stages} stages, {base.n_uavs} UAVs, "
        f"NP={base.population_size}, T={base.generations}, H={base.horizon_steps}; "
        f"{jobs} worker processes; {_machine()}; {time.strftime('%Y-%m-%d')}; wall {wall_s:.0f} s"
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


def _median_stage_ms(map_path: Path, n_uavs: int, stages: int, **cfg_keys) -> float:
    cfg = PlannerConfig(n_uavs=n_uavs, stages=stages, **cfg_keys)
    mission_map = load_map(map_path)
    result = run_offline(mission_map.mission, mission_map.start_array(n_uavs), cfg)
    return 1000.0 * float(np.median(result.planning_time_per_stage_s))


def serve_main(args: argparse.Namespace) -> int:
    """Closed loop vs offline on each map, with the same seed and config; throughput; the log read back."""
    import tempfile
    from collections import Counter

    from mission_io.logs import iter_log
    from planner.daemon import resolve_speedup, serve

    # The closed-loop maps: the canonical three and Oahu.
    maps = [m for m in args.maps if m != "malta"] if tuple(args.maps) == DEFAULT_MAPS else args.maps
    base = load_config(args.config)
    print(
        f"serve vs run: {_machine()}; {time.strftime('%Y-%m-%d')}; config {args.config or 'defaults'} "
        f"({base.fitness} + {base.optimizer}), seed {base.seed}, {base.n_uavs} UAVs, {base.stages} stages"
    )
    print(
        "| map | run coverage % | serve coverage % | diff (points) | serve wall s | speed-up | stage gap median / max s (sim) | uploads | retries | log messages | log == sent+received |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in maps:
        path = resolve_map(name)
        mission_map = load_map(path)
        cfg = base
        offline = run_offline(mission_map.mission, mission_map.start_array(cfg.n_uavs), cfg)
        with tempfile.TemporaryDirectory() as tmp:
            log_path = Path(tmp) / f"{name}.mcap"
            t0 = time.perf_counter()
            result = serve(mission_map, cfg, log_path=log_path)
            wall = time.perf_counter() - t0
            log = iter_log(log_path)
            counts = Counter(m.topic for m in log)
            speedup = resolve_speedup(cfg, mission_map.georef.cell_size_m)
        mavlink = {t: n for t, n in counts.items() if t.startswith("/mavlink/")}
        same = mavlink == dict(result.frames) and log.complete
        gaps = np.asarray(result.gaps_s or [0.0])
        print(
            f"| {name} | {100 * offline.coverage:.2f} | {100 * result.coverage:.2f} | {100 * (result.coverage - offline.coverage):+.2f} | "
            f"{wall:.1f} | {speedup:.0f} | {np.median(gaps):.2f} / {gaps.max():.2f} | {result.uploads} | {result.upload_retries} | "
            f"{sum(counts.values())} ({sum(counts.values()) / wall:.0f}/s) | {'yes' if same else 'NO'} |",
            flush=True,
        )
    return 0


def speed_main(args: argparse.Namespace) -> int:
    circle = resolve_map("circle")
    island = resolve_map("island")
    print(f"speed: {_machine()}; {time.strftime('%Y-%m-%d')}; one process")
    print(
        "stage = planning all 4 UAVs once (NP=100, T=100, H=7), circle map, paper-protocol starts, 100 stages, seed 0"
    )
    for optimizer in ("exact", "de"):
        for fitness in ("guided", "paper"):
            print(
                f"  median stage time {optimizer:5s} {fitness:6s}: {_median_stage_ms(circle, 4, 100, optimizer=optimizer, fitness=fitness):7.2f} ms"
            )
    for optimizer in ("exact", "de"):
        cfg = PlannerConfig(optimizer=optimizer)
        island_map = load_map(island)
        mission, starts = island_map.mission, island_map.start_array(4)
        t0 = time.perf_counter()
        run_offline(mission, starts, cfg)
        print(f"  whole 100-stage run, island, {optimizer:5s} guided: {time.perf_counter() - t0:6.2f} s (in process)")
    for optimizer in ("exact", "de"):
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-m", "planner.cli", "run", "--map", str(island), "--optimizer", optimizer, "-q"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak, not the max over all children
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        peak_mb = usage.ru_maxrss / 1024.0
        if proc.returncode:
            raise PlannerError(f"planner run --optimizer {optimizer} failed with exit code {proc.returncode}")
        print(
            f"  `planner run --map maps/island.png --optimizer {optimizer}`: {wall:.2f} s wall including start-up, peak RSS {peak_mb:.0f} MB"
        )
    print("growth with H (4 UAVs, circle, 30 stages), median stage ms:")
    for horizon in range(3, 12):
        exact = (
            f"{_median_stage_ms(circle, 4, 30, horizon_steps=horizon, optimizer='exact'):8.2f}"
            if horizon <= 9
            else "       -"
        )
        de = _median_stage_ms(circle, 4, 30, horizon_steps=horizon, optimizer="de")
        print(f"  H={horizon:2d}  exact {exact}   de {de:8.2f}")
    print("growth with the number of UAVs (H=7, circle, corner starts beyond 4, 30 stages), median stage ms:")
    for n in (2, 4, 8, 16, 32):
        exact = _median_stage_ms(circle, n, 30, optimizer="exact")
        de = _median_stage_ms(circle, n, 30, optimizer="de")
        print(f"  NU={n:2d}  exact {exact:8.2f}   de {de:8.2f}")
    return 0
