"""Who the vehicle listens to, who hears it, and who may change it (times are wall seconds).

Only a valid MAVLink frame (CRC good; `PeerPolicy.accept`, the per-frame check, also drops our own
sysid and, with --signing-key, what is not signed with the key) makes its sender a peer: a sender of
junk is never answered and takes no place.
- The owner: the first address that sends a valid frame (or the --out address, from the start),
  together with the (sysid, compid) of its first frame. It gets all telemetry and is never evicted
  by newcomers. It stops being the owner only when it is gone: silent (no frame with its
  sysid/compid from its address) for more than OWNER_TIMEOUT_S, or its port reported closed (Linux
  reads "port unreachable" from the socket's error queue: a ground station that exited or was
  killed, so a restarted one need not wait; not with --signing-key, as an ICMP report is not signed
  and could be forged: then only the timeout). The next sender of a valid frame then owns the
  vehicle (one stderr line says so); an upload the old owner left open is cancelled.
- Watchers: every other address, up to MAX_PEERS - 1 of them (MAX_PEERS counts the owner). They get
  all telemetry and the answers to their own requests. When the list is full, a watcher silent for
  more than PEER_TIMEOUT_S gives its place to a newcomer; otherwise the newcomer is refused: its
  frames are dropped unanswered, counted (`refused_frames`), and reported in one stderr line +
  STATUSTEXT at most every REFUSAL_REPORT_S.
- Frames from the owner's address with another sysid/compid (a router forwarding another ground
  station) and frames from watchers are read-only: they may read the mission (MISSION_REQUEST_LIST /
  MISSION_REQUEST_INT) and request messages (REQUEST_MESSAGE, ...).
- Writes: MISSION_COUNT (an upload; 0 clears), MISSION_CLEAR_ALL, MISSION_SET_CURRENT, PARAM_SET and
  the commands DO_SET_MISSION_CURRENT, MISSION_START, SET_MESSAGE_INTERVAL and DO_FENCE_ENABLE (with
  the autopilot life also COMPONENT_ARM_DISARM, DO_SET_MODE, NAV_RETURN_TO_LAUNCH and the SET_MODE
  message). With gcs_writes "owner" (the default, --gcs-writes) only the owner writes; with "any"
  (stock autopilots, per mavlink.io) anyone does. Either way, while an upload is open only its
  partner (address + sysid/compid; MissionServer) writes. A refused write gets MISSION_ACK
  MAV_MISSION_DENIED (MISSION_COUNT, MISSION_CLEAR_ALL), COMMAND_ACK MAV_RESULT_DENIED (the
  commands), or the unchanged MISSION_CURRENT and a STATUSTEXT (MISSION_SET_CURRENT, which has no
  ACK), or the unchanged PARAM_VALUE and a STATUSTEXT (PARAM_SET); counted in `denied_writes`.
  MISSION_ITEM_INT / MISSION_ACK from anyone but the upload's partner are ignored.
- Answers (ACKs, requested items and messages) go to their asker only: an ACK meant for one ground
  station never reaches another that uses the same sysid. Telemetry, MISSION_CURRENT,
  MISSION_ITEM_REACHED and the PARAM_VALUE of a value set go to every peer (and --out).
An address is all the vehicle can check without a key: a sender that forges the owner's source
address is the owner. MAVLink signing is the cure (`accept`, and the signing of what is sent in
sim_vehicle.vehicle).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

from mission_io.link import mavlink2
from mission_io.server import MissionServer
from mission_io.signing import Signing
from sim_vehicle.state import Address

__all__ = [
    "MAX_PEERS",
    "Admission",
    "MISSION_WRITES",
    "OWNER_TIMEOUT_S",
    "PEER_TIMEOUT_S",
    "REFUSAL_REPORT_S",
    "PeerPolicy",
]

MAX_PEERS = 8  # addresses telemetry goes to: the owner and up to MAX_PEERS - 1 watchers
OWNER_TIMEOUT_S = 5.0  # an owner silent this long may be replaced by the next sender of valid MAVLink
PEER_TIMEOUT_S = 5.0  # a watcher silent this long gives its place to a newcomer when the list is full
REFUSAL_REPORT_S = 10.0  # refused newcomers: at most one stderr line + STATUSTEXT per this period
# Mission messages that are writes: they change the mission, its current item or an upload.
# (MISSION_ITEM / MISSION_ACK count only from the upload's partner: MissionServer.)
MISSION_WRITES = {"MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT"}


class Admission(NamedTuple):
    """What `PeerPolicy.admit` found: `owner` True from the owner, False from a watcher (or another
    system behind the owner's address), None refused (a newcomer when the list is full);
    `owner_replaced`: this sender took a gone owner's place (the old owner's open upload is the
    caller's to cancel); `report`: a refusal report for every peer, or None."""

    owner: bool | None
    owner_replaced: bool = False
    report: str | None = None


class PeerPolicy:
    """The owner, the watchers and the addresses telemetry goes to; the checks on each frame.

    `log` gets each line meant for the operator (stderr, in the vehicle process)."""

    def __init__(
        self,
        sysid: int,
        *,
        now_s: float,
        fixed_peer: Address | None = None,
        signing: Signing | None = None,
        gcs_writes: str = "owner",
        log: Callable[[str], None],
    ) -> None:
        self.sysid = sysid
        self.fixed_peer = fixed_peer  # --out: always sent to, and the owner from the start
        self.signing = signing
        self.gcs_writes = gcs_writes
        self.log = log
        self._owner_addr: Address | None = fixed_peer
        self._owner_id: tuple[int, int] | None = None  # (sysid, compid), pinned by its first frame
        self._owner_heard_s = now_s
        self._watchers: dict[Address, float] = {}  # address -> when last heard (wall)
        self.send_to: list[Address] = []  # where telemetry goes
        self._update_send_to()
        self.contacted = False  # a valid MAVLink frame was heard from someone
        self.owner_changes = 0
        self.refused_frames = 0  # frames from newcomers refused because the peer list was full
        self._refused_since_report = 0
        self._refusal_reported_s = -math.inf

    @property
    def owner(self) -> tuple[Address, tuple[int, int] | None] | None:
        """(address, (sysid, compid)) of the owner ground station; None before anyone spoke."""
        return None if self._owner_addr is None else (self._owner_addr, self._owner_id)

    @property
    def watchers(self) -> list[Address]:
        return list(self._watchers)

    def destinations(self, to: Address | None) -> tuple[Address, ...]:
        """A reply's addresses: `to`, or with `to` None every peer as they are now."""
        return tuple(self.send_to) if to is None else (to,)

    def _update_send_to(self) -> None:
        targets = [] if self._owner_addr is None else [self._owner_addr]
        targets += [a for a in self._watchers if a != self._owner_addr]
        if self.fixed_peer is not None and self.fixed_peer not in targets:
            targets.append(self.fixed_peer)  # --out is always sent to, as SITL's, owner or not
        self.send_to = targets

    # -- each frame ----------------------------------------------------------------------------

    def accept(self, msg: mavlink2.MAVLink_message) -> bool:
        """The check on each received frame before anything else sees it. With a key, only frames
        signed with it and new get past (mission_io.signing; counted in signing.rejected). Our own
        sysid is an echo or a clash, never a ground station."""
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return False  # an id outside the dialect has no CRC to check: never a peer, never dispatched
        if self.signing is not None and self.signing.check(msg) is not None:
            return False
        return msg.get_srcSystem() != self.sysid

    def admit(self, addr: Address, ident: tuple[int, int], now_s: float) -> Admission:
        """Peer bookkeeping for one accepted frame from `addr` with (sysid, compid) `ident`."""
        self.contacted = True
        if addr == self._owner_addr and self._owner_id in (None, ident):
            self._owner_id, self._owner_heard_s = ident, now_s  # None: the --out ground station's first frame
            return Admission(True)
        if self._owner_addr is None or now_s - self._owner_heard_s > OWNER_TIMEOUT_S:
            replaced = self._set_owner(addr, ident, now_s)
            self._update_send_to()
            return Admission(True, owner_replaced=replaced)
        if addr == self._owner_addr:
            return Admission(False)  # another system behind the owner's address (a router): it reads, it hears all
        if addr not in self._watchers and len(self._watchers) >= MAX_PEERS - 1:
            for silent in [a for a, heard in self._watchers.items() if now_s - heard > PEER_TIMEOUT_S]:
                del self._watchers[silent]
            if len(self._watchers) >= MAX_PEERS - 1:
                return Admission(None, report=self._refuse(addr, now_s))
        if addr not in self._watchers:
            self._watchers[addr] = now_s
            self._update_send_to()
        self._watchers[addr] = now_s
        return Admission(False)

    def _set_owner(self, addr: Address, ident: tuple[int, int], now_s: float) -> bool:
        """-> True when it took the place of an owner (not the first owner)."""
        old, silent_s = self._owner_addr, now_s - self._owner_heard_s
        self._owner_addr, self._owner_id, self._owner_heard_s = addr, ident, now_s
        self._watchers.pop(addr, None)
        if old is None:
            return False
        self.owner_changes += 1
        if old != addr and len(self._watchers) < MAX_PEERS - 1:
            self._watchers[old] = now_s - silent_s  # it may still listen: it watches, first to give way
        self.log(
            f"sim_vehicle: sysid {self.sysid}: owner {old[0]}:{old[1]} silent {silent_s:.1f} s, "
            f"now owned by {addr[0]}:{addr[1]} (sysid {ident[0]}, compid {ident[1]})"
        )
        return True

    def _refuse(self, addr: Address, now_s: float) -> str | None:
        """Count a refused frame -> the report to broadcast, at most every REFUSAL_REPORT_S; else None."""
        self.refused_frames += 1
        self._refused_since_report += 1
        if now_s - self._refusal_reported_s < REFUSAL_REPORT_S:
            return None
        text = f"peer list full: refused {self._refused_since_report} frames, e.g. from {addr[0]}:{addr[1]}"
        self.log(f"sim_vehicle: sysid {self.sysid}: {text}")
        self._refusal_reported_s, self._refused_since_report = now_s, 0
        return text

    def peer_gone(self, addr: Address) -> bool:
        """A peer's port was reported closed -> True when it was the owner (its open upload is the
        caller's to cancel); the next sender of valid MAVLink then owns the vehicle."""
        if self._watchers.pop(addr, None) is not None:
            self._update_send_to()
        if addr != self._owner_addr:
            return False
        self._owner_addr, self._owner_id = None, None
        self.owner_changes += 1
        self._update_send_to()
        self.log(
            f"sim_vehicle: sysid {self.sysid}: owner {addr[0]}:{addr[1]} closed its port; "
            "the next ground station heard owns the vehicle"
        )
        return True

    def may_write(
        self, msg: mavlink2.MAVLink_message, addr: Address | None, owner: bool, server: MissionServer
    ) -> bool:
        """Mission writes, current-item changes, parameters, stream intervals and the life commands:
        while an upload is open only its partner; otherwise the owner (gcs_writes "owner") or anyone ("any")."""
        if server.receiving:
            return (addr, msg.get_srcSystem(), msg.get_srcComponent()) == (
                server.transfer_source,
                *server.transfer_partner,
            )
        return owner or self.gcs_writes == "any"
