"""What kind of autopilot a vehicle is, and the mission it must hold: the conventions serve follows.

- ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA): mission item 0 is its home (it keeps its own there, the
  first item it flies is seq 1); a new mission keeps its current index, so a ground station that
  renumbers the mission sets the current item after each upload; ArduPlane's mode numbers (AUTO 10,
  RTL 11); airframe parameters AIRSPEED_CRUISE, ROLL_LIMIT_DEG, WP_RADIUS.
- PX4 (MAV_AUTOPILOT_PX4): custom_mode main mode in bits 16-23, sub mode in 24-31 (AUTO 4:
  MISSION 4, RTL 5); FW_AIRSPD_TRIM, FW_R_LIM, NAV_ACC_RAD.
- generic (sim_vehicle, MAVSDK vehicles): MAV_CMD_MISSION_START for the mission mode (shown by
  MAV_MODE_FLAG_AUTO_ENABLED), MAV_CMD_NAV_RETURN_TO_LAUNCH; sim_vehicle's parameters
  AIRSPEED_M_S, TURN_RATE_DEG_S, ACCEPT_RADIUS_M.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from mission_io.link import mavlink2
from mission_io.missions import MissionItem

__all__ = ["TAKEOFF_PITCH_DEG", "Autopilot", "takeoff_item", "vehicle_items"]

Message = mavlink2.MAVLink_message
TAKEOFF_PITCH_DEG = 15.0


@dataclass(frozen=True)
class Autopilot:
    """The conventions of one kind of autopilot (what serve must know to fly it)."""

    name: str
    fixed_wing: bool
    home_is_item0: bool  # mission item 0 is its home; the first item it flies is seq 1
    keeps_current_on_upload: bool  # a new mission keeps the current index: set it after every upload
    auto_mode: tuple[int, int] | None  # (custom main mode, sub mode) of its mission mode; None: MISSION_START
    rtl_mode: tuple[int, int] | None
    # airspeed (m/s), roll limit (deg) or turn rate (deg/s), acceptance radius (m): parameter ids
    airspeed_param: str | None = None
    roll_param: str | None = None
    turn_rate_param: str | None = None
    radius_param: str | None = None

    @staticmethod
    def from_heartbeat(msg: Message) -> Autopilot:
        fixed_wing = msg.type == mavlink2.MAV_TYPE_FIXED_WING
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return Autopilot(
                "ArduPilot" + (" (ArduPlane)" if fixed_wing else ""),
                fixed_wing,
                home_is_item0=True,
                keeps_current_on_upload=True,
                auto_mode=(10, 0),
                rtl_mode=(11, 0),
                airspeed_param="AIRSPEED_CRUISE",
                roll_param="ROLL_LIMIT_DEG",
                radius_param="WP_RADIUS",
            )
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
            # PX4's custom_mode: main mode in bits 16-23, sub mode in 24-31 (AUTO 4: MISSION 4, RTL 5)
            return Autopilot(
                "PX4",
                fixed_wing,
                home_is_item0=False,
                keeps_current_on_upload=False,
                auto_mode=(4, 4),
                rtl_mode=(4, 5),
                airspeed_param="FW_AIRSPD_TRIM",
                roll_param="FW_R_LIM",
                radius_param="NAV_ACC_RAD",
            )
        return Autopilot(
            "generic",
            fixed_wing,
            home_is_item0=False,
            keeps_current_on_upload=False,
            auto_mode=None,
            rtl_mode=None,
            airspeed_param="AIRSPEED_M_S",
            turn_rate_param="TURN_RATE_DEG_S",
            radius_param="ACCEPT_RADIUS_M",
        )

    @property
    def params(self) -> list[str]:
        return [p for p in (self.airspeed_param, self.roll_param, self.turn_rate_param, self.radius_param) if p]

    def in_mode(self, heartbeat: Message, mode: tuple[int, int] | None) -> bool:
        """The HEARTBEAT shows `mode` (None: the mission mode of a generic vehicle, MAV_MODE_FLAG_AUTO_ENABLED)."""
        if mode is None:
            return bool(heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED)
        if self.name == "PX4":
            return (heartbeat.custom_mode >> 16) & 0xFF == mode[0] and (heartbeat.custom_mode >> 24) & 0xFF == mode[1]
        return heartbeat.custom_mode == mode[0]


def takeoff_item(seq: int, lat_deg: float, lon_deg: float, altitude_m: float) -> MissionItem:
    """NAV_TAKEOFF (param1: minimum pitch, z: the altitude to climb to, relative to home)."""
    waypoint = MissionItem.waypoint(seq, lat_deg, lon_deg, altitude_m)
    return replace(waypoint, command=mavlink2.MAV_CMD_NAV_TAKEOFF, param1=TAKEOFF_PITCH_DEG)


def vehicle_items(
    items: list[MissionItem], *, home: tuple[float, float, float] | None, home_is_item0: bool, takeoff: bool
) -> list[MissionItem]:
    """The scheduler's mission as the vehicle must hold it: item 0 its home where the autopilot keeps
    home there (the scheduler's items shift by one), the first item a NAV_TAKEOFF for a takeoff."""
    out = list(items)
    if takeoff:
        first = out[0]
        out[0] = takeoff_item(first.seq, first.lat_deg, first.lon_deg, first.z)
    if not home_is_item0:
        return out
    lat, lon, alt = home if home is not None else (out[0].lat_deg, out[0].lon_deg, 0.0)
    home_item = MissionItem.waypoint(0, lat, lon, alt, frame=mavlink2.MAV_FRAME_GLOBAL)
    return [home_item] + [replace(item, seq=item.seq + 1) for item in out]
