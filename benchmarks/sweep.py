"""`python -m benchmarks.sweep`: the sweep engine's wall time (BENCHMARKS.md, "Sweep engine and the Fig. 6 sweep").

One small sweep (planner.study.sweep's tasks) run three ways in one process, in turn for ``--repeat``
rounds: in process (``jobs=1``), on the process pool (``--jobs``, default 2) and on a Dask
``distributed.LocalCluster`` of that many single-threaded worker processes (its start-up timed
apart). The rows of all three must be equal but for the planning time (the runs are seeded); the
table gives each way's wall time, and the planning time per stage and per run by H (from the
first in-process round: nothing else shares its process).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks.common import machine
from decsmu_base.text import plural
from planner.config import load_config
from planner.errors import PlannerError
from planner.study.engine import run_tasks
from planner.study.sweep import _parse_ints, build_tasks, run_one


def _results(rows: list[dict[str, str]]) -> list[tuple[str, ...]]:
    return sorted(tuple(v for k, v in r.items() if k != "planning_ms_per_stage") for r in rows)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.sweep", description=__doc__.splitlines()[0])
    p.add_argument("--maps", default="circle", help="comma-separated maps (default circle)")
    p.add_argument("--uavs", default="2,3,4,5", help="fleet sizes (default 2,3,4,5)")
    p.add_argument("--horizon", default="3,7,11,15", help="plan steps H (default 3,7,11,15)")
    p.add_argument("--runs", type=int, default=1, help="seeds per combination (default 1)")
    p.add_argument("--stages", type=int, default=10, help="stages per run (default 10)")
    p.add_argument("--jobs", type=int, default=2, help="pool processes and cluster workers (default 2)")
    p.add_argument("--config", help="YAML config (default: the defaults, with DE)")
    p.add_argument("--repeat", type=int, default=2, help="rounds of the three ways, in turn (default 2)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except PlannerError as exc:
        print(f"planner bench_sweep: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import distributed

    base = load_config(args.config, stages=args.stages, optimizer="de")
    horizons = _parse_ints(args.horizon, "--horizon")
    tasks = build_tasks(args.maps.split(","), _parse_ints(args.uavs, "--uavs"), horizons, args.runs, base)
    print(
        f"sweep engine: {plural(len(tasks), 'run')} ({args.maps}, NU {args.uavs}, H {args.horizon}, "
        f"{plural(args.runs, 'seed')}, {plural(args.stages, 'stage')}, {base.optimizer} + {base.fitness}); {machine()}; "
        f"{time.strftime('%Y-%m-%d %H:%M')}",
        flush=True,
    )
    # The three ways in turn, --repeat rounds: on a shared machine the load drifts, so each way's
    # best and median wall time over the rounds are given, measured side by side.
    walls: dict[str, list[float]] = {}
    same: dict[str, bool] = {}
    serial: list[dict[str, str]] = []
    t0 = time.perf_counter()
    with distributed.LocalCluster(
        n_workers=args.jobs, threads_per_worker=1, processes=True, scheduler_port=0, dashboard_address=":0"
    ) as cluster:
        start_s = time.perf_counter() - t0
        ways = [
            ("in process (`--jobs 1`)", "1", {"jobs": 1}),
            (f"process pool (`--jobs {args.jobs}`)", str(args.jobs), {"jobs": args.jobs}),
            ("Dask LocalCluster (`--scheduler`)", f"{args.jobs} x 1 thread", {"scheduler": cluster.scheduler_address}),
        ]
        for round_no in range(args.repeat):
            for name, _, how in ways:
                t0 = time.perf_counter()
                rows = run_tasks(run_one, tasks, desc=f"round {round_no + 1}, {name.split(' (')[0]}", **how)
                walls.setdefault(name, []).append(time.perf_counter() - t0)
                serial = serial or rows  # the first in-process rows are the reference
                same[name] = same.get(name, True) and _results(rows) == _results(serial)
    print()
    print(f"LocalCluster start-up {start_s:.1f} s (not in its wall times); {args.repeat} rounds")
    print()
    print(
        "| engine | workers | wall s, best | wall s, median | runs per s (best) | rows == in-process rows (but planning time) |"
    )
    print("|---|---|---|---|---|---|")
    for name, workers, _ in ways:
        w = walls[name]
        print(
            f"| {name} | {workers} | {min(w):.1f} | {float(np.median(w)):.1f} | {len(tasks) / min(w):.2f} | "
            f"{'yes' if same[name] else 'NO'} |"
        )
    print()
    print("| H | " + " | ".join(str(h) for h in horizons) + " |")
    print("|---|" + "---|" * len(horizons))
    ms = [np.mean([float(r["planning_ms_per_stage"]) for r in serial if int(r["horizon"]) == h]) for h in horizons]
    print("| planning ms per stage (mean over NU, seeds) | " + " | ".join(f"{m:.1f}" for m in ms) + " |")
    print(
        f"| planning s per run ({plural(args.stages, 'stage')}) | "
        + " | ".join(f"{m * args.stages / 1000:.2f}" for m in ms)
        + " |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
