"""H-step paths as turn sequences: gene decoding (Eq. 12), geometry, and the 3^H tables.

A path is a sequence in {-1, 0, +1}^H. Its geometry relative to its start is what fitness needs:
the step positions, and the de-duplicated cells its H view windows cover (dCov counts each cell
once, Eq. 14-15). `path_geometry` computes it for any batch of sequences; `path_table` computes
it once for all 3^H sequences per heading, so a stage only gathers the map at precomputed offsets
(docs/design/algorithm.md, "H-step paths"). Beyond the tables (H > 9) DE calls `path_geometry(..., packed=False)` every
generation on the trials with a new turn sequence: the cells are the first window plus what each
later step adds (at most 4r + 1 cells, not (2r + 1)^2), and repeats are blanked, not packed away.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planner.core.motion import HEADING_VECTORS, window_offsets

__all__ = [
    "INDEX_MAX_HORIZON_STEPS",
    "PAD_OFFSET",
    "PathGeometry",
    "all_sequences",
    "decode_genes",
    "gene_index",
    "path_geometry",
    "path_table",
    "sequence_index",
]


# Beyond any grid: np.take(..., mode="clip") maps it to the last element, a 0 sentinel.
PAD_OFFSET = 2**40
# The largest H whose 3^H sequence indices fit int64 (sequence_index and gene_index are exact).
INDEX_MAX_HORIZON_STEPS = 39


def decode_genes(genes: np.ndarray, x_max: float = 1.0) -> np.ndarray:
    """Eq. 12: gene > x_max/3 -> +1 (left), gene < -x_max/3 -> -1 (right), else 0 (straight)."""
    genes = np.asarray(genes)
    return (genes > x_max / 3.0).astype(np.int8) - (genes < -x_max / 3.0).astype(np.int8)


def gene_index(genes: np.ndarray, x_max: float = 1.0) -> np.ndarray:
    """sequence_index(decode_genes(genes)) in one pass: DE's hot path."""
    genes = np.asarray(genes)
    digits = (genes > x_max / 3.0).view(np.uint8) + (genes >= -x_max / 3.0).view(np.uint8)
    return digits @ _powers_of_3(genes.shape[-1])


@lru_cache(maxsize=64)
def _powers_of_3(horizon_steps: int) -> np.ndarray:
    powers = 3 ** np.arange(horizon_steps, dtype=np.int64)
    powers.setflags(write=False)
    return powers


def sequence_index(turns: np.ndarray) -> np.ndarray:
    """Index of each turn sequence (..., H) in `all_sequences(H)`: base 3, gene h is digit h."""
    turns = np.asarray(turns, dtype=np.int64)
    return ((turns + 1) * 3 ** np.arange(turns.shape[-1], dtype=np.int64)).sum(axis=-1)


