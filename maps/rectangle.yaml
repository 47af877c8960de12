# Canonical rectangle: cols 15-84, rows 20-79 -> 4,200 mission cells.
# Shape map in grid units (x east, y south, origin at the north-west corner); format: planner/maps.py.
grid_size_cells: [100, 100]
region: {type: rectangle, min: [15, 20], max: [85, 80]}
# Georeference: an arbitrary place (not a surveyed or cleared flying site), only so that the
# serve daemon and the simulated vehicles can fly the map: a 20 km square of 200 m cells (large enough that a
# 25 m/s fixed-wing turning at 45 deg/s follows a 45-degree turn within one cell).
north_west_corner_lat_deg: 47.0
north_west_corner_lon_deg: 8.0
cell_size_m: 200.0
altitude_m: 120.0
# Paper-protocol starts (the paper's Fig. 8): UAV1-3 inside the region, UAV4 outside.
starts:
  - {cell: [30, 30], heading: E}
  - {cell: [70, 30], heading: S}
  - {cell: [70, 70], heading: W}
  - {cell: [3, 96], heading: NE}
