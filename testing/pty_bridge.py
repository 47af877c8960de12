"""Two serial devices joined by a simulated radio: pseudo-terminals, for tests without hardware or socat.

    with PtyBridge(baud=57600) as bridge:
        link = Link(f"serial:{bridge.device_a}:57600")         # one end (planner serve's --vehicle)
        # sim_vehicle --serial {bridge.device_b}:57600          # the other end
        ...
        bridge.max_bytes_per_s()                               # never above bridge.bytes_per_s

`PtyBridge` opens two pty pairs (os.openpty, so the devices are the OS's choice, /dev/pts/N) and a
thread copies bytes between the two master ends, limited to what a radio of `baud` carries: a
token bucket of baud / 10 bytes per second (8N1), `burst_s` of it deep, and within each second of
the bridge's clock never more than that many bytes (so the per-second counts it keeps can be
checked against the rate exactly). ``half_duplex=True`` makes both directions share one bucket, as
a SiK radio's air link does; by default each direction has its own, as a serial line. Bytes wait in
a `buffer_bytes` buffer per direction; while it is full the bridge stops reading that side, so the
sender's pty fills and its writes block (or return EAGAIN), as on a UART. ``loss_rate`` drops each
byte with that probability (seeded by ``seed``; off by default), as a noisy radio garbles frames.

The slave ends are put in raw mode at once and kept open by the bridge until `close()` (a master
whose slave is closed reads EIO), so a device may be opened, closed and opened again. `close()`
stops the thread and closes every descriptor; the context manager does it on any exit.
"""

from __future__ import annotations

import os
import random
import select
import threading
import time
import tty
from collections import Counter

__all__ = ["BITS_PER_BYTE", "PtyBridge"]

BITS_PER_BYTE = 10  # 8N1
_TICK_S = 0.005  # how often the bridge moves bytes while some wait


class _Direction:
    """One way through the bridge: read from `src` (a master), write to `dst` (the other master)."""

    def __init__(self, name: str, src: int, dst: int) -> None:
        self.name = name
        self.src = src
        self.dst = dst
        self.buffer = bytearray()
        self.forwarded = 0  # bytes written to dst
        self.lost = 0  # bytes dropped by loss_rate


