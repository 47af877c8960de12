"""Serve soak: one long in-process serve (planner.serve.daemon.Daemon) whose resident memory is sampled
every N stages, with the size of each structure that can grow with the run and, with --tracemalloc,
the top growth sites.

    python -m benchmarks.soak --stages 1000          # circle, 4 UAVs, defaults; RSS every 50 stages
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import bench_main, deep_sizeof, machine, rss_bytes
from decsmu_base.text import plural
from planner.catalogue import DEFAULT_MAPS, resolve_map
from planner.config import load_config
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.outputs import check_output_path

__all__ = ["build_parser", "main", "soak_main"]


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

    from planner.serve.daemon import Daemon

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
        f"serve soak: {machine()}; {time.strftime('%Y-%m-%d %H:%M')}; map {mission_map.source}, {plural(cfg.n_uavs, 'UAV')}, "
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
            "vehicles_rss": sum(rss_bytes(pid) for pid in {v.process.pid for v in daemon.fleet.vehicles if v.process}),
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
        swarms = {v.process.pid: v.process for v in daemon.fleet.vehicles if v.process is not None}
        lags = [process.stop().strip() for process in swarms.values()]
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
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description="serve soak: memory over a long run")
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
    return bench_main(build_parser(), soak_main, argv)


if __name__ == "__main__":
    sys.exit(main())
