"""10,000 hostile datagrams at a running `planner serve`'s vehicle-facing sockets, from another
socket, mid-mission: every stage completes, coverage stays within a clean run's spread, and the
Links count the rejected frames."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

from planner.config import PlannerConfig
from planner.core.maps import load_map
from planner.serve.daemon import Daemon, serve
from testing.hand_vehicles import start_vehicles
from testing.hostile import OWN_SYSID_KIND, hostile_datagrams, reference_parse

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
CFG = PlannerConfig(stages=8, n_uavs=2)
SPREAD = 0.02  # coverage of one config between runs (tests/e2e: four planners at once)


@pytest.fixture(scope="module")
def clean_coverage(tmp_path_factory):
    result = serve(CIRCLE, CFG, log_path=tmp_path_factory.mktemp("clean") / "clean.mcap")
    assert len(result.coverage_per_stage) == CFG.stages and result.upload_failures == 0
    return result.coverage


def run_under_fire(tmp_path, per_vehicle, udpin=False):
    """serve CFG; at stage 1, per_vehicle[i] (datagrams) go to vehicle i's link from one socket.

    udpin: the vehicles are started by hand and send to the planner's one listening port (SITL's
    --out), which hears every sender; otherwise serve's own vehicles, on udpout links."""
    daemon = None
    done = threading.Event()
    thread = None
    vehicles = []

    def fire(targets):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            for n, batch in enumerate(zip(*(datagrams for _, datagrams in targets))):
                for (port, _), d in zip(targets, batch):
                    attacker.sendto(d.data, ("127.0.0.1", port))
                if n % 20 == 19:
                    time.sleep(0.004)
        done.set()

    def on_status(text, stage):
        nonlocal thread
        if stage == 1 and thread is None:
            targets = [(v.link.local_address[1], per_vehicle[i]) for i, v in enumerate(daemon.fleet.vehicles)]
            targets = targets[:1] + [(targets[0][0], per_vehicle[1])] if udpin else targets
            thread = threading.Thread(target=fire, args=(targets,), daemon=True)
            thread.start()

    urls = ["udpin:127.0.0.1:0"] if udpin else None
    daemon = Daemon(CIRCLE, CFG, log_path=tmp_path / "fire.mcap", on_status=on_status, vehicle_urls=urls)
    started = time.monotonic()
    if udpin:
        box = {}
        runner = threading.Thread(target=lambda: box.update(result=daemon.run()))
        runner.start()
        try:
            while not daemon.fleet.links and runner.is_alive():
                time.sleep(0.01)
            port = daemon.fleet.links[0].local_address[1]
            vehicles, _ = start_vehicles(CIRCLE, CFG, 2, extra=["--out", f"udpout:127.0.0.1:{port}"])
            runner.join(120)
        finally:
            for v in vehicles:
                v.stop()
        result = box["result"]
    else:
        result = daemon.run()
    elapsed = time.monotonic() - started
    assert thread is not None
    thread.join(10)
    assert done.is_set()
    return daemon, result, elapsed


def test_serve_on_udpin_flies_every_stage_through_a_flood_and_counts_what_it_rejected(tmp_path):
    """A shared listening port hears everyone: the flood reaches serve's parser and is counted."""
    # valid frames claim other sysids only (sysids 1 and 2 claimed from another address: the probes' test)
    per_vehicle = [hostile_datagrams(5_000, seed=10 + i, vehicle_sysid=i + 1, spare_sysids=(1, 2)) for i in range(2)]
    rejected = sum(reference_parse(d)[1] for d in per_vehicle)
    daemon, result, elapsed = run_under_fire(tmp_path, per_vehicle, udpin=True)
    assert not result.interrupted
    assert len(result.coverage_per_stage) == CFG.stages
    assert result.upload_failures == 0 and result.vehicles_lost == 0 and result.missions_mismatched == 0
    bad = daemon.fleet.links[0].bad_frames
    assert bad == rejected
    strangers = sum(n for topic, n in result.frames.items() if topic.split("/")[2] not in ("1", "2"))
    assert strangers > 0  # the valid frames of other sysids were received (and logged), not believed
    print(
        f"\nserve flood (udpin): 2 x 5000 datagrams, rejected {bad} (Link.bad_frames), {strangers} valid frames "
        f"of other sysids logged; run {elapsed:.1f} s"
    )


def test_serve_vehicle_links_hear_nothing_from_another_address(tmp_path, clean_coverage):
    """serve's own vehicles are on udpout links, connected to each vehicle: the kernel drops the
    flood unread (not even counted), so the mission is a clean run's."""
    per_vehicle = [hostile_datagrams(5_000, seed=10 + i, vehicle_sysid=i + 1) for i in range(2)]
    daemon, result, elapsed = run_under_fire(tmp_path, per_vehicle)
    assert len(result.coverage_per_stage) == CFG.stages
    assert result.upload_failures == 0 and result.vehicles_lost == 0 and result.missions_mismatched == 0
    assert abs(result.coverage - clean_coverage) < SPREAD, (result.coverage, clean_coverage)
    assert [v.link.bad_frames for v in daemon.fleet.vehicles] == [0, 0]
    assert sum(n for topic, n in result.frames.items() if topic.split("/")[2] not in ("1", "2", "255")) == 0


def test_serve_ignores_positions_forged_from_another_address(tmp_path, clean_coverage):
    per_vehicle = [
        hostile_datagrams(1_000, seed=20 + i, kinds=(OWN_SYSID_KIND,), vehicle_sysid=i + 1) for i in range(2)
    ]
    daemon, result, _ = run_under_fire(tmp_path, per_vehicle)
    assert len(result.coverage_per_stage) == CFG.stages
    assert abs(result.coverage - clean_coverage) < SPREAD, (result.coverage, clean_coverage)
    rows, cols = CIRCLE.mission.shape
    for track in result.tracks:
        assert ((track >= -CFG.horizon_steps) & (track <= max(rows, cols) + CFG.horizon_steps)).all(), track.min()
