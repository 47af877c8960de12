"""Eq. 4 kinematics of a non-hoverable vehicle, pure: no clock, no sockets.

State (x_m east, y_m north, theta_rad counter-clockwise from east, as the grid headings are).
One fixed step of dt seconds (Eq. 4, explicit Euler, position first with the old heading):
    x += dt V cos(theta);  y += dt V sin(theta);  theta += du,  |du| <= dt * max_turn_rate.
The speed V is constant and positive: the vehicle never stops and never flies backwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["State", "compass_deg_to_theta", "step", "theta_to_compass_deg", "wrap_pi"]


@dataclass(frozen=True)
class State:
    x_m: float
    y_m: float
    theta_rad: float


def wrap_pi(angle_rad: float) -> float:
    """An angle -> the same angle in [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def compass_deg_to_theta(compass_deg: float) -> float:
    """Compass degrees (0 = north, clockwise) -> Eq. 4 theta (0 = east, counter-clockwise)."""
    return wrap_pi(math.radians(90.0 - compass_deg))


def theta_to_compass_deg(theta_rad: float) -> float:
    return (90.0 - math.degrees(theta_rad)) % 360.0


def step(state: State, turn_rate_rad_s: float, dt_s: float, airspeed_m_s: float, max_turn_rate_rad_s: float) -> State:
    """One Eq. 4 step; the commanded turn rate is clipped to +-max_turn_rate_rad_s."""
    rate = max(-max_turn_rate_rad_s, min(max_turn_rate_rad_s, turn_rate_rad_s))
    return State(
        state.x_m + dt_s * airspeed_m_s * math.cos(state.theta_rad),
        state.y_m + dt_s * airspeed_m_s * math.sin(state.theta_rad),
        wrap_pi(state.theta_rad + dt_s * rate),
    )
