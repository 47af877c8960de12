"""`planner bench`: the paper's Table 1 protocol, and (--speed) timing, memory and scaling.

`python -m planner.bench --serve-soak --stages 1000` (`soak_main`): one long in-process serve
(planner.daemon.Daemon) whose resident memory is sampled every N stages, with the size of each
structure that can grow with the run and, with --tracemalloc, the top growth sites.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.text import plural
from planner.config import PlannerConfig, load_config
from planner.errors import PlannerError
from planner.maps import load_map
from planner.offline import run_offline
from planner.outputs import check_output_path
from planner.progress import progress

__all__ = ["PAPER_TABLE1", "VARIANTS", "main", "soak_main", "speed_main", "table1_main"]

# The canonical maps live in the top-level maps/ of a source checkout; a wheel carries the same files
# as the package planner.canonical_maps (pyproject: package-dir maps it onto maps/).
_SOURCE_MAPS_DIR = Path(__file__).resolve().parent.parent / "maps"
MAPS_PACKAGE = "planner.canonical_maps"


def maps_dir() -> Path:
    """The folder of the canonical maps: the source tree's maps/ when this is a checkout, else the
    installed package data (importlib.resources)."""
    if (_SOURCE_MAPS_DIR / "circle.yaml").is_file():
        return _SOURCE_MAPS_DIR
    from importlib.resources import files

    try:
        return Path(str(files(MAPS_PACKAGE)))
    except ModuleNotFoundError:  # neither a checkout nor an installed package: the error names the folder
        return _SOURCE_MAPS_DIR


MAPS_DIR = maps_dir()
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


def _machine() -> str:
    return f"{os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}"


def serve_bench_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The options every serve benchmark (bench_flood, bench_live) shares: map, stages, UAVs, seed."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--map", default="circle", help="map name in maps/ or a path (default circle)")
    p.add_argument("--stages", type=int, default=40, help="stages per run (default 40)")
    p.add_argument("--uavs", type=int, default=4, dest="n_uavs", help="vehicles (default 4)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    return p


def serve_figures(result: Any, cpu_s: float, wall_s: float) -> dict[str, Any]:
    """One serve run's figures for a benchmark table: CPU and wall time, coverage, gaps, uploads."""
    return {
        "cpu_s": cpu_s,
        "wall_s": wall_s,
        "coverage": result.coverage,
        "gap_median_s": float(np.median(result.gaps_s)) if result.gaps_s else 0.0,
        "gap_max_s": float(np.max(result.gaps_s)) if result.gaps_s else 0.0,
        "uploads": result.uploads,
        "failed": result.upload_failures,
        "stages": len(result.coverage_per_stage),
    }


