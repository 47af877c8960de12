"""Closed loop against offline on each map, with the same seed and config: coverage of both, serve's
wall time, speed-up, stage gaps, uploads and retries, and the log read back against what was sent.

    python -m benchmarks.serve [--maps circle rectangle nonconvex island] [--config FILE] [--stages N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import bench_main, machine
from decsmu_base.text import plural
from planner.catalogue import DEFAULT_MAPS, resolve_map
from planner.config import load_config
from planner.core.maps import load_map
from planner.study.offline import run_offline

__all__ = ["build_parser", "main", "serve_main"]


def serve_main(args: argparse.Namespace) -> int:
    """Closed loop vs offline on each map, with the same seed and config; throughput; the log read back."""
    import tempfile
    from collections import Counter

    from mission_io.logs import iter_log
    from planner.serve.daemon import resolve_speedup, serve

    # The closed-loop maps: the canonical three and Oahu.
    maps = [m for m in args.maps if m != "malta"] if tuple(args.maps) == DEFAULT_MAPS else args.maps
    base = load_config(args.config, stages=getattr(args, "stages", None))
    print(
        f"serve vs run: {machine()}; {time.strftime('%Y-%m-%d')}; config {args.config or 'defaults'} "
        f"({base.fitness} + {base.optimizer}), seed {base.seed}, {plural(base.n_uavs, 'UAV')}, {plural(base.stages, 'stage')}"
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



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.serve", description="serve against run, map by map")
    p.add_argument("--config", help="YAML config (default: the defaults)")
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS), help="map names or paths (default: all but Malta)")
    p.add_argument("--stages", type=int, help="stages of each run (default: the config's, 100)")
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), serve_main, argv)


if __name__ == "__main__":
    sys.exit(main())
