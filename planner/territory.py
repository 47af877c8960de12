"""Territory coverage mode (prototype)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_cdt, uniform_filter

from planner.motion import HEADING_VECTORS

P = {
    "lam": 0.3,  # weight of a cell in a known neighbour's territory
    "enclose": 1.0,  # bonus per blocked neighbour share
    "turn": 0.02,  # cost of a turn, in weighted new cells per stage normaliser
    "look": 0.5,  # look-ahead weight
    "look_size": 7,
    "look_ahead": 3,
    "attract": 1.0,
}

_AHEAD: dict[int, tuple[object, np.ndarray]] = {}


@dataclass(frozen=True)
class TerritoryContext:
    gain_flat: np.ndarray  # float32 padded flat, trailing 0
    value_flat: np.ndarray  # float32 padded flat, look-ahead value
    distance_flat: np.ndarray  # float padded flat
    distance_max: float
    horizon: int

    def fitness(self, geom, base_flat: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        gains = np.take(self.gain_flat, base_flat + geom.window_flat, mode="clip")
        dcov = np.count_nonzero(gains, axis=1)
        gain = gains.sum(axis=1)
        ahead = _ahead_flat(geom, width, P["look_ahead"])
        value = np.take(self.value_flat, base_flat + ahead, mode="clip")
        d_end = np.take(self.distance_flat, base_flat + geom.end_flat, mode="clip") / self.distance_max
        norm = 5.0 * self.horizon
        fit = gain / norm - P["turn"] * geom.n_turns / self.horizon + P["look"] * value - P["attract"] * d_end
        return fit, dcov


def _ahead_flat(geom, width: int, k: int) -> np.ndarray:
    hit = _AHEAD.get(id(geom))
    if hit is not None and hit[0] is geom:
        return hit[1]
    v = HEADING_VECTORS[geom.end_heading] * k
    ahead = geom.end_flat + v[:, 1] * width + v[:, 0]
    if not geom.end_flat.flags.writeable:  # a cached table (paths.path_table): keep its offsets
        _AHEAD[id(geom)] = (geom, ahead)
    return ahead


def _window(arr: np.ndarray, r: int, c: int, radius: int, fill) -> np.ndarray:
    """arr[r-radius : r+radius+1, c-radius : c+radius+1], `fill` beyond arr's edges."""
    rows, cols = arr.shape
    r0, r1, c0, c1 = r - radius, r + radius + 1, c - radius, c + radius + 1
    part = arr[max(r0, 0) : min(r1, rows), max(c0, 0) : min(c1, cols)]
    if r0 < 0 or c0 < 0 or r1 > rows or c1 > cols:
        part = np.pad(
            part,
            ((max(-r0, 0), max(r1 - rows, 0)), (max(-c0, 0), max(c1 - cols, 0))),
            constant_values=fill,
        )
    return part


def _paste(flat_size: int, shape, patch: np.ndarray, r: int, c: int, radius: int) -> np.ndarray:
    """A zero float32 flat grid (+ trailing 0) with `patch` (centred on (r, c)) written in, clipped."""
    out = np.zeros(flat_size + 1, dtype=np.float32)
    grid = out[:-1].reshape(shape)
    rows, cols = shape
    r0, c0 = r - radius, c - radius
    a0, b0 = max(r0, 0), max(c0, 0)
    a1, b1 = min(r0 + patch.shape[0], rows), min(c0 + patch.shape[1], cols)
    grid[a0:a1, b0:b1] = patch[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
    return out


def territory_context(
    padded_unsearched: np.ndarray,
    pad: int,
    col: int,
    row: int,
    others: np.ndarray,
    horizon: int,
    view_radius: int,
) -> TerritoryContext:
    u = padded_unsearched
    shape = u.shape
    pr, pc = row + pad, col + pad
    look_half = P["look_size"] // 2
    r_gain = horizon + view_radius
    r_val = horizon + P["look_ahead"]
    radius = max(r_gain, r_val + look_half) + 1
    up = _window(u, pr, pc, radius, False)
    # ownership on the patch: own cell when no known UAV is closer (chessboard)
    span = np.arange(-radius, radius + 1)
    d0 = np.maximum(np.abs(span)[:, None], np.abs(span)[None, :])
    own = np.ones(up.shape, dtype=bool)
    starts = [(int(t[0][0]) - col, int(t[0][1]) - row) for t in others]
    for dc, dr in starts:
        own &= d0 <= np.maximum(np.abs(span - dr)[:, None], np.abs(span - dc)[None, :])
    uf = up.astype(np.float32)
    blocked = 9.0 - 9.0 * uniform_filter(uf, size=3, mode="constant", cval=0.0)
    w = uf * (1.0 + P["enclose"] * blocked / 8.0)
    w = np.where(own, w, np.float32(P["lam"]) * w)
    value = uniform_filter(w, size=P["look_size"], mode="constant")
    inner_g = slice(radius - r_gain, radius + r_gain + 1)
    inner_v = slice(radius - r_val, radius + r_val + 1)
    gain_flat = _paste(u.size, shape, w[inner_g, inner_g], pr, pc, r_gain)
    value_flat = _paste(u.size, shape, value[inner_v, inner_v], pr, pc, r_val)
    target = up & own
    if target.any():  # work in the patch: distances within it
        dist = distance_transform_cdt(~target, metric="chessboard").astype(np.float32)
        distance_flat = _paste(u.size, shape, dist, pr, pc, radius)
    else:  # nothing near: the whole map, own territory first
        target = u
        if len(starts):
            rr = np.arange(shape[0])[:, None] - pr
            cc = np.arange(shape[1])[None, :] - pc
            d_me = np.maximum(np.abs(rr), np.abs(cc))
            own_all = np.ones(shape, dtype=bool)
            for dc, dr in starts:
                own_all &= d_me <= np.maximum(np.abs(rr - dr), np.abs(cc - dc))
            if (u & own_all).any():
                target = u & own_all
        if target.any():
            distance_flat = np.append(distance_transform_cdt(~target, metric="chessboard").ravel(), 0).astype(np.float32)
        else:
            distance_flat = np.zeros(u.size + 1, dtype=np.float32)
    return TerritoryContext(gain_flat, value_flat, distance_flat, float(sum(shape)), horizon)
