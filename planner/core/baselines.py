"""Baseline planners to compare DECSMU with, and the lower bound of straight lanes (docs/design/algorithm.md, "Measures and bounds"). Pure numpy.

Both baselines fly the same world as DECSMU: the three non-hoverable moves (planner.core.motion), the
(2r+1)^2 view window, the flyable area of `decsmu.Grid`, H-step stages, the same start state
(`decsmu.initial_state`) and the same stage loop: each is a `plan(grid, state, cfg, rng) ->
StagePlan` callable that `planner.study.offline.run_offline(..., plan=...)` flies, so coverage, turns,
paths and planning time are measured by the code that measures DECSMU.

Boustrophedon (`Boustrophedon`, planned once, at the first stage, from the whole map):
  - Lanes run north-south, 3 cells apart for r = 1 (a lane at column c covers columns c-1..c+1):
    lane k at column c_min + 1 + 3k, c_min the westmost mission column. A lane with no mission cell
    is skipped. A lane is flown from its first to its last mission row; water or a notch in between
    is crossed straight (along one column that is the shortest way to the lane's next stretch
    anyway; no cellular decomposition is attempted).
  - Consecutive lanes 3 columns apart are joined by the flyable U-turn N, NE, E, SE, S (4 turns of
    one sign, 3 columns in 3 moves, and its mirror images); both lanes then run to the row of the
    longer one. Lanes further apart (an empty lane skipped) are joined by the shortest flyable move
    sequence (a breadth-first search over (cell, heading) states inside the flyable area).
  - The lanes are split among the UAVs into contiguous bands (west to east), and UAVs are assigned
    to bands, so that the longest (transit + band) flight is as short as possible: a dynamic program
    over band boundaries for each assignment (every permutation up to 5 UAVs, else UAVs ordered by
    start column). A band's cost is its lane rows plus 4 moves per U-turn; transit is the exact
    shortest flyable sequence from the UAV's start pose to the band's nearest entry (either end lane,
    entering at its bottom heading N or its top heading S).
  - Both lane orientations are planned (north-south, and east-west by transposing the map); the one
    with the shorter longest flight is flown.
  - A UAV whose band is done holds by shuttling between its last two lanes (U-turns at the lane
    ends, the lanes stretched to the raster's height, so few turns and nothing new in sight: it does
    not help the others).
  - On a flyable area too small for a lane or a U-turn the plan is cut where it would leave the
    area for good, and flown on straight where that stays flyable, else turning.
  - sd is not planned for: bands are disjoint, and the steps within sd of another UAV are counted
    in StagePlan.violations.
Greedy one-step (`greedy_stage`): DECSMU's stage with a one-move horizon. UAVs plan in id order
with DECSMU's prediction step (the paths of UAVs in range that planned earlier this stage count as
searched; all UAVs in range are kept farther than sd, later ones predicted straight); each of the H
steps picks, of the 3 moves that keep the UAV in the flyable area for good, the one that reveals
most unsearched cells of its own predicted map (updated with its own earlier steps), then the
fewest sd conflicts first, ties broken by the Euclidean distance from the new cell to the nearest
unsearched cell (the chessboard distance would tie the three moves most of the time), then
straight, left, right. Maps are fused within cd by `decsmu.fly_stage`.

"In the flyable area for good" is a (cell, heading) state from which some infinite sequence of
moves stays in the flyable rectangle (`safe_poses`): a UAV at the edge heading out has already
turned in time. Deterministic: neither baseline draws a random number.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.ndimage import distance_transform_edt

from planner.config import PlannerConfig
from planner.core.decsmu import Grid, StagePlan, SwarmState
from planner.core.fusion import comm_matrix
from planner.core.motion import HEADING_VECTORS, fly, mark_windows, straight_positions, window_offsets

__all__ = [
    "BASELINES",
    "Boustrophedon",
    "greedy_stage",
    "lower_bound_stages",
    "safe_poses",
    "transit_turns",
    "travel_bound_stages",
]

_MOVE_ORDER = (0, 1, -1)  # straight, left, right: the fixed order of every tie-break
_PERMUTE_MAX_UAVS = 5  # band assignment tries every permutation up to this fleet size
_UNREACHABLE = 10**9  # the transit cost of a state no flyable sequence reaches


# --- the lower bound --------------------------------------------------------------------------


def lower_bound_stages(
    mission_cells: int, fraction: float, n_uavs: int, horizon_steps: int, radius_cells: int = 1, diagonal: bool = False
) -> int:
    """The fewest stages in which `n_uavs` UAVs could reveal `fraction` of the map.

    Each UAV sees its first window, (2r+1)^2 cells, and then at most 2r+1 new cells a move on a
    straight lane (3 for r = 1: K(9 + 3S) cells in S moves), or 4r+1 on a diagonal one (K(9 + 5S),
    the most any move can reveal). The bound is the smallest S/H stages whose moves reach
    ceil(fraction * mission_cells) cells: no overlap, no turns, no transit, no start outside.
    Only the diagonal figure bounds every planner; the straight-lane one bounds lane sweeps (a
    planner that flies diagonals over fresh ground, like the greedy one, can beat it).
    """
    side = 2 * radius_cells + 1
    per_move = 2 * side - 1 if diagonal else side
    needed = math.ceil(fraction * mission_cells - 1e-9) - n_uavs * side * side
    if needed <= 0:
        return 0
    return math.ceil(needed / (n_uavs * per_move * horizon_steps))


def travel_bound_stages(
    mission: np.ndarray,
    starts: np.ndarray,
    fraction: float,
    horizon_steps: int,
    radius_cells: int = 1,
    diagonal: bool = False,
) -> int:
    """lower_bound_stages with the flight to the mission counted: the UAV at start (col, row) sees
    no mission cell before max(0, d - r) moves, d its chessboard distance to the nearest one (a
    move changes each coordinate by at most 1), and is then given its whole first window and the
    lane's (or diagonal's) new cells a move, as lower_bound_stages gives each UAV from move 0.
    For starts over the mission it is lower_bound_stages; from the raster's corners of an island
    it is what the transit costs on top (Malta from the corners: 28 stages to 99 %, against 24)."""
    side = 2 * radius_cells + 1
    per_move = 2 * side - 1 if diagonal else side
    rows, cols = np.nonzero(mission)
    if not len(rows):
        return 0
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 3)
    d = np.maximum(np.abs(rows[None, :] - starts[:, 1:2]), np.abs(cols[None, :] - starts[:, 0:1])).min(axis=1)
    travel_moves = np.maximum(0, d - radius_cells)
    needed = math.ceil(fraction * len(rows) - 1e-9)
    stage = 0
    while True:
        moves = stage * horizon_steps - travel_moves  # moves flown after its window first reaches the mission
        arrived = moves >= 0
        if int(np.sum(arrived * (side * side + per_move * np.maximum(moves, 0)))) >= needed:
            return stage
        stage += 1


# --- flyable states and shortest move sequences ---------------------------------------------


def _shift(a: np.ndarray, dcol: int, drow: int) -> np.ndarray:
    """out[r + drow, c + dcol] = a[r, c]; what falls off the edge is lost, the rest is False."""
    out = np.zeros_like(a)
    rows, cols = a.shape
    out[max(drow, 0) : rows + min(drow, 0), max(dcol, 0) : cols + min(dcol, 0)] = a[
        max(-drow, 0) : rows - max(drow, 0), max(-dcol, 0) : cols - max(dcol, 0)
    ]
    return out


@lru_cache(maxsize=8)
def _safe_poses(cols: int, rows: int) -> np.ndarray:
    safe = np.ones((8, rows, cols), dtype=bool)
    while True:
        # ok[h]: the move along heading h from (c, r) lands on a safe state of heading h.
        ok = np.stack([_shift(safe[h], -int(HEADING_VECTORS[h][0]), -int(HEADING_VECTORS[h][1])) for h in range(8)])
        new = safe & (np.roll(ok, 1, axis=0) | ok | np.roll(ok, -1, axis=0))
        if np.array_equal(new, safe):
            new.setflags(write=False)
            return new
        safe = new


def safe_poses(grid: Grid) -> np.ndarray:
    """(8, rows, cols) bool over the flyable rectangle (index [h, row - r0, col - c0]): from this
    state some infinite sequence of the three moves stays in the flyable area (read-only)."""
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    return _safe_poses(c1 - c0 + 1, r1 - r0 + 1)


def _bfs(grid: Grid, col: int, row: int, heading: int) -> np.ndarray:
    """Fewest moves from (col, row, heading) to every safe state: int32 (8, rows, cols), -1 unreachable."""
    safe = safe_poses(grid)
    (c0, r0) = grid.flyable_min
    dist = np.full(safe.shape, -1, dtype=np.int32)
    frontier = np.zeros(safe.shape, dtype=bool)
    frontier[heading % 8, row - r0, col - c0] = True
    dist[frontier] = 0
    d = 0
    while frontier.any():
        d += 1
        turned = np.roll(frontier, 1, axis=0) | frontier | np.roll(frontier, -1, axis=0)  # new heading h from h-1..h+1
        nxt = np.stack([_shift(turned[h], int(HEADING_VECTORS[h][0]), int(HEADING_VECTORS[h][1])) for h in range(8)])
        frontier = nxt & safe & (dist < 0)
        dist[frontier] = d
    return dist


def _backtrack(grid: Grid, dist: np.ndarray, col: int, row: int, heading: int) -> np.ndarray:
    """The turns of a shortest sequence (from dist's start) ending in state (col, row, heading)."""
    (c0, r0) = grid.flyable_min
    d = int(dist[heading, row - r0, col - c0])
    if d < 0:
        raise ValueError(f"state ({col}, {row}, {heading}) is not reachable in the flyable area")
    turns = []
    c, r, h = col - c0, row - r0, heading
    for k in range(d, 0, -1):
        pc, pr = c - int(HEADING_VECTORS[h][0]), r - int(HEADING_VECTORS[h][1])
        for turn in _MOVE_ORDER:
            ph = (h - turn) % 8
            if dist[ph, pr, pc] == k - 1:
                turns.append(turn)
                c, r, h = pc, pr, ph
                break
        else:  # pragma: no cover - dist is a BFS layering, a predecessor always exists
            raise AssertionError("broken BFS layering")
    return np.array(turns[::-1], dtype=np.int64)


def _nearest_reachable(dist: np.ndarray, grid: Grid, target: tuple[int, int, int]) -> tuple[int, int, int] | None:
    """The reachable state nearest `target` (cell distance, then heading difference, then moves)."""
    (c0, r0) = grid.flyable_min
    h, r, c = np.nonzero(dist >= 0)
    if not len(h):
        return None
    far = np.maximum(np.abs(c + c0 - target[0]), np.abs(r + r0 - target[1]))
    turn = np.minimum((h - target[2]) % 8, (target[2] - h) % 8)
    k = np.lexsort((dist[h, r, c], turn, far))[0]
    return int(c[k] + c0), int(r[k] + r0), int(h[k])


def transit_turns(grid: Grid, start: tuple[int, int, int], target: tuple[int, int, int]) -> np.ndarray:
    """The shortest turn sequence from pose `start` (col, row, heading) to pose `target` that stays
    in the flyable area for good; raises ValueError if there is none."""
    return _backtrack(grid, _bfs(grid, *start), *target)


# --- boustrophedon ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Lane:
    col: int
    lo: int  # the northmost row the UAV must fly to see the lane's first mission row
    hi: int  # the southmost

    @property
    def cost(self) -> int:
        return self.hi - self.lo + 1 + 4


def _lanes(mission: np.ndarray, grid: Grid, radius: int) -> list[_Lane]:
    cols_with = np.flatnonzero(mission.any(axis=0))
    if not len(cols_with):
        return []
    width = 2 * radius + 1
    c_max_flyable = grid.flyable_max[0]
    lanes = []
    for centre in range(int(cols_with[0]) + radius, int(cols_with[-1]) + radius + 1, width):
        rows = np.flatnonzero(mission[:, max(centre - radius, 0) : centre + radius + 1].any(axis=1))
        if not len(rows):
            continue
        top, bottom = int(rows[0]), int(rows[-1])
        lo, hi = top + radius, bottom - radius
        if lo > hi:
            lo = hi = (top + bottom) // 2
        lanes.append(_Lane(min(centre, c_max_flyable), lo, hi))
    return lanes


def _entries(lane: _Lane) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """A lane's two entry poses: at its bottom heading N (2), at its top heading S (6)."""
    return (lane.col, lane.hi, 2), (lane.col, lane.lo, 6)


def _entry_cost(dist: np.ndarray, grid: Grid, pose: tuple[int, int, int]) -> int:
    (c0, r0) = grid.flyable_min
    col, row = pose[0] - c0, pose[1] - r0
    if not (0 <= row < dist.shape[1] and 0 <= col < dist.shape[2]):
        return _UNREACHABLE
    d = int(dist[pose[2], row, col])
    return d if d >= 0 else _UNREACHABLE


def _partition(lanes: list[_Lane], transit: np.ndarray, order: tuple[int, ...]) -> tuple[int, list[int]]:
    """Contiguous bands for UAVs `order` (west to east), minimising max(transit + band cost).

    transit[u, a, b]: UAV u's cost to enter band lanes a..b (inclusive). Returns (cost, band ends)."""
    n_lanes, k = len(lanes), len(order)
    prefix = np.concatenate([[0], np.cumsum([lane.cost for lane in lanes])])
    inf = 10**12
    # best[j][b]: the best max cost of bands 0..j with band j ending at lane b (empty bands allowed).
    best = np.full((k, n_lanes + 1), inf, dtype=np.int64)
    back = np.zeros((k, n_lanes + 1), dtype=np.int64)
    for j, u in enumerate(order):
        for b in range(n_lanes + 1):  # bands 0..j cover lanes 0..b-1
            for a in range(b + 1):  # band j is lanes a..b-1
                before = 0 if a == 0 and j == 0 else (best[j - 1][a] if j else inf)
                if before >= inf:
                    continue
                own = 0 if a == b else int(transit[u, a, b - 1] + prefix[b] - prefix[a])
                cost = max(before, own)
                if cost < best[j][b]:
                    best[j][b], back[j][b] = cost, a
    ends, b = [], n_lanes
    for j in range(k - 1, -1, -1):
        ends.append(b)
        b = int(back[j][b])
    return int(best[k - 1][n_lanes]), ends[::-1]


def _uturn(pose: tuple[int, int, int], sweep: int) -> np.ndarray:
    """The 4 turns that take a UAV heading N or S to the lane 3 columns along `sweep` (+1 east)."""
    heading = pose[2]
    turn = 1 if HEADING_VECTORS[(heading + 1) % 8][0] == sweep else -1
    return np.full(4, turn, dtype=np.int64)


class _Flight:
    """A turn sequence under construction, with the pose it ends in."""

    def __init__(self, col: int, row: int, heading: int):
        self.turns: list[np.ndarray] = []
        self.pose = (col, row, heading % 8)

    def add(self, turns: np.ndarray) -> None:
        turns = np.asarray(turns, dtype=np.int64)
        if len(turns):
            positions, headings = fly(*self.pose, turns)
            self.pose = (int(positions[-1, 0]), int(positions[-1, 1]), int(headings[-1]))
            self.turns.append(turns)

    def straight_to_row(self, row: int) -> None:
        self.add(np.zeros(max(abs(row - self.pose[1]), 0), dtype=np.int64))

    def go(self, grid: Grid, targets: tuple[tuple[int, int, int], ...], dist: np.ndarray | None = None) -> bool:
        """Fly the shortest flyable sequence to the nearest of `targets`; when none can be reached
        (a tiny flyable area), to the reachable state nearest the first. True if a target was reached."""
        dist = _bfs(grid, *self.pose) if dist is None else dist
        target = min(targets, key=lambda pose: _entry_cost(dist, grid, pose))
        reached = _entry_cost(dist, grid, target) < _UNREACHABLE
        if not reached:
            target = _nearest_reachable(dist, grid, targets[0])
            if target is None:
                return False
        self.add(_backtrack(grid, dist, *target))
        return reached

    def length(self) -> int:
        return sum(len(t) for t in self.turns)

    def all_turns(self) -> np.ndarray:
        return np.concatenate(self.turns) if self.turns else np.zeros(0, dtype=np.int64)


def _fly_lanes(grid: Grid, flight: _Flight, lanes: list[_Lane], until_moves: int | None = None) -> None:
    """Fly `lanes` in order from the entry of the first (flight.pose is there): straight runs, U-turns
    between lanes 3 columns apart, shortest flyable sequences between lanes further apart."""
    for i, lane in enumerate(lanes):
        if until_moves is not None and flight.length() >= until_moves:
            return
        nxt = lanes[i + 1] if i + 1 < len(lanes) else None
        if flight.pose[0] != lane.col or flight.pose[2] not in (2, 6):  # not on the lane: go to it
            if not flight.go(grid, _entries(lane)):
                continue  # no flyable way onto this lane (a tiny flyable area): the next one
        col, row, heading = flight.pose
        north = heading == 2
        end = lane.lo if north else lane.hi
        if nxt is not None and abs(nxt.col - lane.col) == 3:
            end = min(end, nxt.lo, row) if north else max(end, nxt.hi, row)
            flight.straight_to_row(end)
            flight.add(_uturn(flight.pose, 1 if nxt.col > lane.col else -1))
        else:
            end = min(end, row) if north else max(end, row)
            flight.straight_to_row(end)
            if nxt is not None:
                flight.go(grid, _entries(nxt))


def _hold_lanes(band: list[_Lane], grid: Grid) -> list[_Lane]:
    """Two lanes 3 columns apart to shuttle between once a band is done: its last two, or its last
    and the one beside it (inside the flyable area)."""
    last = band[-1]
    (c0, _), (c1, _) = grid.flyable_min, grid.flyable_max
    if len(band) > 1 and abs(band[-2].col - last.col) == 3:
        col = band[-2].col
    else:
        col = last.col - 3 if last.col - 3 >= c0 + 1 else last.col + 3
        if not c0 + 1 <= col <= c1 - 1:
            return []
    # the raster's whole height (few U-turns; those stay inside the raster, so flyable), in the band's columns
    lo, hi = 1, max(grid.mission.shape[0] - 2, 1)
    return [_Lane(col, lo, hi), _Lane(last.col, lo, hi)]


def _hold_safe(grid: Grid, flight: _Flight, moves: int) -> None:
    """Fly on, straight when that stays flyable for good, else left, else right."""
    safe = safe_poses(grid)
    (c0, r0) = grid.flyable_min
    turns = []
    col, row, heading = flight.pose
    for _ in range(moves):
        for turn in _MOVE_ORDER:
            h = (heading + turn) % 8
            c, r = col + int(HEADING_VECTORS[h][0]), row + int(HEADING_VECTORS[h][1])
            if 0 <= r - r0 < safe.shape[1] and 0 <= c - c0 < safe.shape[2] and safe[h, r - r0, c - c0]:
                break
        turns.append(turn)
        col, row, heading = c, r, h
    flight.add(np.array(turns, dtype=np.int64))


def _plan_orientation(grid: Grid, starts: np.ndarray, cfg: PlannerConfig, moves: int) -> tuple[int, list[np.ndarray]]:
    """North-south lanes on `grid`: (the longest planned flight until its band is done, turns per UAV)."""
    lanes = _lanes(grid.mission, grid, cfg.view_radius_cells)
    n = len(starts)
    flights = [_Flight(int(c), int(r), int(h)) for c, r, h in starts]
    if not lanes:
        for flight in flights:
            _hold_safe(grid, flight, moves)
        return 0, [f.all_turns() for f in flights]
    dists = [_bfs(grid, *flight.pose) for flight in flights]
    # transit[u, a, b]: the cheapest entry of band a..b for UAV u: an end lane, at its bottom or top.
    entry = np.array([[min(_entry_cost(d, grid, p) for p in _entries(lane)) for lane in lanes] for d in dists])
    transit = np.minimum(entry[:, :, None], entry[:, None, :])
    if n <= _PERMUTE_MAX_UAVS:
        orders = itertools.permutations(range(n))
    else:
        orders = iter([tuple(int(i) for i in np.argsort(starts[:, 0], kind="stable"))])
    best_cost, best_order, best_ends = None, (), []
    for order in orders:
        cost, ends = _partition(lanes, transit, order)
        if best_cost is None or cost < best_cost:
            best_cost, best_order, best_ends = cost, order, ends
    begin = 0
    for u, end in zip(best_order, best_ends):
        band, begin = lanes[begin:end], end
        flight = flights[u]
        if not band:
            _hold_safe(grid, flight, moves)
            continue
        options = [(band, pose) for pose in _entries(band[0])] + [(band[::-1], pose) for pose in _entries(band[-1])]
        band, pose = min(options, key=lambda option: _entry_cost(dists[u], grid, option[1]))
        flight.go(grid, (pose,), dists[u])
        _fly_lanes(grid, flight, band)
        hold = _hold_lanes(band, grid)
        while hold and flight.length() < moves:
            # shuttle: from the end of the band's last lane back to the other lane and again
            flown = flight.length()
            _fly_lanes(grid, flight, [hold[1], hold[0]] * 2 if flight.pose[0] == hold[1].col else hold * 2, moves)
            if flight.length() == flown:  # the hold lanes do not fit the flyable area
                break
        if flight.length() < moves:
            _hold_safe(grid, flight, moves - flight.length())
    return int(best_cost), [
        _guard(grid, tuple(int(v) for v in s), f.all_turns(), moves) for s, f in zip(starts, flights)
    ]


def _guard(grid: Grid, start: tuple[int, int, int], turns: np.ndarray, moves: int) -> np.ndarray:
    """The plan, cut where it would first leave the states that stay flyable for good (a lane
    or U-turn that does not fit a small flyable area) and flown on from there by `_hold_safe`."""
    safe = safe_poses(grid)
    (c0, r0) = grid.flyable_min
    positions, headings = fly(*start, turns)
    cols, rows = positions[:, 0] - c0, positions[:, 1] - r0
    inside = (cols >= 0) & (cols < safe.shape[2]) & (rows >= 0) & (rows < safe.shape[1])
    ok = inside.copy()
    ok[inside] = safe[headings[inside], rows[inside], cols[inside]]
    if ok.all():
        return turns
    cut = int(np.argmin(ok))
    flight = _Flight(*start)
    flight.add(turns[:cut])
    _hold_safe(grid, flight, max(moves - cut, 0))
    return flight.all_turns()


def _transposed_turns(turns: np.ndarray) -> np.ndarray:
    """Transposing the grid (col <-> row) mirrors it: left turns become right turns."""
    return -turns


def _transposed_heading(heading: int) -> int:
    """E (0) <-> S (6), N (2) <-> W (4): h -> 6 - h mod 8."""
    return (6 - heading) % 8


@dataclass
class Boustrophedon:
    """The boustrophedon baseline as a stage planner: call it like `decsmu.plan_stage`. It plans the
    whole mission at its first call (from that state's poses, for cfg.stages stages; it extends the
    hold pattern if called for more), then hands out H turns a stage. One object per run."""

    orientation: str | None = None  # "columns" (north-south lanes) or "rows"; None: the shorter
    turns: list[np.ndarray] = field(default_factory=list)
    stage: int = 0
    planned_cost_moves: int = 0

    def plan(self, grid: Grid, state: SwarmState, cfg: PlannerConfig) -> None:
        starts = np.column_stack([state.positions, state.headings]).astype(np.int64)
        moves = (cfg.stages + 1) * cfg.horizon_steps
        options = {}
        if self.orientation in (None, "columns"):
            options["columns"] = _plan_orientation(grid, starts, cfg, moves)
        if self.orientation in (None, "rows"):
            grid_t = Grid(grid.mission.T.copy(), grid.margin_cells, grid.pad_cells)
            starts_t = np.column_stack([starts[:, 1], starts[:, 0], [_transposed_heading(h) for h in starts[:, 2]]])
            cost, turns = _plan_orientation(grid_t, starts_t, cfg, moves)
            options["rows"] = (cost, [_transposed_turns(t) for t in turns])
        self.orientation = min(options, key=lambda k: options[k][0])
        self.planned_cost_moves, self.turns = options[self.orientation]

    def __call__(self, grid: Grid, state: SwarmState, cfg: PlannerConfig, rng: np.random.Generator | None = None):
        if not self.turns:
            self.plan(grid, state, cfg)
        horizon = cfg.horizon_steps
        k = self.stage
        self.stage += 1
        turns, positions, headings = [], [], []
        for i, planned in enumerate(self.turns):
            stage_turns = planned[k * horizon : (k + 1) * horizon]
            if len(stage_turns) < horizon:  # asked for more stages than planned: fly on, flyably
                flight = _Flight(int(state.positions[i, 0]), int(state.positions[i, 1]), int(state.headings[i]))
                flight.add(stage_turns)
                _hold_safe(grid, flight, horizon - len(stage_turns))
                stage_turns = flight.all_turns()
            p, h = fly(int(state.positions[i, 0]), int(state.positions[i, 1]), int(state.headings[i]), stage_turns)
            turns.append(stage_turns)
            positions.append(p)
            headings.append(h)
        positions = np.array(positions)
        return StagePlan(
            turns=np.array(turns),
            positions=positions,
            headings=np.array(headings),
            new_cells=_new_cells(grid, state, positions, cfg),
            violations=_sd_conflicts(positions, cfg.safety_distance_cells),
            de_found_optimum=None,
        )


def _new_cells(grid: Grid, state: SwarmState, positions: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
    """Cells each UAV's stage reveals in its own map (dCov as flown)."""
    out = []
    for i, cells in enumerate(positions):
        seen = state.local_searched[i].copy()
        mark_windows(seen, grid.mission, cells, cfg.view_radius_cells)
        out.append(int(np.count_nonzero(seen)) - int(np.count_nonzero(state.local_searched[i])))
    return np.array(out, dtype=np.int64)


def _sd_conflicts(positions: np.ndarray, sd: float) -> np.ndarray:
    """Per UAV: the steps at which another UAV is within sd (positions (N, H, 2))."""
    gaps = positions[:, None, :, :] - positions[None, :, :, :]
    close = (gaps * gaps).sum(axis=3) <= sd * sd  # (N, N, H)
    close[np.arange(len(positions)), np.arange(len(positions))] = False
    return np.count_nonzero(close.any(axis=1), axis=1).astype(np.int64)


# --- greedy one-step ------------------------------------------------------------------------


def _greedy_path(
    grid: Grid,
    predicted: np.ndarray,
    pose: tuple[int, int, int],
    tracks: np.ndarray,
    cfg: PlannerConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """One UAV's H greedy steps: (turns, positions, headings, planned new cells, sd conflicts)."""
    safe = safe_poses(grid)
    (c0, r0) = grid.flyable_min
    pad, radius, sd2 = grid.pad_cells, cfg.view_radius_cells, cfg.safety_distance_cells**2
    unsearched = grid.padded(grid.mission & ~predicted)
    offsets = window_offsets(radius)
    distance = None  # Euclidean distance to the nearest unsearched cell, recomputed after a reveal
    col, row, heading = pose
    turns, positions, headings = [], [], []
    new_total = conflicts = 0
    for k in range(cfg.horizon_steps):
        candidates = []
        for order, turn in enumerate(_MOVE_ORDER):
            h = (heading + turn) % 8
            c, r = col + int(HEADING_VECTORS[h][0]), row + int(HEADING_VECTORS[h][1])
            inside = 0 <= r - r0 < safe.shape[1] and 0 <= c - c0 < safe.shape[2]
            unsafe = 0 if inside and safe[h, r - r0, c - c0] else 1
            sd_hits = sum(1 for track in tracks if (track[k, 0] - c) ** 2 + (track[k, 1] - r) ** 2 <= sd2)
            new = 0 if unsafe else int(unsearched[r + pad + offsets[:, 1], c + pad + offsets[:, 0]].sum())
            candidates.append([unsafe, sd_hits, -new, 0, order, turn, h, c, r])
        best_key = min(cand[:3] for cand in candidates)
        tied = [cand for cand in candidates if cand[:3] == best_key]
        if len(tied) > 1:
            if distance is None:
                distance = distance_transform_edt(~unsearched) if unsearched.any() else np.zeros(unsearched.shape)
            for cand in tied:
                cand[3] = _distance_at(distance, cand[8] + pad, cand[7] + pad)
        unsafe, sd_hits, neg_new, _, _, turn, heading, col, row = min(tied)
        if neg_new:
            unsearched[row + pad + offsets[:, 1], col + pad + offsets[:, 0]] = False
            distance = None
        new_total -= neg_new
        conflicts += sd_hits + unsafe
        turns.append(turn)
        positions.append((col, row))
        headings.append(heading)
    return (
        np.array(turns, dtype=np.int64),
        np.array(positions, dtype=np.int64),
        np.array(headings, dtype=np.int64),
        new_total,
        conflicts,
    )


def _distance_at(distance: np.ndarray, row: int, col: int) -> float:
    """distance[row, col]; beyond the padded grid (a UAV that started heading out of the flyable
    area and had to leave it), the edge's value plus the way to the edge."""
    rows, cols = distance.shape
    r, c = min(max(row, 0), rows - 1), min(max(col, 0), cols - 1)
    return float(distance[r, c]) + max(abs(row - r), abs(col - c))


def greedy_stage(
    grid: Grid, state: SwarmState, cfg: PlannerConfig, rng: np.random.Generator | None = None
) -> StagePlan:
    """The greedy one-step baseline for one stage; call it like `decsmu.plan_stage` (rng unused)."""
    n, horizon = len(state.positions), cfg.horizon_steps
    linked = comm_matrix(state.positions, cfg.comm_distance_cells)
    plans: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = []
    for i in range(n):
        in_range = np.flatnonzero(linked[i])
        predicted = state.local_searched[i].copy()
        for j in in_range:
            if j < i:
                mark_windows(predicted, grid.mission, plans[j][1], cfg.view_radius_cells)
        tracks = np.array(
            [
                plans[j][1]
                if j < i
                else straight_positions(*(int(v) for v in state.positions[j]), int(state.headings[j]), horizon)
                for j in in_range
            ],
            dtype=np.int64,
        ).reshape(-1, horizon, 2)
        pose = (int(state.positions[i, 0]), int(state.positions[i, 1]), int(state.headings[i]))
        plans.append(_greedy_path(grid, predicted, pose, tracks, cfg))
    return StagePlan(
        turns=np.array([p[0] for p in plans]),
        positions=np.array([p[1] for p in plans]),
        headings=np.array([p[2] for p in plans]),
        new_cells=np.array([p[3] for p in plans], dtype=np.int64),
        violations=np.array([p[4] for p in plans], dtype=np.int64),
        de_found_optimum=None,
    )


# name -> a fresh stage planner for one run (a boustrophedon keeps its plan: one object per run)
BASELINES = {
    "boustrophedon": Boustrophedon,
    "greedy": lambda: greedy_stage,
}
