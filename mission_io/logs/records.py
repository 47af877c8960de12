"""The MCAP record format as the log reader needs it: opcodes, fixed fields, parsing a record,
decoding a chunk (checked against its CRC), and the checks that tell a record from junk."""

from __future__ import annotations

import io
import re
import struct
import zlib
from pathlib import Path
from typing import Any, BinaryIO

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

from mission_io.errors import MissionIoError

__all__ = ["LogError"]

_MCAP_MAGIC = b"\x89MCAP0\r\n"
# Larger than any record the recorder writes; a damaged length field fails fast instead of
# asking for gigabytes.
_RECORD_SIZE_LIMIT = 1 << 30


class LogError(MissionIoError, ValueError):
    """The file is not a readable MCAP log (missing, empty, not MCAP), or an output can't be written."""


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


class _Damaged(Exception):
    """Internal: a record that cannot be read; its message says why."""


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


class ChunkDecoder:
    """Decodes Chunk records (one zstd decompressor, made when first needed, for all of them)."""

    def __init__(self) -> None:
        self._decompressor: Any = None

    def records(self, content: bytes, mode: str) -> list[McapRecord]:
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


def looks_like_chunk(head: bytes, length: int) -> bool:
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


def attachment_at(f: BinaryIO, pos: int, length: int) -> bool:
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
