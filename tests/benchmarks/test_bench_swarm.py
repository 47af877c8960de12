"""Smoke test of benchmarks.swarm: a real `planner serve` run measured from outside, the table of BENCHMARKS.md."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import swarm

ROOT = Path(__file__).resolve().parents[2]


def _header(text: str) -> str:
    return next(line for line in text.splitlines() if line.startswith("| UAVs |"))


def test_bench_swarm_measures_serve_and_its_vehicle_process(capsys, tmp_path):
    rows = tmp_path / "rows.json"
    argv = ["--map", str(ROOT / "maps" / "circle.yaml"), "--sizes", "3", "--stages", "2", "--json", str(rows)]
    assert swarm.main(argv) == 0
    out = capsys.readouterr().out
    doc = (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8").split("\n## Swarms in the closed loop\n")[1]
    assert _header(out) == _header(doc)
    [row] = json.loads(rows.read_text())
    assert (row["exit"], row["stages"], row["failed"], row["lost"], row["vehicle_processes"]) == (0, 2, 0, 0, 1)
    assert row["serve_cpu_s"] > 0 and row["serve_rss_mb"] > 50 and row["vehicles_rss_mb"][0] > 10
    assert 0 < row["effective_speedup"] <= row["nominal_speedup"] * 1.001
