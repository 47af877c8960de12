"""A loss-injecting UDP proxy for MAVLink: put a bad radio between a ground station and a vehicle.

MAVLink over UDP is one frame (or a few) per datagram, so the proxy works on datagrams and never
parses them. A ground station talks to the proxy instead of the vehicle; the proxy forwards to
the vehicle from a socket of its own and sends the vehicle's replies back to the last ground
address it heard (one ground station at a time, as a radio modem would)::

    ground station --udpout--> 127.0.0.1:PROXYPORT [proxy] --> vehicle HOST:PORT
                   <--------------------------------------------- replies

Per direction (``up`` = ground -> vehicle, ``down`` = vehicle -> ground) an `Impairment` says
what happens to each datagram (drop, duplicate, reorder, delay: see `mission_io.impairment`,
which a lossy `mission_io.link.Link` uses too). Deterministic: each direction has its own
`mission_io.impairment.LossSimulator` seeded by ``seed`` and the direction's name, so the same
seed and the same datagrams (in the order each direction received them) give the same drops,
copies and holds, whatever the timing.

In Python (a background thread; a context manager)::

    with LossyProxy("127.0.0.1:14560", up=Impairment(drop=0.3), down=Impairment(drop=0.3), seed=1) as proxy:
        link = Link(proxy.url)               # "udpout:127.0.0.1:PORT", PORT = proxy.port
        ...
        proxy.stats.up.dropped               # counters per direction, see `DirectionStats`

As a command (prints the port it listens on; Ctrl-C prints the counters)::

    python -m mission_io.proxy --to 127.0.0.1:14560 --drop 0.1 [--duplicate P] [--reorder P]
        [--delay-ms D] [--jitter-ms J] [--seed N] [--listen 127.0.0.1:0]

Each impairment option takes one value for both directions, or ``UP,DOWN`` (e.g. ``--drop 0.3,0``
loses only what the ground station sends). Bad arguments: one line on stderr, exit code 2.

One thread, one ``select`` over the two sockets and a wake-up pipe; each wake reads at most
`MAX_DATAGRAMS_PER_WAKE` datagrams per socket and then sends what is due, so a flood in one
direction cannot starve the other or the timers.
"""

from __future__ import annotations

import argparse
import heapq
import math
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import NoReturn

from mission_io.impairment import (
    DirectionStats,
    Impairment,
    LossSimulator,
    ProxyError,
    Send,
    bounds_text,
    within_bounds,
)

__all__ = [
    "DirectionStats",
    "Impairment",
    "LossyProxy",
    "MAX_DATAGRAMS_PER_WAKE",
    "ProxyError",
    "ProxyStats",
    "main",
    "parse_host_port",
]

PROG = "mission_io.proxy"
MAX_DATAGRAMS_PER_WAKE = 256
_MAX_DATAGRAM = 65535
_UP, _DOWN = "up", "down"


@dataclass
class ProxyStats:
    """``up``: ground -> vehicle; ``down``: vehicle -> ground."""

    up: DirectionStats = field(default_factory=DirectionStats)
    down: DirectionStats = field(default_factory=DirectionStats)

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {_UP: self.up.as_dict(), _DOWN: self.down.as_dict()}


def parse_host_port(text: str, *, what: str = "address", allow_port_zero: bool = False) -> tuple[str, int]:
    """'127.0.0.1:14560' (or 'udpout:127.0.0.1:14560', 'localhost:14560') -> ('127.0.0.1', 14560)."""
    raw = text.strip()
    for prefix in ("udpout://", "udpin://", "udp://", "udpout:", "udpin:", "udp:"):
        if raw.lower().startswith(prefix):
            raw = raw[len(prefix) :]
            break
    host, sep, port_text = raw.rpartition(":")
    if not sep or not host:
        raise ProxyError(f"{what} {text!r} is not HOST:PORT (e.g. 127.0.0.1:14560)")
    try:
        port = int(port_text)
    except ValueError:
        raise ProxyError(f"{what} {text!r}: port {port_text!r} is not a number") from None
    low = 0 if allow_port_zero else 1
    if not low <= port <= 65535:
        raise ProxyError(f"{what} {text!r}: port {port} is outside {low}..65535")
    try:
        address = socket.gethostbyname(host)
    except (OSError, UnicodeError):
        raise ProxyError(f"{what} {text!r}: unknown host {host!r}") from None
    return address, port


