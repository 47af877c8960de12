"""DE beyond the 3^H tables (H > 9): the batch geometry and the parent-key skip change the work,
never the result. The reference is the code as it was on main (e3ffb43), kept here verbatim:
path_geometry, run_de and plan_uav."""

from functools import lru_cache
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.de import legacy_path_geometry  # main's geometry at e3ffb43, kept for the benchmark
from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig
from planner.core import decsmu
from planner.core.de import X_MAX, X_MIN, DeResult, distinct_donors, run_de
from planner.core.decsmu import Grid, _context
from planner.core.fitness import score_paths
from planner.core.maps import load_map
from planner.core.paths import (
    INDEX_MAX_HORIZON_STEPS,
    PAD_OFFSET,
    all_sequences,
    decode_genes,
    gene_index,
    path_geometry,
    path_table,
    sequence_index,
)
from planner.study.offline import run_offline

CIRCLE = load_map(Path(__file__).resolve().parents[2] / "maps" / "circle.yaml")
FIELDS = ("steps", "end_heading", "n_turns", "window_flat", "end_flat")


# --- the reference: main at e3ffb43 ----------------------------------------------------------


@lru_cache(maxsize=64)
def legacy_path_table(horizon_steps, radius_cells, width, heading):
    return legacy_path_geometry(all_sequences(horizon_steps), heading, radius_cells, width)


def legacy_run_de(evaluate, cfg, rng):
    pop_size, horizon, factor = cfg.population_size, cfg.horizon_steps, cfg.mutation_factor
    population = X_MIN + rng.random((pop_size, horizon)) * (X_MAX - X_MIN)
    fitness = evaluate(population)
    donors = distinct_donors(rng, cfg.generations, pop_size)
    take = rng.random((cfg.generations, pop_size, horizon)) <= cfg.crossover_rate
    if cfg.crossover_forced_gene:
        forced = rng.integers(0, horizon, size=(cfg.generations, pop_size))
        take[np.arange(cfg.generations)[:, None], np.arange(pop_size)[None, :], forced] = True
    best = np.empty(cfg.generations + 1)
    best[0] = fitness.max()
    for g in range(cfg.generations):
        picked = population[donors[g]]
        mutant = picked[:, 0] + factor * (picked[:, 1] - picked[:, 2])
        np.minimum(np.maximum(mutant, X_MIN, out=mutant), X_MAX, out=mutant)
        trial = np.where(take[g], mutant, population)
        trial_fitness = evaluate(trial)
        keep = trial_fitness >= fitness
        np.copyto(population, trial, where=keep[:, None])
        np.maximum(fitness, trial_fitness, out=fitness)
        best[g + 1] = fitness.max()
    winner = int(np.argmax(fitness))
    return DeResult(population[winner].copy(), decode_genes(population[winner], X_MAX), float(fitness[winner]), best)


def legacy_plan_uav(grid, ctx, heading, cfg, rng):
    horizon, radius = cfg.horizon_steps, cfg.view_radius_cells
    if horizon <= EXACT_MAX_HORIZON_STEPS:
        table = legacy_path_table(horizon, radius, ctx.width, heading)
        scores, dcov, violations = score_paths(table, ctx, cfg)
        if cfg.optimizer == "exact":
            best = int(np.argmax(scores))
            return all_sequences(horizon)[best].astype(np.int64), int(dcov[best]), int(violations[best]), None
        result = legacy_run_de(lambda genes: scores[gene_index(genes)], cfg, rng)
        best = int(sequence_index(result.turns))
        return result.turns.astype(np.int64), int(dcov[best]), int(violations[best]), bool(result.score >= scores.max())

    def evaluate(genes):
        return score_paths(legacy_path_geometry(decode_genes(genes), heading, radius, ctx.width), ctx, cfg)[0]

    result = legacy_run_de(evaluate, cfg, rng)
    _, dcov, violations = score_paths(legacy_path_geometry(result.turns[None], heading, radius, ctx.width), ctx, cfg)
    return result.turns.astype(np.int64), int(dcov[0]), int(violations[0]), None


# --- geometry and scores ---------------------------------------------------------------------


