"""planner.serve.served: planner serve's scheduler flying sim_vehicle's Flight in-process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.catalogue import resolve_map
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.served import served_run


@pytest.fixture(scope="module")
def circle():
    return load_map(resolve_map("circle"))


def test_a_served_run_flies_its_stages_asynchronously_and_a_seed_fixes_it(circle):
    cfg = PlannerConfig(stages=8)
    first, again = served_run(circle, cfg), served_run(circle, cfg)
    assert first.coverage_per_stage == again.coverage_per_stage and first.turns_per_uav == again.turns_per_uav
    c = first.coverage_per_stage
    assert len(c) == 8 and all(a <= b for a, b in zip(c, c[1:])) and 0.0 < c[0] < c[-1] < 1.0
    assert first.uploads == cfg.n_uavs * cfg.stages  # one mission per vehicle-stage: none is lost, none retried
    assert first.gaps_s == [0.0] * (cfg.n_uavs * (cfg.stages - 1))  # every mission came before the last waypoint
    # each stage is H cells of Eq. 4 flight: between H straight cells and H diagonal ones (plus the turns)
    cell_s = circle.georef.cell_size_m / cfg.airspeed_m_s
    per_stage_s = first.sim_time_s / cfg.stages
    assert cfg.horizon_steps * cell_s * 0.9 < per_stage_s < cfg.horizon_steps * cell_s * math.sqrt(2.0) * 1.3


def test_the_starts_given_are_the_starts_flown(circle):
    cfg = PlannerConfig(stages=3)
    starts = circle.start_array(cfg.n_uavs)
    assert served_run(circle, cfg, starts).coverage_per_stage == served_run(circle, cfg).coverage_per_stage
    moved = served_run(circle, cfg, starts + np.array([0, 5, 0]))  # every UAV 5 rows further south
    assert moved.coverage_per_stage != served_run(circle, cfg).coverage_per_stage


def test_an_upload_slower_than_the_lead_makes_the_vehicles_circle_and_skip_what_they_passed(circle):
    """Uploads take 12 cells of flight, more than the 5 waypoints of lead: each vehicle flies its
    mission to the end, circles, and the next one comes late (a gap); the waypoints it passed
    meanwhile are skipped (SetCurrent), and the run still ends every stage."""
    cfg = PlannerConfig(stages=5)
    slow = served_run(circle, cfg, upload_latency_cells=(12.0, 12.0))
    assert len(slow.coverage_per_stage) == 5 and slow.uploads == cfg.n_uavs * cfg.stages
    assert len(slow.gaps_s) == cfg.n_uavs * (cfg.stages - 1) and min(slow.gaps_s) > 0.0
    cell_s = circle.georef.cell_size_m / cfg.airspeed_m_s
    assert max(slow.gaps_s) < 12.0 * cell_s  # circling, at most the latency beyond the lead
    assert slow.skipped_waypoints >= cfg.n_uavs * (cfg.stages - 1)  # at least one a vehicle-stage
    fast = served_run(circle, cfg, upload_latency_cells=(0.0, 0.0))
    assert fast.sim_time_s < slow.sim_time_s and fast.skipped_waypoints == 0 and max(fast.gaps_s) == 0.0


def test_the_latency_seed_sets_the_vehicles_phases(circle):
    cfg = PlannerConfig(stages=12)
    runs = [served_run(circle, cfg, latency_seed=k).coverage_per_stage for k in range(3)]
    assert runs[0] == served_run(circle, cfg, latency_seed=0).coverage_per_stage
    assert len({tuple(r) for r in runs}) > 1


def test_territory_covers_faster_than_guided_in_serves_loop(circle):
    """Issue 11's rule for the default, in serve's loop: territory ahead of guided (stage 45 of
    the circle, 2 latency seeds; over 8 orders territory's worst reaches 99 % 16 stages before
    guided's best, BENCHMARKS.md "Coverage mode territory")."""
    for seed in (0, 1):
        got = {
            f: served_run(circle, PlannerConfig(fitness=f, stages=45), latency_seed=seed).coverage_per_stage[-1]
            for f in ("guided", "territory")
        }
        assert got["territory"] > got["guided"] + 0.02


def test_bench_territory_runs_the_served_loop(capsys):
    from benchmarks.territory import main

    assert main(["--maps", "malta", "--fitness", "territory", "--stages", "4", "--jobs", "1", "--loop", "served"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("served loop, 4 stages")
    row = next(line for line in out.splitlines() if line.startswith("| malta |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "territory" and cells[11:14] == ["-", "-", "-"]  # the offline loop's columns only
