"""The flat landscape's outward search (decsmu._outward_distances) with the mission's own distances
(Grid.mission_distance): exact distances, so the same plans as the search without them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_cdt

from planner.config import PlannerConfig
from planner.core import decsmu
from planner.core.decsmu import Grid, fly_stage, initial_state, plan_stage
from planner.core.fitness.territory import Territory, _own
from planner.core.fusion import PackedMaps
from planner.core.maps import MissionMap


def _blobs(rng: np.random.Generator, shape: tuple[int, int], count: int) -> np.ndarray:
    mission = np.zeros(shape, dtype=bool)
    for _ in range(count):
        r, c = rng.integers(0, shape[0] - 4), rng.integers(0, shape[1] - 4)
        mission[r : r + rng.integers(2, 12), c : c + rng.integers(2, 12)] = True
    return mission


@pytest.mark.parametrize("seed", range(4))
def test_mission_distance_is_the_chessboard_transform_of_the_padded_raster(seed):
    rng = np.random.default_rng(seed)
    mission = _blobs(rng, (int(rng.integers(1, 60)), int(rng.integers(1, 60))), 2) | (rng.random((1, 1)) < 1)
    grid = Grid.for_config(mission, PlannerConfig())
    want = distance_transform_cdt(~grid.padded(mission), metric="chessboard")
    assert grid.mission_distance.dtype == np.uint16
    assert np.array_equal(grid.mission_distance, want)


def test_packed_box_any_is_the_dense_boxs_any():
    rng = np.random.default_rng(0)
    for _ in range(500):
        shape = (int(rng.integers(1, 10)), int(rng.integers(1, 40)))
        dense = rng.random((2,) + shape) < rng.uniform(0.0, 0.05)
        maps = PackedMaps.from_dense(dense)
        r0, r1 = sorted(rng.integers(-3, shape[0] + 3, 2))
        c0, c1 = sorted(rng.integers(-3, shape[1] + 3, 2))
        want = dense[1, max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)].any()
        assert maps.box_any(1, r0, r1, c0, c1) == want


@pytest.mark.parametrize("seed", range(8))
def test_outward_distances_with_the_mission_field_are_the_whole_rasters(seed):
    """Searched ground near the UAV or not, with published cells or not: the distances equal a
    whole-raster transform of the predicted map's unsearched cells."""
    rng = np.random.default_rng(seed)
    mission = _blobs(rng, (70, 90), 3)
    searched = mission & (rng.random(mission.shape) < rng.choice([0.0, 0.5, 0.95]))
    col, row = int(rng.integers(-5, 95)), int(rng.integers(-5, 75))
    known = decsmu._DenseMap(searched)
    extra = np.flatnonzero(mission & ~searched)[: int(rng.integers(0, 4))]
    unsearched = mission & ~searched
    unsearched.ravel()[extra] = False
    if not unsearched.any():
        pytest.skip("all searched")
    grid = Grid.for_config(mission, PlannerConfig(fitness="territory"))
    reach = 15
    got = decsmu._outward_distances(
        grid,
        decsmu._reader(grid, known, extra),
        row,
        col,
        reach,
        reach,
        searched_any=decsmu._searched_any(known, extra, mission.shape[1]),
    )
    pad = 2 * reach + max(abs(col), abs(row), 100)
    whole = distance_transform_cdt(~np.pad(unsearched, pad), metric="chessboard")
    want = whole[row + pad - reach : row + pad + reach + 1, col + pad - reach : col + pad + reach + 1]
    assert np.array_equal(got, want)


def _run(mission: np.ndarray, n_uavs: int, cfg: PlannerConfig, stages: int) -> list[np.ndarray]:
    grid = Grid.for_config(mission, cfg)
    state = initial_state(grid, MissionMap("sea", mission, None, (), "sea").start_array(n_uavs), cfg)
    rng = np.random.default_rng(cfg.seed)
    turns = []
    for _ in range(stages):
        plan = plan_stage(grid, state, cfg, rng)
        state = fly_stage(grid, state, plan.positions, plan.headings[:, -1], cfg)
        turns.append(plan.turns)
    return turns


@pytest.mark.parametrize("fitness", ["territory", "guided"])
def test_plans_are_those_of_the_search_without_the_mission_field(monkeypatch, fitness):
    """An island in a wide sea, UAVs from the border (in transit: the field's case), some in range
    of each other (territory's own-ground search): the same turns, stage by stage, as the
    search that reads boxes of the map only (the core before the field)."""
    mission = np.zeros((90, 90), dtype=bool)
    mission[30:62, 35:60] = True
    mission[40:44, 45:50] = False
    cfg = PlannerConfig(fitness=fitness, seed=1)
    clear = []  # searches the field answered: nothing searched near
    searched_any = decsmu._searched_any

    def counted(*args):
        test = searched_any(*args)
        return lambda rect: clear.append(not test(rect)) or not clear[-1]

    empty = []  # own-territory searches told at once that no target is anywhere
    territory_empty = decsmu._territory_empty

    def told(*args):
        empty.append(territory_empty(*args))
        return empty[-1]

    monkeypatch.setattr(decsmu, "_searched_any", counted)
    monkeypatch.setattr(decsmu, "_territory_empty", told)
    fast = _run(mission, 12, cfg, 8)
    assert sum(clear) > 10 and not all(clear), clear  # the field answered many, not all
    if fitness == "territory":
        assert any(empty) and not all(empty), empty
    monkeypatch.setattr(decsmu, "_mission_distance_at", lambda *args: None)
    monkeypatch.setattr(decsmu, "_territory_empty", lambda *args: False)
    slow = _run(mission, 12, cfg, 8)
    assert all(np.array_equal(a, b) for a, b in zip(fast, slow, strict=True))


def test_territory_may_hold_a_square_exactly_with_one_neighbour_and_never_misses_with_more():
    rng = np.random.default_rng(0)
    for _ in range(300):
        neighbours = tuple((int(c), int(r)) for c, r in rng.integers(-20, 21, (rng.integers(1, 4), 2)))
        territory = Territory(0, 0, neighbours)
        size = int(rng.choice([1, 3, 8]))
        rows, cols = rng.integers(-60, 60, 40), rng.integers(-60, 60, 40)
        may = territory.may_hold(rows, cols, size)
        for r, c, m in zip(rows, cols, may):
            holds = _own(np.arange(r, r + size)[:, None], np.arange(c, c + size)[None, :], list(neighbours)).any()
            assert m == holds if len(neighbours) == 1 else (m or not holds), (neighbours, r, c, size)


@pytest.mark.parametrize("seed", range(6))
def test_territory_empty_is_whether_no_unsearched_cell_is_the_uavs(seed):
    rng = np.random.default_rng(seed)
    mission = _blobs(rng, (45, 61), 4)
    searched = mission & (rng.random(mission.shape) < rng.choice([0.3, 0.9, 1.0]))
    maps = PackedMaps.from_dense(searched[None])
    grid = Grid.for_config(mission, PlannerConfig())
    for _ in range(20):
        col, row = int(rng.integers(-5, 66)), int(rng.integers(-5, 50))
        neighbours = tuple((int(c), int(r)) for c, r in rng.integers(-20, 21, (rng.integers(1, 4), 2)))
        rows, cols = np.nonzero(mission & ~searched)
        none = not _own(rows - row, cols - col, list(neighbours)).any()
        got = decsmu._territory_empty(grid, decsmu.MapView(maps, 0), row, col, Territory(row, col, neighbours))
        assert got == none, (row, col, neighbours)  # the squares may_hold keeps are then read cell by cell
