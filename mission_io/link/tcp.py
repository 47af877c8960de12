"""The TCP transports of `Link`: ``tcp`` (a client that reconnects) and ``tcpin`` (a server).

Each connection keeps its own parse buffer (`_StreamParser`) and send queue (`MAX_TCP_QUEUE`
bytes); the Link's fileno() is an epoll/kqueue descriptor holding its live sockets. The
behaviour (reconnection, back-off, queueing): `mission_io.link`.
"""

from __future__ import annotations

import errno
import select
import selectors
import socket
import time

from mission_io.link.base import Link, Peer, link_error
from mission_io.link.endpoint import LinkError
from mission_io.link.frames import _StreamParser, _verified, mavlink2

__all__ = ["CONNECT_TIMEOUT_S", "MAX_TCP_CLIENTS", "MAX_TCP_QUEUE", "TcpInLink", "TcpLink"]

CONNECT_TIMEOUT_S = 5.0  # a tcp connect that has not completed by then is abandoned and retried
MAX_TCP_QUEUE = 1 << 20  # bytes queued for a tcp peer that does not read; beyond, frames are dropped
MAX_TCP_CLIENTS = 32  # a tcpin Link closes connections beyond this many
_MAX_TCP_READ = 1 << 20  # bytes read from one connection per poll(), so one peer cannot starve others
_RECV_CHUNK = 65536
_CONNECTING = (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY, errno.EINTR)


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


class _TcpLink(Link):
    """What both TCP modes share: the selector, the connections, reading, queueing, dropping."""

    def _open(self) -> None:
        self._clients: list[_Connection] = []  # tcpin: accepted; tcp: the one connection, if any
        selector = selectors.DefaultSelector()
        if not hasattr(selector, "fileno"):
            selector.close()
            raise LinkError(f"cannot open {self.endpoint}: tcp links need epoll or kqueue")
        self._selector = selector
        try:
            address = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
        except OSError as exc:
            self._selector.close()
            raise link_error(self.endpoint, exc) from None
        self._start(address)

    def _start(self, address: Peer) -> None:
        """Connect to, or listen on, `address` (resolved)."""
        raise NotImplementedError

    def _service(self, now: float) -> None:
        """TCP timers and events that need no data: connect, connect done, accept."""
        raise NotImplementedError

    def _close_transport(self) -> None:
        for conn in self._clients:
            conn.sock.close()
        self._clients = []
        self._selector.close()

    @property
    def local_address(self) -> Peer | None:
        sock = self._clients[0].sock if self._clients else None
        try:
            return sock.getsockname()[:2] if sock is not None else None
        except OSError:
            return None

    @property
    def connected(self) -> bool:
        if self._closed:
            return False
        self._service(time.monotonic())
        return any(conn.up for conn in self._clients)

    @property
    def peers(self) -> list[Peer]:
        return [conn.address for conn in self._clients if conn.up]

    def fileno(self) -> int:
        return -1 if self._closed else self._selector.fileno()  # type: ignore[attr-defined]

    def _transmit(self, raw: bytes, target: int) -> None:
        if not self._closed:
            self._service(time.monotonic())
        super()._transmit(raw, target)

    def _deliver(self, destination: _Connection, raw: bytes) -> None:
        self._queue(destination, raw)

    def _receive(self) -> list[mavlink2.MAVLink_message]:
        self._service(time.monotonic())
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
                if _verified(msg):
                    self._peer_spoke()
                self._hand_over(msg, out)

    def _peer_spoke(self) -> None:
        """A verified frame arrived (tcp: the back-off goes back to its minimum)."""

    def _watch(self, conn: _Connection, events: int) -> None:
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
        if conn.events:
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
        if not self._closed:
            self._dropped()

    def _dropped(self) -> None:
        """After a connection was dropped (tcp: schedule the reconnection)."""


class TcpLink(_TcpLink):
    """``tcp:HOST:PORT``: a client of a TCP server (SITL's 5760) that connects again after a
    back-off whenever the connection fails or drops."""

    mode = "tcp"

    def _start(self, address: Peer) -> None:
        self._address = address  # the server
        self._backoff_s = self.reconnect_min_s
        self._next_attempt_s = 0.0
        self._start_connect(time.monotonic())

    def _destinations(self, target: int) -> list[_Connection]:
        return list(self._clients)

    def _peer_spoke(self) -> None:
        self._backoff_s = self.reconnect_min_s  # a peer that speaks: reset the back-off

    def _wake_in_s(self) -> float:
        now = time.monotonic()
        if not self._clients:
            return max(0.0, self._next_attempt_s - now)
        conn = self._clients[0]
        if not conn.up:
            return max(0.0, conn.started_s + CONNECT_TIMEOUT_S - now)
        return super()._wake_in_s()

    def _service(self, now: float) -> None:
        if self._closed:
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

    def _dropped(self) -> None:
        self._next_attempt_s = time.monotonic() + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2.0, self.reconnect_max_s)


class TcpInLink(_TcpLink):
    """``tcpin:HOST:PORT``: listen for TCP clients (up to `MAX_TCP_CLIENTS`), routed as udpin."""

    mode = "tcpin"
    routed = True

    def _start(self, address: Peer) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(address)
            sock.listen(8)
        except OSError as exc:
            sock.close()
            self._selector.close()
            raise link_error(self.endpoint, exc) from None
        sock.setblocking(False)
        self._listener = sock
        self._selector.register(sock, selectors.EVENT_READ)

    def _close_transport(self) -> None:
        self._listener.close()
        super()._close_transport()

    @property
    def local_address(self) -> Peer | None:
        try:
            return self._listener.getsockname()[:2]
        except OSError:
            return None

    def _destinations(self, target: int) -> list[_Connection]:
        routed = self._routed_destinations(target)
        return [conn for conn in self._clients if conn.up] if routed is None else routed

    def _service(self, now: float) -> None:
        if not self._closed:
            self._accept()

    def _accept(self) -> None:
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
