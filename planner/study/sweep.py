"""`planner sweep`: the paper's Fig. 6 protocol, coverage and turns over fleet sizes and horizons.

Every combination of map x NU (``--uavs``) x H (``--horizon``) x seed (0..runs-1) is one run of
``--stages`` stages (run_offline), on planner.study.engine (a process pool, or a Dask cluster with
``--scheduler``). Each finished run is appended to the ``--out`` CSV at once (flushed), one row:

    map, uavs, horizon, seed, optimizer, fitness, stages, coverage_pct, turns_per_uav,
    planning_ms_per_stage, run_key

``turns_per_uav`` is the mean over the UAVs of a run, ``planning_ms_per_stage`` the mean over its
stages (the only figure that depends on the machine). ``run_key`` is a hash of everything that
fixes the run's result: the map file's bytes and the whole effective PlannerConfig (seed, NU, H,
optimiser, fitness, stages and every other key of ``--config``). Rerunning with the same ``--out``
skips the runs whose key is already there, so an interrupted sweep continues where it stopped and a
sweep with other parameters adds its own rows beside the old ones; the summary and the plots are
of this sweep's runs only. A file that is not such a CSV is refused (one line, exit 2); a last line
cut off mid-write (the process killed while writing it) is dropped with a note.

Defaults: the optimiser is DE (the paper's Fig. 6; ``--optimizer`` overrides the config file's),
since the exact optimiser stops at H = 9 and Fig. 6 goes to H = 15: ``--optimizer exact`` with a
horizon above 9 is refused before any run. The fitness is the config's (``guided`` by default;
``--fitness paper`` is the paper's Eq. 19). Starts are those of `planner run` and `planner bench`
(MissionMap.start_array): the map file's first NU starts when it has that many, else NU starts on
the raster's border (corners first).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from decsmu_base.text import plural
from planner.config import EXACT_MAX_HORIZON_STEPS, PlannerConfig
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.outputs import check_output_path
from planner.study.engine import check_jobs, check_scheduler, run_tasks
from planner.study.offline import run_offline

__all__ = [
    "CSV_COLUMNS",
    "SweepTask",
    "build_tasks",
    "read_rows",
    "run_one",
    "summarise",
    "summary_text",
    "sweep_main",
]

CSV_COLUMNS = (
    "map",
    "uavs",
    "horizon",
    "seed",
    "optimizer",
    "fitness",
    "stages",
    "coverage_pct",
    "turns_per_uav",
    "planning_ms_per_stage",
    "run_key",
)
_INT_COLUMNS = ("uavs", "horizon", "seed", "stages")
_FLOAT_COLUMNS = ("coverage_pct", "turns_per_uav", "planning_ms_per_stage")
_KEY_HEX = 16


@dataclass(frozen=True)
class SweepTask:
    """One run, sent to a worker by value: the map's mask and starts travel with it, so a worker
    needs no map file."""

    map_name: str
    uavs: int
    horizon: int
    seed: int
    run_key: str
    mission: np.ndarray
    starts: np.ndarray
    cfg: PlannerConfig


def run_key(map_digest: str, cfg: PlannerConfig) -> str:
    """The hash of what fixes a run's result: the map file's digest and the whole config."""
    text = json.dumps({"map_sha256": map_digest, "config": cfg.to_dict()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:_KEY_HEX]


def run_one(task: SweepTask) -> dict[str, str]:
    """The run of ``task``, as its CSV row (strings; the figures rounded as written)."""
    result = run_offline(task.mission, task.starts, task.cfg)
    return {
        "map": task.map_name,
        "uavs": str(task.uavs),
        "horizon": str(task.horizon),
        "seed": str(task.seed),
        "optimizer": task.cfg.optimizer,
        "fitness": task.cfg.fitness,
        "stages": str(task.cfg.stages),
        "coverage_pct": f"{100.0 * result.coverage:.4f}",
        "turns_per_uav": f"{float(np.mean(result.turns_per_uav)):.4f}",
        "planning_ms_per_stage": f"{1000.0 * float(np.mean(result.planning_time_per_stage_s)):.3f}",
        "run_key": task.run_key,
    }


def build_tasks(
    maps: Sequence[str], uavs: Sequence[int], horizons: Sequence[int], runs: int, base: PlannerConfig
) -> list[SweepTask]:
    """Every map x H x NU x seed, validated before any run: each config, each map and its starts."""
    from planner.catalogue import resolve_map

    if runs < 1:
        raise PlannerError(f"--runs {runs}: must be >= 1")
    if base.optimizer == "exact" and max(horizons) > EXACT_MAX_HORIZON_STEPS:
        above = ",".join(str(h) for h in horizons if h > EXACT_MAX_HORIZON_STEPS)
        raise PlannerError(
            f"--horizon {above}: the exact optimiser enumerates 3^H paths and stops at H = {EXACT_MAX_HORIZON_STEPS}; "
            "use --optimizer de (the paper's Fig. 6)"
        )
    tasks = []
    for name in maps:
        path = resolve_map(name)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if path.suffix.lower() == ".png":  # its georeference and starts are in the sidecar
            sidecar = path.with_suffix(".yaml")
            if sidecar.is_file():
                digest = hashlib.sha256(
                    (digest + hashlib.sha256(sidecar.read_bytes()).hexdigest()).encode()
                ).hexdigest()
        mission_map = load_map(path)
        for horizon in horizons:
            for n in uavs:
                cfg0 = base.replace(n_uavs=n, horizon_steps=horizon)  # ConfigError (exit 2) for a bad value
                starts = mission_map.start_array(n)
                for seed in range(runs):
                    cfg = cfg0.replace(seed=seed)
                    key = run_key(digest, cfg)
                    tasks.append(SweepTask(mission_map.name, n, horizon, seed, key, mission_map.mission, starts, cfg))
    return tasks


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of an existing sweep CSV ([] when there is none). ``PlannerError`` when it is not
    one; a last line without its newline (cut off mid-write) is dropped and cut from the file."""
    path = Path(path)
    if not path.exists():
        return []
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlannerError(f"--out {path}: cannot read ({exc.strerror or exc})") from None
    if not data:
        return []
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise PlannerError(f"--out {path}: not a sweep CSV (not UTF-8 text)") from None
    if not text.endswith("\n"):
        cut = text.rfind("\n") + 1
        if cut == 0:
            raise PlannerError(f"--out {path}: not a sweep CSV (no complete header line)")
        print(f"planner sweep: {path}: dropping an unfinished last line (a run cut off while written)", file=sys.stderr)
        text = text[:cut]
        with open(path, "r+b") as f:
            f.truncate(len(text.encode("utf-8")))
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or tuple(header) != CSV_COLUMNS:
        raise PlannerError(f"--out {path}: not a sweep CSV (its header is not {','.join(CSV_COLUMNS)})")
    rows = []
    for line_no, fields in enumerate(reader, start=2):
        row = dict(zip(CSV_COLUMNS, fields))
        if len(fields) != len(CSV_COLUMNS) or not _valid(row):
            raise PlannerError(f"--out {path}: line {line_no} is not a sweep row ({','.join(fields)[:80]})")
        rows.append(row)
    return rows


