"""When a vehicle's GLOBAL_POSITION_INT is a position: not before it has a fix.

An autopilot reports GLOBAL_POSITION_INT from its start, at (0, 0) until its GPS has a fix and
its EKF an origin (ArduPlane SITL does for about 2 s of wall time at speed-up 10). A report at
(0, 0), or while the vehicle's own GPS_RAW_INT says less than a 3D fix, or its EKF_STATUS_REPORT
lacks an absolute horizontal position, or (ArduPilot, `needs_home`) before it has sent
HOME_POSITION, is not a position. A vehicle that sends none of these messages is taken at its word.
"""

from __future__ import annotations

from mission_io.link import mavlink2

__all__ = ["FixState"]

Message = mavlink2.MAVLink_message
# EKF_STATUS_REPORT's flags (ardupilotmega.xml; the message decodes only with that dialect)
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128


class FixState:
    """Whether the vehicle's GLOBAL_POSITION_INT is a position (see the module docstring, 3)."""

    def __init__(self, needs_home: bool) -> None:
        self.needs_home = needs_home
        self.gps_fix_type: int | None = None
        self.ekf_flags: int | None = None
        self.home: tuple[float, float, float] | None = None  # lat, lon (deg), altitude (m AMSL)

    def update(self, msg: Message) -> None:
        kind = msg.get_type()
        if kind == "GPS_RAW_INT":
            self.gps_fix_type = msg.fix_type
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = msg.flags
        elif kind == "HOME_POSITION" and (msg.latitude or msg.longitude):
            self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)

    def why_not(self) -> str | None:
        """None when the vehicle has a fix, else what it lacks."""
        if self.gps_fix_type is not None and self.gps_fix_type < mavlink2.GPS_FIX_TYPE_3D_FIX:
            return f"GPS fix type {self.gps_fix_type} (needs 3, a 3D fix)"
        if self.ekf_flags is not None and (
            not self.ekf_flags & EKF_POS_HORIZ_ABS or self.ekf_flags & EKF_CONST_POS_MODE
        ):
            return f"EKF has no absolute horizontal position (flags 0x{self.ekf_flags:x})"
        if self.needs_home and self.home is None:
            return "no HOME_POSITION yet"
        return None

    def is_position(self, msg: Message) -> bool:
        return msg.get_type() == "GLOBAL_POSITION_INT" and bool(msg.lat or msg.lon) and self.why_not() is None
