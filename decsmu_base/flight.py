"""Flight defaults shared by a hand-started `sim_vehicle` and `planner serve`'s own vehicles.

This module imports nothing, so `planner.config` reads it without pulling in the vehicle (and
sim_vehicle never imports planner). A hand-started vehicle with ``--map-georef`` takes
ACCEPTANCE_RADIUS_CELLS x the map's cell size as its acceptance radius, as serve's do.
"""

AIRSPEED_M_S = 25.0
MAX_TURN_RATE_DEG_S = 45.0
ACCEPTANCE_RADIUS_CELLS = 0.35  # a waypoint is reached within this fraction of a cell
# Each telemetry stream (GLOBAL_POSITION_INT, ATTITUDE) is sent at most this often per WALL second,
# whatever the speed-up: serve's own vehicles need 5 positions per cell at 50 ms of wall time per cell.
MAX_TELEMETRY_WALL_HZ = 100.0
