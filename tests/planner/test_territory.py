"""The territory fitness (planner.core.fitness.territory): what a UAV's plan may depend on, sd, determinism,
its weights, and `paper` / `guided` unchanged by its hook in fitness.score_paths and decsmu._context."""

from dataclasses import replace

import numpy as np
import pytest

from planner.catalogue import resolve_map
from planner.config import FITNESSES, PlannerConfig, TerritoryWeights
from planner.core import decsmu
from planner.core.decsmu import Grid, _context, initial_state, plan_one, plan_stage
from planner.core.fitness import INFEASIBLE_PENALTY, PlanContext, paper_fitness, territory
from planner.core.fitness.territory import territory_context
from planner.core.maps import load_map
from planner.study.offline import run_offline

TERR = PlannerConfig(fitness="territory")
NOBODY = np.zeros((0, 7, 2), dtype=np.int64)


def disc(size=40, radius=15):
    yy, xx = np.mgrid[0:size, 0:size]
    return (xx + 0.5 - size / 2) ** 2 + (yy + 0.5 - size / 2) ** 2 <= radius**2


def reference_score_paths(geom, ctx: PlanContext, cfg: PlannerConfig):
    """fitness.score_paths as it stood before the territory hook (main at e3ffb43), verbatim."""
    horizon = cfg.horizon_steps
    window = np.take(ctx.unsearched_flat, ctx.base_flat + geom.window_flat, mode="clip")
    dcov = window.sum(axis=1, dtype=np.int64)
    fit = paper_fitness(dcov, geom.n_turns, ctx.on_mission_cell, cfg)
    violations = np.zeros(len(dcov), dtype=np.int64)
    start = np.asarray(ctx.start)
    lo, hi = np.asarray(ctx.flyable_min), np.asarray(ctx.flyable_max)
    if (start - lo).min() < horizon or (hi - start).min() < horizon:
        positions = geom.steps + start
        violations += np.count_nonzero(((positions < lo) | (positions > hi)).any(axis=2), axis=1)
    reach = horizon + cfg.safety_distance_cells
    for track in ctx.others:
        if np.abs(track - start).max(axis=1).min() <= reach:
            gaps = geom.steps + (start - track)
            violations += np.count_nonzero((gaps * gaps).sum(axis=2) <= cfg.safety_distance_cells**2, axis=1)
    if ctx.distance_flat is not None:
        d_end = ctx.distance_flat[ctx.base_flat + geom.end_flat] / ctx.distance_max
        if ctx.distance_flat[ctx.base_flat] <= horizon + cfg.view_radius_cells:
            fit = fit - 1e-6 * d_end
        else:
            fit = 1e-3 * fit - d_end
    return fit - INFEASIBLE_PENALTY * violations, dcov, violations


def weights(ctx):
    """w(c) on the padded flat grid (territory stores w + offset on unsearched cells)."""
    return np.where(ctx.gain_flat > 0, ctx.gain_flat - ctx.offset, 0.0)


def test_territory_is_a_fitness_of_the_config():
    assert "territory" in FITNESSES and FITNESSES[:2] == ("guided", "paper")
    assert PlannerConfig(fitness="territory").fitness == "territory"
    # the default since 2026-12-18: territory beats guided on every map, offline and served (issue 11)
    assert PlannerConfig().fitness == "territory"


@pytest.mark.parametrize("fitness", ["paper", "guided"])
@pytest.mark.parametrize("optimizer", ["exact", "de"])
def test_paper_and_guided_plan_exactly_as_before_the_hook(fitness, optimizer, monkeypatch):
    mission = disc()
    cfg = PlannerConfig(fitness=fitness, optimizer=optimizer, stages=15, population_size=20, generations=10)
    starts = np.array([[5, 5, 7], [34, 5, 5], [34, 34, 3], [5, 34, 1]])
    new = run_offline(mission, starts, cfg)
    assert decsmu._context(Grid.for_config(mission, cfg), mission, 5, 5, NOBODY, cfg).territory is None
    monkeypatch.setattr(decsmu, "score_paths", reference_score_paths)
    old = run_offline(mission, starts, cfg)
    assert np.array_equal(new.paths, old.paths)
    assert new.coverage_per_stage == old.coverage_per_stage
    assert new.coverage > 0.3  # the runs really searched


