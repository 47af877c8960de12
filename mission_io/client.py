"""The ground side of the MAVLink mission protocol: transfers, `MissionClient`, `upload_missions`.

Each transfer is a sans-IO state machine for one exchange with one vehicle: `start(now_s)`, then
`handle(msg, now_s)` for every received message and `poll(now_s)` for the timers; each returns
the messages to send. When `done`, `error` is None or the `MissionProtocolError`. Time is wall
time in seconds, on the caller's clock (the blocking helpers use `time.monotonic()`).

Client, for the planner daemon (one `Link` and one `MissionClient` per vehicle)::

    link = Link("udpout:127.0.0.1:14560", on_receive=record, on_send=record)
    client = MissionClient(link, target_system=1)
    client.upload(path_to_items(cells, georef))   # raises MissionUploadError / MissionTimeoutError / ...
    items = client.download(); client.clear(); client.set_current(3)

The blocking calls pump the link: every message that arrives meanwhile, telemetry included,
goes through the Link's `on_receive` hook and the optional `on_message` callback, so nothing is
swallowed. Code with its own receive loop uses the transfers directly: `client.begin_upload(items)`
returns an `UploadTransfer`; send what `transfer.start(now)`, `transfer.handle(msg, now)` and
`transfer.poll(now)` return (`client.send_all`) until `transfer.done`. `transfer.retries` counts
the re-sends; `transfer.verified_by_download` says the final ACK was lost and the mission was
read back instead; `transfer.ready_at_s` / `client.ready_at_s` say when the next upload may start.

Rules (mavlink.io "Mission Protocol"; docs/design/mission-protocol.md):
- Timeouts and retries: each step waits `item_timeout_s` (default 1500 ms) for its answer, then
  re-sends its last message, up to `retries` times (default 5), counted in `transfer.retries`.
  Duplicates are idempotent on both sides.
- Giving up: an upload or download whose retries are exhausted sends MISSION_ACK
  MAV_MISSION_OPERATION_CANCELLED (returned by `poll`), records `cancelled_at_s`, and is done
  with `MissionTimeoutError`. `cancel(now_s)` does the same on the caller's demand.
- Waiting out the vehicle: after a cancelled upload (or MAV_MISSION_DENIED, the vehicle busy with
  another transfer) the vehicle may keep its own transfer open until its timeout (MAVSDK's
  MissionRawServer ignores a MISSION_COUNT meanwhile), so the next upload must not start before
  `ready_at_s` = end + `vehicle_timeout_s` (default item_timeout_s * (retries + 1); after any
  other end, end + `settle_s`, default 0: see `TransferSettings`). Transfers
  begun by `MissionClient.begin_upload` hold back their MISSION_COUNT until `client.ready_at_s`
  by themselves (`start` then returns nothing, and `poll` sends the count when the time comes).
- No splicing: an upload answers only the requests that belong to it. The first it answers must
  be for seq 0, and a request for seq k only if k <= highest answered + 1 (a vehicle asks in
  order; a request beyond that is stale, from another transfer). Requests from another sysid, or
  for another mission_type, are ignored.
- Upload result: MISSION_ACK ACCEPTED after the last item was sent is success; an ACCEPTED that
  arrives earlier is stale and ignored. Any other ACK ends the upload with `MissionUploadError`
  (`.result`; MAV_MISSION_DENIED = busy, try later).
- Lost final ACK: when the last item has been sent and no ACK comes after the retries, the
  upload does not fail but reads the mission back (MISSION_REQUEST_LIST -> MISSION_COUNT ->
  MISSION_REQUEST_INT ..., with its own retries, ended with MISSION_ACK ACCEPTED) and compares it
  with what it sent (`MissionItem.same_as`): equal -> success, `verified_by_download = True`;
  different -> `MissionVerifyError` (and a cancel, in case the vehicle still holds the upload
  open). A late ACCEPTED during the read-back is success as well. A read-back that times out
  (it sent its cancel) is started again, up to `read_attempts` downloads (default 3), each an
  operation of its own with the spec's at most 5 retries: at 30 % loss each way one download of
  10 items at 0.25 s steps times out about one time in five although the vehicle holds the
  mission (MAVSDK 4.1 sends its final ACK once and never again).
- Mission types: a transfer moves one mission_type (0 MISSION, 1 FENCE; mavlink.io's transfer is
  the same for each), and every MISSION_COUNT / MISSION_REQUEST_LIST / MISSION_REQUEST_INT /
  MISSION_ITEM_INT / MISSION_ACK / MISSION_CLEAR_ALL it sends carries it; an upload takes its
  items' own `mission_type` (all must share one; an empty upload takes `mission_type=`), a
  download or clear the `mission_type` it is given. Messages of another mission_type are ignored.
- Download: requests each item in order, ignores duplicates and out-of-order items (the timer
  re-requests), ends with MISSION_ACK ACCEPTED; a count of 0 is done at once (with the ACK); a
  MISSION_COUNT after the first is stale and ignored.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from decsmu_base.text import plural
from mission_io.errors import MissionIoError
from mission_io.link import Link, mavlink2
from mission_io.missions import MissionItem, renumbered, same_mission
from mission_io.protocol import (
    DEFAULT_ITEM_TIMEOUT_S,
    DEFAULT_RETRIES,
    MISSION_TYPE_MISSION,
    Message,
    MissionProtocolError,
    MissionTimeoutError,
    MissionUploadError,
    MissionVerifyError,
    _ack,
    _addressed_to,
    _item_message,
    check_item_timeout_s,
)

__all__ = [
    "ClearTransfer",
    "DownloadTransfer",
    "MAX_READ_TIMEOUT_S",
    "MissionClient",
    "MissionTransfer",
    "SetCurrentTransfer",
    "TransferSettings",
    "UploadTransfer",
    "upload_missions",
]

MAX_READ_TIMEOUT_S = 0.25  # a download's step timeout is at most this (TransferSettings.read_timeout_s)
_REQUESTS = ("MISSION_REQUEST_INT", "MISSION_REQUEST")
_ITEMS = ("MISSION_ITEM_INT", "MISSION_ITEM")


@dataclass(frozen=True)
class TransferSettings:
    """Who talks to whom in a transfer, and how patiently (seconds of wall time).

    `vehicle_timeout_s`: how long the vehicle may keep a transfer open after it heard from us
    last; None -> item_timeout_s * (retries + 1), the spec's defaults on the vehicle side.
    `settle_s`: a pause after every transfer before the next upload, for links that hold
    messages back: MISSION_ITEM_INT and MISSION_ACK carry no transfer id, so a copy of the last
    upload's item or ACK that arrives late can be taken for the next upload's. 0 (default) suits
    links whose reordering is short against the protocol's steps; set it to the longest delay.
    `read_timeout_s`: the step timeout of downloads (and of the read-back after a lost final
    ACK); None -> min(item_timeout_s, 0.25 s). A download is idempotent, so a short step costs
    at most a duplicate; and vehicles serve one only briefly (MAVSDK 4.1's MissionRawServer stops
    answering 2.5 s after its last send: at the spec's 1.5 s a read-back gets one retry).
    `read_attempts`: downloads tried, one after the other, to read back a mission whose final ACK
    was lost, before the upload fails (each with its own `retries`).
    """

    own_system: int
    own_component: int
    target_system: int
    target_component: int = 1
    item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S
    retries: int = DEFAULT_RETRIES
    vehicle_timeout_s: float | None = None
    settle_s: float = 0.0
    read_timeout_s: float | None = None
    read_attempts: int = 3

    def __post_init__(self) -> None:
        check_item_timeout_s(self.item_timeout_s)
        if self.read_timeout_s is not None:
            check_item_timeout_s(self.read_timeout_s, "read_timeout_s")
        if self.vehicle_timeout_s is None:
            object.__setattr__(self, "vehicle_timeout_s", self.item_timeout_s * (self.retries + 1))
        if self.read_timeout_s is None:
            object.__setattr__(self, "read_timeout_s", min(self.item_timeout_s, MAX_READ_TIMEOUT_S))


class MissionTransfer:
    """One client-side exchange with one vehicle: start, then handle/poll until done.

    `retries`: re-sends so far. `started_s`, `finished_at_s`, `cancelled_at_s` (we sent
    OPERATION_CANCELLED): times, or None. `ready_at_s`: None while running, then the time after
    which a new upload to this vehicle may start. `on_done(transfer)` is called once, at the end.
    """

    operation = "transfer"
    cancel_on_give_up = False  # uploads and downloads leave state on the vehicle: cancel it

    def __init__(
        self, settings: TransferSettings, *, not_before_s: float = 0.0, mission_type: int = MISSION_TYPE_MISSION
    ) -> None:
        self.settings = settings
        self.mission_type = mission_type  # what every mission message of this transfer carries
        self.own = (settings.own_system, settings.own_component)
        self.target = (settings.target_system, settings.target_component)
        self.item_timeout_s = settings.item_timeout_s
        self.max_retries = settings.retries
        self.vehicle_timeout_s = float(settings.vehicle_timeout_s or 0.0)
        self.settle_s = settings.settle_s
        self.not_before_s = not_before_s
        self.done = False
        self.error: MissionProtocolError | None = None
        self.started_s: float | None = None
        self.finished_at_s: float | None = None
        self.cancelled_at_s: float | None = None
        self.on_done: Callable[[MissionTransfer], None] | None = None
        self._vehicle_busy = False
        self._start_requested = False
        self._resends = 0
        self._last: list[Message] = []
        self._last_s = 0.0
        self._tries = 0

    # -- state ---------------------------------------------------------------------------------

    @property
    def retries(self) -> int:
        """Messages re-sent after a timeout so far."""
        return self._resends

    @property
    def started(self) -> bool:
        return self.started_s is not None

    @property
    def waiting(self) -> bool:
        """Started by the caller, but holding its first message back until `not_before_s`."""
        return self._start_requested and not self.started and not self.done

    @property
    def ready_at_s(self) -> float | None:
        if self.finished_at_s is None:
            return None
        if self.cancelled_at_s is not None or self._vehicle_busy:
            return self.finished_at_s + max(self.vehicle_timeout_s, self.settle_s)
        return self.finished_at_s + self.settle_s

    # -- entry points --------------------------------------------------------------------------

    def start(self, now_s: float) -> list[Message]:
        """The first message; nothing (yet) before `not_before_s`: then `poll` sends it."""
        if self.done or self.started:
            return []
        self._start_requested = True
        if now_s < self.not_before_s:
            return []
        self.started_s = now_s
        return self._emit(self._begin(now_s), now_s)

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        if self.done or not self.started or not self._from_target(msg):
            return []
        return self._handle(msg, now_s)

    def poll(self, now_s: float) -> list[Message]:
        """Send a held-back start; re-send the step's last message after item_timeout_s; give up after the retries."""
        if self.done:
            return []
        if not self.started:
            return self.start(now_s) if self._start_requested else []
        if now_s - self._last_s < self.item_timeout_s:
            return []
        if self._tries >= self.max_retries:
            return self._give_up(now_s)
        self._tries += 1
        self._resends += 1
        self._last_s = now_s
        return list(self._last)

    def cancel(self, now_s: float) -> list[Message]:
        """End the transfer now, on the caller's demand: the MISSION_ACK(OPERATION_CANCELLED) to send."""
        if self.done:
            return []
        error = MissionProtocolError(
            f"sysid {self.target[0]}: {self.operation} cancelled", self.operation, self.target[0]
        )
        if not self.started:
            self._finish(now_s, error)
            return []
        return self._cancel(now_s, error)

    # -- for subclasses ------------------------------------------------------------------------

    def _begin(self, now_s: float) -> list[Message]:
        raise NotImplementedError

    def _handle(self, msg: Message, now_s: float) -> list[Message]:
        raise NotImplementedError

    def _from_target(self, msg: Message) -> bool:
        return msg.get_srcSystem() == self.target[0] and _addressed_to(msg, self.own[0])

    def _emit(self, msgs: list[Message], now_s: float) -> list[Message]:
        """Send the next step (progress): its timer and retries start afresh."""
        self._last, self._last_s, self._tries = msgs, now_s, 0
        return msgs

    def _finish(self, now_s: float, error: MissionProtocolError | None = None) -> None:
        self.done, self.error, self.finished_at_s = True, error, now_s
        if self.on_done is not None:
            self.on_done(self)

    def _cancel(self, now_s: float, error: MissionProtocolError) -> list[Message]:
        self.cancelled_at_s = now_s
        self._finish(now_s, error)
        return [_ack(*self.target, mavlink2.MAV_MISSION_OPERATION_CANCELLED, self.mission_type)]

    def _timeout_error(self) -> MissionTimeoutError:
        return MissionTimeoutError(
            f"sysid {self.target[0]}: {self.operation} timed out after {plural(self.max_retries, 'retry')} "
            f"of {self.item_timeout_s * 1000:.0f} ms",
            self.operation,
            self.target[0],
        )

    def _give_up(self, now_s: float) -> list[Message]:
        if self.cancel_on_give_up:
            return self._cancel(now_s, self._timeout_error())
        self._finish(now_s, self._timeout_error())
        return []

    def _refused(self, msg: Message, now_s: float) -> list[Message]:
        self._vehicle_busy = msg.type == mavlink2.MAV_MISSION_DENIED
        self._finish(now_s, MissionUploadError(msg.type, self.operation, self.target[0]))
        return []


class DownloadTransfer(MissionTransfer):
    """Read the vehicle's mission: `items` when done (and `count`, what the vehicle announced)."""

    operation = "download"
    cancel_on_give_up = True

    def __init__(
        self, settings: TransferSettings, *, not_before_s: float = 0.0, mission_type: int = MISSION_TYPE_MISSION
    ) -> None:
        super().__init__(settings, not_before_s=not_before_s, mission_type=mission_type)
        self.item_timeout_s = float(settings.read_timeout_s)  # see TransferSettings
        self.count: int | None = None
        self.items: list[MissionItem] = []

    def drop(self, now_s: float) -> list[Message]:
        """End the download now, with no wait for the next upload: the MISSION_ACK(OPERATION_CANCELLED)
        that ends the vehicle's side (it sends items; its mission stays as it was). `cancel` (for an
        upload, whose vehicle may still be mid-transfer) holds the next upload for the vehicle's timeout."""
        if self.done:
            return []
        self._finish(
            now_s, MissionProtocolError(f"sysid {self.target[0]}: download dropped", self.operation, self.target[0])
        )
        cancel = _ack(*self.target, mavlink2.MAV_MISSION_OPERATION_CANCELLED, self.mission_type)
        return [cancel] if self.started else []

    def _begin(self, now_s: float) -> list[Message]:
        return [mavlink2.MAVLink_mission_request_list_message(*self.target, self.mission_type)]

    def _next(self, now_s: float) -> list[Message]:
        if len(self.items) == self.count:
            self._finish(now_s)
            return [_ack(*self.target, mavlink2.MAV_MISSION_ACCEPTED, self.mission_type)]
        return self._emit(
            [mavlink2.MAVLink_mission_request_int_message(*self.target, len(self.items), self.mission_type)],
            now_s,
        )

    def _handle(self, msg: Message, now_s: float) -> list[Message]:
        kind = msg.get_type()
        if getattr(msg, "mission_type", MISSION_TYPE_MISSION) != self.mission_type:
            return []
        if kind == "MISSION_COUNT":
            if self.count is not None:
                return []  # a stale or duplicated count
            self.count = msg.count
            return self._next(now_s)
        if kind in _ITEMS:
            if self.count is None or msg.seq != len(self.items):
                return []  # duplicate or out of order: the timer asks again
            self.items.append(MissionItem.from_message(msg))
            return self._next(now_s)
        if kind == "MISSION_ACK" and msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            return self._refused(msg, now_s)
        return []


class UploadTransfer(MissionTransfer):
    """Upload `items` (renumbered seq 0..n-1); see the module docstring for the rules.

    `highest_sent`: the highest seq answered so far (-1: none). `verifying`: the final ACK was
    lost and the mission is being read back; `verified_by_download`: that read-back matched.
    """

    operation = "upload"
    cancel_on_give_up = True

    def __init__(
        self,
        items: Sequence[MissionItem],
        settings: TransferSettings,
        *,
        not_before_s: float = 0.0,
        mission_type: int | None = None,
    ) -> None:
        super().__init__(settings, not_before_s=not_before_s, mission_type=_items_type(items, mission_type))
        self.items = renumbered(items)
        self.highest_sent = -1
        self.verified_by_download = False
        self.read_attempts = 0  # read-backs started (the final ACK was lost)
        self._verify: DownloadTransfer | None = None
        self._verify_resends = 0  # of the read-backs that timed out
        self._out_of_sequence_s: float | None = None  # a MISSION_ACK(INVALID_SEQUENCE) came then

    @property
    def retries(self) -> int:
        return self._resends + self._verify_resends + (self._verify.retries if self._verify is not None else 0)

    @property
    def verifying(self) -> bool:
        return self._verify is not None and not self.done

    @property
    def _all_sent(self) -> bool:
        return self.highest_sent == len(self.items) - 1

    def _begin(self, now_s: float) -> list[Message]:
        return [mavlink2.MAVLink_mission_count_message(*self.target, len(self.items), self.mission_type)]

    def poll(self, now_s: float) -> list[Message]:
        if (
            self._out_of_sequence_s is not None
            and not self.done
            and now_s - self._out_of_sequence_s >= self.item_timeout_s
        ):
            # It said "out of sequence" and has asked for nothing since: it ended the upload.
            self._finish(
                now_s, MissionUploadError(mavlink2.MAV_MISSION_INVALID_SEQUENCE, self.operation, self.target[0])
            )
            return []
        if self._verify is None or self.done:
            return super().poll(now_s)
        return self._verify_step(self._verify.poll(now_s), now_s)

    def _handle(self, msg: Message, now_s: float) -> list[Message]:
        kind = msg.get_type()
        if kind in _REQUESTS:
            return self._on_request(msg, now_s)
        if kind == "MISSION_ACK":
            if msg.mission_type != self.mission_type:
                return []
            if self._verify is not None:
                if msg.type == mavlink2.MAV_MISSION_ACCEPTED:  # the final ACK after all: done
                    return self._verified_late(now_s)
                return []  # the read-back decides
            if msg.type == mavlink2.MAV_MISSION_INVALID_SEQUENCE:
                # Our answer to a request it had repeated reached it after it moved on: ArduPilot says
                # so and goes on asking. Ended only if no request follows within the item timeout.
                self._out_of_sequence_s = now_s
                return []
            if msg.type != mavlink2.MAV_MISSION_ACCEPTED:
                return self._refused(msg, now_s)
            if self._all_sent:  # an ACCEPTED before our last item went out is stale
                self._finish(now_s)
            return []
        if self._verify is not None:
            return self._verify_step(self._verify.handle(msg, now_s), now_s)
        return []

    def _on_request(self, msg: Message, now_s: float) -> list[Message]:
        seq = msg.seq
        if msg.mission_type != self.mission_type or not 0 <= seq < len(self.items):
            return []
        if seq > self.highest_sent + 1:
            return []  # not ours: a vehicle asks in order, from 0
        self._out_of_sequence_s = None  # it goes on: an INVALID_SEQUENCE before was about a duplicate
        item = self.items[seq]
        # A legacy MISSION_REQUEST is answered with MISSION_ITEM_INT too: MISSION_ITEM is deprecated
        # (mavlink/mavlink#1389: "a GCS receiving non-_INT requests always responds with _INT"), and its
        # float32 degrees would move a waypoint by up to a metre (ArduPilot asks for fence items so and
        # warns "GCS should send MISSION_ITEM_INT").
        out = [_item_message(item, *self.target)]
        if seq > self.highest_sent:
            self.highest_sent = seq
            return self._emit(out, now_s)
        return out  # a repeated request: answered, but it is no progress

    def _give_up(self, now_s: float) -> list[Message]:
        if self._all_sent:  # every item went out, the final ACK never came: read the mission back
            return self._read_back(now_s)
        return super()._give_up(now_s)

    def _read_back(self, now_s: float) -> list[Message]:
        if self._verify is not None:
            self._verify_resends += self._verify.retries
        self._verify = DownloadTransfer(self.settings, mission_type=self.mission_type)
        self.read_attempts += 1
        return self._verify.start(now_s)

    def _verify_step(self, out: list[Message], now_s: float) -> list[Message]:
        verify = self._verify
        assert verify is not None
        if not verify.done:
            return out
        if verify.error is not None:  # its own retries are spent: it sent the cancel
            if isinstance(verify.error, MissionTimeoutError) and self.read_attempts < self.settings.read_attempts:
                return out + self._read_back(now_s)  # a new download, from its MISSION_REQUEST_LIST
            self.cancelled_at_s = verify.cancelled_at_s
            self._finish(
                now_s,
                MissionTimeoutError(
                    f"sysid {self.target[0]}: upload: no final ACK, and {plural(self.read_attempts, 'read-back')} "
                    f"timed out ({plural(self.max_retries, 'retry')} of {verify.item_timeout_s * 1000:.0f} ms each)",
                    self.operation,
                    self.target[0],
                ),
            )
            return out
        if same_mission(verify.items, self.items):
            self.verified_by_download = True
            self._finish(now_s)
            return out
        error = MissionVerifyError(
            f"sysid {self.target[0]}: upload: no final ACK, and the vehicle holds {plural(len(verify.items), 'item')} "
            f"that differ from the {len(self.items)} uploaded",
            "verify",
            self.target[0],
        )
        return out + self._cancel(now_s, error)  # in case the vehicle still holds our upload open

    def _verified_late(self, now_s: float) -> list[Message]:
        verify = self._verify
        assert verify is not None
        self._finish(now_s)
        if verify.count is not None:  # the vehicle may hold a download open: end it
            return [_ack(*self.target, mavlink2.MAV_MISSION_OPERATION_CANCELLED, self.mission_type)]
        return []


class ClearTransfer(MissionTransfer):
    operation = "clear"

    def _begin(self, now_s: float) -> list[Message]:
        return [mavlink2.MAVLink_mission_clear_all_message(*self.target, self.mission_type)]

    def _handle(self, msg: Message, now_s: float) -> list[Message]:
        if msg.get_type() != "MISSION_ACK" or msg.mission_type != self.mission_type:
            return []
        if msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            return self._refused(msg, now_s)
        self._finish(now_s)
        return []


class SetCurrentTransfer(MissionTransfer):
    operation = "set_current"

    def __init__(self, seq: int, settings: TransferSettings, *, not_before_s: float = 0.0) -> None:
        super().__init__(settings, not_before_s=not_before_s)
        self.seq = seq

    def _begin(self, now_s: float) -> list[Message]:
        return [mavlink2.MAVLink_mission_set_current_message(*self.target, self.seq)]

    def _from_target(self, msg: Message) -> bool:
        return msg.get_srcSystem() == self.target[0]  # MISSION_CURRENT is broadcast

    def _handle(self, msg: Message, now_s: float) -> list[Message]:
        if msg.get_type() == "MISSION_CURRENT" and msg.seq == self.seq:
            self._finish(now_s)
        return []


class MissionClient:
    """Mission upload / download / clear for one vehicle (sysid `target_system`) over `link`.

    `on_message(msg)` (optional) sees every message the blocking calls receive, in addition
    to the Link's own `on_receive` hook. `ready_at_s` (time.monotonic() seconds, or whatever
    clock the caller drives its transfers with) is when the next upload may start; uploads
    begun here wait for it by themselves.
    """

    def __init__(
        self,
        link: Link,
        target_system: int,
        target_component: int = 1,
        *,
        item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        vehicle_timeout_s: float | None = None,
        settle_s: float = 0.0,
        on_message: Callable[[Message], None] | None = None,
    ) -> None:
        self.link = link
        self.target_system = target_system
        self.target_component = target_component
        self.item_timeout_s = check_item_timeout_s(item_timeout_s)
        self.retries = retries
        self.vehicle_timeout_s = vehicle_timeout_s
        self.settle_s = settle_s
        self.on_message = on_message
        self._ready_at_s = 0.0

    @property
    def ready_at_s(self) -> float:
        """The time after which a new upload may start (0.0: any time)."""
        return self._ready_at_s

    def settings(self) -> TransferSettings:
        return TransferSettings(
            self.link.source_system,
            self.link.codec.srcComponent,
            self.target_system,
            self.target_component,
            self.item_timeout_s,
            self.retries,
            self.vehicle_timeout_s,
            self.settle_s,
        )

    def _track(self, transfer: MissionTransfer) -> None:
        transfer.on_done = self._transfer_done

    def _transfer_done(self, transfer: MissionTransfer) -> None:
        if transfer.ready_at_s is not None:
            self._ready_at_s = max(self._ready_at_s, transfer.ready_at_s)

    def begin_upload(
        self, items: Sequence[MissionItem], *, not_before_s: float | None = None, mission_type: int | None = None
    ) -> UploadTransfer:
        """An upload that holds its MISSION_COUNT back until `not_before_s` (default `ready_at_s`).
        Its mission_type is the items' own (all must share one: MissionIoError otherwise); an empty
        upload (a clear) takes `mission_type` (default 0, MISSION)."""
        transfer = UploadTransfer(
            items,
            self.settings(),
            not_before_s=self._ready_at_s if not_before_s is None else not_before_s,
            mission_type=mission_type,
        )
        self._track(transfer)
        return transfer

    def begin_download(self, mission_type: int = MISSION_TYPE_MISSION) -> DownloadTransfer:
        transfer = DownloadTransfer(self.settings(), mission_type=mission_type)
        self._track(transfer)
        return transfer

    def begin_clear(self, mission_type: int = MISSION_TYPE_MISSION) -> ClearTransfer:
        transfer = ClearTransfer(self.settings(), mission_type=mission_type)
        self._track(transfer)
        return transfer

    def begin_set_current(self, seq: int) -> SetCurrentTransfer:
        transfer = SetCurrentTransfer(seq, self.settings())
        self._track(transfer)
        return transfer

    def send_all(self, msgs: Sequence[Message]) -> None:
        for msg in msgs:
            self.link.send(msg)

    def run(self, transfer: MissionTransfer) -> None:
        """Drive one transfer to its end; raises its error."""
        _run_all([(self, transfer)])
        if transfer.error is not None:
            raise transfer.error

    def upload(
        self, items: Sequence[MissionItem], *, verify: bool = True, mission_type: int | None = None
    ) -> UploadTransfer:
        """Upload `items` (seq renumbered 0..n-1; their mission_type, or `mission_type` for an empty
        upload), first waiting out `ready_at_s`; with verify, read them back and compare (unless the
        upload already did). Returns the finished transfer."""
        transfer = self.begin_upload(items, mission_type=mission_type)
        self.run(transfer)
        if verify and not transfer.verified_by_download:
            self.verify(transfer.items, transfer.mission_type)
        return transfer

    def verify(self, items: Sequence[MissionItem], mission_type: int | None = None) -> None:
        held = self.download(_items_type(items, mission_type))
        if not same_mission(held, items):
            raise MissionVerifyError(
                f"sysid {self.target_system}: the vehicle holds {plural(len(held), 'item')} that differ from the "
                f"{len(items)} uploaded",
                "verify",
                self.target_system,
            )

    def download(self, mission_type: int = MISSION_TYPE_MISSION) -> list[MissionItem]:
        transfer = self.begin_download(mission_type)
        self.run(transfer)
        return transfer.items

    def clear(self, mission_type: int = MISSION_TYPE_MISSION) -> None:
        self.run(self.begin_clear(mission_type))

    def set_current(self, seq: int) -> None:
        self.run(self.begin_set_current(seq))


def _items_type(items: Sequence[MissionItem], mission_type: int | None) -> int:
    """The one mission_type of `items` (MissionIoError if they mix types or contradict
    `mission_type`); `mission_type` (default MISSION) when there are none."""
    types = {item.mission_type for item in items}
    if mission_type is not None:
        types.add(mission_type)
    if len(types) > 1:
        raise MissionIoError(f"one transfer moves one mission_type, these items have {sorted(types)}")
    return types.pop() if types else MISSION_TYPE_MISSION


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
    results: dict[int, MissionProtocolError | None] = {
        client.target_system: transfer.error for client, transfer in uploads
    }
    if verify:
        to_check = [(client, t) for client, t in uploads if t.error is None and not t.verified_by_download]
        checks = [(client, client.begin_download(t.mission_type)) for client, t in to_check]
        _run_all(checks)
        for (client, download), (_, upload) in zip(checks, to_check):
            if download.error is not None:
                results[client.target_system] = download.error
            elif not same_mission(download.items, upload.items):
                results[client.target_system] = MissionVerifyError(
                    f"sysid {client.target_system}: the vehicle holds a different mission",
                    "verify",
                    client.target_system,
                )
    return results
