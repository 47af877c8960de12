"""Vehicles started "elsewhere" (not by serve), as a user would start them by hand."""

from decsmu_base.headings import heading_to_compass_deg
from planner.serve.daemon import resolve_speedup
from sim_vehicle.launch import spawn_vehicle

# vehicles started by hand, as a user would: cell-sized acceptance, serve's turn rate, sparse positions
HAND_STARTED_ARGS = ["--acceptance-radius-m", "70", "--max-turn-rate-deg-s", "45", "--position-rate-hz", "0.6"]


def start_vehicles(mission_map, cfg, n, extra=(), sysid0=1):
    """Vehicles started "elsewhere" (not by serve), SITL-like: OS-assigned ports, waiting for a GCS."""
    speedup = resolve_speedup(cfg, mission_map.georef.cell_size_m)
    vehicles = []
    for i, start in enumerate(mission_map.default_starts(n)):
        lat, lon = mission_map.georef.cell_to_latlon(start.col, start.row)
        vehicles.append(
            spawn_vehicle(
                sysid=sysid0 + i,
                lat_deg=lat,
                lon_deg=lon,
                heading_deg=heading_to_compass_deg(start.heading),
                speedup=speedup,
                extra_args=[*HAND_STARTED_ARGS, "--wait-for-gcs", *extra],
            )
        )
    return vehicles, speedup
