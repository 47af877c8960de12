"""Differential evolution exactly as the paper (Sec. 3.2): DE/rand/1 with binomial crossover.

Eq. 9 uniform initialisation in [x_min, x_max]; Eq. 10 V = X_r1 + F (X_r2 - X_r3) with r1, r2, r3
distinct and != n, clipped to the bounds; Eq. 11 crossover takes v_h where rand <= CR (standard
DE's forced gene j_rand only when asked); Eq. 12 decoding; Eq. 13 greedy selection keeps the
trial when fit(trial) >= fit(parent). After T generations the best individual is the path.

When the fitness depends only on a key of the genes (the decoded turn sequence's index), `run_de`
can be given that key: a trial whose key is its parent's then takes the parent's score without
being evaluated (with CR = 0.1, 39-51 % of the trials at H = 11-15 on the circle: BENCHMARKS.md
section 16). The scores, hence the run, are the same as evaluating every trial; only the work differs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner.config import PlannerConfig
from planner.core.paths import decode_genes

__all__ = ["DeResult", "X_MAX", "X_MIN", "distinct_donors", "run_de"]

X_MIN, X_MAX = -1.0, 1.0


@dataclass(frozen=True)
class DeResult:
    genes: np.ndarray  # (H,) the best individual
    turns: np.ndarray  # (H,) its decoded turn sequence
    score: float
    best_per_generation: np.ndarray  # (T + 1,) best score after initialisation and each generation


def distinct_donors(rng: np.random.Generator, generations: int, population_size: int) -> np.ndarray:
    """(T, NP, 3) indices r1, r2, r3 for each generation and individual n: distinct and != n."""
    offsets = rng.integers(1, population_size, size=(generations, population_size, 3))
    while True:
        clash = (
            (offsets[..., 0] == offsets[..., 1])
            | (offsets[..., 0] == offsets[..., 2])
            | (offsets[..., 1] == offsets[..., 2])
        )
        if not clash.any():
            break
        offsets[clash] = rng.integers(1, population_size, size=(int(clash.sum()), 3))
    return (np.arange(population_size)[None, :, None] + offsets) % population_size


def run_de(
    evaluate: Callable[[np.ndarray], np.ndarray],
    cfg: PlannerConfig,
    rng: np.random.Generator,
    key: Callable[[np.ndarray], np.ndarray] | None = None,
) -> DeResult:
    """Maximise `evaluate` (genes (n, H) in [X_MIN, X_MAX] -> scores (n,)) by DE/rand/1.

    key: genes (n, H) -> (n,) such that a row's score depends only on its key and not on the other
    rows (e.g. gene_index): then only the trials whose key differs from their parent's are evaluated.
    """
    pop_size, horizon, factor = cfg.population_size, cfg.horizon_steps, cfg.mutation_factor
    population = X_MIN + rng.random((pop_size, horizon)) * (X_MAX - X_MIN)
    fitness = evaluate(population)
    keys = None if key is None else key(population)
    donors = distinct_donors(rng, cfg.generations, pop_size)
    take = rng.random((cfg.generations, pop_size, horizon)) <= cfg.crossover_rate
    if cfg.crossover_forced_gene:
        forced = rng.integers(0, horizon, size=(cfg.generations, pop_size))
        take[np.arange(cfg.generations)[:, None], np.arange(pop_size)[None, :], forced] = True
    best = np.empty(cfg.generations + 1)
    best[0] = fitness.max()
    for g in range(cfg.generations):
        picked = population.take(donors[g], axis=0)  # (NP, 3, H): rows r1, r2, r3
        mutant = picked[:, 0] + factor * (picked[:, 1] - picked[:, 2])
        np.minimum(np.maximum(mutant, X_MIN, out=mutant), X_MAX, out=mutant)
        trial = np.where(take[g], mutant, population)
        if keys is None:
            trial_fitness = evaluate(trial)
        else:
            trial_keys = key(trial)
            fresh = trial_keys != keys
            trial_fitness = fitness.copy()
            if fresh.any():
                trial_fitness[fresh] = evaluate(trial[fresh])
        keep = trial_fitness >= fitness
        np.copyto(population, trial, where=keep[:, None])
        if keys is not None:
            np.copyto(keys, trial_keys, where=keep)
        np.maximum(fitness, trial_fitness, out=fitness)
        best[g + 1] = fitness.max()
    winner = int(np.argmax(fitness))
    return DeResult(
        genes=population[winner].copy(),
        turns=decode_genes(population[winner], X_MAX),
        score=float(fitness[winner]),
        best_per_generation=best,
    )
