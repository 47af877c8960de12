"""Swarms in the closed loop: `planner serve --uavs N` with its own simulated vehicles, N in --sizes,
each run the command a user types (a fresh process), optionally beside --spinners busy loops.

    python -m benchmarks.swarm [--map maps/generated/gran_canaria.png] [--sizes 4,16,64,128,250]
                               [--stages 20] [--spinners 0] [--seed 0]

Per run: exit code, wall time, CPU seconds and peak RSS of every process (serve, and each of its
vehicle processes; sampled from /proc every 0.1 s: utime + stime and VmHWM, the last sample before
the process ended), uploads, retries, failures, vehicles lost, gaps (simulated s), coverage and
the effective speed-up serve's lockstep clock reached against the nominal one (its --json).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import bench_main, child_pids, machine

__all__ = ["main", "serve_swarm"]

_TICKS_S = os.sysconf("SC_CLK_TCK")


def _proc_sample(pid: int) -> tuple[float, int] | None:
    """(CPU seconds, peak RSS bytes) of a live process, or None."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            hwm = next((int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:")), 0)
    except (OSError, ValueError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / _TICKS_S, hwm


def _spinner() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def serve_swarm(
    map_path: str, n_uavs: int, stages: int, seed: int, spinners: int = 0, grid_size: str | None = None
) -> dict[str, Any]:
    """One `planner serve` run and its figures (the module docstring); `grid_size` "COLSxROWS" resamples the map."""
    load = [_spinner() for _ in range(spinners)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "serve.json"
            command = [sys.executable, "-m", "planner", "serve", "--map", map_path, "--uavs", str(n_uavs),
                       "--stages", str(stages), "--seed", str(seed), "--log", str(Path(tmp) / "serve.mcap"),
                       "--json", str(out)] + (["--grid-size", grid_size] if grid_size else [])  # fmt: skip
            t0 = time.monotonic()
            proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            samples: dict[int, tuple[float, int]] = {}
            while proc.poll() is None:
                for pid in [proc.pid, *child_pids(proc.pid)]:
                    sample = _proc_sample(pid)
                    if sample is not None:  # the largest seen: an exiting process reads as 0 kB
                        old = samples.get(pid, (0.0, 0))
                        samples[pid] = (max(old[0], sample[0]), max(old[1], sample[1]))
                time.sleep(0.1)
            wall_s = time.monotonic() - t0
            err = proc.stderr.read() if proc.stderr else ""
            result = json.loads(out.read_text()) if out.exists() else {}
    finally:
        for spinner in load:
            spinner.kill()
            spinner.wait()
    serve_cpu, serve_rss = samples.pop(proc.pid, (0.0, 0))
    vehicles = sorted(samples.values())
    nominal = result.get("speedup")
    return {
        "n_uavs": n_uavs,
        "spinners": spinners,
        "exit": proc.returncode,
        "error": next((line for line in err.splitlines() if "error" in line), ""),
        "wall_s": wall_s,
        "serve_cpu_s": serve_cpu,
        "serve_rss_mb": serve_rss / 2**20,
        "vehicle_processes": len(vehicles),
        "vehicles_cpu_s": [round(cpu, 1) for cpu, _ in vehicles],
        "vehicles_rss_mb": [round(rss / 2**20) for _, rss in vehicles],
        "uploads": result.get("uploads"),
        "retries": result.get("upload_retries"),
        "failed": result.get("upload_failures"),
        "lost": result.get("vehicles_lost"),
        "coverage": result.get("coverage"),
        "gap_median_s": result.get("gap_median_s"),
        "gap_max_s": result.get("gap_max_s"),
        "effective_speedup": result.get("effective_speedup"),
        "nominal_speedup": nominal,
        "stages": len(result.get("coverage_per_stage", [])),
    }


def _row(r: dict[str, Any]) -> str:
    def num(value: Any, fmt: str) -> str:
        return "-" if value is None else format(value, fmt)

    return (
        f"| {r['n_uavs']} | {r['spinners']} | {r['exit']} | {r['wall_s']:.1f} | {r['serve_cpu_s']:.1f} | "
        f"{r['serve_rss_mb']:.0f} | {r['vehicle_processes']} | {'+'.join(map(str, r['vehicles_cpu_s'])) or '-'} | "
        f"{'+'.join(map(str, r['vehicles_rss_mb'])) or '-'} | {num(r['uploads'], 'd')} | {num(r['retries'], 'd')} | "
        f"{num(r['failed'], 'd')} | {num(r['lost'], 'd')} | {num(r['coverage'] and 100 * r['coverage'], '.1f')} | "
        f"{num(r['gap_median_s'], '.1f')} / {num(r['gap_max_s'], '.1f')} | "
        f"{num(r['effective_speedup'], '.0f')} of {num(r['nominal_speedup'], '.0f')} |"
    )


def run(args: argparse.Namespace) -> int:
    sizes = [int(n) for n in args.sizes.split(",")]
    grid = f" --grid-size {args.grid_size}" if args.grid_size else ""
    print(f"planner serve --map {args.map}{grid} --stages {args.stages} --seed {args.seed}, own vehicles; {machine()}")
    print()
    print(
        "| UAVs | spinners | exit | wall s | serve CPU s | serve peak MB | vehicle processes | their CPU s | "
        "their peak MB | uploads | retries | failed | lost | coverage % | gap median / max s (sim) | speed-up reached |"
    )
    print("|" + "---|" * 16)
    rows = []
    for n in sizes:
        r = serve_swarm(args.map, n, args.stages, args.seed, args.spinners, args.grid_size)
        rows.append(r)
        print(_row(r), flush=True)
        if r["error"]:
            print(f"  {n} UAVs: {r['error']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.swarm", description=__doc__.split("\n\n")[0])
    p.add_argument("--map", default="maps/generated/gran_canaria.png", help="map (default %(default)s)")
    p.add_argument("--sizes", default="4,16,64,128,250", help="fleet sizes, comma-separated (default %(default)s)")
    p.add_argument("--stages", type=int, default=20, help="stages per run (default %(default)s)")
    p.add_argument("--spinners", type=int, default=0, help="busy loops beside each run (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default %(default)s)")
    p.add_argument(
        "--grid-size", default=None, metavar="COLSxROWS", help="resample the map to this grid (serve's own option)"
    )
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    return bench_main(p, run, argv)


if __name__ == "__main__":
    sys.exit(main())
