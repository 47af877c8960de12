"""What every fitness mode shares: the context a UAV plans in, and feasibility.

`score_paths` gives one number per path that both optimisers maximise:
    score = fitness - INFEASIBLE_PENALTY * violations
where violations counts the steps outside the flyable area, the steps onto a forbidden (no-fly)
cell, and the steps within sd of another UAV's predicted position. Any feasible path beats any infeasible one, and when none is feasible
the least-violating path wins (the fallback: a UAV at the edge heading out never stalls).
The fitness itself is the mode's (config key `fitness`): `paper` (planner.core.fitness.paper),
`guided` (the paper's, steered by planner.core.fitness.guided) or `territory`
(planner.core.fitness.territory, which brings its own context).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.config import PlannerConfig
from planner.core.fitness import guided, paper
from planner.core.fitness.territory import TerritoryContext
from planner.core.paths import PathGeometry

__all__ = ["INFEASIBLE_PENALTY", "PlanContext", "score_paths", "violations"]

INFEASIBLE_PENALTY = 10.0


@dataclass(frozen=True)
class PlanContext:
    """What one UAV knows when it plans, as patches around it (see decsmu._context).

    The flat arrays the paths gather from are one patch of the raster: `width` x `width` cells
    (width = 2 (H + r) + 1, every cell an H-step path's windows or end can reach), row-major, the
    raster cell (col, row) at patch_origin = (col0, row0) being element (row - row0) * width +
    (col - col0); base_flat is the UAV's cell (the centre) and a path gathers at base_flat + its
    PathGeometry offsets (built for this `width`). Each array ends in one sentinel element, what a
    clipped gather (np.take mode="clip", PAD_OFFSET) reads. Cells beyond the raster are searched
    non-mission cells. Another raster aligned the same way: grid.cut_patch(raster, row0, col0, width).

    unsearched_flat: uint8, 1 on unsearched mission cells of the UAV's predicted map, sentinel 0;
    distance_flat: exact chessboard distance to the nearest such cell anywhere in the map (guided
    fitness only, and only while there is one, else None), sentinel distance_max (far);
    start: the UAV's (col, row); flyable_min / flyable_max: inclusive (col, row) bounds of the
    flyable area; others: (m, H, 2) predicted positions of the UAVs in range, for the sd check;
    territory: the territory fitness's own context (that mode only, else None);
    forbidden_flat: uint8, 1 on the forbidden cells of the patch (grid.Grid.forbidden), sentinel 0;
    None when the patch holds none (every map without no-fly zones).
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
    territory: TerritoryContext | None = None
    forbidden_flat: np.ndarray | None = None


def violations(geom: PathGeometry, ctx: PlanContext, cfg: PlannerConfig) -> np.ndarray:
    """Per path: its steps outside the flyable area, onto a forbidden cell, or within sd of another UAV."""
    horizon = cfg.horizon_steps
    count = np.zeros(len(geom.end_flat), dtype=np.int64)
    start = np.asarray(ctx.start)
    lo, hi = np.asarray(ctx.flyable_min), np.asarray(ctx.flyable_max)
    # Only UAVs starting within H of the edge or of another UAV's track can be infeasible.
    if (start - lo).min() < horizon or (hi - start).min() < horizon:
        positions = geom.steps + start
        count += np.count_nonzero(((positions < lo) | (positions > hi)).any(axis=2), axis=1)
    if ctx.forbidden_flat is not None:  # every step of an H-step path lies in the patch
        step_flat = geom.steps[..., 1] * ctx.width
        step_flat += geom.steps[..., 0]
        step_flat += ctx.base_flat
        count += ctx.forbidden_flat.take(step_flat, mode="clip").sum(axis=1, dtype=np.int64)
    reach = horizon + cfg.safety_distance_cells
    for track in ctx.others:
        if np.abs(track - start).max(axis=1).min() <= reach:
            gaps = geom.steps + (start - track)
            count += np.count_nonzero((gaps * gaps).sum(axis=2) <= cfg.safety_distance_cells**2, axis=1)
    return count


def score_paths(geom: PathGeometry, ctx: PlanContext, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score every path of `geom` for the UAV of `ctx`: (score, dcov, violations), each (n,)."""
    if ctx.territory is not None:
        fit, dcov = ctx.territory.fitness(geom, ctx.base_flat, ctx.width)
    else:
        fit, dcov = paper.coverage_terms(geom, ctx.unsearched_flat, ctx.base_flat, ctx.on_mission_cell, cfg)
    bad = violations(geom, ctx, cfg)
    if ctx.distance_flat is not None:
        reach = cfg.horizon_steps + cfg.view_radius_cells
        fit = guided.steer(fit, geom, ctx.distance_flat, ctx.distance_max, ctx.base_flat, reach)
    return fit - INFEASIBLE_PENALTY * bad, dcov, bad
