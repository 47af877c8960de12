"""Large fleets and maps (issue 10, parts 5 and 6): the patch-based, bit-packed core plans exactly
as the whole-map core did, and a vehicle pushed beyond the grids is planned for, not a crash.

These are guided's (and paper's) cores: every config names its fitness, whatever the default.
The reference is the previous core (main before this change), kept verbatim as
benchmarks.fleet.WholeMapCore (the benchmark runs it beside the new one): dense
(N, rows, cols) maps, a whole-map distance transform per UAV, all-pairs fusion. Same seed -> the
same turns, positions, planned new cells, violations, maps and coverage, stage by stage.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.ndimage import distance_transform_cdt

from benchmarks.fleet import WholeMapCore, random_small_case
from planner.config import PlannerConfig
from planner.core import fusion
from planner.core.decsmu import Grid, SwarmState, _context, coverage, fly_stage, initial_state, plan_stage
from planner.core.fusion import PackedMaps, fuse_maps
from planner.core.maps import load_map
from planner.study.offline import run_offline

REPO = Path(__file__).resolve().parents[2]


def _disc(size=40, radius=15):
    yy, xx = np.mgrid[0:size, 0:size]
    return (xx + 0.5 - size / 2) ** 2 + (yy + 0.5 - size / 2) ** 2 <= radius**2


def _blobs(seed, shape=(36, 48)):
    """A ragged random mission: thresholded smoothed noise."""
    from scipy.ndimage import uniform_filter

    noise = uniform_filter(np.random.default_rng(seed).random(shape), size=7)
    return noise > np.median(noise)


def _two_islands():
    """Two far islands, so a UAV between them is far (d0 beyond the first search box) from both."""
    mission = np.zeros((30, 150), dtype=bool)
    mission[5:25, 2:14] = True
    mission[8:20, 130:146] = True
    return mission


def _corner_starts(mission, n):
    from planner.core.maps import MissionMap

    return MissionMap("t", mission, None, (), "t").start_array(n)


CASES = [
    # (name, mission, starts, config keys, stages)
    ("disc guided exact", _disc(), _corner_starts(_disc(), 4), {}, 40),
    ("disc paper exact margin 0", _disc(), _corner_starts(_disc(), 6), {"fitness": "paper", "margin_cells": 0}, 30),
    (
        "blobs guided de",
        _blobs(1),
        _corner_starts(_blobs(1), 5),
        {"optimizer": "de", "population_size": 20, "generations": 15},
        25,
    ),
    ("blobs guided exact 8 uavs cd 12", _blobs(2), _corner_starts(_blobs(2), 8), {"comm_distance_cells": 12.0}, 40),
    (
        "blobs multi-hop",
        _blobs(3),
        _corner_starts(_blobs(3), 7),
        {"multi_hop_fusion": True, "comm_distance_cells": 15.0},
        30,
    ),
    (
        "blobs H=4 r=2 sd 2.5",
        _blobs(4),
        _corner_starts(_blobs(4), 4),
        {"horizon_steps": 4, "view_radius_cells": 2, "safety_distance_cells": 2.5},
        30,
    ),
    (
        "two islands guided, far starts",
        _two_islands(),
        np.array([[70, 15, 0], [75, 10, 4], [60, 28, 2]]),
        {"comm_distance_cells": 8.0},
        40,
    ),
    (
        "blobs H=10 de",
        _blobs(5),
        _corner_starts(_blobs(5), 3),
        {"optimizer": "de", "horizon_steps": 10, "population_size": 12, "generations": 8},
        12,
    ),
]


@pytest.mark.parametrize("name, mission, starts, keys, stages", CASES, ids=[c[0] for c in CASES])
def test_plans_are_bit_identical_to_the_whole_map_core(name, mission, starts, keys, stages):
    cfg = PlannerConfig(**{"fitness": "guided", **keys})
    grid = Grid.for_config(mission, cfg)
    rng_new, rng_old = np.random.default_rng(7), np.random.default_rng(7)
    new, old = initial_state(grid, starts, cfg), WholeMapCore.initial_state(grid, starts, cfg)
    inside_pad = True
    for _ in range(stages):
        plan = plan_stage(grid, new, cfg, rng_new)
        plans = WholeMapCore.plan_stage(grid, old, cfg, rng_old)
        assert plan.turns.tolist() == [p[0].tolist() for p in plans]
        assert plan.new_cells.tolist() == [p[1] for p in plans]
        assert plan.violations.tolist() == [p[2] for p in plans]
        assert np.array_equal(plan.positions, np.array([p[3] for p in plans]))
        new = fly_stage(grid, new, plan.positions, plan.headings[:, -1], cfg)
        old = WholeMapCore.fly_stage(grid, old, plan.positions, plan.headings[:, -1], cfg)
        assert np.array_equal(new.local_searched, old[2])
        assert np.array_equal(new.covered, old[3])
        assert coverage(grid, new) == float(np.count_nonzero(old[3] & mission)) / float(np.count_nonzero(mission))
        # The old core read beyond its padded grid when a UAV left it; these cases never do.
        inside_pad &= bool(
            (np.abs(new.positions - np.array(mission.shape[::-1]) / 2).max() < grid.width / 2 - cfg.horizon_steps)
        )
    assert inside_pad
    assert 0.0 < coverage(grid, new) <= 1.0


@pytest.mark.parametrize("chunk_keys", [1 << 20, 7])
def test_packed_fusion_equals_dense_fusion_under_changing_links(chunk_keys, monkeypatch):
    """Random walks of windows and links over many rounds: PackedMaps.fuse == fuse_maps every round
    (also with the candidates fused a few keys at a time)."""
    monkeypatch.setattr(fusion, "_CHUNK_KEYS", chunk_keys)
    rng = np.random.default_rng(3)
    mission = rng.random((23, 37)) < 0.8
    for multi_hop in (False, True):
        n = 9
        packed, dense = PackedMaps(n, mission.shape), np.zeros((n,) + mission.shape, dtype=bool)
        for _ in range(25):
            for i in range(n):
                cells = rng.integers(0, mission.size, size=rng.integers(0, 15))
                cells = cells[mission.ravel()[cells]]  # repeats allowed
                packed.mark(np.full(len(cells), i), cells)
                dense[i].ravel()[cells] = True
            linked = rng.random((n, n)) < 0.15
            linked = (linked | linked.T) & ~np.eye(n, dtype=bool)
            packed.fuse(linked, multi_hop)
            dense = fuse_maps(dense, linked, multi_hop)
            assert all(np.array_equal(packed.dense(i), dense[i]) for i in range(n))
            assert packed.known.tolist() == dense.reshape(n, -1).sum(axis=1).tolist()


def test_a_uav_far_beyond_the_grids_gets_exact_patches():
    """Beyond the old padded grid (where the old gather wrapped rows or raised IndexError): the
    unsearched patch is empty and the distances are the exact chessboard distances."""
    cfg = PlannerConfig(margin_cells=0, fitness="guided")
    mission = np.zeros((12, 12), dtype=bool)
    mission[3:9, 2:5] = True
    grid = Grid.for_config(mission, cfg)
    col, row = 12 + 3 * grid.pad_cells, -2 * grid.pad_cells
    ctx = _context(grid, np.zeros_like(mission), col, row, np.zeros((0, 7, 2), dtype=np.int64), cfg)
    assert ctx.unsearched_flat.sum() == 0
    c0, r0 = ctx.patch_origin
    rows, cols = np.nonzero(mission)
    for k in range(ctx.width * ctx.width):
        r, c = r0 + k // ctx.width, c0 + k % ctx.width
        assert ctx.distance_flat[k] == np.maximum(np.abs(rows - r), np.abs(cols - c)).min()
    assert ctx.distance_flat[-1] == ctx.distance_max  # the sentinel: far


@settings(derandomize=True, max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    # 7, 73, 115: random_small_case seeds where the old core raised IndexError (margin 0, sd 3.5, 20 stages)
    seed=st.one_of(st.sampled_from([7, 73, 115]), st.integers(0, 2**31 - 1)),
    margin=st.sampled_from([0, 0, 0, 1, None]),
    sd=st.sampled_from([1.5, 2.5, 3.5, 3.5]),
    fitness=st.sampled_from(["guided", "guided", "paper"]),
)
def test_random_small_maps_never_crash_and_only_fallbacks_leave_the_flyable_area(seed, margin, sd, fitness):
    """The issue's search (random 12 x 12 maps and starts, margin 0: 16 of 200 runs crashed) as a
    property: every run finishes, coverage is a fraction, and a UAV ends a stage outside the
    flyable area only when its plan was a fallback (no feasible path)."""
    mission, starts = random_small_case(seed)
    cfg = PlannerConfig(margin_cells=margin, safety_distance_cells=sd, fitness=fitness, stages=20, seed=seed % 1000)
    grid = Grid.for_config(mission, cfg)
    state = initial_state(grid, starts, cfg)
    rng = np.random.default_rng(cfg.seed)
    for _ in range(cfg.stages):
        plan = plan_stage(grid, state, cfg, rng)
        for i, positions in enumerate(plan.positions):
            if any(not grid.is_flyable(int(c), int(r)) for c, r in positions):
                assert plan.violations[i] > 0
        state = fly_stage(grid, state, plan.positions, plan.headings[:, -1], cfg)
    assert 0.0 < coverage(grid, state) <= 1.0


def test_the_issue_cli_case_runs(tmp_path):
    """`planner run --map tiny16.yaml --uavs 12 --stages 40` with sd 3.5 and margin 0 ended in a traceback."""
    (tmp_path / "tiny16.yaml").write_text(
        "grid_size_cells: [16, 16]\nregion: {type: rectangle, min: [0, 0], max: [16, 16]}\n"
    )
    (tmp_path / "cfg.yaml").write_text("safety_distance_cells: 3.5\nmargin_cells: 0\n")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "planner",
            "run",
            "--map",
            "tiny16.yaml",
            "--uavs",
            "12",
            "--stages",
            "40",
            "--config",
            "cfg.yaml",
            "-q",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "coverage" in proc.stdout


def test_offline_runs_on_a_shipped_map_match_the_old_core():
    """The rectangle map, default config, 4 UAVs from the file's starts: coverage per stage equal."""
    mission_map = load_map(REPO / "maps" / "rectangle.yaml")
    cfg = PlannerConfig(stages=25, fitness="guided")
    result = run_offline(mission_map.mission, mission_map.start_array(4), cfg)
    grid = Grid.for_config(mission_map.mission, cfg)
    rng = np.random.default_rng(cfg.seed)
    old = WholeMapCore.initial_state(grid, mission_map.start_array(4), cfg)
    for k in range(cfg.stages):
        plans = WholeMapCore.plan_stage(grid, old, cfg, rng)
        old = WholeMapCore.fly_stage(
            grid, old, np.array([p[3] for p in plans]), np.array([p[4][-1] for p in plans]), cfg
        )
        cov = float(np.count_nonzero(old[3] & grid.mission)) / float(np.count_nonzero(grid.mission))
        assert result.coverage_per_stage[k] == cov


