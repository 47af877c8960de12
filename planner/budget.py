"""What a run will cost, known before it starts: memory (refused when over what the machine has)
and planning time (told when long). The formulas are pure arithmetic on the grid and the config;
``available_memory_bytes`` is the one place that asks the machine.

Memory, measured with tracemalloc (peak of ``run_offline`` over 2 stages on disc maps of 500^2 to
3,000^2 cells, 1 to 32 UAVs, both fitnesses; 2026-12-14, 2 cores), per padded cell of the grid
(the raster plus ``decsmu.Grid.pad_cells`` on every side):

    bytes a cell = max(n + 17, 4.5 n + 2)            n = UAVs

- planning, one UAV at a time (``decsmu.plan_one``): every UAV's map (n B a cell), the covered map
  and the mission (2 B), and for the planning UAV its predicted map, the padded unsearched grid
  and the chessboard distance transform with scipy's temporaries (~15 B, guided fitness; the
  paper fitness has no distance transform and needs less, so the formula bounds both);
- flying a stage (``decsmu.fly_stage``, ``fusion.fuse_maps``): the old maps, their copy, the
  fused list and its stack, ~4.5 B a cell for each UAV.

Measured 17.2 B at n = 1 (2,000^2), 20.2-20.9 at n = 4, 32.9 at n = 8, 70.2 at n = 16 (1,000^2),
122 at n = 32 (paper fitness). Plus ``PROCESS_BYTES`` for the interpreter, numpy, scipy, Pillow
and the path tables. ``planner serve`` holds the same maps (``scheduler``), so one formula.

Planning time per stage, measured the same way (median of the stages):

    seconds a stage = n x (seconds a UAV + padded cells x seconds a cell)

seconds a cell: 12 ns with the guided fitness (the distance transform; 9.7-13.5 ns measured),
1.5 ns with the paper fitness (0.7-2.5 ns); seconds a UAV, the path search: 1 ms for the exact
optimiser at H = 7 (x 3 for each step of H beyond), 11 ms for DE at T x NP = 10,000 (in
proportion). An estimate to within a factor of about 2; it says how long, not when.
"""

from __future__ import annotations

import os

from mission_io.text import plural
from planner.config import PlannerConfig
from planner.errors import ResourceError

__all__ = [
    "LONG_RUN_S",
    "PROCESS_BYTES",
    "available_memory_bytes",
    "bytes_per_cell",
    "check_memory",
    "estimate_line",
    "padded_cells",
    "planner_bytes",
    "stage_time_s",
]

PROCESS_BYTES = 200_000_000  # a `planner run` on a 100 x 100 map peaks at 77 MB RSS (BENCHMARKS.md Sec. 2)
LONG_RUN_S = 10.0  # a run whose planning is estimated longer than this says so when it starts
_GUIDED_S_PER_CELL = 12e-9
_PAPER_S_PER_CELL = 1.5e-9
_EXACT_S_PER_UAV_AT_H7 = 1e-3
_DE_S_PER_UAV_PER_DRAW = 11e-3 / 10_000  # per T x NP


def padded_cells(cols: int, rows: int, cfg: PlannerConfig) -> int:
    """Cells of the padded grids the planner keeps (``decsmu.Grid``): the raster and its pad."""
    pad = cfg.flyable_margin_cells + cfg.horizon_steps + cfg.view_radius_cells + 1
    return (cols + 2 * pad) * (rows + 2 * pad)


def bytes_per_cell(n_uavs: int) -> float:
    """Peak planner memory a padded cell, measured (module docstring)."""
    return max(n_uavs + 17.0, 4.5 * n_uavs + 2.0)


def planner_bytes(cols: int, rows: int, cfg: PlannerConfig) -> int:
    """Peak memory of planning on a (cols, rows) grid with cfg's UAVs, the process included."""
    return int(padded_cells(cols, rows, cfg) * bytes_per_cell(cfg.n_uavs)) + PROCESS_BYTES


def available_memory_bytes() -> int:
    """What the machine can give now: MemAvailable of /proc/meminfo, else its physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(cols: int, rows: int, cfg: PlannerConfig, what: str, available_bytes: int) -> None:
    """ResourceError, with the estimate, when planning on the grid needs more than ``available_bytes``.

    ``what`` names where the grid came from (``--grid-size 2000x2000``, a map file's own size).
    """
    need = planner_bytes(cols, rows, cfg)
    if need <= available_bytes:
        return
    cells = padded_cells(cols, rows, cfg)
    raise ResourceError(
        f"{what}: the planner would need ~{_gb(need)} ({bytes_per_cell(cfg.n_uavs):g} bytes a cell x {cells:,} "
        f"cells with the pad, for {plural(cfg.n_uavs, 'UAV')}, + {_gb(PROCESS_BYTES)} for the process), more than the "
        f"{_gb(available_bytes)} this machine has available; pass a smaller --grid-size or fewer --uavs"
    )


def stage_time_s(cols: int, rows: int, cfg: PlannerConfig) -> float:
    """Estimated planning time of one stage (module docstring)."""
    # territory reads the whole map only in the flat landscape (guided: every UAV, every stage): guided bounds it
    per_cell = _PAPER_S_PER_CELL if cfg.fitness == "paper" else _GUIDED_S_PER_CELL
    if cfg.optimizer == "exact":
        per_uav = _EXACT_S_PER_UAV_AT_H7 * 3.0 ** max(cfg.horizon_steps - 7, 0)
    else:
        per_uav = _DE_S_PER_UAV_PER_DRAW * cfg.generations * cfg.population_size
    return cfg.n_uavs * (per_uav + padded_cells(cols, rows, cfg) * per_cell)


def estimate_line(cols: int, rows: int, cfg: PlannerConfig) -> str | None:
    """What to tell when the run starts, or None when its planning is estimated under LONG_RUN_S."""
    stage_s = stage_time_s(cols, rows, cfg)
    total_s = stage_s * cfg.stages
    if total_s <= LONG_RUN_S:
        return None
    total = f"~{total_s / 60:.1f} min" if total_s >= 120 else f"~{total_s:.0f} s"
    return (
        f"planning ~{stage_s:.2g} s a stage, {total} for {plural(cfg.stages, 'stage')} "
        f"({plural(cfg.n_uavs, 'UAV')} on {cols:,} x {rows:,} cells, {cfg.fitness} + {cfg.optimizer}; an estimate)"
    )


def _gb(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:.1f} GB" if n_bytes >= 1e9 else f"{n_bytes / 1e6:.0f} MB"
