"""The vehicle's parameters: mavlink.io's parameter protocol, component 1, all MAV_PARAM_TYPE_REAL32.

An id is the command-line option in capitals, units kept, within 16 characters; PARAMS lists them in
index order: AIRSPEED_M_S (--airspeed-m-s), TURN_RATE_DEG_S (--max-turn-rate-deg-s), ACCEPT_RADIUS_M
(--acceptance-radius-m: the radius in use, the default one if none was given), POSITION_RATE_HZ and
ATTITUDE_RATE_HZ (--position-rate-hz, --attitude-rate-hz: simulated Hz, still under the wall cap).
With --conventions ardupilot, ARDUPILOT_PARAMS follow: AIRSPEED_CRUISE (= AIRSPEED_M_S),
ROLL_LIMIT_DEG (the bank of a coordinated turn at the turn-rate limit, tan(roll) = omega V / g;
setting it sets the turn rate), WP_RADIUS (= ACCEPT_RADIUS_M) and FENCE_ENABLE (0 / 1).

PARAM_REQUEST_LIST gets one PARAM_VALUE per parameter (param_count, param_index), paced
PARAM_LIST_INTERVAL_S of wall time apart rather than in one burst; a ground station re-reads the
ones a lossy link lost. PARAM_REQUEST_READ reads one by index, or by id for index -1; an unknown one
is ignored. Both are reads (anyone). PARAM_SET is a write (sim_vehicle.peers) and takes effect at
once: it is checked as the option is (VehicleConfig.validate; POSITION_RATE_HZ may not be 0, as
SET_MESSAGE_INTERVAL may not switch positions off; the type must be REAL32), then the new
PARAM_VALUE goes to every peer; a refused value gets, as autopilots answer, the unchanged
PARAM_VALUE and a STATUSTEXT saying why, to the sender; an unknown id a STATUSTEXT. A new airspeed,
turn rate or acceptance radius also resizes the orbit being flown (a loiter radius must stay
flyable); the acceptance radius keeps its value when the airspeed or turn rate changes. A rate set
replaces what SET_MESSAGE_INTERVAL had set for that stream.
"""

from __future__ import annotations

import math
from dataclasses import replace

from mission_io.link import mavlink2
from mission_io.protocol import _addressed_to
from sim_vehicle.config import COMPONENT_ID
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.state import Address, Reply, VehicleState
from sim_vehicle.telemetry import GRAVITY_M_S2, WARNING, Telemetry, statustext

__all__ = ["ARDUPILOT_PARAMS", "PARAMS", "PARAM_LIST_INTERVAL_S", "PARAM_MESSAGES", "Parameters"]

# id -> VehicleConfig field (or a value worked out from them: roll_limit_deg, fence_enable).
PARAMS = (
    ("AIRSPEED_M_S", "airspeed_m_s"),
    ("TURN_RATE_DEG_S", "max_turn_rate_deg_s"),
    ("ACCEPT_RADIUS_M", "acceptance_radius_m"),
    ("POSITION_RATE_HZ", "position_rate_hz"),
    ("ATTITUDE_RATE_HZ", "attitude_rate_hz"),
)
ARDUPILOT_PARAMS = (
    ("AIRSPEED_CRUISE", "airspeed_m_s"),
    ("ROLL_LIMIT_DEG", "roll_limit_deg"),
    ("WP_RADIUS", "acceptance_radius_m"),
    ("FENCE_ENABLE", "fence_enable"),
)
PARAM_LIST_INTERVAL_S = 0.02  # PARAM_REQUEST_LIST: one PARAM_VALUE per this many wall seconds, not a burst
PARAM_MESSAGES = {"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"}


