"""Map files -> mission mask, georeference and start cells: the map edge of the planner.

This is the one planner module (besides the daemon) that reads files. The pure core consumes
``MissionMap.mission`` only: a boolean array of shape (rows, cols), row 0 at the top (north),
``True`` for a mission cell (docs/maps.md; the grid: docs/design/algorithm.md).

Three kinds of map file are accepted, chosen by suffix: PNG rasters, shape YAML, and areas on the
Earth (GeoJSON ``.geojson`` / ``.json``, KML ``.kml``, QGroundControl ``.plan``), read and
rasterised by planner.core.areas at ``cell_m`` metres a cell, with their no-fly zones
(``MissionMap.forbidden``) and launch point.

PNG raster (``.png``), any mode Pillow opens (1-bit, grey, grey+alpha, RGB, RGBA, palette with
or without transparency, 16-bit grey). One pixel is one cell. A pixel is mission when it is dark,
grey level < ``threshold`` (default 128; RGB and palette colours are reduced to grey with
Pillow's ITU-R 601 luma, 16-bit grey is scaled to 0..255 first), and opaque, alpha >= 128.
``invert=True`` makes the light pixels the mission instead; transparent pixels are never mission.
An optional georeference sidecar lies beside it with the same stem (``island.png`` ->
``island.yaml``)::

    north_west_corner_lat_deg: 21.829324   # required together with the next two
    north_west_corner_lon_deg: -158.366117
    cell_size_m: 800.0
    altitude_m: 120.0                      # optional, default 120
    starts:                                # optional
      - {cell: [0, 0], heading: SE}        # cell [col, row]; heading a name or index 0..7
      - {cell: [99, 0], heading: 1}

A sidecar may hold ``starts`` alone (a map with starts but no place on Earth).

Shape map (``.yaml`` / ``.yml``), in grid units (1 unit = 1 cell, x east, y south, origin at the
raster's north-west corner); the same georeference and ``starts`` keys live in the file itself::

    grid_size_cells: [100, 100]            # [cols, rows]
    region: {type: circle, centre: [50, 50], radius: 40}
    # or {type: rectangle, min: [15, 20], max: [85, 80]}          (type "box" is an alias)
    # or {type: polygon, points: [[x, y], ...], holes: [[[x, y], ...], ...]}   (holes optional)
    # or {type: multipolygon, polygons: [{points: ..., holes: ...}, ...]}
    starts: [{cell: [30, 30], heading: E}]

A cell is mission when its centre (col + 0.5, row + 0.5) lies strictly inside the region (a
centre exactly on the boundary is not mission). These semantics give the canonical counts of
The canonical maps: circle 5,024, rectangle 4,200, nonconvex 4,983 (six of the nonconvex
polygon's cell centres lie exactly on its edges; counting them would give 4,989). The circle
is an exact distance test, not a buffered polygon. ``invert=True`` makes the cells outside the
region the mission; ``threshold`` applies to PNG maps only (it is still validated).

``grid_size=(cols, rows)`` resamples either kind to that grid. A PNG's mask is area-averaged: a
new cell is mission when at least half of the area it covers is mission. A shape is sampled
afresh at the new cell centres. Start cells move to the new cell holding their old centre, and a
georeference's ``cell_size_m`` scales with the cells, so a georeferenced map must keep its
aspect ratio (cells stay square).

A PNG over Pillow's decompression-bomb limit (``Image.MAX_IMAGE_PIXELS``) needs ``grid_size``
(else ``MapError`` names the limit and the way out); it is then decoded in strips of rows and
each strip area-averaged onto the grid as it comes, with the same result (``_load_png_in_strips``).
``check_grid`` lets a caller refuse the grid before any decoding (the CLI's memory estimate); it
replaces the fixed ``MAX_GRID_CELLS`` cap, which library callers without it keep.

Every problem with a map file raises ``MapError`` (also a ``ValueError``) with a one-line
message that names the file at fault.
"""

from __future__ import annotations

import io
import math
import numbers
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import yaml
from PIL import Image
from scipy import sparse

from decsmu_base.georef import GEOREF_KEYS, GEOREF_OPTIONAL_KEYS, Georef, GeorefError, georef_from_mapping
from decsmu_base.headings import HEADING_NAMES, heading_of_step, parse_heading
from decsmu_base.text import plural
from planner.core import areas
from planner.errors import MapError

__all__ = ["DEFAULT_THRESHOLD", "MissionMap", "Start", "load_map"]

