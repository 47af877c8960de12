"""Read MCAP recordings for replay, even cut or damaged ones; salvage them; export tlogs.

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

from __future__ import annotations

import base64
import bisect
import io
import json
import os
import re
import struct
import zlib
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NamedTuple

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.writer import CompressionType, Writer

from decsmu_base.text import plural
from mission_io.errors import MissionIoError
from mission_io.recorder import BAD_DATA_TOPIC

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

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_TLOG_TIME = struct.Struct(">Q")
# Larger than any record the recorder writes; a damaged length field fails fast instead of
# asking for gigabytes.
_RECORD_SIZE_LIMIT = 1 << 30


class LogError(MissionIoError, ValueError):
    """The file is not a readable MCAP log (missing, empty, not MCAP), or an output can't be written."""


class LogMessage(NamedTuple):
    """One recorded message: JSON channels give a dict, other encodings the raw bytes."""

    topic: str
    schema_name: str
    log_time_ns: int
    data: dict[str, Any] | bytes


class RawFrame(NamedTuple):
    """One recorded MAVLink frame, exactly as it went over the link."""

    log_time_ns: int
    direction: str
    link: str
    raw: bytes


@dataclass(frozen=True)
class LogAttachment:
    name: str
    media_type: str
    log_time_ns: int
    create_time_ns: int
    data: bytes


@dataclass(frozen=True)
class LogScan:
    """What a full pass over a log found."""

    path: Path
    complete: bool
    damage: str | None
    message_count: int
    counts: dict[str, int]
    metadata: list[tuple[str, dict[str, str]]]
    attachments: list[LogAttachment]
    profile: str
    lost_ranges: list[LostRange] = field(default_factory=list)
    truncated: bool = False


@dataclass(frozen=True)
class SalvageResult:
    """What :func:`salvage` copied into the new file, and why the old one was incomplete."""

    messages: int
    schemas: int
    channels: int
    metadata: int
    attachments: int
    complete: bool
    damage: str | None
    lost_ranges: list[LostRange] = field(default_factory=list)
    truncated: bool = False