@st.composite
def turn_batches(draw):
    horizon = draw(st.integers(1, 15))
    n = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2**32 - 1))
    turns = np.random.default_rng(seed).integers(-1, 2, size=(n, horizon))
    if draw(st.booleans()):  # loops and zig-zags: the cases with repeats between far steps
        turns[: n // 2] = draw(st.sampled_from([1, -1]))
        turns[n // 2 :: 2, ::2] = 1
    return turns


@settings(max_examples=150, deadline=None)
@given(turn_batches(), st.integers(0, 7), st.integers(0, 2), st.integers(25, 90))
def test_batch_geometry_has_the_reference_cells(turns, heading, radius, width):
    reference = legacy_path_geometry(turns, heading, radius, width)
    packed = path_geometry(turns, heading, radius, width)
    for field in FIELDS:  # the tables' layout: bit for bit the reference
        assert np.array_equal(getattr(packed, field), getattr(reference, field)), field
        assert getattr(packed, field).dtype == getattr(reference, field).dtype, field
    batch = path_geometry(turns, heading, radius, width, packed=False)
    for field in ("steps", "end_heading", "n_turns", "end_flat"):
        assert np.array_equal(getattr(batch, field), getattr(reference, field)), field
    for row, ref_row in zip(batch.window_flat, reference.window_flat):
        cells = row[row != PAD_OFFSET]
        assert len(set(cells.tolist())) == len(cells)  # every cell once
        assert set(cells.tolist()) == set(ref_row[ref_row != PAD_OFFSET].tolist())


@settings(max_examples=120, deadline=None)
@given(
    turn_batches(),
    st.integers(0, 7),
    st.integers(0, 2),
    st.sampled_from(["guided", "paper"]),
    st.integers(0, 2**32 - 1),
    st.integers(0, 3),
)
def test_batch_scores_are_bit_identical_to_the_reference(turns, heading, radius, fitness, seed, n_others):
    horizon = turns.shape[1]
    rng = np.random.default_rng(seed)
    cfg = PlannerConfig(
        optimizer="de",
        fitness=fitness,
        horizon_steps=horizon,
        view_radius_cells=radius,
        margin_cells=int(rng.integers(0, 3)),
        safety_distance_cells=float(rng.choice([1.5, 3.0])),
    )
    mission = rng.random((24, 24)) < 0.7
    searched = rng.random((24, 24)) < rng.random()
    col, row = (int(v) for v in rng.integers(-cfg.margin_cells, 24 + cfg.margin_cells, size=2))  # edges too
    others = np.array([col, row]) + rng.integers(-horizon - 2, horizon + 3, size=(n_others, horizon, 2))
    grid = Grid.for_config(mission, cfg)
    ctx = _context(grid, searched, col, row, others.reshape(-1, horizon, 2), cfg)
    expected = score_paths(legacy_path_geometry(turns, heading, radius, ctx.width), ctx, cfg)
    got = score_paths(path_geometry(turns, heading, radius, ctx.width, packed=False), ctx, cfg)
    for want, have in zip(expected, got):
        assert want.dtype == have.dtype and np.array_equal(want, have)
    # A row's score does not depend on the batch it is in (what the parent-key skip relies on).
    half = score_paths(path_geometry(turns[::2], heading, radius, ctx.width, packed=False), ctx, cfg)[0]
    assert np.array_equal(half, expected[0][::2])


@pytest.mark.parametrize("horizon", range(1, EXACT_MAX_HORIZON_STEPS - 2))
def test_tables_are_the_reference_tables(horizon):
    for radius in (0, 1, 2):
        for heading in range(8):
            table, reference = (
                path_table(horizon, radius, 131, heading),
                legacy_path_table(horizon, radius, 131, heading),
            )
            for field in FIELDS:
                assert np.array_equal(getattr(table, field), getattr(reference, field)), (radius, heading, field)


# --- DE with a key -----------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.booleans(), st.sampled_from([0.1, 0.5, 0.9]))
def test_run_de_with_a_key_is_run_de_without(seed, horizon, forced, crossover_rate):
    cfg = PlannerConfig(
        optimizer="de",
        horizon_steps=horizon,
        population_size=12,
        generations=15,
        crossover_forced_gene=forced,
        crossover_rate=crossover_rate,
    )
    # Few distinct scores (ties: greedy selection keeps the trial on >=, with or without the key).
    scores = np.random.default_rng(seed).integers(0, 4, size=3**horizon) / 4
    rows = {"plain": 0, "keyed": 0}

    def counting(name):
        def evaluate(genes):
            rows[name] += len(genes)
            return scores[gene_index(genes)]

        return evaluate

    plain = run_de(counting("plain"), cfg, np.random.default_rng(seed))
    keyed = run_de(counting("keyed"), cfg, np.random.default_rng(seed), key=gene_index)
    reference = legacy_run_de(lambda genes: scores[gene_index(genes)], cfg, np.random.default_rng(seed))
    for result in (plain, keyed):
        assert np.array_equal(result.genes, reference.genes) and np.array_equal(result.turns, reference.turns)
        assert result.score == reference.score
        assert np.array_equal(result.best_per_generation, reference.best_per_generation)
    assert rows["plain"] == cfg.population_size * (cfg.generations + 1)
    assert rows["keyed"] <= rows["plain"]


# --- whole runs ----------------------------------------------------------------------------------


def _runs(cfg, starts=None):
    starts = CIRCLE.start_array(cfg.n_uavs) if starts is None else starts
    with mock.patch.object(decsmu, "plan_uav", legacy_plan_uav):
        old = run_offline(CIRCLE.mission, starts, cfg)
    return old, run_offline(CIRCLE.mission, starts, cfg)


def _assert_same_run(old, new):
    assert np.array_equal(old.paths, new.paths)
    assert old.coverage_per_stage == new.coverage_per_stage
    assert old.turns_per_uav == new.turns_per_uav
    assert old.infeasible_stages == new.infeasible_stages
    assert (old.de_optimum_stages, old.de_checked_stages) == (new.de_optimum_stages, new.de_checked_stages)


@pytest.mark.parametrize(
    "keys",
    [
        {"fitness": "guided"},  # the default world, H = 11
        {"fitness": "paper", "margin_cells": 0},  # UAV4 starts outside: edge violations, the fallback
        {"horizon_steps": 13, "view_radius_cells": 2, "safety_distance_cells": 6.0, "comm_distance_cells": 40},
    ],
)
def test_a_run_beyond_the_tables_flies_the_reference_paths(keys):
    cfg = PlannerConfig(optimizer="de", stages=3, generations=40, **({"horizon_steps": 11} | keys))
    old, new = _runs(cfg)
    _assert_same_run(old, new)
    assert new.coverage > 0


@pytest.mark.parametrize("optimizer", ["exact", "de"])
def test_runs_with_tables_are_untouched(optimizer):
    old, new = _runs(PlannerConfig(optimizer=optimizer, stages=5, horizon_steps=7))
    _assert_same_run(old, new)
    if optimizer == "de":
        assert new.de_checked_stages == 20


def test_beyond_the_index_range_de_scores_every_trial_and_still_flies_the_reference():
    horizon = INDEX_MAX_HORIZON_STEPS + 1  # 3^H no longer fits int64: no key
    cfg = PlannerConfig(optimizer="de", horizon_steps=horizon, population_size=10, generations=4, stages=1, n_uavs=2)
    starts = np.array([[50, 50, 0], [60, 60, 2]])
    _assert_same_run(*_runs(cfg, starts))


def test_bench_de_prints_the_growth_table(capsys):
    from benchmarks import de as bench_de

    assert bench_de.main(["--horizons", "3", "10", "--stages", "1"]) == 0
    out = capsys.readouterr().out
    assert "| H | 3 | 10 |" in out and "| same paths | yes | yes |" in out and "nan" not in out
    assert (
        "| trials scored (new) | table | " in out
        and "new at H > 9 / new at H = 3 (CPU): H=10: " in out
        and "CPU ms" in out
    )


def test_bench_de_bad_map_is_one_line_and_exit_2(capsys):
    from benchmarks import de as bench_de

    assert bench_de.main(["--map", "no-such-map", "--stages", "1"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no-such-map" in err
