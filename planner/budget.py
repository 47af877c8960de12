"""What a run will cost, known before it starts: memory (refused when over what the machine has)
and planning time (told when long). The formulas are pure arithmetic on the grid and the config;
``available_memory_bytes`` is the one place that asks the machine.

Memory, measured with tracemalloc (peak of ``run_offline`` over 2 stages on disc maps of 1,400^2
to 3,000^2 cells, 1 to 128 UAVs, 2 cores), per padded cell of the grid (the raster
plus ``decsmu.Grid.pad_cells`` on every side), for ``planner run``:

    bytes a cell, planner run = n / 8 + 4.5          n = UAVs

- every UAV's map at one bit a cell (``fusion.PackedMaps``), the covered map (1 B), the
  mission's distance field (``Grid.mission_distance``, uint16: 2 B, once a UAV is far from the
  unsearched cells), and the transients of a stage (a packed map's difference when two UAVs
  first link, the search box of a UAV far from the unsearched cells). Measured 1.5-4.0 B at
  n = 1 (1,400^2; the high figure with the path tables' temporaries, ~5 MB), 3.4-7.2 at n = 6,
  17.1-18.5 at n = 128 (3,000^2), before the field; with it (2026-12-24, disc maps, corner
  starts) 4.8 at n = 1 and 7.7 at n = 6 (1,400^2), 19.7 at n = 128 (3,000^2): 2.0-2.1 B more.

``planner serve``'s scheduler keeps the same bit-packed maps (``tracking.PackedMaps``) and fuses
incrementally; its traced peak (``python -m benchmarks.scheduler --memory``, 2 stages, all-mission
squares, 2026-12-24) is within the same formula: 4.5 B at n = 1, 14.3 at n = 16, 28.2 at n = 128
(1,000^2), 2.4 at n = 1 and 6.3 at n = 16 (2,000^2), each with a part that does not grow with the
map (3 MB at n = 1, about 12 MB from n = 16 on, up to 28 MB at n = 250: tracks, decoders, the path
tables) that ``PROCESS_BYTES`` holds. A whole serve, its own vehicles flying, peaked at 324 MB RSS
for 64 UAVs and 484 MB for 250 on 4,000^2 (formula: 403 MB and 781 MB). Until the packed
scheduler, serve needed max(n + 17, 4.5 n + 2) B a cell (dense maps fused whole): 4.9 GB for those
64 UAVs.

    bytes a cell, planner serve = n / 8 + 4.5

``check_memory`` refuses a grid by that one formula (``bytes_per_cell``), for either command.
Plus ``PROCESS_BYTES`` for the interpreter, numpy, scipy, Pillow and the path tables.

Planning time per stage, measured the same way (median of the stages):

    seconds a stage = n x seconds a UAV

seconds a UAV, the path search and the UAV's patches (no per-UAV work grows with the map): 0.5 ms
for the exact optimiser at H = 7 (x 3 for each step of H beyond), 11 ms for DE at T x NP = 10,000
(in proportion). A UAV far from every unsearched cell (the end game, or a start far outside the
mission) also searches a box of its distance d0 to the nearest one: ~10 ns per cell of (2 d0)^2.
An estimate to within a factor of about 2; it says how long, not when.
"""

from __future__ import annotations

import os

from decsmu_base.text import plural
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

PROCESS_BYTES = 200_000_000  # a `planner run` on a 100 x 100 map peaks at 77 MB RSS (BENCHMARKS.md, "Planning speed and memory")
LONG_RUN_S = 10.0  # a run whose planning is estimated longer than this says so when it starts
_EXACT_S_PER_UAV_AT_H7 = 0.5e-3
_DE_S_PER_UAV_PER_DRAW = 11e-3 / 10_000  # per T x NP


def padded_cells(cols: int, rows: int, cfg: PlannerConfig) -> int:
    """Cells of the padded grids the planner keeps (``decsmu.Grid``): the raster and its pad."""
    pad = cfg.flyable_margin_cells + cfg.horizon_steps + cfg.view_radius_cells + 1
    return (cols + 2 * pad) * (rows + 2 * pad)


def bytes_per_cell(n_uavs: int) -> float:
    """Peak planner memory a padded cell of ``planner run`` and ``planner serve`` (both on bit-packed
    maps), measured (module docstring)."""
    return n_uavs / 8.0 + 4.5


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
    if cfg.optimizer == "exact":
        per_uav = _EXACT_S_PER_UAV_AT_H7 * 3.0 ** max(cfg.horizon_steps - 7, 0)
    else:
        per_uav = _DE_S_PER_UAV_PER_DRAW * cfg.generations * cfg.population_size
    return cfg.n_uavs * per_uav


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
