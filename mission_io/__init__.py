"""MAVLink I/O shared by planner and vehicles: georeference, missions, the mission protocol, MCAP recording."""
