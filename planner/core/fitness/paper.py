"""The `paper` fitness: Eq. 14-19 of the paper, used literally.

A path's coverage term R1 counts the unsearched mission cells its windows see (dcov, over Eq. 16's
normaliser 5(H-1) + (2r+1)^2); on a mission cell the score is w1 R1 + w2 R2 (R2 = 1 - turns / H),
off it w3 R1 + w4 R3 (R3 = turns / H).
"""

from __future__ import annotations

import numpy as np

from planner.config import PlannerConfig
from planner.core.paths import PathGeometry

__all__ = ["coverage_terms", "paper_fitness", "r1_normaliser"]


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


def coverage_terms(
    geom: PathGeometry, unsearched_flat: np.ndarray, base_flat: int, on_mission_cell: bool, cfg: PlannerConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(fitness, dcov) of every path of `geom`, gathering its windows from the UAV's patch."""
    window = np.take(unsearched_flat, base_flat + geom.window_flat, mode="clip")
    dcov = window.sum(axis=1, dtype=np.int64)
    return paper_fitness(dcov, geom.n_turns, on_mission_cell, cfg), dcov