def _check_mcap(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            magic = f.read(len(_MCAP_MAGIC))
    except OSError as error:
        raise LogError(f"cannot open log {path}: {error.strerror}") from error
    if not magic:
        raise LogError(f"{path}: the file is empty, not an MCAP log")
    if magic != _MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (bad magic bytes)")


class LostRange(NamedTuple):
    """Bytes ``start``..``end`` of a log that could not be read (``end`` exclusive).

    ``chunks`` is how many chunks lay there (``chunks_exact`` False: at least that many, when no
    summary said and a forward scan crossed the range), ``messages`` how many messages they held
    when the chunks' message indexes (or the summary) say so, else None; ``reason`` the first error.
    """

    start: int
    end: int
    chunks: int
    messages: int | None
    reason: str
    chunks_exact: bool = True

    def describe(self) -> str:
        at_least = "" if self.chunks_exact else "at least "
        parts = []  # nothing to count (a damaged footer, metadata record or summary): the reason alone
        if self.chunks or not self.chunks_exact:
            parts.append(f"{at_least}{plural(self.chunks, 'chunk')} skipped")
        if self.messages is not None and (parts or self.messages):
            parts.append(f"{plural(self.messages, 'message')} lost")
        counted = f"{', '.join(parts)}: " if parts else ""
        return f"bytes {self.start}-{self.end} unreadable ({counted}{self.reason})"


def damage_text(lost_ranges: Sequence[LostRange], truncated: bool, size: int | None = None) -> str | None:
    """One line: which bytes were lost and why; "truncated: ..." when the file only ends early.

    ``size``: the file's length, so that a last range running to the end reads as the cut.
    """
    if not lost_ranges and not truncated:
        return None
    ranges = list(lost_ranges)
    cut = ranges.pop() if truncated and ranges and size is not None and ranges[-1].end == size else None
    shown = [r.describe() for r in ranges[:3]]
    if len(ranges) > 3:
        rest = ranges[3:]
        shown.append(f"and {plural(len(rest), 'more range')} ({plural(sum(r.end - r.start for r in rest), 'byte')})")
    if truncated:
        tail = "the file ends early" + (f", {cut.describe()}" if cut else " (after its last complete record)")
        if not shown:
            return f"truncated: {tail}"
        shown.append(tail)
    return "damaged: " + "; ".join(shown)


class _Damaged(Exception):
    """Internal: a record that cannot be read; its message says why."""


class _Summary:
    """What a log's summary section says (only kept when its CRC and every record check out):
    where the records of the data section start, the chunks' extents, the schemas and channels."""

    def __init__(self) -> None:
        self.chunk_starts = array("Q")  # sorted, as the writer appended them
        self.chunk_lengths = array("Q")
        self.message_index_lengths = array("Q")
        self.offsets = array("Q")  # every record start the summary knows, sorted
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.message_count: int | None = None


# Which records each section may hold (the data section ends with DataEnd).
_DATA_OPCODES = frozenset(
    (
        Opcode.HEADER,
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    )
)
_SUMMARY_OPCODES = frozenset(
    (
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.STATISTICS,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
        Opcode.FOOTER,
    )
)
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
# A chunk the recorder writes is far smaller; a damaged size field must not ask for more.
_CHUNK_SIZE_LIMIT = 256 << 20
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_INDEX_HEAD = struct.Struct("<HI")
_U64 = struct.Struct("<Q")
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc
_FOOTER_BYTES = _FOOTER.size
_DATA_END_BYTES = 9 + 4
_COMPRESSIONS = (b"", b"zstd", b"lz4")
_SCAN_BLOCK = 1 << 20
_CANDIDATE = re.compile(b"[\x06\x09]")  # a Chunk or an Attachment record, both of which carry a CRC


def _read_exactly(stream: ReadDataStream, length: int, parse: Any) -> Any:
    """``parse(stream)`` over ``length`` bytes, which it must consume exactly."""
    record = parse(stream)
    if stream.count != length:
        raise _Damaged(f"the record's fields fill {stream.count} of its {length} bytes")
    return record


def _parse_record(opcode: int, content: bytes) -> McapRecord:
    stream = ReadDataStream(io.BytesIO(content))
    if opcode == Opcode.MESSAGE:
        if len(content) < _MESSAGE_HEAD.size:
            raise _Damaged("a message record shorter than its fixed fields")
        return Message.read(stream, len(content))
    if opcode == Opcode.ATTACHMENT:
        attachment = _read_exactly(stream, len(content), Attachment.read)
        (crc,) = struct.unpack_from("<I", content, len(content) - 4)
        if crc and zlib.crc32(memoryview(content)[:-4]) != crc:
            raise _Damaged("the attachment's CRC does not match")
        return attachment
    parse = {
        Opcode.HEADER: Header.read,
        Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read,
        Opcode.METADATA: Metadata.read,
        Opcode.FOOTER: Footer.read,
        Opcode.CHUNK_INDEX: ChunkIndex.read,
        Opcode.METADATA_INDEX: MetadataIndex.read,
        Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
        Opcode.STATISTICS: Statistics.read,
    }.get(opcode)
    if parse is None:
        raise _Damaged(f"no parser for opcode 0x{opcode:02x}")
    return _read_exactly(stream, len(content), parse)


def _describe_error(error: Exception) -> str:
    if isinstance(error, _Damaged):
        return str(error)
    if isinstance(error, EndOfFile):
        return "a field runs past the end of its record"
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}".rstrip(": ")


