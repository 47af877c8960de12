"""Fitness of candidate paths, one module per mode (`paper`, `guided`, `territory`) and what they
share (`base`: the plan context and feasibility). The names the core and the tests use:"""

from planner.core.fitness.base import INFEASIBLE_PENALTY, PlanContext, score_paths
from planner.core.fitness.paper import paper_fitness, r1_normaliser

__all__ = ["INFEASIBLE_PENALTY", "PlanContext", "paper_fitness", "r1_normaliser", "score_paths"]
