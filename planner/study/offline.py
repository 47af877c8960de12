"""An offline DECSMU run: the stage loop with the plan flown exactly, timed per stage."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.config import PlannerConfig
from planner.core.decsmu import Grid, StagePlan, SwarmState, coverage, fly_stage, initial_state, plan_stage
from planner.errors import PlannerError

__all__ = ["RunResult", "run_figures", "run_offline"]


@dataclass
class RunResult:
    """What a run produced. paths: (N, stages * H + 1, 2) cells flown, start first."""

    config: PlannerConfig
    mission_cells: int
    coverage_per_stage: list[float] = field(default_factory=list)
    planning_time_per_stage_s: list[float] = field(default_factory=list)
    turns_per_uav: list[int] = field(default_factory=list)
    de_optimum_stages: int = 0  # UAV-stages where DE's path scored as the exact optimum
    de_checked_stages: int = 0  # UAV-stages where that could be checked
    infeasible_stages: int = 0  # UAV-stages where no feasible path existed (fallback taken)
    paths: np.ndarray | None = None
    covered: np.ndarray | None = None

    @property
    def coverage(self) -> float:
        return self.coverage_per_stage[-1] if self.coverage_per_stage else 0.0

    def to_json(self) -> dict:
        return {
            **run_figures(self),
            "de_optimum_share": self.de_optimum_stages / self.de_checked_stages if self.de_checked_stages else None,
            "infeasible_uav_stages": self.infeasible_stages,
            "paths": self.paths.tolist() if self.paths is not None else None,
            "config": self.config.to_dict(),
        }


def run_figures(result: Any) -> dict:
    """The figures `planner run --json` and `planner serve --json` (ServeResult) begin with."""
    return {
        "coverage": result.coverage,
        "coverage_per_stage": result.coverage_per_stage,
        "planning_time_per_stage_s": result.planning_time_per_stage_s,
        "turns_per_uav": result.turns_per_uav,
        "mission_cells": result.mission_cells,
    }


def run_offline(
    mission: np.ndarray,
    starts: np.ndarray,
    cfg: PlannerConfig,
    on_stage: Callable[[int, float], None] | None = None,
    plan: Callable[[Grid, SwarmState, PlannerConfig, np.random.Generator], StagePlan] = plan_stage,
) -> RunResult:
    """Run cfg.stages stages from `starts` (N, 3) (col, row, heading); on_stage(k, coverage) after each.

    `plan` plans a stage: DECSMU's `plan_stage` by default; planner.core.baselines' planners fit in its
    place, so a baseline's figures are measured by this same loop."""
    grid = Grid.for_config(mission, cfg)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 3)
    for col, row, _ in starts:
        if not grid.is_flyable(int(col), int(row)):
            raise PlannerError(f"start cell ({col}, {row}) is outside the flyable area")
    rng = np.random.default_rng(cfg.seed)
    state = initial_state(grid, starts, cfg)
    result = RunResult(cfg, int(np.count_nonzero(grid.mission)))
    trail = [state.positions[:, None, :]]
    turns = np.zeros(len(starts), dtype=np.int64)
    for k in range(cfg.stages):
        t0 = time.perf_counter()
        stage = plan(grid, state, cfg, rng)
        result.planning_time_per_stage_s.append(time.perf_counter() - t0)
        state = fly_stage(grid, state, stage.positions, stage.headings[:, -1], cfg)
        trail.append(stage.positions)
        turns += np.count_nonzero(stage.turns, axis=1)
        result.infeasible_stages += int(np.count_nonzero(stage.violations))
        if stage.de_found_optimum is not None:
            result.de_optimum_stages += int(stage.de_found_optimum.sum())
            result.de_checked_stages += len(stage.de_found_optimum)
        result.coverage_per_stage.append(coverage(grid, state))
        if on_stage is not None:
            on_stage(k + 1, result.coverage_per_stage[-1])
    result.turns_per_uav = turns.tolist()
    result.paths = np.concatenate(trail, axis=1)
    result.covered = state.covered
    return result