def _two_groups(cfg):
    """UAVs 0, 1 close together in the west, UAVs 2, 3 in the east, farther apart than cd."""
    mission = np.zeros((40, 80), dtype=bool)
    mission[5:35, 5:75] = True
    grid = Grid.for_config(mission, cfg)
    starts = np.array([[10, 10, 0], [10, 20, 0], [70, 10, 4], [70, 20, 4]])
    return grid, initial_state(grid, starts, cfg)


def test_a_uavs_plan_ignores_the_maps_and_positions_of_uavs_out_of_its_range():
    grid, state = _two_groups(TERR)
    assert not decsmu.comm_matrix(state.positions, TERR.comm_distance_cells)[:2, 2:].any()
    base = plan_stage(grid, state, TERR, np.random.default_rng(0))
    local = np.asarray(state.local_searched).copy()
    local[3, 5:35, 40:75] = True  # UAV 3's own map (ground only it has heard of)
    local[2, 5:35, 40:75] = True  # and UAV 2's
    positions = state.positions.copy()
    positions[2] = [66, 28]  # UAV 2 elsewhere in the east
    changed = plan_stage(grid, decsmu.replace(state, maps=local, positions=positions), TERR, np.random.default_rng(0))
    assert np.array_equal(changed.positions[:2], base.positions[:2])  # the western pair sees none of it
    assert not np.array_equal(changed.positions[2:], base.positions[2:])  # the eastern pair does


def _window(grid: np.ndarray, r: int, c: int, radius: int) -> np.ndarray:
    """grid[r - radius : r + radius + 1, c - radius : c + radius + 1], False beyond its edges."""
    rows, cols = grid.shape
    r0, r1, c0, c1 = r - radius, r + radius + 1, c - radius, c + radius + 1
    part = grid[max(r0, 0) : min(r1, rows), max(c0, 0) : min(c1, cols)]
    if r0 < 0 or c0 < 0 or r1 > rows or c1 > cols:
        part = np.pad(part, ((max(-r0, 0), max(r1 - rows, 0)), (max(-c0, 0), max(c1 - cols, 0))))
    return part


def around_padded(grid, u, col: int, row: int):
    """territory_context's `around` for a UAV at (col, row) on decsmu.Grid.padded's array `u`."""
    return lambda radius: _window(u, row + grid.pad_cells, col + grid.pad_cells, radius)


def patch_at(tctx, col: int, row: int, c: int, r: int) -> int:
    """The flat index of raster cell (c, r) in the grids of `tctx`, the UAV at (col, row)."""
    radius = tctx.unsearched_patch.shape[0] // 2
    return (r - row + radius) * (2 * radius + 1) + (c - col + radius)


def at(ctx, col: int, row: int) -> int:
    """The flat index of raster cell (col, row) in the arrays of `ctx`."""
    return (row - ctx.patch_origin[1]) * ctx.width + (col - ctx.patch_origin[0])


def test_a_neighbour_in_range_moves_the_target_to_this_uavs_own_side():
    mission = np.zeros((40, 60), dtype=bool)
    mission[18:22, 2:6] = True  # a fragment in the west
    mission[18:22, 54:58] = True  # and one in the east, both far beyond reach
    grid = Grid.for_config(mission, TERR)
    searched = np.zeros_like(mission)
    ctx = _context(grid, searched, 28, 20, NOBODY, TERR)
    alone = ctx.territory  # 22 cells from the west one, 26 from the east
    near_west = np.array([[21 - k, 20] for k in range(1, 8)], dtype=np.int64)[None]  # a UAV 8 cells west, in range
    shared = _context(grid, searched, 28, 20, near_west, TERR).territory
    east, west = at(ctx, 36, 20), at(ctx, 20, 20)
    assert alone.distance_flat[west] < alone.distance_flat[east]  # alone: the nearer (western) fragment
    assert shared.distance_flat[east] < shared.distance_flat[west]  # the west is the neighbour's: go east
    # The weights (what a path finds) are this UAV's map only; the neighbour changes none of them.
    assert np.array_equal(weights(shared), weights(alone))


