"""Reading recordings back: whole, cut or damaged; salvage; tlog export."""

from __future__ import annotations

import json
import os
import random
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from benchmarks.recorder import message_pool
from mission_io.errors import MissionIoError
from mission_io.logs import LogError, LogReader, iter_log, raw_frames, salvage, scan_log, write_tlog
from mission_io.recorder import Recorder

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

T0 = 1_700_000_000_000_000_000
MESSAGES = 3000


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A whole recording with many small chunks; log times increase by 1 ns per message."""
    path = tmp_path_factory.mktemp("logs") / "run.mcap"
    pool = message_pool(size=500, vehicles=3)
    with Recorder(path, chunk_size_bytes=16 * 1024) as recorder:
        recorder.add_metadata("config", {"uav_count": "3"})
        recorder.add_attachment("island.png", "image/png", b"\x89PNG fake", log_time_ns=T0)
        for i in range(MESSAGES):
            if i % 10 == 0:
                recorder.record_location(1 + i % 3, 47.0 + i * 1e-6, 8.0, 100.0, T0 + i)
            else:
                recorder.record_mavlink(
                    pool[i % len(pool)], direction="rx" if i % 2 else "tx", link="vehicle1", log_time_ns=T0 + i
                )
        recorder.record_mavlink(
            mavlink2.MAVLink_bad_data(b"\x00\x01", "Bad prefix"),
            direction="rx",
            link="vehicle1",
            log_time_ns=T0 + MESSAGES,
        )
    return path


def layout(path: Path):
    """Where the chunks and the summary section are, from the whole file's summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    footer = path.read_bytes()[-8 - 29 :]  # the footer record (opcode, length, 2 offsets, crc), then the magic
    (summary_start,) = struct.unpack_from("<Q", footer, 9)
    return summary.chunk_indexes, summary_start


def messages_in_chunks_before(path: Path, cut: int) -> int:
    """How many messages lie in the chunks that end before ``cut`` (log times are 0..n-1 past T0)."""
    chunks, _ = layout(path)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    return 0 if not complete else max(c.message_end_time for c in complete) - T0 + 1


def cut_copy(path: Path, tmp_path: Path, length: int) -> Path:
    out = tmp_path / f"cut{length}.mcap"
    out.write_bytes(path.read_bytes()[:length])
    return out


def test_whole_log_streams_every_message_in_file_order(recording):
    log = iter_log(recording)
    messages = list(log)
    assert log.complete and log.damage is None and log.finished
    assert log.message_count == len(messages) == MESSAGES + 1
    assert [m.log_time_ns for m in messages] == [T0 + i for i in range(MESSAGES + 1)]
    topic, schema_name, _, data = messages[10]
    assert (topic, schema_name) == ("/vehicle/2/location", "foxglove.LocationFix")
    assert data["latitude"] == pytest.approx(47.00001)
    assert messages[1].schema_name == f"mavlink.{messages[1].topic.rsplit('/', 1)[1]}"
    assert log.metadata == [("config", {"uav_count": "3"})]
    [attachment] = log.attachments
    assert (attachment.name, attachment.media_type, attachment.data, attachment.log_time_ns) == (
        "island.png",
        "image/png",
        b"\x89PNG fake",
        T0,
    )
    with open(recording, "rb") as f:
        statistics = make_reader(f).get_summary().statistics
    assert sum(log.counts.values()) == statistics.message_count


