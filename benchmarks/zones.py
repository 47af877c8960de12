"""No-fly zones in the closed loop: `planner serve` on an area map with zones, and the closest any
reported position came to each zone (geodesic metres from the zone's boundary; negative: inside).

    python -m benchmarks.zones [--map maps/example-area.geojson] [--cell-m 200] [--stages 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import shapely
import shapely.ops
from pyproj import Geod

from benchmarks.common import bench_main, machine
from mission_io.logs import iter_log
from planner.core.maps import load_map
from planner.errors import PlannerError

__all__ = ["closest_approach_m", "main"]

GEOD = Geod(ellps="WGS84")


def closest_approach_m(zone_lonlat: shapely.Geometry, positions_lonlat: list[tuple[float, float]]) -> float:
    """The least geodesic distance from `zone_lonlat`'s boundary to any position outside it; the
    most negative depth when one is inside (metres)."""
    boundary = zone_lonlat.boundary
    best = float("inf")
    for lon, lat in positions_lonlat:
        point = shapely.Point(lon, lat)
        near = shapely.ops.nearest_points(boundary, point)[0]
        distance = GEOD.inv(lon, lat, near.x, near.y)[2]
        best = min(best, -distance if zone_lonlat.contains(point) else distance)
    return best


def zones_main(args: argparse.Namespace) -> int:
    mission_map = load_map(args.map, cell_m=args.cell_m)
    zones = list(getattr(mission_map, "zones_lonlat", None) or [])
    if not zones:
        raise PlannerError(f"map {args.map}: no no-fly zone to measure")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "zones.mcap"
        command = [sys.executable, "-m", "planner", "serve", "--map", str(args.map), "--cell-m", str(args.cell_m)]
        command += ["--stages", str(args.stages), "--seed", str(args.seed), "--fence", "--log", str(log), "-q"]
        started = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True)
        wall_s = time.perf_counter() - started
        if done.returncode:
            raise PlannerError(f"planner serve failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
        positions = [
            (m.data["lon"] / 1e7, m.data["lat"] / 1e7)
            for m in iter_log(log)
            if m.topic.endswith("/GLOBAL_POSITION_INT") and m.data.get("_direction") == "rx" and m.data["lat"]
        ]
    print(
        f"zones: {machine()}; {time.strftime('%Y-%m-%d')}; map {args.map} at {args.cell_m:g} m cells, "
        f"{mission_map.n_mission_cells} mission cells, {mission_map.n_forbidden_cells} no-fly cells; "
        f"serve {args.stages} stages, seed {args.seed}, wall {wall_s:.0f} s, {len(positions)} positions"
    )
    print("\n| zone | area km² | closest reported position, m from its edge |\n|---|---|---|")
    for i, zone in enumerate(zones, 1):
        area_km2 = abs(GEOD.geometry_area_perimeter(zone)[0]) / 1e6
        print(f"| {i} | {area_km2:.2f} | {closest_approach_m(zone, positions):.0f} |")
    print(json.dumps({"positions": len(positions), "wall_s": round(wall_s, 1)}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.zones", description="no-fly zones in planner serve")
    p.add_argument("--map", default="maps/example-area.geojson", help="an area map with zones")
    p.add_argument("--cell-m", type=float, default=200.0, help="cell side, m (default 200)")
    p.add_argument("--stages", type=int, default=40, help="stages (default 40)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    return p


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser(), zones_main, argv)


if __name__ == "__main__":
    sys.exit(main())
