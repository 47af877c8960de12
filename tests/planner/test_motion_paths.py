"""Grid motion (Fig. 2), the view window (Fig. 3, Eq. 5), gene decoding (Eq. 12) and the 3^H tables."""

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.core.motion import HEADING_VECTORS, fly, mark_windows, straight_positions, window_offsets
from planner.core.paths import (
    PAD_OFFSET,
    all_sequences,
    decode_genes,
    gene_index,
    path_geometry,
    path_table,
    sequence_index,
)


@pytest.mark.parametrize(
    "heading, turns, expected_positions, expected_headings",
    [
        (0, [0], [(11, 10)], [0]),  # east, straight
        (0, [1], [(11, 9)], [1]),  # east, turn left -> north-east: the diagonal neighbour
        (0, [-1], [(11, 11)], [7]),  # east, turn right -> south-east
        (2, [1, 1], [(9, 9), (8, 9)], [3, 4]),  # north, left twice -> north-west then west
        (7, [1, 0, -1], [(11, 10), (12, 10), (13, 11)], [0, 0, 7]),
    ],
)
def test_fly_hand_computed(heading, turns, expected_positions, expected_headings):
    positions, headings = fly(10, 10, heading, np.array(turns))
    assert positions.tolist() == [list(p) for p in expected_positions]
    assert headings.tolist() == expected_headings


@given(st.integers(0, 7), st.lists(st.sampled_from([-1, 0, 1]), min_size=1, max_size=15))
def test_motion_never_turns_more_than_45_deg_and_never_stops(heading, turns):
    positions, headings = fly(0, 0, heading, np.array(turns))
    previous = np.vstack([[0, 0], positions[:-1]])
    steps = positions - previous
    # every step moves to one of the 8 neighbours (never stays, never jumps)
    assert (np.abs(steps).max(axis=1) == 1).all()
    # and goes along the new heading, which differs from the previous one by at most one notch
    assert (steps == HEADING_VECTORS[headings]).all()
    heading_before = np.concatenate([[heading], headings[:-1]])
    assert (np.minimum((headings - heading_before) % 8, (heading_before - headings) % 8) <= 1).all()


def test_straight_prediction():
    assert straight_positions(5, 5, 6, 3).tolist() == [[5, 6], [5, 7], [5, 8]]


def test_window_is_chebyshev_square():
    assert len(window_offsets(1)) == 9
    assert len(window_offsets(2)) == 25
    assert np.abs(window_offsets(2)).max() == 2


def test_mark_windows_eq5_only_mission_cells_and_clipped_at_the_edge():
    mission = np.zeros((4, 4), dtype=bool)
    mission[:, :2] = True
    searched = np.zeros_like(mission)
    mark_windows(searched, mission, np.array([[0, 0]]), 1)  # window reaches outside the raster
    expected = np.zeros_like(mission)
    expected[0:2, 0:2] = True
    assert (searched == expected).all()
    mark_windows(searched, mission, np.array([[3, 3], [-5, -5]]), 1)  # non-mission stays 0; far outside is ignored
    assert (searched == expected).all()


def test_decode_eq12_thresholds():
    genes = np.array([-1.0, -0.34, -1 / 3, 0.0, 1 / 3, 0.34, 1.0])
    assert decode_genes(genes).tolist() == [-1, -1, 0, 0, 0, 1, 1]
    assert decode_genes(genes * 2, x_max=2.0).tolist() == [-1, -1, 0, 0, 0, 1, 1]


def test_gene_index_matches_decode_then_index():
    genes = np.random.default_rng(3).uniform(-1, 1, size=(500, 7))
    assert (gene_index(genes) == sequence_index(decode_genes(genes))).all()


def test_all_sequences_are_all_distinct_and_indexed():
    seqs = all_sequences(4)
    assert seqs.shape == (81, 4)
    assert len({tuple(s) for s in seqs}) == 81
    assert (sequence_index(seqs) == np.arange(81)).all()


def naive_window_cells(heading, turns, radius):
    cells, (col, row), h = set(), (0, 0), heading
    for du in turns:
        h = (h + du) % 8
        col, row = col + HEADING_VECTORS[h][0], row + HEADING_VECTORS[h][1]
        cells |= {(col + dc, row + dr) for dc in range(-radius, radius + 1) for dr in range(-radius, radius + 1)}
    return cells


@pytest.mark.parametrize("heading", [0, 1, 6])
@pytest.mark.parametrize("radius", [0, 1, 2])
def test_table_window_cells_match_naive_sets(heading, radius):
    width = 101
    table = path_table(4, radius, width, heading)
    for index, turns in enumerate(all_sequences(4)):
        valid = table.window_flat[index] != PAD_OFFSET
        flat = set(table.window_flat[index][valid].tolist())
        assert flat == {r * width + c for c, r in naive_window_cells(heading, turns, radius)}


def test_distinct_window_counts_straight_and_diagonal():
    # Straight east for H = 7 with r = 1: 3 rows x 9 columns. Straight diagonal: 9 + 5 (H - 1) cells,
    # the paper's R1 normaliser (Eq. 16).
    geom = path_geometry(np.zeros((1, 7), dtype=int), 0, 1, 101)
    assert (geom.window_flat != PAD_OFFSET).sum() == 27
    geom = path_geometry(np.zeros((1, 7), dtype=int), 1, 1, 101)
    assert (geom.window_flat != PAD_OFFSET).sum() == 39


def test_table_is_cached_and_read_only():
    a = path_table(5, 1, 120, 3)
    assert path_table(5, 1, 120, 3) is a
    with pytest.raises(ValueError):
        a.window_flat[0, 0] = 1


def test_brute_force_equivalence_of_geometry_for_direct_evaluation():
    seqs = np.array(list(itertools.product([-1, 0, 1], repeat=3)))
    direct = path_geometry(seqs, 2, 1, 50)
    table = path_table(3, 1, 50, 2)
    order = sequence_index(seqs)
    assert (direct.steps == table.steps[order]).all()
    assert (direct.end_flat == table.end_flat[order]).all()
