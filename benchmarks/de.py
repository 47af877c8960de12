"""`python -m benchmarks.de`: DE's stage time against H up to 15, the old direct path beside the new.

Beyond H = 9 (EXACT_MAX_HORIZON_STEPS) there are no 3^H tables and DE scores each generation's
paths directly. Until 2026-12-16 that was `path_geometry` (every window cell of every step, a row
sort and an argsort to pack the distinct cells) on all NP trials of every generation. Now the
batch geometry takes the first window plus the cells each later step adds (no packing), and a
trial whose turn sequence is its parent's keeps the parent's score (`run_de(..., key=gene_index)`).

The old path is kept here (`legacy_plan_uav`: main's geometry at e3ffb43, every trial scored,
today's DE loop) so that both run in one process under the same load, H by H, old then new: the
ratio is the figure to read. Each stage is timed twice: the process's CPU time in plan_stage (what
a shared, loaded machine disturbs least: waiting for a core is not counted) and run_offline's wall
time. For H <= 9 both rows run the same table code (a gauge of the noise).
Both must fly the same paths (same seed): the table says so per H. BENCHMARKS.md, "DE beyond the path tables".
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from unittest import mock

import numpy as np

from planner.catalogue import resolve_map
from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig
from planner.core import decsmu
from planner.core.de import run_de
from planner.core.fitness import PlanContext, score_paths
from planner.core.maps import load_map
from planner.core.motion import HEADING_VECTORS, window_offsets
from planner.core.paths import PAD_OFFSET, PathGeometry, decode_genes
from planner.errors import PlannerError
from planner.progress import progress
from planner.study import offline

__all__ = ["legacy_path_geometry", "legacy_plan_uav", "main"]


def legacy_path_geometry(turns: np.ndarray, heading: int, radius_cells: int, width: int) -> PathGeometry:
    """`path_geometry` as it was: all H windows' cells, sorted, distinct cells packed by argsort."""
    turns = np.asarray(turns, dtype=np.int64)
    n, _ = turns.shape
    headings = (heading + np.cumsum(turns, axis=1)) % 8
    steps = np.cumsum(HEADING_VECTORS[headings], axis=1)
    cells = steps[:, :, None, :] + window_offsets(radius_cells)[None, None, :, :]
    flat = (cells[..., 1] * width + cells[..., 0]).reshape(n, -1)
    flat.sort(axis=1)
    first = np.ones_like(flat, dtype=bool)
    first[:, 1:] = flat[:, 1:] != flat[:, :-1]
    k = int(first.sum(axis=1).max())
    order = np.argsort(~first, axis=1, kind="stable")[:, :k]
    window_flat = np.take_along_axis(flat, order, axis=1)
    window_flat[~np.take_along_axis(first, order, axis=1)] = PAD_OFFSET
    return PathGeometry(
        steps, headings[:, -1], np.count_nonzero(turns, axis=1), window_flat, steps[:, -1, 1] * width + steps[:, -1, 0]
    )


_PLAN_UAV = decsmu.plan_uav  # today's, for the tables' branch


def legacy_plan_uav(
    grid: decsmu.Grid, ctx: PlanContext, heading: int, cfg: PlannerConfig, rng: np.random.Generator
) -> tuple[np.ndarray, int, int, bool | None]:
    """`plan_uav` as it was beyond the tables (every trial scored); the tables' branch is today's."""
    horizon, radius = cfg.horizon_steps, cfg.view_radius_cells
    if horizon <= EXACT_MAX_HORIZON_STEPS:
        return _PLAN_UAV(grid, ctx, heading, cfg, rng)

    def evaluate(genes: np.ndarray) -> np.ndarray:
        return score_paths(legacy_path_geometry(decode_genes(genes), heading, radius, ctx.width), ctx, cfg)[0]

    result = run_de(evaluate, cfg, rng)
    _, dcov, violations = score_paths(legacy_path_geometry(result.turns[None], heading, radius, ctx.width), ctx, cfg)
    return result.turns.astype(np.int64), int(dcov[0]), int(violations[0]), None


@contextmanager
def legacy_path():
    """Within: the stage loop plans with `legacy_plan_uav`."""
    with mock.patch.object(decsmu, "plan_uav", legacy_plan_uav):
        yield


def _run(mission: np.ndarray, starts: np.ndarray, cfg: PlannerConfig) -> tuple[float, float, str]:
    """(median wall ms per stage, median CPU ms per stage, digest of the paths flown)."""
    cpu_s: list[float] = []

    def timed(*args: object) -> decsmu.StagePlan:
        t0 = time.process_time()
        plan = decsmu.plan_stage(*args)
        cpu_s.append(time.process_time() - t0)
        return plan

    result = offline.run_offline(mission, starts, cfg, plan=timed)
    digest = hashlib.sha256(np.ascontiguousarray(result.paths).tobytes()).hexdigest()
    return 1000.0 * float(np.median(result.planning_time_per_stage_s)), 1000.0 * float(np.median(cpu_s)), digest


