"""MAVLink 2 over UDP: one `Link` per endpoint, with hooks that see every frame in and out.

pymavlink's `mavutil` speaks MAVLink 1 unless MAVLINK20=1 was set before its import, and drops
`mission_type` in v1; this module uses the v2 `common` dialect directly, so it is MAVLink 2
whatever the environment says.

Endpoint URLs (SITL / MAVProxy style, `://` accepted as MAVSDK writes them):

- ``udpout:HOST:PORT`` - send to HOST:PORT from an ephemeral port and hear replies there (how a
  ground station talks to a `sim_vehicle`). One Link per vehicle: a planner with N vehicles
  holds N Links, each addressed by the vehicle's sysid.
- ``udpin:HOST:PORT`` (alias ``udp:``) - bind HOST:PORT and answer whoever was last heard.

Hooks, for recording (the planner daemon writes every frame to MCAP):
``on_receive(msg, raw_bytes)`` is called for every decoded message (raw = ``msg.get_msgbuf()``),
``on_send(msg, raw_bytes)`` for every transmitted one. Bad bytes never raise: they are counted in
``Link.bad_frames``.

Sequence numbers: by default each Link numbers its frames 0, 1, 2, ... on its own. Links that
speak as one system over several sockets (the planner daemon: one Link per vehicle, all as the
ground station 255/190) pass one `SequenceCounter` as ``sequence=``, so the frames they send
carry one consecutive seq series, as one ground station's would; otherwise a merged tlog looks
like heavy packet loss to pymavlink's mavloss. Share a counter only between Links with the same
source_system and source_component::

    sequence = SequenceCounter()
    links = [Link(url, sequence=sequence) for url in vehicle_urls]

Simulated loss (``loss_rate=p``, seeded by ``loss_seed``): every datagram, sent or received, is
dropped with probability p, as on a lossy radio, to exercise the protocol's retries. A dropped
outgoing frame still goes through ``on_send`` (it was sent; the wire lost it); a dropped incoming
one is never seen. ``Link.frames_lost`` counts them.
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mission_io.errors import MissionIoError

__all__ = [
    "Endpoint",
    "Link",
    "LinkError",
    "MessageHook",
    "SequenceCounter",
    "mavlink2",
    "new_codec",
    "parse_datagram",
    "parse_endpoint",
]

MessageHook = Callable[[mavlink2.MAVLink_message, bytes], None]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink2.MAV_COMP_ID_MISSIONPLANNER
_MAX_DATAGRAM = 65535


class LinkError(MissionIoError, OSError):
    """An endpoint that cannot be parsed, opened or used."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed endpoint URL: mode 'udpout' (send to) or 'udpin' (bind)."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


class SequenceCounter:
    """The MAVLink seq (0..255, wrapping) of one sender, shareable by several Links; thread-safe."""

    def __init__(self, start: int = 0) -> None:
        if isinstance(start, bool) or not isinstance(start, int) or not 0 <= start <= 255:
            raise LinkError(f"sequence start {start!r} is not an integer in 0..255")
        self._next = start
        self._lock = threading.Lock()

    @property
    def next_seq(self) -> int:
        """The seq the next frame will carry."""
        return self._next

    def take(self) -> int:
        """The seq for one frame about to be sent; the counter moves on by one."""
        with self._lock:
            seq = self._next
            self._next = (seq + 1) % 256
            return seq


