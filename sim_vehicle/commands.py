"""COMMAND_LONG / COMMAND_INT and the SET_MODE message: what each command does, and the autopilot
life they steer (arming, modes).

Commands: REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION and every message sim_vehicle.telemetry
sends), REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION, SET_MESSAGE_INTERVAL (sim_vehicle.telemetry
has the rules), DO_SET_MISSION_CURRENT and MISSION_START (a seq outside the mission:
MAV_RESULT_FAILED and a STATUSTEXT saying why), DO_FENCE_ENABLE (param1 1 / 0); anything else gets
MAV_RESULT_UNSUPPORTED. SET_MESSAGE_INTERVAL, DO_SET_MISSION_CURRENT, MISSION_START and
DO_FENCE_ENABLE are writes (sim_vehicle.peers): a refused one gets MAV_RESULT_DENIED. Every command
addressed to us gets its COMMAND_ACK, to the sender only.

Autopilot life (on with --start ground or --conventions ardupilot; off, the default, the vehicle is
born flying, armed, in its mission mode, and none of this applies):
- --start ground: it stands at its position (relative altitude 0, speed 0), DISARMED, in MANUAL. It
  is "ready" PREARM_S (1 s) of simulated time after start: before, ARM fails (MAV_RESULT_FAILED and a
  CRITICAL STATUSTEXT "PreArm: ..."), HOME_POSITION is refused. --start air is ready from the start.
- Commands (writes; COMMAND_ACK): COMPONENT_ARM_DISARM param1 1 arms once ready (STATUSTEXT "Arming
  motors"), param1 0 disarms on the ground only (else FAILED); DO_SET_MODE with
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1 and param2 an ArduPlane mode number (MANUAL 0, AUTO 10,
  RTL 11, LOITER 12, TAKEOFF 13, GUIDED 15; either conventions; without the custom flag,
  MAV_MODE_FLAG_AUTO_ENABLED in param1 means AUTO), also as the SET_MODE message (COMMAND_ACK with
  command 11, as ArduPilot answers it); an unknown mode is FAILED; MISSION_START: AUTO (param1 > 0
  also makes that item current; in AUTO already nothing changes); NAV_RETURN_TO_LAUNCH: RTL.
- A change of mode or arming sends one HEARTBEAT at once. How each mode flies: sim_vehicle.core.
"""

from __future__ import annotations

import math

from mission_io.link import mavlink2
from sim_vehicle.config import COMPONENT_ID
from sim_vehicle.state import Address, Reply, VehicleState, answers
from sim_vehicle.telemetry import ARDUPLANE_MODES, REQUESTABLE, WARNING, Telemetry, statustext

__all__ = ["LIFE_WRITE_COMMANDS", "WRITE_COMMANDS", "Commands"]

_MODE_NAMES = {number: name for name, number in ARDUPLANE_MODES.items()}
# Commands that are writes (sim_vehicle.peers) ...
WRITE_COMMANDS = {
    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
    mavlink2.MAV_CMD_MISSION_START,
    mavlink2.MAV_CMD_DO_FENCE_ENABLE,
}
# ... and, with the autopilot life, these too.
LIFE_WRITE_COMMANDS = {
    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink2.MAV_CMD_DO_SET_MODE,
    mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
}

Result = tuple[int, list[mavlink2.MAVLink_message]]  # (MAV_RESULT, messages to send after the ACK)


