"""The vehicle's state, which every part of it reads: its configuration, simulated clock, flight,
mission store, geofence, arming and mode, and the counters a summary reports. `Reply` is what a part
hands back to be sent.

Clocks: simulated time = speedup * wall time since start, advanced in fixed steps of 1 / sim_rate_hz
simulated seconds (`steps`); time_boot_ms is simulated milliseconds. Wall time comes in from
outside (a `now_s` argument) and never from a clock read here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from mission_io.missions import MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, home_item
from mission_io.server import MissionServer
from sim_vehicle.config import COMPONENT_ID, PREARM_S, VehicleConfig
from sim_vehicle.dynamics import State, compass_deg_to_theta
from sim_vehicle.fence import Geofence
from sim_vehicle.flight import Flight

__all__ = ["Address", "Reply", "VehicleState", "answers"]

Address = tuple[str, int]
# The mission item commands flown: NAV_WAYPOINT and NAV_LOITER_UNLIM, and with the autopilot life
# NAV_LAND and NAV_TAKEOFF too.
_LIFE_COMMANDS = (
    mavlink2.MAV_CMD_NAV_WAYPOINT,
    mavlink2.MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
)


class Reply(NamedTuple):
    """One message to send: to one address, or with `to` None to every peer (and --out)."""

    msg: mavlink2.MAVLink_message
    to: Address | None = None


def answers(msgs: list[mavlink2.MAVLink_message], to: Address | None) -> list[Reply]:
    """Answers go to their asker only (an ACK for one ground station must not reach another that
    uses the same sysid); MISSION_CURRENT, the vehicle's state, goes to every peer."""
    return [Reply(msg, None if msg.get_type() == "MISSION_CURRENT" else to) for msg in msgs]


@dataclass(eq=False)
class VehicleState:
    config: VehicleConfig
    home: Georef
    server: MissionServer
    flight: Flight
    fence: Geofence
    dt_s: float
    life: bool  # arming, modes, takeoff, landing (sim_vehicle.commands)
    armed: bool
    mode: str
    life_changed: bool = False  # a mode or arming change: one HEARTBEAT at once
    steps: int = 0  # simulation steps flown
    bad_frames: int = 0  # frames that failed their CRC, or that we decoded but could not use
    denied_writes: int = 0  # writes refused because the sender may not write

    @classmethod
    def new(cls, config: VehicleConfig) -> VehicleState:
        c = config
        life = c.autopilot_life
        ardupilot = c.conventions == "ardupilot"
        server = MissionServer(
            c.sysid,
            COMPONENT_ID,
            item_timeout_s=c.mission_item_timeout_s,
            retries=c.mission_retries,
            max_items=c.max_mission_items,
            fence=True,
            commands=_LIFE_COMMANDS if life else (mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_LOITER_UNLIM),
            home_item=(lambda: home_item(c.lat_deg, c.lon_deg, 0.0)) if ardupilot else None,
            keep_current=ardupilot,
        )
        home = Georef(c.lat_deg, c.lon_deg, 1.0, c.altitude_m)
        dt_s = 1.0 / c.sim_rate_hz
        ground = c.start == "ground"
        flight = Flight(
            State(0.0, 0.0, compass_deg_to_theta(c.heading_deg)),
            0.0 if ground else c.altitude_m,
            airspeed_m_s=c.airspeed_m_s,
            max_turn_rate_rad_s=math.radians(c.max_turn_rate_deg_s),
            acceptance_radius_m=c.effective_acceptance_radius_m,
            climb_rate_m_s=c.climb_rate_m_s,
            dt_s=dt_s,
            phase="ground" if ground else "air",
        )
        return cls(
            config=c,
            home=home,
            server=server,
            flight=flight,
            fence=Geofence(server, home),
            dt_s=dt_s,
            life=life,
            armed=not ground,
            mode="MANUAL" if ground else "AUTO",
        )

    @property
    def sim_time_s(self) -> float:
        return self.steps * self.dt_s

    def time_boot_ms(self) -> int:
        return round(self.sim_time_s * 1000.0) & 0xFFFFFFFF

    @property
    def ready(self) -> bool:
        """Ready to arm (GPS fix, home known): at once in the air, PREARM_S after a ground start."""
        return self.config.start == "air" or self.sim_time_s >= PREARM_S

    def latlon(self) -> tuple[float, float]:
        return self.home.xy_m_to_latlon(self.flight.state.x_m, -self.flight.state.y_m)