class PtyBridge:
    """Two pty devices (`device_a`, `device_b`) joined by a rate-limited byte copier (module docstring)."""

    def __init__(
        self,
        baud: int = 57600,
        *,
        half_duplex: bool = False,
        burst_s: float = 0.02,
        buffer_bytes: int = 4096,
        loss_rate: float = 0.0,
        seed: int = 0,
    ) -> None:
        if baud < BITS_PER_BYTE or not 0.0 <= loss_rate < 1.0 or burst_s <= 0 or buffer_bytes <= 0:
            raise ValueError(
                f"bad bridge settings: baud {baud}, loss {loss_rate}, burst {burst_s}, buffer {buffer_bytes}"
            )
        self.baud = baud
        self.bytes_per_s = baud // BITS_PER_BYTE
        self.half_duplex = half_duplex
        self.buffer_bytes = buffer_bytes
        self.loss_rate = loss_rate
        self._rng = random.Random(seed)
        self._capacity = max(1.0, self.bytes_per_s * burst_s)
        self._fds: list[int] = []
        try:
            master_a, slave_a = os.openpty()
            self._fds += [master_a, slave_a]
            master_b, slave_b = os.openpty()
            self._fds += [master_b, slave_b]
            for fd in (slave_a, slave_b):
                tty.setraw(fd)  # no echo, no line editing, from the first byte
            for fd in (master_a, master_b):
                os.set_blocking(fd, False)
            self.device_a = os.ttyname(slave_a)
            self.device_b = os.ttyname(slave_b)
            self._wake_r, self._wake_w = os.pipe()
            self._fds += [self._wake_r, self._wake_w]
        except BaseException:
            self._close_fds()
            raise
        self._directions = [_Direction("a->b", master_a, master_b), _Direction("b->a", master_b, master_a)]
        # one bucket per direction, or one shared (half duplex): tokens and this second's count
        self._buckets = 1 if half_duplex else 2
        self._tokens = [self._capacity] * self._buckets
        self._window_bytes = [0] * self._buckets
        self._window = 0
        self.per_second: list[Counter[int]] = [Counter() for _ in range(self._buckets)]
        self._lock = threading.Lock()
        self._running = True
        self._t0 = time.monotonic()
        self._refilled = self._t0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pty-bridge", daemon=True)
        self._thread.start()

    # --- what a test reads --------------------------------------------------------------------

    def bytes_forwarded(self) -> dict[str, int]:
        """Bytes delivered each way so far, {'a->b': n, 'b->a': n}."""
        with self._lock:
            return {d.name: d.forwarded for d in self._directions}

    def bytes_lost(self) -> int:
        with self._lock:
            return sum(d.lost for d in self._directions)

    def max_bytes_per_s(self) -> int:
        """The most bytes the bridge carried in one second of its clock (per bucket: a direction, or
        both with half_duplex); never above `bytes_per_s`."""
        with self._lock:
            return max((max(c.values(), default=0) for c in self.per_second), default=0)

    def seconds(self) -> float:
        return time.monotonic() - self._t0

    # --- the copier ---------------------------------------------------------------------------

    def _bucket(self, index: int) -> int:
        return 0 if self.half_duplex else index

    def _refill(self, now: float) -> None:
        window = int((now - self._t0) // 1.0)
        if window != self._window:
            self._window = window
            self._window_bytes = [0] * self._buckets
        elapsed, self._refilled = now - self._refilled, now
        self._tokens = [min(self._capacity, t + elapsed * self.bytes_per_s) for t in self._tokens]

    def _read(self, d: _Direction) -> None:
        room = self.buffer_bytes - len(d.buffer)
        if room <= 0:
            return
        try:
            data = os.read(d.src, room)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # EIO: no slave open (cannot happen while we hold it); nothing to read
        if self.loss_rate > 0:
            kept = bytes(b for b in data if self._rng.random() >= self.loss_rate)
            d.lost += len(data) - len(kept)
            data = kept
        d.buffer += data

    def _write(self, index: int, d: _Direction) -> None:
        bucket = self._bucket(index)
        allowed = min(len(d.buffer), int(self._tokens[bucket]), self.bytes_per_s - self._window_bytes[bucket])
        if allowed <= 0:
            return
        try:
            sent = os.write(d.dst, bytes(d.buffer[:allowed]))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        del d.buffer[:sent]
        d.forwarded += sent
        self._tokens[bucket] -= sent
        self._window_bytes[bucket] += sent
        self.per_second[bucket][self._window] += sent

    def _run(self) -> None:
        try:
            while self._running:
                waiting = any(d.buffer for d in self._directions)
                readers = [d.src for d in self._directions if len(d.buffer) < self.buffer_bytes]
                ready, _, _ = select.select([*readers, self._wake_r], [], [], _TICK_S if waiting else 0.25)
                if self._wake_r in ready:
                    break
                with self._lock:
                    now = time.monotonic()
                    self._refill(now)
                    for i, d in enumerate(self._directions):
                        if d.src in ready:
                            self._read(d)
                        self._write(i, d)
        except BaseException as exc:  # a test reads it: the bridge must not die silently
            self.error = exc

    # --- the end ------------------------------------------------------------------------------

    def close(self) -> None:
        if self._running:
            self._running = False
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
            self._thread.join(timeout=5)
        self._close_fds()

    def _close_fds(self) -> None:
        fds, self._fds = self._fds, []
        for fd in fds:
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyBridge:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        rate = f"{self.baud} baud ({self.bytes_per_s:,} bytes/s{', half duplex' if self.half_duplex else ''})"
        return f"<PtyBridge {self.device_a} <-> {self.device_b} at {rate}>"
