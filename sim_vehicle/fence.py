"""The geofence the vehicle checks itself against (always on offer; it only reports).

A fence (mission_type 1: polygons 5001/5002, circles 5003/5004) is uploaded, downloaded and cleared
beside the mission, which it never touches (MissionServer(fence=True)). MAV_CMD_DO_FENCE_ENABLE
(param1 1 / 0; a write) or the FENCE_ENABLE parameter (with --conventions ardupilot) switch it on and
off. While it is on and the vehicle airborne, FENCE_STATUS goes out at 1 Hz of wall time
(breach_status, breach_count, breach_type FENCE_BREACH_BOUNDARY while outside an inclusion polygon /
circle or inside an exclusion one, breach_time = time_boot_ms of the last breach, breach_mitigation
NONE) and a breach that starts sends one STATUSTEXT "Fence breached" (CRITICAL). Nothing is done
about a breach.
"""

from __future__ import annotations

import math

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from mission_io.missions import fence_circles, fence_polygons, fence_problem
from mission_io.server import MissionServer

__all__ = ["Geofence"]

# A polygon (its vertices, local metres) or a circle (x_m, y_m, radius_m); with inclusion True / False.
Shape = tuple[bool, "list[tuple[float, float]] | tuple[float, float, float]"]


class Geofence:
    """The fence's shapes in local metres (x east, y north, from `home`) and the breach state."""

    def __init__(self, server: MissionServer, home: Georef) -> None:
        self.server = server
        self.home = home
        self.enabled = False
        self.breached = False
        self.breach_count = 0
        self.breach_time_ms = 0
        self._version = -1
        self._shapes: list[Shape] = []

    def shapes(self) -> list[Shape]:
        """The fence's polygons and circles in local metres (x east, y north), worked out once per upload."""
        if self._version != self.server.fence_version:
            self._version = self.server.fence_version
            items = list(self.server.fence)
            shapes: list[Shape] = []
            if fence_problem(items) is None:
                for inclusion, vertices in fence_polygons(items):
                    local = [self.home.latlon_to_xy_m(lat, lon) for lat, lon in vertices]
                    shapes.append((inclusion, [(east, -south) for east, south in local]))
                for inclusion, lat, lon, radius_m in fence_circles(items):
                    east, south = self.home.latlon_to_xy_m(lat, lon)
                    shapes.append((inclusion, (east, -south, radius_m)))
            self._shapes = shapes
        return self._shapes

    def outside(self, x_m: float, y_m: float) -> bool:
        for inclusion, shape in self.shapes():
            if isinstance(shape, tuple):
                inside = math.hypot(x_m - shape[0], y_m - shape[1]) <= shape[2]
            else:
                inside = _inside_polygon(x_m, y_m, shape)
            if inside != inclusion:
                return True
        return False

    def check(self, x_m: float, y_m: float, on_ground: bool, time_boot_ms: int) -> bool:
        """One breach check per simulation step -> True when a breach starts (the caller says so)."""
        if not self.enabled or on_ground or not self.server.fence:
            self.breached = False
            return False
        breached = self.outside(x_m, y_m)
        started = breached and not self.breached
        if started:
            self.breach_count += 1
            self.breach_time_ms = time_boot_ms
        self.breached = breached
        return started

    def status_message(self) -> mavlink2.MAVLink_message:
        """FENCE_STATUS."""
        return mavlink2.MAVLink_fence_status_message(
            int(self.breached),
            min(self.breach_count, 65535),
            mavlink2.FENCE_BREACH_BOUNDARY if self.breached else mavlink2.FENCE_BREACH_NONE,
            self.breach_time_ms,
            mavlink2.FENCE_MITIGATE_NONE,
        )


def _inside_polygon(x: float, y: float, vertices: list[tuple[float, float]]) -> bool:
    """Even-odd rule (a ray to +x)."""
    inside = False
    for (x1, y1), (x2, y2) in zip(vertices, vertices[1:] + vertices[:1]):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside
