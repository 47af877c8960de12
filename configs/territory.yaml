# planner serve / run with the territory fitness (planner/core/fitness/territory.py); every other key the default.
fitness: territory