class Commands:
    """Commands and modes on `state`: each entry point -> the replies (ACK first)."""

    def __init__(self, state: VehicleState, telemetry: Telemetry) -> None:
        self.state = state
        self.telemetry = telemetry

    def handle_command(self, msg: mavlink2.MAVLink_message, addr: Address | None, may_write: bool) -> list[Reply]:
        """COMMAND_LONG / COMMAND_INT from `addr` (None: in-process); `may_write`: the sender may write."""
        s = self.state
        if msg.target_system not in (0, s.config.sysid) or msg.target_component not in (0, COMPONENT_ID):
            return []
        replies: list[mavlink2.MAVLink_message] = []
        command = msg.command
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1)
            if msg_id in REQUESTABLE:
                result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self.telemetry.message_by_id(msg_id)]
        elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self.telemetry.autopilot_version()]
        elif command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            result, replies = mavlink2.MAV_RESULT_ACCEPTED, [self.telemetry.home_position()]
        elif (command in WRITE_COMMANDS or s.life and command in LIFE_WRITE_COMMANDS) and not may_write:
            s.denied_writes += 1
            result = mavlink2.MAV_RESULT_DENIED
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.telemetry.set_interval(int(msg.param1), msg.param2)
        elif command == mavlink2.MAV_CMD_DO_FENCE_ENABLE:
            result = self._enable_fence(msg.param1)
        elif s.life and command in LIFE_WRITE_COMMANDS | {mavlink2.MAV_CMD_MISSION_START}:
            result, replies = self._life_command(command, msg.param1, msg.param2)
        elif command in (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink2.MAV_CMD_MISSION_START):
            result, replies = self.set_current(command, msg.param1)
        if (
            command == mavlink2.MAV_CMD_REQUEST_MESSAGE
            and int(msg.param1) == mavlink2.MAVLINK_MSG_ID_HOME_POSITION
            or (command == mavlink2.MAV_CMD_GET_HOME_POSITION)
        ):
            if not s.ready:  # no home before the GPS fix
                result, replies = mavlink2.MAV_RESULT_FAILED, []
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        return answers([ack, *replies], addr) + self.life_heartbeat()

    def handle_set_mode(self, msg: mavlink2.MAVLink_message, addr: Address | None, may_write: bool) -> list[Reply]:
        """The SET_MODE message (autopilot life): as DO_SET_MODE, answered as ArduPilot does (COMMAND_ACK 11)."""
        s = self.state
        if not s.life or msg.target_system != s.config.sysid:
            return []
        if not may_write:
            s.denied_writes += 1
            result, replies = mavlink2.MAV_RESULT_DENIED, []
        else:
            result, replies = self._set_mode_from(msg.base_mode, msg.custom_mode)
        ack = mavlink2.MAVLink_command_ack_message(
            mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return answers([ack, *replies], addr) + self.life_heartbeat()

    def set_current(self, command: int, param1: float) -> Result:
        """DO_SET_MISSION_CURRENT / MISSION_START -> (MAV_RESULT, messages to send after the ACK).

        A seq outside the mission: MAV_RESULT_FAILED and a STATUSTEXT (MissionServer.set_current_command)."""
        server = self.state.server
        if not math.isfinite(param1):
            return mavlink2.MAV_RESULT_FAILED, [statustext(f"Mission seq {param1} rejected: not a number", WARNING)]
        seq = int(param1)
        if command == mavlink2.MAV_CMD_MISSION_START and seq == 0 and not server.items:
            return mavlink2.MAV_RESULT_ACCEPTED, []
        if command == mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT and seq == -1:
            return mavlink2.MAV_RESULT_ACCEPTED, [server.mission_current()]  # -1: keep the current item
        result, msgs = server.set_current_command(seq)
        return result, list(msgs)

    def _enable_fence(self, param1: float) -> int:
        if param1 not in (0.0, 1.0):
            return mavlink2.MAV_RESULT_FAILED
        self.state.fence.enabled = param1 == 1.0
        return mavlink2.MAV_RESULT_ACCEPTED

    # -- the autopilot's life: arming, modes ---------------------------------------------------

    def _life_command(self, command: int, param1: float, param2: float) -> Result:
        """ARM_DISARM, DO_SET_MODE, NAV_RETURN_TO_LAUNCH, MISSION_START -> (MAV_RESULT, messages after the ACK)."""
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(param1)
        if command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode("RTL")
        if command == mavlink2.MAV_CMD_MISSION_START:
            if self.state.mode == "AUTO":
                return mavlink2.MAV_RESULT_ACCEPTED, []  # a repeated start changes nothing
            replies: list[mavlink2.MAVLink_message] = []
            if math.isfinite(param1) and int(param1) > 0:
                result, replies = self.set_current(mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, param1)
                if result != mavlink2.MAV_RESULT_ACCEPTED:
                    return result, replies
            result, more = self.set_mode("AUTO")
            return result, replies + more
        return self._set_mode_from(param1, param2)

    def _set_mode_from(self, base_mode: float, custom_mode: float) -> Result:
        """DO_SET_MODE's param1 / param2, SET_MODE's base_mode / custom_mode -> (MAV_RESULT, messages)."""
        if not (math.isfinite(base_mode) and math.isfinite(custom_mode)):
            return mavlink2.MAV_RESULT_FAILED, []
        if int(base_mode) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            name = _MODE_NAMES.get(int(custom_mode))
            if name is None:
                return mavlink2.MAV_RESULT_FAILED, [statustext(f"Unknown mode {int(custom_mode)}", WARNING)]
            return self.set_mode(name)
        if int(base_mode) & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED:
            return self.set_mode("AUTO")
        return mavlink2.MAV_RESULT_UNSUPPORTED, []

    def set_mode(self, name: str) -> Result:
        s = self.state
        if name == s.mode:
            return mavlink2.MAV_RESULT_ACCEPTED, []
        s.mode, s.life_changed = name, True
        f = s.flight
        if not f.on_ground:
            if name == "RTL":
                f.hold_orbit(0.0, 0.0)
            elif name in ("LOITER", "GUIDED"):
                f.hold_orbit(f.state.x_m, f.state.y_m)
            elif name == "AUTO":
                f.phase = "air" if f.phase in ("land", "flare") else f.phase
        return mavlink2.MAV_RESULT_ACCEPTED, [statustext(f"Mode {name}")]

    def _arm(self, param1: float) -> Result:
        s = self.state
        if param1 == 1.0:
            if s.armed:
                return mavlink2.MAV_RESULT_ACCEPTED, []
            if not s.ready:
                text = "PreArm: AHRS: waiting for home"
                return mavlink2.MAV_RESULT_FAILED, [statustext(text, mavlink2.MAV_SEVERITY_CRITICAL)]
            s.armed, s.life_changed = True, True
            return mavlink2.MAV_RESULT_ACCEPTED, [statustext("Arming motors")]
        if param1 == 0.0:
            if not s.armed:
                return mavlink2.MAV_RESULT_ACCEPTED, []
            if not s.flight.on_ground:
                return mavlink2.MAV_RESULT_FAILED, [statustext("Disarm refused: flying", WARNING)]
            self.disarm()
            return mavlink2.MAV_RESULT_ACCEPTED, [statustext("Disarming motors")]
        return mavlink2.MAV_RESULT_FAILED, []

    def disarm(self) -> None:
        s = self.state
        s.armed, s.life_changed = False, True
        s.flight.step_still()

    def life_heartbeat(self) -> list[Reply]:
        """After a change of mode or arming: one HEARTBEAT at once, to every peer."""
        if not self.state.life_changed:
            return []
        self.state.life_changed = False
        return [Reply(self.telemetry.heartbeat())]
