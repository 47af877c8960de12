"""The `guided` fitness: the paper's Eq. 19 plus attraction to the unsearched frontier.

With Eq. 19 alone, once no H-step path can reach an unsearched cell every R1 is 0 and the fitness
says nothing about where to go. Guided mode, from d_end (the chessboard distance from a path's end
to the nearest unsearched mission cell) over d_max (the padded grid's rows + cols):
  - when some unsearched cell is within reach (its distance from the UAV <= H + r),
    score = paper fitness - 1e-6 d_end / d_max: the distance only breaks ties between paths equal
    in the paper's terms;
  - otherwise (the flat landscape) score = -d_end / d_max + 1e-3 paper fitness: head for the
    nearest unsearched cell, preferring fewer turns among equally close paths.
"""

from __future__ import annotations

import numpy as np

from planner.core.paths import PathGeometry

__all__ = ["FLAT_PAPER_WEIGHT", "TIE_BREAK", "steer"]

TIE_BREAK = 1e-6
FLAT_PAPER_WEIGHT = 1e-3


def steer(
    fit: np.ndarray,
    geom: PathGeometry,
    distance_flat: np.ndarray,
    distance_max: float,
    base_flat: int,
    reach_cells: int,
) -> np.ndarray:
    """The paper fitness `fit` of every path of `geom`, steered by d_end as the module says;
    `reach_cells` is H + r, the distance within which a path can still find a new cell."""
    d_end = np.take(distance_flat, base_flat + geom.end_flat, mode="clip") / distance_max
    if distance_flat[base_flat] <= reach_cells:
        return fit - TIE_BREAK * d_end
    return FLAT_PAPER_WEIGHT * fit - d_end
