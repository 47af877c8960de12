"""The MAVLink mission protocol, both sides: `MissionClient` (ground) and `MissionServer` (vehicle).

Both are state machines that never touch a socket: they take received messages and the time,
and return the messages to send. `MissionServer` runs inside `sim_vehicle`; `MissionClient`
drives a `mission_io.link.Link` for the planner daemon.

Client, for the planner daemon (one `Link` and one `MissionClient` per vehicle)::

    link = Link("udpout:127.0.0.1:14560", on_receive=record, on_send=record)
    client = MissionClient(link, target_system=1)
    client.upload(path_to_items(cells, georef))   # raises MissionUploadError / MissionTimeoutError
    items = client.download(); client.clear(); client.set_current(3)

The blocking calls pump the link: every message that arrives meanwhile, telemetry included,
goes through the Link's `on_receive` hook and the optional `on_message` callback, so nothing is
swallowed. Code with its own receive loop uses the transfers directly: `client.begin_upload(items)`
returns an `UploadTransfer`; feed it with `transfer.handle(msg, now_s)` and `transfer.poll(now_s)`
and send what they return (`client.send_all`), until `transfer.done`; then `transfer.error` is None
or the error. `upload_missions` uploads to many vehicles at once.

Timeouts and retries follow the protocol spec: 1500 ms per step, 5 retries (configurable). A
retry re-sends the last message of the step; both sides treat duplicates as idempotent.

Server behaviour (vehicle side), per mavlink.io "Mission Protocol":
- Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) -> MISSION_ITEM_INT ... -> MISSION_ACK.
  The new mission replaces the active one atomically when its last item arrives (then current
  seq = 0). An item that is a duplicate or out of order is ignored and the expected seq is
  requested again. A stalled upload is re-requested `retries` times, then cancelled
  (MAV_MISSION_OPERATION_CANCELLED) and the active mission keeps flying. A MISSION_COUNT from
  another ground station while an upload runs gets MAV_MISSION_DENIED; from the same one it
  restarts the upload. MISSION_COUNT 0 clears the mission; more than `max_items` gets
  MAV_MISSION_NO_SPACE.
- Items: frames 0, 3, 6 and command 16 (NAV_WAYPOINT) only; otherwise MAV_MISSION_UNSUPPORTED_FRAME
  or MAV_MISSION_UNSUPPORTED; latitude/longitude out of range MAV_MISSION_INVALID_PARAM5_X /
  PARAM6_Y. An error ACK cancels the upload; the active mission is kept.
- Download is stateless: MISSION_REQUEST_LIST -> MISSION_COUNT; each MISSION_REQUEST_INT
  (MISSION_REQUEST: legacy float MISSION_ITEM) -> that item; a seq out of range ->
  MAV_MISSION_INVALID_SEQUENCE.
- MISSION_CLEAR_ALL -> clear, ACCEPTED. MISSION_SET_CURRENT -> MISSION_CURRENT.
- Mission types other than 0 (fence, rally) get MAV_MISSION_UNSUPPORTED.
- Messages addressed to another system (target_system not ours and not 0) are ignored.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from mission_io.errors import MissionIoError
from mission_io.link import Link, mavlink2
from mission_io.missions import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
)

__all__ = [
    "ClearTransfer",
    "DEFAULT_ITEM_TIMEOUT_S",
    "DEFAULT_RETRIES",
    "DownloadTransfer",
    "MissionClient",
    "MissionProtocolError",
    "MissionServer",
    "MissionTimeoutError",
    "MissionTransfer",
    "MissionUploadError",
    "MissionVerifyError",
    "SetCurrentTransfer",
    "TransferSettings",
    "UploadTransfer",
    "mission_result_name",
    "upload_missions",
]

DEFAULT_ITEM_TIMEOUT_S = 1.5
DEFAULT_RETRIES = 5
ACCEPTED_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)
ACCEPTED_COMMANDS = (MAV_CMD_NAV_WAYPOINT,)
MISSION_TYPE_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION

Message = mavlink2.MAVLink_message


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
    """The vehicle refused: `result` is the MAV_MISSION_RESULT it sent (`result_name` its name)."""

    def __init__(self, result: int, operation: str, target_system: int) -> None:
        self.result = result
        self.result_name = mission_result_name(result)
        super().__init__(f"sysid {target_system}: {operation} refused: {self.result_name}", operation, target_system)


class MissionTimeoutError(MissionProtocolError, TimeoutError):
    """No answer after every retry."""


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


def _ack(target_system: int, target_component: int, result: int, mission_type: int = 0) -> Message:
    return mavlink2.MAVLink_mission_ack_message(target_system, target_component, result, mission_type)


# --------------------------------------------------------------------------------------------
# Vehicle side


class MissionServer:
    """The vehicle's mission store and protocol state machine (see the module docstring).

    `items` is the active mission, `current_seq` the item being flown, `version` increments
    whenever the active mission is replaced or cleared (the vehicle restarts guidance then).
    Time is wall time in seconds: the ground station's timeouts run on the wall clock.
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        *,
        item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        max_items: int = 1000,
    ) -> None:
        self.sysid = sysid
        self.compid = compid
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.max_items = max_items
        self.items: tuple[MissionItem, ...] = ()
        self.current_seq = 0
        self.version = 0
        self.uploads_completed = 0
        self.uploads_failed = 0
        self._rx: list[MissionItem] | None = None
        self._rx_count = 0
        self._rx_partner = (0, 0)
        self._rx_last_s = 0.0
        self._rx_tries = 0
        self._last_done: tuple[tuple[int, int], int] | None = None

    @property
    def receiving(self) -> bool:
        return self._rx is not None

    def set_current(self, seq: int) -> bool:
        if 0 <= seq < len(self.items):
            self.current_seq = seq
            return True
        return False

    def mission_current(self) -> Message:
        total = len(self.items)
        state = (
            mavlink2.MISSION_STATE_NO_MISSION
            if total == 0
            else mavlink2.MISSION_STATE_COMPLETE
            if self.current_seq >= total
            else mavlink2.MISSION_STATE_ACTIVE
        )
        return mavlink2.MAVLink_mission_current_message(min(self.current_seq, 65535), total, state, 0)

    def _commit(self, items: Sequence[MissionItem]) -> None:
        self.items = tuple(items)
        self.current_seq = 0
        self.version += 1

    def _request(self, seq: int) -> Message:
        sysid, compid = self._rx_partner
        return mavlink2.MAVLink_mission_request_int_message(sysid, compid, seq, MISSION_TYPE_MISSION)

    def _abort(self, result: int) -> list[Message]:
        sysid, compid = self._rx_partner
        self._rx = None
        self.uploads_failed += 1
        return [_ack(sysid, compid, result)]

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        """One received message -> the messages to send in reply (none if it is not for us)."""
        kind = msg.get_type()
        if kind not in _SERVER_HANDLERS or not _addressed_to(msg, self.sysid, self.compid):
            return []
        return _SERVER_HANDLERS[kind](self, msg, now_s)

    def poll(self, now_s: float) -> list[Message]:
        """Timers: re-request a stalled upload item, and cancel the upload after the retries."""
        if self._rx is None or now_s - self._rx_last_s < self.item_timeout_s:
            return []
        if self._rx_tries >= self.retries:
            return self._abort(mavlink2.MAV_MISSION_OPERATION_CANCELLED)
        self._rx_tries += 1
        self._rx_last_s = now_s
        return [self._request(len(self._rx))]

    def _on_count(self, msg: Message, now_s: float) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != MISSION_TYPE_MISSION:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self._rx is not None and partner != self._rx_partner:
            return [_ack(*partner, mavlink2.MAV_MISSION_DENIED)]
        if self._rx is not None and msg.count == self._rx_count:
            # Our first request was lost and the ground station re-sent its count.
            self._rx_last_s = now_s
            return [self._request(len(self._rx))]
        if msg.count == 0:
            self._rx = None
            self._commit(())
            self._last_done = (partner, -1)
            return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED)]
        if msg.count > self.max_items:
            self._rx = None
            return [_ack(*partner, mavlink2.MAV_MISSION_NO_SPACE)]
        self._rx, self._rx_count, self._rx_partner = [], msg.count, partner
        self._rx_last_s, self._rx_tries = now_s, 0
        return [self._request(0)]

    def _on_item(self, msg: Message, now_s: float) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._rx is None or partner != self._rx_partner:
            if self._last_done is not None and self._last_done == (partner, msg.seq):
                return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED)]  # our final ACK was lost
            return []
        if msg.seq != len(self._rx):
            self._rx_last_s = now_s
            return [self._request(len(self._rx))]
        item = MissionItem.from_message(msg)
        refusal = self._refusal(item)
        if refusal is not None:
            return self._abort(refusal)
        self._rx.append(item)
        self._rx_last_s, self._rx_tries = now_s, 0
        if len(self._rx) < self._rx_count:
            return [self._request(len(self._rx))]
        self._commit(self._rx)
        self._rx = None
        self.uploads_completed += 1
        self._last_done = (partner, self._rx_count - 1)
        return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED), self.mission_current()]

    @staticmethod
    def _refusal(item: MissionItem) -> int | None:
        if item.mission_type != MISSION_TYPE_MISSION:
            return mavlink2.MAV_MISSION_INVALID
        if item.frame not in ACCEPTED_FRAMES:
            return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
        if item.command not in ACCEPTED_COMMANDS:
            return mavlink2.MAV_MISSION_UNSUPPORTED
        if not -900_000_000 <= item.x <= 900_000_000:
            return mavlink2.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return mavlink2.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(item.z):
            return mavlink2.MAV_MISSION_INVALID_PARAM7
        return None

    def _on_request_list(self, msg: Message, now_s: float) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != MISSION_TYPE_MISSION:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        return [mavlink2.MAVLink_mission_count_message(*partner, len(self.items), MISSION_TYPE_MISSION)]

    def _on_request(self, msg: Message, now_s: float) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != MISSION_TYPE_MISSION:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if not 0 <= msg.seq < len(self.items):
            return [_ack(*partner, mavlink2.MAV_MISSION_INVALID_SEQUENCE)]
        item = self.items[msg.seq]
        item = MissionItem(
            item.seq,
            item.frame,
            item.command,
            int(msg.seq == self.current_seq),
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
        if msg.get_type() == "MISSION_REQUEST":
            return [_legacy_item_message(item, *partner)]
        return [_item_message(item, *partner)]

    def _on_clear_all(self, msg: Message, now_s: float) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type not in (MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_ALL):
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        self._rx = None
        self._commit(())
        return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, msg.mission_type), self.mission_current()]

    def _on_set_current(self, msg: Message, now_s: float) -> list[Message]:
        self.set_current(msg.seq)
        return [self.mission_current()]

    def _on_ack(self, msg: Message, now_s: float) -> list[Message]:
        return []  # the end of a download; the server keeps no download state


