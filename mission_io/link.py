"""MAVLink 2 over UDP or TCP: one `Link` per endpoint, with hooks that see every frame in and out.

pymavlink's `mavutil` speaks MAVLink 1 unless MAVLINK20=1 was set before its import, and drops
`mission_type` in v1; this module uses the v2 `common` dialect directly, so it is MAVLink 2
whatever the environment says.

Endpoint URLs (SITL / MAVProxy style; ``MODE://HOST:PORT`` is accepted too, as MAVSDK writes
``udpin://0.0.0.0:14550`` or ``tcp://127.0.0.1:5760``; modes are case-insensitive):

- ``udpout:HOST:PORT`` - send to HOST:PORT from an ephemeral port and hear replies there (how a
  ground station talks to a `sim_vehicle`). One peer: every frame goes to HOST:PORT.
- ``udpin:HOST:PORT`` (alias ``udp:``) - bind HOST:PORT and talk to every system that sends to it
  (SITL's ``--out``, the ground-station convention of port 14550): see "udpin" below.
- ``tcp:HOST:PORT`` - connect to a TCP server (SITL's 5760), as MAVProxy and QGC do: see "tcp".
- ``tcpin:HOST:PORT`` - listen for TCP clients (one or more), e.g. for a ground station to connect.

For the listening modes (udpin, tcpin) PORT 0 binds an OS-assigned port (read it back from
`Link.local_address`) and an empty HOST (``udp://:14540``, MAVSDK's old form) means 127.0.0.1:
nothing listens beyond the host unless the URL names the address (``udpin:0.0.0.0:14550``).
Bad URLs raise `LinkError` with a one-line message naming the bad part (mode, host or port).

udpin (many peers on one port): the Link remembers, per source sysid, the address it hears its
valid frames from (`address_of(sysid)`, `sysids`, `peers`; see "Trust" for who may move it). Junk datagrams, frames that fail
their CRC, frames of message ids outside the dialect (which carry no checkable CRC) and
datagrams lost to the simulated loss never make or move a peer. `send(msg)`: a message whose
``target_system`` field is non-zero goes only to that system's address (if that system was never
heard it is dropped and counted in `frames_dropped`); a message without a target (HEARTBEAT ...)
or with target 0 goes to every known peer, once per address, as pymavlink 2.4.50's udpin does.
Before anyone was heard there is nobody to send to: frames are dropped and counted. tcpin routes
the same way over its connected clients (untargeted frames go to every connected client).
udpout and tcp have one peer and send everything there, whatever the target.

tcp (client): non-blocking connect, then a byte stream: frames may be split across reads or
several may come in one read, so each connection keeps its own parse buffer (UDP keeps the
per-datagram parse of `parse_datagram`); a corrupt frame is resynchronised one byte after its
start, so it cannot swallow the good frames behind it (they may wait for the bytes its length
byte promised). A frame of a message id outside the dialect (no CRC to check) is believed only
when the next frame starts right after it, so it is delivered when the next frame arrives. A
refused connection (at start too), a connect that takes longer than `CONNECT_TIMEOUT_S`, EOF or
a reset are not errors: the Link closes the socket and connects again after a back-off
(``reconnect_min_s``, doubling up to ``reconnect_max_s``; back to the minimum once a valid frame
arrives on the new connection); the systems heard on a dropped connection are forgotten.
`poll()` and `send()` never raise for a dead peer, they drive the reconnection: a dead peer is
silence. `connected` says whether the connection is up; `wait_connected(timeout_s)` waits for it.
Frames sent while connecting are queued and go out once connected; frames sent while
disconnected, or when the send queue (`MAX_TCP_QUEUE` bytes) is full because the peer does not
read, are dropped and counted in `frames_dropped`; what is queued when a connection drops is
lost with it. `connections_made` counts the connections established (tcp) or accepted (tcpin).

fileno() and select: a UDP Link's fileno() is its socket. A TCP Link's fileno() is an epoll (or
kqueue) descriptor that holds its live sockets, stable for the Link's life: select reports it
readable when a socket has data, a connection completes or fails, or a client connects; while
disconnected it holds nothing and never selects readable. So ``select.select(links, [], [], t)``
works for every Link; call `poll()` at least every so often (a select timeout of ~0.05 s does)
because reconnection happens in `poll()` / `send()` / `recv()`, which wake up for it themselves.

Trust (what a Link delivers; refused frames are counted in ``Link.rejected`` by reason and said
once each through ``on_warning(text)``, never delivered, never recorded):

- udpout takes datagrams only from its peer's address: its socket is connected to the peer, so
  the kernel drops anyone else's (they never reach the process, cost it nothing and are not
  counted); a loopback peer is reached from a socket bound to 127.0.0.1, so nothing off the host
  reaches it at all.
- A sysid speaks from one address (udpin) or connection (tcpin): the same sysid claimed from
  another one while the first was heard within ``ROUTE_HOLD_S`` is refused ("foreign address").
  After that much silence the route moves (a vehicle restarted on a new port rejoins).
- With ``signing=`` (a `mission_io.signing.Signing`), every frame sent is signed (with
  ``link_id``) and every frame received must carry a valid signature of our key with a new
  timestamp: "unsigned", "bad signature" and "replayed" frames are refused before they can make
  a route. Forwarded frames (`send_raw`) go out as they came, signed by their sender.
- Bounded work: one `poll()` reads at most ``MAX_DATAGRAMS_PER_POLL`` datagrams (tcp:
  ``_MAX_TCP_READ`` bytes a connection), so a flood cannot hold the caller's loop; the rest waits
  in the socket for the next poll (a full socket buffer drops datagrams, as a radio would).

Hooks, for recording (the planner daemon writes every frame to MCAP):
``on_receive(msg, raw_bytes)`` is called for every decoded message (raw = ``msg.get_msgbuf()``,
the frame's bytes exactly as received; frames of message ids outside the dialect come as
``UNKNOWN_<id>`` messages, so a forwarder passes them on too), ``on_send(msg, raw_bytes)`` once
for every frame sent (`send_raw` included; once, however many peers get a copy). Bad bytes never
raise: they are counted in ``Link.bad_frames``.

Sequence numbers: by default each Link numbers its frames 0, 1, 2, ... on its own. Links that
speak as one system over several sockets (the planner daemon: one Link per vehicle, all as the
ground station 255/190) pass one `SequenceCounter` as ``sequence=``, so the frames they send
carry one consecutive seq series, as one ground station's would; otherwise a merged tlog looks
like heavy packet loss to pymavlink's mavloss. Share a counter only between Links with the same
source_system and source_component::

    sequence = SequenceCounter()
    links = [Link(url, sequence=sequence) for url in vehicle_urls]

Simulated loss (``loss_rate=p``, seeded by ``loss_seed``): every datagram, sent or received, is
dropped with probability p, as on a lossy radio, to exercise the protocol's retries (TCP: every
frame; udpin sending to several peers: every copy). A dropped outgoing frame still goes through
``on_send`` (it was sent; the wire lost it); a dropped incoming one is never seen.
``Link.frames_lost`` counts them.

Forwarding (``--out`` to a ground station, as MAVProxy's outputs): `send_raw(raw)` sends an
already-encoded frame unchanged (same sysid, compid, seq, signature; it goes through the loss
simulation and `on_send`, not through the encoder or the SequenceCounter). A forwarder is two
sides and a select loop; a vehicle's frames reach the ground station byte-identical::

    vehicles = Link("udpin:0.0.0.0:14550")        # or one Link per vehicle (udpout:, tcp:)
    gcs = Link("udpout:127.0.0.1:14551")          # or tcpin:0.0.0.0:5763 for QGC/MAVProxy to join
    while running:
        select.select([vehicles, gcs], [], [], 0.05)
        for msg in vehicles.poll():               # vehicle -> every GCS peer, unchanged
            gcs.send_raw(msg.get_msgbuf(), target_system=0)
        for msg in gcs.poll():                    # GCS -> the vehicle it addresses (0: all)
            vehicles.send_raw(msg.get_msgbuf(), target_system=target_of(msg))

With one Link per vehicle, send the GCS's frame to the Link of the vehicle whose sysid is
``target_of(msg)``, or to every vehicle Link when it is 0. ``send_raw(raw)`` without
``target_system`` reads the target from the frame itself; ``target_system=0`` towards the GCS
side makes every ground station (udpin / tcpin peers) see all of the vehicles' traffic, as
MAVProxy's outputs do, even the frames addressed to a ground station it has not heard yet.
Frames are forwarded by whoever polls: a daemon that already has a receive loop calls
``gcs.send_raw`` where it handles a vehicle's message (or from ``on_receive``), and polls ``gcs``
in the same select.
"""

