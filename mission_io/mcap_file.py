"""One MCAP file being written: its creation (``exists``), the mcap Writer, flushing (on each
write and by a timer thread), and what a write failure does (raise, or ``on_error`` and stop).

`Recorder` (`mission_io.recorder`) builds on `_RecordingFile`; the rules are in its docstring.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Literal, TypeVar

from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, Writer

from decsmu_base.signals import held
from mission_io.errors import MissionIoError

__all__ = ["Compression", "DEFAULT_CHUNK_SIZE_BYTES", "MAX_SUFFIX", "RecorderError"]

DEFAULT_CHUNK_SIZE_BYTES = 128 * 1024
Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecorderError(MissionIoError, ValueError):
    """The recording cannot be created, or the recorder was used wrongly (closed, bad argument)."""


class _Stopped(Exception):
    """Internal: the recording stopped (callback mode); unwinds a write to its public method."""


_Method = TypeVar("_Method", bound=Callable[..., None])
_File = TypeVar("_File", bound="_RecordingFile")
# what a subscriber (on_record) is handed: still encoded once the recording stopped
_SUBSCRIBED_METHODS = frozenset(("record_location", "record_geojson", "record_event"))


def _stoppable(method: _Method) -> _Method:
    """A public write: a no-op once the recorder stopped; tells ``on_error`` when it stops here."""

    subscribed = method.__name__ in _SUBSCRIBED_METHODS

    @functools.wraps(method)
    def wrapper(self: _RecordingFile, *args: Any, **kwargs: Any) -> None:
        if self._stopped and not (subscribed and self._on_record is not None):
            self._count_dropped()
            return
        try:
            with held():  # a stop signal waits for the record to be whole (decsmu_base.signals)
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


class _PackedRecord:
    """An MCAP summary record kept as its encoded bytes (see Recorder: chunk indexes)."""

    __slots__ = ("data",)

    def __init__(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.data = builder.end()

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class _RecordingFile:
    """The file side of a `Recorder`: created at once, written under one lock, failures handled
    as ``on_error`` says; subclasses write through `_writing` with the lock held."""

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size_bytes: int,
        flush_interval_s: float | None,
        compression: Compression,
        profile: str,
        on_error: Callable[[RecorderError], None] | None,
        on_record: Callable[[str, str, bytes, int], None] | None,
        exists: str,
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
        self._stop_timer = threading.Event()
        self._timer: threading.Thread | None = None
        try:
            with held():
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

    def __enter__(self: _File) -> _File:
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
            with held(), self._lock:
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
        with held(), self._lock:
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

    def _check_open(self) -> None:
        if self._stopped:  # stopped since the caller's first check, by another thread
            self._dropped += 1
            raise _Stopped
        if self._closed:
            raise RecorderError(f"recording {self.path} is closed")
        self._raise_failure_locked()
