"""MAVLink 2 over UDP, TCP or serial: one `Link` per endpoint, with hooks that see every frame in and out.

`Link(url, ...)` makes the class of the URL's transport, as pymavlink's mavutil has one per
transport: `UdpOutLink`, `UdpInLink` (`mission_io.link.udp`), `TcpLink`, `TcpInLink`
(`mission_io.link.tcp`), `SerialLink` (`mission_io.link.serial`), all subclasses of `Link`
(`mission_io.link.base`); `parse_endpoint`
(`mission_io.link.endpoint`) reads the URL and `mission_io.link.frames` holds the codec and
the parsers.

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
- ``serial:DEVICE:BAUD`` (MAVProxy's ``DEVICE,BAUD`` too: ``/dev/ttyUSB0,57600``) - a serial
  device through pyserial (a telemetry radio, a USB autopilot), one peer: see
  `mission_io.link.serial` (reopening a device that went away, the send queue, the rate).
  `Link.describe()` says the link in words and, for serial, its rate (`bytes_per_s`, `rate_text`).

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

from mission_io.link.base import ROUTE_HOLD_S, Link, Peer
from mission_io.link.endpoint import LISTEN_MODES, MODES, UDP_MODES, Endpoint, LinkError, parse_endpoint
from mission_io.link.frames import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    MessageHook,
    SequenceCounter,
    _StreamParser,
    _verified,
    mavlink2,
    new_codec,
    parse_datagram,
    target_of,
)
from mission_io.link.serial import MAX_SERIAL_QUEUE, SerialLink, check_serial_device, serial_bytes_per_s
from mission_io.link.tcp import CONNECT_TIMEOUT_S, MAX_TCP_CLIENTS, MAX_TCP_QUEUE, TcpInLink, TcpLink
from mission_io.link.udp import MAX_DATAGRAMS_PER_POLL, UdpInLink, UdpOutLink

__all__ = [
    "CONNECT_TIMEOUT_S",
    "Endpoint",
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "LISTEN_MODES",
    "Link",
    "LinkError",
    "MAX_DATAGRAMS_PER_POLL",
    "MAX_SERIAL_QUEUE",
    "MAX_TCP_CLIENTS",
    "MAX_TCP_QUEUE",
    "MODES",
    "MessageHook",
    "Peer",
    "ROUTE_HOLD_S",
    "SequenceCounter",
    "SerialLink",
    "TcpInLink",
    "TcpLink",
    "UDP_MODES",
    "UdpInLink",
    "UdpOutLink",
    "_StreamParser",
    "_verified",
    "check_serial_device",
    "mavlink2",
    "new_codec",
    "parse_datagram",
    "parse_endpoint",
    "serial_bytes_per_s",
    "target_of",
]
