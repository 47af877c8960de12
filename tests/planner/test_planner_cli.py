"""`planner run` and its error paths: one line, exit code 2, no traceback."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from planner.cli import main

MAPS = Path(__file__).resolve().parents[2] / "maps"


def test_run_writes_json_and_a_real_png(tmp_path, capsys):
    out_json, out_png = tmp_path / "r.json", tmp_path / "r.png"
    rc = main(
        [
            "run",
            "--map",
            str(MAPS / "circle.yaml"),
            "--stages",
            "6",
            "--seed",
            "3",
            "-q",
            "--json",
            str(out_json),
            "--plot",
            str(out_png),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "coverage" in printed and "turns per UAV" in printed and "planning time" in printed
    data = json.loads(out_json.read_text())
    assert 0 < data["coverage"] <= 1 and len(data["coverage_per_stage"]) == 6
    assert len(data["planning_time_per_stage_s"]) == 6 and len(data["turns_per_uav"]) == 4
    assert data["mission_cells"] == 5024 and data["config"]["seed"] == 3
    assert data["coverage"] == data["coverage_per_stage"][-1]
    with Image.open(out_png) as im:
        assert im.format == "PNG" and im.size[0] > 800


def test_run_de_paper_on_the_island(tmp_path, capsys):
    assert (
        main(
            [
                "run",
                "--map",
                str(MAPS / "island.png"),
                "--stages",
                "3",
                "--optimizer",
                "de",
                "--fitness",
                "paper",
                "--uavs",
                "2",
                "-q",
            ]
        )
        == 0
    )
    assert "DE exact optimum" in capsys.readouterr().out


def _error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    return err[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys):
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes((MAPS / "island.png").read_bytes()[:60])
    empty = tmp_path / "sea.png"
    Image.fromarray(np.full((10, 10), 255, dtype=np.uint8)).save(empty)
    outside = tmp_path / "outside.yaml"
    outside.write_text(
        "grid_size_cells: [20, 20]\nregion: {type: circle, centre: [10, 10], radius: 5}\n"
        "starts: [{cell: [30, 3], heading: E}]\n"
    )
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text("crossover_rate: 7\n")
    cases = [
        (["run", "--map", str(tmp_path / "missing.png")], "missing.png"),
        (["run", "--map", str(corrupt)], "corrupt.png"),
        (["run", "--map", str(empty)], "no mission cells"),
        (["run", "--map", str(outside)], "outside.yaml"),
        (["run", "--map", str(MAPS / "circle.yaml"), "--uavs", "0"], "--uavs: must be >= 1"),
        (["run", "--map", str(MAPS / "circle.yaml"), "--config", str(bad_cfg)], "crossover_rate"),
        (["run", "--map", str(MAPS / "circle.yaml"), "--seed", "x"], "--seed"),
        (["run", "--map", str(MAPS / "circle.yaml"), "--grid-size", "big"], "grid size"),
        (["sweep", "--maps", "atlantis", "--out", str(tmp_path / "x.csv")], "atlantis"),
    ]
    for argv, needle in cases:
        with pytest.raises(SystemExit) as exc_info:
            sys.exit(main(argv))
        assert exc_info.value.code == 2, argv
        assert needle in _error_line(capsys), argv


def test_console_script_exit_code():
    proc = subprocess.run(
        [sys.executable, "-m", "planner.cli", "run", "--map", "nowhere.png"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "planner: error: map nowhere.png: no such file"
