# Mallorca: GLOBE 30-arc-second land mask, 100 x 100 cells of 1120 m (python -m planner.gen_islands).
north_west_corner_lat_deg: 40.109869
north_west_corner_lon_deg: 2.235261
cell_size_m: 1120
altitude_m: 120.0
# 2995 mission cells. Default starts: the raster's four corners, each heading into the map.
starts:
  - {cell: [0, 0], heading: SE}
  - {cell: [99, 0], heading: SW}
  - {cell: [99, 99], heading: NW}
  - {cell: [0, 99], heading: NE}
