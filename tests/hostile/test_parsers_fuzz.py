"""Hypothesis against the parsers: each raises only its package's own error (one line), or nothing.

parse_datagram and the TCP stream parser never raise; MissionServer.handle and MissionItem take
whatever a valid frame can carry; a damaged MCAP raises only LogError (tests/mission_io/
test_logs_damage.py checks what is recovered; here only that nothing else escapes); maps and
configs raise only MapError / ConfigError (PlannerError)."""

from __future__ import annotations

import io
import math
import struct
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from mission_io.errors import MissionIoError
from mission_io.link import _StreamParser, mavlink2, new_codec, parse_datagram
from mission_io.logs import iter_log, raw_frames, scan_log
from mission_io.missions import MissionItem
from mission_io.recorder import Recorder
from planner.config import load_config
from planner.core.maps import load_map
from planner.errors import PlannerError
from testing.hostile import conversation_frames, hostile_datagrams

FUZZ = settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
FRAMES = conversation_frames()
SEEDS = [d.data for d in hostile_datagrams(300, seed=4)]
TMP = Path(tempfile.mkdtemp(prefix="hostile-"))


def mutated(seeds):
    """A seed (real frame or hostile datagram) with hypothesis's own edits on top."""
    return st.tuples(
        st.sampled_from(seeds),
        st.lists(st.tuples(st.integers(0, 4096), st.integers(0, 255)), max_size=8),
        st.integers(0, 4096),
        st.binary(max_size=64),
    ).map(_apply)


def _apply(args):
    data, edits, cut, extra = args
    data = bytearray(data)
    for where, value in edits:
        if data:
            data[where % len(data)] = value
    return bytes(data[: cut % (len(data) + 1)] if cut % 3 == 0 else data) + extra


def one_line_error(exc: Exception, root: type) -> None:
    assert isinstance(exc, root), f"{type(exc).__name__}: {exc}"
    text = str(exc)
    assert text and "\n" not in text, repr(text)


# --- frames -------------------------------------------------------------------------------------


@FUZZ
@given(st.one_of(st.binary(max_size=600), mutated(FRAMES + SEEDS)))
def test_parse_datagram_never_raises(data):
    good, bad = parse_datagram(new_codec(0, 0), data)
    assert bad >= 0 and all(isinstance(m, mavlink2.MAVLink_message) for m in good)


@FUZZ
@given(st.lists(st.one_of(st.binary(max_size=300), mutated(FRAMES + SEEDS)), max_size=12), st.data())
def test_the_stream_parser_never_raises_and_never_piles_up(chunks, data):
    parser = _StreamParser()
    for chunk in chunks:
        step = data.draw(st.integers(1, 64))
        for i in range(0, len(chunk), step):
            parser.feed(chunk[i : i + step])
    assert len(parser.codec.buf) <= 280


VALID = [f for f in SEEDS if parse_datagram(new_codec(0, 0), f)[0] and not parse_datagram(new_codec(0, 0), f)[1]]


@FUZZ
@given(st.lists(st.sampled_from(VALID + FRAMES), min_size=1, max_size=30), st.floats(0, 1e6))
def test_the_mission_server_takes_any_valid_frame(frames, now):
    """MissionServer.handle with decoded hostile frames (NaN, huge seqs, lat 91e7, ...)."""
    from mission_io.server import MissionServer

    server = MissionServer(1, 1)
    codec = new_codec(0, 0)
    for raw in frames:
        for msg in parse_datagram(codec, raw)[0]:
            try:
                server.handle(msg, now)
            except MissionIoError as exc:
                one_line_error(exc, MissionIoError)
        server.poll(now + 10)


@FUZZ
@given(
    st.sampled_from(["MISSION_ITEM", "MISSION_ITEM_INT"]),
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.floats(allow_nan=True, allow_infinity=True, width=32),
)
def test_a_mission_item_is_made_from_any_valid_item_message(kind, x, y):
    if kind == "MISSION_ITEM":
        msg = mavlink2.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, x, y, 100.0, 0)
    else:
        clamp = lambda v: 0 if not math.isfinite(v) else int(max(-(2**31), min(2**31 - 1, v)))  # noqa: E731
        msg = mavlink2.MAVLink_mission_item_int_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, clamp(x), clamp(y), 1.0, 0)
    raw = bytes(msg.pack(new_codec(1, 1)))
    [decoded], _ = parse_datagram(new_codec(0, 0), raw)
    item = MissionItem.from_message(decoded)
    assert -(2**31) <= item.x < 2**31 and -(2**31) <= item.y < 2**31


# --- logs ---------------------------------------------------------------------------------------


