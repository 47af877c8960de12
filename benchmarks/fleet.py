"""`python -m benchmarks.fleet`: stage time and peak memory for large fleets and maps
(BENCHMARKS.md "Large fleets and maps"), the current core beside the whole-map core it replaced.

Each cell (map size x fleet size x core) runs in a fresh child process, so its peak RSS
(os.wait4's ru_maxrss) is its own: an all-mission square of SIZE x SIZE cells, SIZE in
--sizes, the UAVs at `MissionMap.corner_starts` (what `planner run` flies beyond a map's own
starts: the corners, then midpoints of the border's longest free stretches), the default config
(guided fitness, exact optimiser, H = 7), seed 0. A stage is timed as `plan_stage` (what
`planner run` reports as planning time) and `fly_stage` (marking and fusion) separately; the
table gives medians over the stages. Both cores must plan the same turns (a digest of every
stage's turns and the final coverage): the table says so per cell. Old cells whose memory
estimate (max(n + 17, 4.5 n + 2) bytes a cell, measured for it) exceeds --old-max-gb
are skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time

import numpy as np
from scipy.ndimage import distance_transform_cdt

from benchmarks.common import child_json
from planner.config import EXACT_MAX_HORIZON_STEPS, FITNESSES, PlannerConfig
from planner.core.de import run_de
from planner.core.fitness import INFEASIBLE_PENALTY, paper_fitness
from planner.core.fitness.guided import FLAT_PAPER_WEIGHT, TIE_BREAK
from planner.core.fusion import comm_matrix, fuse_maps
from planner.core.motion import fly, mark_windows, straight_positions
from planner.core.paths import all_sequences, decode_genes, gene_index, path_geometry, path_table, sequence_index
from planner.errors import PlannerError

__all__ = ["WholeMapCore", "main"]


class WholeMapCore:
    """The planner core as it was before the patch design (planner/core/decsmu.py and fitness.py at
    e3ffb43), kept verbatim as the reference: dense (N, rows, cols) maps, the predicted map a copy
    of the whole map, a whole-map padded grid and chessboard distance transform per UAV per stage,
    fusion over all pairs with whole-map any(). State: (positions, headings, local, covered).
    tests/planner/test_fleet_scale.py checks the new core against it, plan by plan."""

    @staticmethod
    def score_paths(geom, ctx, cfg):
        horizon = cfg.horizon_steps
        window = np.take(ctx["unsearched_flat"], ctx["base_flat"] + geom.window_flat, mode="clip")
        dcov = window.sum(axis=1, dtype=np.int64)
        fit = paper_fitness(dcov, geom.n_turns, ctx["on_mission_cell"], cfg)
        violations = np.zeros(len(dcov), dtype=np.int64)
        start = np.asarray(ctx["start"])
        lo, hi = np.asarray(ctx["flyable_min"]), np.asarray(ctx["flyable_max"])
        if (start - lo).min() < horizon or (hi - start).min() < horizon:
            positions = geom.steps + start
            violations += np.count_nonzero(((positions < lo) | (positions > hi)).any(axis=2), axis=1)
        reach = horizon + cfg.safety_distance_cells
        for track in ctx["others"]:
            if np.abs(track - start).max(axis=1).min() <= reach:
                gaps = geom.steps + (start - track)
                violations += np.count_nonzero((gaps * gaps).sum(axis=2) <= cfg.safety_distance_cells**2, axis=1)
        if ctx["distance_flat"] is not None:
            d_end = ctx["distance_flat"][ctx["base_flat"] + geom.end_flat] / ctx["distance_max"]
            if ctx["distance_flat"][ctx["base_flat"]] <= horizon + cfg.view_radius_cells:
                fit = fit - TIE_BREAK * d_end
            else:
                fit = FLAT_PAPER_WEIGHT * fit - d_end
        return fit - INFEASIBLE_PENALTY * violations, dcov, violations

    @staticmethod
    def context(grid, predicted, col, row, others, cfg):
        unsearched = grid.padded(grid.mission & ~predicted)
        distance = None
        if cfg.fitness == "guided" and unsearched.any():
            distance = distance_transform_cdt(~unsearched, metric="chessboard").ravel()
        inside = 0 <= row < grid.mission.shape[0] and 0 <= col < grid.mission.shape[1]
        return {
            "unsearched_flat": np.append(unsearched.ravel(), False).view(np.uint8),
            "distance_flat": distance,
            "distance_max": float(sum(unsearched.shape)),
            "base_flat": grid.flat_index(col, row),
            "start": (col, row),
            "on_mission_cell": bool(inside and grid.mission[row, col]),
            "flyable_min": grid.flyable_min,
            "flyable_max": grid.flyable_max,
            "others": others,
        }

    @classmethod
    def plan_uav(cls, grid, ctx, heading, cfg, rng):
        horizon, radius = cfg.horizon_steps, cfg.view_radius_cells
        if horizon <= EXACT_MAX_HORIZON_STEPS:
            table = path_table(horizon, radius, grid.width, heading)
            scores, dcov, violations = cls.score_paths(table, ctx, cfg)
            if cfg.optimizer == "exact":
                best = int(np.argmax(scores))
                return all_sequences(horizon)[best].astype(np.int64), int(dcov[best]), int(violations[best])
            result = run_de(lambda genes: scores[gene_index(genes)], cfg, rng)
            best = int(sequence_index(result.turns))
            return result.turns.astype(np.int64), int(dcov[best]), int(violations[best])

        def evaluate(genes):
            return cls.score_paths(path_geometry(decode_genes(genes), heading, radius, grid.width), ctx, cfg)[0]

        result = run_de(evaluate, cfg, rng)
        _, dcov, violations = cls.score_paths(path_geometry(result.turns[None], heading, radius, grid.width), ctx, cfg)
        return result.turns.astype(np.int64), int(dcov[0]), int(violations[0])

    @classmethod
    def plan_stage(cls, grid, state, cfg, rng):
        positions, headings, local, _ = state
        horizon = cfg.horizon_steps
        linked = comm_matrix(positions, cfg.comm_distance_cells)
        plans = []
        for i in range(len(positions)):
            in_range = np.flatnonzero(linked[i])
            published = [plans[j][3] for j in in_range if j < i]
            tracks = [
                plans[j][3] if j < i else straight_positions(*(int(v) for v in positions[j]), int(headings[j]), horizon)
                for j in in_range
            ]
            col, row = (int(v) for v in positions[i])
            predicted = local[i].copy()
            for cells in published:
                mark_windows(predicted, grid.mission, cells, cfg.view_radius_cells)
            others = np.array(tracks, dtype=np.int64).reshape(-1, horizon, 2)
            ctx = cls.context(grid, predicted, col, row, others, cfg)
            turns, new_cells, violations = cls.plan_uav(grid, ctx, int(headings[i]), cfg, rng)
            pos, head = fly(col, row, int(headings[i]), turns)
            plans.append((turns, new_cells, violations, pos, head))
        return plans

    @staticmethod
    def initial_state(grid, starts, cfg):
        starts = np.asarray(starts, dtype=np.int64).reshape(-1, 3)
        positions, headings = starts[:, :2].copy(), starts[:, 2] % 8
        local = np.zeros((len(starts),) + grid.mission.shape, dtype=bool)
        for i, position in enumerate(positions):
            mark_windows(local[i], grid.mission, position[None], cfg.view_radius_cells)
        covered = local.any(axis=0)
        local = fuse_maps(local, comm_matrix(positions, cfg.comm_distance_cells), cfg.multi_hop_fusion)
        return positions, headings, local, covered

    @staticmethod
    def fly_stage(grid, state, flown, end_headings, cfg):
        _, _, local, covered = state
        local, covered = local.copy(), covered.copy()
        for i, cells in enumerate(flown):
            mark_windows(local[i], grid.mission, np.asarray(cells), cfg.view_radius_cells)
            mark_windows(covered, grid.mission, np.asarray(cells), cfg.view_radius_cells)
        ends = np.array([cells[-1] for cells in flown], dtype=np.int64)
        local = fuse_maps(local, comm_matrix(ends, cfg.comm_distance_cells), cfg.multi_hop_fusion)
        return ends, np.asarray(end_headings, dtype=np.int64) % 8, local, covered


def _stages_for(size: int) -> int:
    return 20 if size <= 100 else 8 if size <= 1000 else 3


def _child(core: str, size: int, n_uavs: int, stages: int, fitness: str = "guided") -> dict:
    from planner.core.decsmu import Grid, coverage, fly_stage, initial_state, plan_stage
    from planner.core.maps import MissionMap

    mission = np.ones((size, size), dtype=bool)
    starts = MissionMap("box", mission, None, (), "box").start_array(n_uavs)
    cfg = PlannerConfig(fitness=fitness)
    grid = Grid.for_config(mission, cfg)
    rng = np.random.default_rng(cfg.seed)
    digest = hashlib.sha256()
    plan_s, fly_s, plan_cpu_s = [], [], []
    if core == "new":
        state = initial_state(grid, starts, cfg)
    else:
        state = WholeMapCore.initial_state(grid, starts, cfg)
    for _ in range(stages):
        c0, t0 = time.thread_time(), time.perf_counter()
        if core == "new":
            plan = plan_stage(grid, state, cfg, rng)
            turns, positions, end_headings = plan.turns, plan.positions, plan.headings[:, -1]
        else:
            plans = WholeMapCore.plan_stage(grid, state, cfg, rng)
            turns = np.array([p[0] for p in plans])
            positions, end_headings = np.array([p[3] for p in plans]), np.array([p[4][-1] for p in plans])
        t1, c1 = time.perf_counter(), time.thread_time()
        plan_cpu_s.append(c1 - c0)
        if core == "new":
            state = fly_stage(grid, state, positions, end_headings, cfg)
        else:
            state = WholeMapCore.fly_stage(grid, state, positions, end_headings, cfg)
        fly_s.append(time.perf_counter() - t1)
        plan_s.append(t1 - t0)
        digest.update(np.ascontiguousarray(turns, dtype=np.int64).tobytes())
    cov = coverage(grid, state) if core == "new" else float(np.count_nonzero(state[3])) / mission.size
    digest.update(repr(cov).encode())
    return {
        "plan_ms": 1000.0 * float(np.median(plan_s)),
        "plan_cpu_ms": 1000.0 * float(np.median(plan_cpu_s)),
        "fly_ms": 1000.0 * float(np.median(fly_s)),
        "coverage": cov,
        "digest": digest.hexdigest()[:16],
    }


def random_small_case(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Issue 10's crash search: a random 12 x 12 map (30-90 % mission cells) and 1-8 random starts."""
    rng = np.random.default_rng(seed)
    mission = rng.random((12, 12)) < rng.uniform(0.3, 0.9)
    mission[6, 6] = True
    n = int(rng.integers(1, 9))
    return mission, np.column_stack([rng.integers(0, 12, n), rng.integers(0, 12, n), rng.integers(0, 8, n)])