from __future__ import annotations

import errno
import math
import re
import select
import selectors
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from mission_io.errors import MissionIoError
from mission_io.impairment import LossSimulator
from mission_io.signing import Signing

__all__ = [
    "CONNECT_TIMEOUT_S",
    "Endpoint",
    "Link",
    "LinkError",
    "MAX_TCP_QUEUE",
    "MODES",
    "MessageHook",
    "SequenceCounter",
    "UDP_MODES",
    "mavlink2",
    "new_codec",
    "parse_datagram",
    "parse_endpoint",
    "target_of",
]

MessageHook = Callable[[mavlink2.MAVLink_message, bytes], None]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink2.MAV_COMP_ID_MISSIONPLANNER
_MAX_DATAGRAM = 65535

MODES = ("udpin", "udpout", "tcp", "tcpin")
UDP_MODES = ("udpin", "udpout")
LISTEN_MODES = ("udpin", "tcpin")
_ALIASES = {"udp": "udpin"}
_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?")

CONNECT_TIMEOUT_S = 5.0  # a tcp connect that has not completed by then is abandoned and retried
MAX_TCP_QUEUE = 1 << 20  # bytes queued for a tcp peer that does not read; beyond, frames are dropped
MAX_TCP_CLIENTS = 32  # a tcpin Link closes connections beyond this many
_MAX_TCP_READ = 1 << 20  # bytes read from one connection per poll(), so one peer cannot starve others
_RECV_CHUNK = 65536
MAX_DATAGRAMS_PER_POLL = 256  # UDP datagrams read per poll(); a flood waits for the next poll
# A sysid heard from one address (or tcp connection) within this long is not taken by another.
ROUTE_HOLD_S = 3.0
_CONNECTING = (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY, errno.EINTR)


