"""Recorder(on_error=...): a full disk stops the recording with one warning, and the caller goes on."""

from __future__ import annotations

import errno
import io
import os
import threading
import time
from pathlib import Path

import pytest

import mission_io.mcap_file as recorder_module
from benchmarks.recorder import message_pool
from mission_io.logs import iter_log
from mission_io.recorder import Recorder, RecorderError

T0 = 1_700_000_000_000_000_000
DISK_FULL = os.strerror(errno.ENOSPC)
HAVE_DEV_FULL = os.path.exists("/dev/full")


class FullAfter(io.FileIO):
    """A file on a disk that fills up after ``limit`` bytes: the write that crosses the limit
    writes what fits (a short write), every later one raises ENOSPC, as a real disk does."""

    def __init__(self, path: str | Path, limit: int) -> None:
        super().__init__(path, "wb")
        self.limit = limit
        self.written = 0
        self.refused = 0

    def write(self, data) -> int:  # noqa: ANN001 - any bytes-like object
        room = self.limit - self.written
        if room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, DISK_FULL)
        n = super().write(bytes(memoryview(data)[:room]))
        self.written += n
        return n


@pytest.fixture
def small_disk(monkeypatch):
    """``small_disk(limit)``: the next Recorder writes to a disk with ``limit`` bytes free."""
    disks: list[FullAfter] = []

    def install(limit: int) -> list[FullAfter]:
        def fake_open(path, mode="r", *args, **kwargs):  # noqa: ANN001
            assert mode == "wb"
            raw = FullAfter(path, limit)
            disks.append(raw)
            return io.BufferedWriter(raw)

        monkeypatch.setattr(recorder_module, "open", fake_open, raising=False)
        return disks

    return install


def fill_disk_under(recorder: Recorder) -> None:
    """From now on every write of `recorder` reaches /dev/full, as if its disk had filled up."""
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, recorder._stream.fileno())
    finally:
        os.close(full)


class Warnings:
    """An on_error callback that keeps what it was called with, and from which thread."""

    def __init__(self) -> None:
        self.errors: list[RecorderError] = []
        self.threads: list[str] = []

    def __call__(self, error: RecorderError) -> None:
        self.errors.append(error)
        self.threads.append(threading.current_thread().name)


def record_many(recorder: Recorder, n: int, start: int = 0) -> None:
    pool = message_pool(size=50, vehicles=2)
    for i in range(start, start + n):
        if i % 3 == 0:
            recorder.record_event("/seq", {"i": i, "pad": "x" * 60}, T0 + i)
        elif i % 3 == 1:
            recorder.record_location(1, 21.3 + i * 1e-7, -157.8, 120.0, T0 + i)
        else:
            recorder.record_mavlink(pool[i % len(pool)], direction="rx", link="vehicle1", log_time_ns=T0 + i)


def test_a_disk_that_fills_up_stops_the_recording_with_one_warning(tmp_path, small_disk):
    disks = small_disk(40_000)
    path = tmp_path / "full.mcap"
    warnings = Warnings()
    recorder = Recorder(path, chunk_size_bytes=2048, flush_interval_s=None, on_error=warnings)
    assert not recorder.stopped and recorder.error is None and recorder.dropped == 0
    record_many(recorder, 3000)  # about 250 KB of messages: the disk fills a sixth of the way in
    assert len(warnings.errors) == 1
    [error] = warnings.errors
    assert isinstance(error, RecorderError)
    assert str(error) == f"cannot write recording {path}: {DISK_FULL}" and "\n" not in str(error)
    assert isinstance(error.__cause__, OSError) and error.__cause__.errno == errno.ENOSPC
    assert recorder.stopped and recorder.error is error
    ignored = recorder.dropped
    assert 2000 < ignored < 3000  # every call after the failure, and none before
    # Later calls of every kind are quiet no-ops; a write reaches the disk no more.
    refused = disks[0].refused
    recorder.record_event("/seq", {"not json": object()}, T0)  # not even encoded
    recorder.add_metadata("late", {"a": "b"})
    recorder.add_attachment("late.bin", "application/octet-stream", b"x")
    recorder.record_geojson("/map/area", {"type": "FeatureCollection", "features": []}, T0)
    recorder.flush()
    recorder.close()
    recorder.close()
    assert recorder.closed and recorder.dropped == ignored + 4
    assert disks[0].refused <= refused + 1  # close() may try its buffer once
    assert len(warnings.errors) == 1
    # What reached the disk is readable: every complete chunk, in order.
    assert path.stat().st_size == 40_000
    log = iter_log(path)
    seqs = [data["i"] for topic, _, _, data in log if topic == "/seq"]
    assert not log.complete and log.damage.startswith("truncated")
    assert len(seqs) > 100 and seqs == list(range(0, 3 * len(seqs), 3))


def test_without_a_callback_the_failure_is_raised_as_before(tmp_path, small_disk):
    small_disk(20_000)
    recorder = Recorder(tmp_path / "raise.mcap", chunk_size_bytes=2048, flush_interval_s=None)
    with pytest.raises(RecorderError, match=DISK_FULL):
        record_many(recorder, 3000)
    assert recorder.stopped and recorder.error is not None and recorder.dropped == 0
    with pytest.raises(RecorderError, match=DISK_FULL):
        recorder.record_event("/seq", {"i": 0}, T0)
    recorder.close()


