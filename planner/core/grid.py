"""The mission grid at the bottom of the core: the raster, its flyable margin, its no-fly cells, the
padded layout the fitness gathers from, and cutting square patches out of a raster."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from planner.config import PlannerConfig

__all__ = ["Grid", "cut", "cut_patch"]


@dataclass(frozen=True)
class Grid:
    """The mission raster and the geometry of the padded grids the fitness gathers from.

    mission: (rows, cols) bool. The flyable area is the raster plus `margin_cells` on every side;
    the padded grids add enough beyond that for any window of any H-step path from a flyable cell.
    forbidden: (rows, cols) bool or None, the no-fly cells (an area map's zones, planner.core.areas):
    a step onto one is a violation like a step out of the flyable area (fitness.base.violations),
    and none is a mission cell. None (every raster and shape map): nothing is forbidden.
    """

    mission: np.ndarray
    margin_cells: int
    pad_cells: int
    forbidden: np.ndarray | None = None

    @classmethod
    def for_config(cls, mission, cfg: PlannerConfig, forbidden: np.ndarray | None = None) -> "Grid":
        """The grid of `mission`, a (rows, cols) bool array, or a map (planner.core.maps.MissionMap:
        anything with `mission` and `forbidden`), whose forbidden cells come with it."""
        if hasattr(mission, "mission"):
            forbidden = getattr(mission, "forbidden", None) if forbidden is None else forbidden
            mission = mission.mission
        mission = np.asarray(mission, dtype=bool)
        if forbidden is not None:
            forbidden = np.asarray(forbidden, dtype=bool)
            if forbidden.shape != mission.shape:
                raise ValueError(f"forbidden {forbidden.shape} and mission {mission.shape} differ in shape")
            if not forbidden.any():
                forbidden = None
            elif (mission & forbidden).any():
                mission = mission & ~forbidden
        margin = cfg.flyable_margin_cells
        return cls(mission, margin, margin + cfg.horizon_steps + cfg.view_radius_cells + 1, forbidden)

    @property
    def width(self) -> int:
        return self.mission.shape[1] + 2 * self.pad_cells

    @property
    def flyable_min(self) -> tuple[int, int]:
        return (-self.margin_cells, -self.margin_cells)

    @property
    def flyable_max(self) -> tuple[int, int]:
        rows, cols = self.mission.shape
        return (cols - 1 + self.margin_cells, rows - 1 + self.margin_cells)

    def is_flyable(self, col: int, row: int) -> bool:
        """Inside the flyable area's bounds (a forbidden cell there is too: see is_forbidden)."""
        (c0, r0), (c1, r1) = self.flyable_min, self.flyable_max
        return c0 <= col <= c1 and r0 <= row <= r1

    def is_forbidden(self, col: int, row: int) -> bool:
        """A no-fly cell (never one beyond the raster)."""
        if self.forbidden is None:
            return False
        rows, cols = self.forbidden.shape
        return 0 <= col < cols and 0 <= row < rows and bool(self.forbidden[row, col])

    def clamp_flyable(self, col: int, row: int) -> tuple[int, int]:
        """The nearest flyable cell (a real vehicle may report a position beyond the margin)."""
        (c0, r0), (c1, r1) = self.flyable_min, self.flyable_max
        return min(max(col, c0), c1), min(max(row, r0), r1)

    def flat_index(self, col: int, row: int) -> int:
        return (row + self.pad_cells) * self.width + (col + self.pad_cells)

    def padded(self, raster: np.ndarray) -> np.ndarray:
        return np.pad(raster, self.pad_cells)

    @cached_property
    def n_mission_cells(self) -> int:
        return int(np.count_nonzero(self.mission))

    @cached_property
    def mission_bounds(self) -> tuple[int, int, int, int]:
        """(row0, row1, col0, col1): the bounding box of the mission cells, half-open ((0, 0, 0, 0): none)."""
        rows, cols = np.flatnonzero(self.mission.any(axis=1)), np.flatnonzero(self.mission.any(axis=0))
        if not len(rows):
            return (0, 0, 0, 0)
        return (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)

    @cached_property
    def mission_bits(self) -> np.ndarray:
        """The mission packed as fusion.PackedMaps packs a map: (rows, ceil(cols / 8)) uint8."""
        return np.packbits(self.mission, axis=-1)

    @cached_property
    def mission_distance(self) -> np.ndarray:
        """(rows + 2 pad, cols + 2 pad): the chessboard distance of every padded cell to the
        nearest mission cell (the raster plus pad_cells a side, as `padded` lays it out), uint16
        (int32 beyond its range); computed once, on first use. Needs a mission cell."""
        padded = self.padded(self.mission)
        if not padded.any():
            raise ValueError("no mission cell to measure distances to")
        dtype = np.uint16 if sum(padded.shape) < np.iinfo(np.uint16).max else np.int32
        return _chessboard_transform(padded, dtype)

    @property
    def distance_max(self) -> float:
        """The guided fitness's d_max: the padded grid's rows + cols (kept from the whole-map transform)."""
        rows, cols = self.mission.shape
        return float(rows + cols + 4 * self.pad_cells)


def cut_patch(raster: np.ndarray, row0: int, col0: int, size: int, fill: bool = False) -> np.ndarray:
    """raster[row0 : row0 + size, col0 : col0 + size], `fill` beyond the raster (any dtype)."""
    return cut(raster, row0, row0 + size, col0, col0 + size, fill)


def cut(raster: np.ndarray, row0: int, row1: int, col0: int, col1: int, fill: bool = False) -> np.ndarray:
    out = np.full((row1 - row0, col1 - col0), fill, dtype=raster.dtype)
    rows, cols = raster.shape
    r0, r1, c0, c1 = max(row0, 0), min(row1, rows), max(col0, 0), min(col1, cols)
    if r0 < r1 and c0 < c1:
        out[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = raster[r0:r1, c0:c1]
    return out


def _chessboard_transform(target: np.ndarray, dtype: type) -> np.ndarray:
    """scipy.ndimage.distance_transform_cdt(~target, "chessboard") as `dtype`, a row at a time:
    the same two raster passes of the 3 x 3 mask (exact for the chessboard metric), the one
    along a row as a running minimum, so nothing beyond the result and a few rows is held."""
    rows, cols = target.shape
    out = np.empty(target.shape, dtype=dtype)
    idx = np.arange(cols, dtype=np.int32)
    far = np.int32(rows + cols)  # beyond any distance: no target yet
    for downward in (True, False):
        prev = None
        for r in range(rows) if downward else range(rows - 1, -1, -1):
            e = np.where(target[r], np.int32(0), far) if downward else out[r].astype(np.int32)
            if prev is not None:  # the row before: straight and diagonal steps
                np.minimum(e, prev + 1, out=e)
                np.minimum(e[1:], prev[:-1] + 1, out=e[1:])
                np.minimum(e[:-1], prev[1:] + 1, out=e[:-1])
            if downward:  # left to right: min over k <= c of e[k] + (c - k)
                e = np.minimum.accumulate(e - idx) + idx
            else:  # right to left: min over k >= c of e[k] + (k - c)
                e = np.minimum.accumulate((e + idx)[::-1])[::-1] - idx
            out[r] = e
            prev = e
    return out
