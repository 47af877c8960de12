"""Communication graph (Eq. 6) and map fusion (Eq. 7). Pure numpy.

Fusion is synchronous: every UAV's new map is computed from the maps as they stood before the
round, so the result does not depend on the UAVs' order. Single hop by default (the paper: UAVs
exchange maps with those in range but do not relay); multi-hop relays along chains of neighbours.

Two forms of the same Eq. 7: `fuse_maps` on dense (N, rows, cols) bool maps (planner.serve.scheduler's),
and `PackedMaps.fuse` on bit-packed maps, incrementally (the offline stage loop, planner.core.decsmu).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PackedMaps", "comm_matrix", "fuse_maps", "unique_cells"]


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


_CHUNK_KEYS = 1 << 20  # candidate keys fused at once (8 MB)


def unique_cells(cells: np.ndarray) -> np.ndarray:
    """np.unique for int arrays by sorting (numpy 2's hash-based unique costs ~80 us a call here)."""
    cells = np.sort(cells)
    keep = np.ones(len(cells), dtype=bool)
    keep[1:] = cells[1:] != cells[:-1]
    return cells[keep]


class PackedMaps:
    """Every UAV's searched map at one bit a cell, fused along the communication graph incrementally.

    bits: (N, rows, ceil(cols / 8)) uint8, np.packbits' order (the first cell of a byte is its top
    bit); known: (N,) mission cells each UAV knows as searched. Only mission cells are ever set.
    A (UAV, cell) pair is one int64 key, uav * cells + row * cols + col.

    Fusion (Eq. 7) without whole maps: a UAV's map before a fusion round is A_i = M_i (its map after
    the last round) plus its new windows. If j shared with i in the last round, M_i already holds
    A_j as it was then, so what j can teach i now is within j's changes since then: what j gained
    in the last round and its new cells (its delta). Only a pair that did not share last time (a
    new link: an event, not every stage) compares j's whole packed map with i's (N / 8 bytes).
    Candidates are filtered against A_i, so the result is exactly fuse_maps on the dense maps.
    """

    def __init__(self, n_uavs: int, shape: tuple[int, int]) -> None:
        rows, cols = shape
        self.shape = (rows, cols)
        self.cells = rows * cols
        self.bits = np.zeros((n_uavs, rows, (cols + 7) // 8), dtype=np.uint8)
        self.known = np.zeros(n_uavs, dtype=np.int64)
        self._gained = np.zeros(0, dtype=np.int64)  # keys gained in the last round
        self._fresh = np.zeros(0, dtype=np.int64)  # keys marked since it
        self._shared = np.eye(n_uavs, dtype=bool)  # who shared with whom in the last round

    @classmethod
    def from_dense(cls, searched: np.ndarray) -> "PackedMaps":
        """From dense (N, rows, cols) bool maps (their True cells must be mission cells). No round
        has been fused yet, so the first compares whole maps."""
        maps = cls(len(searched), searched.shape[1:])
        maps.bits[:] = np.packbits(searched, axis=-1)
        maps.known[:] = searched.reshape(len(searched), -1).sum(axis=1)
        return maps

    def __len__(self) -> int:
        return len(self.bits)

    def _locate(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        uav, flat = np.divmod(np.asarray(keys, dtype=np.int64), self.cells)
        rows, cols = np.divmod(flat, self.shape[1])
        return uav, rows, cols >> 3, np.right_shift(np.uint8(128), (cols & 7).astype(np.uint8))

    def _known_keys(self, keys: np.ndarray) -> np.ndarray:
        uav, rows, byte, mask = self._locate(keys)
        return (self.bits[uav, rows, byte] & mask) != 0

    def get(self, i: int, flat: np.ndarray) -> np.ndarray:
        """Whether UAV i knows each cell (flat raster indices row * cols + col) as searched."""
        return self._known_keys(np.asarray(flat, dtype=np.int64) + i * self.cells)

    def _set(self, keys: np.ndarray) -> None:
        """Set the bits of `keys` (unique, not set yet)."""
        uav, rows, byte, mask = self._locate(keys)
        np.bitwise_or.at(self.bits, (uav, rows, byte), mask)
        self.known += np.bincount(uav, minlength=len(self))

    def mark(self, uavs: np.ndarray, cells: np.ndarray) -> int:
        """Eq. 5: mission cell cells[k] (flat) becomes searched in UAV uavs[k]'s map (pairs may repeat);
        the pairs not yet set join what each UAV tells its neighbours in the next round. Returns
        how many were new."""
        keys = unique_cells(np.asarray(uavs, dtype=np.int64) * self.cells + np.asarray(cells, dtype=np.int64))
        new = keys[~self._known_keys(keys)]
        self._set(new)
        self._fresh = unique_cells(np.concatenate([self._fresh, new]))
        return len(new)

    def box(self, i: int, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        """UAV i's map on rows row0..row1-1, cols col0..col1-1 as bool; False beyond the raster."""
        rows, cols = self.shape
        out = np.zeros((row1 - row0, col1 - col0), dtype=bool)
        r0, r1, c0, c1 = max(row0, 0), min(row1, rows), max(col0, 0), min(col1, cols)
        if r0 < r1 and c0 < c1:
            b0 = c0 >> 3
            part = np.unpackbits(self.bits[i, r0:r1, b0 : ((c1 - 1) >> 3) + 1], axis=1)
            out[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = part[:, c0 - 8 * b0 : c1 - 8 * b0].view(bool)
        return out

    def box_any(self, i: int, row0: int, row1: int, col0: int, col1: int) -> bool:
        """Whether UAV i's map has a cell set on rows row0..row1-1, cols col0..col1-1 (read as
        packed bytes, the partial ones at the box's sides masked)."""
        rows, cols = self.shape
        r0, r1, c0, c1 = max(row0, 0), min(row1, rows), max(col0, 0), min(col1, cols)
        if r0 >= r1 or c0 >= c1:
            return False
        b0, b1 = c0 >> 3, (c1 - 1) >> 3
        part = self.bits[i, r0:r1, b0 : b1 + 1]
        first, last = np.uint8(0xFF >> (c0 & 7)), np.uint8((0xFF << (7 - ((c1 - 1) & 7))) & 0xFF)
        if b0 == b1:
            return bool((part[:, 0] & (first & last)).any())
        return bool((part[:, 0] & first).any() or (part[:, -1] & last).any() or part[:, 1:-1].any())

    def dense(self, i: int) -> np.ndarray:
        """UAV i's whole map as (rows, cols) bool (for tests and plots, not the stage loop)."""
        return np.unpackbits(self.bits[i], axis=1, count=self.shape[1]).view(bool)

    def _difference(self, j: int, i: int) -> np.ndarray:
        """Keys for i of the cells j knows and i does not (packed bytes, then only the bytes that differ)."""
        diff = self.bits[j] & ~self.bits[i]
        rows, byte = np.nonzero(diff)
        bits = np.unpackbits(diff[rows, byte][:, None], axis=1).view(bool)
        which, offset = np.nonzero(bits)
        return i * self.cells + rows[which].astype(np.int64) * self.shape[1] + byte[which].astype(np.int64) * 8 + offset

    def fuse(self, linked: np.ndarray, multi_hop: bool = False) -> None:
        """Eq. 7 in place (synchronous: every new map from the maps before the round), like fuse_maps."""
        n = len(self)
        share = _reachability(linked) if multi_hop else linked | np.eye(n, dtype=bool)
        delta = unique_cells(np.concatenate([self._gained, self._fresh]))  # sorted: by UAV, then cell
        bounds = np.searchsorted(delta, np.arange(n + 1, dtype=np.int64) * self.cells)
        parts: list[np.ndarray] = []  # candidates for `gained`, each filtered and deduplicated
        pending: list[np.ndarray] = []
        held = 0
        for i, j in zip(*np.nonzero(share & ~self._shared)):  # new links: whole packed maps, once
            pending.append(self._difference(int(j), int(i)))
            held += len(pending[-1])
            if held > _CHUNK_KEYS:
                parts, pending, held = parts + [unique_cells(np.concatenate(pending))], [], 0
        if pending:
            parts.append(unique_cells(np.concatenate(pending)))
        if multi_hop:  # a component's members share one row: its deltas once, for every member
            groups: dict[bytes, list[int]] = {}
            for i, row in enumerate(share):
                groups.setdefault(row.tobytes(), []).append(i)
            for members in groups.values():
                sources = np.flatnonzero(share[members[0]])
                cells = unique_cells(
                    np.concatenate([delta[bounds[j] : bounds[j + 1]] - j * self.cells for j in sources])
                )
                keys = (np.asarray(members, dtype=np.int64)[:, None] * self.cells + cells).ravel()
                parts.append(keys[~self._known_keys(keys)])
        else:  # j's changes since the last round, for each i that shared with j then and now
            to, source = np.nonzero(share & self._shared & ~np.eye(n, dtype=bool))
            lengths = bounds[source + 1] - bounds[source]
            # In chunks of edges of at most ~_CHUNK_KEYS candidates (a crowd: every UAV hears many).
            ends = np.cumsum(lengths)
            cuts = np.searchsorted(ends, np.arange(_CHUNK_KEYS, int(ends[-1]) if len(ends) else 0, _CHUNK_KEYS))
            for edges in np.split(np.arange(len(to)), np.unique(cuts)):
                if not len(edges):
                    continue
                chunk = lengths[edges]
                firsts = np.repeat(bounds[source[edges]] - (np.cumsum(chunk) - chunk), chunk)
                picked = delta[np.arange(int(chunk.sum())) + firsts]
                picked = unique_cells(picked + np.repeat((to[edges] - source[edges]) * self.cells, chunk))
                parts.append(picked[~self._known_keys(picked)])
        candidates = unique_cells(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
        gained = candidates[~self._known_keys(candidates)]
        self._set(gained)
        self._gained, self._shared = gained, share
        self._fresh = np.zeros(0, dtype=np.int64)
