"""Read MCAP recordings for replay, even cut or damaged ones; salvage them; export tlogs.

A recording cut anywhere (a killed planner, a full disk) cannot be opened by mcap's seeking
reader. Everything here scans the file linearly instead, yields every message of every complete
chunk, and stops at the first unreadable record, saying why (``LogReader.damage``).

Examples
--------
>>> log = iter_log("logs/run.mcap")                               # doctest: +SKIP
>>> for topic, schema_name, log_time_ns, data in log:             # doctest: +SKIP
...     ...
>>> log.complete, log.message_count, log.damage                   # doctest: +SKIP
(False, 41230, 'truncated: the file ends early (readable up to byte 3932160 of 3941017)')
"""

from __future__ import annotations

import base64
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NamedTuple

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mission_io.errors import MissionIoError
from mission_io.recorder import BAD_DATA_TOPIC

__all__ = [
    "LogAttachment",
    "LogError",
    "LogMessage",
    "LogReader",
    "LogScan",
    "RawFrame",
    "SalvageResult",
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


class _RecordScan:
    """Every readable record of an MCAP file, in file order; afterwards, whether it was whole."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.complete = False
        self.damage: str | None = None

    def __iter__(self) -> Iterator[McapRecord]:
        size = os.path.getsize(self.path)
        with open(self.path, "rb") as f:
            records = StreamReader(f, record_size_limit=_RECORD_SIZE_LIMIT).records
            while True:
                readable_to = f.tell()
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = True
                    return
                # Damaged bytes make mcap raise its own errors, struct.error, zstd/lz4 errors or
                # UnicodeDecodeError; all of them mean "stop here".
                except Exception as error:  # noqa: BLE001
                    self.damage = self._describe(error, f.tell() >= size, readable_to, size)
                    return
                yield record

    @staticmethod
    def _describe(error: Exception, at_end: bool, readable_to: int, size: int) -> str:
        where = f"readable up to byte {readable_to} of {size}"
        if isinstance(error, EndOfFile) or at_end:
            return f"truncated: the file ends early ({where})"
        return f"damaged: {type(error).__name__}: {error} ({where})"


class LogReader:
    """A one-pass, streaming reader of a recording; memory stays flat with the log's length.

    Iterating yields :class:`LogMessage` tuples in file order (within a chunk, the order the
    recorder wrote them). When the iteration ends, ``complete`` says whether the file was whole
    and ``damage`` why not; ``counts``, ``metadata`` and ``attachments`` hold what was read.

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
        """Why reading stopped early, or None."""
        return self._scan.damage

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
    log_path: str | Path, out_path: str | Path, *, direction: str | None = None, link: str | None = None
) -> int:
    """Export the recorded frames as a tlog (8-byte big-endian microseconds + frame); return how many.

    ``direction`` ("rx"/"tx") and ``link`` keep only those frames; by default all are written,
    as MAVProxy's tlogs hold both directions.
    """
    frames = raw_frames(log_path)
    out = Path(out_path)
    written = 0
    try:
        with open(out, "wb") as f:
            for frame in frames:
                if (direction is None or frame.direction == direction) and (link is None or frame.link == link):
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
                    continue
                writer.add_message(channel_id, record.log_time, record.data, record.publish_time, record.sequence)
                counts["messages"] += 1
            elif isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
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
    )
