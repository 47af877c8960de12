"""Salvage a damaged recording: copy every readable record into a new, valid MCAP file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from mission_io.logs.records import LogError, _check_mcap
from mission_io.logs.scan import LostRange, _RecordScan

__all__ = ["SalvageResult", "salvage"]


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
