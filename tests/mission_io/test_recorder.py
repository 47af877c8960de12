"""The MCAP recorder, checked by reading its files back with the mcap library."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from benchmarks.recorder import message_pool
from decsmu_base.signals import deferrable
from mission_io.errors import MissionIoError
from mission_io.logs import iter_log
from mission_io.recorder import Recorder, RecorderError

T0 = 1_700_000_000_000_000_000


def parsed(msg: mavlink2.MAVLink_message, sysid: int = 1, compid: int = 1) -> mavlink2.MAVLink_message:
    """``msg`` packed by a sender ``sysid``/``compid`` and parsed back, as a receiver gets it."""
    frame = msg.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    return mavlink2.MAVLink(None).decode(bytearray(frame))


def odd_messages() -> list[mavlink2.MAVLink_message]:
    """Messages whose fields need care in JSON: NaN, chars, byte arrays, unknown ids, bad data."""
    return [
        parsed(
            mavlink2.MAVLink_mission_item_int_message(
                1, 1, 0, 6, 16, 0, 1, 0.0, 5.0, 0.0, math.nan, 473977000, 85456000, 100.0, 0
            ),
            sysid=255,
            compid=190,
        ),
        parsed(mavlink2.MAVLink_statustext_message(6, b"hello \xff", 0, 0), sysid=2),
        parsed(mavlink2.MAVLink_file_transfer_protocol_message(0, 1, 1, bytes(range(251))), sysid=3),
        parsed(mavlink2.MAVLink_param_value_message(b"WPNAV_SPEED", 500.0, 9, 10, 1), sysid=1),
        mavlink2.MAVLink(None).decode(bytearray(b"\xfd\x01\x00\x00\x00\x05\x07\x99\x99\x00\x01\x00\x00")),
        mavlink2.MAVLink_bad_data(b"\x01\x02\x03", "Bad prefix"),
    ]


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [
            (schema, channel, message) for schema, channel, message in reader.iter_messages(log_time_order=False)
        ]
    return summary, messages


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[mavlink2.MAVLink_message]]:
    pool = message_pool(size=400, vehicles=3) + odd_messages()
    path = tmp_path / "run.mcap"
    with Recorder(path) as recorder:
        for i, msg in enumerate(pool):
            recorder.record_mavlink(msg, direction="rx" if i % 3 else "tx", link="vehicle1", log_time_ns=T0 + i)
    return path, pool


def test_mavlink_topics_channels_and_schemas(recording):
    path, pool = recording
    summary, messages = read_all(path)
    expected_topics = {f"/mavlink/{m.get_srcSystem()}/{m.get_srcComponent()}/{m.get_type()}" for m in pool[:-2]} | {
        "/mavlink/5/7/UNKNOWN_39321",
        "/mavlink/unknown/BAD_DATA",
    }
    topics = [channel.topic for channel in summary.channels.values()]
    assert sorted(topics) == sorted(expected_topics)  # one channel per topic
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        msgname = channel.topic.rsplit("/", 1)[1]
        assert schema.name == ("mavlink.UNKNOWN" if msgname.startswith("UNKNOWN_") else f"mavlink.{msgname}")
    schema_names = [schema.name for schema in summary.schemas.values()]
    assert len(schema_names) == len(set(schema_names))  # one schema per message type
    assert {"mavlink.GLOBAL_POSITION_INT", "mavlink.ATTITUDE", "mavlink.HEARTBEAT", "mavlink.MISSION_ITEM_INT"} <= set(
        schema_names
    )
    assert [message.log_time for _, _, message in messages] == [T0 + i for i in range(len(pool))]


def test_counts_per_topic_match_the_file(recording, tmp_path):
    path, pool = recording
    summary, messages = read_all(path)
    by_topic = Counter(channel.topic for _, channel, _ in messages)
    stats = summary.statistics
    assert stats.message_count == len(pool) == sum(by_topic.values())
    assert {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()} == by_topic

    with Recorder(tmp_path / "again.mcap") as recorder:
        for i, msg in enumerate(pool):
            recorder.record_mavlink(msg, direction="rx" if i % 3 else "tx", link="vehicle1", log_time_ns=T0 + i)
        assert recorder.counts == dict(by_topic)
        assert recorder.message_count == len(pool)
        assert recorder.message_bytes == sum(len(message.data) for _, _, message in messages)


def test_decoded_json_validates_and_keeps_the_raw_frame(recording):
    path, pool = recording
    _, messages = read_all(path)
    for (schema, channel, message), msg in zip(messages, pool):
        body = json.loads(message.data)
        jsonschema.Draft202012Validator(json.loads(schema.data)).validate(body)
        assert base64.b64decode(body["_raw_base64"]) == bytes(msg.get_msgbuf())
        assert body["_link"] == "vehicle1"
        assert body["_direction"] in ("rx", "tx")
        if channel.topic.startswith("/mavlink/unknown") or "UNKNOWN_" in channel.topic:
            continue
        fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        for name, value in fields.items():
            if isinstance(value, float) and math.isnan(value):
                assert body[name] is None
            else:
                assert body[name] == value, name


def test_message_schema_describes_types_units_and_arrays(recording):
    path, _ = recording
    summary, _ = read_all(path)
    schemas = {schema.name: json.loads(schema.data) for schema in summary.schemas.values()}
    position = schemas["mavlink.GLOBAL_POSITION_INT"]["properties"]
    assert position["lat"]["type"] == "integer"
    assert position["lat"]["minimum"] == -(2**31)
    assert "degE7" in position["lat"]["description"]
    ftp = schemas["mavlink.FILE_TRANSFER_PROTOCOL"]["properties"]["payload"]
    assert ftp["type"] == "array" and ftp["maxItems"] == 251
    assert schemas["mavlink.STATUSTEXT"]["properties"]["text"]["type"] == "string"
    param_value = schemas["mavlink.PARAM_VALUE"]["properties"]
    assert param_value["param_id"]["description"] == "char[16]"
    assert param_value["param_count"]["type"] == "integer"
    assert "MAV_FRAME" in schemas["mavlink.MISSION_ITEM_INT"]["properties"]["frame"]["description"]


def test_sent_frames_are_recorded_under_their_source_ids(tmp_path):
    planner = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = mavlink2.MAVLink_mission_count_message(7, 1, 12, 0)
    msg.pack(planner)
    with Recorder(tmp_path / "tx.mcap") as recorder:
        recorder.record_mavlink(msg, direction="tx", link="vehicle7", log_time_ns=T0)
    _, messages = read_all(tmp_path / "tx.mcap")
    [(_, channel, message)] = messages
    assert channel.topic == "/mavlink/255/190/MISSION_COUNT"
    assert json.loads(message.data)["target_system"] == 7


def vendored(name: str) -> dict:
    return json.loads(resources.files("mission_io").joinpath("schemas", name).read_text())


def test_location_fix_and_geojson_follow_the_foxglove_schemas(tmp_path):
    path = tmp_path / "map.mcap"
    area = {"type": "Polygon", "coordinates": [[[8.54, 47.39], [8.55, 47.39], [8.55, 47.40], [8.54, 47.39]]]}
    with Recorder(path) as recorder:
        recorder.record_location(1, 47.3977, 8.5456, 120.0, log_time_ns=T0 + 1_500_000_000)
        recorder.record_location(2, 47.3978, 8.5457, 121.0, log_time_ns=T0, color=(1.0, 0.0, 0.0, 1.0))
        recorder.record_geojson("/map/area", area, log_time_ns=T0)
        recorder.record_geojson("/plan/paths", json.dumps({"type": "FeatureCollection", "features": []}), T0)
    summary, messages = read_all(path)
    assert {c.topic for c in summary.channels.values()} == {
        "/vehicle/1/location",
        "/vehicle/2/location",
        "/map/area",
        "/plan/paths",
    }
    location_schema, geojson_schema = vendored("LocationFix.json"), vendored("GeoJSON.json")
    for schema, channel, message in messages:
        body = json.loads(message.data)
        if channel.topic.startswith("/vehicle/"):
            assert schema.name == "foxglove.LocationFix"
            assert json.loads(schema.data) == location_schema
            jsonschema.validate(body, location_schema)
            assert body["timestamp"] == {"sec": message.log_time // 10**9, "nsec": message.log_time % 10**9}
        else:
            assert schema.name == "foxglove.GeoJSON"
            assert json.loads(schema.data) == geojson_schema
            jsonschema.validate(body, geojson_schema)
            assert isinstance(json.loads(body["geojson"]), dict)
    first = json.loads(messages[0][2].data)
    assert (first["latitude"], first["longitude"], first["altitude"]) == (47.3977, 8.5456, 120.0)
    assert first["timestamp"] == {"sec": (T0 + 1_500_000_000) // 10**9, "nsec": 500_000_000}
    assert json.loads(messages[1][2].data)["color"] == {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}


def test_events_metadata_and_attachments(tmp_path):
    path = tmp_path / "events.mcap"
    with Recorder(path) as recorder:
        recorder.record_event(
            "/planner/stage",
            {"stage": 1, "coverage": np.float64(0.25), "paths": np.array([[1, 2], [3, 4]]), "gap": math.nan},
            T0,
            schema_name="decsmu.StagePlan",
        )
        recorder.record_event("/planner/stage", {"stage": 2}, T0 + 1)
        recorder.record_event("/planner/log", {"text": "started"}, T0 + 2)
        with pytest.raises(RecorderError, match="another schema"):
            recorder.record_event("/planner/stage", {"stage": 3}, T0 + 3, schema_name="decsmu.Other")
        recorder.add_metadata("config", {"uav_count": "3", "stage_duration_s": "10.0"})
        recorder.add_attachment("island.png", "image/png", b"\x89PNG fake")
        with pytest.raises(RecorderError):
            recorder.add_metadata("bad", {"n": 3})  # type: ignore[dict-item]
    summary, messages = read_all(path)
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == {"/planner/stage": "decsmu.StagePlan", "/planner/log": "decsmu.Event"}
    bodies = [json.loads(m.data) for _, _, m in messages]
    assert bodies[0] == {"stage": 1, "coverage": 0.25, "paths": [[1, 2], [3, 4]], "gap": None}
    for schema, _, message in messages:
        jsonschema.validate(json.loads(message.data), json.loads(schema.data))
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("config", {"uav_count": "3", "stage_duration_s": "10.0"})
        ]
        [attachment] = list(reader.iter_attachments())
        assert (attachment.name, attachment.media_type, attachment.data) == ("island.png", "image/png", b"\x89PNG fake")


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_compression_reads_back(tmp_path, compression):
    path = tmp_path / f"{compression}.mcap"
    pool = message_pool(size=300)
    with Recorder(path, compression=compression, chunk_size_bytes=4096) as recorder:
        for i, msg in enumerate(pool):
            recorder.record_mavlink(msg, direction="rx", link="v", log_time_ns=T0 + i)
    summary, messages = read_all(path)
    assert len(messages) == 300
    assert summary.statistics.chunk_count > 1
    assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}


def test_threads_record_concurrently(tmp_path):
    path = tmp_path / "threads.mcap"
    pool = message_pool(size=200)
    per_thread = 1500

    def work(recorder: Recorder, index: int) -> None:
        for i in range(per_thread):
            recorder.record_mavlink(pool[i % len(pool)], direction="rx", link=f"link{index}", log_time_ns=T0 + i)
            if i % 100 == 0:
                recorder.record_location(index + 1, 47.0, 8.0, 100.0, T0 + i)
                recorder.flush()

    with Recorder(path, chunk_size_bytes=8192, flush_interval_s=0.01) as recorder:
        threads = [threading.Thread(target=work, args=(recorder, k)) for k in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        counts = recorder.counts
    summary, messages = read_all(path)
    assert len(messages) == 4 * (per_thread + per_thread // 100) == sum(counts.values())
    assert Counter(channel.topic for _, channel, _ in messages) == counts
    links = Counter(json.loads(m.data).get("_link") for _, c, m in messages if c.topic.startswith("/mavlink/"))
    assert links == {f"link{k}": per_thread for k in range(4)}


def linear_scan_count(path: Path) -> int:
    """Messages a linear scan finds in a file still being written (no summary yet)."""
    count = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                count += type(record).__name__ == "Message"
        except Exception:  # the open end of the file
            pass
    return count


def test_idle_recorder_flushes_on_its_timer(tmp_path):
    path = tmp_path / "idle.mcap"
    with Recorder(path, chunk_size_bytes=1 << 20, flush_interval_s=0.1) as recorder:
        for i in range(5):
            recorder.record_event("/e", {"i": i}, T0 + i)
        deadline = time.monotonic() + 3.0
        while linear_scan_count(path) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert linear_scan_count(path) == 5
        recorder.record_event("/e", {"i": 5}, T0 + 5)
        recorder.flush()
        assert linear_scan_count(path) == 6


def test_write_after_an_interval_flushes_without_the_timer(tmp_path):
    path = tmp_path / "write.mcap"
    with Recorder(path, chunk_size_bytes=1 << 20, flush_interval_s=0.2) as recorder:
        recorder._stop_timer.set()  # leave only the check made on every write
        recorder._timer.join()
        recorder.record_event("/e", {"i": 0}, T0)
        time.sleep(0.3)
        recorder.record_event("/e", {"i": 1}, T0 + 1)
        assert linear_scan_count(path) == 2


def test_misuse_raises_recorder_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecorderError, match="cannot create recording") as caught:
        Recorder(blocker / "run.mcap")
    assert isinstance(caught.value, MissionIoError) and isinstance(caught.value, ValueError)
    with pytest.raises(RecorderError, match="compression"):
        Recorder(tmp_path / "x.mcap", compression="gzip")
    recorder = Recorder(tmp_path / "closed.mcap")
    with pytest.raises(RecorderError, match="direction"):
        recorder.record_mavlink(message_pool(size=1)[0], direction="in", link="v", log_time_ns=T0)
    recorder.close()
    recorder.close()
    with pytest.raises(RecorderError, match="closed"):
        recorder.record_event("/e", {}, T0)
    with open(tmp_path / "closed.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 0


# --- write failures: /dev/full stands in for a full disk ------------------------------------

DISK_FULL = "No space left on device"


def fill_disk_under(recorder: Recorder) -> None:
    """From now on every write of `recorder` reaches /dev/full, as if its disk had filled up."""
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, recorder._stream.fileno())
    finally:
        os.close(full)


def only_line(error: BaseException) -> str:
    text = str(error)
    assert "\n" not in text
    return text


def test_recorder_on_a_full_disk_fails_at_open_with_a_recorder_error():
    with pytest.raises(RecorderError) as caught:
        Recorder("/dev/full", flush_interval_s=None)
    assert only_line(caught.value) == f"cannot write recording /dev/full: {DISK_FULL}"
    assert isinstance(caught.value, MissionIoError)


def test_disk_full_while_recording_raises_one_recorder_error_then_close_is_quiet(tmp_path):
    path = tmp_path / "full.mcap"
    recorder = Recorder(path, chunk_size_bytes=1024, flush_interval_s=None)
    recorder.record_event("/e", {"i": -1}, T0)
    recorder.flush()
    fill_disk_under(recorder)
    with pytest.raises(RecorderError) as caught:
        for i in range(1000):  # chunks close every ~1 KiB and soon overflow the stream buffer
            recorder.record_event("/e", {"i": i, "pad": "x" * 100}, T0 + i)
    assert only_line(caught.value) == f"cannot write recording {path}: {DISK_FULL}"
    assert isinstance(caught.value.__cause__, OSError)
    for call in (
        lambda: recorder.record_event("/e", {}, T0),
        lambda: recorder.record_location(1, 21.5, -158.0, 120.0, T0),
        lambda: recorder.record_mavlink(message_pool(size=1)[0], direction="rx", link="v", log_time_ns=T0),
        lambda: recorder.add_metadata("config", {"a": "b"}),
        recorder.flush,
    ):
        with pytest.raises(RecorderError, match=DISK_FULL):
            call()
    recorder.close()
    recorder.close()
    assert recorder.closed
    assert linear_scan_count(path) == 1  # what reached the disk before it filled


def test_disk_full_at_flush_and_at_close_raise_recorder_error(tmp_path):
    flushed = Recorder(tmp_path / "flush.mcap", flush_interval_s=None)
    flushed.record_event("/e", {"i": 0}, T0)
    fill_disk_under(flushed)
    with pytest.raises(RecorderError, match=f"flush.mcap: {DISK_FULL}"):
        flushed.flush()
    flushed.close()

    closed = Recorder(tmp_path / "close.mcap", flush_interval_s=None)
    closed.record_event("/e", {"i": 0}, T0)
    fill_disk_under(closed)
    with pytest.raises(RecorderError, match=f"close.mcap: {DISK_FULL}"):
        closed.close()
    closed.close()
    with pytest.raises(RecorderError, match="closed"):
        closed.record_event("/e", {}, T0)


@pytest.mark.parametrize("next_call", ["record", "flush", "close"])
def test_disk_full_in_the_background_flush_is_raised_by_the_next_call(tmp_path, monkeypatch, next_call):
    thread_errors = []
    monkeypatch.setattr(threading, "excepthook", thread_errors.append)
    path = tmp_path / "timer.mcap"
    recorder = Recorder(path, flush_interval_s=0.05)
    recorder.record_event("/e", {"i": 0}, T0)
    fill_disk_under(recorder)
    recorder._timer.join(timeout=5.0)
    assert not recorder._timer.is_alive() and thread_errors == []
    call = {
        "record": lambda: recorder.record_event("/e", {"i": 1}, T0 + 1),
        "flush": recorder.flush,
        "close": recorder.close,
    }[next_call]
    with pytest.raises(RecorderError) as caught:
        call()
    assert only_line(caught.value) == f"cannot write recording {path}: {DISK_FULL}"
    recorder.close()
    assert recorder.closed


KILLED_WRITER = """
import sys, time
from mission_io.recorder import Recorder
path, rate = sys.argv[1], float(sys.argv[2])
with Recorder(path, chunk_size_bytes=64 * 1024, flush_interval_s=1.0) as recorder:
    print("ready", flush=True)
    i = 0
    while True:
        recorder.record_event("/seq", {"i": i, "pad": "x" * 40}, time.time_ns())
        i += 1
        if rate:
            time.sleep(1.0 / rate)