class LinkError(MissionIoError, OSError):
    """An endpoint that cannot be parsed, opened or used."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed endpoint URL: mode 'udpout', 'udpin', 'tcp' or 'tcpin', host and port."""

    mode: str
    host: str
    port: int

    @property
    def transport(self) -> str:
        """'udp' or 'tcp'."""
        return "udp" if self.mode in UDP_MODES else "tcp"

    @property
    def listens(self) -> bool:
        """True for udpin and tcpin (bind HOST:PORT), False for udpout and tcp (reach HOST:PORT)."""
        return self.mode in LISTEN_MODES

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


def parse_endpoint(url: str, *, modes: Sequence[str] = MODES) -> Endpoint:
    """'udpout:127.0.0.1:14560', 'udpin://0.0.0.0:14550', 'tcp:127.0.0.1:5760' ... -> Endpoint.

    ``modes`` narrows the accepted modes (e.g. ``UDP_MODES`` for a caller that speaks UDP only);
    ``udp`` is an alias of ``udpin``. Raises LinkError with one line naming the bad part.
    """
    if not isinstance(url, str):
        raise LinkError(f"endpoint {url!r} is not a string")
    example = "e.g. udpin:0.0.0.0:14550, udpout:127.0.0.1:14560 or tcp:127.0.0.1:5760"
    mode_text, sep, rest = url.strip().partition(":")
    if not sep or not mode_text:
        raise LinkError(f"endpoint {url!r} is not MODE:HOST:PORT ({example})")
    if rest.startswith("//"):
        rest = rest[2:]
    mode = _ALIASES.get(mode_text.lower(), mode_text.lower())
    if mode not in modes:
        names = ", ".join(sorted({*modes, *(alias for alias, m in _ALIASES.items() if m in modes)}))
        raise LinkError(f"endpoint {url!r}: mode {mode_text!r} is not one of {names}")
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        raise LinkError(f"endpoint {url!r} is not {mode_text}:HOST:PORT ({example})")
    listens = mode in LISTEN_MODES
    if not host:
        if not listens:
            raise LinkError(f"endpoint {url!r} has no host")
        host = "127.0.0.1"
    if ":" in host or "[" in host or "]" in host:
        raise LinkError(f"endpoint {url!r}: host {host!r}: IPv6 addresses are not supported")
    if not _HOST.fullmatch(host):
        raise LinkError(f"endpoint {url!r}: host {host!r} is not a host name or IPv4 address")
    if not (port_text.isascii() and port_text.isdigit()):
        raise LinkError(f"endpoint {url!r}: port {port_text!r} is not a number")
    port = int(port_text)
    lowest = 0 if listens else 1
    if not lowest <= port <= 65535:
        raise LinkError(f"endpoint {url!r}: port {port} is outside {lowest}..65535")
    return Endpoint(mode, host, port)