def test_a_speck_near_waits_while_a_larger_fragment_is_in_the_box():
    """The speck rule: with under a stage's work (5 H cells) of its own left in the patch, a
    fragment of at most speck_cells cells is headed for only when no larger one of its territory
    lies within speck_radius_cells; a speck alone is still headed for, and so is a small piece of
    the patch that the box shows to be part of a larger fragment."""
    mission = np.zeros((60, 80), dtype=bool)
    mission[20, 33] = True  # a speck of 1 cell, 3 cells east of the UAV at (30, 20)
    mission[14:26, 52:60] = True  # a block of 96 cells, 22 cells east: beyond the patch (radius 15)
    grid = Grid.for_config(mission, TERR)
    u = grid.padded(mission)

    def distances(weights, mission_u=u, others=NOBODY):
        ctx = territory_context(around_padded(grid, mission_u, 30, 20), 30, 20, others, TERR, grid, weights)
        return ctx, lambda c, r: ctx.distance_flat[patch_at(ctx, 30, 20, c, r)]

    _, d = distances(TerritoryWeights())
    assert d(30, 20) == 22 and d(37, 20) == 15  # toward the block: the speck is not the target
    _, d = distances(replace(TerritoryWeights(), speck_radius_cells=0))  # the rule off
    assert d(30, 20) == 3 and d(33, 20) == 0
    _, d = distances(replace(TerritoryWeights(), speck_radius_cells=20))  # the block beyond the box
    assert d(30, 20) == 3
    by_the_block = np.array([[50 + k, 20] for k in range(7)], dtype=np.int64)[None]  # a UAV in range there
    _, d = distances(TerritoryWeights(), others=by_the_block)
    assert d(30, 20) == 3  # the block is on the neighbour's side: the speck is this UAV's
    only_speck = mission.copy()
    only_speck[14:26, 52:60] = False
    _, d = distances(TerritoryWeights(), grid.padded(only_speck))
    assert d(30, 20) == 3  # nothing larger anywhere: the speck
    busy = mission.copy()
    busy[8:14, 38:44] = True  # 36 cells of work in the patch as well: over a stage's (5 H = 35)
    _, d = distances(TerritoryWeights(), grid.padded(busy))
    assert d(30, 20) == 3  # the rule waits for the end game: the nearest cell, as without it
    tip = mission.copy()
    tip[20, 34:52] = True  # the speck now leads to the block along a line out of the patch
    _, d = distances(TerritoryWeights(), grid.padded(tip))
    assert d(30, 20) == 3  # part of a larger fragment: the nearest cell again


def test_a_hole_in_the_searched_ground_is_worth_more_than_open_ground():
    mission = np.ones((40, 40), dtype=bool)
    searched = np.zeros_like(mission)
    searched[15:26, 15:26] = True
    searched[20, 20] = False  # one unsearched cell inside searched ground
    grid = Grid.for_config(mission, TERR)
    ctx = _context(grid, searched, 20, 22, NOBODY, TERR)
    gain = weights(ctx.territory)
    hole, edge, open_ground = (gain[at(ctx, c, r)] for c, r in [(20, 20), (26, 20), (28, 22)])
    hole_worth = 1.0 + TerritoryWeights().enclosure  # all 8 neighbours searched
    assert hole == pytest.approx(hole_worth) and open_ground == pytest.approx(1.0) and open_ground < edge < hole
    assert gain[at(ctx, 21, 21)] == 0  # searched: worth nothing
    assert gain[at(ctx, 32, 34)] == 0  # beyond every path's reach (12 cells out) nothing is computed