def _small_log() -> bytes:
    path = TMP / "small.mcap"
    codec = new_codec(1, 1)
    with Recorder(path, chunk_size_bytes=512, flush_interval_s=None) as recorder:
        recorder.add_metadata("config", {"uav_count": "1"})
        recorder.add_attachment("map.png", "image/png", b"\x89PNG fake", log_time_ns=1)
        for i in range(60):
            codec.seq = i % 256
            msg = mavlink2.MAVLink_global_position_int_message(i, 470000000 + i, 80000000, 0, 0, 0, 0, 0, 0)
            msg.pack(codec)
            recorder.record_mavlink(msg, direction="rx", link="vehicle1", log_time_ns=10 + i)
    return path.read_bytes()


LOG = _small_log()


@FUZZ
@given(
    st.lists(st.tuples(st.integers(0, len(LOG) - 1), st.integers(0, 255)), min_size=1, max_size=6),
    st.one_of(st.none(), st.integers(0, len(LOG))),
    st.sampled_from(["iter", "scan", "raw"]),
)
def test_a_damaged_log_raises_only_log_errors(edits, cut, reader):
    data = bytearray(LOG)
    for where, value in edits:
        data[where] = value
    path = TMP / "damaged.mcap"
    path.write_bytes(bytes(data[:cut]))
    try:
        if reader == "iter":
            list(iter_log(path))
        elif reader == "scan":
            scan_log(path)
        else:
            list(raw_frames(path, include_bad_data=True))
    except MissionIoError as exc:
        one_line_error(exc, MissionIoError)


@FUZZ
@given(st.binary(max_size=400))
def test_any_bytes_as_a_log_raise_only_log_errors(data):
    path = TMP / "junk.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + data if data[:1] == b"\x00" else data)
    try:
        list(iter_log(path))
    except MissionIoError as exc:
        one_line_error(exc, MissionIoError)


# --- maps ---------------------------------------------------------------------------------------


def _png(mode: str, size: tuple[int, int]) -> bytes:
    image = Image.new(mode, size)
    for i in range(min(size)):
        image.putpixel((i, i), (255,) * len(mode) if mode in ("RGB", "RGBA") else 255)
    out = io.BytesIO()
    image.save(out, format="PNG")
    return out.getvalue()


PNGS = [_png("L", (20, 10)), _png("RGBA", (8, 8)), _png("P", (16, 16)), _png("1", (9, 7)), _png("I;16", (5, 5))]


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    import zlib

    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


@FUZZ
@given(
    st.one_of(
        mutated(PNGS),
        st.builds(  # a well-formed header claiming a huge or odd image
            lambda w, h, depth, colour, png: (
                png[:8] + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)) + png[33:]
            ),
            st.integers(0, 2**31 - 1),
            st.integers(0, 2**31 - 1),
            st.sampled_from([1, 2, 4, 8, 16, 3]),
            st.sampled_from([0, 2, 3, 4, 6, 7]),
            st.sampled_from(PNGS),
        ),  # fmt: skip
    ),
    st.one_of(st.none(), st.text(max_size=200)),
)
def test_a_corrupt_png_raises_only_map_errors(png, sidecar):
    path = TMP / "map.png"
    path.write_bytes(png)
    yaml_path = path.with_suffix(".yaml")
    if sidecar is None:
        yaml_path.unlink(missing_ok=True)
    else:
        yaml_path.write_text(sidecar, encoding="utf-8")
    try:
        load_map(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**30), 10**30), st.floats(), st.text(max_size=20),
    st.sampled_from(["E", "NE", "circle", "rectangle", "polygon", ".nan", ".inf", "1e400", "0x10"]),
)  # fmt: skip
# Integers no float holds (YAML reads 400 digits as an int): both loaders refuse them in one line.
BEYOND_FLOAT = st.sampled_from([10**400, -(10**400)])


def _nested(scalars):
    return st.recursive(
        scalars,
        lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)),
        max_leaves=12,
    )


YAML_VALUES = _nested(st.one_of(SCALARS, BEYOND_FLOAT))
CONFIG_VALUES = _nested(st.one_of(SCALARS, BEYOND_FLOAT))
GEOREF_KEYS = [
    "grid_size_cells", "region", "north_west_corner_lat_deg", "north_west_corner_lon_deg", "cell_size_m",
    "altitude_m", "starts",
]  # fmt: skip
GOOD_MAP = {
    "grid_size_cells": [20, 20],
    "region": {"type": "circle", "centre": [10, 10], "radius": 8},
    "north_west_corner_lat_deg": 47.0,
    "north_west_corner_lon_deg": 8.0,
    "cell_size_m": 200.0,
    "altitude_m": 120.0,
    "starts": [{"cell": [3, 3], "heading": "E"}],
}


