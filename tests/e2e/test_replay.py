"""`planner replay` on a real log recorded by a short `planner serve` run (one run per module)."""

import csv
import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from matplotlib.legend import Legend
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from PIL import Image

from mission_io.logs import iter_log
from planner.cli import main
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.replay.analysis import Cut, replay
from planner.replay.plot import DPI, plot_compare, plot_replay
from planner.serve.daemon import serve

MAPS = Path(__file__).resolve().parents[2] / "maps"
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
# An MCAP file ends with a Footer record (opcode, length, summary_start, summary_offset_start, crc) and the magic.
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
MAGIC_BYTES = 8


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    log_path = tmp_path_factory.mktemp("replay") / "run.mcap"
    result = serve(load_map(MAPS / "circle.yaml"), PlannerConfig(stages=4, n_uavs=3), log_path=log_path)
    assert not result.interrupted
    return log_path, result


@pytest.fixture(scope="module")
def summary(served):
    return replay(served[0], keep_tracks=True)


def run_cli(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def cut_copy(log_path, tmp_path, size, name):
    cut = tmp_path / name
    cut.write_bytes(log_path.read_bytes()[:size])
    return cut


def test_coverage_rebuilt_from_positions_equals_the_planners(served, summary):
    _, result = served
    assert summary.complete and summary.damage is None
    assert summary.stage_numbers == [1, 2, 3, 4]
    assert summary.coverage_per_stage == result.coverage_per_stage  # exactly, per stage
    assert summary.planner_coverage_per_stage == result.coverage_per_stage
    assert summary.coverage == result.coverage
    assert summary.coverage_agrees
    assert summary.turns_per_uav == result.turns_per_uav
    assert summary.uploads == result.uploads and summary.upload_retries == result.upload_retries
    assert summary.gaps_s == result.gaps_s
    assert sorted(summary.vehicles) == [1, 2, 3]
    for vehicle in summary.vehicles.values():
        assert vehicle.positions > 0 and vehicle.rate_hz > 0 and vehicle.first_position and vehicle.last_position
    assert {(st.sysid, st.compid) for st in summary.streams.values()} >= {(1, 1), (2, 1), (3, 1)}
    assert all(st.lost == 0 for st in summary.streams.values())  # loopback loses nothing


def test_summary_text_reads_at_a_glance(served, capsys):
    code, out, _ = run_cli(["replay", served[0]], capsys)
    assert code == 0
    for heading in (
        "duration",
        "vehicles",
        "stages         4 of 4",
        "agree exactly",
        "turns per UAV",
        "missions",
        "gaps",
        "lost packets",
    ):
        assert heading in out
    assert "DAMAGED" not in out


def test_cut_at_a_stage_and_a_time_window(served, summary):
    at2 = replay(served[0], Cut(at_stage=2))
    assert at2.stage_numbers == [1, 2] and at2.coverage == summary.coverage_per_stage[1]
    assert at2.complete is None  # the cut ended the pass; that is not damage
    length_s = (summary.window_end_ns - summary.start_ns) / 1e9
    window = replay(served[0], Cut(from_s=length_s / 2))
    assert 0 < window.duration_s < length_s
    assert window.coverage == summary.coverage  # the searched map is state, kept from before the window
    assert sum(v.messages for v in window.vehicles.values()) < sum(v.messages for v in summary.vehicles.values())


def test_plot_and_json(served, tmp_path, capsys):
    png, data = tmp_path / "fig.png", tmp_path / "fig.json"
    code, _, _ = run_cli(["replay", served[0], "--plot", png, "--json", data], capsys)
    assert code == 0
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size[0] > 500
    figures = json.loads(data.read_text())
    assert figures["coverage_per_stage"] == served[1].coverage_per_stage
    assert figures["turns_per_uav"] == served[1].turns_per_uav
    assert all(len(v["track_lat_lon_deg"]) == v["positions"] for v in figures["vehicles"])


def _ticks(ax):
    low, high = ax.get_xlim()
    return [t for t in ax.get_xticks() if low <= t <= high]


def test_replay_figure_keys_the_map_and_marks_the_stages(summary, tmp_path):
    png = tmp_path / "replay.png"
    fig = plot_replay(summary, png)
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size == tuple(round(v) for v in fig.get_size_inches() * DPI)
    map_ax, coverage_ax, turns_ax = fig.axes
    legends = [[t.get_text() for t in legend.get_texts()] for legend in map_ax.findobj(Legend)]
    assert ["searched", "unsearched", "outside the mission", "start", "end"] in legends
    assert ["UAV1", "UAV2", "UAV3"] in legends
    assert all(float(t).is_integer() for t in _ticks(coverage_ax)) and _ticks(coverage_ax)
    assert {"95 %", "99 %"} <= {t.get_text() for t in coverage_ax.get_legend().get_texts()}
    curve = coverage_ax.lines[0]
    assert list(curve.get_xdata()) == summary.stage_numbers
    assert list(curve.get_ydata()) == [100 * c for c in summary.coverage_per_stage]
    assert [p.get_height() for p in turns_ax.patches] == summary.turns_per_uav


def test_compare_figure_has_both_logs_the_reference_lines_and_integer_ticks(summary, tmp_path):
    png = tmp_path / "compare.png"
    fig = plot_compare(summary, summary, png)
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size == tuple(round(v) for v in fig.get_size_inches() * DPI)
    coverage_ax, turns_ax = fig.axes
    labels = [t.get_text() for t in coverage_ax.get_legend().get_texts()]
    assert labels == ["A: run.mcap", "B: run.mcap", "95 %", "99 %"]
    assert all(float(t).is_integer() for t in _ticks(coverage_ax) + _ticks(turns_ax))
    assert [t.get_text() for t in turns_ax.get_legend().get_texts()] == ["A", "B"]


def test_csv_one_table_per_message_type(served, tmp_path, capsys):
    code, _, _ = run_cli(["replay", served[0], "--csv", tmp_path / "csv"], capsys)
    assert code == 0
    tables = {p.stem: p for p in (tmp_path / "csv").glob("*.csv")}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "MISSION_ITEM_INT", "MISSION_COUNT"} <= set(tables)
    with open(tables["GLOBAL_POSITION_INT"], newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:4] == ["timestamp", "sysid", "compid", "direction"] and "lat" in rows[0]
    assert len(rows) - 1 == sum(v.positions for v in replay(served[0]).vehicles.values())
    assert all(len(row) == len(rows[0]) for row in rows)


