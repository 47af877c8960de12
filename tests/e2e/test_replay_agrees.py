"""Nothing misreported: `planner replay`'s per-stage coverage is serve's --json per-stage coverage,
exactly, and its counters are serve's and the log's summary's, in every scenario: a clean run, a
vehicle killed (lost), lost and rejoined, a resumed run, lossy links, vehicles started by hand
(udpout and udpin). Short runs (few stages at the default speed-up); nothing depends on timing:
whatever the machine's load makes happen (which stage is late, how many retries), replay must say
the same."""

import shutil
import threading
from pathlib import Path

import pytest

from mission_io.logs import iter_log
from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.replay.analysis import replay
from planner.serve.daemon import Daemon, serve
from sim_vehicle.launch import spawn_vehicle
from testing.hand_vehicles import HAND_STARTED_ARGS, start_vehicles

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
COUNTERS = (
    "uploads",
    "upload_retries",
    "upload_failures",
    "uploads_verified",
    "missions_mismatched",
    "verifies_skipped",
    "uploads_superseded",
    "vehicles_lost",
    "vehicles_lost_sysids",
    "vehicles_rejoined",
    "positions_refused",
    "progress_refused",
)


def assert_replay_agrees(result, log_path):
    """Replay of `log_path` says what serve's `result` (its --json) says, stage by stage and counter by counter."""
    s = replay(log_path)
    served = result.to_json()
    assert s.stages_not_rebuilt == []
    assert s.stage_numbers == list(range(1, len(result.coverage_per_stage) + 1))
    assert s.planner_coverage_per_stage == result.coverage_per_stage
    differ = [k + 1 for k, (a, b) in enumerate(zip(s.coverage_per_stage, result.coverage_per_stage)) if a != b]
    assert differ == [], (differ, s.coverage_per_stage, result.coverage_per_stage)
    assert s.coverage == result.coverage and s.coverage_agrees
    ours, summary = s.counters(), s.planner_summary
    for name in COUNTERS:
        assert ours[name] == served[name] == summary[name], (name, ours[name], served[name], summary[name])
    assert s.counters_disagree == {}
    return s


def stage_events(log_path):
    return [m.data for m in iter_log(log_path) if m.topic == "/planner/stage"]


def test_clean_run(tmp_path):
    log = tmp_path / "clean.mcap"
    result = serve(CIRCLE, PlannerConfig(stages=4, n_uavs=2), log_path=log)
    assert len(result.coverage_per_stage) == 4
    assert_replay_agrees(result, log)


def run_killing(tmp_path, name, cfg, vehicles=None, *, at_stage=2, restart=False):
    """Serve `cfg` (its own vehicles, or `vehicles` started by hand); the second vehicle is killed
    once the swarm has flown `at_stage` stages, and (restart) started again at cell (50, 50) once
    serve has declared it lost."""
    state = {}
    extra = []
    daemon = None

    def watch(stage):
        victim = daemon.fleet.vehicles[1]
        if stage >= at_stage and "killed" not in state:
            process = victim.process.process if victim.own else vehicles[1].process
            state["killed"] = vehicles[1].port if vehicles else None
            process.kill()
            process.wait(5)
        if restart and "killed" in state and "restarted" not in state and not daemon.scheduler.vehicles[1].alive:
            lat, lon = CIRCLE.georef.cell_to_latlon(50, 50)
            extra.append(
                spawn_vehicle(
                    sysid=vehicles[1].sysid,
                    port=state["killed"],
                    lat_deg=lat,
                    lon_deg=lon,
                    heading_deg=0.0,
                    speedup=daemon.speedup,
                    extra_args=HAND_STARTED_ARGS,
                )
            )
            state["restarted"] = True

    log = tmp_path / f"{name}.mcap"
    daemon = Daemon(
        CIRCLE,
        cfg,
        log_path=log,
        vehicle_urls=[v.url for v in vehicles] if vehicles else None,
        on_status=lambda text, stage: watch(stage),
        on_message=lambda text: None,
    )
    real = daemon._check_liveness

    def check(now):  # the swarm's stages wait for nobody while the victim is away: watch from the loop too
        real(now)
        watch(len(daemon.scheduler.stages))

    daemon._check_liveness = check
    try:
        result = daemon.run()
    finally:
        for v in [*(vehicles or []), *extra]:
            v.stop()
    assert "killed" in state
    return result, log, state


