# planner serve / run with the guided fitness (the default before 2026-12-18: the paper's Eq. 19 plus
# a frontier attraction); every other key the default.
fitness: guided