def crash_search(runs: int, cfg: PlannerConfig) -> dict[str, dict]:
    """Both cores on random_small_case(0..runs-1): runs that raise, and how far beyond the raster
    (cells, chessboard) a UAV got in the runs that finished."""
    from planner.core.decsmu import Grid, fly_stage, initial_state, plan_stage

    out = {}
    for core in ("new", "old"):
        crashes, beyond = 0, 0
        for seed in range(runs):
            mission, starts = random_small_case(seed)
            grid, rng = Grid.for_config(mission, cfg), np.random.default_rng(seed)
            try:
                if core == "new":
                    state = initial_state(grid, starts, cfg)
                else:
                    state = WholeMapCore.initial_state(grid, starts, cfg)
                for _ in range(cfg.stages):
                    if core == "new":
                        plan = plan_stage(grid, state, cfg, rng)
                        positions, ends = plan.positions, plan.headings[:, -1]
                        state = fly_stage(grid, state, positions, ends, cfg)
                    else:
                        plans = WholeMapCore.plan_stage(grid, state, cfg, rng)
                        positions = np.array([p[3] for p in plans])
                        state = WholeMapCore.fly_stage(grid, state, positions, [p[4][-1] for p in plans], cfg)
                    beyond = max(beyond, int(np.maximum(-positions, positions - 11).max()))
            except IndexError:
                crashes += 1
        out[core] = {"crashes": crashes, "beyond_cells": beyond}
    return out


