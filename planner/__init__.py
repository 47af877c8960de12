"""DECSMU mission planner: maps, the pure planning core, the offline runner, the benchmark and the serve daemon."""
