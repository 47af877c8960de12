# Malta, Gozo and Comino: GLOBE 30-arc-second land mask, 100 x 100 cells of 420 m.
north_west_corner_lat_deg: 36.118645
north_west_corner_lon_deg: 14.137028
cell_size_m: 420.0
altitude_m: 120.0
# Default starts: the raster's four corners, each heading into the map.
starts:
  - {cell: [0, 0], heading: SE}
  - {cell: [99, 0], heading: SW}
  - {cell: [99, 99], heading: NW}
  - {cell: [0, 99], heading: NE}
