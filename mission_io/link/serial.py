"""The serial transport of `Link`: ``serial:DEVICE:BAUD`` (or MAVProxy's ``DEVICE,BAUD``), through pyserial.

A telemetry radio (SiK, RFD900), a USB autopilot or a pseudo-terminal: MAVLink frames on a byte
stream, parsed as TCP's are (`_StreamParser`: a frame may span reads, a corrupt one is
resynchronised one byte after its start). One peer, the device: every frame goes there, whatever
its target, and `address_of(sysid)` / `peers` name it as ``(device, baud)``.

- Opening: ``serial.Serial(device, baud, timeout=0, exclusive=True)`` (8N1, no flow control; the
  lock, flock on POSIX, keeps two programs from sharing one radio, each reading half of its bytes).
  A device that is missing, not a serial port, locked or cannot be opened raises `LinkError`
  naming the device and the OS's reason, before the Link exists; `check_serial_device` says the same from the file alone, without opening it (an
  open toggles DTR, which resets some boards), for a caller that checks its URLs before anything
  starts.
- Reading: non-blocking (timeout=0), at most `_MAX_SERIAL_READ` bytes a poll.
- Writing: frames are queued (at most `MAX_SERIAL_QUEUE` bytes, whole frames; beyond, they are
  dropped and counted in `frames_dropped`, as a radio's full buffer drops them) and written as the
  device takes them, without blocking (``os.write`` on the port's non-blocking descriptor:
  pyserial's own ``write`` with ``write_timeout=0`` spins while the device is full).
- The rate: `bytes_per_s` is what the line carries, baud / 10 (8N1: a start bit, 8 data bits, a
  stop bit); `describe()` says it ("serial /dev/ttyUSB0 at 57600 baud (5,760 bytes/s)"). A
  57,600-baud radio carries ~5,760 bytes/s both ways together on a half-duplex air link: size
  the telemetry streams for it.
- A device that goes away (a USB radio unplugged, the far end of a pty closed) is not an error:
  the Link closes it and opens it again after the back-off (``reconnect_min_s`` doubling up to
  ``reconnect_max_s``), as tcp reconnects; meanwhile frames sent are dropped and counted.
  `connected` says whether the device is open; `connections_made` counts the opens.
- fileno(): an epoll (or kqueue) descriptor holding the open device, stable for the Link's life
  (readable when bytes arrive; writable interest while the queue holds bytes), so
  ``select.select([link], ...)`` works as for the other transports.
"""

from __future__ import annotations

import errno
import os
import selectors
import stat
import time
from typing import Any

from mission_io.link.base import Link, Peer
from mission_io.link.endpoint import Endpoint, LinkError, parse_endpoint
from mission_io.link.frames import _StreamParser, _verified, mavlink2

__all__ = ["BITS_PER_BYTE", "MAX_SERIAL_QUEUE", "SerialLink", "check_serial_device", "serial_bytes_per_s"]

BITS_PER_BYTE = 10  # 8N1 on the wire: start bit, 8 data bits, stop bit
MAX_SERIAL_QUEUE = 64 * 1024  # bytes queued for a device that does not take them; beyond, frames are dropped
_MAX_SERIAL_READ = 1 << 20  # bytes read per poll()
_READ_CHUNK = 4096


def serial_bytes_per_s(baud: int) -> int:
    """What a serial line of `baud` carries, in bytes per second (8N1)."""
    return baud // BITS_PER_BYTE


def _reason(exc: BaseException) -> str:
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        text = os.strerror(code)
        if code in (errno.EACCES, errno.EPERM):
            text += " (read and write permission needed: on Linux, is the user in the dialout group?)"
        elif code in (errno.EAGAIN, errno.EWOULDBLOCK):
            text = "in use: another program holds its lock (MAVProxy, a ground station, another planner?)"
        return text
    text = str(exc) or type(exc).__name__
    if "Inappropriate ioctl" in text:  # pyserial's termios failure: no terminal behind the path
        return f"not a serial port ({text})"
    return text


def _open_error(endpoint: Endpoint, exc: BaseException) -> LinkError:
    return LinkError(f"cannot open serial device {endpoint.device} ({endpoint}): {_reason(exc)}")


def check_serial_device(url: str | Endpoint) -> None:
    """LinkError (one line, naming the device and the OS's reason) when a serial endpoint's device is
    missing, not a character device, or not readable and writable; nothing for other endpoints. The
    device is not opened."""
    endpoint = url if isinstance(url, Endpoint) else parse_endpoint(url)
    if endpoint.mode != "serial" or os.name != "posix":  # COM3 is no file to stat: the open tells
        return
    try:
        mode = os.stat(endpoint.device).st_mode
    except OSError as exc:
        raise _open_error(endpoint, exc) from None
    if not stat.S_ISCHR(mode):
        raise LinkError(
            f"cannot open serial device {endpoint.device} ({endpoint}): not a serial port (not a character device)"
        )
    if not os.access(endpoint.device, os.R_OK | os.W_OK):
        raise _open_error(endpoint, PermissionError(errno.EACCES, os.strerror(errno.EACCES)))


