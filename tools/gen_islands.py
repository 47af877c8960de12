"""`python -m tools.gen_islands`: real island maps for held-out tests, from the GLOBE land mask.

The recipe of the island maps (maps/island.png, maps/malta.png): the GLOBE 30-arc-second global land
mask (the `global-land-mask` package) sampled at the centre of each cell of a 100 x 100 raster of
square cells (sampled through decsmu_base.georef.Georef, the one georeference), land black (0, mission), sea
white (255); a YAML sidecar with the north-west corner, the cell size and the four corner starts
(each heading into the map, as maps/island.yaml).

Each island is given by a search window (lat / lon box). The land inside the window fixes the
raster: its bounding box, centred, spans FILL_CELLS cells along its longer side (cell size rounded
to 10 m). Output: maps/generated/<name>.png and <name>.yaml (a few hundred bytes each).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from decsmu_base.georef import EARTH_RADIUS_M, Georef

__all__ = ["ISLANDS", "TUNING", "HELD_OUT", "main", "rasterise"]

GRID_CELLS = 100
FILL_CELLS = 90
OUT_DIR = Path(__file__).resolve().parent.parent / "maps" / "generated"

# name: (south, north, west, east) search window in degrees.
ISLANDS: dict[str, tuple[float, float, float, float]] = {
    "tenerife": (27.95, 28.65, -17.0, -16.05),
    "mallorca": (39.2, 40.0, 2.3, 3.5),
    "corfu": (39.35, 39.85, 19.6, 20.15),
    "gran_canaria": (27.7, 28.2, -15.9, -15.3),
    "rhodes": (35.85, 36.5, 27.65, 28.3),
    "isle_of_wight": (50.55, 50.8, -1.62, -1.05),
}
TUNING = ("tenerife", "mallorca", "corfu")
HELD_OUT = ("gran_canaria", "rhodes", "isle_of_wight")


def _is_land(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    from global_land_mask import globe  # optional dependency (the `maps` extra)

    return globe.is_land(lat, lon)


def rasterise(window: tuple[float, float, float, float]) -> tuple[np.ndarray, Georef]:
    """(mission (100, 100) bool, georeference) for the land inside `window`."""
    south, north, west, east = window
    lat = np.arange(south, north, 1.0 / 240.0)  # the mask's own 30 arc-second spacing, halved
    lon = np.arange(west, east, 1.0 / 240.0)
    land = _is_land(*(a.ravel() for a in np.meshgrid(lat, lon, indexing="ij"))).reshape(len(lat), len(lon))
    rows, cols = np.nonzero(land)
    lat0, lat1 = lat[rows.min()], lat[rows.max()]
    lon0, lon1 = lon[cols.min()], lon[cols.max()]
    m_per_deg_lat = EARTH_RADIUS_M * math.pi / 180.0
    mid_lat = 0.5 * (lat0 + lat1)
    height_m = (lat1 - lat0) * m_per_deg_lat
    width_m = (lon1 - lon0) * m_per_deg_lat * math.cos(math.radians(mid_lat))
    cell_m = 10.0 * math.ceil(max(height_m, width_m) / FILL_CELLS / 10.0)
    half_m = 0.5 * GRID_CELLS * cell_m
    nw_lat = mid_lat + half_m / m_per_deg_lat
    mid_lon = 0.5 * (lon0 + lon1)
    nw_lon = mid_lon - half_m / (m_per_deg_lat * math.cos(math.radians(nw_lat)))
    georef = Georef(round(nw_lat, 6), round(nw_lon, 6), cell_m)
    r, c = np.mgrid[0:GRID_CELLS, 0:GRID_CELLS]
    ll = np.array([georef.cell_to_latlon(int(cc), int(rr)) for cc, rr in zip(c.ravel(), r.ravel())])
    mission = _is_land(ll[:, 0], ll[:, 1]).reshape(GRID_CELLS, GRID_CELLS)
    return mission, georef


_YAML = """# {title}: GLOBE 30-arc-second land mask, {n} x {n} cells of {cell:g} m (python -m tools.gen_islands).
north_west_corner_lat_deg: {lat}
north_west_corner_lon_deg: {lon}
cell_size_m: {cell:g}
altitude_m: 120.0
# {cells} mission cells. Default starts: the raster's four corners, each heading into the map.
starts:
  - {{cell: [0, 0], heading: SE}}
  - {{cell: [{last}, 0], heading: SW}}
  - {{cell: [{last}, {last}], heading: NW}}
  - {{cell: [0, {last}], heading: NE}}
"""


def main(argv: list[str] | None = None) -> int:
    from PIL import Image

    p = argparse.ArgumentParser(prog="python -m tools.gen_islands", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=OUT_DIR, help=f"output folder (default {OUT_DIR})")
    p.add_argument("names", nargs="*", default=list(ISLANDS), help="islands (default all)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.names:
        mission, georef = rasterise(ISLANDS[name])
        Image.fromarray(np.where(mission, 0, 255).astype(np.uint8)).convert("1").save(
            args.out / f"{name}.png", optimize=True
        )
        (args.out / f"{name}.yaml").write_text(
            _YAML.format(
                title=name.replace("_", " ").title(),
                n=GRID_CELLS,
                cell=georef.cell_size_m,
                lat=georef.north_west_corner_lat_deg,
                lon=georef.north_west_corner_lon_deg,
                cells=int(mission.sum()),
                last=GRID_CELLS - 1,
            ),
            encoding="utf-8",
        )
        print(f"{name}: {int(mission.sum())} mission cells, {georef.cell_size_m:g} m cells -> {args.out / name}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