@pytest.mark.parametrize("seed", range(6))
def test_the_patches_equal_the_whole_map_grids_around_the_uav(seed):
    """unsearched_flat and distance_flat cell by cell against the old padded grid and its whole-map
    transform, at random starts on random maps (sparse ones push d0 beyond the first box)."""
    rng = np.random.default_rng(seed)
    mission = rng.random((40, 60)) < 0.5
    searched = rng.random(mission.shape) < [0.3, 0.9, 0.99, 0.999, 0.9995, 0.0][seed]
    if not (mission & ~searched).any():
        searched[np.nonzero(mission)[0][0], np.nonzero(mission)[1][0]] = False
    cfg = PlannerConfig(
        horizon_steps=int(rng.integers(2, 8)), view_radius_cells=int(rng.integers(0, 3)), fitness="guided"
    )
    grid = Grid.for_config(mission, cfg)
    old_unsearched = grid.padded(mission & ~searched)
    old_distance = distance_transform_cdt(~old_unsearched, metric="chessboard")
    for col, row in rng.integers(-cfg.horizon_steps, [60 + cfg.horizon_steps, 40 + cfg.horizon_steps], size=(10, 2)):
        ctx = _context(grid, searched, int(col), int(row), np.zeros((0, cfg.horizon_steps, 2), dtype=np.int64), cfg)
        c0, r0 = ctx.patch_origin
        p = grid.pad_cells
        window = (slice(r0 + p, r0 + p + ctx.width), slice(c0 + p, c0 + p + ctx.width))
        assert np.array_equal(ctx.unsearched_flat[:-1].reshape(ctx.width, ctx.width), old_unsearched[window])
        assert np.array_equal(ctx.distance_flat[:-1].reshape(ctx.width, ctx.width), old_distance[window])
        assert ctx.distance_max == float(sum(old_unsearched.shape))