"""


@pytest.mark.parametrize("rate", [0.0, 500.0], ids=["flat-out", "slow"])
def test_sigkill_loses_at_most_the_last_second(tmp_path, rate):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path), str(rate)], stdout=subprocess.PIPE)
    try:
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(2.5)
        killed_at = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
    log = iter_log(path)
    seqs, times = [], []
    for topic, _, log_time_ns, data in log:
        assert topic == "/seq"
        seqs.append(data["i"])
        times.append(log_time_ns)
    assert not log.complete and log.damage
    assert seqs == list(range(len(seqs)))  # a gap-free prefix of what was written
    # at most ~1 s (the flush interval) plus one 64 KiB chunk lost; 0.5 s of slack for a busy machine
    assert times[-1] >= killed_at - 1_500_000_000


def test_long_recordings_keep_chunk_indexes_packed_and_the_summary_whole(tmp_path):
    # Memory over a long run: the Writer's per-chunk index objects are kept as encoded bytes.
    path = tmp_path / "many.mcap"
    with Recorder(path, chunk_size_bytes=2048, flush_interval_s=None) as rec:
        for i in range(3000):
            rec.record_event("/planner/stage", {"stage": i, "coverage": i / 3000}, 1_000 + i)
        indexes = rec._chunk_indexes
        assert len(indexes) > 50 and all(type(x).__name__ == "_PackedRecord" for x in indexes[:-1])
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) >= 50
        assert sum(1 for _ in reader.iter_messages()) == 3000
    assert [m.data["stage"] for m in iter_log(path)] == list(range(3000))


def test_a_signing_key_never_reaches_the_log(tmp_path):
    from mcap.reader import make_reader

    from mission_io.link import mavlink2

    key = bytes(range(100, 132))
    msg = mavlink2.MAVLink_setup_signing_message(1, 1, list(key), 123456)
    raw = bytes(msg.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)))
    assert key in raw
    path = tmp_path / "k.mcap"
    with Recorder(path) as recorder:
        recorder.record_mavlink(msg, direction="tx", link="vehicle1", raw=raw)
    content = path.read_bytes()
    assert key not in content and base64.b64encode(key)[:20] not in content
    with open(path, "rb") as f:
        (record,) = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    assert record["secret_key"] == [0] * 32 and record["initial_timestamp"] == 123456
    assert key not in base64.b64decode(record["_raw_base64"])


@pytest.mark.parametrize("wrapped", [True, False], ids=["deferrable", "plain-handler"])
def test_a_stop_signal_mid_record_waits_for_the_record_to_be_whole(tmp_path, monkeypatch, wrapped):
    # serve's stop raises from a signal handler, which Python runs between any two bytecodes: here
    # just after an MCAP record's placeholder length was written. Its handler is `deferrable`, so
    # the record is finished first; a plain handler (the control) cuts it and damages the chunk.
    def stop(signum, frame):
        raise KeyboardInterrupt

    original = RecordBuilder.start_record
    fired = []

    def start_record(builder, opcode):
        original(builder, opcode)
        if opcode == Opcode.MESSAGE and not fired:
            fired.append(opcode)
            signal.raise_signal(signal.SIGINT)

    path = tmp_path / "cut.mcap"
    old = signal.signal(signal.SIGINT, deferrable(stop) if wrapped else stop)
    rec = Recorder(path, flush_interval_s=None)
    try:
        monkeypatch.setattr(RecordBuilder, "start_record", start_record)
        with pytest.raises(KeyboardInterrupt):
            for i in range(10):
                rec.record_event("/seq", {"i": i}, T0 + i)
    finally:
        signal.signal(signal.SIGINT, old)
        monkeypatch.undo()
        rec.close()
    assert fired
    log = iter_log(path)
    seqs = [data["i"] for _, _, _, data in log]
    if wrapped:
        assert log.complete, log.damage
        assert seqs == [0]  # the record being written when the signal came, and nothing after
    else:
        assert not log.complete and "1 chunk skipped" in log.damage