def test_geojson_tracks_and_planned_paths(served, summary, tmp_path, capsys):
    out = tmp_path / "run.geojson"
    code, _, _ = run_cli(["replay", served[0], "--geojson", out], capsys)
    assert code == 0
    collection = json.loads(out.read_text())
    assert collection["type"] == "FeatureCollection"
    lines = [f for f in collection["features"] if f["geometry"]["type"] == "LineString"]
    kinds = {f["properties"]["kind"] for f in lines}
    assert kinds == {"flown", "planned"}
    first = summary.vehicles[1].first_position
    flown = next(f for f in lines if f["properties"] == {"kind": "flown", "sysid": 1})
    assert flown["geometry"]["coordinates"][0] == [first[1], first[0]]  # [lon, lat]
    for feature in lines:
        assert all(-180 <= lon <= 180 and -90 <= lat <= 90 for lon, lat in feature["geometry"]["coordinates"])


def test_tlog_reads_in_mavlogdump(served, tmp_path, capsys):
    tlog = tmp_path / "run.tlog"
    code, out, _ = run_cli(["replay", served[0], "--tlog", tlog], capsys)
    assert code == 0
    frames = int(out.split("tlog")[-1].split(":")[1].split()[0])
    dump = subprocess.run(
        [sys.executable, str(MAVLOGDUMP), str(tlog)], capture_output=True, text=True, timeout=60, check=True
    )
    lines = dump.stdout.splitlines()
    assert len(lines) == frames
    assert any("GLOBAL_POSITION_INT" in line for line in lines) and any("MISSION_ITEM_INT" in line for line in lines)


