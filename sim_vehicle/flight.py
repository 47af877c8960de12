"""What a simulated vehicle flies, pure: Eq. 4 state, the mission's targets, the orbit. No clock, no sockets.

`Flight` is the flying half of sim_vehicle.vehicle.SimVehicle (its module docstring, "Flight",
has the rules: waypoints reached inside the acceptance radius, NAV_LOITER_UNLIM orbits, the
loiter after the last item or without a mission). The vehicle feeds it the mission's targets and
its current item, steps it, and turns what a step returns into MAVLink; planner.served flies
the same Flight in-process, so a served run without sockets flies exactly what sim_vehicle flies.
Positions are the vehicle's local metres (x east, y north) about its home.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from mission_io.georef import Georef
from mission_io.missions import MAV_CMD_NAV_LOITER_UNLIM, MissionItem
from sim_vehicle.dynamics import State, step
from sim_vehicle.guidance import (
    distance_m,
    loiter_radius_m,
    orbit_clockwise_for,
    orbit_turn_rate_command,
    turn_rate_command,
)

__all__ = ["ORBIT_ARRIVAL_FRACTION", "ORBIT_ARRIVAL_MIN_M", "Flight", "Orbit", "Target", "mission_targets"]

# A loiter item is "reached" once the vehicle is this close to its circle (fraction of the radius, at least the floor).
ORBIT_ARRIVAL_FRACTION = 0.05
ORBIT_ARRIVAL_MIN_M = 5.0


@dataclass(frozen=True)
class Orbit:
    """A circle being flown: centre in the vehicle's local metres (x east, y north), z to hold (None: keep)."""

    x_m: float
    y_m: float
    radius_m: float
    clockwise: bool
    z_m: float | None
    seq: int | None  # the NAV_LOITER_UNLIM item's seq; None for the loiter after the mission / without one


@dataclass(frozen=True)
class Target:
    """A mission item where the vehicle flies it: local metres, z above home, its command and param3."""

    x_m: float
    y_m: float
    z_m: float
    command: int
    param3: float


def mission_targets(items: list[MissionItem], home: Georef) -> list[Target]:
    """A mission's items where the vehicle flies them: local metres about `home` (x east, y north)."""
    targets = []
    for item in items:
        east_m, south_m = home.latlon_to_xy_m(item.lat_deg, item.lon_deg)
        targets.append(Target(east_m, -south_m, item.z, item.command, item.param3))
    return targets


class Flight:
    """One vehicle's flight: `set_targets` on a new mission, `update_plan` when the mission or its
    current item may have changed, `step` once per dt_s. Airspeed, turn rate and acceptance radius
    are plain attributes (a PARAM_SET changes them; `refit_orbit` then keeps the orbit flyable)."""

    def __init__(
        self,
        state: State,
        altitude_m: float,
        *,
        airspeed_m_s: float,
        max_turn_rate_rad_s: float,
        acceptance_radius_m: float,
        climb_rate_m_s: float,
        dt_s: float,
    ) -> None:
        self.state = state
        self.altitude_m = altitude_m
        self.airspeed_m_s = airspeed_m_s
        self.max_turn_rate_rad_s = max_turn_rate_rad_s
        self.acceptance_radius_m = acceptance_radius_m
        self.climb_rate_m_s = climb_rate_m_s
        self.dt_s = dt_s
        self.turn_rate_rad_s = 0.0
        self.climb_m_s = 0.0
        self.targets: list[Target] = []
        self.orbit: Orbit | None = None
        self._plan: tuple[int, int] | None = None  # (mission version, current seq) the orbit belongs to
        self._loiter_reached = False

    def loiter_radius_m(self, requested_m: float) -> float:
        return loiter_radius_m(requested_m, self.airspeed_m_s, self.max_turn_rate_rad_s, self.acceptance_radius_m)

    def set_targets(self, targets: list[Target]) -> None:
        self.targets = targets

    def update_plan(self, version: int, seq: int) -> Orbit | None:
        """Work out what to fly for (mission version, current seq), once per change however it came
        (an upload, a clear, a set-current, an item reached). -> the orbit when an idle loiter begins
        (after the last item or without a mission: the vehicle says so), else None."""
        plan = (version, seq)
        if plan == self._plan:
            return None
        was_idle = self._plan is not None and self.orbit is not None and self.orbit.seq is None
        self._plan = plan
        self._loiter_reached = False
        if seq < len(self.targets):
            target = self.targets[seq]
            if target.command == MAV_CMD_NAV_LOITER_UNLIM:
                clockwise = not target.param3 < 0  # NaN and 0 read as the default: clockwise
                self.orbit = Orbit(
                    target.x_m, target.y_m, self.loiter_radius_m(target.param3), clockwise, target.z_m, seq
                )
            else:
                self.orbit = None
            return None
        if self.targets:
            last = self.targets[-1]
            cx, cy, cz = last.x_m, last.y_m, last.z_m
        elif was_idle:
            return None  # a clear while loitering: keep the circle being flown
        else:
            cx, cy, cz = self.state.x_m, self.state.y_m, None
        s = self.state
        self.orbit = Orbit(
            cx, cy, self.loiter_radius_m(0.0), orbit_clockwise_for(s.x_m, s.y_m, s.theta_rad, cx, cy), cz, None
        )
        return self.orbit

    def refit_orbit(self) -> None:
        """After a change of airspeed, turn rate or acceptance radius: the circle flown stays flyable."""
        if self.orbit is not None:
            requested = 0.0 if self.orbit.seq is None else self.targets[self.orbit.seq].param3
            self.orbit = replace(self.orbit, radius_m=self.loiter_radius_m(requested))

    def step(self, seq: int) -> tuple[int, bool] | None:
        """One Eq. 4 step of dt_s toward item seq (update_plan first). -> (seq, True) when it reaches
        waypoint seq (the caller makes seq + 1 current), (seq, False) when it first comes onto the
        circle of loiter item seq, else None."""
        s, orbit = self.state, self.orbit
        if orbit is not None:
            self.turn_rate_rad_s = orbit_turn_rate_command(
                s.x_m,
                s.y_m,
                s.theta_rad,
                orbit.x_m,
                orbit.y_m,
                orbit.radius_m,
                orbit.clockwise,
                self.airspeed_m_s,
                self.max_turn_rate_rad_s,
            )
            tz = orbit.z_m
        else:
            target = self.targets[seq]
            self.turn_rate_rad_s = turn_rate_command(
                s.x_m, s.y_m, s.theta_rad, target.x_m, target.y_m, self.max_turn_rate_rad_s
            )
            tz = target.z_m
        dt = self.dt_s
        climb = 0.0 if tz is None else max(-self.climb_rate_m_s, min(self.climb_rate_m_s, (tz - self.altitude_m) / dt))
        self.state = step(s, self.turn_rate_rad_s, dt, self.airspeed_m_s, self.max_turn_rate_rad_s)
        self.climb_m_s = climb
        self.altitude_m += climb * dt
        if orbit is None:
            if distance_m(self.state.x_m, self.state.y_m, target.x_m, target.y_m) <= self.acceptance_radius_m:
                return seq, True
        elif orbit.seq is not None and not self._loiter_reached:
            off_m = abs(distance_m(self.state.x_m, self.state.y_m, orbit.x_m, orbit.y_m) - orbit.radius_m)
            if off_m <= max(ORBIT_ARRIVAL_FRACTION * orbit.radius_m, ORBIT_ARRIVAL_MIN_M):
                self._loiter_reached = True  # once: a NAV_LOITER_UNLIM never completes, it stays current
                return seq, False
        return None
