"""Link endpoint URLs: ``MODE:HOST:PORT`` parsed into an `Endpoint` (the modes: `mission_io.link`).

A serial port is ``serial:DEVICE:BAUD`` (``serial://DEVICE:BAUD`` too), or MAVProxy's
``DEVICE,BAUD`` (``/dev/ttyUSB0,57600``, ``COM3,57600``); its `Endpoint` holds the device in
``host`` and the baud rate in ``port`` (read them as `Endpoint.device` and `Endpoint.baud`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from mission_io.errors import MissionIoError

__all__ = ["LISTEN_MODES", "MAX_BAUD", "MIN_BAUD", "MODES", "UDP_MODES", "Endpoint", "LinkError", "parse_endpoint"]

MODES = ("udpin", "udpout", "tcp", "tcpin", "serial")
UDP_MODES = ("udpin", "udpout")
LISTEN_MODES = ("udpin", "tcpin")
_ALIASES = {"udp": "udpin"}
_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?")
# MAVProxy's serial form: DEVICE,BAUD (a path or a COM port, no mode prefix)
_MAVPROXY_SERIAL = re.compile(r"(?P<device>[^,\s]+),(?P<baud>[^,]*)")
MIN_BAUD, MAX_BAUD = 50, 20_000_000
_SERIAL_EXAMPLE = "e.g. serial:/dev/ttyUSB0:57600 or /dev/ttyUSB0,57600"


class LinkError(MissionIoError, OSError):
    """An endpoint that cannot be parsed, opened or used."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed endpoint URL: mode 'udpout', 'udpin', 'tcp', 'tcpin' or 'serial', host and port
    (serial: the device and the baud rate)."""

    mode: str
    host: str
    port: int

    @property
    def transport(self) -> str:
        """'udp', 'tcp' or 'serial'."""
        if self.mode == "serial":
            return "serial"
        return "udp" if self.mode in UDP_MODES else "tcp"

    @property
    def device(self) -> str:
        """serial: the device path (``host``)."""
        return self.host

    @property
    def baud(self) -> int:
        """serial: the baud rate (``port``)."""
        return self.port

    @property
    def listens(self) -> bool:
        """True for udpin and tcpin (bind HOST:PORT), False for udpout and tcp (reach HOST:PORT)."""
        return self.mode in LISTEN_MODES

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(url: str, *, modes: Sequence[str] = MODES) -> Endpoint:
    """'udpout:127.0.0.1:14560', 'udpin://0.0.0.0:14550', 'tcp:127.0.0.1:5760',
    'serial:/dev/ttyUSB0:57600', '/dev/ttyUSB0,57600' ... -> Endpoint.

    ``modes`` narrows the accepted modes (e.g. ``UDP_MODES`` for a caller that speaks UDP only);
    ``udp`` is an alias of ``udpin``. Raises LinkError with one line naming the bad part.
    """
    if not isinstance(url, str):
        raise LinkError(f"endpoint {url!r} is not a string")
    example = "e.g. udpin:0.0.0.0:14550, udpout:127.0.0.1:14560, tcp:127.0.0.1:5760 or serial:/dev/ttyUSB0:57600"
    text = url.strip()
    mavproxy = _MAVPROXY_SERIAL.fullmatch(text)
    if mavproxy is not None and (mavproxy["device"].startswith(("/", "\\")) or ":" not in mavproxy["device"]):
        mode_text, mode, device, baud_text = "serial", "serial", mavproxy["device"], mavproxy["baud"]
    else:
        mode_text, sep, rest = text.partition(":")
        if not sep or not mode_text:
            if text.startswith("/"):
                raise LinkError(f"endpoint {url!r}: a serial device needs its baud rate ({_SERIAL_EXAMPLE})")
            raise LinkError(f"endpoint {url!r} is not MODE:HOST:PORT ({example})")
        if rest.startswith("//"):
            rest = rest[2:]
        mode = _ALIASES.get(mode_text.lower(), mode_text.lower())
        if mode != "serial":
            return _network_endpoint(url, mode_text, mode, rest, modes, example)
        device, sep, baud_text = rest.rpartition(":")
        if not sep:
            raise LinkError(f"endpoint {url!r} is not serial:DEVICE:BAUD ({_SERIAL_EXAMPLE})")
    _check_mode(url, mode_text, mode, modes)
    return _serial_endpoint(url, device, baud_text)


def _check_mode(url: str, mode_text: str, mode: str, modes: Sequence[str]) -> None:
    if mode not in modes:
        names = ", ".join(sorted({*modes, *(alias for alias, m in _ALIASES.items() if m in modes)}))
        raise LinkError(f"endpoint {url!r}: mode {mode_text!r} is not one of {names}")


def _serial_endpoint(url: str, device: str, baud_text: str) -> Endpoint:
    if not device:
        raise LinkError(f"endpoint {url!r} has no serial device ({_SERIAL_EXAMPLE})")
    if any(c.isspace() or not c.isprintable() for c in device) or "," in device:
        raise LinkError(f"endpoint {url!r}: device {device!r} is not a device path")
    if not (baud_text.isascii() and baud_text.isdigit()):
        raise LinkError(f"endpoint {url!r}: baud rate {baud_text!r} is not a number ({_SERIAL_EXAMPLE})")
    baud = int(baud_text)
    if not MIN_BAUD <= baud <= MAX_BAUD:
        raise LinkError(f"endpoint {url!r}: baud rate {baud} is outside {MIN_BAUD}..{MAX_BAUD}")
    return Endpoint("serial", device, baud)


def _network_endpoint(url: str, mode_text: str, mode: str, rest: str, modes: Sequence[str], example: str) -> Endpoint:
    _check_mode(url, mode_text, mode, modes)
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