def test_the_patch_gives_what_the_whole_map_would():
    rng = np.random.default_rng(3)
    mission = disc(60, 27)
    searched = rng.random(mission.shape) < 0.5
    grid = Grid.for_config(mission, TERR)
    unsearched = grid.padded(mission & ~searched)
    ctx = territory_context(around_padded(grid, unsearched, 30, 31), 30, 31, NOBODY, TERR, grid)
    # the weights straight from the definition, on the whole padded map
    u = unsearched
    blocked = np.zeros(u.shape)
    p = np.pad(u, 1)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                blocked += ~p[1 + dr : 1 + dr + u.shape[0], 1 + dc : 1 + dc + u.shape[1]]
    w = u * (1.0 + TerritoryWeights().enclosure * (blocked / 8.0) ** 2)
    pr, pc = 31 + grid.pad_cells, 30 + grid.pad_cells
    near = slice(pr - 8, pr + 9), slice(pc - 8, pc + 9)
    side = ctx.unsearched_patch.shape[0]
    got = weights(ctx)[:-1].reshape(side, side)  # the patch, the UAV at its centre
    mid = slice(side // 2 - 8, side // 2 + 9)
    assert np.allclose(got[mid, mid], w[near])


@pytest.mark.parametrize("seed", range(6))
def test_the_flat_landscapes_outward_search_gives_the_whole_rasters_distances(seed):
    """In the flat landscape (no unsearched cell of its territory in its patch) the distances come
    from decsmu's outward search; they equal those of the whole-raster square it replaced, with
    and without neighbours (and when its territory holds no unsearched cell at all)."""
    rng = np.random.default_rng(seed)
    mission = np.zeros((70, 90), dtype=bool)
    for _ in range(3):  # a few blobs far apart, the UAV in open sea or over searched ground
        r, c = rng.integers(0, 60), rng.integers(0, 80)
        mission[r : r + rng.integers(2, 10), c : c + rng.integers(2, 10)] = True
    col, row = int(rng.integers(-5, 95)), int(rng.integers(-5, 75))
    searched = np.zeros_like(mission)
    searched[max(row - 14, 0) : row + 15, max(col - 14, 0) : col + 15] = True  # its patch: all searched
    known = decsmu._DenseMap(searched)
    grid = Grid.for_config(mission, TERR)
    extra = np.zeros(0, dtype=np.int64)
    read = decsmu._reader(grid, known, extra)
    if not (mission & ~searched).any():
        pytest.skip("the blobs fell inside the patch")
    for n in (0, 1, 3):
        others = rng.integers(-20, 20, size=(n, 7, 2)) + np.array([col, row])

        def around(radius):
            return read((row - radius, row + radius + 1, col - radius, col + radius + 1))

        def nearest(reach, select):
            return decsmu._outward_distances(grid, read, row, col, reach, reach, select)

        whole = territory_context(around, col, row, others, TERR, grid)
        outward = territory_context(around, col, row, others, TERR, grid, nearest=nearest)
        assert np.array_equal(whole.distance_flat, outward.distance_flat), n


def test_once_all_is_searched_the_uavs_circle_over_the_raster_not_along_the_flyable_edge():
    """Before 2026-12-18 a UAV whose map was all searched had nothing to head for: it flew on to
    the flyable area's edge and followed it (every path then paid the edge checks: 5 ms a stage
    on Malta after coverage against 2.2 now)."""
    mission = disc()
    grid = Grid.for_config(mission, TERR)
    state = initial_state(grid, np.array([[-4, 20, 4], [43, 20, 0], [20, 42, 6], [20, 20, 1]]), TERR)
    state.maps.mark(np.repeat(np.arange(4), mission.sum()), np.tile(np.flatnonzero(mission), 4))
    rng = np.random.default_rng(0)
    beyond = []
    for _ in range(8):
        plan = plan_stage(grid, state, TERR, rng)
        assert not plan.violations.any()
        state = decsmu.fly_stage(grid, state, plan.positions, plan.headings[:, -1], TERR)
        col, row = plan.positions[..., 0], plan.positions[..., 1]
        beyond.append(np.maximum(np.maximum(-col, col - 39), np.maximum(-row, row - 39)).max())
    # the flyable edge is 7 cells beyond the raster; once back, at most a turn's width (1) beyond it
    assert max(beyond[4:]) <= 1, beyond


def test_territory_keeps_sd_between_every_pair_and_is_deterministic():
    mission = disc(50, 20)
    cfg = PlannerConfig(fitness="territory", stages=40)
    starts = np.array([[10, 10, 7], [13, 10, 7], [40, 40, 3], [3, 46, 1]])  # two start side by side
    a = run_offline(mission, starts, cfg)
    b = run_offline(mission, starts, cfg)
    assert np.array_equal(a.paths, b.paths) and a.coverage_per_stage == b.coverage_per_stage
    assert a.infeasible_stages == 0
    gaps = a.paths[:, None, 1:, :] - a.paths[None, :, 1:, :]
    dist = np.sqrt((gaps**2).sum(axis=3))
    assert dist[~np.eye(4, dtype=bool)].min() > cfg.safety_distance_cells  # every planned step, every pair
    assert a.coverage > 0.95


def test_territory_with_de_is_deterministic_for_a_seed():
    mission = disc()
    cfg = PlannerConfig(fitness="territory", optimizer="de", stages=6, population_size=20, generations=10)
    starts = np.array([[5, 5, 7], [34, 34, 3]])
    a, b = run_offline(mission, starts, cfg), run_offline(mission, starts, cfg)
    assert np.array_equal(a.paths, b.paths)
    assert a.coverage > 0.05


def test_territory_covers_faster_than_guided_on_a_small_disc():
    mission = disc(50, 22)
    starts = np.array([[3, 3, 7], [46, 3, 5], [46, 46, 3], [3, 46, 1]])
    runs = {f: run_offline(mission, starts, PlannerConfig(fitness=f, stages=60)) for f in ("guided", "territory")}

    def to99(r):
        return next(k for k, c in enumerate(r.coverage_per_stage + [1.0], 1) if c >= 0.99)

    assert to99(runs["territory"]) < to99(runs["guided"])


def test_plan_one_with_the_exact_optimiser_draws_no_random_number():
    grid, state = _two_groups(TERR)
    args = (grid, state.local_searched[0], 10, 10, 0, [], NOBODY, TERR)
    assert np.array_equal(
        plan_one(*args, np.random.default_rng(0)).turns, plan_one(*args, np.random.default_rng(5)).turns
    )


def test_weights_can_be_given_explicitly():
    mission = np.ones((30, 30), dtype=bool)
    grid = Grid.for_config(mission, TERR)
    u = grid.padded(mission)
    
    flat = territory_context(
        around_padded(grid, u, 15, 15), 15, 15, NOBODY, TERR, grid, replace(TerritoryWeights(), enclosure=0.0)
    )
    assert weights(flat).max() == pytest.approx(1.0)  # no hole bonus: every unsearched cell worth 1


def test_stages_to_and_the_lane_yardstick():
    from benchmarks.efficiency import stages_to
    from planner.core.baselines import lower_bound_stages

    assert stages_to([0.5, 0.95, 0.99], 0.95) == 2 and stages_to([0.5, 0.9], 0.95) is None
    # the straight-lane bound's figures for issue 11's maps (4 UAVs, H = 7, r = 1, 99 %)
    assert [lower_bound_stages(n, 0.99, 4, 7) for n in (5024, 4200, 4983, 2562, 2024)] == [59, 50, 59, 30, 24]


def test_the_lane_yardstick_with_travel_counts_the_flight_to_the_mission():
    from planner.core.baselines import lower_bound_stages, travel_bound_stages

    disc = load_map(resolve_map("circle"))
    over = np.array([[30, 30, 0], [70, 30, 6], [70, 70, 4], [30, 70, 2]])  # every start over the disc
    assert travel_bound_stages(disc.mission, over, 0.99, 7) == lower_bound_stages(int(disc.mission.sum()), 0.99, 4, 7)
    # a UAV that never reaches the disc within the bound adds nothing: the bound of the other three
    n = int(disc.mission.sum())
    far = over.copy()
    far[3] = (-5000, 50, 0)
    assert travel_bound_stages(disc.mission, far, 0.99, 7) == lower_bound_stages(n, 0.99, 3, 7)
    # one 10 H moves (+ r) away joins 10 stages late: between the two
    near = over.copy()
    rows, cols = np.nonzero(disc.mission)
    near[3] = (int(cols.min()) - 1 - 70, int(rows[np.argmin(cols)]), 0)
    got = travel_bound_stages(disc.mission, near, 0.99, 7)
    assert lower_bound_stages(n, 0.99, 4, 7) < got < lower_bound_stages(n, 0.99, 3, 7)
    malta = load_map(resolve_map("malta"))  # from the raster's corners, 2-6 stages off the islands
    assert travel_bound_stages(malta.mission, malta.start_array(4), 0.99, 7) == 28


def test_bench_territory_prints_a_row_per_map_and_fitness(capsys):
    from benchmarks.territory import main

    assert main(["--maps", "malta", "--stages", "3", "--jobs", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| malta |")]
    assert [row.split(" | ")[2] for row in rows] == ["guided", "territory"]


def test_bench_territory_takes_planner_config_overrides_and_refuses_bad_ones(capsys):
    from benchmarks.territory import main

    args = ["--maps", "island", "--fitness", "territory", "--stages", "20", "--jobs", "1"]
    assert main(args) == 0
    near = capsys.readouterr().out
    assert main([*args, "--planner", '{"comm_distance_cells": 1000}']) == 0
    far = capsys.readouterr().out
    assert "config {'comm_distance_cells': 1000}" in far and "config default" in near

    def row(out):
        return next(line for line in out.splitlines() if line.startswith("| island |")).split(" | ")[8]

    assert row(near) != row(far)  # every pair in range from stage 1: another run (its % at 50 column here)
    for bad in ('{"comm_distance_cells": -1}', '{"bogus": 1}', "[1", "3"):
        with pytest.raises(SystemExit) as exit_info:
            main([*args, "--planner", bad])
        assert exit_info.value.code == 2
        assert "--planner" in capsys.readouterr().err


def test_bench_territory_orderings_reorder_the_starts_and_refuse_what_is_not_an_order(capsys):
    """--orderings K: one row per map and fitness, K runs from the same start cells in K UAV
    orders (order 0 is the ordinary run), and their mean; the orders are the list's rolls, then
    every other permutation once; K outside 1..n! is a usage error."""
    from benchmarks.territory import _one, main, ordering

    orders = [ordering(4, k) for k in range(24)]
    assert orders[:4] == [(0, 1, 2, 3), (1, 2, 3, 0), (2, 3, 0, 1), (3, 0, 1, 2)] and len(set(orders)) == 24
    with pytest.raises(ValueError):
        ordering(4, 24)
    assert ordering(64, 0) == tuple(range(64)) and ordering(64, 1)[:2] == (1, 2)  # 64! orders, none enumerated

    assert main(["--maps", "malta", "--fitness", "territory", "--stages", "6", "--jobs", "1", "--orderings", "2"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| malta |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:2] == ["malta", "territory"] and cells[2:] == ["-", "-", "56.0"]  # 6 + 50 each
    plain = _one(("circle", "territory", 20, 0, {}, 1, "map", {}, 0, "offline"))
    rolled = _one(("circle", "territory", 20, 0, {}, 1, "map", {}, 1, "offline"))
    assert plain["at50"] != rolled["at50"]  # another planning order, another run (its coverage at stage 20)
    for bad in ("0", "25"):
        with pytest.raises(SystemExit) as exit_info:
            main(["--maps", "malta", "--orderings", bad])
        assert exit_info.value.code == 2 and f"--orderings {bad}: must be 1 to 24" in capsys.readouterr().err


def test_bench_territory_summarises_run_json(tmp_path, capsys):
    import json

    from benchmarks.territory import main

    out = tmp_path / "r.json"
    out.write_text(json.dumps({"coverage_per_stage": [0.5, 0.96, 0.991], "config": {"fitness": "territory"}}))
    assert main(["--summarise", str(out)]) == 0
    assert f"| {out} | territory | 2 | 3 | - | 99.10 | 99.10 | - |" in capsys.readouterr().out


def test_the_end_game_assignment_sends_a_uav_where_its_neighbour_is_not_needed():
    mission = np.zeros((45, 60), dtype=bool)
    mission[7:9, 33:35] = True  # fragment A: 17 cells from this UAV and from its neighbour
    mission[24:26, 7:9] = True  # fragment B: 22 from this UAV, 33 from its neighbour
    grid = Grid.for_config(mission, TERR)
    searched = np.zeros_like(mission)
    east = np.array([[41 + k, 25] for k in range(7)], dtype=np.int64)[None]  # a UAV 11 cells east, in range
    nearest = _context(grid, searched, 30, 25, east, TERR)
    assign = PlannerConfig(fitness="territory")
    assert territory.territory_radius_cells(TERR) < 17  # both fragments beyond the patch: the flat landscape
    ctx = territory_context(
        around_padded(grid, grid.padded(mission), 30, 25),
        30,
        25,
        east,
        assign,
        grid,
        replace(TerritoryWeights(), end_game="assign"),
    )
    # The grids hold distances on the patch around the UAV: toward A (north) or toward B (west).
    d = nearest.territory.distance_flat
    me, north, west = at(nearest, 30, 25), at(nearest, 30, 20), at(nearest, 25, 25)
    assert d[me] == 17 and d[north] == 12 < d[west] == 17  # both on its side of the partition: the nearer, A
    d = ctx.distance_flat
    me, north, west = (patch_at(ctx, 30, 25, c, r) for c, r in [(30, 25), (30, 20), (25, 25)])
    assert d[me] == 22 and d[west] == 17 < d[north] == 22  # assigned B: 17 + 33 > 22 + 17


def test_the_edge_guard_costs_exactly_the_paths_that_end_heading_out_of_the_flyable_area():
    from planner.core.motion import HEADING_VECTORS
    from planner.core.paths import path_table

    mission = np.ones((30, 30), dtype=bool)
    grid = Grid.for_config(mission, TERR)
    u, col, row, heading = grid.padded(mission), -5, 3, 4  # in the western margin, heading into it
    radius = territory.territory_radius_cells(TERR)
    width = 2 * radius + 1
    table = path_table(TERR.horizon_steps, TERR.view_radius_cells, width, heading)
    base = radius * width + radius
    off = replace(TerritoryWeights(), edge_cost=0.0)
    on = replace(TerritoryWeights(), edge_ahead_cells=3, edge_cost=1.0)
    around = around_padded(grid, u, col, row)
    plain, _ = territory_context(around, col, row, NOBODY, TERR, grid, off).fitness(table, base, width)
    guarded, _ = territory_context(around, col, row, NOBODY, TERR, grid, on).fitness(table, base, width)
    ahead = table.steps[:, -1] + (col, row) + 3 * HEADING_VECTORS[table.end_heading]
    lo, hi = np.array(grid.flyable_min), np.array(grid.flyable_max)
    out = ((ahead < lo) | (ahead > hi)).any(axis=1)
    assert out.any() and not out.all()
    assert np.allclose(plain - guarded, out.astype(float))


def test_the_weights_are_a_config_key(tmp_path):
    """`territory:` in a YAML config sets some weights (the rest keep their defaults), they change
    the plan, and a bad weight is a ConfigError naming it."""
    from planner.config import load_config
    from planner.errors import ConfigError

    path = tmp_path / "c.yaml"
    path.write_text("territory:\n  enclosure: 0\n  end_game: assign\n")
    cfg = load_config(path, stages=3)
    assert cfg.territory == replace(TerritoryWeights(), enclosure=0.0, end_game="assign")
    assert PlannerConfig(**cfg.to_dict()) == cfg  # a log's config reads back
    mission_map = load_map(resolve_map("malta"))
    starts = mission_map.start_array(4)
    tuned = run_offline(mission_map.mission, starts, cfg)
    default = run_offline(mission_map.mission, starts, cfg.replace(territory=TerritoryWeights()))
    assert not np.array_equal(tuned.paths, default.paths)
    for text, needle in [
        ("territory: {enclosur: 1}", "unknown weight 'enclosur'"),
        ("territory: {turn_cost: -1}", "turn_cost must be a finite number >= 0"),
        ("territory: {end_game: far}", "end_game must be one of nearest, assign"),
        ("territory: 3", "expected a mapping of weights"),
    ]:
        path.write_text(text + "\n")
        with pytest.raises(ConfigError, match=needle):
            load_config(path)


def test_balanced_territories_split_the_unsearched_cells_evenly():
    from planner.core.fitness.territory import _balanced, _own

    u = np.zeros((60, 60), dtype=bool)
    u[10:50, 10:50] = True
    pr, pc, west = 30, 20, [(-6, 0)]  # a neighbour 6 cells west: plain Voronoi gives this UAV most of it
    rows, cols = np.arange(60)[:, None] - pr, np.arange(60)[None, :] - pc
    plain = np.count_nonzero(u & _own(rows, cols, west)) / u.sum()
    share = np.count_nonzero(_balanced(u, pr, pc, west, 40)) / u.sum()
    assert plain > 0.8 and abs(share - 0.5) < 0.05
    assert not (_balanced(u, pr, pc, west, 40) & ~u).any()  # only unsearched cells are handed out


def test_off_area_stages_counts_the_uav_stages_that_leave_the_flyable_area():
    from benchmarks.territory import off_area_stages

    cfg = PlannerConfig(horizon_steps=2, margin_cells=1)  # flyable cols -1..10, rows -1..5 of a 5 x 10 raster
    paths = np.zeros((2, 5, 2), dtype=np.int64)  # start + 2 stages of 2 moves
    paths[0, 1:] = [[0, 0], [-1, -1], [3, 3], [11, 2]]  # stage 1 inside (on the margin's edge), stage 2 out
    paths[1, 1:] = [[4, 6], [4, 4], [4, 4], [4, 4]]  # stage 1 out (row 6), stage 2 inside
    assert off_area_stages(paths, (5, 10), cfg) == 2


def test_stage_log_prints_a_row_per_stage_with_a_figure_per_uav(capsys):
    from benchmarks.territory import main

    assert main(["--stage-log", "malta", "--stages", "3"]) == 0
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line[:3] in ("| 1", "| 2", "| 3")]
    assert [r[0] for r in rows] == ["| 1", "| 2", "| 3"]
    assert all(len(r[1].split()) == len(r[2].split()) == len(r[3].split()) == 4 for r in rows)
    # nearest unsearched, own map / truth: the own map's is never farther (it knows less searched)
    pairs = [tuple(int(v) for v in cell.split("/")) for r in rows for cell in r[3].split()]
    assert all(own <= truth for own, truth in pairs)
    assert rows[0][3].split() == ["12/12", "42/42", "16/16", "42/42"]  # stage 1: every map is the truth
    left = [int(r[5].rstrip(" |")) for r in rows]
    for k in (1, 2):  # the new cells of a stage are exactly the cells it took off what is left
        assert left[k - 1] - left[k] == sum(int(v) for v in rows[k][1].split())


@pytest.mark.parametrize("enclosure", [4.5625, 4.56, 4.0])
def test_a_paths_score_does_not_depend_on_the_order_of_its_window_cells(enclosure):
    """The window sums are exact (float32 weights summed in float64), so a path's score is the
    same whatever order its window cells are listed in: DE's batch geometry beyond the 3^H tables
    lists them otherwise than the tables do. H = 13 and r = 2 make windows large enough that
    float32 sums round differently in another order for the default enclosure (4.5625: weights in
    steps of 2^-10) and a non-dyadic one (4.56); with 4 (steps of 1/16) they did not."""
    from planner.core.paths import path_geometry

    cfg = PlannerConfig(fitness="territory", optimizer="de", horizon_steps=13, view_radius_cells=2)
    rng = np.random.default_rng(11)
    mission = disc(90, 42)
    grid = Grid.for_config(mission, cfg)
    unsearched = grid.padded(mission & (rng.random(mission.shape) < 0.6))
    weights_ = replace(TerritoryWeights(), enclosure=enclosure)
    ctx = territory_context(
        around_padded(grid, unsearched, 45, 45), 45, 45, np.zeros((0, 13, 2), np.int64), cfg, grid, weights_
    )
    side = ctx.unsearched_patch.shape[0]
    turns = rng.integers(-1, 2, size=(400, 13))
    geom = path_geometry(turns, 2, 2, side, packed=False)
    shuffled = replace(geom, window_flat=geom.window_flat[:, rng.permutation(geom.window_flat.shape[1])])
    base = (side // 2) * side + side // 2
    score, cells = ctx.fitness(geom, base, side)
    score_shuffled, cells_shuffled = ctx.fitness(shuffled, base, side)
    assert np.array_equal(cells, cells_shuffled) and cells.max() > 50
    assert np.array_equal(score, score_shuffled)
