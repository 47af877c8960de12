"""A damaged log (flipped bytes, broken lengths, a cut) is read past its damage, one chunk lost at most."""

from __future__ import annotations

import json
import random
import struct
import tracemalloc
from pathlib import Path

import pytest
from mcap.reader import make_reader

from benchmarks.recorder import message_pool
from mission_io.logs import LogReader, LostRange, iter_log, salvage, scan_log
from mission_io.recorder import Recorder

T0 = 1_700_000_000_000_000_000
MESSAGES = 6000
CHUNK_HEAD = 9 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8  # opcode, length, times, size, crc, compression, data length


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """Many small chunks (~80); log times are T0 + i for message i, so a chunk's times say which it holds."""
    path = tmp_path_factory.mktemp("damage") / "run.mcap"
    pool = message_pool(size=500, vehicles=3)
    with Recorder(path, chunk_size_bytes=8 * 1024, flush_interval_s=None) as recorder:
        recorder.add_metadata("config", {"uav_count": "3"})
        recorder.add_attachment("island.png", "image/png", b"\x89PNG fake", log_time_ns=T0)
        for i in range(MESSAGES):
            if i % 10 == 0:
                recorder.record_location(1 + i % 3, 47.0 + i * 1e-6, 8.0, 100.0, T0 + i)
            else:
                recorder.record_mavlink(pool[i % len(pool)], direction="rx", link="vehicle1", log_time_ns=T0 + i)
    return path


@pytest.fixture(scope="module")
def whole(recording):
    return list(iter_log(recording))


@pytest.fixture(scope="module")
def chunks(recording):
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) >= 64
    return summary.chunk_indexes


def summary_start(path: Path) -> int:
    return struct.unpack_from("<Q", path.read_bytes()[-8 - 29 :], 9)[0]


def damaged_copy(path: Path, out: Path, *, flips=(), cut: int | None = None) -> Path:
    data = bytearray(path.read_bytes())
    for offset, mask in flips:
        data[offset] ^= mask
    out.write_bytes(bytes(data[:cut]))
    return out


def without(whole, *lost_chunks):
    """The messages of ``whole`` outside the chunks ``lost_chunks``."""
    lost = {t for c in lost_chunks for t in range(c.message_start_time, c.message_end_time + 1)}
    return [m for m in whole if m.log_time_ns not in lost]


def check_salvage(path: Path, tmp_path: Path, expected) -> None:
    """--recover: a valid MCAP with a summary, holding exactly what the reader recovered."""
    out = tmp_path / "salvaged.mcap"
    result = salvage(path, out)
    assert result.messages == len(expected) and not result.complete and result.lost_ranges
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(expected)
        salvaged = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert salvaged == [(m.topic, m.log_time_ns, m.data) for m in expected]
    assert scan_log(out).complete


