"""Fitness of candidate paths: the paper's Eq. 14-19, the guided variant, and feasibility.

`score_paths` gives one number per path that both optimisers maximise:
    score = fitness - INFEASIBLE_PENALTY * violations
where violations counts the steps outside the flyable area plus the steps within sd of another
UAV's predicted position. Any feasible path beats any infeasible one, and when none is feasible
the least-violating path wins (the fallback: a UAV at the edge heading out never stalls).

Guided fitness (DECSMU.md Sec. 5). With the paper's Eq. 19, once no H-step path can reach an
unsearched cell every R1 is 0 and the fitness says nothing about where to go. Guided mode:
  - when some unsearched cell is within reach (its chessboard distance from the UAV <= H + r),
    score = paper fitness - 1e-6 * d_end / d_max: the distance from the path's end to the nearest
    unsearched mission cell only breaks ties between paths equal in the paper's terms;
  - otherwise (flat landscape) score = -d_end / d_max + 1e-3 * paper fitness: head for the
    nearest unsearched cell, preferring fewer turns among equally close paths.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from planner.config import PlannerConfig
from planner.core.paths import PathGeometry

if TYPE_CHECKING:
    from planner.core.territory import TerritoryContext

__all__ = ["INFEASIBLE_PENALTY", "PlanContext", "paper_fitness", "r1_normaliser", "score_paths"]

INFEASIBLE_PENALTY = 10.0
_TIE_BREAK = 1e-6
_FLAT_PAPER_WEIGHT = 1e-3


def r1_normaliser(horizon_steps: int, radius_cells: int) -> int:
    """Eq. 16's denominator: 5(H-1) + (2r+1)^2, used literally."""
    return 5 * (horizon_steps - 1) + (2 * radius_cells + 1) ** 2


def paper_fitness(dcov: np.ndarray, n_turns: np.ndarray, on_mission_cell: bool, cfg: PlannerConfig) -> np.ndarray:
    """Eq. 16-19: w1 R1 + w2 R2 on a mission cell, else w3 R1 + w4 R3."""
    horizon = cfg.horizon_steps
    r1 = np.asarray(dcov, dtype=np.float64) / r1_normaliser(horizon, cfg.view_radius_cells)
    r3 = np.asarray(n_turns, dtype=np.float64) / horizon
    if on_mission_cell:
        return cfg.w1 * r1 + cfg.w2 * (1.0 - r3)
    return cfg.w3 * r1 + cfg.w4 * r3


@dataclass(frozen=True)
class PlanContext:
    """What one UAV knows when it plans, as patches around it (see decsmu._context).

    The flat arrays the paths gather from are one patch of the raster: `width` x `width` cells
    (width = 2 (H + r) + 1, every cell an H-step path's windows or end can reach), row-major, the
    raster cell (col, row) at patch_origin = (col0, row0) being element (row - row0) * width +
    (col - col0); base_flat is the UAV's cell (the centre) and a path gathers at base_flat + its
    PathGeometry offsets (built for this `width`). Each array ends in one sentinel element, what a
    clipped gather (np.take mode="clip", PAD_OFFSET) reads. Cells beyond the raster are searched
    non-mission cells. Another raster aligned the same way: decsmu.cut_patch(raster, row0, col0, width).

    unsearched_flat: uint8, 1 on unsearched mission cells of the UAV's predicted map, sentinel 0;
    distance_flat: exact chessboard distance to the nearest such cell anywhere in the map (guided
    fitness only, and only while there is one, else None), sentinel distance_max (far);
    start: the UAV's (col, row); flyable_min / flyable_max: inclusive (col, row) bounds of the
    flyable area; others: (m, H, 2) predicted positions of the UAVs in range, for the sd check.
    """

    unsearched_flat: np.ndarray
    distance_flat: np.ndarray | None
    distance_max: float
    width: int
    base_flat: int
    patch_origin: tuple[int, int]
    start: tuple[int, int]
    on_mission_cell: bool
    flyable_min: tuple[int, int]
    flyable_max: tuple[int, int]
    others: np.ndarray
    territory: "TerritoryContext | None" = None  # territory fitness only (planner.core.territory), else None


def score_paths(geom: PathGeometry, ctx: PlanContext, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score every path of `geom` for the UAV of `ctx`: (score, dcov, violations), each (n,)."""
    horizon = cfg.horizon_steps
    if ctx.territory is not None:  # the territory fitness: its own coverage terms (planner.core.territory)
        fit, dcov = ctx.territory.fitness(geom, ctx.base_flat, ctx.width)
    else:
        window = np.take(ctx.unsearched_flat, ctx.base_flat + geom.window_flat, mode="clip")
        dcov = window.sum(axis=1, dtype=np.int64)
        fit = paper_fitness(dcov, geom.n_turns, ctx.on_mission_cell, cfg)
    violations = np.zeros(len(dcov), dtype=np.int64)
    start = np.asarray(ctx.start)
    lo, hi = np.asarray(ctx.flyable_min), np.asarray(ctx.flyable_max)
    # Only UAVs starting within H of the edge or of another UAV's track can be infeasible.
    if (start - lo).min() < horizon or (hi - start).min() < horizon:
        positions = geom.steps + start
        violations += np.count_nonzero(((positions < lo) | (positions > hi)).any(axis=2), axis=1)
    reach = horizon + cfg.safety_distance_cells
    for track in ctx.others:
        if np.abs(track - start).max(axis=1).min() <= reach:
            gaps = geom.steps + (start - track)
            violations += np.count_nonzero((gaps * gaps).sum(axis=2) <= cfg.safety_distance_cells**2, axis=1)
    if ctx.distance_flat is not None:
        d_end = np.take(ctx.distance_flat, ctx.base_flat + geom.end_flat, mode="clip") / ctx.distance_max
        if ctx.distance_flat[ctx.base_flat] <= horizon + cfg.view_radius_cells:
            fit = fit - _TIE_BREAK * d_end
        else:
            fit = _FLAT_PAPER_WEIGHT * fit - d_end
    return fit - INFEASIBLE_PENALTY * violations, dcov, violations