def test_own_vehicle_killed(tmp_path):
    cfg = PlannerConfig(stages=6, n_uavs=2, vehicles_per_process=1)  # a process each: one dies alone
    result, log, _ = run_killing(tmp_path, "own-killed", cfg)
    assert result.vehicles_lost == 1 and result.vehicles_lost_sysids == [2]
    assert len(result.coverage_per_stage) == 6
    assert_replay_agrees(result, log)


def test_vehicle_started_by_hand_killed_its_stages_logged_late(tmp_path):
    # 2 s of silence before it is lost: the survivor ends several stages meanwhile (~0.4 s each)
    cfg = PlannerConfig(stages=10, n_uavs=2, vehicle_timeout_s=2.0)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 2)
    result, log, _ = run_killing(tmp_path, "hand-killed", cfg, vehicles)
    assert result.vehicles_lost == 1 and len(result.coverage_per_stage) == 10
    # the survivor ended stages while serve still waited for the silent one: logged late, with
    # the coverage of when they ended, which replay rebuilds
    events = stage_events(log)
    assert any(e["late"] for e in events)
    assert_replay_agrees(result, log)


def test_lost_and_rejoined(tmp_path):
    cfg = PlannerConfig(stages=10, n_uavs=2, vehicle_timeout_s=1.0)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 2)
    result, log, state = run_killing(tmp_path, "rejoined", cfg, vehicles, restart=True)
    assert state.get("restarted")
    assert result.vehicles_lost == 1 and result.vehicles_rejoined == 1 and len(result.coverage_per_stage) == 10
    assert_replay_agrees(result, log)


def test_resumed_run_counts_the_stages_of_the_log_it_continues(tmp_path):
    cfg = PlannerConfig(n_uavs=2, stages=3)
    vehicles, _ = start_vehicles(CIRCLE, cfg, 2)
    try:
        first = serve(CIRCLE, cfg, log_path=tmp_path / "a.mcap", vehicle_urls=[v.url for v in vehicles])
        second = serve(
            CIRCLE,
            cfg.replace(stages=5),
            log_path=tmp_path / "b.mcap",
            vehicle_urls=[v.url for v in vehicles],
            resume_log=tmp_path / "a.mcap",
        )
    finally:
        for v in vehicles:
            v.stop()
    assert second.coverage_per_stage[:3] == first.coverage_per_stage and len(second.coverage_per_stage) == 5
    assert_replay_agrees(first, tmp_path / "a.mcap")
    s = assert_replay_agrees(second, tmp_path / "b.mcap")
    assert s.resumed_from == str(tmp_path / "a.mcap")
    # the continued log gone: replay still starts where serve did, and says which stages it took on trust
    shutil.move(tmp_path / "a.mcap", tmp_path / "elsewhere.mcap")
    s = replay(tmp_path / "b.mcap")
    assert s.coverage_per_stage == second.coverage_per_stage
    assert [n["stages"] for n in s.stages_not_rebuilt] == [[1, 2, 3]]
    assert "not found" in s.stages_not_rebuilt[0]["why"]


@pytest.mark.parametrize("who", ["own", "by hand"])
def test_lossy_links(tmp_path, who):
    cfg = PlannerConfig(stages=4, n_uavs=2, link_loss_rate=0.1, seed=3)
    vehicles = start_vehicles(CIRCLE, cfg, 2)[0] if who == "by hand" else []
    log = tmp_path / "lossy.mcap"
    try:
        result = serve(CIRCLE, cfg, log_path=log, vehicle_urls=[v.url for v in vehicles] or None)
    finally:
        for v in vehicles:
            v.stop()
    assert len(result.coverage_per_stage) == 4
    assert_replay_agrees(result, log)


def test_vehicles_by_hand_on_one_udpin_port(tmp_path):
    cfg = PlannerConfig(stages=4, n_uavs=2)
    log = tmp_path / "udpin.mcap"
    daemon = Daemon(CIRCLE, cfg, log_path=log, vehicle_urls=["udpin:127.0.0.1:0"], on_message=lambda t: None)
    box = {}
    thread = threading.Thread(target=lambda: box.update(result=daemon.run()))
    thread.start()
    vehicles = []
    try:
        while not daemon.fleet.links and thread.is_alive():
            thread.join(0.01)
        port = daemon.fleet.links[0].local_address[1]
        vehicles, _ = start_vehicles(CIRCLE, cfg, 2, extra=["--out", f"udpout:127.0.0.1:{port}"], sysid0=5)
        thread.join(120)
        assert not thread.is_alive()
    finally:
        for v in vehicles:
            v.stop()
    result = box["result"]
    assert len(result.coverage_per_stage) == 4
    s = assert_replay_agrees(result, log)
    assert sorted(s.vehicles) == [5, 6]