class LossyProxy:
    """The proxy as a background thread: `start()`, `stop()`, or ``with LossyProxy(...) as p``.

    `to` is the vehicle ("HOST:PORT", or a (host, port) tuple). `up` / `down` are the
    impairments of ground -> vehicle and vehicle -> ground; `impairment` sets both at once.
    `listen` is where ground stations send to (port 0: the OS picks; see `port` and `url`).
    """

    def __init__(
        self,
        to: str | tuple[str, int],
        *,
        impairment: Impairment | None = None,
        up: Impairment | None = None,
        down: Impairment | None = None,
        seed: int = 0,
        listen: str | tuple[str, int] = ("127.0.0.1", 0),
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ProxyError(f"seed {seed!r} is not an integer")
        both = impairment or Impairment()
        self.up = up or both
        self.down = down or both
        self.seed = seed
        self.vehicle_address = parse_host_port(to, what="vehicle address") if isinstance(to, str) else to
        listen_address = (
            parse_host_port(listen, what="listen address", allow_port_zero=True) if isinstance(listen, str) else listen
        )
        self.stats = ProxyStats()
        self._lock = threading.Lock()
        self._directions = {
            _UP: LossSimulator(self.up, f"{PROG}:{seed}:{_UP}", self.stats.up),
            _DOWN: LossSimulator(self.down, f"{PROG}:{seed}:{_DOWN}", self.stats.down),
        }
        self._queue: list[tuple[float, int, str, bytes]] = []  # (send time, order, direction, data)
        self._order = 0
        self._ground_peer: tuple[str, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self.error: BaseException | None = None
        self._ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._wake_r, self._wake_w = socket.socketpair()
        try:
            self._ground.bind(listen_address)
            self._vehicle.bind(("0.0.0.0" if self.vehicle_address[0] != "127.0.0.1" else "127.0.0.1", 0))
        except OSError as exc:
            self._close_sockets()
            raise ProxyError(
                f"cannot listen on {listen_address[0]}:{listen_address[1]}: {exc.strerror or exc}"
            ) from None
        for sock in (self._ground, self._vehicle, self._wake_r):
            sock.setblocking(False)
        for sock in (self._ground, self._vehicle):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)

    # --- the public face ----------------------------------------------------------------------

    @property
    def host(self) -> str:
        return self._ground.getsockname()[0]

    @property
    def port(self) -> int:
        """The port ground stations send to."""
        return int(self._ground.getsockname()[1])

    @property
    def url(self) -> str:
        """The endpoint a ground station (mission_io.link.Link, the planner) uses: udpout:HOST:PORT."""
        return f"udpout:{self.host}:{self.port}"

    @property
    def ground_peer(self) -> tuple[str, int] | None:
        """The ground station the vehicle's datagrams go to: the last one heard."""
        return self._ground_peer

    def snapshot(self) -> ProxyStats:
        """A consistent copy of the counters (`stats` itself changes while the thread runs)."""
        with self._lock:
            return ProxyStats(replace(self.stats.up), replace(self.stats.down))

    def start(self) -> LossyProxy:
        if self._thread is not None:
            raise ProxyError("the proxy was started already")
        self._thread = threading.Thread(target=self._run, name=f"lossy-proxy-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close the sockets (idempotent). Datagrams still queued are dropped."""
        self._stopping = True
        thread = self._thread
        if thread is not None and thread.is_alive():
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
            thread.join(timeout_s)
        if thread is None or not thread.is_alive():
            self._close_sockets()

    def __enter__(self) -> LossyProxy:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # --- the loop -------------------------------------------------------------------------

    def _close_sockets(self) -> None:
        for sock in (self._ground, self._vehicle, self._wake_r, self._wake_w):
            sock.close()

    def _run(self) -> None:
        try:
            while not self._stopping:
                timeout = self._next_timeout()
                ready, _, _ = select.select([self._ground, self._vehicle, self._wake_r], [], [], timeout)
                now = time.monotonic()
                with self._lock:
                    if self._ground in ready:
                        self._read(self._ground, _UP, now)
                    if self._vehicle in ready:
                        self._read(self._vehicle, _DOWN, now)
                    for name, direction in self._directions.items():
                        self._schedule(name, direction.expire(now))
                    self._send_due(time.monotonic())
                if self._wake_r in ready:
                    try:
                        self._wake_r.recv(64)
                    except OSError:
                        pass
        except Exception as exc:  # noqa: BLE001 - kept for the owner to see; the thread must end quietly
            self.error = exc
            raise

    def _next_timeout(self) -> float:
        due = [self._queue[0][0]] if self._queue else []
        due += [d.due_s for d in self._directions.values() if d.due_s is not None]
        if not due:
            return 0.5
        return max(0.0, min(due) - time.monotonic())

    def _read(self, sock: socket.socket, direction: str, now: float) -> None:
        state = self._directions[direction]
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ECONNREFUSED after an ICMP from a vehicle that is not up yet
            if direction == _UP:
                self._ground_peer = addr
            elif addr != self.vehicle_address:
                continue  # not the vehicle: whoever it is, it is not on this link
            self._schedule(direction, state.decide(data, now))

    def _schedule(self, direction: str, sends: list[Send]) -> None:
        for when, data in sends:
            heapq.heappush(self._queue, (when, self._order, direction, data))
            self._order += 1

    def _send_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._queue)
            stats = self._directions[direction].stats
            if direction == _UP:
                target, sock = self.vehicle_address, self._vehicle
            else:
                target, sock = self._ground_peer, self._ground
                if target is None:
                    stats.unroutable += 1
                    continue
            try:
                sock.sendto(data, target)
            except OSError:
                stats.dropped += 1  # the OS refused it (a full buffer, an ICMP error): lost on the wire
                continue
            stats.forwarded += 1


# --------------------------------------------------------------------------------------------
# The command


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _pair(text: str, option: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) not in (1, 2):
        raise ProxyError(f"{option} {text!r} is not VALUE or UP,DOWN")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ProxyError(f"{option} {text!r} is not a number (VALUE or UP,DOWN)") from None
    return (values[0], values[-1])


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(
        prog=f"python -m {PROG}",
        description="A loss-injecting UDP proxy for MAVLink: ground stations send to the port it prints, "
        "it forwards to the vehicle (--to) and sends the vehicle's replies back to the last ground station heard. "
        "Impairment options take VALUE (both directions) or UP,DOWN (ground->vehicle, vehicle->ground).",
    )
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="the vehicle's UDP address, e.g. 127.0.0.1:14560")
    p.add_argument(
        "--listen",
        default="127.0.0.1:0",
        metavar="HOST:PORT",
        help="where to listen (default %(default)s: a free port)",
    )
    p.add_argument("--drop", default="0", metavar="P", help="probability that a datagram is lost (default 0)")
    p.add_argument(
        "--duplicate", default="0", metavar="P", help="probability that a datagram is sent twice (default 0)"
    )
    p.add_argument(
        "--reorder",
        default="0",
        metavar="P",
        help="probability that a datagram is held and sent after the next (default 0)",
    )
    p.add_argument("--delay-ms", default="0", metavar="MS", help="fixed delay of every datagram, ms (default 0)")
    p.add_argument("--jitter-ms", default="0", metavar="MS", help="extra random delay, uniform in [0, MS] (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed: the same seed, the same losses (default 0)")
    p.add_argument(
        "--stats-every-s",
        type=float,
        default=0.0,
        metavar="S",
        help="print the counters every S seconds (default: only at exit)",
    )
    return p