class SerialLink(Link):
    """``serial:DEVICE:BAUD``: one peer on a serial device, opened again after a back-off when it
    goes away (see the module docstring)."""

    mode = "serial"

    def _open(self) -> None:
        self._port: Any = None  # serial.Serial while the device is open
        self._parser = _StreamParser()
        self._queue = bytearray()
        self._events = 0
        self.bytes_sent = 0  # bytes the device took
        self.bytes_received = 0
        self._backoff_s = self.reconnect_min_s
        self._next_attempt_s = 0.0
        self._selector = selectors.DefaultSelector()
        if not hasattr(self._selector, "fileno"):
            self._selector.close()
            raise LinkError(f"cannot open {self.endpoint}: serial links need epoll or kqueue")
        try:
            self._connect()
        except LinkError:
            self._selector.close()
            raise

    # --- the device -------------------------------------------------------------------------

    def _connect(self) -> None:
        """Open the device (LinkError if it cannot be)."""
        try:
            import serial  # pyserial
        except ImportError:
            raise LinkError(f"cannot open {self.endpoint}: serial links need pyserial (pip install pyserial)") from None
        check_serial_device(self.endpoint)
        try:
            port = serial.Serial(
                self.endpoint.device,
                self.endpoint.baud,
                timeout=0,
                write_timeout=0,
                exclusive=True if os.name == "posix" else None,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise _open_error(self.endpoint, exc) from None
        self._port = port
        self._parser = _StreamParser()
        self._queue.clear()
        self.connections_made += 1
        self._events = 0
        self._watch()

    def _service(self, now: float) -> None:
        """While the device is closed: open it again when the back-off is over."""
        if self._closed or self._port is not None or now < self._next_attempt_s:
            return
        try:
            self._connect()
        except LinkError:
            self._next_attempt_s = now + self._backoff_s
            self._backoff_s = min(self._backoff_s * 2.0, self.reconnect_max_s)

    def _drop(self) -> None:
        """The device went away (read or write failed): close it; `_service` opens it again later."""
        port, self._port = self._port, None
        if port is None:
            return
        if self._events:
            try:
                self._selector.unregister(port.fileno())
            except (KeyError, ValueError, OSError):
                pass
            self._events = 0
        try:
            port.close()
        except Exception:  # a device already gone may fail its close too
            pass
        self._queue.clear()
        self._routes.clear()
        self._next_attempt_s = time.monotonic() + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2.0, self.reconnect_max_s)

    def _watch(self) -> None:
        if self._port is None:
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if self._queue else 0)
        if events == self._events:
            return
        try:
            if self._events:
                self._selector.modify(self._port.fileno(), events)
            else:
                self._selector.register(self._port.fileno(), events)
            self._events = events
        except (OSError, ValueError, KeyError):
            pass

    def _close_transport(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
        self._selector.close()

    # --- what Link asks of a transport ------------------------------------------------------

    @property
    def bytes_per_s(self) -> int:
        return serial_bytes_per_s(self.endpoint.baud)

    @property
    def rate_text(self) -> str:
        return f"{self.endpoint.baud} baud ({self.bytes_per_s:,} bytes/s)"

    def describe(self) -> str:
        return f"serial {self.endpoint.device} at {self.rate_text}"

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting for the device to take them (at most MAX_SERIAL_QUEUE)."""
        return len(self._queue)

    @property
    def local_address(self) -> Peer | None:
        return None  # a device has no address of its own

    @property
    def connected(self) -> bool:
        if self._closed:
            return False
        self._service(time.monotonic())
        return self._port is not None

    @property
    def peers(self) -> list[Peer]:
        return [(self.endpoint.device, self.endpoint.baud)] if self._port is not None else []

    def fileno(self) -> int:
        return -1 if self._closed else self._selector.fileno()  # type: ignore[attr-defined]

    def _wake_in_s(self) -> float:
        if self._port is None and not self._closed:
            return max(0.0, self._next_attempt_s - time.monotonic())
        return super()._wake_in_s()

    def _destinations(self, target: int) -> list[Peer]:
        if not self._closed:
            self._service(time.monotonic())
        return self.peers

    def _deliver(self, destination: Peer, raw: bytes) -> None:
        if len(self._queue) + len(raw) > MAX_SERIAL_QUEUE:
            self.frames_dropped += 1  # the device does not take them: drop whole frames, keep the stream whole
            return
        self._queue += raw
        self._flush()

    def _flush(self) -> None:
        while self._queue and self._port is not None:
            try:
                sent = os.write(self._port.fileno(), self._queue)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop()
                return
            if sent <= 0:
                break
            self.bytes_sent += sent
            del self._queue[:sent]
        self._watch()

    def _receive(self) -> list[mavlink2.MAVLink_message]:
        self._service(time.monotonic())
        out: list[mavlink2.MAVLink_message] = []
        if self._port is None:
            return out
        self._flush()
        total = 0
        while self._port is not None and total < _MAX_SERIAL_READ:
            try:
                data = self._port.read(_READ_CHUNK)
            except Exception:  # serial.SerialException, OSError: the device went away
                self._drop()
                break
            if not data:
                break
            total += len(data)
            self.bytes_received += len(data)
            msgs, bad = self._parser.feed(data)
            self.bad_frames += bad
            source = (self.endpoint.device, self.endpoint.baud)
            for msg in msgs:
                if self._lost(msg.get_msgbuf()) or not self._admit(msg, source):
                    continue
                if _verified(msg):
                    self._backoff_s = self.reconnect_min_s  # a peer that speaks: reset the back-off
                self._hand_over(msg, out)
        return out
