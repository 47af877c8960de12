"""Smoke test of benchmarks.scheduler: both schedulers in their children, the table of BENCHMARKS.md."""

from __future__ import annotations

from pathlib import Path

from benchmarks import scheduler

ROOT = Path(__file__).resolve().parents[2]


def _tables(text: str) -> list[list[str]]:
    return [line for line in text.splitlines() if line.startswith("| vehicles |")]


def test_bench_scheduler_prints_the_table_of_benchmarks_md(capsys):
    assert scheduler.main(["--map", "circle", "--vehicles", "3", "--stages", "1", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    doc = (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8").split("\n## Serve's scheduler on packed maps\n")[1]
    assert _tables(out)[0] == _tables(doc)[0]
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| 3 |")]
    assert [r[1].strip() for r in rows] == ["packed", "dense"] and rows[0][-1].strip() == "yes"
    assert "3 vehicles: 1 stage, 3 plans," in out