@lru_cache(maxsize=16)
def all_sequences(horizon_steps: int) -> np.ndarray:
    """All 3^H turn sequences (3^H, H) as int8, ordered so that row k has sequence_index k."""
    index = np.arange(3**horizon_steps, dtype=np.int64)
    digits = (index[:, None] // 3 ** np.arange(horizon_steps, dtype=np.int64)) % 3
    seqs = (digits - 1).astype(np.int8)
    seqs.setflags(write=False)
    return seqs


@dataclass(frozen=True)
class PathGeometry:
    """Geometry of n paths from one start and heading, in cells relative to the start.

    steps: (n, H, 2) (dcol, drow) after each step; end_heading: (n,); n_turns: (n,);
    window_flat: (n, K) flat offsets (drow * width + dcol) of each path's distinct window cells, each
    once, the rest of the row PAD_OFFSET (gather with mode="clip" from a grid ending in a 0
    sentinel): packed (distinct cells sorted at the front, K their largest count) or, from
    path_geometry(..., packed=False), sorted in place with the repeats blanked;
    end_flat: (n,) flat offset of the end cell.
    """

    steps: np.ndarray
    end_heading: np.ndarray
    n_turns: np.ndarray
    window_flat: np.ndarray
    end_flat: np.ndarray


@lru_cache(maxsize=32)
def _window_parts(radius_cells: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat window offsets: the whole window (W,), and per heading (8, 4r+1) the cells a step along
    that heading adds to the previous window (2r+1 straight, 4r+1 diagonal; straight rows repeat
    their first cell, which de-duplication drops)."""
    offsets = window_offsets(radius_cells)
    whole = offsets[:, 1] * width + offsets[:, 0]
    added = np.empty((8, 4 * radius_cells + 1), dtype=np.int64)
    for heading, vector in enumerate(HEADING_VECTORS):
        fresh = whole[np.abs(offsets + vector).max(axis=1) > radius_cells]
        added[heading] = np.concatenate([fresh, np.repeat(fresh[:1], added.shape[1] - len(fresh))])
    for arr in (whole, added):
        arr.setflags(write=False)
    return whole, added


def path_geometry(turns: np.ndarray, heading: int, radius_cells: int, width: int, packed: bool = True) -> PathGeometry:
    """Geometry of the sequences `turns` (n, H) flown from heading `heading` on a grid `width` cells wide.

    The window cells are the first step's whole window plus, for each later step, the cells it adds
    to the previous step's window; duplicates (from non-adjacent steps) are found by a row sort.
    packed: each row's distinct cells sorted at the front, cut at the largest count K (the tables'
    layout); else window_flat keeps the sorted candidate columns with every repeat set to PAD_OFFSET
    (no compaction: DE's batches, where the width costs nothing and the argsort would).
    """
    turns = np.asarray(turns, dtype=np.int64)
    n, _ = turns.shape
    # DE calls this on small batches every generation, where each numpy call's overhead is most of
    # the cost: operations in place, `& 7` for `% 8` (two's complement), take and add.accumulate
    # for fancy indexing and cumsum (the same numbers, fewer layers).
    headings = np.add.accumulate(turns, axis=1)
    headings += heading
    headings &= 7
    steps = np.add.accumulate(HEADING_VECTORS.take(headings, axis=0), axis=1)  # (n, H, 2)
    step_flat = steps[..., 1] * width
    step_flat += steps[..., 0]
    whole, added = _window_parts(radius_cells, width)
    later = added.take(headings[:, 1:], axis=0)
    later += step_flat[:, 1:, None]
    flat = np.concatenate([step_flat[:, :1] + whole, later.reshape(n, -1)], axis=1)
    flat.sort(axis=1)
    repeat = flat[:, 1:] == flat[:, :-1]
    if packed:
        first = np.ones_like(flat, dtype=bool)
        np.logical_not(repeat, out=first[:, 1:])
        k = int(first.sum(axis=1).max())
        # Move each row's distinct cells to the front (stable keeps them sorted), then cut at K.
        order = np.argsort(~first, axis=1, kind="stable")[:, :k]
        window_flat = np.take_along_axis(flat, order, axis=1)
        window_flat[~np.take_along_axis(first, order, axis=1)] = PAD_OFFSET
    else:
        window_flat = flat
        window_flat[:, 1:][repeat] = PAD_OFFSET
    return PathGeometry(
        steps=steps,
        end_heading=headings[:, -1],
        n_turns=(turns != 0).sum(axis=1),
        window_flat=window_flat,
        end_flat=step_flat[:, -1],
    )


@lru_cache(maxsize=64)
def path_table(horizon_steps: int, radius_cells: int, width: int, heading: int) -> PathGeometry:
    """Geometry of all 3^H sequences from `heading` (row k = sequence_index k), computed once."""
    geom = path_geometry(all_sequences(horizon_steps), heading, radius_cells, width)
    for arr in (geom.steps, geom.end_heading, geom.n_turns, geom.window_flat, geom.end_flat):
        arr.setflags(write=False)
    return geom
