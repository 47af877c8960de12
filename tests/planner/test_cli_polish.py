"""The CLI's words: --help defaults, --version, "wrote" lines, plurals, option names in errors,
the damaged-log line and progress without a terminal (issue 12, item 3)."""

import argparse
import io
import json
import os
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from decsmu_base.text import plural
from planner.cli import build_parser, main
from planner.config import PlannerConfig
from planner.progress import PlainProgress, progress

ROOT = Path(__file__).resolve().parents[2]
CIRCLE = str(ROOT / "maps" / "circle.yaml")


def _planner(*argv, **kwargs):
    """`python -m planner ...` from the source tree, stderr a pipe (not a terminal)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "planner", *argv], capture_output=True, text=True, cwd=ROOT, env=env, **kwargs
    )


def _error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def _subparsers():
    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


# --- --help and --version ------------------------------------------------------------------------


def test_every_option_of_every_subcommand_says_what_it_does_and_its_default():
    commands = _subparsers()
    assert set(commands) == {"run", "serve", "sweep", "keygen", "replay"}
    for name, sub in commands.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction) or not action.option_strings:
                continue
            said = "required" if action.required else "default"
            assert action.help and said in action.help, (name, action.option_strings, action.help)


@pytest.mark.parametrize("command", ["run", "serve"])
def test_config_option_defaults_come_from_planner_config(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    d = PlannerConfig()
    for option, default in [
        ("--seed SEED", d.seed),
        ("--optimizer {exact,de}", d.optimizer),
        ("--fitness {guided,paper,territory}", d.fitness),
        ("--uavs N", d.n_uavs),
        ("--stages N", d.stages),
    ]:
        entry = text.split(f" {option} ", 1)[1].split(" --", 1)[0]
        assert f"(default {default})" in entry, (option, entry)


def test_version_is_the_installed_package_version():
    proc = _planner("--version")
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"planner {version('decsmu-planner')}"


# --- what run and serve say they wrote ---------------------------------------------------------


def test_run_says_what_it_wrote_with_singular_counts(tmp_path, capsys):
    out_json, out_png = tmp_path / "r.json", tmp_path / "r.png"
    argv = ["run", "--map", CIRCLE, "--uavs", "1", "--stages", "1", "-q", "--json", str(out_json)]
    assert main([*argv, "--plot", str(out_png)]) == 0
    out = capsys.readouterr().out
    assert f"\nwrote JSON {out_json}\n" in out and f"\nwrote plot {out_png}\n" in out
    assert ": 5024 mission cells, 1 UAV, 1 stage, optimizer" in out
    assert out_json.is_file() and out_png.is_file()
    assert len(json.loads(out_json.read_text())["paths"]) == 1


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """One short `planner serve` (2 vehicles, 2 stages) in a subprocess: its output and files."""
    tmp = tmp_path_factory.mktemp("serve")
    files = {"json": tmp / "s.json", "plot": tmp / "s.png", "log": tmp / "s.mcap"}
    proc = _planner(
        "serve",
        "--map",
        CIRCLE,
        "--uavs",
        "2",
        "--stages",
        "2",
        *(x for key, path in files.items() for x in (f"--{key}", str(path))),
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    return proc, files


def test_serve_says_what_it_wrote(served):
    proc, files = served
    lines = proc.stdout.splitlines()
    for what, key in [("log", "log"), ("JSON", "json"), ("plot", "plot")]:
        assert f"wrote {what} {files[key]}" in lines, proc.stdout
        assert files[key].stat().st_size > 0
    assert "finished 2 of 2 stages" in lines
    assert re.search(r"^missions +\d+ uploaded, (1 retry|\d+ retries), \d+ failed;", proc.stdout, re.M)


def test_serve_json_has_the_flown_paths(served):
    _, files = served
    data = json.loads(files["json"].read_text())
    paths = data["paths"]
    h = data["config"]["horizon_steps"]
    assert len(paths) == 2
    for path in paths:
        assert len(path) >= 2 * h  # every stage's H new waypoints, in order
        assert all(isinstance(c, int) for cell in path for c in cell) and all(len(cell) == 2 for cell in path)
        steps = {(b[0] - a[0], b[1] - a[1]) for a, b in zip(path, path[1:])}
        assert steps and all(max(abs(dc), abs(dr)) == 1 for dc, dr in steps)  # one cell a move


def test_serve_progress_without_a_terminal_is_plain_lines(served):
    proc, _ = served
    assert "\r" not in proc.stderr
    assert re.search(r"^stage 2/2 \(\d+ s\), coverage \d+\.\d+ %, vehicles alive 2/2", proc.stderr, re.M), proc.stderr


# --- plurals ---------------------------------------------------------------------------------


def test_plural():
    assert [plural(n, "cell") for n in (0, 1, 2)] == ["0 cells", "1 cell", "2 cells"]
    assert (plural(1, "retry"), plural(5, "retry"), plural(2, "day")) == ("1 retry", "5 retries", "2 days")
    assert plural(2, "worker process", "worker processes") == "2 worker processes"


# --- errors name what the user typed --------------------------------------------------------------


def test_a_map_that_is_a_directory_says_so(tmp_path, capsys):
    (tmp_path / "x.png").mkdir()
    for folder in (tmp_path / "x.png", tmp_path):
        with pytest.raises(SystemExit) as exc:
            sys.exit(main(["run", "--map", str(folder), "-q"]))
        assert exc.value.code == 2
        assert _error_line(capsys) == f"planner: error: map {folder}: is a directory"


def test_a_bad_option_value_names_the_option_not_the_config_key(tmp_path, capsys):
    proc = _planner("run", "--map", CIRCLE, "--stages", "-5")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == "planner: error: --stages: must be >= 1 (got -5)\n"
    for argv, needle in [
        (["--uavs", "0"], "planner: error: --uavs: must be >= 1 (got 0)"),
        (["--seed", "-1"], "planner: error: --seed: must be >= 0 (got -1)"),
    ]:
        assert main(["run", "--map", CIRCLE, "-q", *argv]) == 2
        assert _error_line(capsys) == needle
    assert main(["serve", "--map", CIRCLE, "--speedup", "0"]) == 2
    assert _error_line(capsys).startswith("planner: error: --speedup: must be in [0.1, 1000]")
    # the same value from a config file is the file's key
    cfg = tmp_path / "c.yaml"
    cfg.write_text("stages: -5\n")
    assert main(["run", "--map", CIRCLE, "-q", "--config", str(cfg)]) == 2
    assert _error_line(capsys) == "planner: error: config key 'stages': must be >= 1 (got -5)"


def test_a_bad_vehicle_url_is_one_line_and_leaves_no_log_and_no_thread(tmp_path, capsys):
    import threading

    log = tmp_path / "x.mcap"
    argv = ["serve", "--map", CIRCLE, "--vehicle", "udpout:127.0.0.1:notaport", "--log", str(log), "--foxglove", "0"]
    assert main(argv) == 2
    assert (
        _error_line(capsys) == "planner: error: endpoint 'udpout:127.0.0.1:notaport': port 'notaport' is not a number"
    )
    assert not log.exists()  # checked before the log (and the live view) is opened
    assert [t.name for t in threading.enumerate() if t.name in ("foxglove-live", "mcap-flush")] == []


# --- a damaged log ---------------------------------------------------------------------------------


def test_a_damaged_footer_is_damage_not_a_cut(served, tmp_path, capsys):
    _, files = served
    whole = files["log"].read_bytes()
    damaged = bytearray(whole)
    damaged[len(whole) - 8 - 29] ^= 0xFF  # the Footer's opcode (29 bytes before the closing magic)
    log = tmp_path / "footer.mcap"
    log.write_bytes(bytes(damaged))
    assert main(["replay", str(log)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("DAMAGED"))
    assert f"damaged: bytes {len(whole) - 37}-{len(whole)} unreadable (unknown record opcode" in line
    assert "ends early" not in line and "0 chunks" not in line and "0 messages" not in line

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) - 20])  # a real cut still reads as one
    assert main(["replay", str(cut)]) == 0
    assert "truncated: the file ends early" in capsys.readouterr().out


# --- progress without a terminal ------------------------------------------------------------------


def test_run_progress_without_a_terminal_is_a_plain_line():
    proc = _planner("run", "--map", CIRCLE, "--uavs", "2", "--stages", "3")
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr
    assert re.fullmatch(r"circle: stage 3/3 \(\d+ s\), coverage \d+\.\d\d %\n", proc.stderr), proc.stderr


def test_bench_progress_without_a_terminal(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("stages: 2\nn_uavs: 2\npopulation_size: 8\ngenerations: 4\n")
    out = tmp_path / "t.md"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.table1", "--runs", "1", "--maps", "circle", "--jobs", "1"]
        + ["--config", str(cfg), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr and re.search(r"^bench: run 4/4 \(\d+ s\)$", proc.stderr, re.M), proc.stderr
    assert "Table 1 protocol: 1 run (seeds 0-0) x 2 stages, 2 UAVs" in proc.stdout


def test_plain_progress_prints_every_interval_and_at_the_end(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr("planner.progress.time.monotonic", lambda: clock[0])
    out = io.StringIO()
    with progress(100, desc="stage", unit="stage", file=out, interval_s=5.0) as bar:
        assert isinstance(bar, PlainProgress)
        for k in range(1, 101):
            clock[0] += 0.25  # 4 stages a second: a line every 20 stages
            bar.set_postfix_str(f"coverage {k / 2:.1f} %")
            bar.update(1)
    lines = out.getvalue().splitlines()
    assert lines[0] == "stage 20/100 (5 s), coverage 10.0 %"
    assert lines[-1] == "stage 100/100 (25 s), coverage 50.0 %"
    assert len(lines) == 5 and "\r" not in out.getvalue()


def test_progress_on_a_terminal_is_tqdm(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    from tqdm import tqdm

    with progress(3, desc="x", unit="stage", file=Tty()) as bar:
        assert isinstance(bar, tqdm)
    with progress(3, desc="x", unit="stage", file=io.StringIO(), disable=True) as bar:  # -q: silent either way
        assert isinstance(bar, tqdm)


def test_an_error_inside_the_progress_block_is_the_only_line(tmp_path):
    # no vehicle answers on a closed port: the error is one line, with no progress line before it
    proc = _planner(
        "serve", "--map", CIRCLE, "--uavs", "2", "--stages", "3", "--log", str(tmp_path / "x.mcap"),
        "--vehicle", "udpout:127.0.0.1:9",
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and proc.stderr.startswith("planner: error:")


def test_plain_progress_prints_nothing_when_nothing_happened_or_on_an_error():
    out = io.StringIO()
    with PlainProgress(3, desc="stage", unit="stage", file=out):
        pass
    with pytest.raises(RuntimeError), PlainProgress(3, desc="stage", unit="stage", file=out) as bar:
        bar.update(1)
        raise RuntimeError("the user's one error line")
    assert out.getvalue() == ""


def test_an_empty_live_view_host_is_refused(tmp_path, capsys):
    assert (
        main(["serve", "--map", CIRCLE, "--foxglove", "0", "--foxglove-host", "", "--log", str(tmp_path / "l.mcap")])
        == 2
    )
    assert "--foxglove-host is empty" in _error_line(capsys)
