"""The DMPC stage loop (Algorithm 1 with the prediction step). Pure: numpy in, numpy out.

One stage: UAVs plan in id order. UAV i sees the UAVs within cd of it; those that already planned
this stage publish their path (the cells it will search count as searched for i, its positions
enter the sd check), the others are predicted to fly straight. Then every UAV flies all H steps,
marks its windows in its own map (Eq. 5), and the maps are fused (Eq. 6-7).

No clocks and no I/O: callers time `plan_stage` themselves (planner.study.offline, planner.serve.daemon).

Large fleets and maps: nothing a UAV does in a stage touches the whole map.
  - Maps are `fusion.PackedMaps`: a bit a cell per UAV, fused along the communication graph with
    only what changed since the pair last shared (a new link compares two packed maps once).
  - Planning reads a patch: a UAV's paths only see cells within H + r of it (`PlanContext`). The
    guided fitness needs, at each path end, the chessboard distance to the nearest unsearched
    mission cell. An outward search (boxes doubling from 2 (H + r) + r + 1) finds d0, the start's
    distance; every cell of the patch is within d0 + (H + r) of its nearest unsearched cell, which
    is within d0 + 2 (H + r) of the start, so distances computed on that box alone are exact on
    the patch (min over the box's rows of max(row gap, gap along the row): `_chessboard`).
    The work grows with d0 (the end game, when the nearest unsearched cell is far), not the map.
    And a UAV in transit (no searched cell within m0 + 2 (H + r), m0 its distance to the
    mission) reads its distances from the mission's own field (`Grid.mission_distance`, once a
    map): a byte test of its packed map, whatever d0. The territory fitness's search of a UAV's
    own territory learns from squares of 8 x 8 cells when it holds nothing (`_territory_empty`).
  - The predicted map (the UAV's map plus its neighbours' published windows) is never built: the
    published cells not in the UAV's map are a short list laid over each box read.
  - `fly_stage` marks the flown windows and updates `covered` and its count in place.
A vehicle that leaves the flyable area (a fallback path: every path infeasible) is planned for
where it is: patches beyond the raster read as searched non-mission cells and distances stay
exact, so the steps outside count as violations and the least-violating path leads it back.
No-fly zones (Grid.forbidden) reach planning the same way: the forbidden cells of a UAV's patch
go into its PlanContext and a step onto one is a violation, so a path into a zone is taken only
when every path violates and it violates least.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig
from planner.core.de import run_de
from planner.core.fitness import PlanContext, score_paths
from planner.core.fitness.territory import Territory, TerritoryContext, territory_context
from planner.core.fusion import PackedMaps, comm_matrix, unique_cells
from planner.core.grid import Grid, cut, cut_patch
from planner.core.motion import fly, straight_positions, window_cells, window_pairs
from planner.core.paths import (
    INDEX_MAX_HORIZON_STEPS,
    all_sequences,
    decode_genes,
    gene_index,
    path_geometry,
    path_table,
    sequence_index,
)

__all__ = [
    "Grid",
    "MapView",
    "StagePlan",
    "SwarmState",
    "UavPlan",
    "coverage",
    "covered_fraction",
    "cut_patch",
    "fly_stage",
    "initial_state",
    "plan_one",
    "plan_stage",
    "plan_uav",
]


@dataclass(frozen=True)
class MapView:
    """UAV `index`'s map in a fleet's PackedMaps, read a box at a time."""

    maps: PackedMaps
    index: int

    def box(self, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        return self.maps.box(self.index, row0, row1, col0, col1)

    def get(self, flat: np.ndarray) -> np.ndarray:
        return self.maps.get(self.index, flat)

    def box_any(self, row0: int, row1: int, col0: int, col1: int) -> bool:
        return self.maps.box_any(self.index, row0, row1, col0, col1)

    def unsearched_cells(self, grid: "Grid") -> int:
        return grid.n_mission_cells - int(self.maps.known[self.index])


@dataclass(frozen=True)
class _DenseMap:
    """A (rows, cols) bool map (planner.serve.scheduler keeps its maps so) behind MapView's interface."""

    searched: np.ndarray

    def box(self, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        return cut(self.searched, row0, row1, col0, col1)

    def get(self, flat: np.ndarray) -> np.ndarray:
        return self.searched.ravel()[flat]

    def box_any(self, row0: int, row1: int, col0: int, col1: int) -> bool:
        return bool(cut(self.searched, row0, row1, col0, col1).any())

    def unsearched_cells(self, grid: "Grid") -> int:
        return int(np.count_nonzero(grid.mission & ~self.searched))


@dataclass(frozen=True)
class SwarmState:
    """positions (N, 2) (col, row); headings (N,); maps: each UAV's map (bit-packed);
    covered (rows, cols): the union of every window flown (what coverage counts), covered_cells
    its count. `fly_stage` advances maps and covered in place: a state it was given is used up."""

    positions: np.ndarray
    headings: np.ndarray
    maps: PackedMaps
    covered: np.ndarray
    covered_cells: int | None = None

    def __post_init__(self) -> None:
        # Built by hand from dense (N, rows, cols) maps (tests, planner.core.baselines): packed here, once.
        if not isinstance(self.maps, PackedMaps):
            object.__setattr__(self, "maps", PackedMaps.from_dense(np.asarray(self.maps, dtype=bool)))
        if self.covered_cells is None:
            object.__setattr__(self, "covered_cells", int(np.count_nonzero(self.covered)))

    @property
    def local_searched(self) -> "UnpackedMaps":
        """Every UAV's map as (rows, cols) bool on demand: local_searched[i] unpacks UAV i's map
        (a whole map: baselines, tests, plots; not the stage loop); np.asarray gives (N, rows, cols)."""
        return UnpackedMaps(self.maps)


class UnpackedMaps:
    """PackedMaps read as dense bool maps, one UAV at a time (see SwarmState.local_searched)."""

    def __init__(self, maps: PackedMaps) -> None:
        self._maps = maps
        self.shape = (len(maps),) + maps.shape

    def __len__(self) -> int:
        return len(self._maps)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._maps.dense(range(len(self._maps))[i])

    def copy(self) -> np.ndarray:
        return np.asarray(self)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        stacked = np.stack([self._maps.dense(i) for i in range(len(self._maps))])
        return stacked if dtype is None else stacked.astype(dtype)


@dataclass(frozen=True)
class StagePlan:
    """turns (N, H) in {-1, 0, 1}; positions (N, H, 2); headings (N, H); new_cells (N,): dCov as
    planned; violations (N,): 0 when the path is feasible; de_found_optimum (N,): whether DE's path
    scores as the exact optimum (None for the exact optimiser, or when H is beyond the tables)."""

    turns: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    new_cells: np.ndarray
    violations: np.ndarray
    de_found_optimum: np.ndarray | None


def coverage(grid: Grid, state: SwarmState) -> float:
    """Coverage ratio: mission cells searched by the union of all windows / mission cells."""
    return float(state.covered_cells) / float(grid.n_mission_cells)


def covered_fraction(mission: np.ndarray, covered: np.ndarray) -> float:
    """Mission cells marked in `covered` / mission cells (the one coverage formula)."""
    return float(np.count_nonzero(covered & mission)) / float(np.count_nonzero(mission))


def _mark_covered(covered: np.ndarray, cells: np.ndarray) -> int:
    """Mark flat `cells` in `covered` (in place); how many were not marked yet."""
    flat = covered.reshape(-1)
    new = cells[~flat[cells]]
    flat[new] = True
    return len(new)


def initial_state(grid: Grid, starts: np.ndarray, cfg: PlannerConfig) -> SwarmState:
    """Every UAV at its start (col, row, heading) having seen its first window; maps fused once."""
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 3)
    positions, headings = starts[:, :2].copy(), starts[:, 2] % 8
    maps = PackedMaps(len(starts), grid.mission.shape)
    covered = np.zeros(grid.mission.shape, dtype=bool)
    uavs, cells = _flown_cells(grid, positions[:, None, :], cfg)
    maps.mark(uavs, cells)
    count = _mark_covered(covered, unique_cells(cells))
    maps.fuse(comm_matrix(positions, cfg.comm_distance_cells), cfg.multi_hop_fusion)
    return SwarmState(positions, headings, maps, covered, count)


