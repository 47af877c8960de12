"""planner.study.engine (in process, process pool, Dask cluster) and `planner sweep` (Fig. 6): rows,
resume, refusals, summary, plots; the same rows on a Dask LocalCluster as on the process pool."""

from __future__ import annotations

import csv
import os

import pytest

from benchmarks import table1
from planner.cli import main
from planner.errors import PlannerError
from planner.replay.plot import sweep_figure
from planner.study.engine import TaskError, run_tasks
from planner.study.sweep import CSV_COLUMNS, read_rows, summarise

# A tiny sweep: DE with a small population, a few stages, small H.
TINY_CONFIG = "population_size: 10\ngenerations: 5\n"
TINY = ["--uavs", "2,3", "--horizon", "3,5", "--runs", "2", "--stages", "3"]


def _square(x: int) -> int:
    return x * x


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is refused")
    return x


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _results(rows) -> list[tuple]:
    """Every column but the machine-dependent planning time, sorted: what must not depend on where a run ran."""
    return sorted(tuple(v for k, v in r.items() if k != "planning_ms_per_stage") for r in rows)


@pytest.fixture
def tiny_cfg(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY_CONFIG)
    return str(path)


# --- the engine ----------------------------------------------------------------------------------


@pytest.mark.parametrize("jobs", [1, 2])
def test_engine_returns_results_in_task_order_and_reports_each(jobs):
    seen = []
    out = run_tasks(_square, range(7), jobs=jobs, on_result=lambda t, r: seen.append((t, r)))
    assert out == [x * x for x in range(7)]
    assert sorted(seen) == [(x, x * x) for x in range(7)]


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_task_loses_no_other_result_and_is_named(jobs, capsys):
    seen = []
    with pytest.raises(TaskError) as exc:
        run_tasks(_fails_on_three, [1, 2, 3, 4, 5], jobs=jobs, desc="demo", on_result=lambda t, r: seen.append(t))
    assert sorted(seen) == [1, 2, 4, 5]
    assert "1 of 5 tasks failed" in str(exc.value) and "task 3 (3)" in str(exc.value)
    assert "ValueError: three is refused" in str(exc.value)
    assert [(i, t) for i, t, _ in exc.value.failures] == [(2, 3)]


def test_engine_refuses_a_negative_jobs():
    with pytest.raises(PlannerError, match="--jobs -1"):
        run_tasks(_square, [1], jobs=-1)