def parse_endpoint(url: str) -> Endpoint:
    """'udpout:127.0.0.1:14560', 'udpout://127.0.0.1:14560', 'udpin:0.0.0.0:14550' -> Endpoint."""
    text = url.strip().replace("://", ":", 1)
    parts = text.rsplit(":", 2)
    if len(parts) != 3:
        raise LinkError(f"endpoint {url!r} is not MODE:HOST:PORT (e.g. udpout:127.0.0.1:14560)")
    mode, host, port_text = parts
    mode = {"udp": "udpin"}.get(mode.lower(), mode.lower())
    if mode not in ("udpin", "udpout"):
        raise LinkError(f"endpoint {url!r}: mode {mode!r} is not udpin, udp or udpout")
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(f"endpoint {url!r}: port {port_text!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise LinkError(f"endpoint {url!r}: port {port} is outside 1..65535")
    if not host:
        raise LinkError(f"endpoint {url!r} has no host")
    return Endpoint(mode, host, port)


def new_codec(source_system: int, source_component: int) -> mavlink2.MAVLink:
    """A MAVLink 2 encoder/decoder that reports bad bytes as MAVLink_bad_data instead of raising."""
    codec = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    codec.robust_parsing = True
    return codec


def parse_datagram(codec: mavlink2.MAVLink, data: bytes) -> tuple[list[mavlink2.MAVLink_message], int]:
    """Decode one UDP datagram -> (good messages, number of bad frames).

    A datagram holds whole frames, so whatever is left at its end is a truncated frame: it is
    dropped rather than glued to the next datagram, where it would corrupt a good frame.
    """
    good: list[mavlink2.MAVLink_message] = []
    bad = 0
    try:
        parsed = codec.parse_buffer(data) or []
    except Exception:  # pymavlink raises assorted errors on hostile input; none may escape
        parsed = []
        bad += 1
    for msg in parsed:
        if isinstance(msg, mavlink2.MAVLink_bad_data) or msg.get_type() in ("BAD_DATA", "UNKNOWN"):
            bad += 1
        else:
            good.append(msg)
    if codec.buf_len() > 0:
        bad += 1
    codec.buf = bytearray()
    codec.buf_index = 0
    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
    return good, bad


class Link:
    """One UDP MAVLink 2 endpoint (see the module docstring for URLs, hooks and ``sequence``)."""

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
    ) -> None:
        if not 0.0 <= loss_rate < 1.0:
            raise LinkError(f"loss rate {loss_rate!r} is not in [0, 1)")
        self.endpoint = parse_endpoint(url)
        # A lossy radio, simulated: each datagram in either direction is lost with this probability.
        self._loss = random.Random(loss_seed) if loss_rate > 0 else None
        self.loss_rate = loss_rate
        self.frames_lost = 0
        self.codec = new_codec(source_system, source_component)
        self.sequence = SequenceCounter() if sequence is None else sequence
        self.on_receive = on_receive
        self.on_send = on_send
        self.bad_frames = 0
        self._peer: tuple[str, int] | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.endpoint.mode == "udpin":
                self._sock.bind((self.endpoint.host, self.endpoint.port))
            else:
                self._sock.bind(("0.0.0.0", 0))
                self._peer = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"cannot open {self.endpoint}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self._pending: list[mavlink2.MAVLink_message] = []

    @property
    def source_system(self) -> int:
        return self.codec.srcSystem

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Encode and send one message; silently dropped while a udpin Link has heard nobody."""
        self.codec.seq = self.sequence.take()
        raw = bytes(msg.pack(self.codec))
        if self.on_send is not None:
            self.on_send(msg, raw)
        if self._peer is None or self._lost():
            return
        try:
            self._sock.sendto(raw, self._peer)
        except OSError:
            pass  # UDP: a send that fails is a lost frame, which the protocol already retries

    def _lost(self) -> bool:
        if self._loss is None or self._loss.random() >= self.loss_rate:
            return False
        self.frames_lost += 1
        return True

    def send_heartbeat(self) -> None:
        self.send(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3
            )
        )

    def poll(self) -> list[mavlink2.MAVLink_message]:
        """Every message that has arrived, without waiting; hooks are called for each."""
        out: list[mavlink2.MAVLink_message] = []
        while True:
            try:
                data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # e.g. ECONNREFUSED from an earlier send: nothing to read
            if self._lost():
                continue
            if self.endpoint.mode == "udpin":
                self._peer = addr
            msgs, bad = parse_datagram(self.codec, data)
            self.bad_frames += bad
            for msg in msgs:
                if self.on_receive is not None:
                    self.on_receive(msg, bytes(msg.get_msgbuf()))
                out.append(msg)

    def recv(self, timeout_s: float) -> list[mavlink2.MAVLink_message]:
        """Messages that arrive within timeout_s (returns as soon as at least one has)."""
        msgs = self.poll()
        if msgs or timeout_s <= 0:
            return msgs
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return []
            ready, _, _ = select.select([self._sock], [], [], remaining)
            if ready:
                msgs = self.poll()
                if msgs:
                    return msgs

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