def _flown_cells(grid: Grid, flown_positions, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(uav, flat cell) of every mission cell in the windows each UAV flew (pairs may repeat)."""
    lengths = [len(cells) for cells in flown_positions]
    if not sum(lengths):
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    positions = np.concatenate([np.asarray(c, dtype=np.int64).reshape(-1, 2) for c in flown_positions])
    owners = np.repeat(np.arange(len(lengths)), lengths)
    return window_pairs(grid.mission, owners, positions, cfg.view_radius_cells)


_FAR = 2**29  # beyond any distance (int32): a row of a box with no unsearched cell


def _row_gaps(box: np.ndarray) -> np.ndarray:
    """For each cell of `box` (bool), the distance along its row to the nearest True (>= _FAR: none)."""
    idx = np.arange(box.shape[1], dtype=np.int32)
    before = np.where(box, idx, np.int32(-_FAR))
    np.maximum.accumulate(before, axis=1, out=before)
    np.subtract(idx, before, out=before)
    after = np.where(box, idx, np.int32(_FAR))[:, ::-1]
    np.minimum.accumulate(after, axis=1, out=after)
    after = after[:, ::-1]
    np.subtract(after, idx, out=after)
    return np.minimum(before, after, out=before)


def _chessboard(gaps: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Exact chessboard distance to the nearest True of the box at cells rows x cols of it, from
    its `_row_gaps`: min over the box's rows u of max(|row - u|, gap along row u)."""
    apart = np.abs(rows[:, None] - np.arange(len(gaps))[None, :]).astype(np.int32)
    return np.maximum(apart[:, :, None], gaps[:, cols][None, :, :]).min(axis=1)


def _unsearched_box(grid: Grid, known: MapView | _DenseMap, extra: np.ndarray, rect: tuple[int, int, int, int]):
    """Unsearched mission cells of the predicted map on rows rect[0]..rect[1]-1, cols rect[2]..rect[3]-1."""
    row0, row1, col0, col1 = rect
    searched = known.box(row0, row1, col0, col1)
    if len(extra):
        er, ec = divmod(extra, grid.mission.shape[1])
        inside = (er >= row0) & (er < row1) & (ec >= col0) & (ec < col1)
        searched[er[inside] - row0, ec[inside] - col0] = True
    return cut(grid.mission, row0, row1, col0, col1) & ~searched


def _box_around(grid: Grid, row: int, col: int, radius: int, reach: int) -> tuple[int, int, int, int]:
    """The cells within `radius` of (col, row) that can be unsearched (those in the mission's
    bounding box: nothing beyond it can), with the patch of `reach` around it always inside:
    (row0, row1, col0, col1)."""
    row0, row1, col0, col1 = grid.mission_bounds
    return (
        max(row - radius, min(row0, row - reach)),
        min(row + radius + 1, max(row1, row + reach + 1)),
        max(col - radius, min(col0, col - reach)),
        min(col + radius + 1, max(col1, col + reach + 1)),
    )


def _reader(
    grid: Grid, known: MapView | _DenseMap, extra: np.ndarray
) -> Callable[[tuple[int, int, int, int]], np.ndarray]:
    """rect -> the unsearched mission cells of the predicted map on it (_unsearched_box)."""
    return lambda rect: _unsearched_box(grid, known, extra, rect)


def _searched_any(
    known: MapView | _DenseMap, extra: np.ndarray, cols: int
) -> Callable[[tuple[int, int, int, int]], bool]:
    """rect -> whether any cell of it is searched in the predicted map (`known` or `extra`, flat cells)."""

    def any_in(rect: tuple[int, int, int, int]) -> bool:
        row0, row1, col0, col1 = rect
        if known.box_any(row0, row1, col0, col1):
            return True
        er, ec = divmod(extra, cols)
        return bool(((er >= row0) & (er < row1) & (ec >= col0) & (ec < col1)).any())

    return any_in


_BLOCK_CELLS = 8  # the side of the squares _territory_empty tests at once (a packed byte's width)


def _territory_empty(grid: Grid, known: MapView, row: int, col: int, territory: Territory) -> bool:
    """Whether no unsearched cell of UAV `known`'s map (published cells not counted) lies in
    `territory` anywhere (False: maybe one does). Squares of 8 x 8 cells (8 rows of a packed byte)
    holding an unsearched mission cell, those the territory may reach (Territory.may_hold, asked
    of squares of 64 x 64 cells first), and their cells one by one: work in the mission's cells
    / 64 and the territory's border, not in the cells of a box around the UAV."""
    b = _BLOCK_CELLS
    row0, row1, col0, col1 = grid.mission_bounds
    row1 = row0 + -(-(row1 - row0) // b) * b  # whole squares: the rows beyond the raster read as searched
    byte0, byte1 = col0 // b, -(-col1 // b)
    unsearched = np.zeros((row1 - row0, byte1 - byte0), dtype=np.uint8)
    end = min(row1, grid.mission.shape[0])
    mission = grid.mission_bits[row0:end, byte0:byte1]
    unsearched[: end - row0] = mission & ~known.maps.bits[known.index, row0:end, byte0:byte1]
    squares = unsearched.reshape(-1, b, byte1 - byte0)  # (square rows, 8 rows, bytes)
    holding = squares.any(axis=1)  # (square rows, bytes): the squares with an unsearched cell
    wide = np.zeros((-(-holding.shape[0] // b) * b, -(-holding.shape[1] // b) * b), dtype=bool)
    wide[: holding.shape[0], : holding.shape[1]] = holding
    wide = wide.reshape(wide.shape[0] // b, b, wide.shape[1] // b, b).any(axis=(1, 3))  # squares of 64 x 64
    rows, bytes_ = np.nonzero(wide)
    wide[rows, bytes_] = territory.may_hold(row0 + b * b * rows - row, b * (byte0 + b * bytes_) - col, b * b)
    holding &= np.repeat(np.repeat(wide, b, axis=0), b, axis=1)[: holding.shape[0], : holding.shape[1]]
    rows, bytes_ = np.nonzero(holding)
    near = territory.may_hold(row0 + b * rows - row, b * (byte0 + bytes_) - col, b)
    rows, bytes_ = rows[near], bytes_[near]
    if not len(rows):
        return True
    cells = np.unpackbits(squares[rows, :, bytes_][:, :, None], axis=-1).view(bool)  # (squares, 8 rows, 8 cols)
    offsets = np.arange(b)
    cell_rows = (row0 + b * rows - row)[:, None, None] + offsets[None, :, None]
    cell_cols = (b * (byte0 + bytes_) - col)[:, None, None] + offsets[None, None, :]
    return not (cells & territory.holds(cell_rows, cell_cols)).any()


def _mission_distance_at(grid: Grid, row: int, col: int, reach: int) -> tuple[int, np.ndarray] | None:
    """(the chessboard distance of (col, row) to the nearest mission cell, those of the
    (2 reach + 1)^2 cells around it) from Grid.mission_distance; None when the square is not all
    inside its padded field (or the raster has no mission cell)."""
    pad = grid.pad_cells
    r0, c0 = row - reach + pad, col - reach + pad
    rows, cols = grid.mission.shape
    if (
        not grid.n_mission_cells
        or min(r0, c0) < 0
        or r0 + 2 * reach >= rows + 2 * pad
        or c0 + 2 * reach >= cols + 2 * pad
    ):
        return None
    field = grid.mission_distance
    return int(field[row + pad, col + pad]), field[r0 : r0 + 2 * reach + 1, c0 : c0 + 2 * reach + 1]


def _outward_distances(
    grid: Grid,
    read: Callable[[tuple[int, int, int, int]], np.ndarray],
    row: int,
    col: int,
    reach: int,
    radius: int,
    select: Callable[[np.ndarray, tuple[int, int, int, int]], np.ndarray] | None = None,
    first: tuple[tuple[int, int, int, int], np.ndarray] | None = None,
    searched_any: Callable[[tuple[int, int, int, int]], bool] | None = None,
    none_anywhere: Callable[[], bool] | None = None,
) -> np.ndarray | None:
    """Exact chessboard distances, at the (2 reach + 1)^2 cells around (col, row), to the nearest
    target cell (module docstring): the targets are select(box, rect) of each unsearched box
    read(rect) (default: the box's cells); boxes doubling from `radius` (`first`: the first one,
    already read) until one holds a target, then one box of d0 + 2 reach. None when no cell of the
    raster is a target.

    No target is nearer than the nearest mission cell, m0 away (Grid.mission_distance, computed
    once for the map): the search starts at m0. And when every unsearched cell is a target (no
    `select`) and `searched_any(rect)` says no cell within m0 + 2 reach is searched, the mission's
    distances are the answer, read from that field: each cell of the square is within m0 + reach
    of its nearest mission cell, which is then within m0 + 2 reach of (col, row), so unsearched.
    A UAV in transit to the mission, far from it, then costs a box test of its packed map (N / 8
    bytes for N cells) instead of boxes of (2 d0)^2 cells. `none_anywhere()`, asked once the first
    box holds no target, may tell that no cell is one (True): None at once, not after boxes out to
    the whole mission (_territory_empty)."""
    pick = (lambda b, _: b) if select is None else select
    mission = _mission_distance_at(grid, row, col, reach)
    if mission is not None:
        m0, near = mission
        if (
            select is None
            and searched_any is not None
            and not searched_any(_box_around(grid, row, col, m0 + 2 * reach, reach))
        ):
            return near.astype(np.int32)
        if m0 > radius:  # no mission cell, so no target, in a smaller box
            radius, first = m0, None
    if first is None:
        rect = _box_around(grid, row, col, radius, reach)
        first = rect, read(rect)
    rect, box = first[0], pick(first[1], first[0])
    while not box.any():  # outward: boxes doubling until one holds a target
        bounds = grid.mission_bounds
        if rect[0] <= bounds[0] and rect[1] >= bounds[1] and rect[2] <= bounds[2] and rect[3] >= bounds[3]:
            return None
        if none_anywhere is not None and none_anywhere():
            return None
        none_anywhere = None  # asked once
        radius *= 2
        rect = _box_around(grid, row, col, radius, reach)
        box = pick(read(rect), rect)
    r, c = row - rect[0], col - rect[2]  # the start in the box
    low, high = -1, radius  # d0: no target within `low`, one within `high`
    while high - low > 1:
        mid = (low + high) // 2
        if box[max(r - mid, 0) : r + mid + 1, max(c - mid, 0) : c + mid + 1].any():
            high = mid
        else:
            low = mid
    need = _box_around(grid, row, col, high + 2 * reach, reach)
    if high + 2 * reach <= radius:
        box = box[need[0] - rect[0] : need[1] - rect[0], need[2] - rect[2] : need[3] - rect[2]]
    else:
        box = pick(read(need), need)
    rows_in = np.arange(row - reach, row + reach + 1) - need[0]
    cols_in = np.arange(col - reach, col + reach + 1) - need[2]
    return _chessboard(_row_gaps(box), rows_in, cols_in)


def _context(
    grid: Grid,
    known: np.ndarray | MapView,
    col: int,
    row: int,
    others: np.ndarray,
    cfg: PlannerConfig,
    published_cells: np.ndarray | None = None,
) -> PlanContext:
    """What UAV at (col, row) knows, as patches: `known` is its map (a MapView, or a (rows, cols)
    bool array), `published_cells` the flat mission cells its neighbours' published paths search."""
    known = known if isinstance(known, MapView) else _DenseMap(np.asarray(known, dtype=bool))
    extra = np.zeros(0, dtype=np.int64)
    if published_cells is not None and len(published_cells):
        extra = published_cells[~known.get(published_cells)]
    if cfg.fitness == "territory":
        return _territory_context(grid, known, extra, col, row, others, cfg)
    reach = cfg.horizon_steps + cfg.view_radius_cells  # every window cell and end of an H-step path
    guided = cfg.fitness == "guided" and known.unsearched_cells(grid) > len(extra)
    # The first box: exact distances on the patch when d0 <= r + 1 (a UAV along the frontier: its
    # own window is searched, the next cell out is not).
    search = 2 * reach + cfg.view_radius_cells + 1 if guided else reach
    rect = _box_around(grid, row, col, search, reach)
    box = _unsearched_box(grid, known, extra, rect)
    patch = (
        slice(row - reach - rect[0], row + reach + 1 - rect[0]),
        slice(col - reach - rect[2], col + reach + 1 - rect[2]),
    )
    unsearched = box[patch]
    distance = None
    if guided:
        near = _outward_distances(
            grid,
            _reader(grid, known, extra),
            row,
            col,
            reach,
            search,
            first=(rect, box),
            searched_any=_searched_any(known, extra, grid.mission.shape[1]),
        )
        if near is None:
            raise AssertionError("unsearched cells counted but none found")
        distance = np.append(near.ravel(), int(grid.distance_max))
    return _patch_context(grid, unsearched, col, row, others, distance_flat=distance)


def _patch_context(
    grid: Grid,
    unsearched: np.ndarray,
    col: int,
    row: int,
    others: np.ndarray,
    distance_flat: np.ndarray | None = None,
    territory: TerritoryContext | None = None,
) -> PlanContext:
    """The PlanContext of the UAV at (col, row) whose paths gather from `unsearched`, the square
    patch centred on it (fitness.PlanContext's layout)."""
    radius = unsearched.shape[0] // 2
    width = 2 * radius + 1
    inside = 0 <= row < grid.mission.shape[0] and 0 <= col < grid.mission.shape[1]
    forbidden = None  # the no-fly cells of the patch, when it holds any (fitness.base.violations)
    if grid.forbidden is not None:
        patch = cut_patch(grid.forbidden, row - radius, col - radius, width)
        if patch.any():
            forbidden = np.append(patch.ravel(), False).view(np.uint8)
    return PlanContext(
        unsearched_flat=np.append(unsearched.ravel(), False).view(np.uint8),
        distance_flat=distance_flat,
        distance_max=grid.distance_max,
        width=width,
        base_flat=radius * width + radius,
        patch_origin=(col - radius, row - radius),
        start=(col, row),
        on_mission_cell=bool(inside and grid.mission[row, col]),
        flyable_min=grid.flyable_min,
        flyable_max=grid.flyable_max,
        others=others,
        territory=territory,
        forbidden_flat=forbidden,
    )


def _territory_context(
    grid: Grid,
    known: MapView | _DenseMap,
    extra: np.ndarray,
    col: int,
    row: int,
    others: np.ndarray,
    cfg: PlannerConfig,
) -> PlanContext:
    """The territory fitness's context (planner.core.fitness.territory): its grids on a patch around the UAV,
    cut from the UAV's predicted map (its map and the published windows `extra`) square by square;
    in its flat landscape the distances come from the outward search guided uses."""
    read = _reader(grid, known, extra)
    searched_any = _searched_any(known, extra, grid.mission.shape[1])

    def around(radius: int) -> np.ndarray:
        return read((row - radius, row + radius + 1, col - radius, col + radius + 1))

    def nearest(reach: int, select: Callable[[np.ndarray, tuple[int, int, int, int]], np.ndarray] | None):
        none_anywhere = None
        if isinstance(select, Territory) and isinstance(known, MapView):
            none_anywhere = partial(_territory_empty, grid, known, row, col, select)
        return _outward_distances(
            grid, read, row, col, reach, reach, select, searched_any=searched_any, none_anywhere=none_anywhere
        )

    territory = territory_context(
        around, col, row, others, cfg, grid, unsearched_left=known.unsearched_cells(grid) > len(extra), nearest=nearest
    )
    return _patch_context(grid, territory.unsearched_patch, col, row, others, territory=territory)


def plan_uav(
    grid: Grid, ctx: PlanContext, heading: int, cfg: PlannerConfig, rng: np.random.Generator
) -> tuple[np.ndarray, int, int, bool | None]:
    """One UAV's decision: (turns (H,), dcov, violations, DE found the exact optimum or None)."""
    horizon, radius = cfg.horizon_steps, cfg.view_radius_cells
    if horizon <= EXACT_MAX_HORIZON_STEPS:
        table = path_table(horizon, radius, ctx.width, heading)
        scores, dcov, violations = score_paths(table, ctx, cfg)
        if cfg.optimizer == "exact":
            best = int(np.argmax(scores))
            return all_sequences(horizon)[best].astype(np.int64), int(dcov[best]), int(violations[best]), None
        result = run_de(lambda genes: scores[gene_index(genes)], cfg, rng)
        best = int(sequence_index(result.turns))
        return result.turns.astype(np.int64), int(dcov[best]), int(violations[best]), bool(result.score >= scores.max())

    def evaluate(genes: np.ndarray) -> np.ndarray:
        geom = path_geometry(decode_genes(genes), heading, radius, ctx.width, packed=False)
        return score_paths(geom, ctx, cfg)[0]

    # Beyond the tables: each generation's trials with a new turn sequence (key: its index) through
    # the unpacked batch geometry; the others keep their parent's score.
    result = run_de(evaluate, cfg, rng, key=gene_index if horizon <= INDEX_MAX_HORIZON_STEPS else None)
    _, dcov, violations = score_paths(path_geometry(result.turns[None], heading, radius, ctx.width), ctx, cfg)
    return result.turns.astype(np.int64), int(dcov[0]), int(violations[0]), None


@dataclass(frozen=True)
class UavPlan:
    """One UAV's decision: turns (H,), positions (H, 2), headings (H,), planned new cells,
    violations (0: feasible), and whether DE found the exact optimum (None: not checked)."""

    turns: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    new_cells: int
    violations: int
    de_found_optimum: bool | None


def plan_one(
    grid: Grid,
    local_searched: np.ndarray | MapView,
    col: int,
    row: int,
    heading: int,
    published_paths: list[np.ndarray],
    neighbour_tracks: np.ndarray,
    cfg: PlannerConfig,
    rng: np.random.Generator,
) -> UavPlan:
    """Plan one UAV from (col, row, heading) with its own map (a MapView or a (rows, cols) bool
    array). The cells of `published_paths` (each (k, 2)) count as searched (the prediction step);
    `neighbour_tracks` (m, H, 2) are the predicted positions of the UAVs in range, kept farther
    than sd step by step."""
    published = None
    if published_paths:
        published = window_cells(grid.mission, np.concatenate(published_paths), cfg.view_radius_cells)
    ctx = _context(grid, local_searched, col, row, neighbour_tracks, cfg, published)
    turns, new_cells, violations, de_ok = plan_uav(grid, ctx, heading, cfg, rng)
    positions, headings = fly(col, row, heading, turns)
    return UavPlan(turns, positions, headings, new_cells, violations, de_ok)


def plan_stage(grid: Grid, state: SwarmState, cfg: PlannerConfig, rng: np.random.Generator) -> StagePlan:
    """Plan every UAV's H-step path for one stage (Algorithm 1 with the prediction step)."""
    n, horizon = len(state.positions), cfg.horizon_steps
    linked = comm_matrix(state.positions, cfg.comm_distance_cells)
    plans: list[UavPlan] = []
    for i in range(n):
        in_range = np.flatnonzero(linked[i])
        published = [plans[j].positions for j in in_range if j < i]
        tracks = [
            plans[j].positions
            if j < i
            else straight_positions(*(int(v) for v in state.positions[j]), int(state.headings[j]), horizon)
            for j in in_range
        ]
        col, row = (int(v) for v in state.positions[i])
        plans.append(
            plan_one(
                grid,
                MapView(state.maps, i),
                col,
                row,
                int(state.headings[i]),
                published,
                np.array(tracks, dtype=np.int64).reshape(-1, horizon, 2),
                cfg,
                rng,
            )
        )
    found = None
    if cfg.optimizer == "de" and horizon <= EXACT_MAX_HORIZON_STEPS:
        found = np.array([bool(p.de_found_optimum) for p in plans])
    return StagePlan(
        turns=np.array([p.turns for p in plans]),
        positions=np.array([p.positions for p in plans]),
        headings=np.array([p.headings for p in plans]),
        new_cells=np.array([p.new_cells for p in plans]),
        violations=np.array([p.violations for p in plans]),
        de_found_optimum=found,
    )


def fly_stage(
    grid: Grid, state: SwarmState, flown_positions: np.ndarray, end_headings: np.ndarray, cfg: PlannerConfig
) -> SwarmState:
    """Every UAV has flown `flown_positions` (N, k, 2): mark its windows, move it, fuse the maps.

    The offline run passes the plan's positions; the daemon passes the cells the vehicles reported.
    The maps and `covered` of `state` are advanced in place (no whole-map copy a stage): use the
    returned state from here on.
    """
    uavs, cells = _flown_cells(grid, flown_positions, cfg)
    state.maps.mark(uavs, cells)
    count = state.covered_cells + _mark_covered(state.covered, unique_cells(cells))
    ends = np.array(
        [cells[-1] if len(cells) else p for cells, p in zip(flown_positions, state.positions)], dtype=np.int64
    )
    state.maps.fuse(comm_matrix(ends, cfg.comm_distance_cells), cfg.multi_hop_fusion)
    return replace(
        state,
        positions=ends,
        headings=np.asarray(end_headings, dtype=np.int64) % 8,
        covered_cells=count,
    )
