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


def test_serve_s_scheduler_holds_within_the_memory_formula_on_a_big_map(capsys):
    """planner.budget refuses serve's grids by n / 8 + 4.5 B a padded cell: the packed scheduler's
    traced peak on 2,000^2 stays within it, plus a part that does not grow with the map (the
    process allowance holds it). The dense scheduler it replaced needed 74 B a cell here."""
    from planner import budget
    from planner.config import PlannerConfig

    assert scheduler.main(["--square", "2000", "--vehicles", "16", "--stages", "2", "--memory"]) == 0
    out = capsys.readouterr().out
    doc = (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8").split("\n## Serve's scheduler on packed maps\n")[1]
    assert _tables(out)[0] == _tables(doc)[1]
    row = next(line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| 16 |"))
    peak_mb, formula_mb = float(row[1]), float(row[3])
    padded = budget.padded_cells(2000, 2000, PlannerConfig(n_uavs=16))
    assert formula_mb == round(padded * (16 / 8 + 4.5) / 1e6, 1)
    assert 0.3 * formula_mb < peak_mb < formula_mb + 30.0, (peak_mb, formula_mb)