def table1_main(args: argparse.Namespace) -> int:
    from planner.engine import check_jobs, check_scheduler, run_tasks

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
        f"{where}; {_machine()}; {time.strftime('%Y-%m-%d')}; wall {wall_s:.0f} s"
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
    base = load_config(args.config, stages=getattr(args, "stages", None))
    print(
        f"serve vs run: {_machine()}; {time.strftime('%Y-%m-%d')}; config {args.config or 'defaults'} "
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


SPEED_HORIZONS = tuple(range(3, 16))  # exact stops at EXACT_MAX_HORIZON_STEPS; DE goes on to 15
SPEED_FLEETS = (2, 4, 8, 16, 32)


def speed_main(args: argparse.Namespace) -> int:
    """The tables of BENCHMARKS.md Sec. 2, printed as they stand there (markdown). ``--stages N``
    sets the stages of every measurement (default 100, the growth tables 30): a small N is a
    quick check of the command, not a measurement."""
    from planner.config import EXACT_MAX_HORIZON_STEPS

    stages_arg = getattr(args, "stages", None)
    if stages_arg is not None and stages_arg < 1:
        raise PlannerError(f"--stages {stages_arg}: must be >= 1")
    stages, growth_stages = (stages_arg, stages_arg) if stages_arg else (100, 30)
    circle = resolve_map("circle")
    island = resolve_map("island")
    print(f"speed: {_machine()}; {time.strftime('%Y-%m-%d')}; one process")
    print(
        f"stage = planning all 4 UAVs once (NP=100, T=100, H=7), circle map, paper-protocol starts, "
        f"{plural(stages, 'stage')}, seed 0"
    )
    table = ["| figure | measured | target |", "|---|---|---|"]
    targets = {("exact", f): "<= 3 ms" for f in ("guided", "territory")} | {("de", "guided"): "<= 15 ms"}
    name = {"exact": "exact", "de": "DE"}
    # One step of the bar per measurement; each table is printed (through bar.write) when it is complete.
    total = 6 + 2 + 2 + len(SPEED_HORIZONS) + len(SPEED_FLEETS)
    with progress(total, desc="bench --speed", unit="measurement") as bar:
        for optimizer in ("exact", "de"):
            for fitness in ("territory", "guided", "paper"):
                bar.set_postfix_str(f"stage time, {optimizer} {fitness}")
                ms = _median_stage_ms(circle, 4, stages, optimizer=optimizer, fitness=fitness)
                target = targets.get((optimizer, fitness))
                table.append(
                    f"| median stage time, {name[optimizer]}, {fitness} | {ms:.2f} ms | "
                    + (f"{target} |" if target else "|")
                )
                bar.update(1)
        for optimizer in ("exact", "de"):
            bar.set_postfix_str(f"whole run, island, {optimizer}")
            cfg = PlannerConfig(optimizer=optimizer, stages=stages)
            island_map = load_map(island)
            mission, starts = island_map.mission, island_map.start_array(4)
            t0 = time.perf_counter()
            run_offline(mission, starts, cfg)
            table.append(
                f"| whole {stages}-stage run (island, {name[optimizer]}, in process) | {time.perf_counter() - t0:.2f} s | "
                + ("<= 2 s |" if optimizer == "exact" else "|")
            )
            bar.update(1)
        for optimizer in ("exact", "de"):
            bar.set_postfix_str(f"planner run, island, {optimizer}")
            t0 = time.perf_counter()
            command = [sys.executable, "-m", "planner.cli", "run", "--map", str(island), "--optimizer", optimizer, "-q"]
            proc = subprocess.Popen(
                command + ([] if stages_arg is None else ["--stages", str(stages)]),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak, not the max over all children
            proc.returncode = os.waitstatus_to_exitcode(status)
            wall = time.perf_counter() - t0
            peak_mb = usage.ru_maxrss / 1024.0
            if proc.returncode:
                raise PlannerError(f"planner run --optimizer {optimizer} failed with exit code {proc.returncode}")
            what = (
                "`planner run --map maps/island.png` (exact), wall incl. start-up"
                if optimizer == "exact"
                else "`planner run --map maps/island.png --optimizer de`"
            )
            table.append(f"| {what} | {wall:.2f} s, peak RSS {peak_mb:.0f} MB | <= 200 MB |")
            bar.update(1)
        bar.write("\n".join(["", *table, ""]))
        exact_row, de_row = [], []
        for horizon in SPEED_HORIZONS:
            bar.set_postfix_str(f"H={horizon}")
            exact_row.append(
                f"{_median_stage_ms(circle, 4, growth_stages, horizon_steps=horizon, optimizer='exact'):.2f}"
                if horizon <= EXACT_MAX_HORIZON_STEPS
                else "-"
            )
            de_row.append(f"{_median_stage_ms(circle, 4, growth_stages, horizon_steps=horizon, optimizer='de'):.2f}")
            bar.update(1)
        bar.write(
            "\n".join(
                [
                    f"Growth with H (4 UAVs, circle, {plural(growth_stages, 'stage')}, median ms per stage):",
                    "",
                    "| H | " + " | ".join(str(h) for h in SPEED_HORIZONS) + " |",
                    "|---|" + "---|" * len(SPEED_HORIZONS),
                    "| exact | " + " | ".join(exact_row) + " |",
                    "| DE | " + " | ".join(de_row) + " |",
                    "",
                ]
            )
        )
        exact_row, de_row = [], []
        for n in SPEED_FLEETS:
            bar.set_postfix_str(f"NU={n}")
            exact_row.append(f"{_median_stage_ms(circle, n, growth_stages, optimizer='exact'):.2f}")
            de_row.append(f"{_median_stage_ms(circle, n, growth_stages, optimizer='de'):.2f}")
            bar.update(1)
        bar.write(
            "\n".join(
                [
                    f"Growth with the number of UAVs (H = 7, circle, {plural(growth_stages, 'stage')}; starts: the map's "
                    "first NU when NU <= 4, else NU border starts, corners first):",
                    "",
                    "| NU | " + " | ".join(str(n) for n in SPEED_FLEETS) + " |",
                    "|---|" + "---|" * len(SPEED_FLEETS),
                    "| exact, ms | " + " | ".join(exact_row) + " |",
                    "| DE, ms | " + " | ".join(de_row) + " |",
                ]
            )
        )
    return 0


# --- serve soak: memory over a long run ------------------------------------------------------


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process (VmRSS of /proc/PID/status); 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def deep_sizeof(obj: object, _seen: set[int] | None = None) -> int:
    """Bytes held by `obj` and everything it references through containers, dataclasses, slots and
    instance dicts (numpy arrays by nbytes); shared objects are counted once. Classes, modules and
    functions are not followed."""
    import dataclasses
    import types
    from array import array

    seen = set() if _seen is None else _seen
    field_names: dict[type, tuple[str, ...]] = {}
    total = 0
    stack = [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen or isinstance(o, (type, types.ModuleType, types.FunctionType, types.MethodType)):
            continue
        seen.add(id(o))
        names = field_names.get(type(o)) if dataclasses.is_dataclass(o) else None
        if names is None and dataclasses.is_dataclass(o):
            names = field_names[type(o)] = tuple(f.name for f in dataclasses.fields(type(o)))
        if names is not None and not hasattr(type(o), "__slots__"):
            # getsizeof (3.11+) would materialise its instance dict: its header and inline values instead
            total += type(o).__basicsize__ + 8 * len(names) + 16
        else:
            total += sys.getsizeof(o, 0)
        if isinstance(o, np.ndarray):  # getsizeof of an array that owns its data includes it
            continue
        if isinstance(o, (str, bytes, bytearray, int, float, bool, complex, array, memoryview)) or o is None:
            continue
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif names is not None:  # by field: reading __dict__ would materialise it (3.11+)
            stack.extend(getattr(o, name) for name in names)
        else:
            d = getattr(o, "__dict__", None)
            if isinstance(d, dict):
                stack.append(d)
            for klass in type(o).__mro__:
                for slot in getattr(klass, "__slots__", ()):
                    if hasattr(o, slot):
                        stack.append(getattr(o, slot))
    return total


def _soak_structures(daemon: Any) -> dict[str, tuple[int, int]]:
    """name -> (items, bytes) of every structure of a running serve that may grow with the run."""
    rec = daemon.recorder
    writer = rec._writer
    # mcap keeps these private (name-mangled); another mcap version may not have them: then they are skipped
    w = lambda name: getattr(writer, f"_Writer__{name}", None)  # noqa: E731
    sched = daemon.scheduler
    out: dict[str, tuple[int, int]] = {}

    def put(name: str, obj: object, items: int | None = None) -> None:
        out[name] = (len(obj) if items is None else items, deep_sizeof(obj))  # type: ignore[arg-type]

    if w("chunk_indices") is not None:
        put("mcap Writer chunk indexes", w("chunk_indices"))
    stats = w("statistics")
    if stats is not None:
        put("mcap Writer statistics (per-channel counts)", stats, len(stats.channel_message_counts))
    if w("channels") is not None and w("schemas") is not None:
        put("mcap Writer channels + schemas", [w("channels"), w("schemas")], len(w("channels")) + len(w("schemas")))
    if w("attachment_indexes") is not None and w("metadata_indexes") is not None:
        put(
            "mcap Writer attachment/metadata indexes",
            [w("attachment_indexes"), w("metadata_indexes")],
            len(w("attachment_indexes")) + len(w("metadata_indexes")),
        )
    builder = w("chunk_builder")
    if builder is not None:
        put("mcap open chunk (ChunkBuilder)", builder, builder.num_messages)
    put(
        "recorder per-topic counts + channel maps",
        [rec._counts, rec._mavlink_channels, rec._topic_channels, rec._schema_ids],
        len(rec._counts) + len(rec._mavlink_channels) + len(rec._topic_channels),
    )
    put("result.frames Counter", daemon.result.frames)
    put(
        "result.coverage_per_stage + planning_time",
        [daemon.result.coverage_per_stage, daemon.result.planning_time_per_stage_s],
        len(daemon.result.coverage_per_stage),
    )
    put(
        "uplinks sent_paths", [up.sent_paths for up in daemon.uplinks], sum(len(up.sent_paths) for up in daemon.uplinks)
    )
    if sched is not None:
        put("scheduler.stages (StageRecord)", sched.stages)
        put("scheduler.upload_latency_s", sched.upload_latency_s)
        put("scheduler.gaps_s", sched.gaps_s)
        put(
            "scheduler tracks (array of positions)",
            [v.track for v in sched.vehicles],
            sum(len(v.track) // 2 for v in sched.vehicles),
        )
        put(
            "scheduler stage_ends + _stage_plan_time",
            [[v.stage_ends for v in sched.vehicles], sched._stage_plan_time],
            sum(len(v.stage_ends) for v in sched.vehicles) + len(sched._stage_plan_time),
        )
    return out


def soak_main(args: argparse.Namespace) -> int:
    """One long serve in process: RSS every `every` stages, growth after warm-up, what grows."""
    import gc
    import tempfile
    import tracemalloc

    from planner.daemon import Daemon

    map_arg = getattr(args, "map", None)
    if map_arg is None:
        maps = getattr(args, "maps", None)
        map_arg = "circle" if not maps or tuple(maps) == DEFAULT_MAPS else maps[0]
    stages = getattr(args, "stages", None) or 1000
    every = getattr(args, "every", None) or 50
    warmup = getattr(args, "warmup", None)
    warmup = 100 if warmup is None else warmup
    use_tracemalloc = bool(getattr(args, "tracemalloc", False))
    frames = getattr(args, "tracemalloc_frames", None) or 1
    if every < 1 or stages < 1 or not 0 <= warmup < stages:
        raise PlannerError(
            f"--every {every}, --stages {stages}, --warmup {warmup}: need every >= 1, 0 <= warmup < stages"
        )
    cfg = load_config(
        getattr(args, "config", None),
        stages=stages,
        n_uavs=getattr(args, "n_uavs", None),
        seed=getattr(args, "seed", None),
    )
    cfg = cfg.replace(speedup=getattr(args, "speedup", None))
    mission_map = load_map(resolve_map(map_arg))
    json_out = getattr(args, "json", None)
    if json_out:
        check_output_path(json_out, option="--json")
    print(
        f"serve soak: {_machine()}; {time.strftime('%Y-%m-%d %H:%M')}; map {mission_map.source}, {plural(cfg.n_uavs, 'UAV')}, "
        f"{plural(cfg.stages, 'stage')}, config {getattr(args, 'config', None) or 'defaults'} ({cfg.fitness} + {cfg.optimizer}), "
        f"seed {cfg.seed}; RSS every {plural(every, 'stage')}; growth from stage {warmup}"
        + (f"; speed-up {cfg.speedup:g}" if cfg.speedup is not None else "")
        + (
            f"; tracemalloc from stage {warmup} ({frames} frame(s): slower, and its traces add to RSS)"
            if use_tracemalloc
            else ""
        ),
        flush=True,
    )
    samples: list[dict[str, Any]] = []
    snapshots: dict[str, Any] = {}
    holder: dict[str, Any] = {}
    t0 = time.perf_counter()

    def sample(stage: int) -> None:
        daemon = holder["daemon"]
        row: dict[str, Any] = {
            "stage": stage,
            "wall_s": time.perf_counter() - t0,
            "rss": rss_bytes(),
            "vehicles_rss": sum(rss_bytes(v.process.pid) for v in daemon.fleet.vehicles if v.process is not None),
            "gc_objects": len(gc.get_objects()),
            "log_messages": daemon.recorder.message_count,
            "structures": _soak_structures(daemon),
        }
        if tracemalloc.is_tracing():
            row["traced"] = tracemalloc.get_traced_memory()[0]
        samples.append(row)
        grow = (row["rss"] - samples[0]["rss"]) / 2**20
        print(
            f"  stage {stage:5d}  {row['wall_s']:7.1f} s  RSS {row['rss'] / 2**20:7.1f} MB ({grow:+6.1f})  "
            f"{row['log_messages']:8d} log messages",
            file=sys.stderr,
            flush=True,
        )

    def on_status(text: str, stage: int) -> None:
        if stage % every == 0 or stage == warmup or stage == cfg.stages:
            sample(stage)
        if stage == warmup and use_tracemalloc and "warmup" not in snapshots:
            # Traced from the warm-up on: what is still allocated at the end was allocated after it.
            tracemalloc.start(frames)
            snapshots["warmup"] = tracemalloc.take_snapshot()
        if stage == cfg.stages and use_tracemalloc:
            snapshots["end"] = tracemalloc.take_snapshot()

    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        log_path = Path(getattr(args, "log", None) or Path(tmp) / f"{mission_map.name}-soak.mcap")
        daemon = Daemon(mission_map, cfg, log_path=log_path, on_status=on_status, on_message=lambda _t: None)
        holder["daemon"] = daemon
        result = daemon.run()
        wall = time.perf_counter() - t0
        log_mb = log_path.stat().st_size / 2**20 if log_path.exists() else 0.0
        lags = [v.process.stop().strip() for v in daemon.fleet.vehicles if v.process is not None]
    if use_tracemalloc:
        tracemalloc.stop()
    if not samples:
        raise PlannerError("the run ended before its first sample")
    print(
        f"finished {len(result.coverage_per_stage)} of {plural(cfg.stages, 'stage')} in {wall:.0f} s wall, coverage "
        f"{100 * result.coverage:.2f} %, {plural(result.uploads, 'upload')}, log {log_mb:.1f} MB"
        + (" (interrupted)" if result.interrupted else "")
    )
    for text in lags:
        for line in text.splitlines():
            if "stopped after" in line:
                print(f"  {line}")
    print()
    base = next((s for s in samples if s["stage"] == warmup), samples[0])
    last = samples[-1]
    print(
        "| stage | wall s | planner RSS MB | growth MB (from first sample) | growth MB (from stage %d) | vehicles RSS MB | gc objects | log messages |"
        % base["stage"]
    )
    print("|---|---|---|---|---|---|---|---|")
    for s in samples:
        print(
            f"| {s['stage']} | {s['wall_s']:.0f} | {s['rss'] / 2**20:.1f} | {(s['rss'] - samples[0]['rss']) / 2**20:+.1f} | "
            f"{(s['rss'] - base['rss']) / 2**20:+.1f} | {s['vehicles_rss'] / 2**20:.1f} | {s['gc_objects']} | {s['log_messages']} |"
        )
    span_stages = max(1, last["stage"] - base["stage"])
    span_s = max(1e-9, last["wall_s"] - base["wall_s"])
    growth = last["rss"] - base["rss"]
    print()
    print(
        f"RSS growth stage {base['stage']} -> {last['stage']}: {growth / 2**20:+.2f} MB over {plural(span_stages, 'stage')}, "
        f"{span_s:.0f} s wall: {growth / 1024 / span_s:+.1f} KB/s, {growth / 2**20 * 1000 / span_stages:+.2f} MB per 1000 stages"
    )
    if "traced" in last:  # traced from the warm-up on: still allocated at the end, allocated after it
        traced = last["traced"]
        print(
            f"tracemalloc: {traced / 2**20:+.2f} MB allocated after stage {base['stage']} and still held at the end "
            f"({traced / 2**20 * 1000 / span_stages:+.2f} MB per 1000 stages)"
        )
    print()
    print(
        f"| structure | items at stage {base['stage']} | items at {last['stage']} | KB at {base['stage']} | KB at {last['stage']} | growth KB | MB per 1000 stages |"
    )
    print("|---|---|---|---|---|---|---|")
    rows = []
    for name, (n_end, b_end) in last["structures"].items():
        n_base, b_base = base["structures"].get(name, (0, 0))
        rows.append((b_end - b_base, name, n_base, n_end, b_base, b_end))
    for db, name, n_base, n_end, b_base, b_end in sorted(rows, reverse=True):
        print(
            f"| {name} | {n_base} | {n_end} | {b_base / 1024:.1f} | {b_end / 1024:.1f} | {db / 1024:+.1f} | "
            f"{db / 2**20 * 1000 / span_stages:+.3f} |"
        )
    counted = sum(r[0] for r in rows)
    for name, db in (("all of the above", counted), ("RSS growth not in the above", growth - counted)):
        print(f"| {name} | | | | | {db / 1024:+.1f} | {db / 2**20 * 1000 / span_stages:+.3f} |")
    if "warmup" in snapshots and "end" in snapshots:
        filters = [
            tracemalloc.Filter(False, tracemalloc.__file__),
            tracemalloc.Filter(False, "<frozen importlib._bootstrap*"),
        ]
        before = snapshots["warmup"].filter_traces(filters)
        after = snapshots["end"].filter_traces(filters)
        print()
        if frames > 1:
            print(
                f"tracemalloc: top 10 growth sites, stage {warmup} -> {cfg.stages} (innermost frame first, then its callers)"
            )
            for stat in after.compare_to(before, "traceback")[:10]:
                frames_text = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in reversed(stat.traceback))
                print(f"  {stat.size_diff / 1024:+10.1f} KB {stat.count_diff:+8d} blocks  {frames_text}")
            print()
        print("tracemalloc: top 10 growth lines (all callers together)")
        for stat in after.compare_to(before, "lineno")[:10]:
            frame = stat.traceback[0]
            print(f"  {stat.size_diff / 1024:+10.1f} KB {stat.count_diff:+8d} blocks  {frame.filename}:{frame.lineno}")
    if json_out:
        import json

        Path(json_out).write_text(
            json.dumps({"samples": samples, "wall_s": wall, "coverage": result.coverage}, indent=1)
        )
        print(f"samples written to {json_out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """`python -m planner.bench --serve-soak ...` (until `planner bench` has the flag)."""
    p = argparse.ArgumentParser(prog="python -m planner.bench", description="serve soak: memory over a long run")
    p.add_argument("--serve-soak", action="store_true", required=True, help="run the soak benchmark")
    p.add_argument("--map", default="circle", help="map name in maps/ or a path (default circle)")
    p.add_argument("--config", help="YAML config (default: the defaults)")
    p.add_argument("--stages", type=int, default=1000, help="stages to fly (default 1000)")
    p.add_argument("--uavs", type=int, dest="n_uavs")
    p.add_argument("--seed", type=int)
    p.add_argument("--every", type=int, default=50, help="sample RSS every N stages (default 50)")
    p.add_argument("--warmup", type=int, default=100, help="growth is measured from this stage (default 100)")
    p.add_argument("--tracemalloc", action="store_true", help="also trace allocations: top 10 growth sites (slower)")
    p.add_argument(
        "--tracemalloc-frames",
        type=int,
        default=1,
        help="frames kept per allocation (default 1; at the default speed-up 4 frames slow the planner until its "
        "uploads time out: add --speedup 40 for deeper tracebacks)",
    )
    p.add_argument("--speedup", type=float, help="simulated / wall time (default: serve's, a cell of flight in 50 ms)")
    p.add_argument("--log", help="keep the MCAP log here (default: a temporary file, deleted)")
    p.add_argument("--json", help="write the samples to this JSON file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return soak_main(args)
    except PlannerError as exc:
        print(f"planner bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
