# Rhodes: GLOBE 30-arc-second land mask, 100 x 100 cells of 710 m (python -m planner.gen_islands).
north_west_corner_lat_deg: 36.488009
north_west_corner_lon_deg: 27.571653
cell_size_m: 710
altitude_m: 120.0
# 2829 mission cells. Default starts: the raster's four corners, each heading into the map.
starts:
  - {cell: [0, 0], heading: SE}
  - {cell: [99, 0], heading: SW}
  - {cell: [99, 99], heading: NW}
  - {cell: [0, 99], heading: NE}
