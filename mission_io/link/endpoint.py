"""Link endpoint URLs: ``MODE:HOST:PORT`` parsed into an `Endpoint` (the modes: `mission_io.link`)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from mission_io.errors import MissionIoError

__all__ = ["LISTEN_MODES", "MODES", "UDP_MODES", "Endpoint", "LinkError", "parse_endpoint"]

MODES = ("udpin", "udpout", "tcp", "tcpin")
UDP_MODES = ("udpin", "udpout")
LISTEN_MODES = ("udpin", "tcpin")
_ALIASES = {"udp": "udpin"}
_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?")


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
