"""Nothing lost: every serve run writes a log of its own (created exclusively), and a log a run
reads (--resume) is never written, overwritten or removed by it."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import planner.serve.fleet
from mission_io.recorder import Recorder, RecorderError
from planner.cli import main
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.errors import PlannerError
from planner.replay.analysis import replay
from planner.serve.daemon import Daemon, serve

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")


@pytest.fixture(scope="module")
def crashed_log(tmp_path_factory):
    """A real serve log to resume from (a short run: what a crash leaves is read the same way)."""
    log = tmp_path_factory.mktemp("resume") / "crashed.mcap"
    result = serve(CIRCLE, PlannerConfig(stages=2, n_uavs=1), log_path=log)
    assert len(result.coverage_per_stage) == 2
    return log


def test_three_serves_started_at_once_in_one_folder_leave_three_complete_logs(tmp_path):
    stages = 3
    command = [sys.executable, "-m", "planner.cli", "serve", "--map", str(MAPS / "circle.yaml")]
    command += ["--uavs", "1", "--stages", str(stages), "-q"]
    procs = [
        subprocess.Popen(
            command + ["--json", f"p{i}.json"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for i in range(3)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    logs = []
    for i, (p, (out, err)) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, err
        result = json.loads((tmp_path / f"p{i}.json").read_text())
        logs.append(result["log"])
        # the path printed at the start and at the end is the file written, the one in --json
        assert f"log {result['log']}" in out.splitlines()[0]
        assert f"wrote log {result['log']}" in out
        summary = replay(tmp_path / result["log"])
        assert summary.complete and summary.stage_numbers == list(range(1, stages + 1))
        assert summary.coverage_per_stage == result["coverage_per_stage"]
    assert len(set(logs)) == 3
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == sorted(Path(p).name for p in logs)


def test_a_taken_default_name_gets_a_suffix_and_the_file_there_is_untouched(tmp_path):
    taken = tmp_path / "run.mcap"
    taken.write_bytes(b"someone else's")
    (tmp_path / "run-2.mcap").write_bytes(b"and another")
    with Recorder(taken, exists="suffix") as recorder:
        assert recorder.path == tmp_path / "run-3.mcap"
    assert taken.read_bytes() == b"someone else's" and (tmp_path / "run-2.mcap").read_bytes() == b"and another"
    with pytest.raises(RecorderError, match="exists: it is not overwritten"):
        Recorder(taken, exists="fail")
    assert taken.read_bytes() == b"someone else's"


def test_an_explicit_log_that_exists_is_refused_in_one_line(tmp_path, capsys):
    log = tmp_path / "kept.mcap"
    log.write_bytes(b"a user's data")
    assert main(["serve", "--map", str(MAPS / "circle.yaml"), "--log", str(log), "-q"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "exists; it is not overwritten" in err
    assert log.read_bytes() == b"a user's data"
    with pytest.raises(RecorderError, match="exists"):  # the library refuses it too
        Daemon(CIRCLE, PlannerConfig(stages=1), log_path=log)
    assert log.read_bytes() == b"a user's data"


def test_a_log_that_cannot_be_created_is_one_line_before_any_vehicle_starts(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["serve", "--map", str(MAPS / "circle.yaml"), "--log", str(blocker / "sub" / "x.mcap"), "-q"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("planner: error: ")


@pytest.mark.parametrize("spelling", ["same", "dotdot", "symlink", "hardlink"])
def test_resume_x_log_x_is_refused_and_x_stays_byte_for_byte(crashed_log, tmp_path, capsys, spelling):
    before = crashed_log.read_bytes()
    stat = crashed_log.stat()
    if spelling == "same":
        log = crashed_log
    elif spelling == "dotdot":
        log = crashed_log.parent / ".." / crashed_log.parent.name / crashed_log.name
    elif spelling == "symlink":
        log = tmp_path / "link.mcap"
        log.symlink_to(crashed_log)
    else:
        log = tmp_path / "hard.mcap"
        os.link(crashed_log, log)
    argv = ["serve", "--map", str(MAPS / "circle.yaml"), "--resume", str(crashed_log), "--log", str(log)]
    assert main(argv + ["--vehicle", "udpout:127.0.0.1:9", "-q"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "--resume" in err and "never written" in err, err
    # the library refuses it as well, before it opens anything
    with pytest.raises(PlannerError, match="never written"):
        Daemon(
            CIRCLE, PlannerConfig(stages=3), log_path=log, resume_log=crashed_log, vehicle_urls=["udpout:127.0.0.1:9"]
        )
    assert crashed_log.read_bytes() == before and crashed_log.stat().st_mtime_ns == stat.st_mtime_ns


def test_outputs_that_are_inputs_are_refused(crashed_log, tmp_path, capsys):
    before = crashed_log.read_bytes()
    assert main(["replay", str(crashed_log), "--json", str(crashed_log)]) == 2
    assert "which this command reads" in capsys.readouterr().err
    argv = ["serve", "--map", str(MAPS / "circle.yaml"), "--resume", str(crashed_log), "--json", str(crashed_log)]
    assert main(argv + ["--vehicle", "udpout:127.0.0.1:9", "-q"]) == 2
    assert "which this command reads" in capsys.readouterr().err
    assert crashed_log.read_bytes() == before


@pytest.fixture
def silent_vehicle():
    """A UDP port that hears and never answers: a start that fails (nobody answered)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield f"udpout:127.0.0.1:{sock.getsockname()[1]}"
    sock.close()


def test_a_failed_start_removes_its_own_log_and_nothing_else(crashed_log, tmp_path, silent_vehicle, monkeypatch):
    def nobody_answers(
        fleet, *args, **kwargs
    ):  # what the start's wait ends in (after 15 s or more) when nobody answers
        raise PlannerError("no heartbeat and position within 15 s from link1")

    monkeypatch.setattr(planner.serve.fleet.Fleet, "wait_until_complete", nobody_answers)
    before = crashed_log.read_bytes()
    log = tmp_path / "new.mcap"
    daemon = Daemon(
        CIRCLE, PlannerConfig(stages=3), log_path=log, resume_log=crashed_log, vehicle_urls=[silent_vehicle]
    )
    assert log.exists()
    with pytest.raises(PlannerError, match="no heartbeat"):
        daemon.run()
    assert not log.exists()  # its own, of nothing but its own heartbeats: removed
    assert crashed_log.read_bytes() == before  # the log it read: untouched

    # a file put where its log was while it ran is not its log: it stays
    log2 = tmp_path / "replaced.mcap"
    daemon = Daemon(CIRCLE, PlannerConfig(stages=3), log_path=log2, vehicle_urls=[silent_vehicle])
    other = tmp_path / "other.mcap"
    other.write_bytes(b"not this run's")
    os.replace(other, log2)
    with pytest.raises(PlannerError, match="no heartbeat"):
        daemon.run()
    assert log2.read_bytes() == b"not this run's"
