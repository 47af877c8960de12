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
import functools
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Literal, Mapping, TypeVar

from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, Writer
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mission_io.errors import MissionIoError

__all__ = [
    "BAD_DATA_TOPIC",
    "Compression",
    "DEFAULT_CHUNK_SIZE_BYTES",
    "GEOJSON_SCHEMA",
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

DEFAULT_CHUNK_SIZE_BYTES = 128 * 1024
LOCATION_FIX_SCHEMA = "foxglove.LocationFix"
GEOJSON_SCHEMA = "foxglove.GeoJSON"
MAP_AREA_TOPIC = "/map/area"
PLAN_PATHS_TOPIC = "/plan/paths"
BAD_DATA_TOPIC = "/mavlink/unknown/BAD_DATA"
BAD_DATA_SCHEMA = "mavlink.BAD_DATA"
UNKNOWN_SCHEMA = "mavlink.UNKNOWN"
GENERIC_EVENT_SCHEMA = "decsmu.Event"

Compression = Literal["zstd", "lz4", "none"]
_DIRECTIONS = frozenset(("rx", "tx"))
# SETUP_SIGNING (MAVLink 2 only): 10 header bytes, then initial_timestamp (8), target system and
# component (1 + 1), then the 32-byte key.
_SETUP_SIGNING_KEY_AT = 20
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_SEPARATORS = (",", ":")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD

INTEGER_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
_ENVELOPE_PROPERTIES: dict[str, Any] = {
    "_direction": {"enum": ["rx", "tx"], "description": "rx: received by this process, tx: sent"},
    "_link": {"type": "string", "description": "name of the link the frame went over"},
    "_raw_base64": {
        "type": "string",
        "contentEncoding": "base64",
        "description": "the exact MAVLink frame bytes",
    },
}
_ENVELOPE_KEYS = list(_ENVELOPE_PROPERTIES)


class RecorderError(MissionIoError, ValueError):
    """The recording cannot be created, or the recorder was used wrongly (closed, bad argument)."""


class _Stopped(Exception):
    """Internal: the recording stopped (callback mode); unwinds a write to its public method."""


_Method = TypeVar("_Method", bound=Callable[..., None])
# what a subscriber (on_record) is handed: still encoded once the recording stopped
_SUBSCRIBED_METHODS = frozenset(("record_location", "record_geojson", "record_event"))


def _stoppable(method: _Method) -> _Method:
    """A public write: a no-op once the recorder stopped; tells ``on_error`` when it stops here."""

    subscribed = method.__name__ in _SUBSCRIBED_METHODS

    @functools.wraps(method)
    def wrapper(self: Recorder, *args: Any, **kwargs: Any) -> None:
        if self._stopped and not (subscribed and self._on_record is not None):
            self._count_dropped()
            return
        try:
            method(self, *args, **kwargs)
        except _Stopped:
            self._notify()

    return wrapper  # type: ignore[return-value]


MAX_SUFFIX = 10_000


def _create(path: Path, exists: str) -> BinaryIO:
    """The recording's file, opened for writing as `Recorder`'s ``exists`` says; its ``name`` is
    the path created (a suffixed one for "suffix")."""
    if exists == "replace":
        return open(path, "wb")
    if exists == "fail":
        return open(path, "xb")
    for n in range(1, MAX_SUFFIX + 1):
        candidate = path if n == 1 else path.with_name(f"{path.stem}-{n}{path.suffix}")
        try:
            return open(candidate, "xb")
        except FileExistsError:
            continue
    raise FileExistsError(f"{path} and its {MAX_SUFFIX - 1} suffixed names exist")


def _write_failure(path: Path, error: OSError) -> str:
    return f"cannot write recording {path}: {error.strerror or error}"


def mavlink_topic(sysid: int, compid: int, msgname: str) -> str:
    """Topic of a MAVLink frame from source ``sysid``/``compid``, e.g. ``/mavlink/1/1/HEARTBEAT``."""
    return f"/mavlink/{sysid}/{compid}/{msgname}"


def location_topic(sysid: int) -> str:
    """Topic of a vehicle's ``foxglove.LocationFix`` channel, e.g. ``/vehicle/1/location``."""
    return f"/vehicle/{sysid}/location"


def _field_schema(fieldtype: str, array_length: int, units: str, enum: str) -> dict[str, Any]:
    notes = [f"{fieldtype}[{array_length}]" if array_length else fieldtype]
    if units:
        notes.append(f"units {units}")
    if enum:
        notes.append(f"enum {enum}")
    description = "; ".join(notes)
    if fieldtype == "char":
        return {"type": "string", "description": description}
    if fieldtype in INTEGER_RANGES:
        low, high = INTEGER_RANGES[fieldtype]
        item: dict[str, Any] = {"type": "integer", "minimum": low, "maximum": high}
    else:
        item = {"type": ["number", "null"]}
    if not array_length:
        return {**item, "description": description}
    return {
        "type": "array",
        "items": item,
        "minItems": array_length,
        "maxItems": array_length,
        "description": description,
    }


def mavlink_message_schema(message_class: type[mavlink2.MAVLink_message]) -> dict[str, Any]:
    """The jsonschema of the recorded JSON body of one pymavlink message class."""
    units = getattr(message_class, "fieldunits_by_name", {})
    enums = getattr(message_class, "fieldenums_by_name", {})
    # pymavlink lists array_lengths in wire order (ordered_fieldnames), fieldtypes in fieldnames order.
    array_lengths = dict(zip(message_class.ordered_fieldnames, message_class.array_lengths))
    properties: dict[str, Any] = {}
    for name, fieldtype in zip(message_class.fieldnames, message_class.fieldtypes):
        properties[name] = _field_schema(fieldtype, array_lengths[name], units.get(name, ""), enums.get(name, ""))
    properties.update(_ENVELOPE_PROPERTIES)
    doc = " ".join((message_class.__doc__ or "").split())
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavlink.{message_class.msgname}",
        "description": f"MAVLink {message_class.msgname} (id {message_class.id}). {doc}".strip(),
        "type": "object",
        "properties": properties,
        "required": [*message_class.fieldnames, *_ENVELOPE_KEYS],
        "additionalProperties": False,
    }


