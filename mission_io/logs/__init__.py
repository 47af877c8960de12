"""Read MCAP recordings for replay, even cut or damaged ones; salvage them; export tlogs.

Modules: `read` (`LogReader`, `iter_log`, `scan_log`, `raw_frames`), `scan` (the pass past
damage, `LostRange`, `damage_text`), `salvage`, `tlog` (`write_tlog`); `records` and `summary`
hold the MCAP format they share.

A recording cut anywhere (a killed planner, a full disk) cannot be opened by mcap's seeking
reader. Everything here reads the file linearly instead, one record at a time (memory stays flat),
and yields every message of every chunk that reads back whole: each chunk is decompressed and its
CRC checked before any of its messages is used. A damaged record does not end the pass: reading
resynchronises past it (by its own length when that checks out, else at the next record the
summary's indexes name when the summary is whole, else at the next Chunk record found by
scanning forward whose CRC matches) and goes on. What was skipped is reported:

- ``lost_ranges``: a list of :class:`LostRange` (start, end byte offsets, end exclusive; chunks
  skipped; messages lost when the message indexes or the summary say; the reason),
- ``truncated``: the file ends early (no footer),
- ``damage``: all of it as one line, None for a whole file, e.g.
  ``damaged: bytes 123456-130000 unreadable (1 chunk skipped, 412 messages lost: chunk: its CRC
  does not match)`` or ``truncated: the file ends early, bytes 3932160-3941017 unreadable (...)``.

Examples
--------
>>> log = iter_log("logs/run.mcap")                               # doctest: +SKIP
>>> for topic, schema_name, log_time_ns, data in log:             # doctest: +SKIP
...     ...
>>> log.complete, log.message_count, log.lost_ranges              # doctest: +SKIP
(False, 41230, [LostRange(start=123456, end=130000, chunks=1, messages=412, reason='chunk: ...')])
"""

from mission_io.logs.read import LogAttachment, LogMessage, LogReader, LogScan, RawFrame, iter_log, raw_frames, scan_log
from mission_io.logs.records import LogError
from mission_io.logs.salvage import SalvageResult, salvage
from mission_io.logs.scan import LostRange, damage_text
from mission_io.logs.tlog import write_tlog

__all__ = [
    "LogAttachment",
    "LogError",
    "LogMessage",
    "LogReader",
    "LogScan",
    "LostRange",
    "RawFrame",
    "SalvageResult",
    "damage_text",
    "iter_log",
    "raw_frames",
    "salvage",
    "scan_log",
    "write_tlog",
]
