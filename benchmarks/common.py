"""What the benchmarks share: the machine line, the serve benchmarks' options and figures, process
memory (RSS), child processes and deep object sizes, a measured cell in a child of its own, and the one way a
benchmark's command reports a bad value."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.study.offline import run_offline

__all__ = [
    "bench_main",
    "child_json",
    "child_pids",
    "deep_sizeof",
    "machine",
    "median_stage_ms",
    "rss_bytes",
    "serve_bench_parser",
    "serve_figures",
]


def bench_main(parser: argparse.ArgumentParser, run: Any, argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run ``run(args)``; a bad value is one line on stderr and exit code 2."""
    args = parser.parse_args(argv)
    try:
        return run(args)
    except PlannerError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2


def machine() -> str:
    return f"{os.cpu_count()} cores, Python {sys.version.split()[0]}, numpy {np.__version__}"


def serve_bench_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The options every serve benchmark (bench_flood, bench_live) shares: map, stages, UAVs, seed."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--map", default="circle", help="map name in maps/ or a path (default circle)")
    p.add_argument("--stages", type=int, default=40, help="stages per run (default 40)")
    p.add_argument("--uavs", type=int, default=4, dest="n_uavs", help="vehicles (default 4)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    return p


def serve_figures(result: Any, cpu_s: float, wall_s: float) -> dict[str, Any]:
    """One serve run's figures for a benchmark table: CPU and wall time, coverage, gaps, uploads."""
    return {
        "cpu_s": cpu_s,
        "wall_s": wall_s,
        "coverage": result.coverage,
        "gap_median_s": float(np.median(result.gaps_s)) if result.gaps_s else 0.0,
        "gap_max_s": float(np.max(result.gaps_s)) if result.gaps_s else 0.0,
        "uploads": result.uploads,
        "failed": result.upload_failures,
        "stages": len(result.coverage_per_stage),
    }


def median_stage_ms(map_path: Path, n_uavs: int, stages: int, **cfg_keys) -> float:
    cfg = PlannerConfig(n_uavs=n_uavs, stages=stages, **cfg_keys)
    mission_map = load_map(map_path)
    result = run_offline(mission_map.mission, mission_map.start_array(n_uavs), cfg)
    return 1000.0 * float(np.median(result.planning_time_per_stage_s))


def child_json(argv: list[str], what: str) -> dict[str, Any]:
    """Run `argv` (a benchmark's child) and read the JSON object it prints, with "rss_mb": that
    child's own peak RSS (os.wait4's ru_maxrss, not the max over all children). PlannerError
    naming `what` and the child's last stderr line if it fails."""
    with tempfile.TemporaryFile(mode="w+") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
        assert proc.stdout is not None
        out = proc.stdout.read()
        proc.stdout.close()
        _, status, usage = os.wait4(proc.pid, 0)
        code = os.waitstatus_to_exitcode(status)
        if code:
            err.seek(0)
            last = (err.read().strip().splitlines() or ["no output"])[-1]
            raise PlannerError(f"{what}: exit code {code}: {last}")
    row = json.loads(out)
    row["rss_mb"] = usage.ru_maxrss / 1024.0
    return row


def child_pids(pid: int) -> list[int]:
    """The live children of process `pid` (/proc/PID/task/PID/children); [] if it is gone."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as f:
            return [int(p) for p in f.read().split()]
    except (OSError, ValueError):
        return []


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process (VmRSS of /proc/PID/status); 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def deep_sizeof(obj: object, _seen: set[int] | None = None) -> int:
    """Bytes held by `obj` and everything it references through containers, dataclasses, slots and
    instance dicts (numpy arrays by nbytes); shared objects are counted once. Classes, modules and
    functions are not followed."""
    import dataclasses
    import types
    from array import array

    seen = set() if _seen is None else _seen
    field_names: dict[type, tuple[str, ...]] = {}
    total = 0
    stack = [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen or isinstance(o, (type, types.ModuleType, types.FunctionType, types.MethodType)):
            continue
        seen.add(id(o))
        names = field_names.get(type(o)) if dataclasses.is_dataclass(o) else None
        if names is None and dataclasses.is_dataclass(o):
            names = field_names[type(o)] = tuple(f.name for f in dataclasses.fields(type(o)))
        if names is not None and not hasattr(type(o), "__slots__"):
            # getsizeof (3.11+) would materialise its instance dict: its header and inline values instead
            total += type(o).__basicsize__ + 8 * len(names) + 16
        else:
            total += sys.getsizeof(o, 0)
        if isinstance(o, np.ndarray):  # getsizeof of an array that owns its data includes it
            continue
        if isinstance(o, (str, bytes, bytearray, int, float, bool, complex, array, memoryview)) or o is None:
            continue
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif names is not None:  # by field: reading __dict__ would materialise it (3.11+)
            stack.extend(getattr(o, name) for name in names)
        else:
            d = getattr(o, "__dict__", None)
            if isinstance(d, dict):
                stack.append(d)
            for klass in type(o).__mro__:
                for slot in getattr(klass, "__slots__", ()):
                    if hasattr(o, slot):
                        stack.append(getattr(o, slot))
    return total
