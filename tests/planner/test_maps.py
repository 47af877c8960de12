"""planner.core.maps: PNG and shape maps, georeference sidecars, starts, and every way a map file can be wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from decsmu_base.georef import Georef
from planner.core.maps import MissionMap, Start, load_map
from planner.errors import MapError, PlannerError

MAPS = Path(__file__).resolve().parents[2] / "maps"
PAPER_STARTS = (Start(30, 30, 0), Start(70, 30, 6), Start(70, 70, 4), Start(3, 96, 1))


def _picture() -> np.ndarray:
    """A 40 x 30 (cols x rows) black-on-white picture: a disc and a bar, True where black."""
    rows, cols = np.mgrid[0:30, 0:40]
    return ((cols - 12) ** 2 + (rows - 14) ** 2 < 64) | ((cols >= 25) & (cols < 35) & (rows >= 5) & (rows < 25))


def _save(image: Image.Image, path: Path, **params) -> Path:
    image.save(path, "PNG", **params)
    return path


def _grey(black: np.ndarray) -> np.ndarray:
    return np.where(black, 0, 255).astype(np.uint8)


def _write_in_mode(mode: str, black: np.ndarray, path: Path) -> Path:
    grey = _grey(black)
    if mode == "1":
        return _save(Image.fromarray(~black), path)
    if mode == "L":
        return _save(Image.fromarray(grey), path)
    if mode == "LA":
        return _save(Image.fromarray(np.dstack([grey, np.full_like(grey, 255)]), mode="LA"), path)
    if mode == "RGB":
        red_or_white = np.dstack([np.where(black, 60, 255), np.where(black, 0, 255), np.where(black, 0, 255)])
        return _save(Image.fromarray(red_or_white.astype(np.uint8)), path)
    if mode == "RGBA":
        return _save(Image.fromarray(np.dstack([grey, grey, grey, np.full_like(grey, 255)]), mode="RGBA"), path)
    if mode == "P":
        return _save(Image.fromarray(grey).convert("P"), path)
    if mode == "P+transparency":
        palette_image = Image.fromarray(np.where(black, 1, 2).astype(np.uint8), mode="P")
        palette_image.putpalette([10, 200, 10, 0, 0, 0, 255, 255, 255] + [0] * 759)
        return _save(palette_image, path, transparency=0)
    if mode == "I;16":
        return _save(Image.fromarray(np.where(black, 0, 65535).astype(np.uint16)), path)
    raise AssertionError(mode)


# --- canonical maps ----------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "cells"), [("circle", 5024), ("rectangle", 4200), ("nonconvex", 4983)])
def test_canonical_shape_maps_have_the_paper_counts_starts_and_a_georeference(name, cells):
    mission_map = load_map(MAPS / f"{name}.yaml")
    assert mission_map.n_mission_cells == cells
    assert mission_map.shape == (100, 100)
    assert mission_map.mission.dtype == bool
    assert mission_map.name == name
    assert mission_map.starts == PAPER_STARTS
    assert [bool(mission_map.mission[s.row, s.col]) for s in mission_map.starts] == [True, True, True, False]
    assert mission_map.georef == Georef(47.0, 8.0, 200.0, 120.0)


def test_rectangle_is_exactly_cols_15_to_84_and_rows_20_to_79():
    mission = load_map(MAPS / "rectangle.yaml").mission
    expected = np.zeros((100, 100), dtype=bool)
    expected[20:80, 15:85] = True
    np.testing.assert_array_equal(mission, expected)


@pytest.mark.parametrize(
    ("name", "cells", "georef"),
    [
        ("island", 2562, Georef(21.829324, -158.366117, 800.0, 120.0)),
        ("malta", 2024, Georef(36.118645, 14.137028, 420.0, 120.0)),
    ],
)
def test_island_pngs_load_with_their_georeference(name, cells, georef):
    mission_map = load_map(MAPS / f"{name}.png")
    assert mission_map.n_mission_cells == cells
    assert mission_map.georef == georef
    assert mission_map.starts == (Start(0, 0, 7), Start(99, 0, 5), Start(99, 99, 3), Start(0, 99, 1))


def test_mission_mask_is_read_only():
    mission_map = load_map(MAPS / "circle.yaml")
    with pytest.raises(ValueError):
        mission_map.mission[0, 0] = True


# --- PNG modes, threshold, invert, resampling --------------------------------------------------


@pytest.mark.parametrize("mode", ["1", "L", "LA", "RGB", "RGBA", "P", "P+transparency", "I;16"])
def test_every_png_mode_gives_the_same_mask(tmp_path, mode):
    black = _picture()
    path = _write_in_mode(mode, black, tmp_path / "picture.png")
    mission_map = load_map(path)
    np.testing.assert_array_equal(mission_map.mission, black)
    assert mission_map.georef is None and mission_map.starts == ()


@pytest.mark.parametrize("mode", ["LA", "RGBA", "P+transparency", "L+trns", "I;16+trns"])
def test_transparent_pixels_are_never_mission(tmp_path, mode):
    black = _picture()
    hidden = np.zeros_like(black)
    hidden[:, :20] = True
    grey = _grey(black)
    path = tmp_path / "see-through.png"
    if mode == "LA":
        _save(Image.fromarray(np.dstack([grey, np.where(hidden, 0, 255).astype(np.uint8)]), mode="LA"), path)
    elif mode == "RGBA":
        alpha = np.where(hidden, 127, 128).astype(np.uint8)
        _save(Image.fromarray(np.dstack([grey, grey, grey, alpha]), mode="RGBA"), path)
    elif mode == "P+transparency":
        indices = np.where(hidden & black, 0, np.where(black, 1, 2)).astype(np.uint8)
        palette_image = Image.fromarray(indices, mode="P")
        palette_image.putpalette([0, 0, 0, 0, 0, 0, 255, 255, 255] + [0] * 759)
        _save(palette_image, path, transparency=0)
    elif mode == "L+trns":
        _save(Image.fromarray(np.where(hidden & black, 1, grey).astype(np.uint8)), path, transparency=1)
    else:
        raw = np.where(hidden & black, 1, np.where(black, 0, 65535)).astype(np.uint16)
        _save(Image.fromarray(raw), path, transparency=1)
    transparent = hidden if mode in ("LA", "RGBA") else hidden & black
    np.testing.assert_array_equal(load_map(path).mission, black & ~transparent)
    np.testing.assert_array_equal(load_map(path, invert=True).mission, ~black & ~transparent)


def test_sixteen_bit_grey_is_scaled_before_the_threshold(tmp_path):
    raw = np.array([[0, 30000, 32895, 32896, 40000, 65535]], dtype=np.uint16)
    path = _save(Image.fromarray(raw), tmp_path / "deep.png")
    np.testing.assert_array_equal(load_map(path).mission, [[True, True, True, False, False, False]])


@pytest.mark.parametrize(
    ("threshold", "invert", "expected"),
    [
        (128, False, [True, True, True, False, False]),
        (1, False, [True, False, False, False, False]),
        (201, False, [True, True, True, True, False]),
        (255, False, [True, True, True, True, False]),
        (128, True, [False, False, False, True, True]),
        (1, True, [False, True, True, True, True]),
    ],
)
def test_threshold_and_invert(tmp_path, threshold, invert, expected):
    path = _save(Image.fromarray(np.array([[0, 100, 127, 200, 255]], dtype=np.uint8)), tmp_path / "ramp.png")
    np.testing.assert_array_equal(load_map(path, threshold=threshold, invert=invert).mission, [expected])


def test_invert_of_a_shape_map_is_its_complement():
    normal, inverted = load_map(MAPS / "circle.yaml"), load_map(MAPS / "circle.yaml", invert=True)
    np.testing.assert_array_equal(inverted.mission, ~normal.mission)


def test_png_resampled_down_and_up(tmp_path):
    black = np.zeros((40, 60), dtype=bool)
    black[:, :30] = True
    black[10:14, 40:44] = True
    path = _save(Image.fromarray(_grey(black)), tmp_path / "halves.png")
    down = load_map(path, grid_size=(15, 10))
    assert down.shape == (10, 15)
    expected = np.zeros((10, 15), dtype=bool)
    expected[:, :8] = True  # column 7 covers source columns 28..31: exactly half mission
    expected[2:4, 10:11] = True
    np.testing.assert_array_equal(down.mission, expected)
    up = load_map(path, grid_size=(120, 80))
    np.testing.assert_array_equal(up.mission, np.repeat(np.repeat(black, 2, axis=0), 2, axis=1))


def test_resampling_scales_starts_and_cell_size():
    half = load_map(MAPS / "circle.yaml", grid_size=(50, 50))
    assert half.shape == (50, 50)
    assert half.starts == (Start(15, 15, 0), Start(35, 15, 6), Start(35, 35, 4), Start(1, 48, 1))
    assert half.georef.cell_size_m == 400.0
    assert abs(half.n_mission_cells - 5024 / 4) < 20
    double = load_map(MAPS / "island.png", grid_size=(200, 200))
    assert double.n_mission_cells == 4 * 2562
    assert double.georef.cell_size_m == 400.0
    assert double.starts[2] == Start(199, 199, 3)


def test_resampling_without_a_georeference_may_change_the_aspect(tmp_path):
    path = _save(Image.fromarray(_grey(_picture())), tmp_path / "free.png")
    assert load_map(path, grid_size=(20, 30)).grid_size_cells == (20, 30)


# --- shape maps --------------------------------------------------------------------------------


def _write_yaml(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("region", "cells"),
    [
        ("{type: box, min: [0, 0], max: [4, 3]}", 12),
        ("{type: rectangle, min: [0.6, 0.6], max: [3.6, 2.6]}", 6),
        ("{type: circle, centre: [5, 5], radius: 1}", 4),
        (
            "{type: polygon, points: [[0, 0], [10, 0], [10, 10], [0, 10]], holes: [[[2, 2], [8, 2], [8, 8], [2, 8]]]}",
            64,
        ),
        (
            "{type: multipolygon, polygons: [{points: [[0, 0], [2, 0], [2, 2], [0, 2]]},"
            " {points: [[5, 5], [10, 5], [10, 10], [5, 10]], holes: [[[6, 6], [9, 6], [9, 9], [6, 9]]]}]}",
            4 + 16,
        ),
        ("{type: rectangle, min: [-5, -5], max: [50, 50]}", 100),
    ],
)
def test_shape_regions(tmp_path, region, cells):
    path = _write_yaml(tmp_path / "shape.yaml", f"grid_size_cells: [10, 10]\nregion: {region}\n")
    mission_map = load_map(path)
    assert mission_map.n_mission_cells == cells
    assert mission_map.georef is None and mission_map.starts == ()


def test_cell_centres_on_the_boundary_are_not_mission(tmp_path):
    path = _write_yaml(
        tmp_path / "edge.yaml",
        "grid_size_cells: [4, 1]\nregion: {type: polygon, points: [[0, 0], [1.5, 0], [1.5, 1], [0, 1]]}\n",
    )
    np.testing.assert_array_equal(load_map(path).mission, [[True, False, False, False]])


def test_georeference_altitude_defaults_and_headings_by_index(tmp_path):
    path = _write_yaml(
        tmp_path / "georef.yaml",
        "grid_size_cells: [10, 10]\nregion: {type: circle, centre: [5, 5], radius: 4}\n"
        "north_west_corner_lat_deg: -33.9\nnorth_west_corner_lon_deg: 151.2\ncell_size_m: 25\n"
        "starts: [{cell: [9, 0], heading: 5}, {cell: [0, 9], heading: nw}]\n",
    )
    mission_map = load_map(path)
    assert mission_map.georef == Georef(-33.9, 151.2, 25.0, 120.0)
    assert mission_map.starts == (Start(9, 0, 5), Start(0, 9, 3))


def test_sidecar_with_starts_only(tmp_path):
    path = _save(Image.fromarray(_grey(_picture())), tmp_path / "plain.png")
    _write_yaml(tmp_path / "plain.yaml", "starts: [{cell: [39, 29], heading: NW}]\n")
    mission_map = load_map(path)
    assert mission_map.georef is None
    assert mission_map.starts == (Start(39, 29, 3),)


# --- starts ------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(100, 100), (60, 20), (7, 3), (2, 2), (1, 5), (1, 1)])
def test_corner_starts_are_distinct_on_the_border_and_head_inward(size):
    cols, rows = size
    mission_map = MissionMap("test", np.ones((rows, cols), dtype=bool), None, (), "test")
    n_border = len({(c, r) for c in range(cols) for r in range(rows) if c in (0, cols - 1) or r in (0, rows - 1)})
    for n in range(min(n_border, 32) + 1):
        starts = mission_map.corner_starts(n)
        assert len(starts) == n
        assert len({(s.col, s.row) for s in starts}) == n
        for start in starts:
            assert 0 <= start.col < cols and 0 <= start.row < rows
            assert start.col in (0, cols - 1) or start.row in (0, rows - 1)
            assert 0 <= start.heading < 8
        if n < n_border:
            assert mission_map.corner_starts(n + 1)[:n] == starts
    with pytest.raises(MapError, match="border"):
        mission_map.corner_starts(n_border + 1)


def test_corner_starts_order_on_a_square():
    starts = load_map(MAPS / "circle.yaml").corner_starts(8)
    assert starts == (
        Start(0, 0, 7),
        Start(99, 0, 5),
        Start(99, 99, 3),
        Start(0, 99, 1),
        Start(50, 0, 6),
        Start(99, 50, 4),
        Start(49, 99, 2),
        Start(0, 49, 0),
    )
    assert [s.heading_name for s in starts[:4]] == ["SE", "SW", "NW", "NE"]


def test_default_starts_prefers_the_map_file():
    mission_map = load_map(MAPS / "nonconvex.yaml")
    assert mission_map.default_starts(3) == PAPER_STARTS[:3]
    assert mission_map.default_starts(4) == PAPER_STARTS
    assert mission_map.default_starts(5) == mission_map.corner_starts(5)


# --- errors ------------------------------------------------------------------------------------


def _png_bytes(tmp_path: Path) -> bytes:
    return _save(Image.fromarray(_grey(_picture())), tmp_path / "scratch.png").read_bytes()


GRID = "grid_size_cells: [10, 10]\n"
SHAPE = GRID + "region: {type: circle, centre: [5, 5], radius: 3}\n"
GEOREF = "north_west_corner_lat_deg: 47\nnorth_west_corner_lon_deg: 8\ncell_size_m: 10\n"

BAD_YAML_MAPS = {
    "bad YAML": "grid_size_cells: [10, 10\nregion: {",
    "not a mapping": "- just\n- a list\n",
    "empty file": "",
    "missing region": "grid_size_cells: [10, 10]\n",
    "missing grid": "region: {type: circle, centre: [5, 5], radius: 3}\n",
    "unknown top key": SHAPE + "colour: red\n",
    "grid not positive": "grid_size_cells: [0, 10]\nregion: {type: circle, centre: [5, 5], radius: 3}\n",
    "grid not a pair": "grid_size_cells: 10\nregion: {type: circle, centre: [5, 5], radius: 3}\n",
    "unknown shape type": GRID + "region: {type: hexagon, side: 3}\n",
    "region without type": GRID + "region: {centre: [5, 5], radius: 3}\n",
    "region not a mapping": GRID + "region: circle\n",
    "unknown region key": GRID + "region: {type: circle, centre: [5, 5], radius: 3, colour: 1}\n",
    "missing radius": GRID + "region: {type: circle, centre: [5, 5]}\n",
    "negative radius": GRID + "region: {type: circle, centre: [5, 5], radius: -1}\n",
    "radius not a number": GRID + "region: {type: circle, centre: [5, 5], radius: big}\n",
    "centre not a point": GRID + "region: {type: circle, centre: [5], radius: 3}\n",
    "inverted rectangle": GRID + "region: {type: rectangle, min: [8, 2], max: [2, 8]}\n",
    "polygon too short": GRID + "region: {type: polygon, points: [[0, 0], [5, 5]]}\n",
    "polygon self-crossing": GRID + "region: {type: polygon, points: [[0, 0], [9, 9], [9, 0], [0, 9]]}\n",
    "polygon NaN": GRID + "region: {type: polygon, points: [[0, 0], [9, .nan], [9, 0]]}\n",
    "multipolygon empty": GRID + "region: {type: multipolygon, polygons: []}\n",
    "multipolygon part": GRID + "region: {type: multipolygon, polygons: [[[0, 0], [1, 0], [1, 1]]]}\n",
    "no mission cells": GRID + "region: {type: circle, centre: [50, 50], radius: 3}\n",
    "latitude out of range": SHAPE + GEOREF.replace("47", "95"),
    "cell size zero": SHAPE + GEOREF.replace("cell_size_m: 10", "cell_size_m: 0"),
    "georef incomplete": SHAPE + "north_west_corner_lat_deg: 47\n",
    "altitude alone": SHAPE + "altitude_m: 100\n",
    "georef not a number": SHAPE + GEOREF.replace("8\n", "east\n"),
    "start outside": SHAPE + "starts: [{cell: [10, 0], heading: E}]\n",
    "start negative": SHAPE + "starts: [{cell: [0, -1], heading: E}]\n",
    "start bad heading": SHAPE + "starts: [{cell: [0, 0], heading: up}]\n",
    "start heading index": SHAPE + "starts: [{cell: [0, 0], heading: 8}]\n",
    "start missing heading": SHAPE + "starts: [{cell: [0, 0]}]\n",
    "start cell not ints": SHAPE + "starts: [{cell: [0.5, 0], heading: E}]\n",
    "starts not a list": SHAPE + "starts: {cell: [0, 0], heading: E}\n",
    "start not a mapping": SHAPE + "starts: [[0, 0]]\n",
}


@pytest.mark.parametrize("case", sorted(BAD_YAML_MAPS))
def test_bad_shape_map_raises_map_error_naming_the_file(tmp_path, case):
    path = _write_yaml(tmp_path / "broken-map.yaml", BAD_YAML_MAPS[case])
    with pytest.raises(MapError, match="broken-map.yaml") as caught:
        load_map(path)
    assert "\n" not in str(caught.value)
    assert isinstance(caught.value, (PlannerError, ValueError))


BAD_SIDECARS = {
    "bad YAML": "cell_size_m: [",
    "unknown key": GEOREF + "zoom: 3\n",
    "shape keys": GEOREF + "grid_size_cells: [40, 30]\n",
    "latitude out of range": GEOREF.replace("47", "-90"),
    "longitude out of range": GEOREF.replace("8\n", "181\n"),
    "georef incomplete": "cell_size_m: 10\n",
    "start outside": "starts: [{cell: [40, 0], heading: E}]\n",
    "start bad heading": "starts: [{cell: [0, 0], heading: true}]\n",
}


@pytest.mark.parametrize("case", sorted(BAD_SIDECARS))
def test_bad_georeference_sidecar_raises_map_error_naming_the_sidecar(tmp_path, case):
    path = _save(Image.fromarray(_grey(_picture())), tmp_path / "with-sidecar.png")
    _write_yaml(tmp_path / "with-sidecar.yaml", BAD_SIDECARS[case])
    with pytest.raises(MapError, match="with-sidecar.yaml") as caught:
        load_map(path)
    assert "\n" not in str(caught.value)


def _write_bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "directory",
        "truncated",
        "garbage",
        "jpeg",
        "empty",
        "white",
        "transparent",
        "wrong suffix",
        "yaml binary",
    ],
)
def test_bad_files_raise_map_error_naming_the_file(tmp_path, case):
    png = _png_bytes(tmp_path)
    if case == "missing":
        path = tmp_path / "gone-map.png"
    elif case == "directory":
        path = tmp_path / "gone-map.png"
        path.mkdir()
    elif case == "truncated":
        path = _write_bytes(tmp_path / "gone-map.png", png[: len(png) // 2])
    elif case == "garbage":
        path = _write_bytes(tmp_path / "gone-map.png", b"not a picture at all")
    elif case == "jpeg":
        path = tmp_path / "gone-map.png"
        Image.fromarray(_grey(_picture())).save(path, "JPEG")
    elif case == "empty":
        path = _write_bytes(tmp_path / "gone-map.png", b"")
    elif case == "white":
        path = _save(Image.fromarray(np.full((10, 10), 255, dtype=np.uint8)), tmp_path / "gone-map.png")
    elif case == "transparent":
        path = _save(Image.fromarray(np.zeros((10, 10, 4), dtype=np.uint8), mode="RGBA"), tmp_path / "gone-map.png")
    elif case == "wrong suffix":
        path = _write_bytes(tmp_path / "gone-map.bmp", png)
    else:
        path = _write_bytes(tmp_path / "gone-map.yaml", b"\xff\xfe\x00bad")
    with pytest.raises(MapError, match="gone-map") as caught:
        load_map(path)
    assert "\n" not in str(caught.value)


def test_missing_yaml_map(tmp_path):
    with pytest.raises(MapError, match="absent.yaml"):
        load_map(tmp_path / "absent.yaml")


def test_loading_a_sidecar_as_a_map_points_at_the_png():
    with pytest.raises(MapError, match=r"island\.yaml.*island\.png"):
        load_map(MAPS / "island.yaml")


@pytest.mark.parametrize("threshold", [0, 256, -1, 12.5, True, "128", None])
def test_invalid_threshold(threshold):
    with pytest.raises(MapError, match="island.png.*threshold"):
        load_map(MAPS / "island.png", threshold=threshold)


@pytest.mark.parametrize("grid_size", [(0, 10), (10, -1), (10,), (10, 10, 10), (1.5, 10), 10, (True, 10)])
def test_invalid_grid_size(grid_size):
    with pytest.raises(MapError, match="circle.yaml.*grid_size"):
        load_map(MAPS / "circle.yaml", grid_size=grid_size)


def test_resampling_a_georeferenced_map_must_keep_cells_square():
    with pytest.raises(MapError, match="malta.png.*square"):
        load_map(MAPS / "malta.png", grid_size=(100, 50))


def test_resampling_to_nothing_is_a_map_error(tmp_path):
    black = np.zeros((10, 10), dtype=bool)
    black[0, 0] = True
    path = _save(Image.fromarray(_grey(black)), tmp_path / "speck.png")
    with pytest.raises(MapError, match="speck.png.*no mission"):
        load_map(path, grid_size=(2, 2))