class Parameters:
    """The parameter list of one vehicle, its values (read from and written to `state`), and the
    PARAM_REQUEST_LIST answers still to send."""

    def __init__(self, state: VehicleState, telemetry: Telemetry) -> None:
        self.state = state
        self.telemetry = telemetry
        self.params = PARAMS + ARDUPILOT_PARAMS if state.config.conventions == "ardupilot" else PARAMS
        self._queue: list[tuple[Address | None, int]] = []  # PARAM_REQUEST_LIST answers still to send
        self._next_s = 0.0  # wall

    def value(self, index: int) -> float:
        c = self.state.config
        attr = self.params[index][1]
        if attr == "roll_limit_deg":
            return _roll_limit_deg(c.max_turn_rate_deg_s, c.airspeed_m_s)
        if attr == "fence_enable":
            return float(self.state.fence.enabled)
        return self.state.flight.acceptance_radius_m if attr == "acceptance_radius_m" else getattr(c, attr)

    def param_value(self, index: int) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_param_value_message(
            self.params[index][0].encode("ascii"),
            self.value(index),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(self.params),
            index,
        )

    def handle(self, msg: mavlink2.MAVLink_message, addr: Address | None, may_write: bool) -> list[Reply]:
        """PARAM_REQUEST_LIST (answered paced, `poll`), PARAM_REQUEST_READ (by index, or by id for index
        -1; an unknown one is ignored, as mavlink.io says) and PARAM_SET (a write: `may_write`)."""
        if not _addressed_to(msg, self.state.config.sysid, COMPONENT_ID):
            return []
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":  # a repeated request restarts that asker's list
            self._queue = [q for q in self._queue if q[0] != addr] + [(addr, i) for i in range(len(self.params))]
            return []
        index = msg.param_index if kind == "PARAM_REQUEST_READ" and msg.param_index != -1 else None
        if index is None:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
            name = name.rstrip("\x00")
            index = next((i for i, (n, _) in enumerate(self.params) if n == name), None)
            if index is None:
                if kind == "PARAM_SET":
                    return [Reply(statustext(f"Param set: no parameter {name[:16]}", WARNING), addr)]
                return []
        if not 0 <= index < len(self.params):
            return []
        if kind == "PARAM_REQUEST_READ":
            return [Reply(self.param_value(index), addr)]
        if not may_write:
            self.state.denied_writes += 1
            refusal = f"Param set {self.params[index][0]} denied: not the owner"
        else:
            refusal = self.set(index, msg.param_value, msg.param_type)
        if refusal is not None:  # as autopilots do: the unchanged value, and why
            return [Reply(self.param_value(index), addr), Reply(statustext(refusal, WARNING), addr)]
        return [Reply(self.param_value(index))]  # the vehicle's new state: every peer hears it

    def set(self, index: int, value: float, param_type: int) -> str | None:
        """Validate (VehicleConfig's rules) and apply at once -> None, or why the value is refused."""
        s = self.state
        name, attr = self.params[index]
        if param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            return f"{name}: type {param_type} refused, REAL32 only"
        if attr == "fence_enable":
            if value not in (0.0, 1.0):
                return f"{name} {value:g}: 0 or 1"
            s.fence.enabled = value == 1.0
            return None
        if attr == "roll_limit_deg":
            if not (math.isfinite(value) and 0.0 < value < 89.0):
                return f"{name} {value:g} must be in (0, 89)"
            attr = "max_turn_rate_deg_s"
            value = math.degrees(GRAVITY_M_S2 * math.tan(math.radians(value)) / s.config.airspeed_m_s)
        if attr == "position_rate_hz" and value == 0:
            return f"{name} 0: positions cannot be off"
        try:
            replace(s.config, **{attr: value}).validate()
        except VehicleConfigError as exc:
            return f"{name} {str(exc).split(' ', 1)[1]}"
        setattr(s.config, attr, value)
        if attr == "airspeed_m_s":
            s.flight.airspeed_m_s = value
        elif attr == "max_turn_rate_deg_s":
            s.flight.max_turn_rate_rad_s = math.radians(value)
        elif attr == "acceptance_radius_m":
            s.flight.acceptance_radius_m = value
        elif attr == "position_rate_hz":
            self.telemetry.set_position_rate(value)
        elif attr == "attitude_rate_hz":
            self.telemetry.set_attitude_rate(value)
        if attr != "position_rate_hz" and attr != "attitude_rate_hz":
            s.flight.refit_orbit()  # the circle being flown must stay flyable with the new airspeed / turn rate
        return None

    @property
    def next_due_s(self) -> float | None:
        """When (wall) the next queued PARAM_REQUEST_LIST answer is due; None with none queued."""
        return self._next_s if self._queue else None

    def poll(self, now_s: float) -> list[Reply]:
        """One queued PARAM_REQUEST_LIST answer per PARAM_LIST_INTERVAL_S of wall time."""
        if self._queue and now_s >= self._next_s:
            addr, index = self._queue.pop(0)
            self._next_s = now_s + PARAM_LIST_INTERVAL_S
            return [Reply(self.param_value(index), addr)]
        return []


def _roll_limit_deg(turn_rate_deg_s: float, airspeed_m_s: float) -> float:
    """The bank angle of a coordinated turn at turn_rate_deg_s and airspeed_m_s: tan(roll) = omega V / g."""
    return math.degrees(math.atan(math.radians(turn_rate_deg_s) * airspeed_m_s / GRAVITY_M_S2))