def _valid(row: dict[str, str]) -> bool:
    try:
        for column in _INT_COLUMNS:
            int(row[column])
        for column in _FLOAT_COLUMNS:
            float(row[column])
        int(row["run_key"], 16)
    except ValueError:
        return False
    return len(row["run_key"]) == _KEY_HEX


def summarise(rows: Iterable[dict[str, str]]) -> dict[tuple[str, int, int], dict[str, float]]:
    """(map, NU, H) -> mean and std (over seeds) of coverage % and turns per UAV, mean planning ms, runs."""
    groups: dict[tuple[str, int, int], list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault((row["map"], int(row["uavs"]), int(row["horizon"])), []).append(row)
    out = {}
    for key in sorted(groups):
        g = groups[key]
        cov = np.array([float(r["coverage_pct"]) for r in g])
        turns = np.array([float(r["turns_per_uav"]) for r in g])
        out[key] = {
            "coverage_pct": float(cov.mean()),
            "coverage_std": float(cov.std(ddof=1)) if len(g) > 1 else 0.0,
            "turns_per_uav": float(turns.mean()),
            "turns_std": float(turns.std(ddof=1)) if len(g) > 1 else 0.0,
            "planning_ms_per_stage": float(np.mean([float(r["planning_ms_per_stage"]) for r in g])),
            "runs": float(len(g)),
        }
    return out


def summary_text(summary: dict[tuple[str, int, int], dict[str, float]]) -> str:
    """Per map, two markdown tables NU x H: mean coverage % and mean turns per UAV (Fig. 6a, 6b),
    and the mean planning time per stage by H."""
    lines = []
    for map_name in sorted({k[0] for k in summary}):
        keys = [k for k in summary if k[0] == map_name]
        horizons = sorted({k[2] for k in keys})
        fleets = sorted({k[1] for k in keys})
        head = "| NU | " + " | ".join(f"H={h}" for h in horizons) + " |"
        rule = "|---|" + "---|" * len(horizons)
        for metric, title in (("coverage_pct", "mean coverage %"), ("turns_per_uav", "mean turns per UAV")):
            lines += [f"{map_name}: {title}", "", head, rule]
            for n in fleets:
                cells = [
                    f"{summary[(map_name, n, h)][metric]:.2f}" if (map_name, n, h) in summary else "-" for h in horizons
                ]
                lines.append(f"| {n} | " + " | ".join(cells) + " |")
            lines.append("")
        times = [np.mean([summary[k]["planning_ms_per_stage"] for k in keys if k[2] == h]) for h in horizons]
        lines += [f"{map_name}: mean planning ms per stage", "", "| H | " + " | ".join(map(str, horizons)) + " |", rule]
        lines.append("| ms | " + " | ".join(f"{t:.2f}" for t in times) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_paths(plot: str, map_name: str) -> tuple[Path, Path]:
    """--plot DIR -> DIR/<map>-coverage.png, DIR/<map>-turns.png; --plot PREFIX -> PREFIX-<map>-... ."""
    if Path(plot).is_dir():
        base = Path(plot) / map_name
    else:
        base = Path(f"{plot}-{map_name}")
    return Path(f"{base}-coverage.png"), Path(f"{base}-turns.png")


def _parse_ints(text: str, option: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise PlannerError(f"{option} {text}: not a comma-separated list of integers, e.g. 2,3,4,5") from None
    if not values or min(values) < 1:
        raise PlannerError(f"{option} {text}: every value must be >= 1")
    return sorted(set(values))


def sweep_main(args: argparse.Namespace) -> int:
    from planner.config import load_config

    check_jobs(args.jobs)
    uavs = _parse_ints(args.uavs, "--uavs")
    horizons = _parse_ints(args.horizon, "--horizon")
    maps = [m for text in args.maps for m in text.split(",") if m.strip()]
    if not maps:
        raise PlannerError("--maps: give at least one map")
    check_output_path(args.out, option="--out")
    if args.plot:
        for map_name in maps:
            check_output_path(plot_paths(args.plot, Path(map_name).stem)[0], option="--plot")
    base = load_config(args.config, stages=args.stages, optimizer=args.optimizer, fitness=args.fitness)
    tasks = build_tasks(maps, uavs, horizons, args.runs, base)
    check_scheduler(args.scheduler)
    done_rows = read_rows(args.out)
    done_keys = {row["run_key"] for row in done_rows}
    todo = [t for t in tasks if t.run_key not in done_keys]
    print(
        f"sweep: {plural(len(tasks), 'run')} ({len(maps)} map(s) x NU {','.join(map(str, uavs))} x H "
        f"{','.join(map(str, horizons))} x {plural(args.runs, 'seed')}), {plural(base.stages, 'stage')}, "
        f"{base.optimizer} + {base.fitness}; {len(tasks) - len(todo)} already in {args.out}, {len(todo)} to run "
        + (f"on the Dask cluster at {args.scheduler}" if args.scheduler else f"with --jobs {args.jobs}"),
        flush=True,
    )
    new_file = not done_rows and not (Path(args.out).exists() and Path(args.out).stat().st_size)
    started = time.perf_counter()
    try:
        out = open(args.out, "a", encoding="utf-8", newline="")
    except OSError as exc:
        raise PlannerError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
    with out:
        writer = csv.DictWriter(out, fieldnames=CSV_COLUMNS, lineterminator="\n")
        if new_file:
            writer.writeheader()
            out.flush()

        def append(task: SweepTask, row: dict[str, str]) -> None:
            try:
                writer.writerow(row)
                out.flush()
            except OSError as exc:  # a full disk: the runs not yet started are not started
                raise PlannerError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None

        new_rows = run_tasks(run_one, todo, jobs=args.jobs, scheduler=args.scheduler, desc="sweep", on_result=append)
    wall_s = time.perf_counter() - started
    wanted = {t.run_key for t in tasks}
    rows = [r for r in done_rows if r["run_key"] in wanted] + list(new_rows)
    summary = summarise(rows)
    print(f"{plural(len(new_rows), 'run')} in {wall_s:.1f} s wall; rows in {args.out}")
    print()
    print(summary_text(summary))
    if args.plot:
        from planner.replay.plot import plot_sweep

        for map_name in sorted({k[0] for k in summary}):
            of_map = {(n, h): v for (m, n, h), v in summary.items() if m == map_name}
            for path, metric in zip(plot_paths(args.plot, map_name), ("coverage_pct", "turns_per_uav")):
                plot_sweep(
                    path, of_map, metric, title=f"{map_name}: {base.optimizer} + {base.fitness}, {base.stages} stages"
                )
                print(f"wrote plot {path}")
    return 0
