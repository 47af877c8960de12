"""Waypoint following for a vehicle that cannot stop: turn toward the active waypoint.

The commanded turn rate is proportional to the heading error to the waypoint's bearing and
saturates at the vehicle's maximum turn rate (the dynamics clip it too). A waypoint counts as
reached inside its acceptance radius. A vehicle turning at its limit flies a circle of radius
R = V / omega_max, and a waypoint inside that circle can be orbited for ever by pure pursuit at
up to R from it; the default acceptance radius, 1.5 R, therefore always captures the waypoint.
For grid missions (adjacent cells, 800 m apart on Oahu, 45 deg turns) it is a pass-through
radius: the vehicle turns onto the next leg as it crosses the circle.
"""

from __future__ import annotations

import math

from sim_vehicle.dynamics import wrap_pi

__all__ = [
    "ACCEPTANCE_TURN_RADII",
    "GUIDANCE_GAIN_PER_S",
    "default_acceptance_radius_m",
    "turn_rate_command",
    "distance_m",
]

GUIDANCE_GAIN_PER_S = 2.0
ACCEPTANCE_TURN_RADII = 1.5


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