_SERVER_HANDLERS: dict[str, Callable[[MissionServer, Message, float], list[Message]]] = {
    "MISSION_COUNT": MissionServer._on_count,
    "MISSION_ITEM_INT": MissionServer._on_item,
    "MISSION_ITEM": MissionServer._on_item,
    "MISSION_REQUEST_LIST": MissionServer._on_request_list,
    "MISSION_REQUEST_INT": MissionServer._on_request,
    "MISSION_REQUEST": MissionServer._on_request,
    "MISSION_CLEAR_ALL": MissionServer._on_clear_all,
    "MISSION_SET_CURRENT": MissionServer._on_set_current,
    "MISSION_ACK": MissionServer._on_ack,
}


# --------------------------------------------------------------------------------------------
# Ground side


@dataclass(frozen=True)
class TransferSettings:
    """Who talks to whom in a transfer, and how patiently."""

    own_system: int
    own_component: int
    target_system: int
    target_component: int = 1
    item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S
    retries: int = DEFAULT_RETRIES


class MissionTransfer:
    """One client-side exchange with one vehicle: start, then handle/poll until done."""

    operation = "transfer"

    def __init__(self, settings: TransferSettings) -> None:
        self.own = (settings.own_system, settings.own_component)
        self.target = (settings.target_system, settings.target_component)
        self.item_timeout_s = settings.item_timeout_s
        self.retries = settings.retries
        self.done = False
        self.error: MissionProtocolError | None = None
        self._last: list[Message] = []
        self._last_s = 0.0
        self._tries = 0

    def _from_target(self, msg: Message) -> bool:
        return msg.get_srcSystem() == self.target[0] and _addressed_to(msg, self.own[0])

    def _emit(self, msgs: list[Message], now_s: float, progress: bool = True) -> list[Message]:
        self._last, self._last_s = msgs, now_s
        if progress:
            self._tries = 0
        return msgs

    def _finish(self, error: MissionProtocolError | None = None) -> list[Message]:
        self.done, self.error = True, error
        return []

    def start(self, now_s: float) -> list[Message]:
        raise NotImplementedError

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        raise NotImplementedError

    def poll(self, now_s: float) -> list[Message]:
        """Re-send the step's last message after item_timeout_s; fail after the retries."""
        if self.done or now_s - self._last_s < self.item_timeout_s:
            return []
        if self._tries >= self.retries:
            return self._finish(
                MissionTimeoutError(
                    f"sysid {self.target[0]}: {self.operation} timed out after {self.retries} retries "
                    f"of {self.item_timeout_s * 1000:.0f} ms",
                    self.operation,
                    self.target[0],
                )
            )
        self._tries += 1
        return self._emit(self._last, now_s, progress=False)

    def _refused(self, msg: Message) -> list[Message]:
        return self._finish(MissionUploadError(msg.type, self.operation, self.target[0]))


