"""What a simulated vehicle flies, pure: Eq. 4 state, the mission's targets, the orbit. No clock, no sockets.

`Flight` is the flying half of the vehicle (sim_vehicle.core: its module docstring, "Flight",
has the rules: waypoints reached inside the acceptance radius, NAV_LOITER_UNLIM orbits, the
loiter after the last item or without a mission). The vehicle feeds it the mission's targets and
its current item, steps it, and turns what a step returns into MAVLink; planner.serve.served flies
the same Flight in-process, so a served run without sockets flies exactly what sim_vehicle flies.
Positions are the vehicle's local metres (x east, y north) about its home.

Ground, takeoff and landing (sim_vehicle --start ground; a Flight starts in the air, phase
"air", unless made with ``phase="ground"``, and then flies exactly as before). Deliberately simple
and deterministic, no aerodynamics:
- "ground": standing still (speed 0, altitude 0).
- Takeoff (`step_takeoff(z_m, climb_angle_deg)`): a ground roll ("roll") along the present heading,
  accelerating uniformly from 0 to the airspeed V over GROUND_ROLL_M (100 m: a = V^2 / 200 m,
  8 s and 100 m at 25 m/s), then a straight climb ("climb") on that heading at V along a flight
  path at climb_angle_deg (0 -> DEFAULT_CLIMB_ANGLE_DEG, 15 deg: V sin 15 = 6.5 m/s up and
  V cos 15 = 24.1 m/s over the ground at 25 m/s; 120 m in 18.5 s and 448 m) until z_m, where it
  levels off ("air") and the takeoff is complete. A takeoff begun in the air is the climb alone
  (complete at once when already at or above z_m).
- Landing (`step_land(target, glide_slope_deg)`, then `step_rollout()`): toward the landing point at V ("land"), the
  altitude brought down to the glide path, tan(glide slope) x the distance to go (GLIDE_SLOPE_DEG
  4 deg: 7 m per 100 m), descending at most climb_rate_m_s and never climbing; inside the acceptance
  radius it holds its heading ("flare") and sinks to touch down abreast the point (at least the
  glide path's rate, at most climb_rate_m_s); on the ground ("rollout") it decelerates uniformly
  to a stop over ROLLOUT_M (100 m), then stands ("ground").
- `hold_orbit(x, y)`: orbit a point at the default loiter radius and the present altitude (RTL,
  LOITER), until `update_plan` flies the mission again; `step_straight()` flies straight and level.
`speed_m_s` is the speed over the ground (V in the air; 0..V on the runway, V cos(climb angle)
while climbing out).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from decsmu_base.georef import Georef
from mission_io.missions import MAV_CMD_NAV_LOITER_UNLIM, MissionItem
from sim_vehicle.dynamics import State, step
from sim_vehicle.guidance import (
    distance_m,
    loiter_radius_m,
    orbit_clockwise_for,
    orbit_turn_rate_command,
    turn_rate_command,
)

__all__ = [
    "DEFAULT_CLIMB_ANGLE_DEG",
    "GLIDE_SLOPE_DEG",
    "GROUND_ROLL_M",
    "ORBIT_ARRIVAL_FRACTION",
    "ORBIT_ARRIVAL_MIN_M",
    "ROLLOUT_M",
    "Flight",
    "Orbit",
    "Target",
    "mission_targets",
]

# A loiter item is "reached" once the vehicle is this close to its circle (fraction of the radius, at least the floor).
ORBIT_ARRIVAL_FRACTION = 0.05
ORBIT_ARRIVAL_MIN_M = 5.0
# Takeoff and landing (the module docstring).
GROUND_ROLL_M = 100.0
DEFAULT_CLIMB_ANGLE_DEG = 15.0
GLIDE_SLOPE_DEG = 4.0
ROLLOUT_M = 100.0
ON_GROUND = ("ground", "roll", "rollout")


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
    """A mission item where the vehicle flies it: local metres, z above home, its command, param3 and param1."""

    x_m: float
    y_m: float
    z_m: float
    command: int
    param3: float
    param1: float = 0.0


def mission_targets(items: list[MissionItem], home: Georef) -> list[Target]:
    """A mission's items where the vehicle flies them: local metres about `home` (x east, y north)."""
    targets = []
    for item in items:
        east_m, south_m = home.latlon_to_xy_m(item.lat_deg, item.lon_deg)
        targets.append(Target(east_m, -south_m, item.z, item.command, item.param3, item.param1))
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
        phase: str = "air",
    ) -> None:
        self.state = state
        self.phase = phase  # "air", or ground / takeoff / landing: the module docstring
        self._ground_speed_m_s = 0.0  # while not "air"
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

    @property
    def speed_m_s(self) -> float:
        """Speed over the ground: the airspeed in the air."""
        return self.airspeed_m_s if self.phase == "air" else self._ground_speed_m_s

    @property
    def on_ground(self) -> bool:
        return self.phase in ON_GROUND

    def _move(self, speed_m_s: float, turn_rate_rad_s: float = 0.0, climb_m_s: float = 0.0) -> None:
        self.turn_rate_rad_s, self.climb_m_s, self._ground_speed_m_s = turn_rate_rad_s, climb_m_s, speed_m_s
        self.state = step(self.state, turn_rate_rad_s, self.dt_s, speed_m_s, self.max_turn_rate_rad_s)
        self.altitude_m = max(0.0, self.altitude_m + climb_m_s * self.dt_s)

    def step_still(self) -> None:
        """On the ground, standing (or stopped at once: a takeoff abandoned on the runway)."""
        self.phase = "ground"
        self.turn_rate_rad_s = self.climb_m_s = self._ground_speed_m_s = 0.0

    def step_straight(self) -> None:
        """Straight and level at the airspeed (MANUAL with nobody on the sticks)."""
        self.phase = "air"
        self._move(self.airspeed_m_s)

    def step_takeoff(self, z_m: float, climb_angle_deg: float = 0.0) -> bool:
        """One step of a takeoff to z_m (m above home) -> True when it is complete (now level at z_m)."""
        v = self.airspeed_m_s
        if self.phase == "ground":
            self.phase, self._ground_speed_m_s = "roll", 0.0
        elif self.phase == "air":
            if self.altitude_m >= z_m:
                return True
            self.phase = "climb"
        if self.phase == "roll":
            accel = v * v / (2.0 * GROUND_ROLL_M)
            speed = min(v, self._ground_speed_m_s + accel * self.dt_s)
            self._move(speed)
            if speed >= v:
                self.phase = "climb"
            return False
        angle = math.radians(climb_angle_deg if 0.0 < climb_angle_deg < 90.0 else DEFAULT_CLIMB_ANGLE_DEG)
        climb = min(v * math.sin(angle), (z_m - self.altitude_m) / self.dt_s)
        self._move(v * math.cos(angle), 0.0, climb)
        if self.altitude_m >= z_m - 1e-9:
            self.altitude_m, self.phase, self.climb_m_s = z_m, "air", 0.0
            return True
        return False

    def step_rollout(self) -> bool:
        """One step of the rollout after a touchdown -> True on the step it stops (then phase "ground")."""
        v = self.airspeed_m_s
        speed = max(0.0, self._ground_speed_m_s - v * v / (2.0 * ROLLOUT_M) * self.dt_s)
        self._move(speed)
        if speed <= 0.0:
            self.step_still()
            return True
        return False

    def step_land(self, target: Target, glide_slope_deg: float = GLIDE_SLOPE_DEG) -> bool:
        """One step of a landing at the target -> True on the step it touches down (then phase
        "rollout": `step_rollout` until it stops)."""
        v, s, dt = self.airspeed_m_s, self.state, self.dt_s
        slope = math.tan(math.radians(glide_slope_deg))
        if self.phase != "flare":
            self.phase = "land"
        d = distance_m(s.x_m, s.y_m, target.x_m, target.y_m)
        if self.phase == "land" and d <= self.acceptance_radius_m:
            self.phase = "flare"
        if self.phase == "land":
            turn = turn_rate_command(s.x_m, s.y_m, s.theta_rad, target.x_m, target.y_m, self.max_turn_rate_rad_s)
            goal = min(self.altitude_m, slope * d)
            sink = min(self.climb_rate_m_s, (self.altitude_m - goal) / dt)
        else:
            turn = 0.0
            ahead_m = (target.x_m - s.x_m) * math.cos(s.theta_rad) + (target.y_m - s.y_m) * math.sin(s.theta_rad)
            sink = self.altitude_m * v / ahead_m if ahead_m > 1.0 else self.climb_rate_m_s
            sink = min(self.climb_rate_m_s, max(v * slope, sink))
        self._move(v, turn, -sink)
        if self.altitude_m <= 0.0:
            self.altitude_m, self.phase, self.climb_m_s = 0.0, "rollout", 0.0
            return True
        return False

    def hold_orbit(self, x_m: float, y_m: float) -> Orbit:
        """Orbit (x, y) at the default loiter radius and the present altitude, turning the shorter
        way, until `update_plan` is given a plan again (RTL: home; LOITER: where it is)."""
        s = self.state
        self.phase = "air"
        clockwise = orbit_clockwise_for(s.x_m, s.y_m, s.theta_rad, x_m, y_m)
        self.orbit = Orbit(x_m, y_m, self.loiter_radius_m(0.0), clockwise, None, None)
        self._plan = None  # the mission's plan is worked out afresh when it is flown again
        return self.orbit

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
        self.phase = "air"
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