def target_of(msg: mavlink2.MAVLink_message) -> int:
    """The sysid a message is addressed to: its target_system field, or 0 (everyone) without one."""
    target = getattr(msg, "target_system", 0)
    return target if isinstance(target, int) and not isinstance(target, bool) else 0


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
    _reset_parser(codec)
    return good, bad


def _reset_parser(codec: mavlink2.MAVLink) -> None:
    codec.buf = bytearray()
    codec.buf_index = 0
    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2


def _verified(msg: mavlink2.MAVLink_message) -> bool:
    """A frame whose CRC was checked: only these make peers (unknown message ids carry no check)."""
    return not isinstance(msg, (mavlink2.MAVLink_unknown, mavlink2.MAVLink_bad_data))


class _StreamParser:
    """MAVLink frames out of a byte stream: a frame may span reads, several may come in one read."""

    def __init__(self) -> None:
        self.codec = new_codec(0, 0)
        self._resyncing = False

    def feed(self, data: bytes) -> tuple[list[mavlink2.MAVLink_message], int]:
        """(good messages, bad frames) from `data` and what was left over from earlier feeds."""
        codec = self.codec
        codec.buf.extend(data)
        good: list[mavlink2.MAVLink_message] = []
        bad = 0
        while True:
            buf, start = codec.buf, codec.buf_index
            try:
                msg = codec.parse_char(b"")
            except Exception:  # hostile input: skip the byte it choked on
                msg = mavlink2.MAVLink_bad_data(bytearray(), "parser error")
            if msg is None:
                break
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                if getattr(msg, "reason", "") == "Bad prefix":
                    bad += 0 if self._resyncing else 1
                    continue
                # A frame that failed its checks: its length byte may be junk too, so it may have
                # swallowed good frames. Resume one byte after its start marker.
                bad += 1
                self._resyncing = True
                codec.buf, codec.buf_index = buf, start + 1
                codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                # A message id outside the dialect has no CRC to check: believe it only if the next
                # frame starts right after it (wait for that byte), else it is junk that happened
                # to look like a header, and it may have swallowed good frames.
                if codec.buf_len() == 0:
                    codec.buf, codec.buf_index = buf, start
                    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
                    break
                if codec.buf[codec.buf_index] not in (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2):
                    bad += 1
                    self._resyncing = True
                    codec.buf_index = start + 1
                    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
                    continue
            self._resyncing = False
            good.append(msg)
        if codec.buf_index:
            del codec.buf[: codec.buf_index]
            codec.buf_index = 0
        return good, bad


class _Connection:
    """One TCP connection of a Link: its socket, parse buffer and send queue."""

    def __init__(self, sock: socket.socket, address: tuple[str, int], *, up: bool) -> None:
        self.sock = sock
        self.address = address
        self.up = up  # False while a client connect is in progress
        self.parser = _StreamParser()
        self.queue = bytearray()
        self.queued_frames = 0  # frames queued while connecting (dropped if the connect fails)
        self.events = 0
        self.started_s = time.monotonic()

    def __repr__(self) -> str:
        return f"<tcp {self.address[0]}:{self.address[1]}{'' if self.up else ' connecting'}>"


Peer = tuple[str, int]


