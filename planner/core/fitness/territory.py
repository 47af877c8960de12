"""The `territory` fitness: own ground first, holes before open ground, lanes along the searched edge.

An unsearched mission cell c is worth w(c) = 1 + enclosure (b(c) / 8)^2, b(c) its 8 neighbours that
are not unsearched, so a path alongside the searched edge closes on the last strip and a hole is
taken in passing. A path scores

    sum of w over its distinct window cells / (5 H) - turn_cost turns / H
    + look_ahead V(the cell look_ahead_cells beyond its end) - attraction d_end / d_max
    - edge_cost [its end headed out of the flyable area]

with d_end the chessboard distance from its end to the nearest unsearched cell of the UAV's own
territory (a Voronoi partition among itself and the UAVs in its range). In the end game a speck
(an 8-connected fragment of at most speck_cells) waits while a larger fragment of its territory
lies within speck_radius_cells. The weights are PlannerConfig.territory (planner.config.TerritoryWeights).

What a UAV knows is its own predicted map, its cell and the first cell of each in-range UAV's
predicted track; nothing else. The grids are computed on a patch of territory_radius_cells around
the UAV, cut from its bit-packed map by the core (decsmu), which also hands over the outward search
for the flat landscape's distances. Feasibility is the shared one (planner.core.fitness.base).
The rules, the options measured and left out, and the tuning: docs/design/territory.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_cdt, label
from scipy.ndimage import minimum as label_minimum
from scipy.optimize import linear_sum_assignment

from planner.config import PlannerConfig, TerritoryWeights
from planner.core.grid import Grid
from planner.core.motion import HEADING_VECTORS
from planner.core.paths import PathGeometry

__all__ = ["Territory", "TerritoryContext", "territory_context", "territory_radius_cells"]


# nearest(reach, select): exact chessboard distances ((2 reach + 1)^2, the UAV at the centre) to the
# nearest cell of select(unsearched box, its rect (row0, row1, col0, col1)) (None: every unsearched
# cell; territory's is a Territory, whose block test lets the search tell early that none is
# anywhere), by an outward search (decsmu._outward_distances); None when no cell is one
Nearest = Callable[[int, Callable[[np.ndarray, tuple[int, int, int, int]], np.ndarray] | None], np.ndarray | None]
_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity for scipy.ndimage.label
_AHEAD: dict[tuple[int, int, int], tuple[PathGeometry, np.ndarray]] = {}


@dataclass(frozen=True)
class TerritoryContext:
    """One UAV's gather grids, on the patch of territory_radius_cells around it (row-major, the UAV
    at its centre: decsmu._territory_context), each with a trailing 0.

    gain_flat: w(c) + offset on unsearched cells, 0 elsewhere: a path's sum over its window cells
    is offset x dcov + its gain, so one gather and one sum give both. dcov is read back exactly
    (offset, a power of two, exceeds any window's gain), and so is the gain: the float32 values are
    summed in float64, exactly, so a path's score does not depend on the order of its window
    cells (a path table's or DE's batch geometry beyond the tables). value_flat: V;
    distance_flat: d_end.
    """

    gain_flat: np.ndarray
    offset: float
    value_flat: np.ndarray
    distance_flat: np.ndarray
    distance_max: float
    horizon: int
    weights: TerritoryWeights
    edge_box: np.ndarray | None = None  # flyable (lo col, lo row, hi col, hi row) relative to the UAV, when near
    unsearched_patch: np.ndarray | None = None  # the patch the grids are laid out on (its centre: the UAV)
    gain_any: bool = True  # False: gain_flat is all 0 (no unsearched cell in reach), so is every path's sum
    value_any: bool = True  # False: value_flat is all 0

    def fitness(self, geom: PathGeometry, base_flat: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(score without feasibility, dcov: the new cells) for every path of `geom`."""
        n = len(geom.end_flat)
        k = self.weights
        if self.gain_any:  # the main cost of a stage: skipped in transit and once all is searched
            # float64: the float32 weights sum exactly, in any order of a path's window cells
            total = np.take(self.gain_flat, base_flat + geom.window_flat, mode="clip").sum(axis=1, dtype=np.float64)
            offset = self.offset
            cells = np.floor(total / offset)
            gain = total - cells * offset
        else:
            cells = gain = np.zeros(n, dtype=np.float32)
        if self.value_any:
            value = np.take(self.value_flat, base_flat + _ahead_flat(geom, width, k.look_ahead_cells), mode="clip")
        else:
            value = np.zeros(n, dtype=np.float32)
        d_end = np.take(self.distance_flat, base_flat + geom.end_flat, mode="clip") / self.distance_max
        fit = gain / (5.0 * self.horizon) - k.turn_cost * geom.n_turns / self.horizon
        if self.edge_box is not None:
            ahead = geom.steps[:, -1] + k.edge_ahead_cells * HEADING_VECTORS[geom.end_heading]
            out = ((ahead < self.edge_box[:2]) | (ahead > self.edge_box[2:])).any(axis=1)
            fit = fit - k.edge_cost * out
        return fit + k.look_ahead * value - k.attraction * d_end, cells.astype(np.int64)


def _ahead_flat(geom: PathGeometry, width: int, cells: int) -> np.ndarray:
    """Flat offsets of the cell `cells` ahead of each path's end, along its end heading."""
    key = (id(geom), width, cells)
    hit = _AHEAD.get(key)
    if hit is not None and hit[0] is geom:
        return hit[1]
    step = HEADING_VECTORS[geom.end_heading] * cells
    ahead = geom.end_flat + step[:, 1] * width + step[:, 0]
    if not geom.end_flat.flags.writeable:  # a cached table (paths.path_table): keep its offsets
        _AHEAD[key] = (geom, ahead)
    return ahead


def _flat(grid: np.ndarray) -> np.ndarray:
    """`grid` as a float32 flat grid plus a trailing 0 (the gathers' layout)."""
    return np.append(grid.ravel(), 0).astype(np.float32)


def _paste(shape: tuple[int, int], patch: np.ndarray, r: int, c: int) -> np.ndarray:
    """A float32 flat grid of `shape` plus a trailing 0: `patch` centred on (r, c), 0 elsewhere."""
    out = np.zeros(shape[0] * shape[1] + 1, dtype=np.float32)
    grid = out[:-1].reshape(shape)
    r0, c0 = r - patch.shape[0] // 2, c - patch.shape[1] // 2
    a0, b0 = max(r0, 0), max(c0, 0)
    a1, b1 = min(r0 + patch.shape[0], shape[0]), min(c0 + patch.shape[1], shape[1])
    grid[a0:a1, b0:b1] = patch[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
    return out


def _box_sum(a: np.ndarray, size: int) -> np.ndarray:
    """Sum of `a` over the size x size box centred on each cell, 0 beyond its edges (an integral
    image: cheaper than scipy.ndimage.uniform_filter on a patch this small)."""
    half = size // 2
    s = np.zeros((a.shape[0] + 2 * half + 1, a.shape[1] + 2 * half + 1), dtype=np.float32)
    s[half + 1 : half + 1 + a.shape[0], half + 1 : half + 1 + a.shape[1]] = a
    s = s.cumsum(axis=0).cumsum(axis=1)
    return s[size:, size:] - s[:-size, size:] - s[size:, :-size] + s[:-size, :-size]


def _own(rows: np.ndarray, cols: np.ndarray, neighbours: list[tuple[int, int]]) -> np.ndarray | None:
    """Cells at (rows, cols) relative to the UAV that are no nearer (chessboard) to any neighbour
    at a relative (dcol, drow) than to the UAV: its territory. None when it knows no neighbour."""
    if not neighbours:
        return None
    mine = np.maximum(np.abs(rows), np.abs(cols))
    own = np.ones(mine.shape, dtype=bool)
    for dc, dr in neighbours:
        own &= mine <= np.maximum(np.abs(rows - dr), np.abs(cols - dc))
    return own


def territory_radius_cells(cfg: PlannerConfig, weights: TerritoryWeights | None = None) -> int:
    """The radius of the patch around the UAV that the weights, box values and distances need."""
    k = cfg.territory if weights is None else weights
    r_gain = cfg.horizon_steps + cfg.view_radius_cells
    r_value = cfg.horizon_steps + k.look_ahead_cells
    return max(r_gain, r_value + k.look_box_cells // 2) + 1


def territory_context(
    around: Callable[[int], np.ndarray],
    col: int,
    row: int,
    others: np.ndarray,
    cfg: PlannerConfig,
    grid: Grid,
    weights: TerritoryWeights | None = None,
    unsearched_left: bool = True,
    nearest: Nearest | None = None,
) -> TerritoryContext:
    """The gather grids of the UAV at (col, row), from what it knows and nothing else:
    `around(radius)` (bool, (2 radius + 1)^2, centred on the UAV, False beyond the raster): the
    unsearched mission cells of its predicted map (decsmu._territory_context); `unsearched_left`:
    whether that map has any; `others` (m, H, 2): the predicted tracks of the UAVs in its range
    (their first cells place them in the territory partition); `grid` the mission's decsmu.Grid
    (its raster's shape, the flyable margin's bounds, distance_max). The grids are laid out on the
    patch of territory_radius_cells around the UAV; `nearest` (decsmu's outward search) gives the
    flat landscape's distances; without it, and for the options that partition the whole map, a
    square over the whole raster is read."""
    k = cfg.territory if weights is None else weights
    horizon = cfg.horizon_steps
    r_gain = horizon + cfg.view_radius_cells
    r_value = horizon + k.look_ahead_cells
    radius = territory_radius_cells(cfg, k)
    patch = around(radius)
    shape = patch.shape
    rows, cols = grid.mission.shape
    # the flat landscape's square: centred on the UAV, holding the whole raster
    whole_radius = max(row, rows - 1 - row, col, cols - 1 - col, radius)
    whole: list[np.ndarray] = []

    def whole_map() -> np.ndarray:
        if not whole:
            whole.append(around(whole_radius))
        return whole[0]

    pr = pc = whole_radius  # the UAV in the whole square
    cut = slice(whole_radius - radius, whole_radius + radius + 1)
    neighbours = [(int(track[0][0]) - col, int(track[0][1]) - row) for track in others] if k.own_territory else []
    span = np.arange(-radius, radius + 1)
    own = _own(span[:, None], span[None, :], neighbours)
    g, v = slice(radius - r_gain, radius + r_gain + 1), slice(radius - r_value, radius + r_value + 1)
    # a power of two above any window's gain: (2r + 1)^2 H cells at most, each worth 1 + ENCLOSURE at most
    offset = 2.0 ** np.ceil(np.log2((1.0 + k.enclosure) * (2 * cfg.view_radius_cells + 1) ** 2 * horizon + 1.0))
    gain_any = value_any = False
    if patch.any():
        near = patch.astype(np.float32)
        blocked = 9.0 - _box_sum(near, 3)  # beyond the patch counts as blocked; no path reads that far
        w = near * (1.0 + k.enclosure * (blocked / 8.0) ** 2)
        if own is not None and k.neighbour_weight != 1.0:
            w = np.where(own, w, np.float32(k.neighbour_weight) * w)
        gain_flat = _paste(shape, np.where(near[g, g] > 0, w[g, g] + np.float32(offset), 0), radius, radius)
        gain_any = bool(near[g, g].any())
        if k.look_ahead > 0.0:
            value = _box_sum(w, k.look_box_cells) / np.float32(k.look_box_cells**2)
            value_flat = _paste(shape, value[v, v], radius, radius)
            value_any = bool(value[v, v].any())
        else:  # the look-ahead off: no box values to read
            value_flat = np.zeros(patch.size + 1, dtype=np.float32)
    else:  # nothing unsearched near (transit, or all searched): every path finds nothing, sees nothing ahead
        gain_flat = value_flat = np.zeros(patch.size + 1, dtype=np.float32)
    balanced = None
    if k.balance_iterations and neighbours and unsearched_left:
        balanced = _balanced(whole_map(), pr, pc, neighbours, k.balance_iterations)
        own = balanced[cut, cut]
    target = patch if own is None else patch & own
    wide = None  # the speck rule's distances, from the box of speck_radius_cells around the UAV
    if (
        k.speck_radius_cells
        and unsearched_left
        and k.end_game == "nearest"
        and balanced is None
        and np.count_nonzero(target) <= 5 * horizon  # under a stage's work of its own left in the patch
        and (not target.any() or _specks(target, k.speck_cells, inside=False).any())
    ):
        # pieces of at most speck_cells in the patch (specks, or the tips of larger fragments
        # beyond it), or nothing of its own: the box tells which, and the larger ones come first
        half = max(k.speck_radius_cells, radius)
        span_box = np.arange(-half, half + 1)
        mine = _own(span_box[:, None], span_box[None, :], neighbours)
        box = around(half)
        if mine is not None:
            box &= mine
        larger = box & ~_specks(box, k.speck_cells)
        if larger.any():
            inner = slice(half - radius, half + radius + 1)
            wide = distance_transform_cdt(~larger, metric="chessboard")[inner, inner]
    if wide is not None:
        distance_flat = _flat(wide)
    elif target.any():  # work of its own near: distances within the patch (every path ends inside it)
        distance_flat = _paste(shape, distance_transform_cdt(~target, metric="chessboard"), radius, radius)
    elif unsearched_left and nearest is not None and k.end_game == "nearest" and balanced is None:
        # the flat landscape: the nearest unsearched cell of its territory anywhere, else any (an
        # outward search: boxes around the UAV, not the whole raster)
        distance = None
        if neighbours:
            distance = nearest(radius, Territory(row, col, tuple(neighbours)))
        if distance is None:
            distance = nearest(radius, None)
        if distance is None:  # counted as left but none found: nothing to head for
            distance = np.zeros(shape, dtype=np.int32)
        distance_flat = _flat(distance)
    elif unsearched_left:  # the options' flat landscape (and callers without `nearest`): the whole raster
        u = whole_map()
        target = u
        own = _own(np.arange(u.shape[0])[:, None] - pr, np.arange(u.shape[1])[None, :] - pc, neighbours)
        if balanced is not None:
            own = balanced
        if k.end_game == "assign":
            target = _assigned(u, pr, pc, neighbours, k.fragment_cells)
            if own is not None and (target & own).any():
                target = target & own
        elif own is not None and (u & own).any():
            target = u & own
        distance = distance_transform_cdt(~target, metric="chessboard")[cut, cut]
        distance_flat = _flat(distance)
    else:  # all searched: back over the raster, where it circles (not along the flyable area's edge)
        r_abs, c_abs = row + span[:, None], col + span[None, :]
        outside = np.maximum(np.maximum(-r_abs, r_abs - (rows - 1)), np.maximum(-c_abs, c_abs - (cols - 1)))
        distance_flat = _flat(np.maximum(outside, 0))
    edge_box = None
    if k.edge_cost > 0.0:
        margin = cfg.flyable_margin_cells
        box = np.array([-margin - col, -margin - row, cols - 1 + margin - col, rows - 1 + margin - row])
        if min(-box[0], -box[1], box[2], box[3]) < horizon + k.edge_ahead_cells:
            edge_box = box
    return TerritoryContext(
        gain_flat,
        float(offset),
        value_flat,
        distance_flat,
        grid.distance_max,
        horizon,
        k,
        edge_box,
        patch,
        gain_any,
        value_any,
    )


@dataclass(frozen=True)
class Territory:
    """The territory (_own) of the UAV at (col, row) among its neighbours (relative (dcol, drow)),
    as the outward search's `select`: select(box, rect) keeps the box's cells in it."""

    row: int
    col: int
    neighbours: tuple[tuple[int, int], ...]

    def __call__(self, box: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
        return box & _own(*_relative(rect, self.row, self.col), list(self.neighbours))

    def holds(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Whether cells at (rows, cols), relative to the UAV (broadcast), are in it."""
        return _own(rows, cols, list(self.neighbours))

    def may_hold(self, rows: np.ndarray, cols: np.ndarray, size: int) -> np.ndarray:
        """Whether the squares of size x size cells with first (top left) cells at (rows, cols),
        relative to the UAV, may hold a cell of it: False only when none does. A cell is in it
        when g = (its distance to a neighbour) - (its distance to the UAV) >= 0 for each
        neighbour. Between the diagonals through the UAV its distance is linear and g convex, so
        on a square g is greatest at a corner, where such a diagonal crosses an edge, or at the
        UAV: 13 cells of the square (each clipped into it), where each neighbour's g is tried."""
        r0, c0 = np.asarray(rows)[:, None], np.asarray(cols)[:, None]
        r1, c1 = r0 + (size - 1), c0 + (size - 1)
        at_rows = np.concatenate([r0, r0, r1, r1], axis=1)  # the edges r = r0, r1 ...
        cross_cols = np.clip(np.concatenate([r0, -r0, r1, -r1], axis=1), c0, c1)  # ... crossed where c = +-r
        at_cols = np.concatenate([c0, c0, c1, c1], axis=1)  # the edges c = c0, c1 ...
        cross_rows = np.clip(np.concatenate([c0, -c0, c1, -c1], axis=1), r0, r1)  # ... crossed where r = +-c
        pts_r = np.concatenate([r0, r0, r1, r1, at_rows, cross_rows, np.clip(0, r0, r1)], axis=1)
        pts_c = np.concatenate([c0, c1, c0, c1, cross_cols, at_cols, np.clip(0, c0, c1)], axis=1)
        mine = np.maximum(np.abs(pts_r), np.abs(pts_c))
        may = np.ones(len(r0), dtype=bool)
        for dc, dr in self.neighbours:
            may &= (np.maximum(np.abs(pts_r - dr), np.abs(pts_c - dc)) - mine).max(axis=1) >= 0
        return may


def _relative(rect: tuple[int, int, int, int], row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows (column vector) and cols (row vector) of `rect` (row0, row1, col0, col1) relative to (col, row)."""
    rows = np.arange(rect[0], rect[1], dtype=np.int32)[:, None] - np.int32(row)
    return rows, np.arange(rect[2], rect[3], dtype=np.int32)[None, :] - np.int32(col)


def _specks(cells: np.ndarray, most: int, inside: bool = True) -> np.ndarray:
    """The cells of `cells`' specks: its 8-connected fragments of at most `most` cells; with
    `inside`, only those that lie inside it (one touching its border may go on beyond: not one)."""
    labels, n = label(cells, structure=_EIGHT)
    if not n:
        return np.zeros(cells.shape, dtype=bool)
    speck = np.bincount(labels.ravel(), minlength=n + 1) <= most
    speck[0] = False
    if inside:
        speck[labels[0]] = speck[labels[-1]] = speck[labels[:, 0]] = speck[labels[:, -1]] = False
    return speck[labels]


def _balanced(u: np.ndarray, pr: int, pc: int, neighbours: list[tuple[int, int]], iterations: int) -> np.ndarray:
    """The unsearched cells of `u` that are this UAV's in a partition balanced like DARP: each cell
    to the UAV (itself, its neighbours) of least chessboard distance minus that UAV's offset, the
    offsets moved `iterations` times toward equal counts of cells."""
    rr, cc = np.nonzero(u)
    uavs = [(pr, pc)] + [(pr + dr, pc + dc) for dc, dr in neighbours]
    d = np.array([np.maximum(np.abs(rr - r), np.abs(cc - c)) for r, c in uavs], dtype=np.float64)
    offset = np.zeros(len(uavs))
    fair = len(rr) / len(uavs)
    for _ in range(iterations):
        counts = np.bincount(np.argmin(d - offset[:, None], axis=0), minlength=len(uavs))
        offset += 2.0 * (fair - counts) / fair
    out = np.zeros(u.shape, dtype=bool)
    out[rr, cc] = np.argmin(d - offset[:, None], axis=0) == 0
    return out


def _assigned(u: np.ndarray, pr: int, pc: int, neighbours: list[tuple[int, int]], fragment_cells: int) -> np.ndarray:
    """The unsearched fragment (8-connected) the UAV at padded (pr, pc) is assigned among itself and
    its neighbours (relative (dcol, drow)): a least-total-distance assignment (Hungarian,
    chessboard distance to a fragment's nearest cell), a fragment of s cells taking up to
    ceil(s / fragment_cells) UAVs. Every UAV is assigned when there are enough fragments; one left
    over heads for its nearest fragment."""
    labels, n = label(u, structure=_EIGHT)
    rr, cc = np.nonzero(u)
    lab = labels[rr, cc]
    index = np.arange(1, n + 1)
    uavs = [(pr, pc)] + [(pr + dr, pc + dc) for dc, dr in neighbours]
    cost = np.array([label_minimum(np.maximum(np.abs(rr - r), np.abs(cc - c)), lab, index) for r, c in uavs])
    cost = cost.reshape(len(uavs), n)
    sizes = np.bincount(lab, minlength=n + 1)[1:]
    copies = np.minimum(len(uavs), np.ceil(sizes / fragment_cells)).astype(np.int64)
    slots = np.repeat(np.arange(n), copies)
    rows, cols = linear_sum_assignment(cost[:, slots])
    mine = cols[rows == 0]
    fragment = int(slots[mine[0]]) if len(mine) else int(np.argmin(cost[0]))
    return labels == fragment + 1
