"""The serve scheduler's bit-packed maps, fused incrementally: exactly the dense maps fused whole."""

from pathlib import Path

import numpy as np
import pytest

from planner.config import PlannerConfig
from planner.core.decsmu import Grid, MapView
from planner.core.fusion import comm_matrix, fuse_maps
from planner.core.maps import load_map
from planner.core.motion import mark_windows
from planner.serve.scheduler import Scheduler

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")


@pytest.mark.parametrize("seed", range(6))
def test_the_packed_maps_fuse_to_what_the_dense_fusion_gives(seed):
    """Random walks of vehicles over a random mission: windows reported (and some of a vehicle of
    a crashed run, coverage only), vehicles lost and back, links as the positions give them, fused
    in rounds, several in a row at times (vehicles planning in one tick): after every round each
    vehicle's packed map is the dense reference's, and so are `covered` and the counts."""
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(20, 60)), int(rng.integers(20, 60))
    mission = rng.random((rows, cols)) < rng.uniform(0.4, 0.95)
    n = int(rng.integers(2, 14))
    cfg = PlannerConfig(
        n_uavs=n,
        comm_distance_cells=float(rng.uniform(3.0, 25.0)),
        view_radius_cells=int(rng.integers(1, 3)),
        multi_hop_fusion=bool(seed % 2),
    )
    s = Scheduler(Grid.for_config(mission, cfg), CIRCLE.georef, cfg, n, speedup=1.0)
    dense = np.zeros((n, rows, cols), dtype=bool)
    covered = np.zeros((rows, cols), dtype=bool)
    positions = np.column_stack([rng.uniform(-2, cols + 2, n), rng.uniform(-2, rows + 2, n)])
    alive = np.ones(n, dtype=bool)
    for _ in range(40):
        for _ in range(int(rng.integers(1, 4 * n))):  # reports between two rounds, in any order
            i = int(rng.integers(n))
            positions[i] += rng.normal(0.0, 1.5, 2)
            col_f, row_f = positions[i]
            cell = np.array([[int(np.floor(col_f)), int(np.floor(row_f))]])
            who = None if rng.random() < 0.05 else i
            s.see(who, col_f, row_f)
            mark_windows(covered, mission, cell, cfg.view_radius_cells)
            if who is not None:
                mark_windows(dense[i], mission, cell, cfg.view_radius_cells)
        alive ^= rng.random(n) < 0.1  # lost, or back
        alive[int(rng.integers(n))] = True  # the one that plans
        indices = [int(i) for i in np.flatnonzero(alive)]
        cells = np.floor(positions[indices]).astype(np.int64)
        linked = comm_matrix(cells, cfg.comm_distance_cells)
        for _ in range(int(rng.integers(1, 3))):
            s.fuse(indices, linked)
            dense[indices] = fuse_maps(dense[indices], linked, cfg.multi_hop_fusion)
        assert np.array_equal(np.asarray(s.local), dense)
        assert np.array_equal(s.maps.known, dense.reshape(n, -1).sum(axis=1))
        assert np.array_equal(s.covered, covered)
    i = int(rng.integers(n))  # what planning reads: boxes of the vehicle's map, False beyond the raster
    assert isinstance(s.map_of(i), MapView)
    assert np.array_equal(s.map_of(i).box(-3, rows + 3, -3, cols + 3)[3:-3, 3:-3], dense[i])


def test_the_packed_scheduler_uploads_what_the_dense_one_did():
    """benchmarks.scheduler's synthetic fleet under both schedulers: the same missions, stage by
    stage (the digest of every upload and every stage's coverage), and the same coverage."""
    from benchmarks.scheduler import run_scheduler

    cfg = PlannerConfig(comm_distance_cells=30.0)
    packed = run_scheduler(CIRCLE, cfg, 6, "packed", stages=3)
    dense = run_scheduler(CIRCLE, cfg, 6, "dense", stages=3)
    assert packed["plans"] == dense["plans"] == 18 and packed["stages"] == 3
    assert packed["digest"] == dense["digest"] and packed["coverage"] == dense["coverage"]


def test_local_reads_as_dense_maps_and_memory_stays_bounded_without_reads():
    """tracker.local: every vehicle's map as dense bool, read-only (a view on demand); reports
    queued for marking never pile up beyond a batch when nothing reads the maps."""
    from planner.serve import tracking

    cfg = PlannerConfig(n_uavs=2)
    s = Scheduler(Grid.for_config(CIRCLE.mission, cfg), CIRCLE.georef, cfg, 2, speedup=1.0)
    for k in range(3 * tracking.MARK_BATCH):
        s.see(k % 2, 30.5 + (k % 7), 40.5)
        assert len(s._unmarked) < 3 * tracking.MARK_BATCH
    local = s.local
    assert local.shape == (2,) + CIRCLE.mission.shape and len(local) == 2
    assert local[0].dtype == bool and local[0][40, 30] and not local[0][10, 10]
    assert np.array_equal(np.asarray(local)[1], local[1])