class _RecordScan:
    """Every readable record of an MCAP file, in file order, past any damaged part.

    Records are read one at a time (a chunk is decompressed and checked whole, its CRC
    included, before any of its records is yielded), so memory stays flat. When a record cannot
    be read, the scan resynchronises: past the record itself when its length checks out, else
    at the next record the summary's indexes name (when the summary is readable), else at the
    next Chunk (or Attachment) record found by scanning forward whose CRC matches. Each skipped
    part is a :class:`LostRange`; ``truncated`` says the file ends early.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = 0
        self.complete = False
        self.truncated = False
        self.lost_ranges: list[LostRange] = []
        self._summary: _Summary | None | bool = False  # False: not looked at yet
        self._decompressor: Any = None
        self._counting = -1  # index of the lost range whose message indexes are being counted

    @property
    def damage(self) -> str | None:
        return damage_text(self.lost_ranges, self.truncated, self.size)

    # --- the pass ----------------------------------------------------------------------------

    def __iter__(self) -> Iterator[McapRecord]:
        self.size = size = os.path.getsize(self.path)
        with open(self.path, "rb") as f:
            pos = len(_MCAP_MAGIC)
            f.seek(pos)
            in_summary = False
            summary_crc = 0
            summary_begins = 0
            while True:
                if pos >= size:
                    self.truncated = True  # no Footer: the file ends early
                    return
                head = f.read(9)
                if len(head) < 9:
                    self._lose(pos, size, 0, "the file ends inside a record header", in_summary)
                    self.truncated = True
                    return
                opcode, length = _RECORD_HEAD.unpack(head)
                room = size - pos - 9
                problem: str | None = None
                records: list[McapRecord] | None = None
                if length > room or length > _RECORD_SIZE_LIMIT:
                    problem = f"a record of {length} bytes runs past the end of the file"
                elif opcode == Opcode.CHUNK and not in_summary:
                    try:
                        records = self._chunk_records(f.read(length), "strict")
                    except Exception as error:  # noqa: BLE001 - damaged bytes raise anything
                        problem = f"chunk: {_describe_error(error)}"
                elif opcode == Opcode.MESSAGE_INDEX and not in_summary:
                    content = f.read(length)
                    if length < 6 or _MESSAGE_INDEX_HEAD.unpack_from(content)[1] != length - 6 or (length - 6) % 16:
                        problem = "a message index whose lengths disagree"
                    elif self._counting >= 0:
                        lost = self.lost_ranges[self._counting]
                        self.lost_ranges[self._counting] = lost._replace(
                            messages=(lost.messages or 0) + (length - 6) // 16
                        )
                    if problem is None:
                        pos += 9 + length
                        continue
                elif opcode == Opcode.DATA_END and not in_summary:
                    f.seek(pos + 9 + length)
                    after = f.read(1)
                    f.seek(pos + 9 + length)
                    if length != 4 or (after and after[0] not in _SUMMARY_OPCODES):
                        problem = "a DataEnd record that does not end the data section"
                    else:
                        self._counting = -1
                        pos += 9 + length
                        in_summary, summary_crc, summary_begins = True, 0, pos
                        continue
                elif opcode not in _KNOWN_OPCODES:
                    problem = f"unknown record opcode 0x{opcode:02x}"
                elif opcode not in (_SUMMARY_OPCODES if in_summary else _DATA_OPCODES):
                    section = "summary" if in_summary else "data section"
                    problem = f"a {Opcode(opcode).name} record in the {section}"
                else:
                    content = f.read(length)
                    if in_summary and opcode != Opcode.FOOTER:
                        summary_crc = zlib.crc32(content, zlib.crc32(head, summary_crc))
                    try:
                        # The summary's records are checked by its CRC, and read only when needed.
                        record = _parse_record(opcode, content) if not in_summary or opcode == Opcode.FOOTER else None
                    except Exception as error:  # noqa: BLE001
                        problem = f"{Opcode(opcode).name.lower()}: {_describe_error(error)}"
                    else:
                        self._counting = -1
                        pos += 9 + length
                        if isinstance(record, Footer):
                            self._finish(f, record, summary_crc, summary_begins, pos)
                            return
                        elif record is not None and not in_summary:
                            yield record
                        continue
                if records is not None:
                    self._counting = -1
                    pos += 9 + length
                    yield from records
                    continue
                # The record at pos cannot be read as it stands; maybe its header is what is damaged.
                assert problem is not None
                repaired = None if in_summary else self._chunk_at(f, pos, length)
                if repaired is not None:
                    records, used, header_end = repaired
                    self._lose(pos, header_end, 0, f"a chunk read past its damaged header ({problem})", False, 0)
                    pos += 9 + used
                    f.seek(pos)
                    yield from records
                    continue
                pos = self._resync(f, pos, opcode, length, problem, in_summary)
                if pos < 0:
                    return
                f.seek(pos)

    def _finish(self, f: BinaryIO, footer: Footer, crc: int, summary_begins: int, footer_at: int) -> None:
        """After the Footer: check the summary's CRC and the closing magic."""
        expected_start = summary_begins if footer.summary_start else 0
        prefix = _FOOTER.pack(Opcode.FOOTER, 20, footer.summary_start, footer.summary_offset_start, 0)[:-4]
        if any(r.end > summary_begins for r in self.lost_ranges):
            pass  # the damage in the summary is reported already
        elif footer.summary_crc and zlib.crc32(prefix, crc) != footer.summary_crc:
            self._lose(summary_begins, footer_at - _FOOTER_BYTES, 0, "the summary's CRC does not match", True)
        elif footer.summary_start != expected_start:
            self._lose(summary_begins, footer_at - _FOOTER_BYTES, 0, "the footer's summary offset is wrong", True)
        magic = f.read(len(_MCAP_MAGIC))
        if magic != _MCAP_MAGIC:
            if len(magic) < len(_MCAP_MAGIC) and footer_at + len(magic) == self.size:
                self.truncated = True
            else:
                self._lose(footer_at, self.size, 0, "the closing magic bytes are damaged", True)
        self.complete = not self.lost_ranges and not self.truncated

    def _lose(
        self,
        start: int,
        end: int,
        chunks: int,
        reason: str,
        in_summary: bool,
        messages: int | None = None,
        chunks_exact: bool = True,
    ) -> None:
        messages = 0 if in_summary else messages
        last = self.lost_ranges[-1] if self.lost_ranges else None
        if last is not None and last.end == start:  # one damaged stretch, read record by record
            both = None if last.messages is None or messages is None else last.messages + messages
            exact = last.chunks_exact and chunks_exact
            self.lost_ranges[-1] = last._replace(
                end=end, chunks=last.chunks + chunks, messages=both, chunks_exact=exact
            )
        else:
            self.lost_ranges.append(LostRange(start, end, chunks, messages, reason, chunks_exact))

    # --- chunks ------------------------------------------------------------------------------

    def _chunk_records(self, content: bytes, mode: str) -> list[McapRecord]:
        """The records of a chunk whose record content is ``content``, checked against its CRC.

        ``mode`` "strict": the chunk's records-length field must end exactly at the end of
        ``content``; "declared": the compressed records run to the end of ``content`` whatever
        that field says (a damaged field; the CRC decides).
        """
        if len(content) < _CHUNK_HEAD.size:
            raise _Damaged("a chunk shorter than its fixed fields")
        _start, _end, uncompressed_size, crc, compression_length = _CHUNK_HEAD.unpack_from(content)
        at = _CHUNK_HEAD.size
        compression = content[at : at + compression_length]
        if compression not in _COMPRESSIONS:
            raise _Damaged("unknown compression")
        at += compression_length
        if at + 8 > len(content):
            raise _Damaged("a chunk shorter than its fixed fields")
        (data_length,) = _U64.unpack_from(content, at)
        at += 8
        if mode == "strict" and at + data_length != len(content):
            raise _Damaged(f"its records field ({data_length} bytes) disagrees with the record length")
        if uncompressed_size > _CHUNK_SIZE_LIMIT:
            raise _Damaged(f"an uncompressed size of {uncompressed_size} bytes")
        data = memoryview(content)[at:]
        if compression == b"zstd":
            if self._decompressor is None:
                self._decompressor = zstandard.ZstdDecompressor()
            out = self._decompressor.decompress(data, max_output_size=uncompressed_size)
        elif compression == b"lz4":
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=uncompressed_size)
        else:
            out = bytes(data)
        if len(out) != uncompressed_size:
            raise _Damaged(f"it decompresses to {len(out)} bytes, not {uncompressed_size}")
        if crc and zlib.crc32(out) != crc:
            raise _Damaged("its CRC does not match")
        return _inner_records(out)

    def _chunk_at(self, f: BinaryIO, pos: int, declared_length: int) -> tuple[list[McapRecord], int, int] | None:
        """A chunk at ``pos`` one of whose length fields (or its opcode) is damaged: read it by
        the chunk's records-length field, else by the record's declared length. None unless its
        CRC matches; else (records, the record length used, where the chunk's header ends)."""
        room = self.size - pos - 9
        f.seek(pos + 9)
        head = f.read(min(room, _CHUNK_HEAD.size + 16 + 8))
        if len(head) < _CHUNK_HEAD.size + 8:
            return None
        uncompressed_size, crc, compression_length = _CHUNK_HEAD.unpack_from(head)[2:]
        if compression_length > 16 or not crc or uncompressed_size > _CHUNK_SIZE_LIMIT:
            return None  # without a CRC a guess could not be checked
        at = _CHUNK_HEAD.size + compression_length
        if at + 8 > len(head) or head[_CHUNK_HEAD.size : at] not in _COMPRESSIONS:
            return None
        largest = at + 8 + 2 * uncompressed_size + 1024  # compression never grows data that much
        by_field = at + 8 + _U64.unpack_from(head, at)[0]
        for length, mode in ((by_field, "strict"), (declared_length, "declared")):
            if at + 8 <= length <= min(room, largest) and (mode == "strict" or length != by_field):
                f.seek(pos + 9)
                try:
                    return self._chunk_records(f.read(length), mode), length, pos + 9 + at + 8
                except Exception:  # noqa: BLE001
                    continue
        return None

    # --- resynchronising ---------------------------------------------------------------------

    def _resync(self, f: BinaryIO, pos: int, opcode: int, length: int, problem: str, in_summary: bool) -> int:
        """Skip the unreadable record at ``pos``; return where reading goes on (-1: nowhere)."""
        is_chunk = opcode == Opcode.CHUNK and not in_summary
        end = pos + 9 + length
        if length <= self.size - pos - 9 and self._plausible(f, end, depth=2):
            # Its length checks out: only this record is lost, and reading goes on after it.
            self._lose(pos, end, int(is_chunk), problem, in_summary)
            if is_chunk:  # its message indexes follow it: they say what it held
                self._counting = len(self.lost_ranges) - 1
            return end
        self._counting = -1
        summary = self._load_summary() if not in_summary else None
        if summary is not None:
            i = bisect.bisect_right(summary.offsets, pos)
            while i < len(summary.offsets) and not self._plausible(f, summary.offsets[i], depth=1):
                i += 1
            target = summary.offsets[i] if i < len(summary.offsets) else self.size
            first, last = (
                bisect.bisect_left(summary.chunk_starts, pos),
                bisect.bisect_left(summary.chunk_starts, target),
            )
            messages = self._indexed_messages(f, summary, range(first, last))
            self._lose(pos, target, last - first, problem, False, messages)
            return target if target < self.size else self._run_out(problem, summary=True)
        target, damaged_chunks = self._scan(f, pos + 1) if not in_summary else (None, 0)
        end = self.size if target is None else target
        # A chunk is at least some hundreds of bytes: a scan over more than the one that failed may
        # have crossed others whose headers were damaged too.
        self._lose(pos, end, int(is_chunk) + damaged_chunks, problem, in_summary, chunks_exact=in_summary)
        return target if target is not None else self._run_out(problem, summary=False)

    def _run_out(self, problem: str, *, summary: bool) -> int:
        """Nothing readable follows: the file was cut, unless it ends as a whole MCAP file does (its
        footer and closing magic, or the closing magic alone: then the damage is in the footer, and
        a file of its full length must not be said to end early)."""
        if not summary and not self._tail_is_whole() and not self._ends_with_magic():
            self.truncated = True
        return -1

    def _ends_with_magic(self) -> bool:
        if self.size < len(_MCAP_MAGIC) * 2 + _FOOTER_BYTES:
            return False
        with open(self.path, "rb") as f:
            f.seek(self.size - len(_MCAP_MAGIC))
            return f.read() == _MCAP_MAGIC

    def _tail_is_whole(self) -> bool:
        if self.size < len(_MCAP_MAGIC) * 2 + _FOOTER_BYTES:
            return False
        with open(self.path, "rb") as f:
            f.seek(self.size - len(_MCAP_MAGIC) - _FOOTER_BYTES)
            tail = f.read()
        return tail[_FOOTER_BYTES:] == _MCAP_MAGIC and tail[0] == Opcode.FOOTER and _U64.unpack_from(tail, 1)[0] == 20

    def _plausible(self, f: BinaryIO, pos: int, depth: int) -> bool:
        """Whether a record header at ``pos`` (and the ``depth - 1`` after it) makes sense."""
        for _ in range(depth):
            if pos == self.size:
                return True
            f.seek(pos)
            head = f.read(9)
            if len(head) < 9:
                return False
            opcode, length = _RECORD_HEAD.unpack(head)
            if opcode not in _KNOWN_OPCODES or length > self.size - pos - 9:
                return False
            pos += 9 + length
        return True

    def _scan(self, f: BinaryIO, start: int) -> tuple[int | None, int]:
        """The next Chunk or Attachment record at or after ``start`` whose CRC matches, and how
        many chunk-like records on the way did not read back (damaged chunks)."""
        damaged = 0
        block_start = start
        while block_start < self.size:
            f.seek(block_start)
            block = f.read(_SCAN_BLOCK + 128)
            for found in _CANDIDATE.finditer(block, 0, min(len(block), _SCAN_BLOCK)):
                pos = block_start + found.start()
                room = self.size - pos - 9
                if room < 0:
                    break
                at = found.start()
                if at + 9 > len(block):
                    continue
                opcode, length = _RECORD_HEAD.unpack_from(block, at)
                if length > room or length < 8:
                    continue
                if opcode == Opcode.CHUNK:
                    if not self._looks_like_chunk(block[at + 9 : at + 9 + _CHUNK_HEAD.size + 16 + 8], length):
                        continue
                    f.seek(pos + 9)
                    try:
                        self._chunk_records(f.read(length), "strict")
                    except Exception:  # noqa: BLE001
                        damaged += 1
                        continue
                    return pos, damaged
                if self._attachment_at(f, pos, length):
                    return pos, damaged
            block_start += _SCAN_BLOCK
        return None, damaged

    @staticmethod
    def _looks_like_chunk(head: bytes, length: int) -> bool:
        """Whether a chunk's fixed fields agree with each other and with its record ``length``."""
        if len(head) < _CHUNK_HEAD.size + 8:
            return False
        uncompressed_size, crc, compression_length = _CHUNK_HEAD.unpack_from(head)[2:]
        if compression_length > 16 or not crc or uncompressed_size > _CHUNK_SIZE_LIMIT:
            return False
        at = _CHUNK_HEAD.size + compression_length
        if head[_CHUNK_HEAD.size : at] not in _COMPRESSIONS or at + 8 > len(head):
            return False
        data_length = _U64.unpack_from(head, at)[0]
        return at + 8 + data_length == length and data_length <= 2 * uncompressed_size + 1024

    @staticmethod
    def _attachment_at(f: BinaryIO, pos: int, length: int) -> bool:
        """Whether an Attachment record with a matching (non-zero) CRC starts at ``pos``."""
        f.seek(pos + 9)
        head = f.read(20)
        if len(head) < 20 or struct.unpack_from("<I", head, 16)[0] > 4096:
            return False
        name_length = struct.unpack_from("<I", head, 16)[0]
        rest = f.read(name_length + 4)
        if len(rest) < name_length + 4 or struct.unpack_from("<I", rest, name_length)[0] > 4096:
            return False
        media_length = struct.unpack_from("<I", rest, name_length)[0]
        fixed = 20 + name_length + 4 + media_length + 8
        f.seek(pos + 9 + fixed - 8)
        size_field = f.read(8)
        if len(size_field) < 8 or fixed + _U64.unpack(size_field)[0] + 4 != length:
            return False
        f.seek(pos + 9)
        content = f.read(length)
        try:
            _parse_record(Opcode.ATTACHMENT, content)
        except Exception:  # noqa: BLE001
            return False
        return struct.unpack_from("<I", content, len(content) - 4)[0] != 0

    # --- the summary -------------------------------------------------------------------------

    def summary(self) -> _Summary | None:
        """The file's summary when it is whole (its CRC matches), else None; read once, lazily."""
        return self._load_summary()

    def _load_summary(self) -> _Summary | None:
        if self._summary is False:
            try:
                self._summary = self._read_summary()
            except Exception:  # noqa: BLE001 - a damaged summary is just not used
                self._summary = None
        return self._summary  # type: ignore[return-value]

    def _read_summary(self) -> _Summary | None:
        size = self.size or os.path.getsize(self.path)
        footer_at = size - len(_MCAP_MAGIC) - _FOOTER_BYTES
        if footer_at < len(_MCAP_MAGIC):
            return None
        with open(self.path, "rb") as f:
            f.seek(footer_at)
            tail = f.read()
            if tail[_FOOTER_BYTES:] != _MCAP_MAGIC:
                return None
            opcode, length, summary_start, summary_offset_start, summary_crc = _FOOTER.unpack_from(tail)
            if opcode != Opcode.FOOTER or length != 20 or not len(_MCAP_MAGIC) < summary_start < footer_at:
                return None
            if summary_crc:
                f.seek(summary_start)
                crc, left = 0, footer_at - summary_start
                while left:
                    piece = f.read(min(left, _SCAN_BLOCK))
                    if not piece:
                        return None
                    crc, left = zlib.crc32(piece, crc), left - len(piece)
                if zlib.crc32(tail[: _FOOTER_BYTES - 4], crc) != summary_crc:
                    return None
            summary = _Summary()
            offsets: list[int] = [summary_start - _DATA_END_BYTES]
            f.seek(summary_start)
            pos = summary_start
            while pos < footer_at:
                opcode, length = _RECORD_HEAD.unpack(f.read(9))
                if pos + 9 + length > footer_at:
                    return None
                content = f.read(length)
                pos += 9 + length
                if opcode == Opcode.SCHEMA:
                    schema = _parse_record(opcode, content)
                    summary.schemas[schema.id] = schema
                elif opcode == Opcode.CHANNEL:
                    channel = _parse_record(opcode, content)
                    summary.channels[channel.id] = channel
                elif opcode == Opcode.CHUNK_INDEX:
                    index = _parse_record(opcode, content)
                    summary.chunk_starts.append(index.chunk_start_offset)
                    summary.chunk_lengths.append(index.chunk_length)
                    summary.message_index_lengths.append(index.message_index_length)
                    offsets.append(index.chunk_start_offset)
                elif opcode in (Opcode.METADATA_INDEX, Opcode.ATTACHMENT_INDEX):
                    offsets.append(_parse_record(opcode, content).offset)
                elif opcode == Opcode.STATISTICS:
                    summary.message_count = _parse_record(opcode, content).message_count
        if any(b < a for a, b in zip(summary.chunk_starts, summary.chunk_starts[1:])):
            return None
        summary.offsets = array("Q", sorted(o for o in offsets if len(_MCAP_MAGIC) <= o < summary_start))
        return summary

    def _indexed_messages(self, f: BinaryIO, summary: _Summary, chunks: range) -> int | None:
        """How many messages the chunks ``chunks`` (positions in the summary) held, from the
        message index records that follow each of them; None if one cannot be read."""
        total = 0
        for i in chunks:
            at = summary.chunk_starts[i] + summary.chunk_lengths[i]
            left = summary.message_index_lengths[i]
            if left == 0:
                return None
            f.seek(at)
            data = f.read(left)
            if len(data) != left:
                return None
            p = 0
            while p < left:
                if p + 15 > left:
                    return None
                opcode, length = _RECORD_HEAD.unpack_from(data, p)
                if opcode != Opcode.MESSAGE_INDEX or length < 6:
                    return None
                total += _MESSAGE_INDEX_HEAD.unpack_from(data, p + 9)[1] // 16
                p += 9 + length
        return total


