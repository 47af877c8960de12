"""The MAVLink mission protocol (mavlink.io "Mission Protocol"): what both sides share.

The two ends live in their own modules; both are sans-IO state machines (they take a received
message and the time, and return the messages to send; they never touch a socket):

- `mission_io.server.MissionServer`: the vehicle side, run by `sim_vehicle`.
- `mission_io.client`: the ground side, `UploadTransfer`, `DownloadTransfer`, `ClearTransfer`,
  `SetCurrentTransfer`, and `MissionClient` (one vehicle over a `mission_io.link.Link`, with
  blocking helpers) and `upload_missions` (many vehicles at once), for the planner daemon.

This module holds what they share: the errors, the message builders, `mission_result_name`, the
spec's default timeout (1500 ms) and retries (5), `check_item_timeout_s` (the one range of a
step timeout) and the items a vehicle accepts. It is the bottom of the three: client and server
import it, never the reverse (import `MissionClient` from `mission_io.client`, `MissionServer`
from `mission_io.server`). The rules each end follows are listed in the docstrings of
`mission_io.server` and `mission_io.client`.
"""

from __future__ import annotations

from decsmu_base.limits import ITEM_TIMEOUT_RANGE_S, item_timeout_problem
from mission_io.errors import MissionIoError
from mission_io.link import mavlink2
from mission_io.missions import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
)

__all__ = [
    "ACCEPTED_COMMANDS",
    "ACCEPTED_FRAMES",
    "DEFAULT_ITEM_TIMEOUT_S",
    "DEFAULT_RETRIES",
    "ITEM_TIMEOUT_RANGE_S",
    "MAV_CMD_NAV_LOITER_UNLIM",
    "Message",
    "MissionProtocolError",
    "MissionTimeoutError",
    "MissionUploadError",
    "MissionVerifyError",
    "check_item_timeout_s",
    "mission_result_name",
]

DEFAULT_ITEM_TIMEOUT_S = 1.5
DEFAULT_RETRIES = 5
MAV_CMD_NAV_LOITER_UNLIM = mavlink2.MAV_CMD_NAV_LOITER_UNLIM
ACCEPTED_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)
ACCEPTED_COMMANDS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM)
MISSION_TYPE_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION
STATUSTEXT_MAX_CHARS = 50

# Every step timeout of the mission protocol, either side (seconds of wall time): what a vehicle
# accepts on its command line and what the ground side accepts, so both ends agree.

Message = mavlink2.MAVLink_message


def check_item_timeout_s(value: float, name: str = "item_timeout_s") -> float:
    """`value` if it is a step timeout in `ITEM_TIMEOUT_RANGE_S` (decsmu_base.limits), else
    MissionIoError naming `name`."""
    problem = item_timeout_problem(value)
    if problem is not None:
        raise MissionIoError(f"{name} {value!r} {problem}")
    return value


def mission_result_name(code: int) -> str:
    entry = mavlink2.enums["MAV_MISSION_RESULT"].get(code)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT {code}"


class MissionProtocolError(MissionIoError):
    """A mission transfer that did not complete; `operation` says which ('upload', ...)."""

    def __init__(self, message: str, operation: str, target_system: int) -> None:
        super().__init__(message)
        self.operation = operation
        self.target_system = target_system


class MissionUploadError(MissionProtocolError):
    """The vehicle refused: `result` is the MAV_MISSION_RESULT it sent (`result_name` its name).

    MAV_MISSION_DENIED means busy (another transfer is open): try again later.
    """

    def __init__(self, result: int, operation: str, target_system: int) -> None:
        self.result = result
        self.result_name = mission_result_name(result)
        super().__init__(f"sysid {target_system}: {operation} refused: {self.result_name}", operation, target_system)


class MissionTimeoutError(MissionProtocolError, TimeoutError):
    """No answer after every retry (the transfer was then cancelled)."""


class MissionVerifyError(MissionProtocolError):
    """The mission read back from the vehicle is not the one uploaded."""


def _addressed_to(msg: Message, sysid: int, compid: int | None = None) -> bool:
    target = getattr(msg, "target_system", 0)
    if target not in (0, sysid):
        return False
    if compid is not None:
        return getattr(msg, "target_component", 0) in (0, compid)
    return True


def _item_message(item: MissionItem, target_system: int, target_component: int) -> Message:
    return mavlink2.MAVLink_mission_item_int_message(
        target_system,
        target_component,
        item.seq,
        item.frame,
        item.command,
        item.current,
        item.autocontinue,
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        item.x,
        item.y,
        item.z,
        item.mission_type,
    )


def _legacy_item_message(item: MissionItem, target_system: int, target_component: int) -> Message:
    return mavlink2.MAVLink_mission_item_message(
        target_system,
        target_component,
        item.seq,
        item.frame,
        item.command,
        item.current,
        item.autocontinue,
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        item.x / 1e7,
        item.y / 1e7,
        item.z,
        item.mission_type,
    )


def _ack(target_system: int, target_component: int, result: int, mission_type: int = MISSION_TYPE_MISSION) -> Message:
    return mavlink2.MAVLink_mission_ack_message(target_system, target_component, result, mission_type)


def _statustext(severity: int, text: str) -> Message:
    return mavlink2.MAVLink_statustext_message(severity, text[:STATUSTEXT_MAX_CHARS].encode("ascii", "replace"))
