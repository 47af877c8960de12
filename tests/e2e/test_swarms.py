"""Swarms in the closed loop: serve's own vehicles in shared processes on its lockstep clock, a
starved process that slows the simulation instead of breaking it, and one swarm spread over two
fleet processes (two hosts, here on loopback) sending to one udpin port."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import child_pids
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.daemon import Daemon, resolve_speedup
from tests.e2e.test_replay_agrees import assert_replay_agrees

MAPS = Path(__file__).resolve().parents[2] / "maps"
ISLAND = load_map(MAPS / "island.png")


def test_own_vehicles_share_processes_and_run_on_serves_clock(tmp_path):
    cfg = PlannerConfig(stages=6, n_uavs=6, vehicles_per_process=4)
    daemon = Daemon(ISLAND, cfg, log_path=tmp_path / "six.mcap", on_message=lambda t: None)
    result = daemon.run()
    pids = [v.process.pid for v in daemon.fleet.vehicles]
    assert len(set(pids)) == 2 and pids.count(pids[0]) == 4  # sysid 1-4 in one process, 5-6 in the next
    assert [v.sysid for v in daemon.fleet.vehicles] == [1, 2, 3, 4, 5, 6]
    assert result.clock == "lockstep" and 0 < result.effective_speedup <= daemon.speedup * 1.001
    assert (result.upload_failures, result.vehicles_lost) == (0, 0)
    assert len(result.coverage_per_stage) == 6
    assert_replay_agrees(result, tmp_path / "six.mcap")


def test_serve_follows_its_own_vehicles_clock_from_their_start(tmp_path, monkeypatch):
    """Free running until planning began, 250 of serve's own vehicles on a 4,000^2 grid flooded it
    (100 positions a second each): two such serves beside each other heard none of them within the
    start timeout. Serve reads the lockstep clock from the start on, so they run as fast as it reads."""
    from planner.serve.fleet import Fleet

    real = Fleet.wait_until_complete
    seen = {}

    def spy(fleet, on_frame, **kwargs):
        real(fleet, on_frame, **kwargs)
        shared = daemon.clock.shared
        seen.update(follow=kwargs.get("follow_clock"), follower=shared.follower_s, slack=shared.slack_s)
        seen["ahead"] = max(shared.slot_s(k) for k in range(shared.slots)) - shared.follower_s

    monkeypatch.setattr(Fleet, "wait_until_complete", spy)
    cfg = PlannerConfig(stages=2, n_uavs=4, vehicles_per_process=2)
    daemon = Daemon(ISLAND, cfg, log_path=tmp_path / "start.mcap", on_message=lambda t: None)
    result = daemon.run()
    assert seen["follow"] is not None and seen["follower"] is not None  # followed before planning began
    assert seen["ahead"] <= seen["slack"] + 1e-9
    assert (result.upload_failures, result.vehicles_lost) == (0, 0)


def _stop_for(pid, seconds, when):
    """SIGSTOP `pid` for `seconds` once `when()` holds: a process the machine did not run."""

    def run():
        while not when():
            time.sleep(0.01)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_vehicle_process_that_gets_no_cpu_for_two_seconds_costs_time_not_uploads(tmp_path):
    # Two seconds of wall time are 1,280 s of flight at this map's speed-up: without the yielding clock
    # the vehicles' protocol timers (50 ms) expired, serve's too, and uploads were retried or failed.
    cfg = PlannerConfig(stages=6, n_uavs=3)
    daemon = None
    stopped = []

    def on_status(text, stage):
        if stage == 2 and not stopped:
            stopped.append(_stop_for(daemon.fleet.vehicles[0].process.pid, 2.0, lambda: True))

    daemon = Daemon(ISLAND, cfg, log_path=tmp_path / "stopped.mcap", on_status=on_status, on_message=lambda t: None)
    t0 = time.monotonic()
    result = daemon.run()
    assert stopped and time.monotonic() - t0 > 2.0
    assert (result.upload_retries, result.upload_failures, result.vehicles_lost) == (0, 0, 0)
    assert len(result.coverage_per_stage) == 6
    assert result.effective_speedup < daemon.speedup  # the two seconds were not flown


def test_a_planner_that_gets_no_cpu_holds_its_vehicles(tmp_path):
    # serve itself stopped for two seconds (as a long stage plan, or a loaded machine, would): its
    # vehicles wait for it instead of flying past their waypoints and timing out its transfers.
    log, out = tmp_path / "held.mcap", tmp_path / "held.json"
    command = [sys.executable, "-m", "planner", "serve", "--map", str(MAPS / "island.png"), "--uavs", "3",
               "--stages", "8", "--log", str(log), "--json", str(out)]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not log.exists() or log.stat().st_size < 200_000:  # a few stages flown
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        _stop_for(proc.pid, 2.0, lambda: True).join()
        assert proc.wait(120) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    import json

    result = json.loads(out.read_text())
    assert (result["upload_failures"], result["vehicles_lost"]) == (0, 0)
    assert result["upload_retries"] == 0
    assert len(result["coverage_per_stage"]) == 8


def _starve_at_random(pids, seed, stop):
    """Until `stop`: SIGSTOP each of `pids()` in turn for 1-20 ms, with up to 10 ms between."""
    rng = np.random.default_rng(seed)
    while not stop.is_set():
        for pid in pids():
            try:
                os.kill(pid, signal.SIGSTOP)
                time.sleep(rng.uniform(0.001, 0.02))
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        time.sleep(rng.uniform(0.0, 0.01))


def test_serve_and_its_vehicles_starved_at_random_moments_never_re_send_a_step(tmp_path):
    # Each side reads its lockstep time and then drains its sockets, and the clock's slack is under
    # half the shortest step timer: a starved process, at any moment, costs time and never a timer.
    # Before, a frame could see two readings on one side (the loop read the clock, then slept, then
    # read it again before draining), and a stop at that moment re-sent a step: this test failed in
    # 2 of 3 runs of the old loop (2 and 4 re-sent steps).
    log, out = tmp_path / "starved.mcap", tmp_path / "starved.json"
    command = [sys.executable, "-m", "planner", "serve", "--map", str(MAPS / "island.png"), "--uavs", "4",
               "--stages", "30", "--log", str(log), "--json", str(out)]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    starvers = [
        threading.Thread(target=_starve_at_random, args=(lambda: [proc.pid], 1, stop), daemon=True),
        threading.Thread(target=_starve_at_random, args=(lambda: child_pids(proc.pid), 2, stop), daemon=True),
    ]
    try:
        for t in starvers:
            t.start()
        assert proc.wait(300) == 0, proc.stderr.read()
    finally:
        stop.set()
        for t in starvers:
            t.join(5)
        if proc.poll() is None:
            proc.kill()
    import json

    result = json.loads(out.read_text())
    assert (result["upload_retries"], result["upload_failures"], result["vehicles_lost"]) == (0, 0, 0)
    assert result["uploads"] == 4 * 30 and result["clock"] == "lockstep"


def test_one_swarm_from_two_fleet_processes_standing_in_for_two_hosts(tmp_path):
    # Host A runs serve on a udpin port; hosts B and C each run `sim_vehicle --count 3 --out` to it,
    # instances 0-2 and 3-5 (sysid 1-3 and 4-6), on their own clocks; 5 % of the datagrams are lost.
    cfg = PlannerConfig(stages=5, n_uavs=6, link_loss_rate=0.05)
    log = tmp_path / "hosts.mcap"
    daemon = Daemon(ISLAND, cfg, log_path=log, vehicle_urls=["udpin:127.0.0.1:0"], on_message=lambda t: None)
    box = {}
    thread = threading.Thread(target=lambda: box.update(result=daemon.run()))
    thread.start()
    fleets = []
    try:
        while not daemon.fleet.links and thread.is_alive():
            thread.join(0.01)
        port = daemon.fleet.links[0].local_address[1]
        speedup = resolve_speedup(cfg, ISLAND.georef.cell_size_m)
        rows, cols = np.nonzero(ISLAND.mission)
        for instance, corner in ((0, (0, 0)), (3, (99, 99))):  # on land nearest two corners: coverage from the start
            k = int(np.argmin(np.maximum(abs(cols - corner[0]), abs(rows - corner[1]))))
            cell = (str(cols[k]), str(rows[k]))
            fleets.append(
                subprocess.Popen(
                    [sys.executable, "-m", "sim_vehicle", "-I", str(instance), "--count", "3", "--port", "0",
                     "--cell", *cell, "--map-georef", str(MAPS / "island.yaml"), "--spacing-m", "400",
                     "--speedup", repr(speedup), "--sim-rate-hz", "10", "--attitude-rate-hz", "0",
                     "--wait-for-gcs", "--out", f"udpout:127.0.0.1:{port}"],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )  # fmt: skip
        thread.join(180)
        assert not thread.is_alive()
    finally:
        for fleet in fleets:
            fleet.terminate()
        for fleet in fleets:
            fleet.wait(10)
    result = box["result"]
    assert result.clock == "wall" and result.effective_speedup is None  # their own clocks
    assert sorted(v.sysid for v in daemon.fleet.vehicles) == [1, 2, 3, 4, 5, 6]
    assert (result.upload_failures, result.vehicles_lost) == (0, 0)
    assert len(result.coverage_per_stage) == 5 and result.coverage > 0
    assert_replay_agrees(result, log)
    for fleet in fleets:
        assert fleet.stderr.read().count("stopped after") == 3


def test_a_vehicle_process_stopped_for_good_is_lost_by_its_clock_and_the_others_fly_on(tmp_path, monkeypatch):
    import planner.serve.daemon

    monkeypatch.setattr(planner.serve.daemon, "CLOCK_STALL_S", 1.0)
    cfg = PlannerConfig(stages=8, n_uavs=2, vehicles_per_process=1)
    daemon = None
    messages, stopped = [], []

    def on_status(text, stage):
        if stage == 2 and not stopped:
            stopped.append(True)
            os.kill(daemon.fleet.vehicles[0].process.pid, signal.SIGSTOP)  # never continued: fleet.close kills it

    daemon = Daemon(ISLAND, cfg, log_path=tmp_path / "gone.mcap", on_status=on_status, on_message=messages.append)
    result = daemon.run()
    assert result.vehicles_lost_sysids == [1]
    assert any("sysid 1) lost: its simulation clock has not moved for" in m for m in messages), messages
    assert len(result.coverage_per_stage) == 8  # the other flew every stage, on a clock no longer held
    assert all(v.process.exit_code is not None for v in daemon.fleet.vehicles)  # stopped, not left behind
