"""`python -m benchmarks.baselines` / `benchmarks.efficiency`: a smoke run on one map
with few stages, the measures they print, and bad input."""

import numpy as np
import pytest

from benchmarks import baselines, efficiency
from benchmarks.efficiency import planners, sd_conflicts, stages_to, turns_in
from planner import config
from planner.config import PlannerConfig
from planner.core.baselines import BASELINES, lower_bound_stages


def _table_rows(text):
    return [line.split(" | ") for line in text.splitlines() if line.startswith("| rectangle |")]


@pytest.mark.parametrize("flag, columns", [("--baselines", 5), ("--efficiency", 11)])
def test_smoke_one_map_few_stages(tmp_path, capsys, flag, columns):
    out = tmp_path / "table.md"
    argv = ["--maps", "rectangle", "--budget", "2", "--extend", "3", "--jobs", "1", "--out", str(out)]
    assert (baselines if flag == "--baselines" else efficiency).main(argv) == 0
    text = out.read_text()
    assert text in capsys.readouterr().out
    rows = _table_rows(text)
    names = [row[1] for row in rows]
    assert names[: len(planners(PlannerConfig()))] == planners(PlannerConfig())
    assert sum(name.startswith("lower bound") for name in names) == 2
    assert all(len(row) == columns for row in rows)
    # 3 stages cannot reach 95 %: every planner says "> 3"; the lower bound gives its stages
    assert all(row[3 if flag == "--baselines" else 2] == "> 3" for row in rows if not row[1].startswith("lower"))
    straight = next(row for row in rows if row[1].startswith("lower bound, straight"))
    assert int(straight[3 if flag == "--baselines" else 2]) == lower_bound_stages(4200, 0.95, 4, 7)


def test_every_mode_and_baseline_is_listed_and_a_new_fitness_shows_up(monkeypatch):
    names = planners(PlannerConfig())
    assert {"guided+exact", "guided+de", "paper+exact", "paper+de"} <= set(names)
    assert set(BASELINES) <= set(names)
    monkeypatch.setattr(config, "FITNESSES", config.FITNESSES + ("newmode",))
    assert {"newmode+exact", "newmode+de"} <= set(planners(PlannerConfig()))
    assert "guided+exact" not in planners(PlannerConfig(horizon_steps=11, optimizer="de"))  # 3^11: no exact


@pytest.mark.parametrize(
    "argv, what",
    [
        (["--budget", "0"], "--budget 0"),
        (["--budget", "5", "--extend", "4"], "--extend 4"),
        (["--maps", "nowhere"], "nowhere"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, argv, what):
    assert efficiency.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and what in err


def test_measures():
    assert stages_to([0.5, 0.95, 0.99], 0.95) == 2
    assert stages_to([0.5, 0.9], 0.95) is None
    # a path east, then north-east, north-east, east: two heading changes from a start heading east
    path = np.array([[[0, 0], [1, 0], [2, -1], [3, -2], [4, -2]]])
    assert turns_in(path, np.array([0]), 4).tolist() == [2]
    assert turns_in(path, np.array([2]), 1).tolist() == [1]  # start heading north, first move east
    two = np.array([[[0, 0], [1, 0], [2, 0]], [[4, 1], [3, 1], [3, 0]]])
    assert sd_conflicts(two, 1.5, 2) == 1  # step 2: (2, 0) and (3, 0)
