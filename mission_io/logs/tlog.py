"""Export the recorded MAVLink frames as a tlog, as MAVProxy writes them."""

from __future__ import annotations

import struct
from pathlib import Path

from mission_io.logs.read import raw_frames
from mission_io.logs.records import LogError

__all__ = ["write_tlog"]

_TLOG_TIME = struct.Struct(">Q")


def write_tlog(
    log_path: str | Path,
    out_path: str | Path,
    *,
    direction: str | None = None,
    link: str | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> int:
    """Export the recorded frames as a tlog (8-byte big-endian microseconds + frame); return how many.

    ``direction`` ("rx"/"tx") and ``link`` keep only those frames, ``start_ns`` / ``end_ns`` only
    the frames logged in that window (both ends included); by default all are written, as
    MAVProxy's tlogs hold both directions.
    """
    frames = raw_frames(log_path)
    out = Path(out_path)
    written = 0
    try:
        with open(out, "wb") as f:
            for frame in frames:
                if (
                    (direction is None or frame.direction == direction)
                    and (link is None or frame.link == link)
                    and (start_ns is None or frame.log_time_ns >= start_ns)
                    and (end_ns is None or frame.log_time_ns <= end_ns)
                ):
                    f.write(_TLOG_TIME.pack(frame.log_time_ns // 1000))
                    f.write(frame.raw)
                    written += 1
    except OSError as error:
        raise LogError(f"cannot write tlog {out}: {error.strerror}") from error
    return written
