"""The summary section of an MCAP log, trusted only when whole: where records and chunks start,
the schemas and channels, and how many messages the chunks held (from their message indexes)."""

from __future__ import annotations

import zlib
from array import array
from pathlib import Path
from typing import BinaryIO

from mcap.opcode import Opcode
from mcap.records import Channel, Schema

from mission_io.logs.records import (
    _DATA_END_BYTES,
    _FOOTER,
    _FOOTER_BYTES,
    _MCAP_MAGIC,
    _MESSAGE_INDEX_HEAD,
    _RECORD_HEAD,
    _SCAN_BLOCK,
    _parse_record,
)

__all__ = ["Summary", "indexed_messages", "read_summary"]


class Summary:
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


def read_summary(path: Path, size: int) -> Summary | None:
    """What the summary of the file at `path` (`size` bytes) says, or None unless it is whole
    (its CRC and every record check out); raises for some damage (callers treat that as None)."""
    footer_at = size - len(_MCAP_MAGIC) - _FOOTER_BYTES
    if footer_at < len(_MCAP_MAGIC):
        return None
    with open(path, "rb") as f:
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
        summary = Summary()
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


def indexed_messages(f: BinaryIO, summary: Summary, chunks: range) -> int | None:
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
