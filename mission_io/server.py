"""The vehicle side of the MAVLink mission protocol: `MissionServer`, run inside `sim_vehicle`.

A sans-IO state machine: `handle(msg, now_s)` takes one received message and returns the
replies, `poll(now_s)` runs the timers; time is wall time in seconds (a ground station's
timeouts run on the wall clock, whatever the simulation speed). `handle(msg, now_s, source)`
also takes where the message came from (any hashable: the vehicle passes its UDP address), so a
transfer partner is (source, sysid, compid): a second sender that uses the same sysid/compid
from another address is another ground station, not the partner. Who may write at all (only
the vehicle's owner, say) is the caller's policy, not the server's. Rules, per mavlink.io
"Mission Protocol":

Upload (MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) -> MISSION_ITEM_INT ... -> MISSION_ACK)
- The new mission replaces the active one atomically when its last item arrives (current seq
  becomes 0, `version` increments); until then the active mission keeps flying, and an upload
  that does not complete leaves it untouched.
- Items must come in order: an item with another seq (duplicate, out of order, stale) is dropped
  and the expected seq requested again at once. An item from another ground station is ignored.
- A stalled upload re-requests the expected item every `item_timeout_s`, `retries` times, then
  sends MAV_MISSION_OPERATION_CANCELLED and goes idle. Only progress (an expected item) restarts
  that timer, so an open upload ends at most (retries + 1) * item_timeout_s after its last item.
- A MISSION_ACK other than ACCEPTED from the upload partner (in particular the ground station's
  MAV_MISSION_OPERATION_CANCELLED) ends the upload at once: idle, no further requests.
- A MISSION_COUNT from the upload partner always restarts the upload from item 0, also with the
  same count (resuming would splice two missions when a ground station restarts with a mission
  of the same length). A MISSION_COUNT from another ground station (another sysid/compid, or the
  same from another source) during an upload gets MAV_MISSION_DENIED; the running upload is
  unaffected. `cancel_upload()` lets the caller end an upload (OPERATION_CANCELLED to its partner).
- MISSION_COUNT 0 clears the mission (ACK ACCEPTED); a count above `max_items` gets
  MAV_MISSION_NO_SPACE.
- Items: frames 0, 3, 6 (GLOBAL, GLOBAL_RELATIVE_ALT, GLOBAL_RELATIVE_ALT_INT) and commands 16
  (NAV_WAYPOINT) and 17 (NAV_LOITER_UNLIM); otherwise MAV_MISSION_UNSUPPORTED_FRAME or
  MAV_MISSION_UNSUPPORTED; latitude/longitude out of range MAV_MISSION_INVALID_PARAM5_X /
  PARAM6_Y, a non-finite altitude PARAM7. An error ACK ends the upload; the active mission stays.
- The final ACK lost: the partner re-sending the last item after completion is answered with
  ACK ACCEPTED again.

Download is stateless: MISSION_REQUEST_LIST -> MISSION_COUNT; each MISSION_REQUEST_INT
(MISSION_REQUEST: legacy float MISSION_ITEM) -> that item, `current` set on the item being
flown; a seq out of range -> MAV_MISSION_INVALID_SEQUENCE. The ground station's final ACK needs
no answer.

Other operations
- MISSION_CLEAR_ALL (mission_type MISSION or ALL) clears the mission and ends an open upload:
  ACK ACCEPTED and MISSION_CURRENT.
- MISSION_SET_CURRENT: in range -> current item set, MISSION_CURRENT; out of range -> current item
  kept, MISSION_CURRENT (unchanged) and a STATUSTEXT (MAV_SEVERITY_WARNING) saying why.
  `set_current_command(seq)` is the same for MAV_CMD_DO_SET_MISSION_CURRENT:
  (MAV_RESULT_ACCEPTED, [MISSION_CURRENT]) or (MAV_RESULT_FAILED, [STATUSTEXT]).
- MISSION_CURRENT: total = number of items, UINT16_MAX when there is no mission.
- Mission types other than MISSION (fence 1, rally 2) get MAV_MISSION_UNSUPPORTED, with that
  mission_type in the ACK, unless the server is made with `fence=True`: then fence uploads,
  downloads and clears work as the mission's (the same rules, every message carrying
  mission_type 1) on a store of their own, `fence` (and `fence_version`); the mission is never
  touched by them. Fence items: commands 5001-5004 (polygon vertex inclusion / exclusion, circle
  inclusion / exclusion), frames 0, 3, 6; a circle radius (param1) not > 0 gets
  MAV_MISSION_INVALID_PARAM1 at that item, and polygons whose vertex counts (param1) do not match
  their runs of consecutive vertices get MAV_MISSION_INVALID after the last item (the old fence
  stays). One upload is open at a time, of either type. MISSION_CLEAR_ALL of type ALL clears both.
  Rally (2) stays MAV_MISSION_UNSUPPORTED.
- ArduPilot conventions (`home_item`, `keep_current`; sim_vehicle --conventions ardupilot): item
  0 is the vehicle's home: an uploaded item 0 is replaced by `home_item()` (a download returns
  it), the first item flown is 1 (a set-current to 0 goes to 1); an upload keeps the current seq
  (at least 1) instead of restarting at item 0, as ArduPlane does while flying.
- Messages addressed to another system or component (target not ours and not 0) are ignored.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import replace

from mission_io.link import mavlink2
from mission_io.missions import (
    FENCE_CIRCLE_COMMANDS,
    FENCE_POLYGON_COMMANDS,
    MISSION_TYPE_FENCE,
    MissionItem,
    fence_problem,
)
from mission_io.protocol import (
    ACCEPTED_COMMANDS,
    ACCEPTED_FRAMES,
    DEFAULT_ITEM_TIMEOUT_S,
    DEFAULT_RETRIES,
    MISSION_TYPE_MISSION,
    Message,
    _ack,
    _addressed_to,
    _item_message,
    _legacy_item_message,
    _statustext,
    check_item_timeout_s,
)

__all__ = ["MissionServer"]

NO_MISSION_TOTAL = 65535  # MISSION_CURRENT.total when no mission is present (0 means "not supported")

Partner = tuple[int, int]  # (sysid, compid) a reply is addressed to


class MissionServer:
    """The vehicle's mission store and protocol state machine (rules: the module docstring).

    `items` is the active mission, `current_seq` the item being flown, `version` increments
    whenever the active mission is replaced or cleared (the vehicle restarts guidance then).
    `fence` / `fence_version` the same for the geofence (with `fence=True`). `commands`: the
    mission item commands accepted (default NAV_WAYPOINT, NAV_LOITER_UNLIM).
    `uploads_completed` / `uploads_failed` count uploads (failed: refused, timed out, cancelled
    or superseded).
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        *,
        item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        max_items: int = 1000,
        fence: bool = False,
        commands: Sequence[int] = ACCEPTED_COMMANDS,
        home_item: Callable[[], MissionItem] | None = None,
        keep_current: bool = False,
    ) -> None:
        self.sysid = sysid
        self.compid = compid
        self.item_timeout_s = check_item_timeout_s(item_timeout_s)
        self.retries = retries
        self.max_items = max_items
        self.commands = tuple(commands)
        self.home_item = home_item
        self.keep_current = keep_current
        self.mission_types = (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE) if fence else (MISSION_TYPE_MISSION,)
        self.fence: tuple[MissionItem, ...] = ()
        self.fence_version = 0
        self.items: tuple[MissionItem, ...] = ()
        self.current_seq = 0
        self.version = 0
        self.uploads_completed = 0
        self.uploads_failed = 0
        self._rx: list[MissionItem] | None = None
        self._rx_count = 0
        self._rx_type = MISSION_TYPE_MISSION
        self._rx_partner: Partner = (0, 0)
        self._rx_source: Hashable = None  # where the partner's messages come from (the vehicle: its address)
        self._rx_last_s = 0.0
        self._rx_tries = 0
        self._last_done: tuple[tuple[Hashable, Partner], MissionItem] | None = None  # last upload's partner, item

    @property
    def receiving(self) -> bool:
        """An upload is open."""
        return self._rx is not None

    @property
    def transfer_source(self) -> Hashable:
        """The source (as passed to `handle`) of the open upload's partner; None when idle."""
        return self._rx_source if self._rx is not None else None

    @property
    def transfer_partner(self) -> Partner:
        """(sysid, compid) of the open upload's partner; (0, 0) when idle."""
        return self._rx_partner if self._rx is not None else (0, 0)

    def cancel_upload(self) -> list[Message]:
        """End an open upload (the caller's decision, e.g. its partner lost the right to write):
        MAV_MISSION_OPERATION_CANCELLED to the partner, the active mission kept; [] when idle."""
        if self._rx is None:
            return []
        return self._abort(mavlink2.MAV_MISSION_OPERATION_CANCELLED)

    # -- current item --------------------------------------------------------------------------

    @property
    def first_seq(self) -> int:
        """The first item flown: 1 with ArduPilot conventions (item 0 is home), else 0."""
        return 1 if self.home_item is not None else 0

    def set_current(self, seq: int) -> bool:
        if seq == 0 and len(self.items) > 1:
            seq = self.first_seq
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
        return mavlink2.MAVLink_mission_current_message(
            min(self.current_seq, 65535), total if total else NO_MISSION_TOTAL, state, 0
        )

    def _set_current_refusal(self, seq: int) -> Message:
        if not self.items:
            text = f"Mission seq {seq} rejected: no mission"
        else:
            text = f"Mission seq {seq} out of range 0..{len(self.items) - 1}"
        return _statustext(mavlink2.MAV_SEVERITY_WARNING, text)

    def set_current_command(self, seq: int) -> tuple[int, list[Message]]:
        """MAV_CMD_DO_SET_MISSION_CURRENT -> (MAV_RESULT, messages to broadcast after the COMMAND_ACK)."""
        if self.set_current(seq):
            return mavlink2.MAV_RESULT_ACCEPTED, [self.mission_current()]
        return mavlink2.MAV_RESULT_FAILED, [self._set_current_refusal(seq)]

    # -- entry points --------------------------------------------------------------------------

    def handle(self, msg: Message, now_s: float, source: Hashable = None) -> list[Message]:
        """One received message -> the messages to send in reply (none if it is not for us).

        `source`: where it came from (None: a single link); part of the transfer partner's identity."""
        kind = msg.get_type()
        if kind not in _SERVER_HANDLERS or not _addressed_to(msg, self.sysid, self.compid):
            return []
        return _SERVER_HANDLERS[kind](self, msg, now_s, source)

    def poll(self, now_s: float) -> list[Message]:
        """Timers: re-request a stalled upload item, and cancel the upload after the retries."""
        if self._rx is None or now_s - self._rx_last_s < self.item_timeout_s:
            return []
        if self._rx_tries >= self.retries:
            return self._abort(mavlink2.MAV_MISSION_OPERATION_CANCELLED)
        self._rx_tries += 1
        self._rx_last_s = now_s
        return [self._request(len(self._rx))]

    # -- upload --------------------------------------------------------------------------------

    def _commit(self, items: Sequence[MissionItem], mission_type: int = MISSION_TYPE_MISSION) -> None:
        items = tuple(items)
        if mission_type == MISSION_TYPE_FENCE:
            self.fence = items
            self.fence_version += 1
            return
        if self.home_item is not None and items:
            items = (replace(self.home_item(), seq=0), *items[1:])  # ArduPilot keeps its own home
        self.items = items
        if not items or not self.keep_current:
            self.current_seq = 0
        else:
            self.current_seq = max(self.current_seq, self.first_seq)  # kept, as ArduPlane does
        self.version += 1

    def _request(self, seq: int) -> Message:
        sysid, compid = self._rx_partner
        return mavlink2.MAVLink_mission_request_int_message(sysid, compid, seq, self._rx_type)

    def _end_upload(self) -> None:
        if self._rx is not None:
            self._rx = None
            self.uploads_failed += 1

    def _abort(self, result: int) -> list[Message]:
        partner = self._rx_partner
        self._end_upload()
        return [_ack(*partner, result, self._rx_type)]

    def _on_count(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.mission_type
        if kind not in self.mission_types:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
        if self._rx is not None and (source, partner) != (self._rx_source, self._rx_partner):
            return [_ack(*partner, mavlink2.MAV_MISSION_DENIED, kind)]
        # Idle, or the partner restarting: always from item 0, never resumed (no splicing).
        self._end_upload()
        self._last_done = None
        if msg.count == 0:
            self._commit((), kind)
            return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, kind)]
        if msg.count > self.max_items:
            return [_ack(*partner, mavlink2.MAV_MISSION_NO_SPACE, kind)]
        self._rx, self._rx_count, self._rx_partner, self._rx_source = [], msg.count, partner, source
        self._rx_type = kind
        self._rx_last_s, self._rx_tries = now_s, 0
        return [self._request(0)]

    def _on_item(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._rx is None or (source, partner) != (self._rx_source, self._rx_partner):
            if self._rx is None and self._last_done is not None:
                done_partner, last = self._last_done
                if done_partner == (source, partner) and MissionItem.from_message(msg).same_as(last):
                    return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, last.mission_type)]  # our final ACK was lost
            return []
        if msg.seq != len(self._rx):
            return [self._request(len(self._rx))]  # dropped; the stall timer keeps running
        item = MissionItem.from_message(msg)
        refusal = self._refusal(item)
        if refusal is not None:
            return self._abort(refusal)
        self._rx.append(item)
        self._rx_last_s, self._rx_tries = now_s, 0
        if len(self._rx) < self._rx_count:
            return [self._request(len(self._rx))]
        kind = self._rx_type
        if kind == MISSION_TYPE_FENCE and fence_problem(self._rx) is not None:
            return self._abort(mavlink2.MAV_MISSION_INVALID)  # a vertex count that does not match
        self._commit(self._rx, kind)
        self._rx = None
        self.uploads_completed += 1
        self._last_done = ((source, partner), item)
        if kind == MISSION_TYPE_FENCE:
            return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, kind)]
        return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED), self.mission_current()]

    def _refusal(self, item: MissionItem) -> int | None:
        if item.mission_type != self._rx_type:
            return mavlink2.MAV_MISSION_INVALID
        if item.frame not in ACCEPTED_FRAMES:
            return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
        if self._rx_type == MISSION_TYPE_FENCE:
            if item.command not in FENCE_POLYGON_COMMANDS + FENCE_CIRCLE_COMMANDS:
                return mavlink2.MAV_MISSION_UNSUPPORTED
            if item.command in FENCE_CIRCLE_COMMANDS and not (math.isfinite(item.param1) and item.param1 > 0):
                return mavlink2.MAV_MISSION_INVALID_PARAM1
        elif item.command not in self.commands:
            return mavlink2.MAV_MISSION_UNSUPPORTED
        if not -900_000_000 <= item.x <= 900_000_000:
            return mavlink2.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return mavlink2.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(item.z):
            return mavlink2.MAV_MISSION_INVALID_PARAM7
        return None

    def _on_ack(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if (
            self._rx is not None
            and (source, partner) == (self._rx_source, self._rx_partner)
            and msg.mission_type == self._rx_type
            and msg.type != mavlink2.MAV_MISSION_ACCEPTED
        ):
            self._end_upload()  # the ground station cancelled (or failed): idle, the old mission stays
        return []  # otherwise the end of a download: the server keeps no download state

    # -- download, clear, set current ------------------------------------------------------------

    def _store(self, mission_type: int) -> tuple[MissionItem, ...]:
        return self.fence if mission_type == MISSION_TYPE_FENCE else self.items

    def _on_request_list(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.mission_type
        if kind not in self.mission_types:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
        return [mavlink2.MAVLink_mission_count_message(*partner, len(self._store(kind)), kind)]

    def _on_request(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.mission_type
        if kind not in self.mission_types:
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
        store = self._store(kind)
        if not 0 <= msg.seq < len(store):
            return [_ack(*partner, mavlink2.MAV_MISSION_INVALID_SEQUENCE, kind)]
        current = kind == MISSION_TYPE_MISSION and msg.seq == self.current_seq
        item = replace(store[msg.seq], current=int(current))
        if msg.get_type() == "MISSION_REQUEST":
            return [_legacy_item_message(item, *partner)]
        return [_item_message(item, *partner)]

    def _on_clear_all(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.mission_type
        if kind not in (*self.mission_types, mavlink2.MAV_MISSION_TYPE_ALL):
            return [_ack(*partner, mavlink2.MAV_MISSION_UNSUPPORTED, kind)]
        self._end_upload()
        self._last_done = None
        if kind == MISSION_TYPE_FENCE:
            self._commit((), MISSION_TYPE_FENCE)
            return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, kind)]
        if kind == mavlink2.MAV_MISSION_TYPE_ALL and MISSION_TYPE_FENCE in self.mission_types:
            self._commit((), MISSION_TYPE_FENCE)
        self._commit(())
        return [_ack(*partner, mavlink2.MAV_MISSION_ACCEPTED, kind), self.mission_current()]

    def _on_set_current(self, msg: Message, now_s: float, source: Hashable) -> list[Message]:
        if self.set_current(msg.seq):
            return [self.mission_current()]
        return [self.mission_current(), self._set_current_refusal(msg.seq)]


_SERVER_HANDLERS: dict[str, Callable[[MissionServer, Message, float, Hashable], list[Message]]] = {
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
