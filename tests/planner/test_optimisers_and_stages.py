"""DE invariants, exact == brute force, the stage loop: determinism, sd, fallback at the edge."""

import itertools

import numpy as np
import pytest

from planner.config import PlannerConfig
from planner.core.de import X_MAX, X_MIN, distinct_donors, run_de
from planner.core.decsmu import Grid, _context, coverage, fly_stage, initial_state, plan_stage, plan_uav
from planner.core.motion import HEADING_VECTORS
from planner.study.offline import run_offline


def disc(size=40, radius=15):
    yy, xx = np.mgrid[0:size, 0:size]
    return (xx + 0.5 - size / 2) ** 2 + (yy + 0.5 - size / 2) ** 2 <= radius**2


def test_donors_are_distinct_and_never_the_target():
    donors = distinct_donors(np.random.default_rng(0), 50, 4)  # NP = 4: the tightest case
    n = np.arange(4)[None, :, None]
    assert (donors != n).all()
    assert (donors[..., 0] != donors[..., 1]).all() and (donors[..., 1] != donors[..., 2]).all()
    assert (donors[..., 0] != donors[..., 2]).all()


def test_de_stays_in_bounds_and_greedy_selection_never_worsens_the_best():
    seen = []

    def evaluate(genes):
        seen.append(genes.copy())
        return -np.abs(genes - 0.9).sum(axis=1)  # a smooth objective, optimum at the corner 0.9

    cfg = PlannerConfig(optimizer="de", population_size=20, generations=60, crossover_rate=0.9)
    result = run_de(evaluate, cfg, np.random.default_rng(1))
    assert all(((g >= X_MIN) & (g <= X_MAX)).all() for g in seen)
    assert len(seen) == 61  # the initial population and one trial population per generation
    assert (np.diff(result.best_per_generation) >= 0).all()
    assert result.best_per_generation[-1] > result.best_per_generation[0]
    assert result.turns.tolist() == [1] * 7


def test_crossover_without_forced_gene_can_copy_the_parent_and_j_rand_forbids_it():
    for forced, expect_copies in ((False, True), (True, False)):
        copies = []
        population = {}

        def evaluate(genes):
            if "first" in population:
                copies.append(np.isclose(genes, population["first"]).all(axis=1).any())
            else:
                population["first"] = genes.copy()
            return np.zeros(len(genes)) - 1.0  # parents always kept: trials never replace them

        cfg = PlannerConfig(
            optimizer="de", population_size=10, generations=20, crossover_rate=0.01, crossover_forced_gene=forced
        )
        run_de(evaluate, cfg, np.random.default_rng(2))
        assert any(copies) == expect_copies


def naive_score(mission, searched, start, heading, turns, cfg, margin):
    """Eq. 14-19 and feasibility straight from the definitions, with Python sets."""
    rows, cols = mission.shape
    col, row = start
    h = heading
    cells, violations = set(), 0
    for du in turns:
        h = (h + du) % 8
        col, row = col + int(HEADING_VECTORS[h][0]), row + int(HEADING_VECTORS[h][1])
        if not (-margin <= col < cols + margin and -margin <= row < rows + margin):
            violations += 1
        for dc in (-1, 0, 1):
            for dr in (-1, 0, 1):
                c, r = col + dc, row + dr
                if 0 <= c < cols and 0 <= r < rows and mission[r, c] and not searched[r, c]:
                    cells.add((c, r))
    horizon = len(turns)
    r1 = len(cells) / (5 * (horizon - 1) + 9)
    n_turns = sum(1 for t in turns if t)
    if mission[start[1], start[0]]:
        fit = cfg.w1 * r1 + cfg.w2 * (1 - n_turns / horizon)
    else:
        fit = cfg.w3 * r1 + cfg.w4 * n_turns / horizon
    return fit - 10.0 * violations


@pytest.mark.parametrize("start, heading", [((10, 10), 0), ((3, 2), 3), ((19, 5), 0), ((0, 19), 5)])
def test_exact_optimiser_equals_brute_force(start, heading):
    cfg = PlannerConfig(fitness="paper", optimizer="exact", horizon_steps=4, margin_cells=1)
    rng = np.random.default_rng(start[0])
    mission = rng.random((20, 20)) < 0.7
    searched = rng.random((20, 20)) < 0.4
    grid = Grid.for_config(mission, cfg)
    ctx = _context(grid, searched, start[0], start[1], np.zeros((0, 4, 2), dtype=np.int64), cfg)
    turns, _, _, _ = plan_uav(grid, ctx, heading, cfg, np.random.default_rng(0))
    brute = [
        naive_score(mission, searched, start, heading, seq, cfg, 1) for seq in itertools.product((-1, 0, 1), repeat=4)
    ]
    assert naive_score(mission, searched, start, heading, list(turns), cfg, 1) == pytest.approx(max(brute))


