"""Record every MAVLink frame, vehicle position and planner event of a run to one MCAP file.

Topics and schemas (all channels are JSON with a jsonschema, as Foxglove reads them):

- ``/mavlink/{sysid}/{compid}/{MSGNAME}``, schema ``mavlink.{MSGNAME}``: one message per frame,
  in both directions; sysid/compid are the frame's *source*. The body is the decoded fields plus
  ``_direction`` ("rx"/"tx"), ``_link`` and ``_raw_base64`` (the exact frame bytes, so a tlog can
  be rebuilt). NaN/inf floats are written as null; the raw frame keeps the exact value.
- ``/mavlink/{sysid}/{compid}/UNKNOWN_{msgid}``, schema ``mavlink.UNKNOWN``: a frame of a
  message id the dialect does not know (raw bytes only).
- ``/mavlink/unknown/BAD_DATA``, schema ``mavlink.BAD_DATA``: bytes pymavlink could not parse.
- ``/vehicle/{sysid}/location``, schema ``foxglove.LocationFix``: for Foxglove's Map panel.
- ``/map/area`` and ``/plan/paths`` (or any topic), schema ``foxglove.GeoJSON``.
- any event topic, schema named by the caller (e.g. ``decsmu.StagePlan``).

Crash safety: chunks are small and the file is flushed at least every ``flush_interval_s`` of
wall time (checked on each write and by a background timer), so a killed process loses at most
that much; ``close()`` writes the summary and indexes. All methods are thread-safe.

Write failures (a full disk, a file that went away): every OSError becomes a `RecorderError`
naming the file, and the recording ends there; what reached the disk stays readable
(:func:`mission_io.logs.iter_log` reads every complete chunk). What the caller sees depends on
``on_error``:

- ``on_error=None`` (the default): the failure is raised. Every later ``record_*``, ``add_*`` and
  ``flush()`` raises that error again, and ``close()`` releases the file, raising only if the
  error has not been raised yet (a failure of the background flush is raised by the next call).
- ``on_error=callback``: the first failure, wherever it happens (a ``record_*``/``add_*`` call,
  ``flush()``, ``close()``, the background flush thread), calls ``callback(error)`` once, outside
  the recorder's lock, in the thread that hit it (a failure to write the header, in the
  constructor, is told by the first call after it, so the callback never runs before the
  constructor has returned). The recorder
  is then *stopped*: ``stopped`` is True, ``error`` holds the `RecorderError`, every later
  ``record_*``/``add_*`` returns at once without encoding anything (``dropped`` counts them),
  ``flush()`` does nothing and ``close()`` quietly releases the file. Nothing is raised, so the
  mission goes on without its log.

A file that cannot be created at all (a missing directory that cannot be made, no permission)
raises `RecorderError` from the constructor either way.

Subscribers (``on_record``): every message of ``record_location``, ``record_geojson`` and
``record_event`` is also handed, as the exact JSON bytes written, to ``on_record(topic,
schema_name, data, log_time_ns)``, in the caller's thread and outside the recorder's lock, even
once the recording has stopped (a full disk must not blind a live view). The MAVLink frames are
not. `schema_data(name)` gives the schema a subscriber's channel should carry. A subscriber
must be quick and must not raise (the live view, `planner.live`, hands the bytes to a server
thread).
"""

from __future__ import annotations

import base64
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mission_io.log_schema import (
    _BAD_DATA_JSON_SCHEMA,
    _DIRECTIONS,
    _SETUP_SIGNING_KEY_AT,
    _UNKNOWN_JSON_SCHEMA,
    BAD_DATA_SCHEMA,
    BAD_DATA_TOPIC,
    GENERIC_EVENT_SCHEMA,
    GEOJSON_SCHEMA,
    INTEGER_RANGES,
    LOCATION_FIX_SCHEMA,
    MAP_AREA_TOPIC,
    PLAN_PATHS_TOPIC,
    UNKNOWN_SCHEMA,
    _dumps,
    _source_ids,
    _unknown_msgid,
    location_topic,
    mavlink_message_schema,
    mavlink_topic,
    schema_data,
)
from mission_io.mcap_file import (
    DEFAULT_CHUNK_SIZE_BYTES,
    Compression,
    RecorderError,
    _RecordingFile,
    _stoppable,
)