def _impairments(args: argparse.Namespace) -> tuple[Impairment, Impairment]:
    values = {
        "drop": _pair(args.drop, "--drop"),
        "duplicate": _pair(args.duplicate, "--duplicate"),
        "reorder": _pair(args.reorder, "--reorder"),
        "delay_ms": _pair(args.delay_ms, "--delay-ms"),
        "jitter_ms": _pair(args.jitter_ms, "--jitter-ms"),
    }
    option = {
        "drop": "--drop",
        "duplicate": "--duplicate",
        "reorder": "--reorder",
        "delay_ms": "--delay-ms",
        "jitter_ms": "--jitter-ms",
    }
    for name, (a, b) in values.items():
        for v in (a, b):
            if not within_bounds(name, v):
                raise ProxyError(f"{option[name]} {v:g} is outside {bounds_text(name)}")
    up = Impairment(**{k: v[0] for k, v in values.items()})
    down = Impairment(**{k: v[1] for k, v in values.items()})
    return up, down


def _format_stats(stats: ProxyStats) -> str:
    def one(s: DirectionStats) -> str:
        return (
            f"{s.received} in, {s.forwarded} out, {s.dropped} dropped, {s.duplicated} duplicated, "
            f"{s.reordered} reordered, {s.delayed} delayed"
        )

    return f"ground->vehicle: {one(stats.up)}; vehicle->ground: {one(stats.down)}"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        up, down = _impairments(args)
        if args.seed < 0:
            raise ProxyError(f"--seed {args.seed} must be >= 0")
        if not math.isfinite(args.stats_every_s) or args.stats_every_s < 0:
            raise ProxyError(f"--stats-every-s {args.stats_every_s:g} must be >= 0")
        to = parse_host_port(args.to, what="--to")
        proxy = LossyProxy(
            to,
            up=up,
            down=down,
            seed=args.seed,
            listen=parse_host_port(args.listen, what="--listen", allow_port_zero=True),
        )
    except ProxyError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{PROG}: listening on udp {proxy.host}:{proxy.port} (ground stations: udpout:{proxy.host}:{proxy.port}), "
        f"forwarding to {to[0]}:{to[1]}, seed {args.seed}",
        flush=True,
    )

    def on_signal(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    proxy.start()
    try:
        while True:
            time.sleep(args.stats_every_s or 3600.0)
            if args.stats_every_s:
                print(f"{PROG}: {_format_stats(proxy.snapshot())}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the summary short
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        proxy.stop()
    print(f"{PROG}: {_format_stats(proxy.stats)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
