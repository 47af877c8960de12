"""MAVLink 2 frames: the codec, one UDP datagram's parse, a TCP stream's parse, the seq counter.

pymavlink's `mavutil` speaks MAVLink 1 unless MAVLINK20=1 was set before its import, and drops
`mission_type` in v1; this module uses the v2 `common` dialect directly, so it is MAVLink 2
whatever the environment says.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

from mission_io.link.endpoint import LinkError

__all__ = [
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "MessageHook",
    "SequenceCounter",
    "mavlink2",
    "new_codec",
    "parse_datagram",
    "target_of",
]

MessageHook = Callable[[mavlink2.MAVLink_message, bytes], None]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink2.MAV_COMP_ID_MISSIONPLANNER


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
