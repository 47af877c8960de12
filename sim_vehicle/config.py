"""What one vehicle is told at start: `VehicleConfig` (one field a command-line option, sim_vehicle.cli)
and the names of its choices. `validate()` raises VehicleConfigError naming the option.

--start ground or --conventions ardupilot switch the autopilot life on (arming, modes, takeoff and
landing: sim_vehicle.commands); without them the vehicle is born flying, armed, in its mission mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from decsmu_base.flight import AIRSPEED_M_S, MAX_TELEMETRY_WALL_HZ, MAX_TURN_RATE_DEG_S
from decsmu_base.limits import item_timeout_problem
from mission_io.link import Endpoint, LinkError, parse_endpoint
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.guidance import default_acceptance_radius_m

__all__ = [
    "COMPONENT_ID",
    "CONVENTIONS",
    "DEFAULT_PORT_BASE",
    "GCS_WRITES",
    "PORT_STRIDE",
    "PREARM_S",
    "STARTS",
    "VehicleConfig",
    "serial_endpoint",
]

DEFAULT_PORT_BASE = 14560
PORT_STRIDE = 10
COMPONENT_ID = 1
GCS_WRITES = ("owner", "any")  # who may write the mission, the current item and stream intervals
STARTS = ("air", "ground")  # --start
CONVENTIONS = ("generic", "ardupilot")  # --conventions
PREARM_S = 1.0  # --start ground: simulated seconds until the vehicle is ready to arm (GPS fix, home)
UINT64_MAX = (1 << 64) - 1


def serial_endpoint(text: str) -> Endpoint:
    """--serial DEVICE:BAUD (or serial:DEVICE:BAUD, or MAVProxy's DEVICE,BAUD) -> its serial Endpoint;
    LinkError naming the bad part."""
    text = text.strip()
    url = text if text.lower().startswith("serial:") or "," in text else f"serial:{text}"
    return parse_endpoint(url, modes=("serial",))


@dataclass
class VehicleConfig:
    """Everything one vehicle needs; `validate()` raises VehicleConfigError naming the option."""

    sysid: int = 1
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT_BASE
    out: str | None = None
    serial: str | None = None  # DEVICE:BAUD: speak on this serial device instead of the UDP port
    lat_deg: float = -35.363262
    lon_deg: float = 149.165237
    heading_deg: float = 0.0
    altitude_m: float = 120.0
    airspeed_m_s: float = AIRSPEED_M_S
    max_turn_rate_deg_s: float = MAX_TURN_RATE_DEG_S
    acceptance_radius_m: float | None = None
    climb_rate_m_s: float = 5.0
    sim_rate_hz: float = 50.0
    speedup: float = 1.0
    position_rate_hz: float = 5.0
    attitude_rate_hz: float = 5.0
    max_wall_rate_hz: float = MAX_TELEMETRY_WALL_HZ  # each telemetry stream at most this often per wall second
    duration_s: float | None = None
    max_mission_items: int = 1000
    mission_item_timeout_s: float = 1.5
    mission_retries: int = 5
    wait_for_gcs: bool = False  # hold the clock until the first MAVLink frame (a planner starting many vehicles)
    uid: int = 0  # AUTOPILOT_VERSION.uid: lets a planner check that whoever answers is the vehicle it started
    signing_key: str | None = None  # a key file: sign what is sent, refuse what is not signed with it
    gcs_writes: str = "owner"  # "owner": only the owner writes; "any": any ground station (stock autopilots)
    start: str = "air"  # "air": born flying, armed (as before); "ground": standing, disarmed, MANUAL
    conventions: str = "generic"  # "ardupilot": item 0 is home, ArduPlane's modes and parameter names

    def validate(self) -> VehicleConfig:
        def need(ok: bool, option: str, text: str) -> None:
            if not ok:
                raise VehicleConfigError(f"{option} {text}")

        need(1 <= self.sysid <= 255, "--sysid", f"{self.sysid} is outside 1..255")
        need(0 <= self.port <= 65535, "--port", f"{self.port} is outside 0..65535 (0 = chosen by the OS)")
        need(0 <= self.uid <= UINT64_MAX, "--uid", f"{self.uid} is outside 0..{UINT64_MAX} (uint64)")
        need(
            math.isfinite(self.lat_deg) and -89.0 <= self.lat_deg <= 89.0,
            "--lat",
            f"{self.lat_deg} is outside [-89, 89]",
        )
        need(
            math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0,
            "--lon",
            f"{self.lon_deg} is outside [-180, 180]",
        )
        need(math.isfinite(self.heading_deg), "--heading-deg", f"{self.heading_deg} is not a number")
        need(
            math.isfinite(self.altitude_m) and -500.0 <= self.altitude_m <= 20000.0,
            "--altitude-m",
            f"{self.altitude_m} is outside [-500, 20000]",
        )
        need(
            math.isfinite(self.airspeed_m_s) and 0.0 < self.airspeed_m_s <= 400.0,
            "--airspeed-m-s",
            f"{self.airspeed_m_s} must be in (0, 400]",
        )
        need(
            math.isfinite(self.max_turn_rate_deg_s) and 0.0 < self.max_turn_rate_deg_s <= 360.0,
            "--max-turn-rate-deg-s",
            f"{self.max_turn_rate_deg_s} must be in (0, 360]",
        )
        need(
            self.acceptance_radius_m is None
            or (math.isfinite(self.acceptance_radius_m) and self.acceptance_radius_m > 0),
            "--acceptance-radius-m",
            f"{self.acceptance_radius_m} must be > 0",
        )
        need(
            math.isfinite(self.sim_rate_hz) and 1.0 <= self.sim_rate_hz <= 1000.0,
            "--sim-rate-hz",
            f"{self.sim_rate_hz} must be in [1, 1000]",
        )
        need(
            math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0,
            "--speedup",
            f"{self.speedup} must be in (0, 1000]",
        )
        need(
            math.isfinite(self.position_rate_hz) and 0.0 <= self.position_rate_hz <= 100.0,
            "--position-rate-hz",
            f"{self.position_rate_hz} must be in [0, 100]",
        )
        need(
            math.isfinite(self.attitude_rate_hz) and 0.0 <= self.attitude_rate_hz <= 100.0,
            "--attitude-rate-hz",
            f"{self.attitude_rate_hz} must be in [0, 100]",
        )
        need(
            math.isfinite(self.max_wall_rate_hz) and 0.0 < self.max_wall_rate_hz <= 1e6,
            "--max-wall-rate-hz",
            f"{self.max_wall_rate_hz} must be in (0, 1e6]",
        )
        problem = item_timeout_problem(self.mission_item_timeout_s)
        need(problem is None, "--mission-item-timeout-s", f"{self.mission_item_timeout_s} {problem}")
        need(
            self.gcs_writes in GCS_WRITES, "--gcs-writes", f"{self.gcs_writes!r} is not one of {', '.join(GCS_WRITES)}"
        )
        need(self.start in STARTS, "--start", f"{self.start!r} is not one of {', '.join(STARTS)}")
        need(
            self.conventions in CONVENTIONS,
            "--conventions",
            f"{self.conventions!r} is not one of {', '.join(CONVENTIONS)}",
        )
        need(0 <= self.mission_retries <= 100, "--mission-retries", f"{self.mission_retries} must be in 0..100")
        need(
            self.duration_s is None or (math.isfinite(self.duration_s) and self.duration_s > 0),
            "--duration-s",
            f"{self.duration_s} must be > 0",
        )
        if self.serial is not None:
            try:
                serial_endpoint(self.serial)
            except LinkError as exc:
                raise VehicleConfigError(f"--serial {exc}") from None
            need(self.out is None, "--out", "is a UDP output: with --serial the vehicle speaks on the device only")
        if self.out is not None:
            try:
                endpoint = parse_endpoint(self.out)
            except LinkError as exc:
                raise VehicleConfigError(f"--out {exc}") from None
            need(
                endpoint.transport == "udp",
                "--out",
                f"{self.out!r}: the vehicle speaks UDP only (udp:, udpout:, udpin: H:P)",
            )
        return self

    @property
    def autopilot_life(self) -> bool:
        """Arming, modes, takeoff and landing (sim_vehicle.commands): --start ground or ardupilot conventions."""
        return self.start == "ground" or self.conventions == "ardupilot"

    @property
    def effective_acceptance_radius_m(self) -> float:
        if self.acceptance_radius_m is not None:
            return self.acceptance_radius_m
        return default_acceptance_radius_m(self.airspeed_m_s, self.max_turn_rate_deg_s)
