# planner serve / run with the territory fitness (planner/territory.py); every other key the default.
fitness: territory
