"""Plans pinned before the restructuring: a seed fixes a run, and moving code must not move a path.

Each case runs the installed CLI (`python -m planner run`), so the pin holds whatever the package layout.
The hash is of the JSON `paths` list (every cell flown, start first); coverage is pinned beside it.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CASES = [
    (["--map", "maps/circle.yaml", "--stages", "30", "--seed", "0"], "d7118b1000ad6bf9", 0.609674),
    (["--map", "maps/rectangle.yaml", "--stages", "20", "--seed", "3", "--fitness", "guided"], "91a52f07e184168f", 0.527381),
    (
        ["--map", "maps/nonconvex.yaml", "--stages", "20", "--seed", "1", "--fitness", "paper", "--optimizer", "de"],
        "a98756edd0a1b186",
        0.39695,
    ),
    (
        ["--map", "maps/island.png", "--stages", "15", "--seed", "2", "--config", "configs/territory.yaml"],
        "ad8fc47676ae0fa0",
        0.542935,
    ),
    (["--map", "maps/malta.png", "--stages", "10", "--seed", "0", "--uavs", "6", "--optimizer", "de"], "53a3c1b57a903f75", 0.583992),
]


@pytest.mark.parametrize(("argv", "digest", "coverage"), CASES, ids=[c[0][1].split("/")[-1] for c in CASES])
def test_plan_is_pinned(tmp_path: Path, argv: list[str], digest: str, coverage: float) -> None:
    out = tmp_path / "run.json"
    subprocess.run([sys.executable, "-m", "planner", "run", *argv, "--json", str(out), "-q"], cwd=ROOT, check=True)
    result = json.loads(out.read_text())
    assert hashlib.sha256(json.dumps(result["paths"]).encode()).hexdigest()[:16] == digest
    assert result["coverage"] == pytest.approx(coverage, abs=1e-6)
