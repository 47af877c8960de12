"""Baselines (planner.core.baselines): legal flight, the flyable area, coverage, lanes 3 apart, greedy's
choices, sd, determinism, and the lower bound of straight lanes."""

import math

import numpy as np
import pytest

from planner.catalogue import resolve_map
from planner.config import PlannerConfig
from planner.core.baselines import (
    BASELINES,
    Boustrophedon,
    greedy_stage,
    lower_bound_stages,
    safe_poses,
    transit_turns,
)
from planner.core.decsmu import Grid, SwarmState, initial_state
from planner.core.maps import load_map
from planner.core.motion import HEADING_VECTORS, fly
from planner.study.offline import run_offline


def small_map():
    """A 40 x 40 raster: a disc with a lake and a separate islet (non-convex, two parts)."""
    rows, cols = np.mgrid[0:40, 0:40]
    mission = (cols - 18) ** 2 + (rows - 20) ** 2 <= 14**2
    mission &= (cols - 20) ** 2 + (rows - 18) ** 2 > 4**2
    mission |= (cols >= 34) & (cols <= 37) & (rows >= 3) & (rows <= 8)
    return mission


STARTS = np.array([[2, 2, 7], [37, 37, 3], [20, 39, 2], [0, 20, 0]])


def assert_legal_and_flyable(result, starts, grid):
    """Every step is to a neighbour along a heading at most 45 deg off the previous one (never a
    stop), and every position is in the flyable area."""
    for path, (_, _, heading) in zip(result.paths, starts):
        steps = np.diff(path, axis=0)
        matches = (steps[:, None, :] == HEADING_VECTORS[None, :, :]).all(axis=2)
        assert matches.any(axis=1).all(), "a step that is no move"
        headings = np.concatenate([[heading], matches.argmax(axis=1)])
        change = np.diff(headings) % 8
        assert np.isin(change, (0, 1, 7)).all(), "a turn of more than 45 degrees"
        (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
        assert (path[:, 0] >= c0).all() and (path[:, 0] <= c1).all()
        assert (path[:, 1] >= r0).all() and (path[:, 1] <= r1).all()


@pytest.mark.parametrize("name", sorted(BASELINES))
@pytest.mark.parametrize("margin", [None, 2])
def test_baselines_fly_legally_in_the_flyable_area_and_cover_monotonically(name, margin):
    cfg = PlannerConfig(stages=40, horizon_steps=5, margin_cells=margin)
    mission = small_map()
    result = run_offline(mission, STARTS, cfg, plan=BASELINES[name]())
    grid = Grid.for_config(mission, cfg)
    assert_legal_and_flyable(result, STARTS, grid)
    assert result.paths.shape == (4, 40 * 5 + 1, 2)
    cov = np.array(result.coverage_per_stage)
    assert (np.diff(cov) >= 0).all()
    assert cov[-1] == 1.0  # 1,100 cells for 4 UAVs x 200 moves: both finish
    # the turns counted are the heading changes of the path flown
    assert sum(result.turns_per_uav) == sum(
        int(np.count_nonzero(np.diff(np.concatenate([[s[2]], _headings(p)])) % 8)) for p, s in zip(result.paths, STARTS)
    )


def _headings(path):
    steps = np.diff(path, axis=0)
    return (steps[:, None, :] == HEADING_VECTORS[None, :, :]).all(axis=2).argmax(axis=1)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_are_deterministic(name):
    cfg = PlannerConfig(stages=15, horizon_steps=5)
    a = run_offline(small_map(), STARTS, cfg.replace(seed=1), plan=BASELINES[name]())
    b = run_offline(small_map(), STARTS, cfg.replace(seed=7), plan=BASELINES[name]())
    assert np.array_equal(a.paths, b.paths)
    assert a.coverage_per_stage == b.coverage_per_stage


@pytest.mark.parametrize("orientation", ["columns", "rows"])
def test_boustrophedon_lanes_are_3_apart_and_cover_the_rectangle(orientation):
    mission_map = load_map(resolve_map("rectangle"))  # cols 15-84, rows 20-79
    cfg = PlannerConfig(stages=100)
    planner = Boustrophedon(orientation=orientation)
    result = run_offline(mission_map.mission, mission_map.start_array(4), cfg, plan=planner)
    assert result.coverage == 1.0
    axis = 0 if orientation == "columns" else 1  # the coordinate a lane keeps
    first = 15 + 1 if orientation == "columns" else 20 + 1
    last = 84 if orientation == "columns" else 79
    lane_coords = set()
    for path in result.paths:
        steps = np.diff(path, axis=0)
        along = (steps[:, axis] == 0) & (np.abs(steps[:, 1 - axis]) == 1)
        # straight runs of at least 10 moves along the lanes' direction, inside the mission's span
        run = 0
        for k, is_along in enumerate(along):
            run = run + 1 if is_along else 0
            if run >= 10:
                lane_coords.add(int(path[k + 1, axis]))
    assert lane_coords, "no lanes flown"
    assert {(c - first) % 3 for c in lane_coords} == {0}
    assert set(range(first, last + 1, 3)) <= lane_coords  # every lane of the rectangle is flown
    # a stage-budget's worth of stages: 99 % within a few stages of the straight-lane bound
    stages_99 = 1 + int(np.argmax(np.array(result.coverage_per_stage) >= 0.99))
    assert stages_99 <= lower_bound_stages(int(mission_map.mission.sum()), 0.99, 4, cfg.horizon_steps) + 10


def test_boustrophedon_uturn_is_n_ne_e_se_s():
    """Two lanes 3 columns apart on a strip: the join is 4 right turns (N, NE, E, SE, S)."""
    mission = np.zeros((30, 10), dtype=bool)
    mission[5:25, 2:8] = True  # lanes at columns 3 and 6
    cfg = PlannerConfig(n_uavs=1, stages=8, horizon_steps=5)
    starts = np.array([[3, 24, 2]])  # at the first lane's bottom, heading N
    result = run_offline(mission, starts, cfg, plan=Boustrophedon(orientation="columns"))
    headings = _headings(result.paths[0]).tolist()
    turn_at = headings.index(1)  # the first NE
    assert headings[turn_at - 1 : turn_at + 5] == [2, 1, 0, 7, 6, 6]
    assert result.paths[0][turn_at + 4, 0] - result.paths[0][turn_at, 0] == 3
    assert result.coverage == 1.0


def test_boustrophedon_skips_empty_lanes_and_crosses_water_straight():
    mission = np.zeros((30, 30), dtype=bool)
    mission[3:27, 2:5] = True  # lane at column 3
    mission[3:10, 17:20] = True  # lane at column 18, two stretches with water between
    mission[20:27, 17:20] = True
    cfg = PlannerConfig(n_uavs=1, stages=20, horizon_steps=5)
    result = run_offline(mission, np.array([[3, 26, 2]]), cfg, plan=Boustrophedon(orientation="columns"))
    assert result.coverage == 1.0
    done = 1 + int(np.argmax(np.array(result.coverage_per_stage) == 1.0))
    path = result.paths[0][: done * cfg.horizon_steps + 1]  # until covered (then it holds, anywhere in its band)
    # no lane is flown at the empty columns between (lanes 6, 9, 12, 15): no long straight run there
    for col in (6, 9, 12, 15):
        assert np.count_nonzero(path[:, 0] == col) < 8
    on_lane = path[(path[:, 0] == 18) & (path[:, 1] >= 10) & (path[:, 1] <= 19)]
    assert len(on_lane) >= 10  # the water between the stretches is crossed along the lane


def test_safe_poses_and_transit():
    cfg = PlannerConfig(horizon_steps=3, margin_cells=1)
    grid = Grid.for_config(np.ones((12, 12), dtype=bool), cfg)
    safe = safe_poses(grid)
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    # at the east edge heading east: no move stays in; one cell in heading north-east at the north
    # edge: already too late (east, then out); heading east one cell in: turn north along the edge
    assert not safe[0, :, c1 - c0].any()
    assert not safe[1, 0, c1 - 1 - c0]
    assert safe[0, 5 - r0, c1 - 1 - c0]
    assert safe[4, 5 - r0, c1 - c0]  # heading west at the east edge is fine
    # every safe pose has a safe successor
    for h in range(8):
        for r, c in zip(*np.nonzero(safe[h])):
            succ = [
                ((h + t) % 8, r + HEADING_VECTORS[(h + t) % 8][1], c + HEADING_VECTORS[(h + t) % 8][0])
                for t in (-1, 0, 1)
            ]
            assert any(0 <= rr < safe.shape[1] and 0 <= cc < safe.shape[2] and safe[hh, rr, cc] for hh, rr, cc in succ)
    turns = transit_turns(grid, (0, 0, 0), (0, 0, 4))  # turn round onto the opposite heading, same cell
    positions, headings = fly(0, 0, 0, turns)
    assert positions[-1].tolist() == [0, 0] and headings[-1] == 4
    assert len(turns) >= 4  # four 45-degree turns at least
    assert all(c0 <= c <= c1 and r0 <= r <= r1 for c, r in positions)


def _state(mission, positions, headings, cfg, searched=None):
    starts = np.column_stack([positions, headings])
    state = initial_state(Grid.for_config(mission, cfg), starts, cfg)
    if searched is not None:
        local = np.broadcast_to(searched | state.local_searched[0], state.local_searched.shape).copy()
        state = SwarmState(state.positions, state.headings, local, state.covered)
    return state


def test_greedy_takes_the_move_that_reveals_most():
    mission = np.zeros((20, 20), dtype=bool)
    mission[0:9, :] = True  # unsearched to the north only
    cfg = PlannerConfig(n_uavs=1, horizon_steps=1)
    state = _state(mission, [[10, 10]], [0], cfg)  # heading east, one row south of the area's edge
    plan = greedy_stage(Grid.for_config(mission, cfg), state, cfg)
    assert plan.turns[0].tolist() == [1]  # north-east sees 3 new cells; east and south-east none
    assert plan.new_cells[0] == 3


def test_greedy_breaks_ties_by_the_distance_to_the_unsearched():
    mission = np.ones((30, 30), dtype=bool)
    cfg = PlannerConfig(n_uavs=1, horizon_steps=3)
    searched = np.ones_like(mission)
    searched[2:4, 2:4] = False  # the only unsearched cells: far to the north-west
    state = _state(mission, [[20, 20]], [0], cfg, searched)  # heading east
    plan = greedy_stage(Grid.for_config(mission, cfg), state, cfg)
    assert plan.new_cells[0] == 0
    assert plan.turns[0].tolist() == [1, 1, 1]  # turns left round towards them


def test_greedy_keeps_sd_from_the_uav_that_planned_first():
    mission = np.ones((20, 40), dtype=bool)
    cfg = PlannerConfig(n_uavs=2, horizon_steps=6, safety_distance_cells=1.5)
    state = _state(mission, [[15, 10], [21, 10]], [0, 4], cfg)  # head-on, 6 cells apart
    plan = greedy_stage(Grid.for_config(mission, cfg), state, cfg)
    gaps = plan.positions[0] - plan.positions[1]
    assert ((gaps * gaps).sum(axis=1) > 1.5**2).all()
    assert plan.violations.tolist() == [0, 0]


def test_greedy_plans_from_its_own_map():
    """What a UAV out of cd has searched never steers another: its plan is the same as alone."""
    mission = np.ones((40, 80), dtype=bool)
    cfg = PlannerConfig(n_uavs=2, horizon_steps=5, comm_distance_cells=10.0)
    grid = Grid.for_config(mission, cfg)
    state = _state(mission, [[10, 20], [70, 20]], [0, 4], cfg)
    alone = greedy_stage(grid, state, cfg)
    local = state.local_searched.copy()
    local[1, :, :40] = True  # UAV 2 (out of range) has searched the west half: UAV 1 cannot know it
    other = greedy_stage(grid, SwarmState(state.positions, state.headings, local, state.covered), cfg)
    assert np.array_equal(alone.turns[0], other.turns[0])


def test_lower_bound_matches_its_formula_and_the_issue():
    for cells, k, horizon, fraction in [(5024, 4, 7, 0.99), (4200, 4, 7, 0.95), (2024, 3, 5, 0.999), (100, 4, 7, 0.2)]:
        for diagonal, per_move in ((False, 3), (True, 5)):
            s = lower_bound_stages(cells, fraction, k, horizon, diagonal=diagonal)
            assert k * (9 + per_move * horizon * s) >= math.ceil(fraction * cells - 1e-9)
            assert s == 0 or k * (9 + per_move * horizon * (s - 1)) < math.ceil(fraction * cells - 1e-9)
    # the issue's straight-lane figures for 99 % (4 UAVs, H = 7): circle, rectangle, non-convex, Oahu, Malta
    cells = [
        int(load_map(resolve_map(m)).mission.sum()) for m in ("circle", "rectangle", "nonconvex", "island", "malta")
    ]
    assert [lower_bound_stages(c, 0.99, 4, 7) for c in cells] == [59, 50, 59, 30, 24]


@pytest.mark.parametrize("seed", range(12))
def test_random_maps_fleets_and_margins_never_crash_nor_leave_the_flyable_area(seed):
    """Random small rasters, starts, H, margin (0 too), sd and fleet sizes: both baselines fly legal
    moves, and from a start that can stay in the flyable area for good they never leave it."""
    rng = np.random.default_rng(seed)
    rows, cols = (int(v) for v in rng.integers(6, 30, size=2))
    mission = rng.random((rows, cols)) < rng.uniform(0.1, 0.9)
    mission[rng.integers(rows), rng.integers(cols)] = True
    n = int(rng.integers(1, 9))
    cfg = PlannerConfig(
        n_uavs=n,
        horizon_steps=int(rng.integers(1, 9)),
        margin_cells=int(rng.integers(0, 4)),
        stages=int(rng.integers(1, 25)),
        safety_distance_cells=float(rng.uniform(0, 3)),
    )
    grid = Grid.for_config(mission, cfg)
    (c0, r0), (c1, r1) = grid.flyable_min, grid.flyable_max
    safe = safe_poses(grid)
    starts = np.column_stack([rng.integers(c0, c1 + 1, n), rng.integers(r0, r1 + 1, n), rng.integers(0, 8, n)])
    starts = np.array([s for s in starts if safe[s[2], s[1] - r0, s[0] - c0]] or [[c0 + 1, r0 + 1, 6]])
    if not safe[starts[0, 2], starts[0, 1] - r0, starts[0, 0] - c0]:
        pytest.skip("the flyable area is too small for any state to stay in it")
    for name in sorted(BASELINES):
        result = run_offline(mission, starts, cfg.replace(n_uavs=len(starts)), plan=BASELINES[name]())
        assert_legal_and_flyable(result, starts, grid)
        assert (np.diff(result.coverage_per_stage) >= 0).all()
