"""`Link`: what every transport shares (hooks, signing, trust, routes, loss, the blocking helpers).

``Link(url, ...)`` is the factory: it parses the URL and makes the transport's class
(`mission_io.link.udp.UdpOutLink`, `UdpInLink`, `mission_io.link.tcp.TcpLink`, `TcpInLink`,
`mission_io.link.serial.SerialLink`),
each a subclass that registers itself here by its `mode`. The behaviour: `mission_io.link`.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, ClassVar

from mission_io.impairment import LossSimulator
from mission_io.link.endpoint import Endpoint, LinkError, parse_endpoint
from mission_io.link.frames import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    MessageHook,
    SequenceCounter,
    _verified,
    mavlink2,
    new_codec,
    target_of,
)
from mission_io.signing import Signing

__all__ = ["ROUTE_HOLD_S", "Link", "Peer"]

Peer = tuple[str, int]

# A sysid heard from one address (or tcp connection) within this long is not taken by another.
ROUTE_HOLD_S = 3.0
_IDLE_WAKE_S = 3600.0  # how long a select may sleep when poll() has no timer work


class Link:
    """One MAVLink 2 endpoint over UDP, TCP or a serial device (see `mission_io.link` for URLs, routing, TCP
    reconnection, hooks, ``sequence`` and forwarding). ``Link(url, ...)`` makes the subclass of
    the URL's mode."""

    mode: ClassVar[str] = ""
    routed: ClassVar[bool] = False  # udpin / tcpin: frames go where their target was heard
    _transports: ClassVar[dict[str, type[Link]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.mode:
            Link._transports[cls.mode] = cls

    def __new__(cls, url: str, *args: Any, **kwargs: Any) -> Link:
        if cls is Link:
            try:
                cls = Link._transports[parse_endpoint(url).mode]
            except LinkError:
                pass  # __init__ checks the settings, then raises the URL's error
        return super().__new__(cls)

    def __init__(
        self,
        url: str,
        *,
        source_system: int = GCS_SYSTEM_ID,
        source_component: int = GCS_COMPONENT_ID,
        on_receive: MessageHook | None = None,
        on_send: MessageHook | None = None,
        sequence: SequenceCounter | None = None,
        loss_rate: float = 0.0,
        loss_seed: int = 0,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 2.0,
        signing: Signing | None = None,
        link_id: int = 0,
        on_warning: Callable[[str], None] | None = None,
    ) -> None:
        if not 0.0 <= loss_rate < 1.0:
            raise LinkError(f"loss rate {loss_rate!r} is not in [0, 1)")
        if not 0.0 < reconnect_min_s <= reconnect_max_s:
            raise LinkError(f"reconnect back-off {reconnect_min_s!r}..{reconnect_max_s!r} s is not 0 < min <= max")
        self.endpoint: Endpoint = parse_endpoint(url)
        if self.endpoint.mode != self.mode:
            raise LinkError(f"endpoint {url!r}: a {type(self).__name__} speaks {self.mode}, not {self.endpoint.mode}")
        # A lossy radio, simulated: each datagram in either direction is lost with this probability.
        self._loss = LossSimulator.drop_only(loss_rate, loss_seed) if loss_rate > 0 else None
        self.loss_rate = loss_rate
        self.frames_dropped = 0  # frames with nowhere to go: unknown target, no peer, tcp down or full
        self.connections_made = 0
        self.codec = new_codec(source_system, source_component)
        self.sequence = SequenceCounter() if sequence is None else sequence
        self.on_receive = on_receive
        self.on_send = on_send
        self.bad_frames = 0
        self.signing = signing
        self.link_id = link_id
        self.on_warning = on_warning
        # Frames refused, by reason: "foreign address" (see "Trust") and the signing reasons.
        self.rejected: Counter[str] = Counter()
        self._warned: set[tuple] = set()
        self._heard_at: dict[int, float] = {}  # sysid -> when its route last delivered a frame (monotonic)
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        # sysid -> where it was last heard: an address (udp) or a connection (tcp)
        self._routes: dict[int, Any] = {}
        self._closed = False
        self._raw_codec = new_codec(0, 0)  # decodes frames given to send_raw
        # Decodes what arrives; never signs nor checks signatures itself (the sending codec may hold
        # the key, and pymavlink would then apply its own check: see mission_io.signing).
        self._rx_codec = new_codec(0, 0)
        self._pending: list[mavlink2.MAVLink_message] = []  # received during wait_connected
        self._open()

    # --- what each transport provides -------------------------------------------------------

    def _open(self) -> None:
        """Open the sockets; raise LinkError (nothing left open) if it cannot."""
        raise NotImplementedError

    def _close_transport(self) -> None:
        raise NotImplementedError

    def _destinations(self, target: int) -> list[Any]:
        """Where a frame for `target` (0: everyone) goes now: addresses or connections."""
        raise NotImplementedError

    def _deliver(self, destination: Any, raw: bytes) -> None:
        """Put one frame on the wire towards one destination (never raises)."""
        raise NotImplementedError

    def _receive(self) -> list[mavlink2.MAVLink_message]:
        """The messages that arrived since the last call (hooks called), without waiting."""
        raise NotImplementedError

    @property
    def local_address(self) -> Peer | None:
        """The address this Link's socket is bound to (udp, tcpin; tcp: of the live connection)."""
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        """tcp: the connection is up; tcpin: a client is connected; udpin: a peer was heard;
        udpout: always (it has a destination)."""
        raise NotImplementedError

    @property
    def peers(self) -> list[Peer]:
        """The addresses an untargeted frame goes to (udpout, tcp: the one peer)."""
        raise NotImplementedError

    def fileno(self) -> int:
        """For select: the UDP socket, or the TCP Link's epoll/kqueue descriptor (see
        `mission_io.link`); -1 once closed."""
        raise NotImplementedError

    def _wake_in_s(self) -> float:
        """How long a select on this Link may sleep before poll() has timer work (tcp reconnect)."""
        return _IDLE_WAKE_S

    def _poll_while_waiting(self) -> None:
        """What wait_connected does between its selects (udpin: read, to hear a peer)."""

    # --- properties -------------------------------------------------------------------------

    @property
    def bytes_per_s(self) -> int | None:
        """What the link carries, bytes per second, when it is known (serial: baud / 10); None for
        the network transports."""
        return None

    @property
    def rate_text(self) -> str | None:
        """The link rate in words ("57600 baud (5,760 bytes/s)"), or None when it is not known."""
        return None

    def describe(self) -> str:
        """The link in words, for a status line: "udpout 127.0.0.1:14560", "serial /dev/ttyUSB0 at
        57600 baud (5,760 bytes/s)"."""
        return f"{self.endpoint.mode} {self.endpoint.host}:{self.endpoint.port}"

    @property
    def source_system(self) -> int:
        return self.codec.srcSystem

    @property
    def frames_lost(self) -> int:
        """Frames the simulated loss took (see ``loss_rate``), both ways."""
        return 0 if self._loss is None else self._loss.stats.dropped

    @property
    def sysids(self) -> list[int]:
        """The systems heard (a valid frame from each), whose peer is still there; sorted."""
        return sorted(self._routes)

    def address_of(self, sysid: int) -> Peer | None:
        """Where `sysid` was last heard from (IP, port), or None if it never was (or its tcp
        connection is gone)."""
        route = self._routes.get(sysid)
        return None if route is None else _address(route)

    def forget(self, sysid: int) -> None:
        """Drop what is known of `sysid` (e.g. a vehicle declared lost): its frames re-learn it."""
        self._routes.pop(sysid, None)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_transport()
        self._routes.clear()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Link {self.endpoint}{' closed' if self._closed else ''}>"

    # --- sending ----------------------------------------------------------------------------

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Encode and send one message (where to: see `mission_io.link`); never raises for a
        missing or dead peer: the frame is dropped and counted in `frames_dropped`."""
        self.codec.seq = self.sequence.take()
        if self.signing is not None:
            self.signing.stamp(self.codec, self.link_id)
        raw = bytes(msg.pack(self.codec))
        if self.on_send is not None:
            self.on_send(msg, raw)
        self._transmit(raw, target_of(msg))

    def send_raw(self, raw: bytes, target_system: int | None = None) -> None:
        """Send one already-encoded frame unchanged (forwarding): no re-encoding, no new seq.

        It goes through the loss simulation and `on_send` (with the frame decoded; not called for
        bytes that do not decode). udpin / tcpin route it by ``target_system``, read from the
        frame when not given (0 or no target field: every peer); udpout / tcp send it to their peer.
        """
        raw = bytes(raw)
        msg = None
        if self.on_send is not None or (self.routed and target_system is None):
            msg = self._decode_raw(raw)
        if target_system is None:
            target_system = target_of(msg) if msg is not None else 0
        if self.on_send is not None and msg is not None:
            self.on_send(msg, raw)
        self._transmit(raw, target_system)

    def _decode_raw(self, raw: bytes) -> mavlink2.MAVLink_message | None:
        try:
            return self._raw_codec.decode(bytearray(raw))
        except Exception:  # not one whole valid frame
            return None

    def _transmit(self, raw: bytes, target: int) -> None:
        if self._closed:
            self.frames_dropped += 1
            return
        destinations = self._destinations(target)
        if not destinations:
            self.frames_dropped += 1
            return
        for destination in destinations:
            if not self._lost(raw):
                self._deliver(destination, raw)

    def _routed_destinations(self, target: int) -> list[Any] | None:
        """udpin / tcpin: the one route of a targeted frame ([] if never heard); None for target 0."""
        if not target:
            return None
        route = self._routes.get(target)
        return [route] if route is not None else []

    def _lost(self, raw: bytes) -> bool:
        return self._loss is not None and not self._loss.passes(raw)

    def send_heartbeat(self) -> None:
        self.send(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3
            )
        )

    # --- receiving --------------------------------------------------------------------------

    def poll(self) -> list[mavlink2.MAVLink_message]:
        """Every message that has arrived, without waiting; hooks are called for each. Never
        raises for network trouble (tcp: drives the reconnection)."""
        if self._closed:
            return []
        out, self._pending = self._pending, []
        out.extend(self._receive())
        return out

    def _admit(self, msg: mavlink2.MAVLink_message, source: Any) -> bool:
        """Signing, then the sysid's route (see "Trust" in `mission_io.link`): deliver `msg`?"""
        if self.signing is not None:
            reason = self.signing.check(msg)
            if reason is not None:
                self.rejected[reason] += 1
                self._warn_once(
                    ("signing", reason),
                    f"{self.endpoint}: {reason} frame from sysid {msg.get_srcSystem()} dropped "
                    "(signing is on; counted, said once)",
                )
                return False
        if not _verified(msg):
            return True  # makes no route: routed frames go only where verified ones came from
        sysid, now = msg.get_srcSystem(), time.monotonic()
        route = self._routes.get(sysid)
        if route is not None and route != source and now - self._heard_at.get(sysid, -math.inf) < ROUTE_HOLD_S:
            self.rejected["foreign address"] += 1
            where, speaks_from = _address(source), _address(route)
            self._warn_once(
                ("sysid", sysid, where),
                f"{self.endpoint}: sysid {sysid} claimed from {where[0]}:{where[1]} while it speaks from "
                f"{speaks_from[0]}:{speaks_from[1]}: ignored",
            )
            return False
        self._routes[sysid] = source
        self._heard_at[sysid] = now
        return True

    def _hand_over(self, msg: mavlink2.MAVLink_message, out: list[mavlink2.MAVLink_message]) -> None:
        """A received message that was admitted: its hook, then the caller's list."""
        if self.on_receive is not None:
            self.on_receive(msg, bytes(msg.get_msgbuf()))
        out.append(msg)

    def _warn_once(self, key: tuple, text: str) -> None:
        if key in self._warned or len(self._warned) >= 64:
            return
        self._warned.add(key)
        if self.on_warning is not None:
            self.on_warning(text)

    def recv(self, timeout_s: float) -> list[mavlink2.MAVLink_message]:
        """Messages that arrive within timeout_s (returns as soon as at least one has)."""
        msgs = self.poll()
        if msgs or timeout_s <= 0:
            return msgs
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._closed:
                return []
            select.select([self], [], [], min(remaining, self._wake_in_s()))
            msgs = self.poll()
            if msgs:
                return msgs

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait until `connected` (tcp: the connection is up; tcpin: a client came; udpin: a peer
        was heard); True if it happened within timeout_s. Messages that arrive meanwhile are not
        lost: the next poll() / recv() returns them (their hooks have run already)."""
        deadline = time.monotonic() + timeout_s
        while not self.connected:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._closed:
                return False
            select.select([self], [], [], min(remaining, self._wake_in_s(), 0.05))
            self._poll_while_waiting()
        return True

    def wait_for(
        self, predicate: Callable[[mavlink2.MAVLink_message], bool], timeout_s: float
    ) -> mavlink2.MAVLink_message | None:
        """The first message for which predicate holds within timeout_s, else None."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            for msg in self.recv(remaining):
                if predicate(msg):
                    return msg

    def wait_heartbeat(self, sysid: int | None = None, timeout_s: float = 5.0) -> mavlink2.MAVLink_message | None:
        """The first HEARTBEAT (from `sysid`, if given); sends our own heartbeat so a vehicle hears us."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.send_heartbeat()
            msg = self.wait_for(
                lambda m: m.get_type() == "HEARTBEAT" and (sysid is None or m.get_srcSystem() == sysid),
                min(1.0, max(0.0, deadline - time.monotonic())),
            )
            if msg is not None:
                return msg
        return None


def _address(route: Any) -> Peer:
    """The (IP, port) of a route: an address (udp) or a connection's (tcp)."""
    return route if isinstance(route, tuple) else route.address


def link_error(endpoint: Endpoint, exc: OSError) -> LinkError:
    """The LinkError of an endpoint that cannot be opened."""
    return LinkError(f"cannot open {endpoint}: {_reason(exc)}")


def _reason(exc: OSError) -> str:
    if isinstance(exc, socket.gaierror):
        return f"cannot resolve host ({exc.strerror or exc})"
    return str(exc.strerror or exc)
