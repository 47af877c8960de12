"""The DMPC stage loop (Algorithm 1 with the prediction step). Pure: numpy in, numpy out.

One stage: UAVs plan in id order. UAV i sees the UAVs within cd of it; those that already planned
this stage publish their path (the cells it will search count as searched for i, its positions
enter the sd check), the others are predicted to fly straight. Then every UAV flies all H steps,
marks its windows in its own map (Eq. 5), and the maps are fused (Eq. 6-7).

No clocks and no I/O: callers time `plan_stage` themselves (planner.offline, planner.daemon).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import distance_transform_cdt

from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig
from planner.de import run_de
from planner.fitness import PlanContext, score_paths
from planner.fusion import comm_matrix, fuse_maps
from planner.motion import fly, mark_windows, straight_positions
from planner.paths import all_sequences, decode_genes, gene_index, path_geometry, path_table, sequence_index
from planner.territory import territory_context

__all__ = [
    "Grid",
    "StagePlan",
    "SwarmState",
    "UavPlan",
    "coverage",
    "covered_fraction",
    "fly_stage",
    "initial_state",
    "plan_one",
    "plan_stage",
    "plan_uav",
]


@dataclass(frozen=True)
class Grid:
    """The mission raster and the geometry of the padded grids the fitness gathers from.

    mission: (rows, cols) bool. The flyable area is the raster plus `margin_cells` on every side;
    the padded grids add enough beyond that for any window of any H-step path from a flyable cell.
    """

    mission: np.ndarray
    margin_cells: int
    pad_cells: int

    @classmethod
    def for_config(cls, mission: np.ndarray, cfg: PlannerConfig) -> "Grid":
        margin = cfg.flyable_margin_cells
        return cls(np.asarray(mission, dtype=bool), margin, margin + cfg.horizon_steps + cfg.view_radius_cells + 1)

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
        (c0, r0), (c1, r1) = self.flyable_min, self.flyable_max
        return c0 <= col <= c1 and r0 <= row <= r1

    def clamp_flyable(self, col: int, row: int) -> tuple[int, int]:
        """The nearest flyable cell (a real vehicle may report a position beyond the margin)."""
        (c0, r0), (c1, r1) = self.flyable_min, self.flyable_max
        return min(max(col, c0), c1), min(max(row, r0), r1)

    def flat_index(self, col: int, row: int) -> int:
        return (row + self.pad_cells) * self.width + (col + self.pad_cells)

    def padded(self, raster: np.ndarray) -> np.ndarray:
        return np.pad(raster, self.pad_cells)


@dataclass(frozen=True)
class SwarmState:
    """positions (N, 2) (col, row); headings (N,); local_searched (N, rows, cols): each UAV's map;
    covered (rows, cols): the union of every window flown (what coverage counts)."""

    positions: np.ndarray
    headings: np.ndarray
    local_searched: np.ndarray
    covered: np.ndarray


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
    return covered_fraction(grid.mission, state.covered)


def covered_fraction(mission: np.ndarray, covered: np.ndarray) -> float:
    """Mission cells marked in `covered` / mission cells (the one coverage formula)."""
    return float(np.count_nonzero(covered & mission)) / float(np.count_nonzero(mission))


def initial_state(grid: Grid, starts: np.ndarray, cfg: PlannerConfig) -> SwarmState:
    """Every UAV at its start (col, row, heading) having seen its first window; maps fused once."""
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 3)
    positions, headings = starts[:, :2].copy(), starts[:, 2] % 8
    local = np.zeros((len(starts),) + grid.mission.shape, dtype=bool)
    for i, position in enumerate(positions):
        mark_windows(local[i], grid.mission, position[None], cfg.view_radius_cells)
    covered = local.any(axis=0)
    local = fuse_maps(local, comm_matrix(positions, cfg.comm_distance_cells), cfg.multi_hop_fusion)
    return SwarmState(positions, headings, local, covered)


def _context(
    grid: Grid, predicted: np.ndarray, col: int, row: int, others: np.ndarray, cfg: PlannerConfig
) -> PlanContext:
    unsearched = grid.padded(grid.mission & ~predicted)
    distance = None
    if cfg.fitness == "guided" and unsearched.any():
        distance = distance_transform_cdt(~unsearched, metric="chessboard").ravel()
    inside = 0 <= row < grid.mission.shape[0] and 0 <= col < grid.mission.shape[1]
    territory = None
    if cfg.fitness == "territory":  # the hook: planner.territory's gather grids, from what this UAV knows
        territory = territory_context(unsearched, grid.pad_cells, col, row, others, cfg)
    return PlanContext(
        unsearched_flat=np.append(unsearched.ravel(), False).view(np.uint8),
        distance_flat=distance,
        distance_max=float(sum(unsearched.shape)),
        width=grid.width,
        base_flat=grid.flat_index(col, row),
        start=(col, row),
        on_mission_cell=bool(inside and grid.mission[row, col]),
        flyable_min=grid.flyable_min,
        flyable_max=grid.flyable_max,
        others=others,
        territory=territory,
    )


def plan_uav(
    grid: Grid, ctx: PlanContext, heading: int, cfg: PlannerConfig, rng: np.random.Generator
) -> tuple[np.ndarray, int, int, bool | None]:
    """One UAV's decision: (turns (H,), dcov, violations, DE found the exact optimum or None)."""
    horizon, radius = cfg.horizon_steps, cfg.view_radius_cells
    if horizon <= EXACT_MAX_HORIZON_STEPS:
        table = path_table(horizon, radius, grid.width, heading)
        scores, dcov, violations = score_paths(table, ctx, cfg)
        if cfg.optimizer == "exact":
            best = int(np.argmax(scores))
            return all_sequences(horizon)[best].astype(np.int64), int(dcov[best]), int(violations[best]), None
        result = run_de(lambda genes: scores[gene_index(genes)], cfg, rng)
        best = int(sequence_index(result.turns))
        return result.turns.astype(np.int64), int(dcov[best]), int(violations[best]), bool(result.score >= scores.max())

    def evaluate(genes: np.ndarray) -> np.ndarray:
        return score_paths(path_geometry(decode_genes(genes), heading, radius, grid.width), ctx, cfg)[0]

    result = run_de(evaluate, cfg, rng)
    _, dcov, violations = score_paths(path_geometry(result.turns[None], heading, radius, grid.width), ctx, cfg)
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
    local_searched: np.ndarray,
    col: int,
    row: int,
    heading: int,
    published_paths: list[np.ndarray],
    neighbour_tracks: np.ndarray,
    cfg: PlannerConfig,
    rng: np.random.Generator,
) -> UavPlan:
    """Plan one UAV from (col, row, heading) with its own map. The cells of `published_paths`
    (each (k, 2)) count as searched (the prediction step); `neighbour_tracks` (m, H, 2) are the
    predicted positions of the UAVs in range, kept farther than sd step by step."""
    predicted = local_searched.copy()
    for cells in published_paths:
        mark_windows(predicted, grid.mission, cells, cfg.view_radius_cells)
    ctx = _context(grid, predicted, col, row, neighbour_tracks, cfg)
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
                state.local_searched[i],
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
    """
    local = state.local_searched.copy()
    covered = state.covered.copy()
    for i, cells in enumerate(flown_positions):
        if len(cells):
            mark_windows(local[i], grid.mission, np.asarray(cells), cfg.view_radius_cells)
            mark_windows(covered, grid.mission, np.asarray(cells), cfg.view_radius_cells)
    ends = np.array(
        [cells[-1] if len(cells) else p for cells, p in zip(flown_positions, state.positions)], dtype=np.int64
    )
    local = fuse_maps(local, comm_matrix(ends, cfg.comm_distance_cells), cfg.multi_hop_fusion)
    return replace(
        state,
        positions=ends,
        headings=np.asarray(end_headings, dtype=np.int64) % 8,
        local_searched=local,
        covered=covered,
    )
