"""Communication graph (Eq. 6) and map fusion (Eq. 7). Pure numpy.

Fusion is synchronous: every UAV's new map is computed from the maps as they stood before the
round, so the result does not depend on the UAVs' order. Single hop by default (the paper: UAVs
exchange maps with those in range but do not relay); multi-hop relays along chains of neighbours.
"""

from __future__ import annotations

import numpy as np

__all__ = ["comm_matrix", "fuse_maps"]


def comm_matrix(positions: np.ndarray, comm_distance_cells: float) -> np.ndarray:
    """(N, N) bool: UAVs i != j within cd of each other (Euclidean, in cells)."""
    positions = np.asarray(positions, dtype=np.float64)
    gaps = positions[:, None, :] - positions[None, :, :]
    linked = (gaps * gaps).sum(axis=2) <= comm_distance_cells**2
    np.fill_diagonal(linked, False)
    return linked


def _reachability(linked: np.ndarray) -> np.ndarray:
    reach = linked | np.eye(len(linked), dtype=bool)
    for k in range(len(reach)):
        reach |= reach[:, k : k + 1] & reach[k : k + 1, :]
    return reach


def fuse_maps(searched: np.ndarray, linked: np.ndarray, multi_hop: bool = False) -> np.ndarray:
    """Eq. 7 for all UAVs at once: searched (N, rows, cols) bool -> the fused maps (a new array)."""
    share = _reachability(linked) if multi_hop else linked | np.eye(len(linked), dtype=bool)
    flat = searched.reshape(len(searched), -1)
    return np.stack([flat[row].any(axis=0) for row in share]).reshape(searched.shape)