def _raw_frame_schema(name: str, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "type": "object",
        "properties": {**extra, **_ENVELOPE_PROPERTIES},
        "required": [*extra, *_ENVELOPE_KEYS],
        "additionalProperties": False,
    }


_BAD_DATA_JSON_SCHEMA = _raw_frame_schema(
    BAD_DATA_SCHEMA, {"reason": {"type": "string", "description": "why pymavlink rejected the bytes"}}
)
_UNKNOWN_JSON_SCHEMA = _raw_frame_schema(
    UNKNOWN_SCHEMA, {"msgid": {"type": "integer", "minimum": 0, "description": "MAVLink message id"}}
)


def _event_schema(name: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, "type": "object"}


def _vendored_schema(filename: str) -> bytes:
    return resources.files("mission_io").joinpath("schemas", filename).read_bytes()


@functools.lru_cache(maxsize=256)
def _schema_data_cached(name: str) -> bytes:
    if name == LOCATION_FIX_SCHEMA:
        return _vendored_schema("LocationFix.json")
    if name == GEOJSON_SCHEMA:
        return _vendored_schema("GeoJSON.json")
    return json.dumps(_event_schema(name), indent=1).encode()


def schema_data(name: str, schema: Mapping[str, Any] | None = None) -> bytes:
    """The jsonschema a channel of schema ``name`` carries in the log (Foxglove's own for
    ``foxglove.LocationFix`` and ``foxglove.GeoJSON``, a permissive object schema for events)."""
    if schema is not None and name not in (LOCATION_FIX_SCHEMA, GEOJSON_SCHEMA):
        return json.dumps(schema, indent=1).encode()
    return _schema_data_cached(name)