def _inner_records(out: bytes) -> list[McapRecord]:
    """The Schema, Channel and Message records of a chunk's (checked) uncompressed bytes."""
    records: list[McapRecord] = []
    append = records.append
    unpack_head, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    end_of_data, p = len(out), 0
    while p < end_of_data:
        if p + 9 > end_of_data:
            raise _Damaged("a record inside the chunk is cut")
        opcode, length = unpack_head(out, p)
        p += 9
        end = p + length
        if end > end_of_data:
            raise _Damaged("a record inside the chunk runs past its end")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Damaged("a message shorter than its fixed fields")
            channel_id, sequence, log_time, publish_time = unpack_message(out, p)
            append(Message(channel_id, log_time, out[p + 22 : end], publish_time, sequence))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            append(_parse_record(opcode, out[p:end]))
        p = end
    return records


class LogReader:
    """A one-pass, streaming reader of a recording; memory stays flat with the log's length.

    Iterating yields :class:`LogMessage` tuples in file order (within a chunk, the order the
    recorder wrote them), skipping damaged parts (see the module docstring). When the iteration
    ends, ``complete`` says whether the file was whole, ``lost_ranges``/``truncated`` what was
    skipped and ``damage`` all that in one line; ``counts``, ``metadata`` and ``attachments``
    hold what was read. A message whose channel was defined in a lost chunk is decoded with the
    channel the summary lists, when the summary is whole; else it is counted in
    ``undecodable_count`` and left out.

    Raises
    ------
    LogError
        At construction, if the file is missing, empty or not MCAP.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        _check_mcap(self.path)
        self._scan = _RecordScan(self.path)
        self._messages = self._iter_messages()
        self.finished = False
        self.message_count = 0
        self.undecodable_count = 0
        self.counts: dict[str, int] = {}
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.attachments: list[LogAttachment] = []
        self.profile = ""

    @property
    def complete(self) -> bool:
        """True once the whole file, footer included, was read without damage."""
        return self._scan.complete

    @property
    def damage(self) -> str | None:
        """What could not be read, as one line, or None."""
        return self._scan.damage

    @property
    def lost_ranges(self) -> list[LostRange]:
        """The byte ranges skipped as unreadable so far (see :class:`LostRange`)."""
        return self._scan.lost_ranges

    @property
    def truncated(self) -> bool:
        """True once the pass found that the file ends early."""
        return self._scan.truncated

    def __iter__(self) -> LogReader:
        return self

    def __next__(self) -> LogMessage:
        return next(self._messages)

    def __enter__(self) -> LogReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Stop reading and close the file (needed only when stopping before the end)."""
        self._messages.close()

    def scan(self) -> LogScan:
        """Read whatever is left and return what the whole pass found."""
        for _ in self._messages:
            pass
        return LogScan(
            path=self.path,
            complete=self.complete,
            damage=self.damage,
            message_count=self.message_count,
            counts=dict(self.counts),
            metadata=list(self.metadata),
            attachments=list(self.attachments),
            profile=self.profile,
            lost_ranges=list(self.lost_ranges),
            truncated=self.truncated,
        )

    def _iter_messages(self) -> Iterator[LogMessage]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, tuple[str, str, bool]] = {}
        counts = self.counts
        loads = json.loads
        for record in self._scan:
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    channel = self._summary_channel(record.channel_id, channels)
                    if channel is None:
                        self.undecodable_count += 1
                        continue
                topic, schema_name, is_json = channel
                data: dict[str, Any] | bytes = record.data
                if is_json:
                    try:
                        data = loads(record.data)
                    except ValueError:
                        self.undecodable_count += 1
                self.message_count += 1
                counts[topic] = counts.get(topic, 0) + 1
                yield LogMessage(topic, schema_name, record.log_time, data)
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                if schema is None and record.schema_id:  # lost with its chunk: the summary's
                    summary = self._scan.summary()
                    schema = summary.schemas.get(record.schema_id) if summary is not None else None
                channels[record.id] = (
                    record.topic,
                    schema.name if schema is not None else "",
                    record.message_encoding == "json",
                )
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                self.metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Attachment):
                self.attachments.append(
                    LogAttachment(record.name, record.media_type, record.log_time, record.create_time, record.data)
                )
            elif isinstance(record, Header):
                self.profile = record.profile
        self.finished = True

    def _summary_channel(
        self, channel_id: int, channels: dict[int, tuple[str, str, bool]]
    ) -> tuple[str, str, bool] | None:
        """A channel whose record was lost with its chunk, as the (whole) summary lists it."""
        summary = self._scan.summary()
        record = summary.channels.get(channel_id) if summary is not None else None
        if record is None:
            return None
        schema = summary.schemas.get(record.schema_id)
        channels[channel_id] = (record.topic, schema.name if schema else "", record.message_encoding == "json")
        return channels[channel_id]


