"""The linear pass over an MCAP log that gets past damage: `_RecordScan`, and what it reports,
`LostRange` and `damage_text` (the pass itself: `mission_io.logs`)."""

from __future__ import annotations

import bisect
import os
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import BinaryIO, NamedTuple

from mcap.opcode import Opcode
from mcap.records import Footer, McapRecord

from decsmu_base.text import plural
from mission_io.logs.records import (
    _CANDIDATE,
    _CHUNK_HEAD,
    _CHUNK_SIZE_LIMIT,
    _COMPRESSIONS,
    _DATA_OPCODES,
    _FOOTER,
    _FOOTER_BYTES,
    _KNOWN_OPCODES,
    _MCAP_MAGIC,
    _MESSAGE_INDEX_HEAD,
    _RECORD_HEAD,
    _RECORD_SIZE_LIMIT,
    _SCAN_BLOCK,
    _SUMMARY_OPCODES,
    _U64,
    ChunkDecoder,
    _describe_error,
    _parse_record,
    attachment_at,
    looks_like_chunk,
)
from mission_io.logs.summary import Summary, indexed_messages, read_summary

__all__ = ["LostRange", "damage_text"]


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
        self._summary: Summary | None | bool = False  # False: not looked at yet
        self._chunks = ChunkDecoder()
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
                        records = self._chunks.records(f.read(length), "strict")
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
                    return self._chunks.records(f.read(length), mode), length, pos + 9 + at + 8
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
            messages = indexed_messages(f, summary, range(first, last))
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
                    if not looks_like_chunk(block[at + 9 : at + 9 + _CHUNK_HEAD.size + 16 + 8], length):
                        continue
                    f.seek(pos + 9)
                    try:
                        self._chunks.records(f.read(length), "strict")
                    except Exception:  # noqa: BLE001
                        damaged += 1
                        continue
                    return pos, damaged
                if attachment_at(f, pos, length):
                    return pos, damaged
            block_start += _SCAN_BLOCK
        return None, damaged

    # --- the summary -------------------------------------------------------------------------

    def summary(self) -> Summary | None:
        """The file's summary when it is whole (its CRC matches), else None; read once, lazily."""
        return self._load_summary()

    def _load_summary(self) -> Summary | None:
        if self._summary is False:
            try:
                self._summary = read_summary(self.path, self.size or os.path.getsize(self.path))
            except Exception:  # noqa: BLE001 - a damaged summary is just not used
                self._summary = None
        return self._summary  # type: ignore[return-value]
