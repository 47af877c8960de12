"""Territory coverage mode (prototype)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import correlate, distance_transform_cdt, uniform_filter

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


@dataclass(frozen=True)
class TerritoryContext:
    gain_flat: np.ndarray  # float32 padded flat, trailing 0
    value_flat: np.ndarray  # float32 padded flat, look-ahead value
    distance_flat: np.ndarray  # float padded flat
    distance_max: float
    in_reach: bool
    horizon: int

    def fitness(self, geom, base_flat: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        gains = np.take(self.gain_flat, base_flat + geom.window_flat, mode="clip")
        dcov = np.count_nonzero(gains, axis=1)
        gain = gains.sum(axis=1)
        ahead = _ahead_flat(geom, width, P["look_ahead"])
        value = np.take(self.value_flat, base_flat + ahead, mode="clip")
        d_end = self.distance_flat[base_flat + geom.end_flat] / self.distance_max
        norm = 5.0 * self.horizon
        fit = gain / norm - P["turn"] * geom.n_turns / self.horizon + P["look"] * value - P["attract"] * d_end
        return fit, dcov


def _ahead_flat(geom, width: int, k: int) -> np.ndarray:
    v = HEADING_VECTORS[geom.end_heading] * k
    return geom.end_flat + v[:, 1] * width + v[:, 0]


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
    uf = u.astype(np.float32)
    blocked = correlate(1.0 - uf, np.ones((3, 3), np.float32), mode="constant", cval=1.0)
    w = uf * (1.0 + P["enclose"] * blocked / 8.0)
    rows, cols = u.shape
    own = np.ones_like(u)
    if len(others):
        rr = np.arange(rows)[:, None] - pad
        cc = np.arange(cols)[None, :] - pad
        d0 = np.maximum(np.abs(rr - row), np.abs(cc - col))
        dmin = None
        for track in others:
            c, r = track[0]
            d = np.maximum(np.abs(rr - r), np.abs(cc - c))
            dmin = d if dmin is None else np.minimum(dmin, d)
        own = d0 <= dmin
        w = np.where(own, w, P["lam"] * w)
    target = u & own
    if not target.any():
        target = u
    if target.any():
        dist = distance_transform_cdt(~target, metric="chessboard").astype(np.float32)
    else:
        dist = np.zeros(u.shape, np.float32)
    value = uniform_filter(w, size=P["look_size"], mode="constant")
    in_reach = bool(dist[row + pad, col + pad] <= horizon + view_radius)
    return TerritoryContext(
        gain_flat=np.append(w.ravel(), np.float32(0)),
        value_flat=np.append(value.ravel(), np.float32(0)),
        distance_flat=dist.ravel(),
        distance_max=float(sum(u.shape)),
        in_reach=in_reach,
        horizon=horizon,
    )
