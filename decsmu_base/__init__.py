"""What planner, sim_vehicle and mission_io share, and import nothing of each other for.

- `georef`: grid cell <-> WGS84 latitude/longitude (one conversion for planner, vehicles and replay);
- `headings`: the eight grid headings and their compass bearings;
- `flight`: the flight defaults a hand-started vehicle and serve's own vehicles both use;
- `signals`: stop signals that wait for a write to finish (a log record is never cut in half);
- `text`: words for messages (plurals).
"""