class Link:
    """One MAVLink 2 endpoint over UDP or TCP (see the module docstring for URLs, routing, TCP
    reconnection, hooks, ``sequence`` and forwarding)."""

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
        self.endpoint = parse_endpoint(url)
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
        # sysid -> where it was last heard: an address (udp) or a _Connection (tcp)
        self._routes: dict[int, Peer | _Connection] = {}
        self._peer: Peer | None = None  # udpout: the destination; udpin: the last address heard
        self._sock: socket.socket | None = None  # the UDP socket
        self._selector: selectors.BaseSelector | None = None  # TCP: every live socket
        self._listener: socket.socket | None = None  # tcpin
        self._clients: list[_Connection] = []  # tcpin: accepted; tcp: the one connection, if any
        self._address: Peer | None = None  # tcp: the server
        self._backoff_s = reconnect_min_s
        self._next_attempt_s = 0.0
        self._closed = False
        self._raw_codec = new_codec(0, 0)  # decodes frames given to send_raw
        # Decodes what arrives; never signs nor checks signatures itself (the sending codec may hold
        # the key, and pymavlink would then apply its own check: see mission_io.signing).
        self._rx_codec = new_codec(0, 0)
        self._pending: list[mavlink2.MAVLink_message] = []  # received during wait_connected
        if self.endpoint.transport == "udp":
            self._open_udp()
        else:
            self._open_tcp()

    # --- opening ----------------------------------------------------------------------------

    def _open_udp(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.endpoint.mode == "udpin":
                sock.bind((self.endpoint.host, self.endpoint.port))
            else:
                self._peer = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
                # Loopback peers are reached from loopback: nothing off the host can send to us.
                sock.bind(("127.0.0.1" if self._peer[0].startswith("127.") else "0.0.0.0", 0))
                # A connected UDP socket: the kernel drops datagrams from any other address, so a
                # flood of them neither costs us a read nor crowds the peer's frames out of the buffer.
                sock.connect(self._peer)
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot open {self.endpoint}: {_reason(exc)}") from None
        sock.setblocking(False)
        self._sock = sock

    def _open_tcp(self) -> None:
        selector = selectors.DefaultSelector()
        if not hasattr(selector, "fileno"):
            selector.close()
            raise LinkError(f"cannot open {self.endpoint}: tcp links need epoll or kqueue")
        self._selector = selector
        try:
            address = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
        except OSError as exc:
            self._selector.close()
            raise LinkError(f"cannot open {self.endpoint}: {_reason(exc)}") from None
        if self.endpoint.mode == "tcp":
            self._address = address
            self._start_connect(time.monotonic())
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(address)
            sock.listen(8)
        except OSError as exc:
            sock.close()
            self._selector.close()
            raise LinkError(f"cannot open {self.endpoint}: {_reason(exc)}") from None
        sock.setblocking(False)
        self._listener = sock
        self._selector.register(sock, selectors.EVENT_READ)

    # --- properties -------------------------------------------------------------------------

    @property
    def source_system(self) -> int:
        return self.codec.srcSystem

    @property
    def local_address(self) -> Peer | None:
        """The address this Link's socket is bound to (udp, tcpin; tcp: of the live connection)."""
        sock = self._sock or self._listener or (self._clients[0].sock if self._clients else None)
        try:
            return sock.getsockname()[:2] if sock is not None else None
        except OSError:
            return None

    @property
    def connected(self) -> bool:
        """tcp: the connection is up; tcpin: a client is connected; udpin: a peer was heard;
        udpout: always (it has a destination)."""
        mode = self.endpoint.mode
        if self._closed:
            return False
        if mode == "udpout":
            return True
        if mode == "udpin":
            return bool(self._routes)
        self._service(time.monotonic())
        return any(conn.up for conn in self._clients)

    @property
    def sysids(self) -> list[int]:
        """The systems heard (a valid frame from each), whose peer is still there; sorted."""
        return sorted(self._routes)

    @property
    def peers(self) -> list[Peer]:
        """The addresses an untargeted frame goes to (udpout, tcp: the one peer)."""
        mode = self.endpoint.mode
        if mode == "udpout":
            return [self._peer] if self._peer is not None else []
        if mode == "udpin":
            return list(dict.fromkeys(self._routes.values()))  # type: ignore[arg-type]
        return [conn.address for conn in self._clients if conn.up]

    def address_of(self, sysid: int) -> Peer | None:
        """Where `sysid` was last heard from (IP, port), or None if it never was (or its tcp
        connection is gone)."""
        route = self._routes.get(sysid)
        if isinstance(route, _Connection):
            return route.address
        return route

    def forget(self, sysid: int) -> None:
        """Drop what is known of `sysid` (e.g. a vehicle declared lost): its frames re-learn it."""
        self._routes.pop(sysid, None)

    def fileno(self) -> int:
        """For select: the UDP socket, or the TCP Link's epoll/kqueue descriptor (see the module
        docstring); -1 once closed."""
        if self._closed:
            return -1
        if self._sock is not None:
            return self._sock.fileno()
        assert self._selector is not None
        return self._selector.fileno()  # type: ignore[attr-defined]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._sock is not None:
            self._sock.close()
        for conn in self._clients:
            conn.sock.close()
        self._clients = []
        self._routes.clear()
        if self._listener is not None:
            self._listener.close()
        if self._selector is not None:
            self._selector.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Link {self.endpoint}{' closed' if self._closed else ''}>"

    # --- sending ----------------------------------------------------------------------------

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Encode and send one message (where to: see the module docstring); never raises for a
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
        routed = self.endpoint.mode in LISTEN_MODES
        msg = None
        if self.on_send is not None or (routed and target_system is None):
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
        mode = self.endpoint.mode
        if mode in ("tcp", "tcpin"):
            self._service(time.monotonic())
        destinations: list[Peer | _Connection]
        if mode == "udpout":
            destinations = [self._peer] if self._peer is not None else []
        elif mode == "tcp":
            destinations = list(self._clients)
        elif target:
            route = self._routes.get(target)
            destinations = [route] if route is not None else []
        elif mode == "udpin":
            destinations = list(dict.fromkeys(self._routes.values()))
        else:
            destinations = [conn for conn in self._clients if conn.up]
        if not destinations:
            self.frames_dropped += 1
            return
        for destination in destinations:
            if self._lost(raw):
                continue
            if isinstance(destination, _Connection):
                self._queue(destination, raw)
            else:
                try:
                    if mode == "udpout":
                        self._sock.send(raw)  # type: ignore[union-attr]  # connected (BSD refuses sendto)
                    else:
                        self._sock.sendto(raw, destination)  # type: ignore[union-attr]
                except OSError:
                    pass  # UDP: a send that fails is a lost frame, which the protocol already retries

    @property
    def frames_lost(self) -> int:
        """Frames the simulated loss took (see ``loss_rate``), both ways."""
        return 0 if self._loss is None else self._loss.stats.dropped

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
        out.extend(self._poll_udp() if self._sock is not None else self._poll_tcp())
        return out

    def _poll_udp(self) -> list[mavlink2.MAVLink_message]:
        out: list[mavlink2.MAVLink_message] = []
        assert self._sock is not None
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # e.g. ECONNREFUSED from an earlier send: nothing to read
            if self._lost(data):
                continue
            msgs, bad = parse_datagram(self._rx_codec, data)
            self.bad_frames += bad
            for msg in msgs:
                if not self._admit(msg, addr):
                    continue
                if self.endpoint.mode == "udpin" and _verified(msg):
                    self._peer = addr
                if self.on_receive is not None:
                    self.on_receive(msg, bytes(msg.get_msgbuf()))
                out.append(msg)
        return out  # more may be waiting: the next poll reads them, so one flood cannot hold the caller

    def _admit(self, msg: mavlink2.MAVLink_message, source: Peer | _Connection) -> bool:
        """Signing, then the sysid's route (see "Trust" in the module docstring): deliver `msg`?"""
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
            where = source if isinstance(source, tuple) else source.address
            self._warn_once(
                ("sysid", sysid, where),
                f"{self.endpoint}: sysid {sysid} claimed from {where[0]}:{where[1]} while it speaks from "
                f"{(route if isinstance(route, tuple) else route.address)[0]}:"
                f"{(route if isinstance(route, tuple) else route.address)[1]}: ignored",
            )
            return False
        self._routes[sysid] = source
        self._heard_at[sysid] = now
        return True

    def _warn_once(self, key: tuple, text: str) -> None:
        if key in self._warned or len(self._warned) >= 64:
            return
        self._warned.add(key)
        if self.on_warning is not None:
            self.on_warning(text)

    def _poll_tcp(self) -> list[mavlink2.MAVLink_message]:
        now = time.monotonic()
        self._service(now)
        out: list[mavlink2.MAVLink_message] = []
        for conn in list(self._clients):
            if conn.up:
                self._flush(conn)
            if conn.up and conn in self._clients:
                self._read(conn, out)
        return out

    def _read(self, conn: _Connection, out: list[mavlink2.MAVLink_message]) -> None:
        total = 0
        while total < _MAX_TCP_READ:
            try:
                data = conn.sock.recv(_RECV_CHUNK)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(conn)
                return
            if not data:
                self._drop(conn)  # EOF: the peer closed
                return
            total += len(data)
            msgs, bad = conn.parser.feed(data)
            self.bad_frames += bad
            for msg in msgs:
                if self._lost(msg.get_msgbuf()) or not self._admit(msg, conn):
                    continue
                if _verified(msg) and self.endpoint.mode == "tcp":
                    self._backoff_s = self.reconnect_min_s  # a peer that speaks: reset the back-off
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
            if self.endpoint.mode == "udpin":
                self._pending.extend(self._poll_udp())
        return True

    def _wake_in_s(self) -> float:
        """How long a select on this Link may sleep before poll() has timer work (tcp reconnect)."""
        if self.endpoint.mode != "tcp":
            return 3600.0
        now = time.monotonic()
        if not self._clients:
            return max(0.0, self._next_attempt_s - now)
        conn = self._clients[0]
        if not conn.up:
            return max(0.0, conn.started_s + CONNECT_TIMEOUT_S - now)
        return 3600.0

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

    # --- tcp --------------------------------------------------------------------------------

    def _service(self, now: float) -> None:
        """TCP timers and events that need no data: connect, connect done, accept."""
        if self._closed:
            return
        if self._listener is not None:
            self._accept()
            return
        if not self._clients:
            if now >= self._next_attempt_s:
                self._start_connect(now)
            return
        conn = self._clients[0]
        if conn.up:
            return
        try:
            _, writable, _ = select.select([], [conn.sock], [], 0)
        except (OSError, ValueError):
            writable = [conn.sock]
        if writable:
            error = conn.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if error == 0:
                self._connected(conn)
            else:
                self._drop(conn)
        elif now - conn.started_s > CONNECT_TIMEOUT_S:
            self._drop(conn)

    def _start_connect(self, now: float) -> None:
        assert self._address is not None and self._selector is not None
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            error = sock.connect_ex(self._address)
        except OSError as exc:
            error = exc.errno or errno.ECONNREFUSED
        conn = _Connection(sock, self._address, up=False)
        conn.started_s = now
        self._clients = [conn]
        if error == 0:
            self._connected(conn)
        elif error in _CONNECTING:
            self._watch(conn, selectors.EVENT_WRITE)
        else:
            self._drop(conn)

    def _connected(self, conn: _Connection) -> None:
        conn.up = True
        conn.queued_frames = 0
        self.connections_made += 1
        self._watch(conn, selectors.EVENT_READ)
        self._flush(conn)

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, address = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. EMFILE: try again on the next poll
            if len(self._clients) >= MAX_TCP_CLIENTS:
                sock.close()
                continue
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
            conn = _Connection(sock, address[:2], up=True)
            self._clients.append(conn)
            self.connections_made += 1
            self._watch(conn, selectors.EVENT_READ)

    def _watch(self, conn: _Connection, events: int) -> None:
        assert self._selector is not None
        if events == conn.events:
            return
        try:
            if conn.events:
                self._selector.modify(conn.sock, events)
            else:
                self._selector.register(conn.sock, events)
            conn.events = events
        except (OSError, ValueError, KeyError):
            pass

    def _queue(self, conn: _Connection, raw: bytes) -> None:
        if len(conn.queue) + len(raw) > MAX_TCP_QUEUE:
            self.frames_dropped += 1  # the peer does not read: drop whole frames, keep the stream whole
            return
        conn.queue += raw
        if conn.up:
            self._flush(conn)
        else:
            conn.queued_frames += 1

    def _flush(self, conn: _Connection) -> None:
        while conn.queue:
            try:
                sent = conn.sock.send(conn.queue)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop(conn)
                return
            del conn.queue[:sent]
        self._watch(conn, selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.queue else 0))

    def _drop(self, conn: _Connection) -> None:
        """A connection is gone (refused, reset, EOF, timed out): close it; tcp retries later."""
        if conn.events and self._selector is not None:
            try:
                self._selector.unregister(conn.sock)
            except (KeyError, ValueError, OSError):
                pass
        conn.sock.close()
        conn.up = False
        self.frames_dropped += conn.queued_frames  # queued while connecting, never sent
        conn.queued_frames = 0
        conn.queue.clear()
        if conn in self._clients:
            self._clients.remove(conn)
        for sysid in [s for s, route in self._routes.items() if route is conn]:
            del self._routes[sysid]
        if self.endpoint.mode == "tcp" and not self._closed:
            self._next_attempt_s = time.monotonic() + self._backoff_s
            self._backoff_s = min(self._backoff_s * 2.0, self.reconnect_max_s)


def _reason(exc: OSError) -> str:
    if isinstance(exc, socket.gaierror):
        return f"cannot resolve host ({exc.strerror or exc})"
    return str(exc.strerror or exc)
