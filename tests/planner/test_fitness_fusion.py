"""Fitness (Eq. 14-19, guided), feasibility, communication (Eq. 6) and fusion (Eq. 7)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner.config import PlannerConfig
from planner.core.decsmu import Grid, _context
from planner.core.fitness import INFEASIBLE_PENALTY, paper_fitness, r1_normaliser, score_paths
from planner.core.fusion import comm_matrix, fuse_maps
from planner.core.paths import path_geometry, path_table, sequence_index

PAPER = PlannerConfig(fitness="paper")


def test_r1_normaliser_eq16():
    assert r1_normaliser(7, 1) == 39
    assert r1_normaliser(3, 2) == 35


def test_eq19_on_a_mission_cell():
    # dCov 39 with no turns is the best a path can score: w1 * 1 + w2 * 1
    assert paper_fitness(np.array([39]), np.array([0]), True, PAPER)[0] == pytest.approx(1.0)
    # 13 new cells, 2 turns of 7: 0.6 * 13/39 + 0.4 * (1 - 2/7)
    assert paper_fitness(np.array([13]), np.array([2]), True, PAPER)[0] == pytest.approx(0.6 / 3 + 0.4 * 5 / 7)


def test_eq19_outside_the_mission_area_uses_w3_w4():
    cfg = PAPER.replace(w3=1.0, w4=0.5)
    assert paper_fitness(np.array([13]), np.array([7]), False, cfg)[0] == pytest.approx(1 / 3 + 0.5)
    assert paper_fitness(np.array([0]), np.array([3]), False, PAPER)[0] == 0.0


def _ctx(mission, searched, col, row, cfg, others=()):
    grid = Grid.for_config(mission, cfg)
    others = np.array(others, dtype=np.int64).reshape(-1, cfg.horizon_steps, 2)
    return grid, _context(grid, searched, col, row, others, cfg)


def test_dcov_counts_each_new_cell_once_eq15():
    cfg = PAPER.replace(horizon_steps=3)
    mission = np.ones((20, 20), dtype=bool)
    searched = np.zeros_like(mission)
    searched[:, 12] = True  # a searched column the straight path's windows cross
    grid, ctx = _ctx(mission, searched, 10, 10, cfg)
    table = path_table(3, 1, ctx.width, 0)
    _, dcov, violations = score_paths(table, ctx, cfg)
    straight = sequence_index(np.zeros(3, dtype=int))
    # windows at cols 11, 12, 13 cover cols 10..14 over rows 9..11, minus the searched column
    assert dcov[straight] == 5 * 3 - 3
    assert violations[straight] == 0


def test_leaving_the_flyable_area_is_infeasible_and_the_least_bad_path_wins():
    cfg = PAPER.replace(horizon_steps=3, margin_cells=0)
    mission = np.ones((10, 10), dtype=bool)
    grid, ctx = _ctx(mission, np.zeros_like(mission), 9, 5, cfg)  # at the east edge, heading east
    scores, _, violations = score_paths(path_table(3, 1, ctx.width, 0), ctx, cfg)
    assert violations.min() >= 1  # every path leaves for at least its first step
    best = int(np.argmax(scores))
    assert violations[best] == violations.min()
    assert scores.max() < 0  # penalised below any feasible score


def test_sd_conflicts_count_as_violations():
    cfg = PAPER.replace(horizon_steps=3, safety_distance_cells=1.5)
    mission = np.ones((20, 20), dtype=bool)
    other = [(11, 11), (12, 11), (13, 11)]  # one row south of our straight path, in step
    grid, ctx = _ctx(mission, np.zeros_like(mission), 10, 10, cfg, others=[other])
    scores, _, violations = score_paths(path_table(3, 1, ctx.width, 0), ctx, cfg)
    straight = sequence_index(np.zeros(3, dtype=int))
    assert violations[straight] == 3
    assert violations[int(np.argmax(scores))] == 0
    assert scores[straight] <= 1.0 - 3 * INFEASIBLE_PENALTY


def test_guided_fitness_heads_for_unsearched_cells_when_the_landscape_is_flat():
    mission = np.ones((40, 40), dtype=bool)
    searched = np.ones_like(mission)
    searched[20, 0:3] = False  # the only unsearched cells: far to the west
    for fitness, expect_west in (("guided", True), ("paper", False)):
        cfg = PlannerConfig(fitness=fitness, horizon_steps=5)
        grid, ctx = _ctx(mission, searched, 30, 20, cfg)
        table = path_table(5, 1, ctx.width, 0)  # heading east, away from them
        scores, dcov, _ = score_paths(table, ctx, cfg)
        assert dcov.max() == 0  # no path reaches them: every R1 is 0
        best_end = table.steps[int(np.argmax(scores)), -1]
        assert (best_end[0] < 0) == expect_west or (not expect_west and (best_end == [5, 0]).all())


def test_guided_only_breaks_ties_when_coverage_is_in_reach():
    mission = np.ones((30, 30), dtype=bool)
    searched = np.zeros_like(mission)
    paper, guided = PlannerConfig(fitness="paper"), PlannerConfig(fitness="guided")
    grid, ctx_p = _ctx(mission, searched, 10, 10, paper)
    _, ctx_g = _ctx(mission, searched, 10, 10, guided)
    table = path_table(7, 1, ctx_p.width, 0)
    sp, _, _ = score_paths(table, ctx_p, paper)
    sg, _, _ = score_paths(table, ctx_g, guided)
    assert np.abs(sp - sg).max() < 1e-5


def test_comm_matrix_eq6():
    positions = np.array([[0, 0], [3, 4], [20, 0]])
    linked = comm_matrix(positions, 5.0)
    assert linked.tolist() == [[False, True, False], [True, False, False], [False, False, False]]


def test_fusion_eq7_single_hop_and_synchronous():
    maps = np.zeros((3, 1, 3), dtype=bool)
    maps[0, 0, 0] = maps[1, 0, 1] = maps[2, 0, 2] = True
    chain = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)  # 0 - 1 - 2
    fused = fuse_maps(maps, chain)
    assert fused[:, 0].tolist() == [[True, True, False], [True, True, True], [False, True, True]]
    relayed = fuse_maps(maps, chain, multi_hop=True)
    assert relayed.all()


bool_maps = arrays(np.bool_, (3, 4, 5))


@given(bool_maps)
def test_fusion_is_commutative(maps):
    linked = np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]], dtype=bool)
    order = [2, 0, 1]
    assert (fuse_maps(maps[order], linked)[np.argsort(order)] == fuse_maps(maps, linked)).all()


@given(bool_maps)
def test_fusion_is_idempotent(maps):
    linked = np.ones((3, 3), dtype=bool)
    once = fuse_maps(maps, linked)
    assert (fuse_maps(once, linked) == once).all()


@given(bool_maps)
def test_fusion_is_associative(maps):
    pair = np.array([[0, 1], [1, 0]], dtype=bool)
    ab_c = fuse_maps(np.stack([fuse_maps(maps[:2], pair)[0], maps[2]]), pair)[0]
    a_bc = fuse_maps(np.stack([maps[0], fuse_maps(maps[1:], pair)[0]]), pair)[0]
    assert (ab_c == a_bc).all()
    assert (ab_c == maps.any(axis=0)).all()


@given(st.integers(0, 7), st.integers(1, 5))
def test_direct_geometry_scores_like_the_table(heading, horizon):
    cfg = PAPER.replace(horizon_steps=horizon)
    mission = np.random.default_rng(heading).random((15, 15)) < 0.6
    searched = np.random.default_rng(horizon).random((15, 15)) < 0.3
    grid, ctx = _ctx(mission, searched, 7, 7, cfg)
    table = path_table(horizon, 1, ctx.width, heading)
    seqs = np.random.default_rng(0).integers(-1, 2, size=(20, horizon))
    direct = score_paths(path_geometry(seqs, heading, 1, ctx.width), ctx, cfg)[0]
    assert np.allclose(direct, score_paths(table, ctx, cfg)[0][sequence_index(seqs)])