def test_a_flipped_byte_in_a_chunk_loses_that_chunk_only(recording, whole, chunks, tmp_path):
    middle = chunks[len(chunks) // 2]
    flip = middle.chunk_start_offset + CHUNK_HEAD + middle.compressed_size // 2
    path = damaged_copy(recording, tmp_path / "flipped.mcap", flips=[(flip, 0x10)])
    log = iter_log(path)
    recovered = list(log)
    expected = without(whole, middle)
    assert recovered == expected
    assert len(recovered) / len(whole) >= 0.95
    lost = middle.message_end_time - middle.message_start_time + 1
    start, end = middle.chunk_start_offset, middle.chunk_start_offset + middle.chunk_length
    assert log.lost_ranges == [LostRange(start, end, 1, lost, log.lost_ranges[0].reason)]
    assert not log.complete and not log.truncated
    assert log.damage.startswith(
        f"damaged: bytes {start}-{end} unreadable (1 chunk skipped, {lost} messages lost: chunk"
    )
    assert "\n" not in log.damage
    assert log.metadata == [("config", {"uav_count": "3"})] and len(log.attachments) == 1
    check_salvage(path, tmp_path, expected)


@pytest.mark.parametrize("where", ["first", "middle", "last"])
def test_every_other_chunk_survives_whichever_is_damaged(recording, whole, chunks, tmp_path, where):
    chunk = {"first": chunks[0], "middle": chunks[len(chunks) // 2], "last": chunks[-1]}[where]
    flip = chunk.chunk_start_offset + CHUNK_HEAD + chunk.compressed_size // 3
    path = damaged_copy(recording, tmp_path / "flipped.mcap", flips=[(flip, 0x01)])
    log = iter_log(path)
    # The first chunk holds the schema and channel records of most topics: the summary's stand in.
    assert list(log) == without(whole, chunk)
    assert log.undecodable_count == 0 and len(log.lost_ranges) == 1


def test_without_a_summary_the_reader_still_skips_one_chunk(recording, whole, chunks, tmp_path):
    middle = chunks[len(chunks) // 2]
    flip = middle.chunk_start_offset + CHUNK_HEAD + 5
    cut = summary_start(recording) + 20
    path = damaged_copy(recording, tmp_path / "flipped-cut.mcap", flips=[(flip, 0x80)], cut=cut)
    log = iter_log(path)
    assert list(log) == without(whole, middle)
    assert log.truncated and len(log.lost_ranges) == 2
    assert log.lost_ranges[0][:3] == (middle.chunk_start_offset, middle.chunk_start_offset + middle.chunk_length, 1)
    assert log.lost_ranges[1].messages == 0  # the cut is in the summary
    assert log.damage.startswith("damaged: bytes") and "; the file ends early, bytes" in log.damage


@pytest.mark.parametrize("byte", [0, 1, 2, 5, 7], ids=lambda b: f"length-byte-{b}")
def test_a_damaged_chunk_length_is_read_past(recording, whole, chunks, tmp_path, byte):
    """The Chunk record's own length (u64 after its opcode): the chunk's fields give it back."""
    middle = chunks[len(chunks) // 2]
    path = damaged_copy(recording, tmp_path / "length.mcap", flips=[(middle.chunk_start_offset + 1 + byte, 0x04)])
    log = iter_log(path)
    assert list(log) == whole  # nothing is lost: the chunk's CRC vouches for the repair
    [note] = log.lost_ranges
    assert note.start == middle.chunk_start_offset and note.messages == 0 and note.chunks == 0
    assert not log.complete and "damaged header" in log.damage


@pytest.mark.parametrize(
    "field", ["opcode", "records-length", "uncompressed-size", "compression", "crc", "data-start", "data-end"]
)
def test_any_damaged_chunk_field_loses_one_chunk_at_most(recording, whole, chunks, tmp_path, field):
    middle = chunks[len(chunks) // 2]
    at = middle.chunk_start_offset
    offset = {
        "opcode": at,
        "records-length": at + CHUNK_HEAD - 8,
        "uncompressed-size": at + 9 + 16,
        "compression": at + 9 + 28 + 4 + 1,
        "crc": at + 9 + 24,
        "data-start": at + CHUNK_HEAD,
        "data-end": at + middle.chunk_length - 1,
    }[field]
    path = damaged_copy(recording, tmp_path / "field.mcap", flips=[(offset, 0x20)])
    log = iter_log(path)
    recovered = list(log)
    assert recovered in (whole, without(whole, middle))
    assert log.lost_ranges and not log.complete
    if field in ("opcode", "records-length"):
        assert recovered == whole  # header damage: the chunk is read by its other length
    if recovered != whole:
        check_salvage(path, tmp_path, recovered)


def test_a_chunk_lost_with_its_length_resyncs_at_the_next_chunk(recording, whole, chunks, tmp_path):
    """Length and data both damaged: the extent is unknown; the summary (or a scan) finds the next chunk."""
    k = len(chunks) // 2
    middle = chunks[k]
    flips = [(middle.chunk_start_offset + 1 + 6, 0x01), (middle.chunk_start_offset + CHUNK_HEAD + 40, 0x01)]
    with_summary = iter_log(damaged_copy(recording, tmp_path / "a.mcap", flips=flips))
    assert list(with_summary) == without(whole, middle)
    lost = middle.message_end_time - middle.message_start_time + 1
    assert with_summary.lost_ranges[0][:4] == (middle.chunk_start_offset, chunks[k + 1].chunk_start_offset, 1, lost)

    path = damaged_copy(recording, tmp_path / "b.mcap", flips=flips, cut=summary_start(recording) - 20)
    scanned = iter_log(path)
    recovered = list(scanned)
    assert recovered == without(whole, middle)
    assert scanned.lost_ranges[0][:3] == (middle.chunk_start_offset, chunks[k + 1].chunk_start_offset, 1)
    assert scanned.lost_ranges[0].messages is None  # no index says how many
    assert scanned.truncated
    check_salvage(path, tmp_path, recovered)


def test_a_cut_inside_a_chunk_keeps_everything_before(recording, whole, chunks, tmp_path):
    middle = chunks[len(chunks) // 2]
    path = damaged_copy(recording, tmp_path / "cut.mcap", cut=middle.chunk_start_offset + middle.chunk_length // 2)
    log = iter_log(path)
    recovered = list(log)
    assert recovered == [m for m in whole if m.log_time_ns < middle.message_start_time]
    assert log.truncated and log.damage.startswith("truncated: the file ends early, bytes")
    assert log.lost_ranges[0][:3] == (middle.chunk_start_offset, path.stat().st_size, 1)
    check_salvage(path, tmp_path, recovered)


def test_damage_in_the_summary_loses_no_message(recording, whole, tmp_path):
    start = summary_start(recording)
    size = recording.stat().st_size
    path = damaged_copy(recording, tmp_path / "summary.mcap", flips=[(start + (size - start) // 2, 0x08)])
    log = iter_log(path)
    assert list(log) == whole
    assert not log.complete and log.lost_ranges and all(r.messages == 0 for r in log.lost_ranges)


@pytest.mark.parametrize("seed", range(4))
def test_random_flipped_bytes_lose_at_most_the_chunk_they_hit(recording, whole, chunks, tmp_path, seed):
    rng = random.Random(seed)
    size = recording.stat().st_size
    largest = max(c.message_end_time - c.message_start_time + 1 for c in chunks)
    for trial in range(25):
        offset = rng.randrange(8, size - 8)
        path = damaged_copy(recording, tmp_path / "random.mcap", flips=[(offset, 1 << rng.randrange(8))])
        log = LogReader(path)
        recovered = list(log)
        hit = [c for c in chunks if c.chunk_start_offset <= offset < c.chunk_start_offset + c.chunk_length]
        expected_at_least = len(whole) - (largest if hit else 0)
        assert len(recovered) >= expected_at_least, (offset, log.damage)
        times = [m.log_time_ns for m in recovered]
        assert times == sorted(times)
        assert all(m == whole[m.log_time_ns - T0] for m in recovered)  # nothing made up or garbled
        assert log.complete == (recovered == whole and not log.lost_ranges)


def test_memory_stays_flat_on_a_damaged_log_without_summary(recording, chunks, tmp_path):
    middle = chunks[len(chunks) // 2]
    flips = [(middle.chunk_start_offset + 1 + 6, 0x01), (middle.chunk_start_offset + CHUNK_HEAD + 40, 0x01)]
    path = damaged_copy(recording, tmp_path / "mem.mcap", flips=flips, cut=summary_start(recording) - 20)
    tracemalloc.start()
    try:
        count = sum(1 for _ in iter_log(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count > 0
    assert peak < 3 * 1024 * 1024  # a scan block (1 MiB) and one chunk, not the file
