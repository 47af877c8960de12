"""How planner.config.TerritoryWeights was tuned: `python -m tools.tune_territory [--random N] [--local N]`.

Objective: the mean over the tuning maps (issue 11's five and maps/generated's TUNING three) of
stages to 99 % / the goal, the goal being issue 11's figure for its maps and three quarters of
guided's stages (measured here first) for the generated ones; 250 when 99 % never comes within
200 stages. With --orderings K each map's figure is the mean over its first K orders of the
start list (the same start cells, another planning order: benchmarks.territory --orderings;
the rolls of the list come first), so a weight is judged by more than one chaotic run. With
--require-goals a point that misses one of issue 11's goals in its order-0 runs is never the
best. --loop served runs the objective on planner.serve.served (serve's asynchronous loop); the goals
are still checked on the offline loop's order-0 runs, as the issue states them. The search:
first the defaults and the --start points, then N random points of SPACE (seeded), then either the coordinate search from the best (each key through its values, keeping
any change that lowers the objective) or, with --local N, N seeded perturbations of the best (one to three keys: a continuous weight times exp(N(0, 0.2)),
a discrete one a value of SPACE), keeping any that lowers it. The held-out maps
(gen_islands.HELD_OUT) are never run.

The defaults came out of `--random 20` and the coordinate search (2026-12-16; the neighbour
weight and own-territory switches were added after it, at their neutral values, and the edge
guard, the end-game assignment and the balanced territories later still: the search runs with
the guard on and the other two off, as the defaults have them). The weights called C in
docs/archive/tuning.md came out of `--orderings 4 --random 0 --local 60` started from the
defaults and the two best points of a Malta-first random screen (2026-12-21). They meet issue
11's goals offline but are not the defaults: they reach 99 % later in `planner serve` on every
goal map. Every task sets every key of SPACE.
"""

from __future__ import annotations

import argparse
import json
import math
import random
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict

from benchmarks.territory import _one
from planner.config import TerritoryWeights
from tools.gen_islands import OUT_DIR, TUNING

ISSUE_GOALS = {"circle": 63, "rectangle": 62, "nonconvex": 67, "island": 41, "malta": 29}
SPACE = {
    "neighbour_weight": [0.1, 0.3, 0.6, 0.8, 1.0],
    "enclosure": [0.5, 1.0, 2.0, 4.0, 6.0, 8.0],
    "turn_cost": [0.005, 0.02, 0.05, 0.1],
    "look_ahead": [0.0, 0.1, 0.25, 0.5, 1.0],
    "look_box_cells": [5, 7, 9, 11],
    "look_ahead_cells": [1, 2, 3, 4],
    "attraction": [0.3, 1.0, 3.0],
    "edge_ahead_cells": [2, 3, 4],
}
CONTINUOUS = ("enclosure", "turn_cost", "look_ahead", "attraction")


def _to99(
    pool: ProcessPoolExecutor, maps: list[str], fitness: str, params: dict, orderings: int, loop: str = "offline"
) -> tuple[dict[str, float], dict[str, int]]:
    """Per map: the mean stages to 99 % over the orders, and those of order 0 (the runs as given)."""
    tasks = [(m, fitness, 200, 0, params, 1, "map", {}, order, loop) for m in maps for order in range(orderings)]
    got = [row["to99"] or 250 for row in pool.map(_one, tasks)]
    mean = {m: sum(got[i * orderings : (i + 1) * orderings]) / orderings for i, m in enumerate(maps)}
    return mean, {m: got[i * orderings] for i, m in enumerate(maps)}


def _perturb(rnd: random.Random, params: dict) -> dict:
    out = dict(params)
    for key in rnd.sample(sorted(SPACE), rnd.choice([1, 2, 2, 3])):
        if key in CONTINUOUS and out[key] > 0.0:
            out[key] = round(out[key] * math.exp(rnd.gauss(0.0, 0.2)), 4)
        else:
            out[key] = rnd.choice(SPACE[key])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.tune_territory", description=__doc__.splitlines()[0])
    p.add_argument("--random", type=int, default=20, help="random points before the local search (default 20)")
    p.add_argument("--local", type=int, default=0, help="N > 0: N perturbations of the best, not the coordinate search")
    p.add_argument(
        "--orderings", type=int, default=1, help="runs per map, in that many orders of the starts (default 1)"
    )
    p.add_argument("--start", action="append", default=[], help="a JSON point of SPACE to start from (repeatable)")
    p.add_argument(
        "--require-goals",
        action="store_true",
        help="a point missing one of issue 11's goals in its order-0 runs (the runs as given) is never the best",
    )
    p.add_argument(
        "--loop",
        choices=("offline", "served"),
        default="offline",
        help="the loop the objective runs (benchmarks.territory --loop; the goals and guided's figures stay offline)",
    )
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    maps = list(ISSUE_GOALS) + [str(OUT_DIR / f"{n}.png") for n in TUNING]
    rnd = random.Random(args.seed)
    defaults = {k: v for k, v in asdict(TerritoryWeights()).items() if k in SPACE}
    with ProcessPoolExecutor(args.jobs) as pool:
        guided = _to99(pool, maps, "guided", {}, 1)[1]
        goals = {m: ISSUE_GOALS.get(m, int(0.75 * guided[m])) for m in maps}

        def score(params: dict) -> float:
            got, first = _to99(pool, maps, "territory", params, args.orderings, args.loop)
            value = sum(got[m] / goals[m] for m in maps) / len(maps)
            if args.loop != "offline":  # the goals are the offline loop's (issue 11): its order-0 runs
                first = _to99(pool, list(ISSUE_GOALS), "territory", params, 1)[1]
            met = all(first[m] <= goal for m, goal in ISSUE_GOALS.items())
            row = {"objective": round(value, 4), "goals_met": met, "params": params}
            print(json.dumps({**row, "to99": list(got.values()), "order0": list(first.values())}), flush=True)
            return value if met or not args.require_goals else value + 1.0

        starts = [defaults] + [dict(defaults, **json.loads(s)) for s in args.start]
        best_value, best = min(((score(s), s) for s in starts), key=lambda x: x[0])
        for _ in range(args.random):
            params = {k: rnd.choice(v) for k, v in SPACE.items()}
            value = score(params)
            if value < best_value:
                best, best_value = params, value
        if args.local:
            for _ in range(args.local):
                params = _perturb(rnd, best)
                value = score(params)
                if value < best_value:
                    best, best_value = params, value
        else:
            for key, values in SPACE.items():
                for v in values:
                    if v != best[key]:
                        params = dict(best, **{key: v})
                        value = score(params)
                        if value < best_value:
                            best, best_value = params, value
    print("best", json.dumps(best), round(best_value, 4))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
