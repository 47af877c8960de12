# Oahu, Hawaii: GLOBE 30-arc-second land mask, 100 x 100 cells of 800 m.
north_west_corner_lat_deg: 21.829324
north_west_corner_lon_deg: -158.366117
cell_size_m: 800.0
altitude_m: 120.0
# Default starts: the raster's four corners, each heading into the map.
starts:
  - {cell: [0, 0], heading: SE}
  - {cell: [99, 0], heading: SW}
  - {cell: [99, 99], heading: NW}
  - {cell: [0, 99], heading: NE}