def test_two_logs_side_by_side(served, tmp_path, capsys):
    cut = cut_copy(served[0], tmp_path, served[0].stat().st_size // 2, "half.mcap")
    png = tmp_path / "compare.png"
    code, out, _ = run_cli(["replay", served[0], cut, "--plot", png], capsys)
    assert code == 0
    assert "B - A" in out and "final" in out and "turns per UAV" in out
    with Image.open(png) as image:
        assert image.format == "PNG"


def _summary_start(log_path):
    tail = log_path.read_bytes()[-(FOOTER_BYTES + MAGIC_BYTES) :]
    return struct.unpack_from("<Q", tail, 1 + 8)[0]


@pytest.mark.parametrize("where", ["inside a chunk", "inside the summary", "one byte short"])
def test_a_cut_log_still_replays_and_recovers(served, summary, tmp_path, capsys, where):
    log_path = served[0]
    size = {
        "inside a chunk": log_path.stat().st_size // 2,
        "inside the summary": _summary_start(log_path) + 10,
        "one byte short": log_path.stat().st_size - 1,
    }[where]
    cut = cut_copy(log_path, tmp_path, size, "cut.mcap")
    damaged = replay(cut)
    assert damaged.complete is False and damaged.damage
    assert 0 < damaged.messages_read <= summary.messages_read
    if where != "inside a chunk":  # every chunk is whole: nothing is lost
        assert damaged.messages_read == summary.messages_read and damaged.coverage == summary.coverage
    code, out, _ = run_cli(["replay", cut], capsys)
    assert code == 0 and "DAMAGED" in out and f"recovered {damaged.messages_read} messages" in out

    recovered = tmp_path / "recovered.mcap"
    code, out, _ = run_cli(["replay", "--recover", cut, recovered], capsys)
    assert code == 0 and "was damaged" in out
    with open(recovered, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == damaged.messages_read
    assert replay(recovered).complete


@pytest.mark.parametrize("content", [b"", b"this is not an MCAP file\n"], ids=["empty", "not mcap"])
def test_bad_files_one_line_exit_2(tmp_path, capsys, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    code, out, err = run_cli(["replay", bad], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and err.startswith("planner: error:")


def test_missing_file_one_line_exit_2(tmp_path, capsys):
    code, _, err = run_cli(["replay", tmp_path / "missing.mcap"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_log_without_vehicles_one_line_exit_2(tmp_path, capsys):
    from mission_io.recorder import Recorder

    empty = tmp_path / "no-vehicles.mcap"
    with Recorder(empty) as recorder:
        recorder.record_event("/planner/stage", {"stage": 1, "coverage": 0.0}, 1)
    code, _, err = run_cli(["replay", empty], capsys)
    assert code == 2 and "no vehicles" in err and len(err.strip().splitlines()) == 1


def test_bad_arguments_one_line_exit_2(served, tmp_path, capsys):
    for argv in (
        ["replay", served[0], "--at", "9"],
        ["replay", served[0], "--at", "0"],
        ["replay", served[0], "--from-s", "5", "--to-s", "1"],
        ["replay", served[0], served[0], "--csv", tmp_path / "csv"],
        ["replay", "--recover", served[0]],
    ):
        code, _, err = run_cli(argv, capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, argv


def test_recover_of_a_whole_log_copies_every_message(served, tmp_path, capsys):
    out = tmp_path / "copy.mcap"
    code, stdout, _ = run_cli(["replay", "--recover", served[0], out], capsys)
    assert code == 0 and "was complete" in stdout
    assert iter_log(out).scan().message_count == iter_log(served[0]).scan().message_count


# --- damaged logs: a real log re-chunked small, so one chunk is a small part of it -----------------


def rechunk(src: Path, dst: Path, chunk_size: int = 4096, edit=None) -> Path:
    """``src``'s records rewritten with small chunks (metadata and attachments first, as the daemon
    writes them); ``edit(topic, data) -> data`` may change a message."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        header = reader.get_header()
        writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=header.library)
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, metadata.metadata)
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_ids, channel_ids = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[schema.id], dict(channel.metadata)
                )
            data = message.data if edit is None else edit(channel.topic, message.data)
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time, message.sequence)
        writer.finish()
    return dst


@pytest.fixture(scope="module")
def small_chunks(served, tmp_path_factory):
    path = rechunk(served[0], tmp_path_factory.mktemp("rechunked") / "small.mcap")
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 40
    return path, chunks, replay(path)


def flipped(path: Path, tmp_path: Path, offset: int, mask: int = 0x10, cut: int | None = None) -> Path:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    out = tmp_path / "damaged.mcap"
    out.write_bytes(bytes(data[:cut]))
    return out


CHUNK_FIELDS = 9 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8  # a zstd Chunk record's header, up to its data


def test_a_flipped_byte_loses_one_chunk_and_replay_goes_on(small_chunks, tmp_path, capsys):
    path, chunks, whole = small_chunks
    middle = chunks[len(chunks) // 2]
    damaged = flipped(path, tmp_path, middle.chunk_start_offset + CHUNK_FIELDS + middle.compressed_size // 2)
    s = replay(damaged)
    start, end = middle.chunk_start_offset, middle.chunk_start_offset + middle.chunk_length
    [lost] = s.lost_ranges
    assert (lost.start, lost.end, lost.chunks) == (start, end, 1)
    assert s.messages_read == whole.messages_read - lost.messages
    assert s.messages_read / whole.messages_read >= 0.95
    assert s.complete is False and s.stage_numbers == whole.stage_numbers
    assert sorted(s.vehicles) == sorted(whole.vehicles)
    assert all(st.lost == 0 for st in s.streams.values())  # frames lost with the chunk are not radio loss

    code, out, _ = run_cli(["replay", damaged, "--json", tmp_path / "s.json"], capsys)
    assert code == 0
    [line] = [line for line in out.splitlines() if line.startswith("DAMAGED")]
    assert f"damaged: bytes {start}-{end} unreadable (1 chunk skipped, {lost.messages} messages lost" in line
    assert f"recovered {s.messages_read} messages" in out
    figures = json.loads((tmp_path / "s.json").read_text())
    assert figures["lost_ranges"] == [
        {
            "start": start,
            "end": end,
            "chunks": 1,
            "chunks_exact": True,
            "messages": lost.messages,
            "reason": lost.reason,
        }
    ]
    assert figures["damage"] == s.damage

    recovered = tmp_path / "recovered.mcap"
    code, out, _ = run_cli(["replay", "--recover", damaged, recovered], capsys)
    assert code == 0 and f"was damaged (damaged: bytes {start}-{end}" in out
    with open(recovered, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == s.messages_read
        assert sum(1 for _ in reader.iter_messages()) == s.messages_read
    again = replay(recovered)
    assert again.complete and again.messages_read == s.messages_read and again.stage_numbers == s.stage_numbers


@pytest.mark.parametrize("byte", [1, 6], ids=["low-byte", "high-byte"])
def test_a_damaged_chunk_length_loses_nothing(small_chunks, tmp_path, byte):
    path, chunks, whole = small_chunks
    middle = chunks[len(chunks) // 3]
    s = replay(flipped(path, tmp_path, middle.chunk_start_offset + byte, mask=0x02))
    assert s.messages_read == whole.messages_read and s.coverage == whole.coverage
    assert s.complete is False and "damaged header" in s.damage
    assert [r.messages for r in s.lost_ranges] == [0]


def test_a_flipped_byte_in_a_cut_log_without_summary(small_chunks, tmp_path, capsys):
    path, chunks, whole = small_chunks
    k = len(chunks) // 2
    middle, cut_in = chunks[k], chunks[-3]
    damaged = flipped(
        path,
        tmp_path,
        middle.chunk_start_offset + CHUNK_FIELDS + 3,
        cut=cut_in.chunk_start_offset + cut_in.chunk_length // 2,
    )
    s = replay(damaged)
    assert len(s.lost_ranges) == 2 and s.lost_ranges[0].chunks == 1 and s.lost_ranges[1].chunks == 1
    assert s.damage.startswith("damaged: bytes") and "the file ends early" in s.damage
    assert s.messages_read / whole.messages_read >= 0.9
    code, out, _ = run_cli(["replay", "--recover", damaged, tmp_path / "r.mcap"], capsys)
    assert code == 0
    with open(tmp_path / "r.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == s.messages_read


# --- how far the vehicles went off the map ---------------------------------------------------------


def test_max_outside_map_is_reported_per_vehicle_and_overall(served, summary, tmp_path, capsys):
    assert summary.max_outside_map_m is not None and summary.max_outside_map_m >= 0.0
    assert summary.max_outside_map_m == max(v.max_outside_map_m for v in summary.vehicles.values())
    code, out, _ = run_cli(["replay", served[0], "--json", tmp_path / "s.json"], capsys)
    assert code == 0 and "outside map    max" in out
    figures = json.loads((tmp_path / "s.json").read_text())
    assert figures["max_outside_map_m"] == summary.max_outside_map_m
    assert [v["max_outside_map_m"] for v in figures["vehicles"]] == [
        v.max_outside_map_m for _, v in sorted(summary.vehicles.items())
    ]


def test_a_position_far_west_of_the_map_is_measured(served, summary, tmp_path):
    rows, cols = summary.mission.shape
    cell = summary.georef.cell_size_m
    # 5 km west of the raster's west edge, half way down it.
    lat, lon = summary.georef.xy_m_to_latlon(-5000.0, rows * cell / 2)
    edited = []

    def edit(topic, data):
        if topic == "/mavlink/1/1/GLOBAL_POSITION_INT" and len(edited) < 1:
            body = json.loads(data)
            if body["_direction"] == "rx":
                body["lat"], body["lon"] = round(lat * 1e7), round(lon * 1e7)
                edited.append(body)
                return json.dumps(body).encode()
        return data

    s = replay(rechunk(served[0], tmp_path / "west.mcap", chunk_size=64 * 1024, edit=edit))
    assert len(edited) == 1
    assert s.vehicles[1].max_outside_map_m == pytest.approx(5000.0, abs=0.05)
    assert s.max_outside_map_m == s.vehicles[1].max_outside_map_m
    for sysid in (2, 3):
        assert s.vehicles[sysid].max_outside_map_m == summary.vehicles[sysid].max_outside_map_m


def test_a_log_whose_map_metadata_is_not_numbers_is_one_line(tmp_path, capsys):
    from mission_io.recorder import Recorder
    from planner.cli import main

    path = tmp_path / "odd.mcap"
    with Recorder(path, profile="decsmu") as recorder:
        recorder.add_metadata("map", {"name": "x", "north_west_corner_lat_deg": "north", "cell_size_m": "1"})
        recorder.record_event("/planner/stage", {"stage": 1, "coverage": 0.1}, 1)
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "map metadata" in err[0], err