@FUZZ
@given(st.dictionaries(st.sampled_from(GEOREF_KEYS), YAML_VALUES, max_size=4), st.booleans())
def test_a_shape_map_with_wrong_values_raises_only_map_errors(changes, sidecar):
    import yaml

    data = {**GOOD_MAP, **changes}
    if sidecar:  # the georeference beside a PNG
        path = TMP / "side.png"
        path.write_bytes(PNGS[0])
        data = {k: v for k, v in data.items() if k not in ("grid_size_cells", "region")}
        path.with_suffix(".yaml").write_text(yaml.safe_dump(data), encoding="utf-8")
    else:
        path = TMP / "shape.yaml"
        path.write_text(yaml.safe_dump(data), encoding="utf-8")
    try:
        load_map(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


@FUZZ
@given(st.text(max_size=300))
def test_any_text_as_a_map_raises_only_map_errors(text):
    path = TMP / "text.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_map(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


# --- config -------------------------------------------------------------------------------------

CONFIG_KEYS = [
    "n_uavs", "stages", "horizon_steps", "population_size", "generations", "mutation_factor", "w1",
    "margin_cells", "optimizer", "speedup", "upload_item_timeout_s", "upload_verify", "seed", "link_loss_rate",
    "no_such_key",
]  # fmt: skip


@FUZZ
@given(st.dictionaries(st.sampled_from(CONFIG_KEYS), CONFIG_VALUES, max_size=5))
def test_a_config_with_wrong_types_raises_only_config_errors(data):
    import yaml

    path = TMP / "config.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    try:
        load_config(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


@FUZZ
@given(st.sampled_from(CONFIG_KEYS), st.one_of(BEYOND_FLOAT, SCALARS))
def test_one_config_key_of_any_scalar_raises_only_config_errors(key, value):
    import yaml

    path = TMP / "config-one.yaml"
    path.write_text(yaml.safe_dump({key: value}), encoding="utf-8")
    try:
        load_config(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


@FUZZ
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300)))
def test_any_bytes_as_a_config_raise_only_config_errors(content):
    path = TMP / "junk-config.yaml"
    if isinstance(content, str):
        path.write_text(content, encoding="utf-8")
    else:
        path.write_bytes(content)
    try:
        load_config(path)
    except PlannerError as exc:
        one_line_error(exc, PlannerError)


# --- what the fuzzing found ---------------------------------------------------------------------

HUGE = "9" * 400  # YAML reads it as an int no float holds
DEEP = "[" * 5000 + "]" * 5000  # PyYAML recurses once per level


def _raises_one_line(call, root):
    try:
        call()
    except Exception as exc:  # noqa: BLE001 - the point is which type it is
        one_line_error(exc, root)
        return str(exc)
    raise AssertionError("no error")


def test_a_config_value_beyond_any_float_or_nested_too_deeply_is_a_config_error():
    path = TMP / "found.yaml"
    for text in (f"w1: {HUGE}", f"stages: {HUGE}", DEEP, "optimizer: " + "x" * 500):
        path.write_text(text + "\n", encoding="utf-8")
        message = _raises_one_line(lambda: load_config(path), PlannerError)
        assert len(message) < 300


def test_a_legacy_mission_item_with_nan_or_inf_degrees_is_refused_not_raised():
    from mission_io.server import MissionServer

    server = MissionServer(1, 1)
    codec, rx = new_codec(255, 190), new_codec(0, 0)

    def send(msg):
        [decoded], _ = parse_datagram(rx, bytes(msg.pack(codec)))
        return server.handle(decoded, 0.0)

    send(mavlink2.MAVLink_mission_count_message(1, 1, 1, 0))
    [ack] = send(mavlink2.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, math.nan, 8.0, 100.0, 0))
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink2.MAV_MISSION_INVALID_PARAM5_X
    assert server.items == ()


@pytest.mark.parametrize(
    "text",
    [
        f"grid_size_cells: [20, 20]\nregion: {{type: circle, centre: [10, 10], radius: {HUGE}}}",
        "grid_size_cells: [20, 20]\nregion: {type: circle, centre: [10, 10], radius: 5}\n"
        f"north_west_corner_lat_deg: 47\nnorth_west_corner_lon_deg: 8\ncell_size_m: {HUGE}",
        DEEP,
    ],
    ids=["huge-radius", "huge-cell-size", "deep-nesting"],
)
def test_a_map_value_beyond_any_float_or_nested_too_deeply_is_a_map_error(text):
    path = TMP / "found-map.yaml"
    path.write_text(text + "\n", encoding="utf-8")
    _raises_one_line(lambda: load_map(path), PlannerError)
