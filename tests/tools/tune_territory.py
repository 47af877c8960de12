"""How planner.territory.TerritoryWeights was tuned: `python -m tests.tools.tune_territory [--random N]`.

Objective: the mean over the tuning maps (issue 11's five and maps/generated's TUNING three) of
stages to 99 % / the goal, the goal being issue 11's figure for its maps and three quarters of
guided's stages (measured here first) for the generated ones; 250 when 99 % never comes within
200 stages. First N random points of SPACE (seeded), then a coordinate search from the best:
each key through its values, keeping any change that lowers the objective. The held-out maps
(gen_islands.HELD_OUT) are never run. The defaults came out of this search (2026-12-16; the
neighbour weight and own-territory switches were added after it, at their neutral values, and
the edge guard, the end-game assignment and the balanced territories later still: the search
runs with the guard on and the other two off, as the defaults have them). Every task sets every
key of SPACE, so the override leak bench_territory._one had until the edge guard's revision did
not touch this search.
"""

from __future__ import annotations

import argparse
import json
import random
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict

from planner.bench_territory import _one
from planner.gen_islands import OUT_DIR, TUNING
from planner.territory import TERRITORY

ISSUE_GOALS = {"circle": 63, "rectangle": 62, "nonconvex": 67, "island": 41, "malta": 29}
SPACE = {
    "neighbour_weight": [0.1, 0.3, 0.6, 0.8, 1.0],
    "enclosure": [0.5, 1.0, 2.0, 4.0, 6.0, 8.0],
    "turn_cost": [0.005, 0.02, 0.05, 0.1],
    "look_ahead": [0.0, 0.1, 0.25, 0.5, 1.0],
    "look_box_cells": [5, 7, 9],
    "look_ahead_cells": [1, 2, 3, 4],
    "attraction": [0.3, 1.0, 3.0],
}


def _to99(pool: ProcessPoolExecutor, maps: list[str], fitness: str, params: dict) -> dict[str, int]:
    rows = pool.map(_one, [(m, fitness, 200, 0, params, 1, "map", {}) for m in maps])
    return {m: (row["to99"] or 250) for m, row in zip(maps, rows)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.tools.tune_territory", description=__doc__.splitlines()[0])
    p.add_argument("--random", type=int, default=20, help="random points before the coordinate search (default 20)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    maps = list(ISSUE_GOALS) + [str(OUT_DIR / f"{n}.png") for n in TUNING]
    rnd = random.Random(args.seed)
    with ProcessPoolExecutor(args.jobs) as pool:
        guided = _to99(pool, maps, "guided", {})
        goals = {m: ISSUE_GOALS.get(m, int(0.75 * guided[m])) for m in maps}

        def score(params: dict) -> float:
            got = _to99(pool, maps, "territory", params)
            value = sum(got[m] / goals[m] for m in maps) / len(maps)
            print(json.dumps({"objective": round(value, 4), "params": params, "to99": list(got.values())}), flush=True)
            return value

        start = {k: v for k, v in asdict(TERRITORY).items() if k in SPACE}
        best, best_value = start, score(start)
        for _ in range(args.random):
            params = {k: rnd.choice(v) for k, v in SPACE.items()}
            value = score(params)
            if value < best_value:
                best, best_value = params, value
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
