"""The UDP transports of `Link`: ``udpout`` (one peer) and ``udpin`` (every system that sends to us).

One datagram holds whole frames (`parse_datagram`); one `poll()` reads at most
`MAX_DATAGRAMS_PER_POLL` of them. Routing and trust: `mission_io.link`.
"""

from __future__ import annotations

import socket

from mission_io.link.base import Link, Peer, link_error
from mission_io.link.frames import _verified, mavlink2, parse_datagram

__all__ = ["MAX_DATAGRAMS_PER_POLL", "UdpInLink", "UdpOutLink"]

_MAX_DATAGRAM = 65535
MAX_DATAGRAMS_PER_POLL = 256  # UDP datagrams read per poll(); a flood waits for the next poll


class _UdpLink(Link):
    """What both UDP modes share: one non-blocking socket, read a datagram at a time."""

    _sock: socket.socket

    def _open(self) -> None:
        self._peer: Peer | None = None  # udpout: the destination; udpin: the last address heard
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._place(sock)
        except OSError as exc:
            sock.close()
            raise link_error(self.endpoint, exc) from None
        sock.setblocking(False)
        self._sock = sock

    def _place(self, sock: socket.socket) -> None:
        """Bind (and connect) the new socket."""
        raise NotImplementedError

    def _close_transport(self) -> None:
        self._sock.close()

    @property
    def local_address(self) -> Peer | None:
        try:
            return self._sock.getsockname()[:2]
        except OSError:
            return None

    def fileno(self) -> int:
        return -1 if self._closed else self._sock.fileno()

    def _receive(self) -> list[mavlink2.MAVLink_message]:
        out: list[mavlink2.MAVLink_message] = []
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
                if _verified(msg):
                    self._heard(addr)
                self._hand_over(msg, out)
        return out  # more may be waiting: the next poll reads them, so one flood cannot hold the caller

    def _heard(self, addr: Peer) -> None:
        """A verified frame came from `addr`."""


class UdpOutLink(_UdpLink):
    """``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port and hear replies there; its
    socket is connected, so the kernel drops datagrams from anyone else."""

    mode = "udpout"

    def _place(self, sock: socket.socket) -> None:
        self._peer = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
        # Loopback peers are reached from loopback: nothing off the host can send to us.
        sock.bind(("127.0.0.1" if self._peer[0].startswith("127.") else "0.0.0.0", 0))
        # A connected UDP socket: the kernel drops datagrams from any other address, so a
        # flood of them neither costs us a read nor crowds the peer's frames out of the buffer.
        sock.connect(self._peer)

    @property
    def connected(self) -> bool:
        return not self._closed

    @property
    def peers(self) -> list[Peer]:
        return [self._peer] if self._peer is not None else []

    def _destinations(self, target: int) -> list[Peer]:
        return self.peers

    def _deliver(self, destination: Peer, raw: bytes) -> None:
        try:
            self._sock.send(raw)  # connected (BSD refuses sendto)
        except OSError:
            pass  # UDP: a send that fails is a lost frame, which the protocol already retries


class UdpInLink(_UdpLink):
    """``udpin:HOST:PORT`` (alias ``udp:``): bind HOST:PORT and talk to every system that sends to
    it, each at the address its valid frames come from."""

    mode = "udpin"
    routed = True

    def _place(self, sock: socket.socket) -> None:
        sock.bind((self.endpoint.host, self.endpoint.port))

    def _heard(self, addr: Peer) -> None:
        self._peer = addr

    @property
    def connected(self) -> bool:
        return not self._closed and bool(self._routes)

    @property
    def peers(self) -> list[Peer]:
        return list(dict.fromkeys(self._routes.values()))

    def _destinations(self, target: int) -> list[Peer]:
        routed = self._routed_destinations(target)
        return self.peers if routed is None else routed

    def _deliver(self, destination: Peer, raw: bytes) -> None:
        try:
            self._sock.sendto(raw, destination)
        except OSError:
            pass  # UDP: a send that fails is a lost frame, which the protocol already retries

    def _poll_while_waiting(self) -> None:
        self._pending.extend(self._receive())
