# planner serve / run with the territory fitness (planner/core/territory.py); every other key the default.
fitness: territory
