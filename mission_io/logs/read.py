"""Reading a recording: `LogReader` / `iter_log` (messages, streamed), `scan_log` (the whole
pass's report) and `raw_frames` (the MAVLink frames as they went over the link)."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from mission_io.log_schema import BAD_DATA_TOPIC
from mission_io.logs.records import _check_mcap
from mission_io.logs.scan import LostRange, _RecordScan

__all__ = ["LogAttachment", "LogMessage", "LogReader", "LogScan", "RawFrame", "iter_log", "raw_frames", "scan_log"]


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