__all__ = [
    "BAD_DATA_TOPIC",
    "Compression",
    "DEFAULT_CHUNK_SIZE_BYTES",
    "GEOJSON_SCHEMA",
    "INTEGER_RANGES",
    "LOCATION_FIX_SCHEMA",
    "MAP_AREA_TOPIC",
    "PLAN_PATHS_TOPIC",
    "Recorder",
    "RecorderError",
    "location_topic",
    "mavlink_message_schema",
    "mavlink_topic",
    "schema_data",
]


class _MessageType:
    """What the hot path needs about one pymavlink message class, computed once."""

    __slots__ = ("msgname", "fieldnames", "char_fields", "schema_id")

    def __init__(self, message_class: type[mavlink2.MAVLink_message], schema_id: int) -> None:
        self.msgname: str = message_class.msgname
        self.fieldnames: tuple[str, ...] = tuple(message_class.fieldnames)
        self.char_fields: tuple[str, ...] = tuple(
            name for name, fieldtype in zip(message_class.fieldnames, message_class.fieldtypes) if fieldtype == "char"
        )
        self.schema_id = schema_id


class Recorder(_RecordingFile):
    """Writes one MCAP recording; every ``record_*`` method may be called from any thread.

    Parameters
    ----------
    path
        The file to create (parent directories are created). What happens when it exists is
        ``exists``'s: "replace" it (the default), "fail" (`RecorderError`, the file untouched) or
        "suffix": the first free one of ``name-2.mcap``, ``name-3.mcap`` ... is created instead
        (``path`` then names the file written). "fail" and "suffix" create the file exclusively
        (O_EXCL): two recorders never write one file, whatever runs beside them.
    chunk_size_bytes
        Uncompressed size at which a chunk is closed. A killed process loses its open chunk.
    flush_interval_s
        Wall time after which buffered messages are written out, checked on every write and by a
        background timer thread. None disables time-based flushing (chunks still close by size).
    compression
        "zstd", "lz4" or "none", per chunk.
    profile
        The MCAP header profile (empty: none).
    on_error
        Called once with the `RecorderError` of the first write failure; the recorder then stops
        recording instead of raising (see the module docstring). None: failures are raised.
    on_record
        A subscriber: ``on_record(topic, schema_name, data, log_time_ns)`` for every location,
        GeoJSON and event message, with the JSON bytes written (see the module docstring).

    Examples
    --------
    >>> with Recorder("logs/run.mcap") as rec:                      # doctest: +SKIP
    ...     rec.record_mavlink(msg, direction="rx", link="vehicle1", log_time_ns=time.time_ns())
    ...     rec.record_location(1, 47.39, 8.54, 120.0, log_time_ns=time.time_ns())
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_SIZE_BYTES,
        flush_interval_s: float | None = 1.0,
        compression: Compression = "zstd",
        profile: str = "",
        on_error: Callable[[RecorderError], None] | None = None,
        on_record: Callable[[str, str, bytes, int], None] | None = None,
        exists: str = "replace",
    ) -> None:
        self._schema_ids: dict[str, int] = {}
        self._topic_channels: dict[str, tuple[int, int]] = {}
        self._message_types: dict[type, _MessageType] = {}
        self._mavlink_channels: dict[tuple[type, int, int], tuple[int, str]] = {}
        self._counts: dict[str, int] = {}
        self._message_count = 0
        self._message_bytes = 0
        super().__init__(
            path,
            chunk_size_bytes=chunk_size_bytes,
            flush_interval_s=flush_interval_s,
            compression=compression,
            profile=profile,
            on_error=on_error,
            on_record=on_record,
            exists=exists,
        )

    # --- counters --------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics."""
        return self._message_count

    @property
    def message_bytes(self) -> int:
        """Bytes of message bodies written so far (before compression)."""
        return self._message_bytes

    # --- recording -------------------------------------------------------------------------

    @_stoppable
    def record_mavlink(
        self,
        msg: mavlink2.MAVLink_message,
        *,
        direction: str,
        link: str,
        log_time_ns: int | None = None,
        raw: bytes | None = None,
    ) -> None:
        """Record one MAVLink frame, decoded and raw, with its receive (or send) time.

        ``raw`` defaults to ``msg.get_msgbuf()`` (set by pymavlink when it parses or packs a
        frame). A ``MAVLink_bad_data`` goes to ``/mavlink/unknown/BAD_DATA`` with its bytes.
        """
        if direction not in _DIRECTIONS:
            raise RecorderError(f"direction must be 'rx' or 'tx', not {direction!r}")
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        frame = bytes(msg.get_msgbuf() if raw is None else raw)
        secret = msg.get_type() == "SETUP_SIGNING"
        if secret:  # a signing key never reaches a log: its bytes are zeroed, decoded and raw
            frame = (
                frame[:_SETUP_SIGNING_KEY_AT]
                + bytes(len(frame[_SETUP_SIGNING_KEY_AT : _SETUP_SIGNING_KEY_AT + 32]))
                + frame[_SETUP_SIGNING_KEY_AT + 32 :]
            )
        envelope = (direction, link, base64.b64encode(frame).decode("ascii"))
        message_class = type(msg)
        message_type = self._message_types.get(message_class)
        if message_type is None:
            # By type name, not class: a frame parsed by another pymavlink dialect module works too.
            kind = msg.get_type()
            if kind == "BAD_DATA":
                body: dict[str, Any] = {"reason": str(getattr(msg, "reason", ""))}
                self._write_raw_kind(
                    BAD_DATA_TOPIC, BAD_DATA_SCHEMA, _BAD_DATA_JSON_SCHEMA, body, envelope, log_time_ns
                )
                return
            if kind.startswith("UNKNOWN_"):
                sysid, compid = _source_ids(msg, frame)
                msgid = _unknown_msgid(frame)
                topic = mavlink_topic(sysid, compid, f"UNKNOWN_{msgid}")
                body = {"msgid": msgid}
                self._write_raw_kind(topic, UNKNOWN_SCHEMA, _UNKNOWN_JSON_SCHEMA, body, envelope, log_time_ns)
                return
            message_type = self._register_message_type(message_class)
        sysid, compid = _source_ids(msg, frame)
        body = {name: getattr(msg, name) for name in message_type.fieldnames}
        if secret:
            body["secret_key"] = [0] * 32
        for name in message_type.char_fields:
            value = body[name]
            if isinstance(value, (bytes, bytearray)):
                body[name] = value.decode(errors="backslashreplace").rstrip("\x00")
        body["_direction"], body["_link"], body["_raw_base64"] = envelope
        data = _dumps(body)

        key = (message_class, sysid, compid)
        with self._lock:
            self._check_open()
            entry = self._mavlink_channels.get(key)
            if entry is None:
                topic = mavlink_topic(sysid, compid, message_type.msgname)
                entry = (self._channel_locked(topic, message_type.schema_id), topic)
                self._mavlink_channels[key] = entry
            self._add_locked(entry[0], entry[1], log_time_ns, data)

    @_stoppable
    def record_location(
        self,
        sysid: int,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        log_time_ns: int | None = None,
        *,
        color: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Record a vehicle position as ``foxglove.LocationFix`` on ``/vehicle/{sysid}/location``.

        ``color`` is an optional RGBA tuple in 0..1 for the Map panel.
        """
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        fix: dict[str, Any] = {
            "timestamp": {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000},
            "frame_id": f"vehicle{sysid}",
            "latitude": float(lat_deg),
            "longitude": float(lon_deg),
            "altitude": float(alt_m),
            "position_covariance": [0.0] * 9,
            "position_covariance_type": 0,
        }
        if color is not None:
            fix["color"] = dict(zip("rgba", (float(c) for c in color)))
        self._write_topic(location_topic(sysid), LOCATION_FIX_SCHEMA, None, fix, log_time_ns)

    @_stoppable
    def record_geojson(self, topic: str, geojson: Mapping[str, Any] | str, log_time_ns: int | None = None) -> None:
        """Record a GeoJSON object (or its text) as ``foxglove.GeoJSON``, e.g. on ``/map/area``."""
        text = geojson if isinstance(geojson, str) else _dumps(dict(geojson)).decode("utf-8")
        self._write_topic(topic, GEOJSON_SCHEMA, None, {"geojson": text}, log_time_ns)

    @_stoppable
    def record_event(
        self,
        topic: str,
        payload: Mapping[str, Any],
        log_time_ns: int | None = None,
        *,
        schema_name: str | None = None,
    ) -> None:
        """Record a planner event (a JSON object) on its own channel.

        The channel's schema is a permissive jsonschema named ``schema_name`` (``decsmu.Event``
        by default); a topic keeps the schema it was first recorded with. numpy arrays and
        scalars become lists and numbers, bytes become base64, NaN becomes null.
        """
        self._write_topic(
            topic, schema_name or GENERIC_EVENT_SCHEMA, None, dict(payload), log_time_ns, requested_schema=schema_name
        )

    @_stoppable
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (string keys and values), e.g. the run's configuration."""
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise RecorderError(f"metadata {name!r}: keys and values must be strings")
        with self._lock:
            self._check_open()
            with self._writing():
                self._writer.add_metadata(name, dict(data))
            self._dirty = True

    @_stoppable
    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Add an attachment, e.g. the map image (``"image/png"``) or the YAML configuration."""
        now = time.time_ns()
        with self._lock:
            self._check_open()
            with self._writing():
                self._writer.add_attachment(
                    create_time=now,
                    log_time=now if log_time_ns is None else log_time_ns,
                    name=name,
                    media_type=media_type,
                    data=bytes(data),
                )
            self._dirty = True

    # --- internals -------------------------------------------------------------------------

    def _register_message_type(self, message_class: type[mavlink2.MAVLink_message]) -> _MessageType:
        schema = mavlink_message_schema(message_class)
        with self._lock:
            self._check_open()
            schema_id = self._schema_locked(schema["title"], schema)
            message_type = _MessageType(message_class, schema_id)
            self._message_types[message_class] = message_type
            return message_type

    def _schema_locked(self, name: str, schema: Mapping[str, Any] | None) -> int:
        schema_id = self._schema_ids.get(name)
        if schema_id is None:
            data = schema_data(name, schema)
            with self._writing():
                schema_id = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
            self._schema_ids[name] = schema_id
        return schema_id

    def _channel_locked(self, topic: str, schema_id: int) -> int:
        with self._writing():
            return self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)

    def _write_raw_kind(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        body: dict[str, Any],
        envelope: tuple[str, str, str],
        log_time_ns: int,
    ) -> None:
        body["_direction"], body["_link"], body["_raw_base64"] = envelope
        self._write_topic(topic, schema_name, schema, body, log_time_ns, requested_schema=schema_name, subscribed=False)

    def _write_topic(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any] | None,
        body: Any,
        log_time_ns: int | None,
        requested_schema: str | None = None,
        subscribed: bool = True,
    ) -> None:
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        data = _dumps(body)
        if subscribed and self._on_record is not None:
            self._on_record(topic, schema_name, data, log_time_ns)
        with self._lock:
            self._check_open()
            entry = self._topic_channels.get(topic)
            if entry is None:
                schema_id = self._schema_locked(schema_name, schema)
                entry = (self._channel_locked(topic, schema_id), schema_id)
                self._topic_channels[topic] = entry
            elif requested_schema is not None and self._schema_ids.get(requested_schema) != entry[1]:
                raise RecorderError(f"topic {topic} is already recorded with another schema than {requested_schema}")
            self._add_locked(entry[0], topic, log_time_ns, data)

    def _add_locked(self, channel_id: int, topic: str, log_time_ns: int, data: bytes) -> None:
        with self._writing():
            self._writer.add_message(channel_id=channel_id, log_time=log_time_ns, data=data, publish_time=log_time_ns)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        self._message_count += 1
        self._message_bytes += len(data)
        self._dirty = True
        if len(self._chunk_indexes) > self._packed_chunks:  # a chunk closed by size
            self._pack_chunk_indexes_locked()
        if self._flush_interval_s is not None and time.monotonic() - self._last_flush >= self._flush_interval_s:
            self._flush_locked()
