"""A bad radio, simulated: what happens to each datagram of one direction of a link.

One implementation for everything in mission_io that impairs traffic: `mission_io.proxy`
(drop, duplicate, reorder, delay, per direction) and a `mission_io.link.Link` made with
``loss_rate`` (drop only). For each datagram an `Impairment` says, in this order:

- ``drop``: probability that it is lost;
- ``duplicate``: probability that it is sent twice (the copy right after the original);
- ``reorder``: probability that it is held back and released right after the next datagram that
  gets through in the same direction (it is released after ``reorder_hold_ms`` anyway, so a
  held final ACK is late, never lost);
- ``delay_ms`` + uniform ``[0, jitter_ms]``: how long it waits before it is sent. Jitter larger
  than the spacing of the datagrams reorders them too, as on a real network.

Deterministic: a `LossSimulator` draws from its own `random.Random(seed)` the same number of
draws for every datagram (four; one for a drop-only simulator, `LossSimulator.drop_only`), so
one datagram's fate never shifts the next one's, and the same seed and the same datagrams give
the same drops, copies and holds, whatever the timing.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields

from mission_io.errors import MissionIoError

__all__ = [
    "DEFAULT_REORDER_HOLD_MS",
    "DirectionStats",
    "Impairment",
    "LossSimulator",
    "ProxyError",
    "Send",
    "bounds_text",
    "within_bounds",
]

DEFAULT_REORDER_HOLD_MS = 200.0
MAX_DELAY_MS = 60_000.0
_DRAWS_PER_DATAGRAM = 4  # lost, copied, hold, jitter

Send = tuple[float, bytes]  # (when to send, seconds on the caller's clock; the datagram)


class ProxyError(MissionIoError, ValueError):
    """A bad impairment or proxy setting (probability, delay, address) or an address that cannot be bound."""


PROBABILITIES = ("drop", "duplicate", "reorder")
_BOUNDS = {
    **{name: (0.0, 1.0) for name in PROBABILITIES},
    **{name: (0.0, MAX_DELAY_MS) for name in ("delay_ms", "jitter_ms", "reorder_hold_ms")},
}


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def within_bounds(name: str, value: object) -> bool:
    """Whether `value` may be the `Impairment` field `name`: the one check of each field."""
    low, high = _BOUNDS[name]
    return _is_number(value) and low <= value <= high  # type: ignore[operator]


def bounds_text(name: str) -> str:
    """The bounds of the `Impairment` field `name`, e.g. '[0, 1]' or '[0, 60000] ms'."""
    low, high = _BOUNDS[name]
    return f"[{low:g}, {high:g}]" + ("" if name in PROBABILITIES else " ms")


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link does to each datagram (see the module docstring)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_hold_ms: float = DEFAULT_REORDER_HOLD_MS

    def __post_init__(self) -> None:
        for name in _BOUNDS:
            value = getattr(self, name)
            if within_bounds(name, value):
                continue
            if name in PROBABILITIES:
                raise ProxyError(f"{name} probability {value!r} is not a number in {bounds_text(name)}")
            raise ProxyError(f"{name} {value!r} is not a number of milliseconds in {bounds_text(name)[:-3]}")

    @property
    def is_clean(self) -> bool:
        return not (self.drop or self.duplicate or self.reorder or self.delay_ms or self.jitter_ms)

    @property
    def drops_only(self) -> bool:
        return not (self.duplicate or self.reorder or self.delay_ms or self.jitter_ms)


@dataclass
class DirectionStats:
    """Counters of one direction. ``received``: datagrams that came in; ``forwarded``: datagrams
    sent on (copies included); ``dropped``, ``duplicated`` (extra copies), ``reordered`` (held
    back and released after a later datagram), ``delayed`` (copies sent with delay_ms + jitter > 0,
    and held datagrams that nothing overtook within reorder_hold_ms); ``unroutable``: vehicle datagrams that came before any ground station."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    unroutable: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class LossSimulator:
    """One direction's random draws, its held-back datagram and its counters (`stats`).

    `decide(data, now_s)` takes one datagram and returns what to send when (nothing: it was
    dropped or is held back); `expire(now_s)` releases a held datagram nothing overtook in time.
    """

    def __init__(
        self, impairment: Impairment, seed: int | str, stats: DirectionStats | None = None, *, draws: int = 4
    ) -> None:
        if draws not in (1, _DRAWS_PER_DATAGRAM) or (draws == 1 and not impairment.drops_only):
            raise ProxyError(f"{draws} draws per datagram: only a drop-only impairment draws fewer than 4")
        self.impairment = impairment
        self.rng = random.Random(seed)
        self.stats = DirectionStats() if stats is None else stats
        self.held: tuple[bytes, int, float] | None = None  # (data, copies, release-anyway time)
        self._draws = draws

    @classmethod
    def drop_only(cls, drop: float, seed: int | str) -> LossSimulator:
        """A simulator that only drops, with one draw per datagram (what a lossy `Link` uses)."""
        return cls(Impairment(drop=drop), seed, draws=1)

    @property
    def due_s(self) -> float | None:
        """When a held datagram is released anyway (None: nothing is held)."""
        return None if self.held is None else self.held[2]

    def decide(self, data: bytes, now_s: float) -> list[Send]:
        """One datagram in -> the (send time, data) to schedule, a released held one included."""
        imp = self.impairment
        # Always the same number of draws, so one datagram's fate never shifts the next one's.
        if self._draws == 1:
            lost, copied, hold, jitter = self.rng.random(), 1.0, 1.0, 0.0
        else:
            lost, copied, hold, jitter = (self.rng.random() for _ in range(_DRAWS_PER_DATAGRAM))
        self.stats.received += 1
        if lost < imp.drop:
            self.stats.dropped += 1
            return []
        copies = 2 if copied < imp.duplicate else 1
        self.stats.duplicated += copies - 1
        delay_s = (imp.delay_ms + jitter * imp.jitter_ms) / 1000.0
        if delay_s > 0:
            self.stats.delayed += copies
        out = [(now_s + delay_s, data)] * copies
        if self.held is not None:
            held_data, held_copies, _ = self.held
            self.held = None
            self.stats.reordered += 1
            out += [(now_s + delay_s, held_data)] * held_copies  # right behind the one that overtook it
        elif hold < imp.reorder:
            self.held = (data, copies, now_s + imp.reorder_hold_ms / 1000.0)
            return []
        return out

    def passes(self, data: bytes) -> bool:
        """Drop-only use: True if `data` gets through (it is then sent at once)."""
        return bool(self.decide(data, 0.0))

    def expire(self, now_s: float) -> list[Send]:
        """Release a held datagram that no later one came to overtake in time (counted as delayed)."""
        if self.held is None or now_s < self.held[2]:
            return []
        data, copies, _ = self.held
        self.held = None
        self.stats.delayed += copies
        return [(now_s, data)] * copies