def iter_log(path: str | Path) -> LogReader:
    """Stream the messages of a recording, complete or not; see :class:`LogReader`."""
    return LogReader(path)


def scan_log(path: str | Path) -> LogScan:
    """Read a whole recording once and report its counts, metadata, attachments and damage."""
    return LogReader(path).scan()


def raw_frames(path: str | Path, *, include_bad_data: bool = False) -> Iterator[RawFrame]:
    """The recorded MAVLink frames, both directions, in file order.

    Bytes pymavlink could not parse (``/mavlink/unknown/BAD_DATA``) are left out unless
    ``include_bad_data``.
    """
    with LogReader(path) as log:
        for topic, _schema_name, log_time_ns, data in log:
            if not topic.startswith("/mavlink/") or not isinstance(data, dict):
                continue
            if topic == BAD_DATA_TOPIC and not include_bad_data:
                continue
            raw = data.get("_raw_base64")
            if isinstance(raw, str):
                yield RawFrame(
                    log_time_ns, str(data.get("_direction", "")), str(data.get("_link", "")), base64.b64decode(raw)
                )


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


def salvage(in_path: str | Path, out_path: str | Path) -> SalvageResult:
    """Copy every readable record of a (damaged) recording into a new, valid MCAP file.

    Schemas, channels, messages (times and sequence kept), metadata and attachments are copied
    in file order; the new file has a summary and indexes, so any MCAP tool opens it.
    """
    in_path = Path(in_path)
    _check_mcap(in_path)
    out = Path(out_path)
    scan = _RecordScan(in_path)
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    counts = {"messages": 0, "metadata": 0, "attachments": 0}
    try:
        stream: BinaryIO = open(out, "wb")
    except OSError as error:
        raise LogError(f"cannot write {out}: {error.strerror}") from error
    with stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        started = False
        for record in scan:
            if not started:
                profile = record.profile if isinstance(record, Header) else ""
                writer.start(profile=profile, library="decsmu mission_io.logs.salvage")
                started = True
            if isinstance(record, Message):
                channel_id = channel_ids.get(record.channel_id)
                if channel_id is None:
                    channel_id = _salvage_channel(writer, scan, record.channel_id, schema_ids, channel_ids)
                    if channel_id is None:
                        continue
                writer.add_message(channel_id, record.log_time, record.data, record.publish_time, record.sequence)
                counts["messages"] += 1
            elif isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.schema_id not in schema_ids:  # lost with its chunk: the summary's
                    summary = scan.summary()
                    schema = summary.schemas.get(record.schema_id) if summary is not None else None
                    if schema is not None:
                        schema_ids[record.schema_id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if record.id not in channel_ids and record.schema_id in schema_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids[record.schema_id], dict(record.metadata)
                    )
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                counts["metadata"] += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
                counts["attachments"] += 1
        if not started:
            writer.start(library="decsmu mission_io.logs.salvage")
        writer.finish()
    return SalvageResult(
        messages=counts["messages"],
        schemas=len(schema_ids) - 1,
        channels=len(channel_ids),
        metadata=counts["metadata"],
        attachments=counts["attachments"],
        complete=scan.complete,
        damage=scan.damage,
        lost_ranges=list(scan.lost_ranges),
        truncated=scan.truncated,
    )


def _salvage_channel(
    writer: Writer, scan: _RecordScan, channel_id: int, schema_ids: dict[int, int], channel_ids: dict[int, int]
) -> int | None:
    """Register a channel whose record was lost with its chunk, from the (whole) summary."""
    summary = scan.summary()
    record = summary.channels.get(channel_id) if summary is not None else None
    if record is None:
        return None
    if record.schema_id not in schema_ids:
        schema = summary.schemas.get(record.schema_id)
        if schema is None:
            return None
        schema_ids[record.schema_id] = writer.register_schema(schema.name, schema.encoding, schema.data)
    channel_ids[channel_id] = writer.register_channel(
        record.topic, record.message_encoding, schema_ids[record.schema_id], dict(record.metadata)
    )
    return channel_ids[channel_id]
