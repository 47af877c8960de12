"""The `planner` command: run (offline), bench. Every user error -> one line on stderr, exit 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from planner.config import FITNESSES, OPTIMIZERS, PlannerConfig, load_config
from planner.errors import PlannerError
from planner.maps import DEFAULT_THRESHOLD, MissionMap, load_map

__all__ = ["main"]

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other user error
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _grid_size(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid size {text!r} is not COLSxROWS, e.g. 100x100") from None
    return cols, rows


def _add_map_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="PNG raster or shape YAML (maps/island.png, maps/circle.yaml)")
    p.add_argument("--invert", action="store_true", help="PNG: light pixels are the mission area")
    p.add_argument("--threshold", type=int, default=DEFAULT_THRESHOLD, help="PNG: grey level below which a pixel is mission (default 128)")
    p.add_argument("--grid-size", type=_grid_size, help="resample the map to COLSxROWS cells")


def _add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML file of PlannerConfig keys (README: Configuration)")
    p.add_argument("--seed", type=int)
    p.add_argument("--optimizer", choices=OPTIMIZERS)
    p.add_argument("--fitness", choices=FITNESSES)
    p.add_argument("--uavs", type=int, dest="n_uavs")
    p.add_argument("--stages", type=int)


def _config(args: argparse.Namespace) -> PlannerConfig:
    return load_config(
        args.config, seed=args.seed, optimizer=args.optimizer, fitness=args.fitness, n_uavs=args.n_uavs, stages=args.stages
    )


def _map(args: argparse.Namespace) -> MissionMap:
    return load_map(args.map, invert=args.invert, threshold=args.threshold, grid_size=args.grid_size)


def starts_array(mission_map: MissionMap, n_uavs: int) -> np.ndarray:
    """(N, 3) (col, row, heading) for the map's default starts (its own, else its corners)."""
    return np.array([(s.col, s.row, s.heading) for s in mission_map.default_starts(n_uavs)], dtype=np.int64)


def write_json(path: str | Path, data: Any) -> None:
    try:
        Path(path).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise PlannerError(f"cannot write {path}: {exc.strerror or exc}") from None


def _cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from planner.offline import run_offline

    cfg = _config(args)
    mission_map = _map(args)
    starts = starts_array(mission_map, cfg.n_uavs)
    with tqdm(total=cfg.stages, desc=f"{mission_map.name}", unit="stage", file=sys.stderr, disable=args.quiet, leave=False) as bar:
        def on_stage(k: int, cov: float) -> None:
            bar.set_postfix_str(f"coverage {100 * cov:.2f} %", refresh=False)
            bar.update(1)

        result = run_offline(mission_map.mission, starts, cfg, on_stage)
    times_ms = 1000.0 * np.asarray(result.planning_time_per_stage_s)
    print(f"map {mission_map.source}: {result.mission_cells} mission cells, {cfg.n_uavs} UAVs, {cfg.stages} stages, "
          f"optimizer {cfg.optimizer}, fitness {cfg.fitness}, seed {cfg.seed}")
    print(f"coverage        {100 * result.coverage:.2f} %")
    print(f"turns per UAV   {' '.join(str(t) for t in result.turns_per_uav)}")
    print(f"planning time   median {np.median(times_ms):.2f} ms, mean {times_ms.mean():.2f} ms, max {times_ms.max():.2f} ms per stage")
    if result.de_checked_stages:
        print(f"DE exact optimum {result.de_optimum_stages}/{result.de_checked_stages} UAV-stages")
    if args.json:
        data = result.to_json()
        data["map"] = mission_map.source
        write_json(args.json, data)
    if args.plot:
        from planner.plot import plot_mission

        plot_mission(args.plot, mission_map.mission, result.covered, list(result.paths), result.coverage_per_stage,
                     result.turns_per_uav, title=f"{mission_map.name}: {cfg.fitness} + {cfg.optimizer}, seed {cfg.seed}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from planner import bench

    if args.speed:
        return bench.speed_main(args)
    return bench.table1_main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="planner", description="DECSMU multi-UAV coverage-search mission planner")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run one mission offline (no MAVLink)")
    _add_map_options(run)
    _add_config_options(run)
    run.add_argument("--json", help="write coverage, per-stage figures, turns and config to this JSON file")
    run.add_argument("--plot", help="write a Fig. 8-style PNG (paths, searched area, coverage curve)")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    run.set_defaults(func=_cmd_run)

    bench = sub.add_parser("bench", help="the paper's Table 1 protocol (or --speed: timing and scaling)")
    bench.add_argument("--runs", type=int, default=30, help="seeds 0..runs-1 per map and variant (default 30)")
    bench.add_argument("--maps", nargs="+", default=["circle", "rectangle", "nonconvex", "island", "malta"],
                       help="map names in maps/ or paths (default: the three canonical maps and both islands)")
    bench.add_argument("--jobs", type=int, default=0, help="worker processes (default: every core)")
    bench.add_argument("--out", default="bench-table1.md", help="write the table here too (default bench-table1.md)")
    bench.add_argument("--speed", action="store_true", help="timing: stage time, run time, memory, growth with H and NU")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PlannerError as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
