"""Big and odd map files: Pillow's decoding limit, --grid-size decoding in strips, the memory
refusal before work starts, and the estimate a long run tells when it starts."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image, ImageDraw

from planner import budget
from planner.cli import main
from planner.config import PlannerConfig
from planner.core import maps
from planner.core.maps import load_map
from planner.errors import MapError

REPO = Path(__file__).resolve().parents[2]
BOMB_SIZE = (12000, 8000)  # 96 Mpx: over Pillow's 89.5 Mpx limit, under its 179 Mpx error


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    """A 12000 x 8000 1-bit PNG, a black ellipse on white: 96 Mpx in about 65 KB."""
    path = tmp_path_factory.mktemp("big") / "bomb.png"
    image = Image.new("1", BOMB_SIZE, 1)
    ImageDraw.Draw(image).ellipse((1000, 1000, 11000, 7000), fill=0)
    image.save(path)
    del image
    assert path.stat().st_size < 200_000
    return path


# --- the decoding limit ------------------------------------------------------------------------


def test_a_png_over_the_limit_is_one_line_naming_the_limit_and_grid_size(bomb, capsys):
    with pytest.raises(SystemExit) as exc_info:
        sys.exit(main(["run", "--map", str(bomb)]))
    assert exc_info.value.code == 2
    line = _error_line(capsys)
    assert line.startswith(f"planner: error: map {bomb}: 12000 x 8000 = 96 Mpx is over the 89.5 Mpx decoding limit")
    assert "decompression-bomb" in line and "--grid-size COLSxROWS" in line


def test_a_png_over_the_limit_loads_with_a_grid_size_in_strips(bomb):
    streamed = load_map(bomb, grid_size=(300, 200))
    assert streamed.grid_size_cells == (300, 200)
    # The ellipse: (10000 x 6000 px) / 40 px a cell = 250 x 150 cells, pi/4 of them, centred.
    assert streamed.n_mission_cells == pytest.approx(np.pi / 4 * 250 * 150, rel=0.01)
    rows, cols = np.nonzero(streamed.mission)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (25, 274, 25, 174)
    # (The whole-image path would hold 96 Mpx as floats, 1.2 GB; the strip path equals it on
    # smaller images below, and on a shipped map with the limit lowered.)


def test_the_streamed_decode_never_holds_the_image(bomb):
    """Peak memory of the strip decode, in a fresh process, is far below the image's 96 MB at one
    byte a pixel (the whole-image path holds it as 8-byte floats: 768 MB)."""
    probe = (
        "import resource, sys, time, tracemalloc\n"
        "from planner.core.maps import load_map\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "tracemalloc.start(); t0 = time.perf_counter()\n"
        "m = load_map(sys.argv[1], grid_size=(1200, 800))\n"
        "print(time.perf_counter() - t0, tracemalloc.get_traced_memory()[1],"
        " (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024, m.n_mission_cells)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe, str(bomb)], capture_output=True, text=True, cwd=REPO, timeout=60, check=True
    )
    seconds, traced_peak, rss_growth, cells = (float(v) for v in proc.stdout.split())
    image_bytes = BOMB_SIZE[0] * BOMB_SIZE[1]
    assert traced_peak < image_bytes / 2, traced_peak
    assert rss_growth < image_bytes, rss_growth
    assert cells == pytest.approx(np.pi / 4 * 1000 * 600, rel=0.01)
    assert seconds < 8


def test_strip_decode_bounds_the_inflated_bytes_of_a_bomb(bomb, monkeypatch):
    """zlib's output is asked a strip at a time: no call inflates more than a strip of rows."""
    biggest = []
    real = zlib.decompressobj

    class Counting:
        def __init__(self):
            self.inflater = real()

        def decompress(self, data, max_length=0):
            out = self.inflater.decompress(data, max_length)
            biggest.append(len(out))
            return out

        @property
        def unconsumed_tail(self):
            return self.inflater.unconsumed_tail

    monkeypatch.setattr(maps.zlib, "decompressobj", Counting)
    load_map(bomb, grid_size=(120, 80))
    strip_rows = maps._STRIP_PIXELS // BOMB_SIZE[0]
    assert 0 < max(biggest) <= strip_rows * (BOMB_SIZE[0] // 8 + 1)


# --- the strip path equals the whole-image path --------------------------------------------------


def _images(rng: np.random.Generator, cols: int = 97, rows: int = 61) -> dict[str, tuple[Image.Image, dict]]:
    yy, xx = np.mgrid[0:rows, 0:cols]
    black = ((xx - 40) ** 2 + (yy - 30) ** 2 < 700) ^ (rng.random((rows, cols)) < 0.2)
    grey = np.where(black, rng.integers(0, 140, (rows, cols)), rng.integers(110, 256, (rows, cols))).astype(np.uint8)
    noise = rng.integers(0, 256, (rows, cols, 4)).astype(np.uint8)
    alpha = np.where(rng.random((rows, cols)) < 0.1, 0, 255).astype(np.uint8)
    return {
        "1": (Image.fromarray(~black), {}),
        "L": (Image.fromarray(grey), {}),
        "LA": (Image.fromarray(np.dstack([grey, alpha]), mode="LA"), {}),
        "RGB": (Image.fromarray(np.dstack([grey, noise[..., 1] // 2, grey])), {}),
        "RGBA": (Image.fromarray(np.dstack([grey, grey, noise[..., 2] // 3, alpha]), mode="RGBA"), {}),
        "P 4-bit + transparency": (Image.fromarray(grey).convert("RGB").quantize(16), {"transparency": 3}),
        "P 8-bit": (Image.fromarray(np.dstack([grey, grey, noise[..., 0]])).quantize(256), {}),
        "I;16": (
            Image.fromarray((grey.astype(np.uint16) * 257 + rng.integers(0, 257, (rows, cols))).astype(np.uint16)),
            {},
        ),
    }


def _whole_image(path: Path, grid_size: tuple[int, int], *, invert: bool, threshold: int) -> np.ndarray:
    native = maps._load_png(path, invert=invert, threshold=threshold)
    return native if grid_size == native.shape[::-1] else maps._resample_mask(native, grid_size)


@pytest.mark.parametrize("mode", list(_images(np.random.default_rng(0))))
def test_strip_path_equals_whole_image_path_in_every_mode(mode, tmp_path, monkeypatch):
    image, params = _images(np.random.default_rng(7))[mode]
    path = tmp_path / "map.png"
    image.save(path, **params)
    header = maps._png_header(path)
    for grid_size in [(97, 61), (40, 30), (97, 7), (5, 61), (150, 100), (33, 29), (1, 1)]:
        for invert, threshold in [(False, 128), (True, 60)]:
            expected = _whole_image(path, grid_size, invert=invert, threshold=threshold)
            for strip_pixels in (1 << 20, 300, 97):  # one strip, strips of 3 rows, of one row
                monkeypatch.setattr(maps, "_STRIP_PIXELS", strip_pixels)
                got = maps._load_png_in_strips(path, header, invert=invert, threshold=threshold, grid_size=grid_size)
                assert np.array_equal(got, expected), (mode, grid_size, invert, strip_pixels)


def _png_with_every_filter(rgb: np.ndarray) -> bytes:
    """An RGB PNG whose rows use filters None, Sub, Up, Average and Paeth in turn (Pillow's encoder
    never picks Average)."""
    rows, cols, step = rgb.shape
    raw = rgb.reshape(rows, cols * step).astype(np.int64)
    lines = []
    for r in range(rows):
        kind, row = r % 5, raw[r]
        up = raw[r - 1] if r else np.zeros_like(row)
        left = np.concatenate([np.zeros(step, dtype=np.int64), row[:-step]])
        upleft = np.concatenate([np.zeros(step, dtype=np.int64), up[:-step]])
        if kind == 0:
            predictor = np.zeros_like(row)
        elif kind == 1:
            predictor = left
        elif kind == 2:
            predictor = up
        elif kind == 3:
            predictor = (left + up) // 2
        else:
            p = left + up - upleft
            pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
            predictor = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
        lines.append(bytes([kind]) + ((row - predictor) % 256).astype(np.uint8).tobytes())

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", cols, rows, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"".join(lines), 9))
        + chunk(b"IEND", b"")
    )


def test_strip_path_undoes_every_row_filter(tmp_path, monkeypatch):
    rgb = np.random.default_rng(3).integers(0, 256, (40, 51, 3)).astype(np.uint8)
    path = tmp_path / "filters.png"
    path.write_bytes(_png_with_every_filter(rgb))
    with Image.open(path) as image:
        np.testing.assert_array_equal(np.asarray(image), rgb)  # the writer is right
    header = maps._png_header(path)
    for strip_pixels in (1 << 20, 51 * 3, 51):
        monkeypatch.setattr(maps, "_STRIP_PIXELS", strip_pixels)
        for grid_size in [(51, 40), (17, 10)]:
            got = maps._load_png_in_strips(path, header, invert=False, threshold=128, grid_size=grid_size)
            np.testing.assert_array_equal(got, _whole_image(path, grid_size, invert=False, threshold=128))


def test_load_map_takes_the_strip_path_over_the_limit_with_the_same_result(tmp_path, monkeypatch):
    """The limit lowered below a shipped map's size: load_map decodes it in strips, same map."""
    island = REPO / "maps" / "island.png"
    expected = load_map(island, grid_size=(50, 50))
    called = []
    real = maps._load_png_in_strips
    monkeypatch.setattr(maps, "_load_png_in_strips", lambda *a, **k: called.append(1) or real(*a, **k))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)
    got = load_map(island, grid_size=(50, 50))
    assert called and np.array_equal(got.mission, expected.mission)
    assert got.georef == expected.georef and got.starts == expected.starts
    with pytest.raises(MapError, match=r"island.png: 100 x 100 = 0 Mpx is over the 0.0 Mpx decoding limit"):
        load_map(island)


def test_odd_big_pngs_are_one_line_map_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)
    interlaced = tmp_path / "interlaced.png"  # Pillow writes no interlaced PNG: set IHDR's flag
    plain = _png_with_every_filter(np.zeros((20, 20, 3), dtype=np.uint8))
    interlaced.write_bytes(plain[:28] + b"\x01" + plain[29:])
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes((REPO / "maps" / "island.png").read_bytes()[:200])
    deep = tmp_path / "deep.png"
    deep.write_bytes(_png_with_every_filter(np.zeros((20, 20, 3), dtype=np.uint8)).replace(b"\x08\x02", b"\x10\x02", 1))
    for path, needle in [(interlaced, "interlaced"), (truncated, "truncated PNG"), (deep, "16-bit colour")]:
        with pytest.raises(MapError, match=needle) as exc_info:
            load_map(path, grid_size=(10, 10))
        assert str(path) in str(exc_info.value) and "\n" not in str(exc_info.value)


# --- memory: refused before work starts ----------------------------------------------------------


def test_a_grid_too_large_for_memory_is_refused_before_decoding(bomb, capsys, monkeypatch):
    decoded = []
    monkeypatch.setattr(maps, "_load_png_in_strips", lambda *a, **k: decoded.append(1))
    with pytest.raises(SystemExit) as exc_info:
        sys.exit(main(["run", "--map", str(bomb), "--grid-size", "200000x200000"]))
    assert exc_info.value.code == 2 and not decoded
    line = _error_line(capsys)
    assert line.startswith("planner: error: --grid-size 200000x200000: the planner would need ~")
    assert "5 bytes a cell x 40,012,801,024 cells" in line and "for 4 UAVs" in line
    assert "GB this machine has available" in line


def test_a_native_png_too_large_for_this_machine_is_refused_with_its_size(capsys, monkeypatch):
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 150_000_000)
    with pytest.raises(SystemExit) as exc_info:
        sys.exit(main(["serve", "--map", str(REPO / "maps" / "island.png"), "--uavs", "2"]))
    assert exc_info.value.code == 2
    line = _error_line(capsys)
    assert "island.png (100x100 cells): the planner would need ~200 MB" in line
    assert "more than the 150 MB this machine has available" in line


@pytest.mark.parametrize("fitness", ["guided", "territory"])
def test_memory_formula_bounds_what_the_planner_holds(fitness):
    """tracemalloc's peak of a short run stays under the formula (without the process part), in
    either coverage mode (territory's flat landscape once read a square holding the whole raster:
    112 MB here)."""
    import tracemalloc

    from planner.core.maps import MissionMap
    from planner.study.offline import run_offline

    side = 1400
    yy, xx = np.mgrid[0:side, 0:side]
    mission = (xx - 700) ** 2 + (yy - 700) ** 2 < 600**2
    for n_uavs in (1, 6):
        cfg = PlannerConfig(n_uavs=n_uavs, stages=2, fitness=fitness)
        starts = MissionMap("disc", mission, None, (), "disc").start_array(n_uavs)
        tracemalloc.start()
        run_offline(mission, starts, cfg)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        formula = budget.padded_cells(side, side, cfg) * budget.bytes_per_cell(n_uavs)
        # 10 MB: path tables, held by budget.PROCESS_BYTES (check_memory asks formula + it); the maps
        # are bits, so the transients weigh more: a looser lower bound
        assert 0.5 * formula < peak < formula + 10_000_000, (n_uavs, peak, formula)
        assert budget.planner_bytes(side, side, cfg) == int(formula) + budget.PROCESS_BYTES


# --- the estimate of a long run --------------------------------------------------------------------


def test_a_long_run_tells_its_estimate_when_it_starts(bomb, capsys, monkeypatch):
    import planner.study.offline

    def stop(*args, **kwargs):
        raise KeyboardInterrupt  # the run would start here: the estimate is already out

    monkeypatch.setattr(planner.study.offline, "run_offline", stop)
    argv = ["run", "--map", str(bomb), "--grid-size", "3000x2000", "--optimizer", "de", "--stages", "1000", "-q"]
    assert main(argv) == 130
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("planner: planning ~0.044 s a stage, ~44 s for 1000 stages (4 UAVs on 3,000 x 2,000 cells")
    assert err[1] == "planner: interrupted"


def test_a_short_run_tells_no_estimate(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["run", "--map", str(REPO / "maps" / "circle.yaml"), "--stages", "2", "-q", "--json", str(out)]) == 0
    assert capsys.readouterr().err == ""
    assert json.loads(out.read_text())["coverage"] > 0


def test_the_estimate_is_near_a_measured_stage(tmp_path, monkeypatch):
    """A real 900 x 900 run: the estimate within a factor of 3 of the measured median stage. The
    UAVs start on the disc (from the corners, 167 cells off it, a guided UAV's first stages also
    search the box out to the disc: the estimate leaves that out, budget's docstring says so).
    Stages are timed in this thread's CPU time, so other jobs on the machine do not move the figure."""
    from planner.study import offline
    from planner.study.offline import run_offline

    monkeypatch.setattr(offline, "time", SimpleNamespace(perf_counter=time.thread_time))

    side = 900
    yy, xx = np.mgrid[0:side, 0:side]
    mission = (xx - 450) ** 2 + (yy - 450) ** 2 < 400**2
    starts = np.array([[300, 300, 0], [600, 300, 6], [600, 600, 4], [300, 600, 2]])
    for fitness in ("guided", "paper"):
        cfg = PlannerConfig(stages=11, fitness=fitness)  # the first stages build the path tables
        result = run_offline(mission, starts, cfg)
        measured = float(np.median(result.planning_time_per_stage_s))
        assert measured / 3 < budget.stage_time_s(side, side, cfg) < 3 * measured, (fitness, measured)