DEFAULT_THRESHOLD = 128
# 4,000 x 4,000 cells: the planner keeps several maps of this size per UAV.
MAX_GRID_CELLS = 16_000_000
_OPAQUE_ALPHA = 128
_PNG_SUFFIXES = (".png",)
_YAML_SUFFIXES = (".yaml", ".yml")
_SIDECAR_KEYS = frozenset(GEOREF_KEYS) | frozenset(GEOREF_OPTIONAL_KEYS) | {"starts"}
_SHAPE_MAP_KEYS = _SIDECAR_KEYS | {"grid_size_cells", "region"}
_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")
_REGION_KEYS = {
    "circle": ({"centre", "radius"}, set()),
    "rectangle": ({"min", "max"}, set()),
    "polygon": ({"points"}, {"holes"}),
    "multipolygon": ({"polygons"}, set()),
}
_REGION_ALIASES = {"box": "rectangle"}


@dataclass(frozen=True)
class Start:
    """A vehicle's start: cell (col, row) and grid heading index 0..7 (0 E, counter-clockwise)."""

    col: int
    row: int
    heading: int

    @property
    def heading_name(self) -> str:
        return HEADING_NAMES[self.heading]


@dataclass(frozen=True, eq=False)
class MissionMap:
    """A loaded map. ``mission`` is read-only bool (rows, cols), row 0 north; equality is identity.

    An area map (GeoJSON, KML, .plan) also has ``forbidden``, read-only bool (rows, cols): the
    cells that touch a no-fly zone, never mission cells (None on every other map: nothing is);
    ``area_lonlat`` and ``zones_lonlat``, the area (holes not in it) and the no-fly zones as
    shapely geometries in lon/lat (x lon, y lat; circles as 64-gons), for a fence or an export;
    ``launch_latlon``, the file's launch point (lat, lon) or None.
    """

    name: str
    mission: np.ndarray
    georef: Georef | None
    starts: tuple[Start, ...]
    source: str
    forbidden: np.ndarray | None = None
    area_lonlat: Any = None
    zones_lonlat: tuple[Any, ...] = ()
    launch_latlon: tuple[float, float] | None = None

    @property
    def n_mission_cells(self) -> int:
        return int(np.count_nonzero(self.mission))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols), as numpy orders them."""
        return self.mission.shape

    @property
    def grid_size_cells(self) -> tuple[int, int]:
        """(cols, rows), as map files and ``load_map(grid_size=...)`` order them."""
        rows, cols = self.mission.shape
        return cols, rows

    def corner_starts(self, n: int) -> tuple[Start, ...]:
        """``n`` distinct starts on the raster's border, each heading into the map.

        First the corners: NW heading SE, NE heading SW, SE heading NW, SW heading NE. Then,
        while more are wanted, the midpoint of the longest stretch of border between cells
        already taken (ties: the first clockwise from the NW corner), so the top edge's middle
        comes fifth, the right edge's sixth, and so on. Edge cells head straight in. The result
        for ``n`` is a prefix of the result for ``n + 1``. ``MapError`` when ``n`` is negative
        or exceeds the number of border cells.
        """
        cols, rows = self.grid_size_cells
        border = _border_cells(cols, rows)
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise MapError(f"map {self.source}: number of starts {n!r} must be an integer >= 0")
        if n > len(border):
            raise MapError(
                f"map {self.source}: {plural(n, 'start')} wanted but the border has only {plural(len(border), 'cell')}"
            )
        corners = dict.fromkeys([(0, 0), (cols - 1, 0), (cols - 1, rows - 1), (0, rows - 1)])
        taken = [border.index(cell) for cell in corners][:n]
        while len(taken) < n:
            ordered = sorted(taken)
            gaps = [((ordered[(i + 1) % len(ordered)] - pos - 1) % len(border), -pos) for i, pos in enumerate(ordered)]
            gap, neg_pos = max(gaps)
            taken.append((-neg_pos + 1 + gap // 2) % len(border))
        return tuple(Start(col, row, _inward_heading(col, row, cols, rows)) for col, row in (border[i] for i in taken))

    def start_array(self, n: int) -> np.ndarray:
        """``default_starts(n)`` as the (n, 3) int array (col, row, heading) the planner core takes."""
        return np.array([(s.col, s.row, s.heading) for s in self.default_starts(n)], dtype=np.int64).reshape(-1, 3)

    @property
    def n_forbidden_cells(self) -> int:
        return 0 if self.forbidden is None else int(np.count_nonzero(self.forbidden))

    def launch_starts(self, n: int) -> tuple[Start, ...]:
        """``n`` starts spread around the launch point's cell, by sysid (planner.core.areas.launch_starts),
        never on a forbidden cell; MapError when the map has no launch point."""
        if self.launch_latlon is None or self.georef is None:
            raise MapError(f"map {self.source}: has no launch point")
        cell = self.georef.latlon_to_cell(*self.launch_latlon)
        try:
            picked = areas.launch_starts(cell, n, self.mission, self.forbidden)
        except MapError as exc:
            raise MapError(f"map {self.source}: {exc}") from None
        return tuple(Start(col, row, heading) for col, row, heading in picked)

    def default_starts(self, n: int) -> tuple[Start, ...]:
        """The map file's first ``n`` starts when it gives at least ``n``; else, when it gives a
        launch point, ``launch_starts(n)``; else ``corner_starts(n)``."""
        if len(self.starts) >= n:
            return self.starts[:n]
        if self.launch_latlon is not None:
            return self.launch_starts(n)
        return self.corner_starts(n)


def load_map(
    path: str | Path,
    *,
    invert: bool = False,
    threshold: int = DEFAULT_THRESHOLD,
    grid_size: tuple[int, int] | None = None,
    check_grid: Callable[[int, int], None] | None = None,
    cell_m: float | None = None,
    altitude_m: float | None = None,
) -> MissionMap:
    """Load a PNG, shape-YAML or area map (see the module docstring); ``grid_size`` is (cols, rows).

    ``check_grid(cols, rows)``, when given, is called with the grid the map will have once its
    size is known (a PNG's from its header, an area's from its bounds and ``cell_m``) and before
    any pixel is decoded or cell sampled; it may raise to refuse the grid (the CLI's memory
    check), and it replaces the fixed ``MAX_GRID_CELLS`` cap on ``grid_size`` and
    ``grid_size_cells``. ``cell_m``: an area map's cell size in metres (required for one, refused
    for the others); ``altitude_m``: the georeference's altitude (default the file's, else 120 m).
    """
    path = Path(path)
    where = f"map {path}"
    if path.is_dir():  # before its suffix is read: a folder named x.png is no PNG
        raise MapError(f"{where}: is a directory")
    if isinstance(threshold, bool) or not isinstance(threshold, int) or not 1 <= threshold <= 255:
        raise MapError(f"{where}: threshold {threshold!r} must be an integer 1..255")
    if altitude_m is not None and not (_number(altitude_m, f"{where}: altitude {altitude_m!r}") > 0):
        raise MapError(f"{where}: altitude {altitude_m!r} m must be > 0")
    suffix = path.suffix.lower()
    if suffix in areas.AREA_SUFFIXES:  # GeoJSON, KML, .plan: read and rasterised by planner.core.areas
        raster = areas.load_area(
            path, cell_m=cell_m, altitude_m=altitude_m, check_grid=check_grid, max_cells=MAX_GRID_CELLS,
            grid_size=grid_size, invert=invert,
        )  # fmt: skip
        return MissionMap(name=path.stem, starts=(), source=str(path), **raster.map_fields())
    if cell_m is not None:
        raise MapError(
            f"{where}: a cell size (cell_m, --cell-m, --fov-deg) is for area maps (GeoJSON, KML, .plan); "
            "a raster's cells are its own (--grid-size resamples them)"
        )
    if grid_size is not None:
        grid_size = _grid_size(grid_size, f"{where}: grid_size", capped=check_grid is None)
    if suffix in _PNG_SUFFIXES:
        header = _png_header(path)
        if header is not None and _over_decoding_limit(header):
            if grid_size is None:
                raise MapError(_decoding_limit_message(where, header))
            native_size = (header.width, header.height)
            if check_grid is not None:
                check_grid(*grid_size)
            mission = _load_png_in_strips(path, header, invert=invert, threshold=threshold, grid_size=grid_size)
        else:
            if check_grid is not None and header is not None:
                check_grid(*(grid_size or (header.width, header.height)))
            native = _load_png(path, invert=invert, threshold=threshold)
            native_size = (native.shape[1], native.shape[0])
            mission = native if grid_size is None else _resample_mask(native, grid_size)
        meta, meta_where = _read_sidecar(path)
    elif suffix in _YAML_SUFFIXES:
        meta, meta_where = _read_yaml(path), where
        _check_keys(meta, _SHAPE_MAP_KEYS, {"grid_size_cells", "region"}, where, sidecar_hint=path)
        native_size = _grid_size(meta["grid_size_cells"], f"{where}: grid_size_cells", capped=check_grid is None)
        region = _parse_region(meta["region"], where)
        if check_grid is not None:
            check_grid(*(grid_size or native_size))
        mission = _rasterise(region, native_size, grid_size or native_size)
        if invert:
            mission = ~mission
    else:
        raise MapError(
            f"{where}: not a map file (suffix {path.suffix or 'missing'!r}; known: .png, .yaml, .yml, "
            f"{', '.join(areas.AREA_SUFFIXES)})"
        )

    cols, rows = grid_size or native_size
    georef = _parse_georef(meta, meta_where, cell_scale=native_size[0] / cols)
    if altitude_m is not None:
        if georef is None:
            raise MapError(f"{where}: an altitude is given but the map has no georeference")
        georef = replace(georef, altitude_m=float(altitude_m))
    if georef is not None and native_size[0] * rows != native_size[1] * cols:
        raise MapError(
            f"{where}: grid_size {cols}x{rows} would make the cells of a georeferenced "
            f"{native_size[0]}x{native_size[1]} map non-square"
        )
    starts = _parse_starts(meta.get("starts", []), meta_where, native_size, (cols, rows))
    if not mission.any():
        raise MapError(f"{where}: no mission cells")
    mission = np.array(mission, dtype=bool, order="C")
    mission.flags.writeable = False
    return MissionMap(name=path.stem, mission=mission, georef=georef, starts=starts, source=str(path))


# --- PNG ---------------------------------------------------------------------------------------


def _load_png(path: Path, *, invert: bool, threshold: int) -> np.ndarray:
    where = f"map {path}"
    try:
        with Image.open(path) as image:
            if image.format != "PNG":
                raise MapError(f"{where}: not a PNG file (Pillow reads it as {image.format})")
            image.load()
            grey, opaque = _grey_and_opacity(image)
    except MapError:
        raise
    except FileNotFoundError:
        raise MapError(f"{where}: no such file") from None
    except Image.UnidentifiedImageError:
        raise MapError(f"{where}: not a PNG file, or corrupt") from None
    except Exception as exc:  # noqa: BLE001 - Pillow and its codecs raise many types on bad data
        raise MapError(f"{where}: unreadable PNG ({type(exc).__name__}: {_one_line(exc)})") from None
    dark = grey < threshold
    return (~dark if invert else dark) & opaque


def _grey_and_opacity(image: Image.Image) -> tuple[np.ndarray, np.ndarray]:
    """Grey level 0..255 (float) and opacity (bool) per pixel, whatever the PNG's mode."""
    transparency = image.info.get("transparency")
    if image.mode in _SIXTEEN_BIT_MODES:
        raw = np.asarray(image).astype(np.float64)
        opaque = np.ones(raw.shape, dtype=bool) if not isinstance(transparency, int) else raw != transparency
        return np.clip(raw, 0, 65535) / 257.0, opaque
    if image.mode in ("P", "PA") or transparency is not None or image.mode not in ("1", "L", "LA", "RGB", "RGBA"):
        image = image.convert("RGBA")
    grey_alpha = np.asarray(image.convert("LA"))
    return grey_alpha[..., 0].astype(np.float64), grey_alpha[..., 1] >= _OPAQUE_ALPHA