def _run_cell(core: str, size: int, n_uavs: int, stages: int, fitness: str = "guided") -> dict:
    """One cell in a fresh child; its peak RSS from os.wait4 (that child's own, not all children's)."""
    argv = [sys.executable, "-m", "benchmarks.fleet", "--child", core, str(size), str(n_uavs), str(stages), fitness]
    return child_json(argv, f"{core} core, {n_uavs} UAVs on {size} x {size}")


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=_ints, default=[100, 1000, 4000], help="map sides in cells (default 100,1000,4000)")
    p.add_argument("--uavs", type=_ints, default=[4, 16, 64, 256], help="fleet sizes (default 4,16,64,256)")
    p.add_argument("--stages", type=int, help="stages a cell (default 20 at <= 100 cells, 8 at <= 1000, else 3)")
    p.add_argument("--no-old", action="store_true", help="skip the whole-map core")
    p.add_argument("--old-max-gb", type=float, default=6.0, help="skip old cells estimated above this (default 6)")
    p.add_argument(
        "--crash-search",
        type=int,
        metavar="RUNS",
        help="instead: issue 10's random 12 x 12 search, RUNS maps, margin 0, sd 3.5, 20 stages, both cores",
    )
    p.add_argument(
        "--fitness",
        choices=FITNESSES,
        default="guided",
        help="the new core's fitness (default guided; the whole-map core is guided's only: others imply --no-old)",
    )
    p.add_argument("--child", nargs=5, metavar=("CORE", "SIZE", "UAVS", "STAGES", "FITNESS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        core, size, n, stages, fitness = args.child
        print(json.dumps(_child(core, int(size), int(n), int(stages), fitness)))
        return 0
    if args.stages is not None and args.stages < 1:
        p.error(f"--stages {args.stages} must be >= 1")
    if args.crash_search is not None:
        cfg = PlannerConfig(margin_cells=0, safety_distance_cells=3.5, stages=args.stages or 20)
        print(f"random 12 x 12 maps, seeds 0-{args.crash_search - 1}, margin 0, sd 3.5, {cfg.stages} stages:")
        for core, row in crash_search(args.crash_search, cfg).items():
            print(
                f"  {core} core: {row['crashes']} runs raised IndexError; UAVs at most {row['beyond_cells']} cells beyond the raster"
            )
        return 0
    from planner.budget import PROCESS_BYTES, padded_cells
    from planner.progress import progress

    cores = ("new",) if args.no_old or args.fitness != "guided" else ("new", "old")
    cells = [(size, n, core) for size in args.sizes for n in args.uavs for core in cores]
    results: dict[tuple[int, int, str], dict | str] = {}
    started = time.perf_counter()
    with progress(len(cells), desc="bench_fleet", unit="cell") as bar:
        for size, n, core in cells:
            bar.set_postfix_str(f"{core} {n} UAVs {size}^2")
            # The whole-map core's memory, measured (planner.budget before this core): max(n + 17, 4.5 n + 2) B a cell.
            estimate = padded_cells(size, size, PlannerConfig()) * max(n + 17.0, 4.5 * n + 2.0) + PROCESS_BYTES
            if core == "old" and estimate > args.old_max_gb * 1e9:
                results[size, n, core] = f"skipped (~{estimate / 1e9:.0f} GB)"
            else:
                results[size, n, core] = _run_cell(core, size, n, args.stages or _stages_for(size), args.fitness)
            bar.update(1)
    wall_s = time.perf_counter() - started
    print(
        f"large fleets and maps: {os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}; "
        f"{time.strftime('%Y-%m-%d')}; load average {os.getloadavg()[0]:.1f} at the end; wall {wall_s:.0f} s"
    )
    print(
        f"all-mission square, corner starts, default config but fitness {args.fitness} (exact, H = 7), seed 0; "
        "medians over the stages; "
        "plan: wall ms / CPU ms of the planning thread (CPU time is what a shared machine's load does not inflate)"
    )
    print("")
    print(
        "| map | UAVs | stages | plan ms wall / CPU | fly ms | peak RSS MB | old plan ms wall / CPU | old fly ms "
        "| old peak RSS MB | plan CPU old / new | same plans |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        for n in args.uavs:
            new = results[size, n, "new"]
            old = results.get((size, n, "old"), "not run")
            stages = args.stages or _stages_for(size)
            if isinstance(old, dict):
                old_text = (
                    f"{old['plan_ms']:.1f} / {old['plan_cpu_ms']:.1f} | {old['fly_ms']:.1f} | {old['rss_mb']:.0f} | "
                    f"{old['plan_cpu_ms'] / new['plan_cpu_ms']:.1f}x"
                )
                same = "yes" if old["digest"] == new["digest"] else "NO"
            else:
                old_text, same = f"{old} | | | ", "-"
            print(
                f"| {size:,} x {size:,} | {n} | {stages} | {new['plan_ms']:.1f} / {new['plan_cpu_ms']:.1f} | "
                f"{new['fly_ms']:.1f} | {new['rss_mb']:.0f} | {old_text} | {same} |"
            )
    print("")
    for core in cores:
        big, small = results.get((1000, 64, core)), results.get((100, 4, core))
        if isinstance(big, dict) and isinstance(small, dict):
            print(
                f"{core} core, 64 UAVs on 1,000 x 1,000 / 4 UAVs on 100 x 100 (target <= 24x): "
                f"plan wall {big['plan_ms'] / small['plan_ms']:.1f}x, plan CPU {big['plan_cpu_ms'] / small['plan_cpu_ms']:.1f}x, "
                f"plan + fly wall {(big['plan_ms'] + big['fly_ms']) / (small['plan_ms'] + small['fly_ms']):.1f}x"
            )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except PlannerError as exc:
        print(f"bench_fleet: error: {exc}", file=sys.stderr)
        sys.exit(2)
