"""Grid motion of a non-hoverable UAV (Fig. 2) and its view window (Fig. 3). Pure numpy.

Positions are (col, row) cells, row 0 at the top; headings are indices 0..7 counter-clockwise from
east (decsmu_base.headings' convention). One step: turn du in {+1 left, 0 straight, -1 right} x 45 deg,
then advance one cell along the new heading; a diagonal heading moves to the diagonal neighbour.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from decsmu_base.headings import HEADING_STEPS

__all__ = [
    "HEADING_VECTORS",
    "fly",
    "mark_windows",
    "straight_positions",
    "window_cells",
    "window_offsets",
    "window_pairs",
]

# (dcol, drow) per heading: E, NE, N, NW, W, SW, S, SE (north is row - 1).
HEADING_VECTORS = np.array(HEADING_STEPS, dtype=np.int64)


def fly(col: int, row: int, heading: int, turns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fly a turn sequence from (col, row, heading): (positions (H, 2), headings (H,)) after each step."""
    headings = (heading + np.cumsum(np.asarray(turns, dtype=np.int64))) % 8
    positions = np.array([col, row], dtype=np.int64) + np.cumsum(HEADING_VECTORS[headings], axis=0)
    return positions.reshape(-1, 2), headings


def straight_positions(col: int, row: int, heading: int, steps: int) -> np.ndarray:
    """Positions (steps, 2) of a UAV predicted to fly straight on (the prediction for unplanned UAVs)."""
    return fly(col, row, heading, np.zeros(steps, dtype=np.int64))[0]


@lru_cache(maxsize=8)
def window_offsets(radius_cells: int) -> np.ndarray:
    """(dcol, drow) offsets of the view window: every cell within Chebyshev distance r (read-only)."""
    span = np.arange(-radius_cells, radius_cells + 1)
    dc, dr = np.meshgrid(span, span)
    offsets = np.stack([dc.ravel(), dr.ravel()], axis=1)
    offsets.setflags(write=False)
    return offsets


def mark_windows(searched: np.ndarray, mission: np.ndarray, positions: np.ndarray, radius_cells: int) -> None:
    """Eq. 5 in place: mission cells in the windows around `positions` (k, 2) become searched.

    Windows may reach outside the raster (the flyable margin); those parts are ignored.
    """
    cells = (np.asarray(positions).reshape(-1, 1, 2) + window_offsets(radius_cells)).reshape(-1, 2)
    rows, cols = mission.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] >= 0) & (cells[:, 1] < rows)
    c, r = cells[inside, 0], cells[inside, 1]
    searched[r, c] |= mission[r, c]


def window_pairs(
    mission: np.ndarray, owners: np.ndarray, positions: np.ndarray, radius_cells: int
) -> tuple[np.ndarray, np.ndarray]:
    """(owner, flat cell) of every mission cell in the window around positions[k] (k, 2), owned by
    owners[k] (a UAV index): what Eq. 5 marks in each owner's map (pairs may repeat)."""
    offsets = window_offsets(radius_cells)
    cells = (np.asarray(positions, dtype=np.int64).reshape(-1, 1, 2) + offsets[None]).reshape(-1, 2)
    owned = np.repeat(np.asarray(owners, dtype=np.int64), len(offsets))
    rows, cols = mission.shape
    keep = (cells[:, 0] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] >= 0) & (cells[:, 1] < rows)
    keep[keep] = mission[cells[keep, 1], cells[keep, 0]]
    return owned[keep], cells[keep, 1] * cols + cells[keep, 0]


def window_cells(mission: np.ndarray, positions: np.ndarray, radius_cells: int) -> np.ndarray:
    """The mission cells in the windows around `positions` (k, 2), as sorted unique flat indices
    (row * cols + col): the cells mark_windows would mark, for maps kept in other forms."""
    cells = (np.asarray(positions, dtype=np.int64).reshape(-1, 1, 2) + window_offsets(radius_cells)).reshape(-1, 2)
    rows, cols = mission.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] >= 0) & (cells[:, 1] < rows)
    c, r = cells[inside, 0], cells[inside, 1]
    keep = mission[r, c]
    flat = np.sort(r[keep] * cols + c[keep])
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    return flat[first]
