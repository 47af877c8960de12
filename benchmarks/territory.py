"""`python -m benchmarks.territory`: stages to 95 / 99 / 99.9 % coverage, guided vs territory.

Each map is run offline (planner.study.offline.run_offline) with the default config (4 UAVs, H = 7,
exact optimiser, cd = 20, sd = 1.5), seed 0, a budget of --stages stages, once per fitness; the
canonical maps start from the starts in their files, the islands from the corners (as
benchmarks.bench does). Prints a Markdown table: the lane yardstick to 99 % (baselines.lower_bound_stages)
and the same with the flight from the starts to the mission counted (baselines.travel_bound_stages),
stages to 95 / 99 / 99.9 %, coverage after 50 and
100 stages, turns per UAV (mean), the UAV-stages flown on the least-violating path because none
was feasible (the core's fallback) and those of them flown out of the flyable area, the (step,
pair) closer than sd in the paths flown, and the median planning time per stage (ms, all UAVs), over the
stages up to 99 % and over all stages (once all is searched a stage is mostly the sd and edge
checks of UAVs with nothing to do; with
--repeat N the least of N runs' medians, and --jobs 1 runs every map's fitnesses one after the
other in one process, so their times compare). --params '{"enclosure": 0}' overrides
planner.config.TerritoryWeights (the ablations of docs/archive/tuning.md), --planner
'{"comm_distance_cells": 1000}' the PlannerConfig.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.efficiency import sd_conflicts, stages_to
from planner.catalogue import resolve_map
from planner.config import ConfigError, PlannerConfig, TerritoryWeights
from planner.core.baselines import lower_bound_stages, travel_bound_stages
from planner.core.maps import load_map
from planner.serve.served import served_run
from planner.study.offline import run_offline
from tools.gen_islands import HELD_OUT, TUNING

__all__ = ["main", "off_area_stages"]

GOAL_MAPS = ("circle", "rectangle", "nonconvex", "island", "malta")  # issue 11's maps (tuned on)
GENERATED = Path(__file__).resolve().parent.parent / "maps" / "generated"
DEFAULT_MAPS = GOAL_MAPS + tuple(str(GENERATED / f"{n}.png") for n in TUNING + HELD_OUT)


def _map_set(name: str) -> str:
    stem = Path(name).stem
    if stem in HELD_OUT:
        return "held out"
    return "tuning" if stem in TUNING or name in GOAL_MAPS else "-"


def off_area_stages(paths: np.ndarray, mission_shape: tuple[int, int], cfg: PlannerConfig) -> int:
    """UAV-stages whose flown steps (paths (N, 1 + moves, 2)) leave the flyable area (the raster
    plus cfg's margin): the least-violating fallbacks flown out of bounds (a feasible path never
    leaves it)."""
    margin = cfg.flyable_margin_cells
    steps = np.asarray(paths[:, 1:], dtype=np.int64)
    hi = np.array([mission_shape[1] - 1 + margin, mission_shape[0] - 1 + margin])
    out = ((steps < -margin) | (steps > hi)).any(axis=2)
    stages = out.shape[1] // cfg.horizon_steps
    return int(np.count_nonzero(out[:, : stages * cfg.horizon_steps].reshape(len(out), stages, -1).any(axis=2)))


def ordering(n: int, k: int) -> tuple[int, ...]:
    """The k-th order of n UAVs' starts: k < n the start list rolled by k, then the other
    permutations in lexicographic order (n! in all; k = 0 is the list as it is)."""
    if not 0 <= k < math.factorial(n):
        raise ValueError(f"ordering {k}: {n} UAVs have {math.factorial(n)} orders")
    if k < n:  # a roll: no permutation is enumerated (every ordinary run is order 0, whatever n)
        return tuple((i + k) % n for i in range(n))
    rolls = {tuple((i + r) % n for i in range(n)) for r in range(n)}
    rest = (p for p in itertools.permutations(range(n)) if p not in rolls)
    return next(itertools.islice(rest, k - n, None))


def _one(task: tuple[str, str, int, int, dict, int, str, dict, int, str]) -> dict:
    """One run: (map, fitness, stages, seed, TerritoryWeights overrides, repeat, starts, PlannerConfig
    overrides, ordering, loop): the start list reordered by ordering(n, ordering) (the same start cells,
    another UAV order, so another planning order: the chaos probe of --orderings; 0 the file's);
    loop "offline" (planner.study.offline) or "served" (planner.serve.served: serve's asynchronous scheduler
    and Eq. 4 flight, in-process, its upload latencies seeded with the ordering, so the orders
    differ in the vehicles' phases too; the infeasible, off-area and sd columns are the offline
    loop's only)."""
    map_name, fitness, stages, seed, params, repeat, starts, planner_keys, order, loop = task
    mission_map = load_map(resolve_map(map_name))
    weights = TerritoryWeights(**params)  # from the defaults every time: the config carries them, no global
    cfg = PlannerConfig(**{**planner_keys, "stages": stages, "fitness": fitness, "seed": seed, "territory": weights})
    medians, medians_work = [], []
    for _ in range(repeat):  # the same run (a seed fixes it) timed `repeat` times: the least median
        if starts == "corners":
            start_cells = [(x.col, x.row, x.heading) for x in mission_map.corner_starts(cfg.n_uavs)]
        else:
            start_cells = mission_map.start_array(cfg.n_uavs)
        start_cells = np.asarray(start_cells)[list(ordering(cfg.n_uavs, order))]
        if loop == "served":
            result = served_run(mission_map, cfg, start_cells, latency_seed=order)
        else:
            result = run_offline(mission_map.mission, start_cells, cfg)
        times = np.asarray(result.planning_time_per_stage_s)
        medians.append(float(np.median(times)))
        to99 = stages_to(result.coverage_per_stage, 0.99) or len(times)
        medians_work.append(float(np.median(times[:to99])))
    c = result.coverage_per_stage
    row = {
        "map": Path(map_name).stem if map_name not in GOAL_MAPS else map_name,
        "set": _map_set(map_name),
        "fitness": fitness,
        "to95": stages_to(c, 0.95),
        "to99": stages_to(c, 0.99),
        "to999": stages_to(c, 0.999),
        "at50": 100.0 * c[min(49, len(c) - 1)],
        "at100": 100.0 * c[min(99, len(c) - 1)],
        "turns": float(np.mean(result.turns_per_uav)),
        "ms": 1000.0 * min(medians),
        "ms99": 1000.0 * min(medians_work),
        "bound": lower_bound_stages(
            mission_map.n_mission_cells, 0.99, cfg.n_uavs, cfg.horizon_steps, cfg.view_radius_cells
        ),
        "travel_bound": travel_bound_stages(
            mission_map.mission, start_cells, 0.99, cfg.horizon_steps, cfg.view_radius_cells
        ),
        "infeasible": None,
        "conflicts": None,
        "off_area": None,
    }
    if loop == "offline":
        row["infeasible"] = result.infeasible_stages
        row["conflicts"] = sd_conflicts(result.paths, cfg.safety_distance_cells, result.paths.shape[1] - 1)
        row["off_area"] = off_area_stages(result.paths, mission_map.mission.shape, cfg)
    return row


def _cell(v: int | None) -> str:
    return "-" if v is None else str(v)


def _cell_heading(positions: np.ndarray, headings: np.ndarray, i: int) -> tuple[tuple[int, int], int]:
    return (int(positions[i][0]), int(positions[i][1])), int(headings[i])


def _nearest(unsearched: np.ndarray, position: np.ndarray) -> str:
    rows, cols = np.nonzero(unsearched)
    if not len(rows):
        return "-"
    return str(int(np.maximum(np.abs(rows - position[1]), np.abs(cols - position[0])).min()))


def stage_log(name: str, fitness: str, stages: int, params: dict) -> None:
    """Per stage of one run (the default config, the map's starts): the new cells each UAV found,
    the cells each UAV's own map holds unsearched that another UAV has searched (what it cannot
    know), each UAV's chessboard distance at the stage's start to the nearest unsearched cell of
    its own map and of the truth (equal: it is not misled by what it cannot know), the pairs in
    range (cd) after the stage, and the cells left; then every (step, pair) flown within sd, with
    the two UAVs' cells and headings at the start of that stage."""
    from planner.core.decsmu import Grid, comm_matrix, fly_stage, initial_state, plan_stage

    mission_map = load_map(resolve_map(name))
    cfg = PlannerConfig(stages=stages, fitness=fitness, territory=TerritoryWeights(**params))
    grid = Grid.for_config(mission_map.mission, cfg)
    state = initial_state(grid, mission_map.start_array(cfg.n_uavs), cfg)
    rng = np.random.default_rng(cfg.seed)
    m = grid.mission
    print(
        f"{Path(name).stem}, {fitness}: | stage | new cells per UAV | searched by others unknown, per UAV "
        "| nearest unsearched at the start, own map / truth, per UAV | pairs in range | cells left |"
    )
    print("|---|---|---|---|---|---|")
    conflicts: list[str] = []
    before_pos, before_heading = state.positions.copy(), state.headings.copy()
    for k in range(stages):
        before = state.covered.copy()
        nearest = " ".join(
            f"{_nearest(m & ~state.local_searched[i], p)}/{_nearest(m & ~state.covered, p)}"
            for i, p in enumerate(state.positions)
        )
        plan = plan_stage(grid, state, cfg, rng)
        new = []
        for cells in plan.positions:  # in UAV order, as fly_stage marks them
            seen = np.zeros_like(m)
            for c, r in cells:
                seen[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2] = True
            new.append(int(np.count_nonzero(seen & m & ~before)))
            before |= seen & m
        state = fly_stage(grid, state, plan.positions, plan.headings[:, -1], cfg)
        unknown = [int(np.count_nonzero(m & state.covered & ~state.local_searched[i])) for i in range(len(new))]
        linked = comm_matrix(state.positions, cfg.comm_distance_cells)
        pairs = " ".join(f"{i + 1}-{j + 1}" for i in range(len(new)) for j in range(i + 1, len(new)) if linked[i, j])
        left = int(np.count_nonzero(m & ~state.covered))
        print(
            f"| {k + 1} | {' '.join(map(str, new))} | {' '.join(map(str, unknown))} | {nearest} | {pairs or '-'} | {left} |"
        )
        for step in range(cfg.horizon_steps):  # the (step, pair) flown within sd, with where they came from
            for i in range(len(new)):
                for j in range(i + 1, len(new)):
                    gap = plan.positions[i, step] - plan.positions[j, step]
                    if float(gap @ gap) <= cfg.safety_distance_cells**2:
                        conflicts.append(
                            f"stage {k + 1} step {step + 1}: UAVs {i + 1} and {j + 1}, stage start (cell, heading) "
                            f"{_cell_heading(before_pos, before_heading, i)} and "
                            f"{_cell_heading(before_pos, before_heading, j)}"
                        )
        before_pos, before_heading = state.positions.copy(), state.headings.copy()
        if not left:
            break
    print(f"sd conflicts ({len(conflicts)}):" + "".join(f"\n  {c}" for c in conflicts))


def speed(maps: list[str], fitnesses: list[str], repeat: int, stages: int) -> None:
    """Stage times of the fitnesses, interleaved run by run in this one process (a shared machine's
    load hits them alike): per map and fitness the least, over `repeat` runs, of the median stage
    time up to 99 % coverage, and the ratio to the first fitness."""
    print(
        f"speed: {stages} stages, {repeat} interleaved runs each, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    print("| map | " + " | ".join(f"{f} ms/stage to 99 %" for f in fitnesses) + " | ratio |")
    print("|---|" + "---|" * (len(fitnesses) + 1))
    for name in maps:
        mission_map = load_map(resolve_map(name))
        best = {f: float("inf") for f in fitnesses}
        for _ in range(repeat):
            for f in fitnesses:
                cfg = PlannerConfig(stages=stages, fitness=f)
                result = run_offline(mission_map.mission, mission_map.start_array(cfg.n_uavs), cfg)
                to99 = stages_to(result.coverage_per_stage, 0.99) or stages
                best[f] = min(best[f], 1000.0 * float(np.median(result.planning_time_per_stage_s[:to99])))
        ratios = " / ".join(f"{best[f] / best[fitnesses[0]]:.2f}" for f in fitnesses[1:])
        print(f"| {Path(name).stem} | " + " | ".join(f"{best[f]:.2f}" for f in fitnesses) + f" | {ratios} |")
    print(f"load after: {os.getloadavg()[0]:.1f}")


def orderings(maps: list[str], fitnesses: list[str], k: int, jobs: int, run: tuple) -> None:
    """Stages to 99 % of each map and fitness in the first k orders of its starts (ordering():
    the rolls of the start list first), and their mean: the runs are chaotic (one different path
    early changes the whole sweep), and the UAVs' order (who plans first, who takes which start)
    is the cheapest way to see how far one run's figure is chance. `run`: (stages, seed, TerritoryWeights overrides, starts, PlannerConfig
    overrides) of every run; a run not at 99 % within the stages counts as stages + 50."""
    stages, seed, params, starts, keys, loop = run
    cases = [(m, f) for m in maps for f in fitnesses]
    tasks = [(m, f, stages, seed, params, 1, starts, keys, order, loop) for m, f in cases for order in range(k)]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(_one, tasks))
    print(
        f"{loop} loop, {stages} stages, seed {seed}, starts {starts} in orders 0..{k - 1}, params {params or 'default'}"
    )
    print("| map | fitness | " + " | ".join(f"order {r}" for r in range(k)) + " | mean |")
    print("|---|---|" + "---|" * (k + 1))
    for i, (m, f) in enumerate(cases):
        got = [r["to99"] for r in rows[i * k : (i + 1) * k]]
        mean = sum(stages + 50 if g is None else g for g in got) / k
        print(f"| {rows[i * k]['map']} | {f} | " + " | ".join(_cell(g) for g in got) + f" | {mean:.1f} |")


def summarise(paths: list[str]) -> None:
    """The table's coverage columns for `planner run` / `planner serve` --json files."""
    print("| file | fitness | to 95 % | to 99 % | to 99.9 % | % at 50 | % at 100 | upload retries / failed |")
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        c = data["coverage_per_stage"]
        uploads = f"{data['upload_retries']} / {data['upload_failures']}" if "upload_retries" in data else "-"
        print(
            f"| {path} | {data['config']['fitness']} | {_cell(stages_to(c, 0.95))} | {_cell(stages_to(c, 0.99))} | "
            f"{_cell(stages_to(c, 0.999))} | {100.0 * c[min(49, len(c) - 1)]:.2f} | {100.0 * c[min(99, len(c) - 1)]:.2f} | "
            f"{uploads} |"
        )


def _json_object(p: argparse.ArgumentParser, option: str, text: str) -> dict:
    """The JSON object `text` of `option` ("": {}); anything else is a usage error (exit 2)."""
    try:
        value = json.loads(text) if text else {}
        if not isinstance(value, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        p.error(f"{option} {text!r}: {exc}")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.territory", description=__doc__.splitlines()[0])
    p.add_argument(
        "--maps",
        nargs="+",
        default=list(DEFAULT_MAPS),
        help="map names in maps/ or paths (default: the five goal maps and maps/generated's six)",
    )
    p.add_argument("--fitness", nargs="+", default=["guided", "territory"], help="fitnesses (default guided territory)")
    p.add_argument("--stages", type=int, default=200, help="stage budget of each run (default 200)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument(
        "--starts",
        choices=("map", "corners"),
        default="map",
        help="map: the starts in the map's file (islands: corners); corners: the raster's corners (default map)",
    )
    p.add_argument(
        "--orderings",
        type=int,
        default=1,
        metavar="K",
        help="K > 1: only stages to 99 %% in K orders of the starts (the same start cells, K planning orders: "
        "the rolls of the list first, then the other permutations; how far one run's figure is chance) "
        "and their mean (default 1)",
    )
    p.add_argument(
        "--loop",
        choices=("offline", "served"),
        default="offline",
        help="offline: planner.study.offline (synchronous stages, grid paths flown exactly; what the issue and planner bench "
        "measure); served: planner.serve.served (planner serve's asynchronous scheduler and Eq. 4 flight, in-process, "
        "upload latencies seeded by the order) (default offline)",
    )
    p.add_argument("--repeat", type=int, default=1, help="time each run this many times (least median kept)")
    p.add_argument("--params", default="", help="JSON overrides of planner.config.TerritoryWeights (tuning)")
    p.add_argument(
        "--planner",
        default="",
        help="JSON overrides of the PlannerConfig (e.g. '{\"comm_distance_cells\": 1000}': every pair in range)",
    )
    p.add_argument("--speed", action="store_true", help="only the stage times, fitnesses interleaved (see speed())")
    p.add_argument("--stage-log", metavar="MAP", help="only one run's per-stage, per-UAV figures (see stage_log())")
    p.add_argument("--summarise", nargs="+", metavar="JSON", help="only summarise planner run / serve --json files")
    args = p.parse_args(argv)
    params, keys = _json_object(p, "--params", args.params), _json_object(p, "--planner", args.planner)
    try:
        PlannerConfig(**keys)
    except (ConfigError, TypeError) as exc:
        p.error(f"--planner {args.planner!r}: {exc}")
    if args.summarise:
        summarise(args.summarise)
        return 0
    if args.stage_log:
        stage_log(args.stage_log, args.fitness[-1], args.stages, params)
        return 0
    if args.speed:
        speed(args.maps, args.fitness, max(args.repeat, 1), args.stages)
        return 0
    orders = math.factorial(PlannerConfig(**keys).n_uavs)
    if not 1 <= args.orderings <= orders:
        p.error(f"--orderings {args.orderings}: must be 1 to {orders} (the orders of the UAVs' starts)")
    if args.orderings > 1:
        orderings(
            args.maps,
            args.fitness,
            args.orderings,
            args.jobs,
            (args.stages, args.seed, params, args.starts, keys, args.loop),
        )
        return 0
    tasks = [
        (m, f, args.stages, args.seed, params, args.repeat, args.starts, keys, 0, args.loop)
        for m in args.maps
        for f in args.fitness
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(_one, tasks))
    print(
        f"{args.loop} loop, {args.stages} stages, seed {args.seed}, starts {args.starts}, config {keys or 'default'}, {os.cpu_count()} cores, "
        f"wall {time.perf_counter() - t0:.0f} s"
    )
    print(
        "| map | set | fitness | lane bound 99 % | lane + travel 99 % | to 95 % | to 99 % | to 99.9 % | % at 50 | % at 100 | turns/UAV | infeasible UAV-stages | of which off the area | sd conflicts | ms/stage to 99 % | ms/stage |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['map']} | {r['set']} | {r['fitness']} | {r['bound']} | {r['travel_bound']} | {_cell(r['to95'])} | {_cell(r['to99'])} | {_cell(r['to999'])} | "
            f"{r['at50']:.2f} | {r['at100']:.2f} | {r['turns']:.0f} | {_cell(r['infeasible'])} | {_cell(r['off_area'])} | {_cell(r['conflicts'])} | {r['ms99']:.2f} | {r['ms']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
