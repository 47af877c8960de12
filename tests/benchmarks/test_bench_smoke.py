"""Smoke tests of the Table 1, speed and serve benchmarks with few stages, its tables as
BENCHMARKS.md ("Planning speed and memory") shows them, and its maps found in an installed wheel (issue 10, item 7)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from benchmarks import linear, serve, speed, table1
from benchmarks.table1 import VARIANTS
from planner.catalogue import maps_dir

ROOT = Path(__file__).resolve().parents[2]


def _markdown_tables(text: str) -> list[list[list[str]]]:
    """Every markdown table of ``text``: its rows, each a list of stripped cells."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            current.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def _section(text: str, heading: str) -> str:
    return text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


def test_bench_runs_1_with_few_stages(tmp_path, capsys):
    out = tmp_path / "t.md"
    assert table1.main(["--runs", "1", "--stages", "2", "--maps", "circle", "--jobs", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "1 run (seeds 0-0) x 2 stages, 4 UAVs" in printed
    (table,) = _markdown_tables(out.read_text())
    assert [row[:2] for row in table[2:]] == [["circle", v] for v in VARIANTS]
    for row in table[2:]:
        assert 0.0 < float(row[2]) < 100.0 and row[3] == "0.00"  # one run: no spread


def test_bench_linear_with_one_stage(capsys):
    assert linear.main(["--stages", "1", "--repeats", "1"]) == 0
    printed = capsys.readouterr().out
    (table,) = _markdown_tables(printed)
    assert [(row[0], row[2]) for row in table[2:]] == [("100 x 100", "4"), ("400 x 400", "16"), ("1,000 x 1,000", "64")]
    assert "(target <= 16x:" in printed
    assert linear.main(["--stages", "0"]) == 2


def test_bench_speed_prints_the_tables_of_benchmarks_md(capsys):
    """--stages 1: every measurement once; the three tables have the columns and rows of BENCHMARKS.md."""
    assert speed.main(["--stages", "1"]) == 0
    got = _markdown_tables(capsys.readouterr().out)
    doc = _markdown_tables(_section((ROOT / "BENCHMARKS.md").read_text(encoding="utf-8"), "Planning speed and memory"))
    assert len(got) == len(doc) == 3
    figures, by_h, by_nu = got
    # the figure table: the same header, the same figures (the doc's are of 100-stage runs), a number in each
    assert figures[:2] == doc[0][:2]
    assert [r[0].replace("1-stage", "100-stage") for r in figures[2:]] == [r[0] for r in doc[0][2:]]
    assert [r[2] for r in figures[2:]] == [r[2] for r in doc[0][2:]]  # the targets
    assert all(re.fullmatch(r"\d+\.\d\d (ms|s)(, peak RSS \d+ MB)?", r[1]) for r in figures[2:]), figures
    # growth with H: the doc's columns are a prefix (the code goes on to H = 15); exact stops at 9
    assert by_h[0][: len(doc[1][0])] == doc[1][0] and by_h[0][-1] == "15"
    assert [r[0] for r in by_h] == [r[0] for r in doc[1]]
    exact, de = by_h[2], by_h[3]
    assert all(v == "-" for v in exact[8:]) and all(re.fullmatch(r"\d+\.\d\d", v) for v in exact[1:8] + de[1:])
    # growth with NU: the same table
    assert by_nu[0] == doc[2][0] and [r[0] for r in by_nu] == [r[0] for r in doc[2]]


def test_bench_serve_with_few_stages(capsys):
    assert serve.main(["--maps", "circle", "--stages", "2"]) == 0
    (table,) = _markdown_tables(capsys.readouterr().out)
    (row,) = table[2:]
    assert row[0] == "circle" and float(row[1]) > 0 and float(row[2]) > 0
    assert row[-1] == "yes"  # the log holds every frame sent and received


def test_bench_stages_must_be_positive(tmp_path, capsys):
    assert speed.main(["--stages", "0"]) == 2
    assert "--stages 0" in capsys.readouterr().err


def test_maps_dir_is_the_source_trees_maps_in_a_checkout():
    assert maps_dir() == ROOT / "maps"


def test_an_installed_wheel_finds_its_maps(tmp_path):
    """Build the wheel, unpack it as site-packages would hold it, and run `planner run --map circle` from
    elsewhere with only it on the path: the canonical maps come from the package data."""
    # a copy of the tree: pip builds in it (build/, *.egg-info), and no stale build/ of the checkout is packed
    source = tmp_path / "source"
    shutil.copytree(
        ROOT,
        source,
        ignore=lambda folder, names: [
            *shutil.ignore_patterns(".git", "build", "dist", "*.egg-info", "__pycache__", ".*cache", ".hypothesis", ".venv")(
                folder, names
            ),
            *(["logs"] if Path(folder) == ROOT else []),  # the recordings, not mission_io/logs
        ],
    )
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"), str(source)],
        capture_output=True,
        text=True,
    )
    if build.returncode and "No matching distribution found" in build.stderr:  # no index to fetch setuptools
        pytest.skip("pip cannot fetch the build backend (offline)")
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("decsmu_planner-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    names = sorted(p.name for p in (site / "planner" / "canonical_maps").iterdir() if p.suffix in (".yaml", ".png"))
    assert names == sorted(p.name for p in (ROOT / "maps").iterdir() if p.suffix in (".yaml", ".png"))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run(
        [sys.executable, "-c", "import planner.catalogue as c; print(c.__file__); print(c.maps_dir())"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env=env,
        check=True,
    ).stdout.split()
    assert where == [str(site / "planner" / "catalogue.py"), str(site / "planner" / "canonical_maps")]
    run = subprocess.run(
        [sys.executable, "-m", "planner", "run", "--map", str(site / "planner" / "canonical_maps" / "circle.yaml")]
        + ["--stages", "1", "-q", "--json", "r.json"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    assert json.loads((elsewhere / "r.json").read_text())["mission_cells"] == 5024
    assert not (site / "benchmarks").exists()  # the benchmarks stay in the source tree