class UploadTransfer(MissionTransfer):
    operation = "upload"

    def __init__(self, items: Sequence[MissionItem], settings: TransferSettings) -> None:
        super().__init__(settings)
        self.items = [
            MissionItem(
                i,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
                it.mission_type,
            )
            for i, it in enumerate(items)
        ]
        self._highest_sent = -1

    def start(self, now_s: float) -> list[Message]:
        return self._emit([mavlink2.MAVLink_mission_count_message(*self.target, len(self.items), 0)], now_s)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        if self.done or not self._from_target(msg):
            return []
        kind = msg.get_type()
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.mission_type == 0:
            if not 0 <= msg.seq < len(self.items):
                return []
            progress = msg.seq > self._highest_sent
            self._highest_sent = max(self._highest_sent, msg.seq)
            item = self.items[msg.seq]
            out = (
                _item_message(item, *self.target)
                if kind == "MISSION_REQUEST_INT"
                else _legacy_item_message(item, *self.target)
            )
            return self._emit([out], now_s, progress)
        if kind == "MISSION_ACK" and msg.mission_type == 0:
            if msg.type != mavlink2.MAV_MISSION_ACCEPTED:
                return self._refused(msg)
            # An ACCEPTED before our last item went out is a stale one from an earlier exchange.
            if self._highest_sent == len(self.items) - 1:
                return self._finish()
        return []


