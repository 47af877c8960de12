"""`planner serve` over lossy links: loss 0 / 10 / 30 % x vehicle kind, one markdown table.

    python -m benchmarks.links [--stages 10] [--uavs 2] [--map maps/island.png]
        [--loss 0,0.1,0.3] [--kinds sim_vehicle,mavsdk] [--item-timeout-s 0.6] [--seed 1]
        [--max-wall-s 300]

Each run starts --uavs vehicles of one kind (sim_vehicle, or the MAVSDK 4.1 test vehicle of
testing/mavsdk_vehicle.py) at the map's default starts, puts one `mission_io.proxy.LossyProxy`
in front of each (the same seeded drop probability both ways; a clean proxy at 0 %), and runs
``planner.serve.daemon.serve(..., vehicle_urls=[proxy.url, ...])`` for --stages stages. The mission
protocol's step timeout is --item-timeout-s for both kinds (sim_vehicle re-requests at it too):
MAVSDK's receiver re-requests every 0.5 s and a sender faster than that starves it, hence 0.6 s.
A run that does not finish within --max-wall-s is interrupted (the table says how many stages
it completed).

Columns: uploads (completed), retries (re-sent protocol messages), failures (uploads that
failed and were re-planned), stage gaps in simulated seconds (a vehicle waiting at the end of
its mission for the next one; median and max), coverage, wall time, and the datagrams the
proxies dropped. The speed-up is serve's default for the map (one cell of flight in 50 ms of
wall time, at most 1000).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np

from decsmu_base.headings import heading_to_compass_deg
from mission_io.proxy import Impairment, LossyProxy
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.daemon import resolve_speedup, serve
from planner.serve.fleet import sim_vehicle_args
from sim_vehicle.launch import spawn_vehicle
from testing.mavsdk_vehicle import ROOT, spawn_mavsdk_vehicle

PROG = "benchmarks.links"
KINDS = ("sim_vehicle", "mavsdk")


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _start(kind, sysid, start, georef, cfg, speedup, item_timeout_s):
    lat, lon = georef.cell_to_latlon(start.col, start.row)
    heading = heading_to_compass_deg(start.heading)
    common = sim_vehicle_args(cfg, georef, speedup) + ["--wait-for-gcs", "--exit-with-parent"]
    if kind == "mavsdk":
        return spawn_mavsdk_vehicle(
            sysid=sysid, lat_deg=lat, lon_deg=lon, heading_deg=heading, speedup=speedup, extra_args=common
        )
    extra = common + ["--attitude-rate-hz", "0", "--mission-item-timeout-s", repr(item_timeout_s)]
    return spawn_vehicle(
        sysid=sysid,
        lat_deg=lat,
        lon_deg=lon,
        heading_deg=heading,
        speedup=speedup,
        extra_args=extra,
    )


class _WallLimit(KeyboardInterrupt):
    """Raised by SIGALRM inside serve: it stops as on Ctrl-C (interrupted, log closed)."""


def run_one(mission_map, cfg, kind, loss, item_timeout_s, seed, max_wall_s, log_dir):
    georef = mission_map.georef
    speedup = resolve_speedup(cfg, georef.cell_size_m)
    vehicles, proxies = [], []
    previous = signal.getsignal(signal.SIGALRM)
    try:
        for i, start in enumerate(mission_map.default_starts(cfg.n_uavs)):
            vehicles.append(_start(kind, i + 1, start, georef, cfg, speedup, item_timeout_s))
            proxies.append(
                LossyProxy(("127.0.0.1", vehicles[-1].port), impairment=Impairment(drop=loss), seed=seed * 100 + i)
            )
            proxies[-1].start()

        def on_alarm(*_):
            raise _WallLimit

        signal.signal(signal.SIGALRM, on_alarm)
        signal.setitimer(signal.ITIMER_REAL, max_wall_s)
        started = time.monotonic()
        result = serve(
            mission_map,
            cfg,
            log_path=Path(log_dir) / f"{kind}-{int(round(loss * 100))}.mcap",
            vehicle_urls=[p.url for p in proxies],
            on_message=lambda _text: None,
        )
        wall_s = time.monotonic() - started
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        dropped = sum(p.stats.up.dropped + p.stats.down.dropped for p in proxies)
        received = sum(p.stats.up.received + p.stats.down.received for p in proxies)
        for p in proxies:
            p.stop()
        for v in vehicles:
            v.stop()
    gaps = np.array(result.gaps_s) if result.gaps_s else np.zeros(1)
    return {
        "kind": kind,
        "loss": loss,
        "stages": len(result.coverage_per_stage),
        "uploads": result.uploads,
        "retries": result.upload_retries,
        "failures": result.upload_failures,
        "gap_median_s": float(np.median(gaps)),
        "gap_max_s": float(np.max(gaps)),
        "coverage": result.coverage,
        "wall_s": wall_s,
        "dropped": dropped,
        "received": received,
        "lost": result.vehicles_lost,
        "interrupted": result.interrupted,
    }


def table(rows, cfg) -> str:
    lines = [
        "| vehicle | loss each way | stages | uploads | retries | failures | gap median s | gap max s "
        "| coverage | wall s | datagrams dropped |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        stages = f"{r['stages']}/{cfg.stages}" + (" (stopped at the wall limit)" if r["interrupted"] else "")
        lines.append(
            f"| {r['kind']} | {100 * r['loss']:.0f} % | {stages} | {r['uploads']} | {r['retries']} | {r['failures']} "
            f"| {r['gap_median_s']:.0f} | {r['gap_max_s']:.0f} | {100 * r['coverage']:.2f} % | {r['wall_s']:.1f} "
            f"| {r['dropped']} / {r['received']} |"
        )
    return "\n".join(lines)


def _floats(text: str, option: str, low: float, high: float) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"{PROG}: error: {option} {text!r} is not a comma-separated list of numbers") from None
    for v in values:
        if not math.isfinite(v) or not low <= v <= high:
            raise SystemExit(f"{PROG}: error: {option} {v:g} is outside [{low:g}, {high:g}]")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    p = _OneLineParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0])
    p.add_argument("--stages", type=int, default=10, help="stages per run (default %(default)s)")
    p.add_argument("--uavs", type=int, default=2, help="vehicles per run (default %(default)s)")
    p.add_argument("--map", default=str(ROOT / "maps" / "island.png"), help="map (default maps/island.png)")
    p.add_argument("--loss", default="0,0.1,0.3", help="drop probabilities, each way (default %(default)s)")
    p.add_argument("--kinds", default=",".join(KINDS), help="vehicle kinds (default %(default)s)")
    p.add_argument("--item-timeout-s", type=float, default=0.6, help="mission protocol step timeout (default 0.6)")
    p.add_argument("--seed", type=int, default=1, help="planner and proxy seed (default %(default)s)")
    p.add_argument("--max-wall-s", type=float, default=300.0, help="stop a run after this long (default 300)")
    p.add_argument("--logs", default=None, help="keep the MCAP logs in this folder (default: a temporary one)")
    args = p.parse_args(argv)
    losses = _floats(args.loss, "--loss", 0.0, 0.9)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    if not kinds or any(k not in KINDS for k in kinds):
        p.error(f"--kinds {args.kinds!r}: choose from {', '.join(KINDS)}")
    if not 1 <= args.uavs <= 8:
        p.error(f"--uavs {args.uavs} is outside 1..8")
    if not 1 <= args.stages <= 1000:
        p.error(f"--stages {args.stages} is outside 1..1000")
    if not (math.isfinite(args.item_timeout_s) and 0.01 <= args.item_timeout_s <= 10):
        p.error(f"--item-timeout-s {args.item_timeout_s:g} is outside [0.01, 10]")
    if not (math.isfinite(args.max_wall_s) and args.max_wall_s > 0):
        p.error(f"--max-wall-s {args.max_wall_s:g} must be > 0")
    mission_map = load_map(args.map)
    if mission_map.georef is None:
        p.error(f"--map {args.map}: serve needs a georeference (a YAML beside the map)")
    cfg = PlannerConfig(stages=args.stages, n_uavs=args.uavs, seed=args.seed, upload_item_timeout_s=args.item_timeout_s)
    speedup = resolve_speedup(cfg, mission_map.georef.cell_size_m)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = args.logs or tmp
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        for kind in kinds:
            for loss in losses:
                print(f"{PROG}: {kind} at {100 * loss:.0f} % loss ...", file=sys.stderr, flush=True)
                rows.append(
                    run_one(mission_map, cfg, kind, loss, args.item_timeout_s, args.seed, args.max_wall_s, log_dir)
                )
    print(
        f"`python -m {PROG} --stages {args.stages} --uavs {args.uavs}` on {Path(args.map).name}: "
        f"speed-up {speedup:g}, step timeout {args.item_timeout_s:g} s x {cfg.upload_retries} retries, "
        f"seed {args.seed}; gaps in simulated seconds\n"
    )
    print(table(rows, cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