def test_local_searched_reads_one_uav_at_a_time_like_the_dense_maps():
    """state.local_searched[i] (what planner.core.baselines reads) is UAV i's dense map; np.asarray all."""
    mission = _disc()
    cfg = PlannerConfig(fitness="guided")
    grid = Grid.for_config(mission, cfg)
    starts = _corner_starts(mission, 4)
    new, old = initial_state(grid, starts, cfg), WholeMapCore.initial_state(grid, starts, cfg)
    assert len(new.local_searched) == 4 and new.local_searched.shape == old[2].shape
    assert all(np.array_equal(new.local_searched[i], old[2][i]) for i in range(4))
    assert np.array_equal(new.local_searched[-1], old[2][-1])
    assert np.array_equal(np.asarray(new.local_searched), old[2])


def test_a_state_built_from_dense_maps_plans_and_fuses_like_the_old_core():
    """SwarmState(positions, headings, dense maps, covered) (planner.core.baselines' tests build them so)."""
    mission = _blobs(6)
    cfg = PlannerConfig(comm_distance_cells=30.0, fitness="guided")
    grid = Grid.for_config(mission, cfg)
    starts = _corner_starts(mission, 4)
    old = WholeMapCore.initial_state(grid, starts, cfg)
    local = old[2].copy()
    local[0] |= mission & (np.arange(mission.shape[1]) < 20)  # UAV 0 has searched the west
    old = (old[0], old[1], local, old[3])
    new = SwarmState(old[0], old[1], local.copy(), old[3].copy())
    rng_new, rng_old = np.random.default_rng(1), np.random.default_rng(1)
    for _ in range(6):
        plan = plan_stage(grid, new, cfg, rng_new)
        plans = WholeMapCore.plan_stage(grid, old, cfg, rng_old)
        assert plan.turns.tolist() == [p[0].tolist() for p in plans]
        new = fly_stage(grid, new, plan.positions, plan.headings[:, -1], cfg)
        old = WholeMapCore.fly_stage(grid, old, plan.positions, plan.headings[:, -1], cfg)
        assert np.array_equal(np.asarray(new.local_searched), old[2])
    assert new.local_searched.copy().shape == old[2].shape