def test_de_reaches_the_exact_optimum_score_on_an_easy_stage():
    cfg = PlannerConfig(fitness="paper", optimizer="de")
    grid = Grid.for_config(disc(), cfg)
    state = initial_state(grid, np.array([[20, 20, 0]]), cfg)
    plan = plan_stage(grid, state, cfg, np.random.default_rng(0))
    assert plan.de_found_optimum.tolist() == [True]


@pytest.mark.parametrize("optimizer", ["exact", "de"])
def test_a_seed_fixes_a_run(optimizer):
    cfg = PlannerConfig(optimizer=optimizer, stages=8, seed=5)
    starts = np.array([[5, 5, 7], [34, 5, 5], [20, 38, 2]])
    a, b = run_offline(disc(), starts, cfg), run_offline(disc(), starts, cfg)
    assert (a.paths == b.paths).all() and a.coverage_per_stage == b.coverage_per_stage
    if optimizer == "de":
        c = run_offline(disc(), starts, cfg.replace(seed=6))
        assert not (a.paths == c.paths).all()


def test_sd_is_respected_whenever_a_feasible_path_exists():
    cfg = PlannerConfig(safety_distance_cells=2.0, comm_distance_cells=30.0, stages=15)
    grid = Grid.for_config(disc(), cfg)
    # four UAVs crowded together, all heading east
    state = initial_state(grid, np.array([[14, 18, 0], [14, 20, 0], [14, 22, 0], [16, 20, 0]]), cfg)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(cfg.stages):
        plan = plan_stage(grid, state, cfg, rng)
        for i in range(4):
            if plan.violations[i]:
                continue
            for j in range(i):  # earlier UAVs published their exact plans to i
                gaps = plan.positions[i] - plan.positions[j]
                assert ((gaps * gaps).sum(axis=1) > cfg.safety_distance_cells**2).all()
                checked += 1
        state = fly_stage(grid, state, plan.positions, plan.headings[:, -1], cfg)
    assert checked > 50


def test_a_uav_at_the_edge_heading_out_falls_back_and_keeps_flying():
    cfg = PlannerConfig(margin_cells=0, stages=5)
    mission = disc()
    grid = Grid.for_config(mission, cfg)
    state = initial_state(grid, np.array([[39, 20, 0]]), cfg)  # east edge, heading east
    plan = plan_stage(grid, state, cfg, np.random.default_rng(0))
    assert plan.violations[0] >= 1  # no feasible path: the least violating one is taken
    assert plan.violations[0] <= 2  # a hard turn brings it back within two steps
    state = fly_stage(grid, state, plan.positions, plan.headings[:, -1], cfg)
    plan = plan_stage(grid, state, cfg, np.random.default_rng(0))
    assert plan.violations[0] == 0


def test_coverage_counts_mission_cells_inside_the_raster_and_only_grows():
    cfg = PlannerConfig(stages=20)
    result = run_offline(disc(), np.array([[-3, 20, 0], [20, 43, 2]]), cfg)
    assert all(b >= a for a, b in zip(result.coverage_per_stage, result.coverage_per_stage[1:]))
    assert 0 < result.coverage <= 1
    assert result.covered.sum() == round(result.coverage * disc().sum())
    assert len(result.turns_per_uav) == 2 and result.paths.shape == (2, 20 * 7 + 1, 2)


def test_guided_exact_covers_a_small_disc_completely():
    result = run_offline(disc(), np.array([[0, 0, 7], [39, 39, 3]]), PlannerConfig(stages=60))
    assert result.coverage == 1.0


def test_large_horizon_uses_direct_evaluation_with_de():
    cfg = PlannerConfig(optimizer="de", horizon_steps=11, population_size=20, generations=10, stages=2)
    result = run_offline(disc(), np.array([[20, 20, 0]]), cfg)
    assert result.paths.shape == (1, 23, 2) and result.de_checked_stages == 0
    assert (
        coverage(
            Grid.for_config(disc(), cfg), initial_state(Grid.for_config(disc(), cfg), np.array([[20, 20, 0]]), cfg)
        )
        < result.coverage
    )
