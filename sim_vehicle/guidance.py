"""Waypoint following for a vehicle that cannot stop: turn toward the active waypoint.

The commanded turn rate is proportional to the heading error to the waypoint's bearing and
saturates at the vehicle's maximum turn rate (the dynamics clip it too). A waypoint counts as
reached inside its acceptance radius. A vehicle turning at its limit flies a circle of radius
R = V / omega_max, and a waypoint inside that circle can be orbited for ever by pure pursuit at
up to R from it; the default acceptance radius, 1.5 R, therefore always captures the waypoint.
For grid missions (adjacent cells, 800 m apart on Oahu, 45 deg turns) it is a pass-through
radius: the vehicle turns onto the next leg as it crosses the circle.

Orbits (NAV_LOITER_UNLIM, and the loiter after the last item): a vector field (Nelson et al.,
"Vector field path following for miniature air vehicles", 2007) around the centre c. At distance
d from c, with gamma the bearing from c to the vehicle, the desired course is
    chi_d = gamma + lambda * (pi/2 + atan((d - r) / L)),   lambda = +1 counter-clockwise, -1 clockwise,
so far away the vehicle heads for the centre, on the circle it flies the tangent, inside it heads
out. L, the field's transition length, is one minimum turn radius. The turn rate command is the
field's own rate of change along the flight (feed-forward: lambda V / r on the circle) plus
GUIDANCE_GAIN_PER_S times the course error, clipped to the turn-rate limit as Eq. 4 clips it.
A circle is flyable when r >= R = V / omega_max (it needs V / r <= omega_max); `loiter_radius_m`
replaces a requested radius below R (or 0) by the default: 1.5 R or the acceptance radius,
whichever is larger, so a vehicle that has just reached a waypoint is already on its orbit.
"""

from __future__ import annotations

import math

from sim_vehicle.dynamics import wrap_pi

__all__ = [
    "ACCEPTANCE_TURN_RADII",
    "GUIDANCE_GAIN_PER_S",
    "LOITER_TURN_RADII",
    "default_acceptance_radius_m",
    "distance_m",
    "loiter_radius_m",
    "min_turn_radius_m",
    "orbit_clockwise_for",
    "orbit_turn_rate_command",
    "turn_rate_command",
]

GUIDANCE_GAIN_PER_S = 2.0
ACCEPTANCE_TURN_RADII = 1.5
LOITER_TURN_RADII = 1.5


def default_acceptance_radius_m(airspeed_m_s: float, max_turn_rate_deg_s: float) -> float:
    return ACCEPTANCE_TURN_RADII * airspeed_m_s / math.radians(max_turn_rate_deg_s)


def distance_m(x_m: float, y_m: float, target_x_m: float, target_y_m: float) -> float:
    return math.hypot(target_x_m - x_m, target_y_m - y_m)


def turn_rate_command(
    x_m: float, y_m: float, theta_rad: float, target_x_m: float, target_y_m: float, max_turn_rate_rad_s: float
) -> float:
    """Turn rate (rad/s, positive = left) that steers toward the target, within the limit."""
    error = wrap_pi(math.atan2(target_y_m - y_m, target_x_m - x_m) - theta_rad)
    return max(-max_turn_rate_rad_s, min(max_turn_rate_rad_s, GUIDANCE_GAIN_PER_S * error))


def min_turn_radius_m(airspeed_m_s: float, max_turn_rate_rad_s: float) -> float:
    """R = V / omega_max: the tightest circle Eq. 4 can fly."""
    return airspeed_m_s / max_turn_rate_rad_s


def loiter_radius_m(
    requested_m: float, airspeed_m_s: float, max_turn_rate_rad_s: float, acceptance_radius_m: float
) -> float:
    """The orbit radius flown for a requested |radius| (NAV_LOITER_UNLIM param3; 0 = default).

    Kept when the vehicle can fly it (>= V / omega_max); otherwise, and for 0 or a non-finite
    value, the default max(LOITER_TURN_RADII * V / omega_max, acceptance radius)."""
    r_min = min_turn_radius_m(airspeed_m_s, max_turn_rate_rad_s)
    requested = abs(requested_m) if math.isfinite(requested_m) else 0.0
    if requested >= r_min:
        return requested
    return max(LOITER_TURN_RADII * r_min, acceptance_radius_m)


def orbit_clockwise_for(x_m: float, y_m: float, theta_rad: float, centre_x_m: float, centre_y_m: float) -> bool:
    """The orbit direction that needs the smaller turn from the present heading: clockwise when the
    centre lies to the right of the heading (ahead or behind), and at the centre itself."""
    dx, dy = centre_x_m - x_m, centre_y_m - y_m
    cross = math.cos(theta_rad) * dy - math.sin(theta_rad) * dx  # > 0: centre on the left
    return cross <= 0.0


def orbit_turn_rate_command(
    x_m: float,
    y_m: float,
    theta_rad: float,
    centre_x_m: float,
    centre_y_m: float,
    radius_m: float,
    clockwise: bool,
    airspeed_m_s: float,
    max_turn_rate_rad_s: float,
) -> float:
    """Turn rate (rad/s, positive = left) that brings the vehicle onto, and keeps it on, the circle of
    `radius_m` about the centre, flown clockwise or counter-clockwise seen from above."""
    dx, dy = x_m - centre_x_m, y_m - centre_y_m
    d = math.hypot(dx, dy)
    # At the centre any bearing will do: take the heading, so the vehicle starts by flying out.
    gamma = math.atan2(dy, dx) if d > 1e-6 else theta_rad
    lam = -1.0 if clockwise else 1.0
    length = min_turn_radius_m(airspeed_m_s, max_turn_rate_rad_s)
    e = (d - radius_m) / length
    chi = gamma + lam * (math.pi / 2 + math.atan(e))
    v = airspeed_m_s
    # d(chi)/dt along the flight: gamma' = V sin(theta - gamma) / d, d' = V cos(theta - gamma).
    gamma_rate = v * math.sin(theta_rad - gamma) / d if d > 1e-6 else 0.0
    field_rate = lam * v * math.cos(theta_rad - gamma) / (length * (1.0 + e * e))
    command = gamma_rate + field_rate + GUIDANCE_GAIN_PER_S * wrap_pi(chi - theta_rad)
    return max(-max_turn_rate_rad_s, min(max_turn_rate_rad_s, command))
