"""Physical plausibility of what a vehicle reports, signing or not: a fixed-wing vehicle cannot
jump kilometres between two positions, nor finish its mission faster than it flies.

Pure, no I/O, no clock: the vehicle tracker (planner/serve/tracking.py) hands each check the time it has.

- `PositionGate` (one per vehicle): a GLOBAL_POSITION_INT whose distance from the last accepted
  one implies a ground speed over ``factor * airspeed + margin_m_s`` (twice the airspeed plus
  20 m/s for wind and jitter, by default) over the simulated time between the two reports is
  refused. The simulated time is the vehicle's own ``time_boot_ms`` when it runs forward, else
  (a reboot, a clock gone back) the planner's wall time since the last accepted report x the
  speed-up. Reports that queued up on a loaded machine carry their own boot times, so a busy
  planner refuses nothing a vehicle really flew. The first position (and the first after
  `reset`, a vehicle lost and back) is taken as it is: where a vehicle starts is checked against
  the map (planner/serve/fleet.py). Limit: a forger that also forges ``time_boot_ms`` far ahead buys
  distance with it (once: the vehicle's own reports then run back, and are judged by wall time);
  signing (docs/security.md) is what stops forgery, the gate bounds what a forgery can do.
- `progress_refusal`: a MISSION_ITEM_REACHED / MISSION_CURRENT whose waypoint lies farther along
  the mission than the vehicle could have flown since the mission was planned (near its first
  waypoint, within `start_slack_m`) is refused. The time since the plan is the planner's wall
  time x the speed-up, or the vehicle's own clock (its positions' time_boot_ms) when that says
  more: a vehicle that lagged behind its clock on a loaded machine catches up after the plan. The budget counts from the plan, not from the
  last report, so a burst of forged reports gains nothing, and a planner that reads reports late
  only gives more.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["PositionGate", "distance_m", "mission_distance_m", "progress_refusal"]

SPEED_FACTOR = 2.0  # a vehicle never flies over the ground faster than twice its airspeed ...
SPEED_MARGIN_M_S = 20.0  # ... plus this (wind, GPS jitter)
JITTER_M = 10.0  # two reports of one instant may differ by this much
EARTH_RADIUS_M = 6_371_000.0


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine), metres."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def max_ground_speed_m_s(airspeed_m_s: float) -> float:
    return SPEED_FACTOR * airspeed_m_s + SPEED_MARGIN_M_S


@dataclass
class PositionGate:
    """One vehicle's positions (see the module docstring): `check` says why one is refused, or None."""

    _last: tuple[float, float, int, float | None] | None = None  # lat, lon, time_boot_ms, wall s: the last accepted

    def reset(self) -> None:
        self._last = None

    def check(
        self,
        lat: float,
        lon: float,
        time_boot_ms: int,
        wall_s: float | None,
        *,
        airspeed_m_s: float,
        speedup: float,
    ) -> str | None:
        """`wall_s` None: a report heard before planning started, applied late (its own clock only)."""
        if self._last is None:
            self._last = (lat, lon, time_boot_ms, wall_s)
            return None
        last_lat, last_lon, last_boot, last_wall = self._last
        boot_dt = (time_boot_ms - last_boot) / 1000.0
        if boot_dt >= 0:
            dt, clock = boot_dt, "its clock"
        elif wall_s is None or last_wall is None:  # rebooted before planning started: a new start
            self._last = (lat, lon, time_boot_ms, wall_s)
            return None
        else:
            dt, clock = max(0.0, wall_s - last_wall) * speedup, "wall time x speed-up"
        d = distance_m(last_lat, last_lon, lat, lon)
        speed = max_ground_speed_m_s(airspeed_m_s)
        if d > speed * dt + JITTER_M:
            return f"{d:.0f} m from its last position in {dt:.2f} s (simulated, {clock}): over the {speed:.0f} m/s it can fly"
        self._last = (lat, lon, time_boot_ms, wall_s if wall_s is not None else last_wall)
        return None


def mission_distance_m(cells: Sequence[tuple[int, int]], upto: int, cell_size_m: float) -> float:
    """Along the mission's waypoints (cells), from the first to waypoint `upto`, metres."""
    total = 0.0
    for (c0, r0), (c1, r1) in zip(cells[:upto], cells[1 : upto + 1]):
        total += math.hypot(c1 - c0, r1 - r0)
    return total * cell_size_m


def progress_refusal(along_m: float, elapsed_sim_s: float, *, airspeed_m_s: float, start_slack_m: float) -> str | None:
    """Why reaching a waypoint `along_m` along the mission, `elapsed_sim_s` after it was planned,
    is impossible (None: it is possible)."""
    limit_m = max_ground_speed_m_s(airspeed_m_s) * max(0.0, elapsed_sim_s) + start_slack_m
    if along_m > limit_m:
        return (
            f"waypoint {along_m:.0f} m along its mission {elapsed_sim_s:.1f} s (simulated) after the plan: "
            f"it can fly {limit_m:.0f} m"
        )
    return None