def _evaluated_share(mission: np.ndarray, starts: np.ndarray, cfg: PlannerConfig) -> float:
    """Share of DE's trials (after initialisation) the new path scores: one extra, untimed run."""
    counts = {"trials": 0, "scored": 0}

    def counting_run_de(evaluate: Callable, cfg_: PlannerConfig, rng: np.random.Generator, key: Callable | None = None):
        calls = {"n": 0}

        def counted(genes: np.ndarray) -> np.ndarray:
            if calls["n"]:
                counts["scored"] += len(genes)
            calls["n"] += 1
            return evaluate(genes)

        counts["trials"] += cfg_.generations * cfg_.population_size
        return run_de(counted, cfg_, rng, key=key)

    with mock.patch.object(decsmu, "run_de", counting_run_de):
        offline.run_offline(mission, starts, cfg)
    return counts["scored"] / counts["trials"]


def main(argv: Sequence[str] | None = None) -> int:
    """DE's median stage time per H, old direct path and new, in one process."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.de", description=main.__doc__)
    parser.add_argument("--horizons", type=int, nargs="+", default=list(range(3, 16)), metavar="H")
    parser.add_argument("--stages", type=int, default=30)
    parser.add_argument("--map", default="circle", help="a map name in maps/ or a path (default circle)")
    args = parser.parse_args(argv)
    if args.stages < 1 or min(args.horizons) < 1:
        parser.error("--stages and every H must be at least 1")
    try:
        mission_map = load_map(resolve_map(args.map))
    except PlannerError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    mission, starts = mission_map.mission, mission_map.start_array(4)
    wall: dict[str, dict[int, float]] = {"old": {}, "new": {}}
    cpu: dict[str, dict[int, float]] = {"old": {}, "new": {}}
    same, share = {}, {}
    print(
        f"DE growth with H: 4 UAVs, {args.map}, its starts, {args.stages} stages, NP=100, T=100, seed 0, "
        f"median ms per stage (CPU: process time of plan_stage; wall: run_offline's); {time.strftime('%Y-%m-%d')}; "
        f"one process, old then new per H; load average before {os.getloadavg()[0]:.2f}"
    )
    with progress(len(args.horizons), desc="bench_de", unit="H") as bar:
        for horizon in args.horizons:
            bar.set_postfix_str(f"H={horizon}")
            cfg = PlannerConfig(n_uavs=4, stages=args.stages, horizon_steps=horizon, optimizer="de")
            with legacy_path():
                wall["old"][horizon], cpu["old"][horizon], old_digest = _run(mission, starts, cfg)
            wall["new"][horizon], cpu["new"][horizon], new_digest = _run(mission, starts, cfg)
            same[horizon] = old_digest == new_digest
            if horizon > EXACT_MAX_HORIZON_STEPS:
                share[horizon] = _evaluated_share(mission, starts, cfg)
            bar.update(1)
    hs = args.horizons

    def row(label: str, values: dict[int, float]) -> str:
        return f"| {label} | " + " | ".join(f"{values[h]:.2f}" for h in hs) + " |"

    print(f"load average after {os.getloadavg()[0]:.2f}")
    print()
    print("| H | " + " | ".join(str(h) for h in hs) + " |")
    print("|---|" + "---|" * len(hs))
    print(row("DE, old (every trial scored, packed geometry), CPU ms", cpu["old"]))
    print(row("DE, new, CPU ms", cpu["new"]))
    print(row("old / new (CPU)", {h: cpu["old"][h] / cpu["new"][h] for h in hs}))
    print(row("DE, old, wall ms", wall["old"]))
    print(row("DE, new, wall ms", wall["new"]))
    print("| same paths | " + " | ".join("yes" if same[h] else "**no**" for h in hs) + " |")
    print(
        "| trials scored (new) | " + " | ".join(f"{100 * share[h]:.0f} %" if h in share else "table" for h in hs) + " |"
    )
    reference = [h for h in hs if h <= EXACT_MAX_HORIZON_STEPS]
    if reference:
        h9 = max(reference)
        beyond = [h for h in hs if h > EXACT_MAX_HORIZON_STEPS]
        if beyond:
            print()
            print(
                f"new at H > {EXACT_MAX_HORIZON_STEPS} / new at H = {h9} (CPU): "
                + ", ".join(f"H={h}: {cpu['new'][h] / cpu['new'][h9]:.2f}x" for h in beyond)
            )
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