class DownloadTransfer(MissionTransfer):
    operation = "download"

    def __init__(self, settings: TransferSettings) -> None:
        super().__init__(settings)
        self.count: int | None = None
        self.items: list[MissionItem] = []

    def start(self, now_s: float) -> list[Message]:
        return self._emit([mavlink2.MAVLink_mission_request_list_message(*self.target, 0)], now_s)

    def _next(self, now_s: float) -> list[Message]:
        if len(self.items) == self.count:
            self._finish()
            return [_ack(*self.target, mavlink2.MAV_MISSION_ACCEPTED)]
        return self._emit([mavlink2.MAVLink_mission_request_int_message(*self.target, len(self.items), 0)], now_s)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        if self.done or not self._from_target(msg):
            return []
        kind = msg.get_type()
        if kind == "MISSION_COUNT" and msg.mission_type == 0 and self.count is None:
            self.count = msg.count
            return self._next(now_s)
        if kind == "MISSION_ITEM_INT" and self.count is not None and msg.mission_type == 0:
            if msg.seq == len(self.items):
                self.items.append(MissionItem.from_message(msg))
                return self._next(now_s)
            return []
        if kind == "MISSION_ACK" and msg.mission_type == 0 and msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            return self._refused(msg)
        return []


class ClearTransfer(MissionTransfer):
    operation = "clear"

    def start(self, now_s: float) -> list[Message]:
        return self._emit([mavlink2.MAVLink_mission_clear_all_message(*self.target, 0)], now_s)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        if self.done or not self._from_target(msg) or msg.get_type() != "MISSION_ACK" or msg.mission_type != 0:
            return []
        if msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            return self._refused(msg)
        return self._finish()


class SetCurrentTransfer(MissionTransfer):
    operation = "set_current"

    def __init__(self, seq: int, settings: TransferSettings) -> None:
        super().__init__(settings)
        self.seq = seq

    def start(self, now_s: float) -> list[Message]:
        return self._emit([mavlink2.MAVLink_mission_set_current_message(*self.target, self.seq)], now_s)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        if (
            not self.done
            and msg.get_srcSystem() == self.target[0]
            and msg.get_type() == "MISSION_CURRENT"
            and msg.seq == self.seq
        ):
            return self._finish()
        return []