def _resample_mask(mask: np.ndarray, grid_size: tuple[int, int]) -> np.ndarray:
    """Area-average the mask onto a (cols, rows) grid; a cell is mission when >= half of it is."""
    as_float = Image.fromarray(mask.astype(np.float32), mode="F")
    return np.asarray(as_float.resize(grid_size, Image.Resampling.BOX)) >= 0.5 - 1e-6


# --- PNGs over Pillow's decoding limit: decoded in strips of rows, reduced to the grid as they come

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Pixels decoded at a time: the strip path's working memory is about 40 bytes a pixel of one strip
# (Pillow's strip image and its RGBA/LA conversions, the float grey level, the mask), ~40 MB.
_STRIP_PIXELS = 1 << 20
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples a pixel
# bytes a pixel (the unit the row filters step by) -> the 8-bit colour type with that many
_BYTE_COLOUR_TYPES = {1: 0, 2: 4, 3: 2, 4: 6}


@dataclass(frozen=True)
class _PngHeader:
    """A PNG's IHDR, read without decoding anything."""

    width: int
    height: int
    bit_depth: int
    colour_type: int
    interlaced: bool

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def row_bytes(self) -> int:
        return (self.width * self.bit_depth * _PNG_CHANNELS.get(self.colour_type, 1) + 7) // 8

    @property
    def filter_step_bytes(self) -> int:
        return max(1, self.bit_depth * _PNG_CHANNELS.get(self.colour_type, 1) // 8)


def _png_header(path: Path) -> _PngHeader | None:
    """The IHDR of a PNG file; None when the file is missing or not a PNG (Pillow then says why)."""
    try:
        with path.open("rb") as file:
            head = file.read(33)
    except OSError:
        return None
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height, bit_depth, colour_type, _, _, interlace = struct.unpack(">IIBBBBB", head[16:29])
    return _PngHeader(width, height, bit_depth, colour_type, interlace != 0)


def _over_decoding_limit(header: _PngHeader) -> bool:
    """Over Pillow's decompression-bomb limit (``Image.MAX_IMAGE_PIXELS``; None switches it off)."""
    limit = Image.MAX_IMAGE_PIXELS
    return limit is not None and header.pixels > limit


def _decoding_limit_message(where: str, header: _PngHeader) -> str:
    factor = math.ceil(math.sqrt(header.pixels / 4e6))  # a grid of about 4 M cells or fewer
    example = f"{math.ceil(header.width / factor)}x{math.ceil(header.height / factor)}"
    return (
        f"{where}: {header.width} x {header.height} = {header.pixels / 1e6:.0f} Mpx is over the "
        f"{Image.MAX_IMAGE_PIXELS / 1e6:.1f} Mpx decoding limit (Pillow's decompression-bomb guard); pass "
        f"--grid-size COLSxROWS (e.g. {example}) to downsample while decoding, in strips"
    )


def _load_png_in_strips(
    path: Path, header: _PngHeader, *, invert: bool, threshold: int, grid_size: tuple[int, int]
) -> np.ndarray:
    """The mask of a PNG on a (cols, rows) grid, never holding more than a strip of its pixels.

    The zlib stream is inflated a strip of rows at a time (bounded output, so a bomb stays a
    strip); Pillow's own decoder undoes the row filters (``_unfilter``) and turns each strip into
    an image of the file's own mode, whose mask comes from ``_grey_and_opacity`` as on the whole-
    image path. Each strip's mask is area-averaged onto the grid with the weights of Pillow's BOX
    resize (``_box_weights``), so the result is the whole-image path's (``_resample_mask``) up to
    float rounding, which the 0.5 - 1e-6 threshold absorbs.
    """
    where = f"map {path}"
    if header.interlaced:
        raise MapError(
            f"{where}: an interlaced (Adam7) PNG over the decoding limit cannot be decoded in strips; save it non-interlaced"
        )
    if header.colour_type not in _PNG_CHANNELS or header.filter_step_bytes not in _BYTE_COLOUR_TYPES:
        raise MapError(
            f"{where}: a PNG of colour type {header.colour_type} at {header.bit_depth} bits over the decoding limit "
            "cannot be decoded in strips (16-bit colour is not supported there); save it as 8-bit"
        )
    cols, rows = grid_size
    col_weights = _box_weights(header.width, cols).tocsr()
    row_weights = _box_weights(header.height, rows).tocsr()
    share = np.zeros((rows, cols), dtype=np.float64)  # the mission fraction of each cell
    limit = Image.MAX_IMAGE_PIXELS  # Pillow checks each strip's image too: keep them well under
    strip_rows = max(1, min(_STRIP_PIXELS, limit // 4 if limit else _STRIP_PIXELS) // header.width)
    chunks: dict[bytes, bytes] = {}
    previous = bytes(header.row_bytes)  # the filters see a row of zeros above the first
    y = 0
    try:
        with path.open("rb") as file:
            file.seek(len(_PNG_SIGNATURE))
            for filtered, n in _filtered_strips(file, header, strip_rows, chunks, where):
                raw = _unfilter(filtered, previous, n, header)
                previous = raw[-1].tobytes()
                with _strip_image(raw, header, chunks) as image:
                    grey, opaque = _grey_and_opacity(image)
                dark = grey < threshold
                mask = ((~dark if invert else dark) & opaque).astype(np.float64)
                weights = row_weights[y : y + n]
                if weights.nnz:
                    first, last = int(weights.indices.min()), int(weights.indices.max()) + 1
                    share[first:last] += weights[:, first:last].T @ (mask @ col_weights)
                y += n
    except MapError:
        raise
    except FileNotFoundError:
        raise MapError(f"{where}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - zlib, Pillow and its codecs raise many types on bad data
        raise MapError(f"{where}: unreadable PNG ({type(exc).__name__}: {_one_line(exc)})") from None
    return share >= 0.5 - 1e-6


def _filtered_strips(
    file: Any, header: _PngHeader, strip_rows: int, chunks: dict[bytes, bytes], where: str
) -> Iterator[tuple[bytes, int]]:
    """(filtered scanlines, their count) a strip at a time; PLTE and tRNS are kept in ``chunks``."""
    line = header.row_bytes + 1
    left = header.height
    inflater = zlib.decompressobj()
    pending = bytearray()
    while left:
        head = file.read(8)
        if len(head) < 8:
            raise MapError(f"{where}: truncated PNG ({header.height - left} of {header.height} rows)")
        length, kind = struct.unpack(">I4s", head)
        data, crc = file.read(length), file.read(4)
        if len(data) < length or len(crc) < 4:
            raise MapError(f"{where}: truncated PNG ({header.height - left} of {header.height} rows)")
        if zlib.crc32(kind + data) != struct.unpack(">I", crc)[0]:
            raise MapError(f"{where}: broken PNG (bad CRC in a {kind.decode('latin-1')} chunk)")
        if kind in (b"PLTE", b"tRNS"):
            chunks[kind] = data
        elif kind == b"IEND":
            raise MapError(f"{where}: truncated PNG ({header.height - left} of {header.height} rows)")
        elif kind == b"IDAT":
            while data and left:
                want = min(strip_rows, left) * line
                pending += inflater.decompress(data, want - len(pending))  # bounded: a bomb inflates a strip at a time
                data = inflater.unconsumed_tail
                if len(pending) == want:
                    yield bytes(pending), want // line
                    pending.clear()
                    left -= want // line


def _png_bytes(width: int, height: int, bit_depth: int, colour_type: int, scanlines: bytes, chunks: dict) -> bytes:
    """A PNG file of one IDAT (stored, not compressed) holding ``scanlines`` (filter bytes included)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    extra = b"".join(chunk(kind, chunks[kind]) for kind in (b"PLTE", b"tRNS") if kind in chunks)
    return (
        _PNG_SIGNATURE
        + chunk(b"IHDR", ihdr)
        + extra
        + chunk(b"IDAT", zlib.compress(scanlines, 0))
        + chunk(b"IEND", b"")
    )


def _unfilter(filtered: bytes, previous: bytes, n: int, header: _PngHeader) -> np.ndarray:
    """Raw rows (n, row_bytes) uint8 of ``n`` filtered scanlines under the raw row ``previous``.

    Pillow's decoder undoes the filters: the strip becomes an 8-bit PNG whose pixels are the
    file's bytes, as many a pixel as the filters step by, below ``previous`` stored unfiltered.
    """
    step = header.filter_step_bytes
    scanlines = b"\0" + previous + filtered
    png = _png_bytes(header.row_bytes // step, n + 1, 8, _BYTE_COLOUR_TYPES[step], scanlines, {})
    with Image.open(io.BytesIO(png)) as image:
        image.load()
        return np.asarray(image).reshape(n + 1, header.row_bytes)[1:]


def _strip_image(raw: np.ndarray, header: _PngHeader, chunks: dict) -> Image.Image:
    """The strip of raw rows as an image of the file's own mode, palette and transparency."""
    scanlines = np.concatenate([np.zeros((len(raw), 1), dtype=np.uint8), raw], axis=1).tobytes()
    png = _png_bytes(header.width, len(raw), header.bit_depth, header.colour_type, scanlines, chunks)
    image = Image.open(io.BytesIO(png))
    image.load()
    return image


def _box_weights(size_in: int, size_out: int) -> sparse.coo_array:
    """(size_in, size_out) weights of Pillow's BOX resize along one axis (Resample.c's
    precompute_coeffs): output i averages the inputs whose centre lies in its footprint."""
    scale = size_in / size_out
    filter_scale = max(scale, 1.0)
    support = 0.5 * filter_scale
    out = np.arange(size_out)
    centre = (out + 0.5) * scale
    lo = np.maximum((centre - support + 0.5).astype(np.int64), 0)
    hi = np.minimum((centre + support + 0.5).astype(np.int64), size_in)
    counts = np.maximum(hi - lo, 0)
    out_index = np.repeat(out, counts)
    in_index = lo[out_index] + np.arange(len(out_index)) - np.repeat(np.cumsum(counts) - counts, counts)
    arg = (in_index - centre[out_index] + 0.5) * (1.0 / filter_scale)
    keep = (arg > -0.5) & (arg <= 0.5)
    in_index, out_index = in_index[keep], out_index[keep]
    per_output = np.bincount(out_index, minlength=size_out)
    weights = 1.0 / per_output[out_index]
    return sparse.coo_array((weights, (in_index, out_index)), shape=(size_in, size_out))


def _read_sidecar(png_path: Path) -> tuple[dict, str]:
    for suffix in _YAML_SUFFIXES:
        sidecar = png_path.with_suffix(suffix)
        if sidecar.is_file():
            where = f"georeference {sidecar}"
            meta = _read_yaml(sidecar, where)
            _check_keys(meta, _SIDECAR_KEYS, set(), where)
            return meta, where
    return {}, f"map {png_path}"


# --- shape maps --------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Circle:
    centre_x: float
    centre_y: float
    radius: float


def _parse_region(region: Any, where: str) -> _Circle | shapely.Geometry:
    if not isinstance(region, dict):
        raise MapError(f"{where}: region must be a mapping with a 'type', not {_kind(region)}")
    if "type" not in region:
        raise MapError(f"{where}: region has no 'type'")
    kind = region["type"]
    kind = _REGION_ALIASES.get(kind, kind) if isinstance(kind, str) else kind
    if kind not in _REGION_KEYS:
        known = ", ".join(sorted([*_REGION_KEYS, *_REGION_ALIASES]))
        raise MapError(f"{where}: region type {region.get('type')!r} is unknown (known: {known})")
    required, optional = _REGION_KEYS[kind]
    here = f"{where}: region ({region['type']})"
    _check_keys({k: v for k, v in region.items() if k != "type"}, required | optional, required, here)
    if kind == "circle":
        centre_x, centre_y = _point(region["centre"], f"{here} centre")
        radius = _number(region["radius"], f"{here} radius")
        if radius <= 0:
            raise MapError(f"{here} radius {radius} must be > 0")
        return _Circle(centre_x, centre_y, radius)
    if kind == "rectangle":
        min_x, min_y = _point(region["min"], f"{here} min")
        max_x, max_y = _point(region["max"], f"{here} max")
        if not (max_x > min_x and max_y > min_y):
            raise MapError(f"{here}: max {[max_x, max_y]} must exceed min {[min_x, min_y]} in both x and y")
        return shapely.box(min_x, min_y, max_x, max_y)
    if kind == "polygon":
        geometry = _polygon(region, here)
    else:
        polygons = region["polygons"]
        if not isinstance(polygons, list) or not polygons:
            raise MapError(f"{here} polygons must be a non-empty list of {{points, holes}}")
        parts = []
        for i, part in enumerate(polygons):
            part_where = f"{here} polygons[{i}]"
            if not isinstance(part, dict):
                raise MapError(f"{part_where} must be a mapping with points (and holes), not {_kind(part)}")
            _check_keys(part, {"points", "holes"}, {"points"}, part_where)
            parts.append(_polygon(part, part_where))
        geometry = shapely.MultiPolygon(parts)
    if not geometry.is_valid:
        raise MapError(f"{here} is not a valid shape ({shapely.is_valid_reason(geometry)})")
    return geometry


def _polygon(spec: dict, where: str) -> shapely.Polygon:
    shell = _ring(spec["points"], f"{where} points")
    holes = spec.get("holes", [])
    if not isinstance(holes, list):
        raise MapError(f"{where} holes must be a list of point lists, not {_kind(holes)}")
    return shapely.Polygon(shell, [_ring(hole, f"{where} holes[{i}]") for i, hole in enumerate(holes)])


def _ring(points: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(points, list) or len(points) < 3:
        raise MapError(f"{where} must be a list of at least 3 [x, y] points")
    return [_point(p, f"{where}[{i}]") for i, p in enumerate(points)]


def _rasterise(region: _Circle | shapely.Geometry, native_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """Mission where a cell centre, in the native grid's units, is strictly inside the region."""
    (native_cols, native_rows), (cols, rows) = native_size, size
    x = (np.arange(cols) + 0.5) * (native_cols / cols)
    y = (np.arange(rows) + 0.5) * (native_rows / rows)
    xx, yy = np.meshgrid(x, y)
    if isinstance(region, _Circle):
        return (xx - region.centre_x) ** 2 + (yy - region.centre_y) ** 2 < region.radius**2
    return shapely.contains_xy(region, xx, yy)


# --- georeference and starts -------------------------------------------------------------------


def _parse_georef(meta: dict, where: str, *, cell_scale: float) -> Georef | None:
    try:
        return georef_from_mapping(meta, cell_scale=cell_scale)
    except GeorefError as exc:
        raise MapError(f"{where}: {exc}") from None


def _parse_starts(starts: Any, where: str, native_size: tuple[int, int], size: tuple[int, int]) -> tuple[Start, ...]:
    if not isinstance(starts, list):
        raise MapError(f"{where}: starts must be a list of {{cell: [col, row], heading: ...}}, not {_kind(starts)}")
    (native_cols, native_rows), (cols, rows) = native_size, size
    parsed = []
    for i, start in enumerate(starts):
        here = f"{where}: starts[{i}]"
        if not isinstance(start, dict):
            raise MapError(f"{here} must be a mapping {{cell: [col, row], heading: ...}}, not {_kind(start)}")
        _check_keys(start, {"cell", "heading"}, {"cell", "heading"}, here)
        cell = start["cell"]
        if (
            not isinstance(cell, list)
            or len(cell) != 2
            or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in cell)
        ):
            raise MapError(f"{here} cell must be [col, row] integers, not {cell!r}")
        col, row = cell
        if not (0 <= col < native_cols and 0 <= row < native_rows):
            raise MapError(f"{here} cell {cell} is outside the {native_cols}x{native_rows} raster")
        try:
            heading = parse_heading(start["heading"])
        except ValueError as exc:
            raise MapError(f"{here}: {exc}") from None
        col = math.floor((col + 0.5) * cols / native_cols)
        row = math.floor((row + 0.5) * rows / native_rows)
        parsed.append(Start(col, row, heading))
    return tuple(parsed)


def _border_cells(cols: int, rows: int) -> list[tuple[int, int]]:
    """The raster's border cells once each, clockwise from the NW corner."""
    ring = [(c, 0) for c in range(cols)]
    ring += [(cols - 1, r) for r in range(1, rows)]
    ring += [(c, rows - 1) for c in range(cols - 2, -1, -1)]
    ring += [(0, r) for r in range(rows - 2, 0, -1)]
    return list(dict.fromkeys(ring))


def _inward_heading(col: int, row: int, cols: int, rows: int) -> int:
    """Diagonal inward at a corner, straight inward on an edge (E on a 1x1 raster)."""
    return heading_of_step((col == 0) - (col == cols - 1), (row == rows - 1) - (row == 0))


# --- YAML and value checks ---------------------------------------------------------------------


def _read_yaml(path: Path, where: str | None = None) -> dict:
    where = where or f"map {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MapError(f"{where}: no such file") from None
    except UnicodeDecodeError:
        raise MapError(f"{where}: not UTF-8 text, so not a YAML map") from None
    except OSError as exc:
        raise MapError(f"{where}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    try:
        data = yaml.safe_load(text)
    except RecursionError:  # PyYAML recurses once per nesting level: [[[[...]]]] thousands deep
        raise MapError(f"{where}: YAML nested too deeply") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise MapError(f"{where}: bad YAML{at}: {_one_line(problem)}") from None
    if not isinstance(data, dict):
        raise MapError(f"{where}: must be a YAML mapping of keys, not {_kind(data)}")
    return data


def _check_keys(
    data: dict, allowed: set | frozenset, required: set, where: str, sidecar_hint: Path | None = None
) -> None:
    unknown = sorted(str(key) for key in data if key not in allowed)
    if unknown:
        raise MapError(f"{where}: unknown key {', '.join(map(repr, unknown))} (known: {', '.join(sorted(allowed))})")
    missing = sorted(key for key in required if key not in data)
    if missing:
        hint = ""
        if sidecar_hint is not None and sidecar_hint.with_suffix(".png").is_file():
            hint = f" (it looks like the georeference of {sidecar_hint.with_suffix('.png').name}: load that)"
        raise MapError(f"{where}: missing key {', '.join(map(repr, missing))}{hint}")


def _grid_size(value: Any, where: str, *, capped: bool = True) -> tuple[int, int]:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 2
        or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v > 0 for v in value)
    ):
        raise MapError(f"{where} must be [cols, rows], two positive integers, not {value!r}")
    cols, rows = int(value[0]), int(value[1])
    if capped and cols * rows > MAX_GRID_CELLS:
        raise MapError(f"{where} {cols}x{rows} is too large (at most {MAX_GRID_CELLS:,} cells)")
    return cols, rows


def _number(value: Any, where: str) -> float:
    try:
        finite = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    except OverflowError:  # an integer beyond any float (YAML reads 400 digits as an int)
        finite = False
    if not finite:
        raise MapError(f"{where} must be a finite number, not {_short(value)}")
    return float(value)


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value) if not isinstance(value, int) or value.bit_length() < 4000 else "a huge integer"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _point(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise MapError(f"{where} must be [x, y], not {value!r}")
    return _number(value[0], where), _number(value[1], where)


def _kind(value: Any) -> str:
    return "nothing" if value is None else type(value).__name__


def _one_line(value: Any) -> str:
    return " ".join(str(value).split())
