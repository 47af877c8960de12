"""`python -m planner.bench_sweep`: the sweep engine's wall time (BENCHMARKS.md Sec. 15).

One small sweep (planner.sweep's tasks) run three ways in one process, one after another: in
process (``jobs=1``), on the process pool (``--jobs``, default 2) and on a Dask
``distributed.LocalCluster`` of that many single-threaded worker processes (its start-up timed
apart). The rows of all three must be equal but for the planning time (the runs are seeded); the
table gives each way's wall time, and the planning time per stage and per run by H (from the
in-process runs: nothing else shares their process).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from planner.bench import _machine
from planner.config import load_config
from planner.engine import run_tasks
from planner.errors import PlannerError
from planner.sweep import _parse_ints, build_tasks, run_one


def _results(rows: list[dict[str, str]]) -> list[tuple[str, ...]]:
    return sorted(tuple(v for k, v in r.items() if k != "planning_ms_per_stage") for r in rows)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m planner.bench_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--maps", default="circle", help="comma-separated maps (default circle)")
    p.add_argument("--uavs", default="2,3,4,5", help="fleet sizes (default 2,3,4,5)")
    p.add_argument("--horizon", default="3,7,11,15", help="plan steps H (default 3,7,11,15)")
    p.add_argument("--runs", type=int, default=2, help="seeds per combination (default 2)")
    p.add_argument("--stages", type=int, default=10, help="stages per run (default 10)")
    p.add_argument("--jobs", type=int, default=2, help="pool processes and cluster workers (default 2)")
    p.add_argument("--config", help="YAML config (default: the defaults, with DE)")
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
        f"sweep engine: {len(tasks)} runs ({args.maps}, NU {args.uavs}, H {args.horizon}, {args.runs} seeds, "
        f"{args.stages} stages, {base.optimizer} + {base.fitness}); {_machine()}; {time.strftime('%Y-%m-%d %H:%M')}",
        flush=True,
    )
    timings = []
    t0 = time.perf_counter()
    serial = run_tasks(run_one, tasks, jobs=1, desc="jobs=1")
    timings.append(("in process (`--jobs 1`)", "1", time.perf_counter() - t0, serial))
    t0 = time.perf_counter()
    pool = run_tasks(run_one, tasks, jobs=args.jobs, desc=f"jobs={args.jobs}")
    timings.append((f"process pool (`--jobs {args.jobs}`)", str(args.jobs), time.perf_counter() - t0, pool))
    t0 = time.perf_counter()
    with distributed.LocalCluster(
        n_workers=args.jobs, threads_per_worker=1, processes=True, scheduler_port=0, dashboard_address=None
    ) as cluster:
        start_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        dask = run_tasks(run_one, tasks, scheduler=cluster.scheduler_address, desc="dask")
        timings.append(
            (
                f"Dask LocalCluster (`--scheduler`; start-up {start_s:.1f} s apart)",
                f"{args.jobs} x 1 thread",
                time.perf_counter() - t0,
                dask,
            )
        )
    print()
    print("| engine | workers | wall s | runs per s | rows == in-process rows (but planning time) |")
    print("|---|---|---|---|---|")
    for name, workers, wall, rows in timings:
        same = "yes" if _results(rows) == _results(serial) else "NO"
        print(f"| {name} | {workers} | {wall:.1f} | {len(rows) / wall:.2f} | {same} |")
    print()
    print("| H | " + " | ".join(str(h) for h in horizons) + " |")
    print("|---|" + "---|" * len(horizons))
    ms = [np.mean([float(r["planning_ms_per_stage"]) for r in serial if int(r["horizon"]) == h]) for h in horizons]
    print("| planning ms per stage (mean over NU, seeds) | " + " | ".join(f"{m:.1f}" for m in ms) + " |")
    print(
        f"| planning s per run ({args.stages} stages) | "
        + " | ".join(f"{m * args.stages / 1000:.2f}" for m in ms)
        + " |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