class MissionClient:
    """Mission upload / download / clear for one vehicle (sysid `target_system`) over `link`.

    `on_message(msg)` (optional) sees every message the blocking calls receive, in addition
    to the Link's own `on_receive` hook.
    """

    def __init__(
        self,
        link: Link,
        target_system: int,
        target_component: int = 1,
        *,
        item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        on_message: Callable[[Message], None] | None = None,
    ) -> None:
        self.link = link
        self.target_system = target_system
        self.target_component = target_component
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.on_message = on_message

    def settings(self) -> TransferSettings:
        return TransferSettings(
            self.link.source_system,
            self.link.codec.srcComponent,
            self.target_system,
            self.target_component,
            self.item_timeout_s,
            self.retries,
        )

    def begin_upload(self, items: Sequence[MissionItem]) -> UploadTransfer:
        return UploadTransfer(items, self.settings())

    def begin_download(self) -> DownloadTransfer:
        return DownloadTransfer(self.settings())

    def begin_clear(self) -> ClearTransfer:
        return ClearTransfer(self.settings())

    def send_all(self, msgs: Sequence[Message]) -> None:
        for msg in msgs:
            self.link.send(msg)

    def begin_set_current(self, seq: int) -> SetCurrentTransfer:
        return SetCurrentTransfer(seq, self.settings())

    def run(self, transfer: MissionTransfer) -> None:
        """Drive one transfer to its end; raises its error."""
        _run_all([(self, transfer)])
        if transfer.error is not None:
            raise transfer.error

    def upload(self, items: Sequence[MissionItem], *, verify: bool = True) -> None:
        """Upload `items` (seq renumbered 0..n-1); with verify, read them back and compare."""
        transfer = self.begin_upload(items)
        self.run(transfer)
        if verify:
            self.verify(transfer.items)

    def verify(self, items: Sequence[MissionItem]) -> None:
        held = self.download()
        if len(held) != len(items) or not all(a.same_as(b) for a, b in zip(held, items)):
            raise MissionVerifyError(
                f"sysid {self.target_system}: the vehicle holds {len(held)} items that differ from the "
                f"{len(items)} uploaded",
                "verify",
                self.target_system,
            )

    def download(self) -> list[MissionItem]:
        transfer = self.begin_download()
        self.run(transfer)
        return transfer.items

    def clear(self) -> None:
        self.run(self.begin_clear())

    def set_current(self, seq: int) -> None:
        self.run(self.begin_set_current(seq))


def _run_all(jobs: Sequence[tuple[MissionClient, MissionTransfer]]) -> None:
    now = time.monotonic()
    for client, transfer in jobs:
        client.send_all(transfer.start(now))
    while not all(transfer.done for _, transfer in jobs):
        links = [client.link for client, transfer in jobs if not transfer.done]
        select.select(links, [], [], 0.02)
        now = time.monotonic()
        for client, transfer in jobs:
            for msg in client.link.poll():
                if client.on_message is not None:
                    client.on_message(msg)
                client.send_all(transfer.handle(msg, now))
            client.send_all(transfer.poll(now))


def upload_missions(
    jobs: Mapping[MissionClient, Sequence[MissionItem]], *, verify: bool = True
) -> dict[int, MissionProtocolError | None]:
    """Upload to many vehicles concurrently -> {sysid: None or the error}; never raises for one."""
    uploads = [(client, client.begin_upload(items)) for client, items in jobs.items()]
    _run_all(uploads)
    results: dict[int, MissionProtocolError | None] = {}
    for client, transfer in uploads:
        results[client.target_system] = transfer.error
    if verify:
        checks = [(client, client.begin_download()) for client, t in uploads if t.error is None]
        _run_all(checks)
        for (client, download), (_, upload) in zip(checks, [u for u in uploads if u[1].error is None]):
            if download.error is not None:
                results[client.target_system] = download.error
            elif len(download.items) != len(upload.items) or not all(
                a.same_as(b) for a, b in zip(download.items, upload.items)
            ):
                results[client.target_system] = MissionVerifyError(
                    f"sysid {client.target_system}: the vehicle holds a different mission",
                    "verify",
                    client.target_system,
                )
    return results
