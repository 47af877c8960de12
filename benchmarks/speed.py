"""Timing and scaling of the planner: stage time per optimizer and fitness, a whole run, `planner run`'s
wall time and peak RSS, and the growth with H and with the number of UAVs (markdown tables).

    python -m benchmarks.speed [--stages N]     # a small N is a quick check of the command, not a measurement
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from benchmarks.common import bench_main, machine, median_stage_ms
from decsmu_base.text import plural
from planner.catalogue import resolve_map
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.progress import progress
from planner.study.offline import run_offline

__all__ = ["build_parser", "main", "speed_main"]

SPEED_HORIZONS = tuple(range(3, 16))  # exact stops at EXACT_MAX_HORIZON_STEPS; DE goes on to 15
SPEED_FLEETS = (2, 4, 8, 16, 32)


def speed_main(args: argparse.Namespace) -> int:
    """The tables of BENCHMARKS.md "Planning speed and memory", printed as they stand there (markdown). ``--stages N``
    sets the stages of every measurement (default 100, the growth tables 30): a small N is a
    quick check of the command, not a measurement."""
    from planner.config import EXACT_MAX_HORIZON_STEPS

    stages_arg = getattr(args, "stages", None)
    if stages_arg is not None and stages_arg < 1:
        raise PlannerError(f"--stages {stages_arg}: must be >= 1")
    stages, growth_stages = (stages_arg, stages_arg) if stages_arg else (100, 30)
    circle = resolve_map("circle")
    island = resolve_map("island")
    print(f"speed: {machine()}; {time.strftime('%Y-%m-%d')}; one process")
    print(
        f"stage = planning all 4 UAVs once (NP=100, T=100, H=7), circle map, paper-protocol starts, "
        f"{plural(stages, 'stage')}, seed 0"
    )
    table = ["| figure | measured | target |", "|---|---|---|"]
    targets = {("exact", f): "<= 3 ms" for f in ("guided", "territory")} | {("de", "guided"): "<= 15 ms"}
    name = {"exact": "exact", "de": "DE"}
    # One step of the bar per measurement; each table is printed (through bar.write) when it is complete.
    total = 6 + 2 + 2 + len(SPEED_HORIZONS) + len(SPEED_FLEETS)
    with progress(total, desc="benchmarks.speed", unit="measurement") as bar:
        for optimizer in ("exact", "de"):
            for fitness in ("territory", "guided", "paper"):
                bar.set_postfix_str(f"stage time, {optimizer} {fitness}")
                ms = median_stage_ms(circle, 4, stages, optimizer=optimizer, fitness=fitness)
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
                f"{median_stage_ms(circle, 4, growth_stages, horizon_steps=horizon, optimizer='exact'):.2f}"
                if horizon <= EXACT_MAX_HORIZON_STEPS
                else "-"
            )
            de_row.append(f"{median_stage_ms(circle, 4, growth_stages, horizon_steps=horizon, optimizer='de'):.2f}")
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
            exact_row.append(f"{median_stage_ms(circle, n, growth_stages, optimizer='exact'):.2f}")
            de_row.append(f"{median_stage_ms(circle, n, growth_stages, optimizer='de'):.2f}")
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.speed", description="planner timing and scaling")
    p.add_argument("--stages", type=int, help="stages of each measurement (default 100, the growth tables 30)")
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), speed_main, argv)


if __name__ == "__main__":
    sys.exit(main())