def cut_points(path: Path) -> dict[str, int]:
    chunks, summary_start = layout(path)
    middle = chunks[len(chunks) // 2]
    size = path.stat().st_size
    header_end = 8 + 9 + 4 + 0 + 4 + len("decsmu mission_io.recorder")
    return {
        "inside-a-chunk": middle.chunk_start_offset + middle.chunk_length // 2,
        "just-after-a-chunk": middle.chunk_start_offset + middle.chunk_length,
        "inside-the-summary": summary_start + (size - summary_start) // 2,
        "one-byte-short": size - 1,
        "only-the-header": header_end,
        "inside-the-header": 20,
    }


@pytest.mark.parametrize(
    "where",
    [
        "inside-a-chunk",
        "just-after-a-chunk",
        "inside-the-summary",
        "one-byte-short",
        "only-the-header",
        "inside-the-header",
    ],
)
def test_cut_log_reads_up_to_the_last_complete_chunk(recording, tmp_path, where):
    cut = cut_points(recording)[where]
    path = cut_copy(recording, tmp_path, cut)
    with pytest.raises(Exception):  # what docs/design/mission-protocol.md says: the seeking reader gives up
        with open(path, "rb") as f:
            make_reader(f).get_summary()
    whole = list(iter_log(recording))
    log = iter_log(path)
    recovered = list(log)
    assert not log.complete
    assert log.damage is not None and log.damage.startswith("truncated")
    assert len(recovered) == messages_in_chunks_before(recording, cut)
    assert recovered == whole[: len(recovered)]
    if where in ("inside-the-summary", "one-byte-short"):
        assert len(recovered) == MESSAGES + 1

    result = salvage(path, tmp_path / "salvaged.mcap")
    assert result.messages == len(recovered) and not result.complete and result.damage == log.damage
    with open(tmp_path / "salvaged.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(recovered)
        salvaged = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
        assert len(list(reader.iter_metadata())) == result.metadata
    assert salvaged == [(m.topic, m.log_time_ns, m.data) for m in recovered]
    again = scan_log(tmp_path / "salvaged.mcap")
    assert again.complete and again.counts == log.counts
    assert {name for name, _ in again.metadata} == ({"config"} if result.metadata else set())


def test_salvage_of_a_whole_file_copies_everything(recording, tmp_path):
    result = salvage(recording, tmp_path / "copy.mcap")
    assert result.complete and result.damage is None
    assert (result.messages, result.metadata, result.attachments) == (MESSAGES + 1, 1, 1)
    original, copy = scan_log(recording), scan_log(tmp_path / "copy.mcap")
    assert copy.counts == original.counts and copy.metadata == original.metadata
    assert copy.attachments == original.attachments


@pytest.mark.parametrize("seed", range(3))
def test_damaged_bytes_never_raise_foreign_errors(recording, tmp_path, seed):
    rng = random.Random(seed)
    data = bytearray(recording.read_bytes())
    for _ in range(20):
        damaged = bytearray(data)
        start = rng.randrange(30, len(data))
        for i in range(start, min(start + rng.randrange(1, 64), len(data))):
            damaged[i] = rng.randrange(256)
        path = tmp_path / "damaged.mcap"
        path.write_bytes(bytes(damaged[: rng.choice([len(damaged), rng.randrange(30, len(damaged))])]))
        log = LogReader(path)
        count = sum(1 for _ in log)
        assert count == log.message_count
        assert log.complete or log.damage
        result = salvage(path, tmp_path / "out.mcap")
        with open(tmp_path / "out.mcap", "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == result.messages


@pytest.mark.parametrize(
    ("content", "reason"), [(b"", "empty"), (b"PK\x03\x04 not a log at all", "not an MCAP"), (b"\x89MC", "not an MCAP")]
)
def test_not_a_log_is_a_log_error(tmp_path, content, reason):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for call in (iter_log, scan_log, lambda p: salvage(p, tmp_path / "out.mcap"), lambda p: list(raw_frames(p))):
        with pytest.raises(LogError, match=reason) as caught:
            call(path)
        assert str(path) in str(caught.value) and "\n" not in str(caught.value)
        assert isinstance(caught.value, MissionIoError) and isinstance(caught.value, ValueError)


def test_missing_file_is_a_log_error(tmp_path):
    with pytest.raises(LogError, match="cannot open log"):
        iter_log(tmp_path / "nope.mcap")


def test_reader_can_stop_early(recording):
    with iter_log(recording) as log:
        first = next(log)
        assert first.log_time_ns == T0
    assert not log.finished


def test_raw_frames_are_the_recorded_bytes(recording):
    frames = list(raw_frames(recording))
    assert len(frames) == MESSAGES - MESSAGES // 10  # locations are not frames, bad data is left out
    assert {f.direction for f in frames} == {"rx", "tx"} and {f.link for f in frames} == {"vehicle1"}
    parser = mavlink2.MAVLink(None)
    for frame in frames[:50]:
        assert bytes(parser.decode(bytearray(frame.raw)).get_msgbuf()) == frame.raw
    with_bad = list(raw_frames(recording, include_bad_data=True))
    assert with_bad[-1].raw == b"\x00\x01"


def read_tlog(path: Path):
    connection = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    messages = []
    while (msg := connection.recv_match()) is not None:
        messages.append(msg)
    connection.close()
    return messages


def test_tlog_export_reads_back_in_pymavlink(recording, tmp_path):
    tlog = tmp_path / "run.tlog"
    count = write_tlog(recording, tlog)
    frames = list(raw_frames(recording))
    assert count == len(frames)
    assert tlog.stat().st_size == sum(8 + len(f.raw) for f in frames)
    messages = read_tlog(tlog)
    assert len(messages) == count
    parser = mavlink2.MAVLink(None)
    for msg, frame in zip(messages, frames):
        expected = parser.decode(bytearray(frame.raw))
        assert msg.get_type() == expected.get_type()
        assert json.dumps(msg.to_dict()) == json.dumps(expected.to_dict())
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (expected.get_srcSystem(), expected.get_srcComponent())
        assert msg._timestamp == pytest.approx(frame.log_time_ns // 1000 / 1e6, abs=1e-6)

    received = tmp_path / "rx.tlog"
    assert write_tlog(recording, received, direction="rx") == sum(f.direction == "rx" for f in frames)
    assert len(read_tlog(received)) == sum(f.direction == "rx" for f in frames)


def test_tlog_export_of_a_cut_log_keeps_what_was_recovered(recording, tmp_path):
    cut = cut_copy(recording, tmp_path, cut_points(recording)["inside-a-chunk"])
    count = write_tlog(cut, tmp_path / "cut.tlog")
    assert 0 < count == len(list(raw_frames(cut)))
    assert len(read_tlog(tmp_path / "cut.tlog")) == count


def test_tlog_to_an_unwritable_place_is_a_log_error(recording, tmp_path):
    with pytest.raises(LogError, match="cannot write tlog"):
        write_tlog(recording, tmp_path / "missing-dir" / "x.tlog")