@pytest.mark.skipif(not HAVE_DEV_FULL, reason="no /dev/full")
@pytest.mark.parametrize("where", ["record", "flush", "close"])
def test_dev_full_stops_the_recording_wherever_it_is_hit(tmp_path, where):
    warnings = Warnings()
    path = tmp_path / f"{where}.mcap"
    recorder = Recorder(path, chunk_size_bytes=1024, flush_interval_s=None, on_error=warnings)
    recorder.record_event("/e", {"i": -1}, T0)
    recorder.flush()
    fill_disk_under(recorder)
    if where == "record":
        for i in range(1000):  # chunks close every ~1 KiB and soon overflow the stream buffer
            recorder.record_event("/e", {"i": i, "pad": "x" * 100}, T0 + i)
        assert 0 < recorder.dropped < 1000
    elif where == "flush":
        recorder.record_event("/e", {"i": 0}, T0)
        recorder.flush()
        assert recorder.dropped == 0
    else:
        recorder.record_event("/e", {"i": 0}, T0)
    recorder.close()
    assert len(warnings.errors) == 1 and warnings.errors[0] is recorder.error
    assert str(recorder.error) == f"cannot write recording {path}: {DISK_FULL}"
    recorder.record_event("/e", {}, T0)  # after close too: a no-op, not "closed"
    assert sum(1 for _ in iter_log(path)) == 1  # what reached the disk before it filled


@pytest.mark.skipif(not HAVE_DEV_FULL, reason="no /dev/full")
def test_failure_of_the_background_flush_warns_from_the_timer_thread(tmp_path, monkeypatch):
    thread_errors = []
    monkeypatch.setattr(threading, "excepthook", thread_errors.append)
    warnings = Warnings()
    recorder = Recorder(tmp_path / "timer.mcap", flush_interval_s=0.05, on_error=warnings)
    recorder.record_event("/e", {"i": 0}, T0)
    fill_disk_under(recorder)
    recorder._timer.join(timeout=5.0)
    assert not recorder._timer.is_alive() and thread_errors == []
    assert warnings.threads == ["mcap-flush"] and recorder.stopped
    recorder.record_event("/e", {"i": 1}, T0 + 1)
    recorder.flush()
    recorder.close()
    assert len(warnings.errors) == 1 and recorder.dropped == 1


@pytest.mark.skipif(not HAVE_DEV_FULL, reason="no /dev/full")
@pytest.mark.parametrize("first_call", ["record", "flush", "close"])
def test_a_full_disk_at_the_start_gives_a_stopped_recorder(tmp_path, first_call):
    warnings = Warnings()
    recorder = Recorder("/dev/full", on_error=warnings)
    # Told by the first call, not from inside the constructor (its owner may not be set up yet).
    assert recorder.stopped and warnings.errors == []
    assert str(recorder.error) == f"cannot write recording /dev/full: {DISK_FULL}"
    {"record": lambda: recorder.record_event("/e", {}, T0), "flush": recorder.flush, "close": recorder.close}[
        first_call
    ]()
    assert warnings.errors == [recorder.error]
    recorder.record_event("/e", {}, T0)
    recorder.close()
    assert recorder.dropped == (2 if first_call == "record" else 1) and len(warnings.errors) == 1
    # A file that cannot be created at all is still an error of the constructor.
    (tmp_path / "file").write_text("")
    with pytest.raises(RecorderError, match="cannot create recording"):
        Recorder(tmp_path / "file" / "run.mcap", on_error=warnings)


def test_threads_recording_when_the_disk_fills_get_one_warning(tmp_path, small_disk):
    small_disk(30_000)
    warnings = Warnings()
    recorder = Recorder(tmp_path / "threads.mcap", chunk_size_bytes=2048, flush_interval_s=0.01, on_error=warnings)
    per_thread = 1500
    threads = [threading.Thread(target=record_many, args=(recorder, per_thread, k * per_thread)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    recorder.close()
    assert len(warnings.errors) == 1
    assert 0 < recorder.dropped < 4 * per_thread
    assert recorder.message_count + recorder.dropped <= 4 * per_thread
    assert sum(1 for _ in iter_log(tmp_path / "threads.mcap")) <= recorder.message_count


def test_a_stopped_recorder_is_cheap(tmp_path, small_disk):
    small_disk(5_000)
    recorder = Recorder(tmp_path / "cheap.mcap", chunk_size_bytes=1024, flush_interval_s=None, on_error=lambda e: None)
    record_many(recorder, 500)
    assert recorder.stopped
    msg = message_pool(size=1)[0]
    t0 = time.perf_counter()
    for i in range(100_000):
        recorder.record_mavlink(msg, direction="rx", link="vehicle1", log_time_ns=T0 + i)
    per_call_us = (time.perf_counter() - t0) / 100_000 * 1e6
    recorder.close()
    assert per_call_us < 20  # a lock and a counter; recording a frame costs ~20x more