def _finite(value: Any) -> Any:
    """``value`` with every NaN/inf float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if hasattr(value, "tolist"):  # numpy arrays and scalars from the planner
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


_STRICT_ENCODER = json.JSONEncoder(separators=_SEPARATORS, allow_nan=False, default=_json_default)
_LENIENT_ENCODER = json.JSONEncoder(separators=_SEPARATORS, default=_json_default)


def _dumps(body: Any) -> bytes:
    try:
        text = _STRICT_ENCODER.encode(body)
    except ValueError:  # a NaN or inf somewhere: rare, so the fast path stays strict
        text = _STRICT_ENCODER.encode(_finite(json.loads(_LENIENT_ENCODER.encode(body))))
    return text.encode("utf-8")


def _source_ids(msg: mavlink2.MAVLink_message, raw: bytes) -> tuple[int, int]:
    header = msg.get_header()
    if header.msgId >= 0:
        return header.srcSystem, header.srcComponent
    if len(raw) >= 7 and raw[0] == _MAGIC_V2:
        return raw[5], raw[6]
    if len(raw) >= 5 and raw[0] == _MAGIC_V1:
        return raw[3], raw[4]
    return 0, 0


def _unknown_msgid(raw: bytes) -> int:
    if len(raw) >= 10 and raw[0] == _MAGIC_V2:
        return int.from_bytes(raw[7:10], "little")
    if len(raw) >= 6 and raw[0] == _MAGIC_V1:
        return raw[5]
    return 0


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


class _PackedRecord:
    """An MCAP summary record kept as its encoded bytes (see Recorder: chunk indexes)."""

    __slots__ = ("data",)

    def __init__(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.data = builder.end()

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class Recorder:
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
        if exists not in ("replace", "fail", "suffix"):
            raise RecorderError(f"exists must be replace, fail or suffix, not {exists!r}")
        if compression not in _COMPRESSION:
            raise RecorderError(f"compression must be one of {sorted(_COMPRESSION)}, not {compression!r}")
        if chunk_size_bytes <= 0:
            raise RecorderError(f"chunk_size_bytes must be positive, not {chunk_size_bytes}")
        if flush_interval_s is not None and flush_interval_s <= 0:
            raise RecorderError(f"flush_interval_s must be positive or None, not {flush_interval_s}")
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise RecorderError(f"cannot create recording {self.path}: {error.strerror or error}") from error
        try:
            self._stream: BinaryIO = _create(self.path, exists)
        except FileExistsError:
            raise RecorderError(
                f"recording {self.path} exists: it is not overwritten (give another path, or remove it)"
            ) from None
        except OSError as error:
            raise RecorderError(f"cannot create recording {self.path}: {error.strerror or error}") from error
        self.path = Path(self._stream.name)
        self._writer = Writer(self._stream, chunk_size=chunk_size_bytes, compression=_COMPRESSION[compression])
        # The Writer keeps one ChunkIndex object per chunk (a dict of per-channel offsets, ~2.9 KB)
        # until finish() writes them into the summary; kept as their encoded bytes (~0.55 KB) memory
        # stays near flat over long runs. Only finish() reads them, through .write(builder).
        self._chunk_indexes: list = getattr(self._writer, "_Writer__chunk_indices", [])
        self._packed_chunks = 0
        self._lock = threading.Lock()
        self._closed = False
        self._on_error = on_error
        self._on_record = on_record
        # The first write failure, and whether a caller has been told of it yet.
        self._failure: str | None = None
        self._failure_reported = False
        self._error: RecorderError | None = None
        self._stopped = False  # on_error mode, after a failure: every write is a no-op
        self._notified = False
        self._dropped = 0
        self._dirty = False
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schema_ids: dict[str, int] = {}
        self._topic_channels: dict[str, tuple[int, int]] = {}
        self._message_types: dict[type, _MessageType] = {}
        self._mavlink_channels: dict[tuple[type, int, int], tuple[int, str]] = {}
        self._counts: dict[str, int] = {}
        self._message_count = 0
        self._message_bytes = 0
        self._stop_timer = threading.Event()
        self._timer: threading.Thread | None = None
        try:
            self._writer.start(profile=profile, library="decsmu mission_io.recorder")
            self._stream.flush()
        except OSError as error:
            if on_error is None:
                with suppress(OSError):
                    self._stream.close()
                raise RecorderError(_write_failure(self.path, error)) from error
            self._stop_locked(error)  # told by the first call: the owner may not be ready for it yet
            return
        if flush_interval_s is not None:
            self._timer = threading.Thread(target=self._flush_periodically, name="mcap-flush", daemon=True)
            self._timer.start()

    # --- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def stopped(self) -> bool:
        """True once a write failure ended the recording (``error`` says which)."""
        return self._error is not None

    @property
    def error(self) -> RecorderError | None:
        """The write failure that ended the recording, or None."""
        return self._error

    @property
    def dropped(self) -> int:
        """``record_*``/``add_*`` calls ignored because the recording had stopped (``on_error`` mode)."""
        return self._dropped

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the operating system."""
        try:
            with self._lock:
                if not self._closed and not self._stopped:
                    self._raise_failure_locked()
                    self._flush_locked()
        except _Stopped:
            pass
        if self._stopped:
            self._notify()

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it; calling it again does nothing.

        After a write failure the file is closed as far as it was written (no summary). Without
        ``on_error`` the failure is raised here only if no earlier call has raised it; with it,
        close is quiet (a failure while finishing the file calls ``on_error``, once).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            error: RecorderError | None = None
            try:
                if self._failure is None:
                    with self._writing():
                        self._writer.finish()
                        self._stream.flush()
                elif not self._failure_reported and not self._stopped:
                    error = RecorderError(self._failure)
            except RecorderError as failure:
                error = failure
            except _Stopped:
                pass
            finally:
                with suppress(OSError):  # its buffer cannot be written either; the descriptor is freed
                    self._stream.close()
            self._failure_reported = True
        self._stop_timer.set()
        if self._timer is not None and self._timer is not threading.current_thread():
            self._timer.join()
        if self._stopped:
            self._notify()
        if error is not None:
            raise error

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Turn an OSError of the file into the recording's one failure; call with the lock held.

        Raises the `RecorderError`, or with ``on_error`` stops the recorder and raises `_Stopped`
        (the public method that catches it calls ``on_error`` once the lock is released).
        """
        try:
            yield
        except OSError as error:
            if self._on_error is not None:
                self._stop_locked(error)
                raise _Stopped from error
            if self._failure is None:
                self._failure = _write_failure(self.path, error)
                self._error = RecorderError(self._failure)
                self._error.__cause__ = error
            self._failure_reported = True
            raise RecorderError(self._failure) from error

    def _stop_locked(self, error: OSError) -> None:
        """Record the failure and stop recording (``on_error`` mode); with the lock held."""
        if self._failure is None:
            self._failure = _write_failure(self.path, error)
            self._error = RecorderError(self._failure)
            self._error.__cause__ = error
        self._stopped = True

    def _notify(self) -> None:
        """Call ``on_error`` with the failure, the first time only; without the lock held."""
        with self._lock:
            if self._notified or self._on_error is None or self._error is None:
                return
            self._notified = True
        self._on_error(self._error)

    def _count_dropped(self) -> None:
        with self._lock:
            self._dropped += 1
            if self._notified:
                return
        self._notify()

    def _raise_failure_locked(self) -> None:
        if self._failure is not None:
            self._failure_reported = True
            raise RecorderError(self._failure)

    def _flush_locked(self) -> None:
        if self._dirty:
            with self._writing():
                self._writer.flush()
            self._dirty = False
            self._pack_chunk_indexes_locked()
        self._last_flush = time.monotonic()

    def _pack_chunk_indexes_locked(self) -> None:
        indexes = self._chunk_indexes
        for i in range(self._packed_chunks, len(indexes)):
            indexes[i] = _PackedRecord(indexes[i])
        self._packed_chunks = len(indexes)

    def _flush_periodically(self) -> None:
        assert self._flush_interval_s is not None
        while not self._stop_timer.wait(self._flush_interval_s / 2):
            with self._lock:
                if self._closed or self._failure is not None:
                    return
                if time.monotonic() - self._last_flush < self._flush_interval_s:
                    continue
                try:
                    self._flush_locked()
                    continue
                except RecorderError:
                    self._failure_reported = False  # nobody has seen it: the next call raises it
                    return
                except _Stopped:
                    pass
            self._notify()  # on_error mode: this thread hit the failure, so it tells the caller
            return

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

    def _check_open(self) -> None:
        if self._stopped:  # stopped since the caller's first check, by another thread
            self._dropped += 1
            raise _Stopped
        if self._closed:
            raise RecorderError(f"recording {self.path} is closed")
        self._raise_failure_locked()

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
