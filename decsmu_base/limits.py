"""Ranges that the planner, the vehicles and the protocol ends check alike: one range, one check.

A mission protocol step timeout (the time to wait for the next message of a transfer before a
retry) is a finite number of seconds in ITEM_TIMEOUT_RANGE_S; the spec's default is 1.5 s.
"""

from __future__ import annotations

import math

__all__ = ["ITEM_TIMEOUT_RANGE_S", "item_timeout_problem"]

ITEM_TIMEOUT_RANGE_S = (0.01, 60.0)


def item_timeout_problem(value: object) -> str | None:
    """What is wrong with `value` as a step timeout in seconds (a phrase), or None when it is fine."""
    low, high = ITEM_TIMEOUT_RANGE_S
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "is not a number of seconds"
    if not low <= value <= high:
        return f"must be in [{low:g}, {high:g}] s"
    return None