def test_engine_without_distributed_says_which_extra(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_distributed(name, *args, **kwargs):
        if name.split(".")[0] == "distributed":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    with pytest.raises(PlannerError, match=r"\[cluster\]"):
        run_tasks(_square, [1], scheduler="tcp://127.0.0.1:1")


# --- planner sweep -------------------------------------------------------------------------------


def test_sweep_rows_summary_resume_and_plots(tmp_path, tiny_cfg, capsys):
    out = tmp_path / "sweep.csv"
    args = ["sweep", *TINY, "--config", tiny_cfg, "--out", str(out), "--jobs", "2"]
    assert main([*args, "--plot", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    rows = _rows(out)
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 2 * 2 * 2
    assert {(r["uavs"], r["horizon"], r["seed"]) for r in rows} == {(n, h, s) for n in "23" for h in "35" for s in "01"}
    assert {r["optimizer"] for r in rows} == {"de"} and {r["stages"] for r in rows} == {"3"}
    assert len({r["run_key"] for r in rows}) == len(rows)
    for r in rows:
        assert 0 < float(r["coverage_pct"]) <= 100 and float(r["turns_per_uav"]) >= 0
    # the summary: the mean coverage per NU x H of the rows
    summary = summarise(rows)
    assert "circle: mean coverage %" in text and "| NU | H=3 | H=5 |" in text
    assert (
        f"| 2 | {summary[('circle', 2, 3)]['coverage_pct']:.2f} | {summary[('circle', 2, 5)]['coverage_pct']:.2f} |"
        in text
    )
    assert (tmp_path / "circle-coverage.png").stat().st_size > 0 and (tmp_path / "circle-turns.png").stat().st_size > 0

    # rerun: every run is there, nothing runs, the file is unchanged
    before = out.read_bytes()
    assert main(args) == 0
    assert "8 already in" in capsys.readouterr().out and out.read_bytes() == before

    # interrupted: the last two rows lost, one more cut off mid-write; the rerun gives the same rows
    lines = before.decode().splitlines(keepends=True)
    out.write_text("".join(lines[:-3]) + lines[-3][:10])
    assert main([*args, "--jobs", "1"]) == 0
    captured = capsys.readouterr()
    assert "dropping an unfinished last line" in captured.err and "5 already in" in captured.out
    assert _results(_rows(out)) == _results(rows)

    # more seeds: only the new ones run; the old rows stay
    assert main([*args[:-2], "--runs", "3"]) == 0
    assert "8 already in" in capsys.readouterr().out and len(_rows(out)) == 12


def test_sweep_keys_every_parameter_that_changes_a_result(tmp_path, tiny_cfg, capsys):
    out = tmp_path / "sweep.csv"
    base = ["sweep", "--uavs", "2", "--horizon", "3", "--runs", "1", "--stages", "2", "--out", str(out), "--jobs", "1"]
    assert main([*base, "--config", tiny_cfg]) == 0
    other = tmp_path / "other.yaml"
    other.write_text(TINY_CONFIG + "comm_distance_cells: 5\n")
    assert main([*base, "--config", str(other)]) == 0  # another config: another run
    assert main([*base, "--config", tiny_cfg, "--fitness", "paper"]) == 0
    assert main([*base, "--config", tiny_cfg, "--optimizer", "exact"]) == 0
    capsys.readouterr()
    rows = _rows(out)
    assert len(rows) == 4 and len({r["run_key"] for r in rows}) == 4
    assert [r["fitness"] for r in rows][2] == "paper" and rows[3]["optimizer"] == "exact"


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--optimizer", "exact", "--horizon", "7,9,11"], "--horizon 11: the exact optimiser"),
        (["--uavs", "2,x"], "--uavs 2,x"),
        (["--horizon", "0"], "--horizon 0"),
        (["--runs", "0"], "--runs 0"),
        (["--maps", "atlantis"], "atlantis"),
        (["--stages", "0"], "stages"),
        (["--jobs", "-2"], "--jobs -2"),
        (["--plot", "/nonexistent/fig6"], "--plot"),
    ],
)
def test_sweep_refuses_bad_input_in_one_line(tmp_path, capsys, argv, words):
    out = tmp_path / "s.csv"
    assert main(["sweep", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and "Traceback" not in err[0], err
    assert not out.exists()


@pytest.mark.parametrize(
    "content, words",
    [
        ("name,score\nx,1\n", "not a sweep CSV"),
        (
            ",".join(CSV_COLUMNS) + "\ncircle,2,3,0,de,guided,3,abc,1.0,2.0,0123456789abcdef\n",
            "line 2 is not a sweep row",
        ),
        (",".join(CSV_COLUMNS) + "\ncircle,2,3\n", "line 2 is not a sweep row"),
    ],
)
def test_sweep_refuses_a_foreign_or_corrupt_csv(tmp_path, capsys, content, words):
    out = tmp_path / "s.csv"
    out.write_text(content)
    assert main(["sweep", *TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert out.read_text() == content


def test_sweep_with_an_unreachable_scheduler_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import socket

    pytest.importorskip("distributed")
    monkeypatch.setattr("planner.study.engine.CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port the OS gave and nobody listens on any more
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "s.csv"
    assert main(["sweep", *TINY, "--out", str(out), "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--scheduler tcp://127.0.0.1:{port}: cannot reach the Dask scheduler" in err[0], err
    assert not out.exists()


def test_read_rows_of_a_binary_file(tmp_path):
    path = tmp_path / "x.csv"
    path.write_bytes(b"\xff\xfe\x00garbage\n")
    with pytest.raises(PlannerError, match="not UTF-8"):
        read_rows(path)


def test_sweep_figure_has_a_line_per_fleet_size():
    summary = {(n, h): {"coverage_pct": 50.0 + n + h, "coverage_std": 1.0} for n in (2, 3, 5) for h in (3, 5, 7)}
    fig = sweep_figure(summary, "coverage_pct", title="circle")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["NU = 2", "NU = 3", "NU = 5"]
    assert ax.get_xlabel() == "plan steps H" and ax.get_ylabel() == "coverage (%)"
    with pytest.raises(PlannerError, match="unknown metric"):
        sweep_figure(summary, "speed")


# --- the same rows on a Dask cluster -------------------------------------------------------------


@pytest.fixture(scope="module")
def local_cluster():
    distributed = pytest.importorskip("distributed", reason="needs the [cluster] extra (dask, distributed)")
    # the workers are new processes: they import planner from this source tree, as the pool's do
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = root + (os.pathsep + old if old else "")
    try:
        with distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, scheduler_port=0, dashboard_address=":0"
        ) as cluster:
            yield cluster.scheduler_address
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def test_a_sweep_on_a_local_cluster_gives_the_process_pool_rows(tmp_path, tiny_cfg, local_cluster, capsys):
    pool, dask = tmp_path / "pool.csv", tmp_path / "dask.csv"
    assert main(["sweep", *TINY, "--config", tiny_cfg, "--out", str(pool), "--jobs", "2"]) == 0
    assert main(["sweep", *TINY, "--config", tiny_cfg, "--out", str(dask), "--scheduler", local_cluster]) == 0
    assert "on the Dask cluster at tcp://" in capsys.readouterr().out
    assert len(_rows(dask)) == 8
    assert _results(_rows(dask)) == _results(_rows(pool))


def test_bench_on_a_local_cluster_gives_the_process_pool_table(tmp_path, tiny_cfg, local_cluster, capsys):
    def table(*extra):
        out = tmp_path / "t.md"
        assert (
            table1.main(
                [
                    "--runs",
                    "2",
                    "--stages",
                    "2",
                    "--maps",
                    "circle",
                    "--config",
                    tiny_cfg,
                    "--out",
                    str(out),
                    *extra,
                ]
            )
            == 0
        )
        # the coverage columns (mean, std, best) of every variant; planning time depends on the machine
        return [line.split("|")[1:6] for line in out.read_text().splitlines() if line.startswith("| circle")]

    pool = table("--jobs", "2")
    dask = table("--scheduler", local_cluster)
    capsys.readouterr()
    assert len(pool) == 4 and dask == pool


def test_engine_on_a_local_cluster_reports_a_failing_task(local_cluster):
    seen = []
    with pytest.raises(TaskError, match="task 3 \\(3\\)"):
        run_tasks(_fails_on_three, [1, 2, 3, 4], scheduler=local_cluster, on_result=lambda t, r: seen.append(r))
    assert sorted(seen) == [1, 2, 4]
