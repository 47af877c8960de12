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
from planner.daemon import Daemon, serve
from planner.maps import load_map
from tests.tools.hostile import OWN_SYSID_KIND, hostile_datagrams, reference_parse

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
CFG = PlannerConfig(stages=8, n_uavs=2)
SPREAD = 0.02  # coverage of one config between runs (tests/e2e: four planners at once)


@pytest.fixture(scope="module")
def clean_coverage(tmp_path_factory):
    result = serve(CIRCLE, CFG, log_path=tmp_path_factory.mktemp("clean") / "clean.mcap")
    assert len(result.coverage_per_stage) == CFG.stages and result.upload_failures == 0
    return result.coverage


def run_under_fire(tmp_path, per_vehicle):
    """serve CFG; at stage 1, per_vehicle[i] (datagrams) go to vehicle i's link from one socket."""
    daemon = None
    done = threading.Event()
    thread = None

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
            thread = threading.Thread(target=fire, args=(targets,), daemon=True)
            thread.start()

    daemon = Daemon(CIRCLE, CFG, log_path=tmp_path / "fire.mcap", on_status=on_status)
    started = time.monotonic()
    result = daemon.run()
    elapsed = time.monotonic() - started
    assert thread is not None
    thread.join(10)
    assert done.is_set()
    return daemon, result, elapsed


def test_serve_flies_every_stage_through_a_flood_and_counts_what_it_rejected(tmp_path, clean_coverage):
    # valid frames claim other sysids only: forged frames of sysid 1 / 2 are the xfail below
    per_vehicle = [hostile_datagrams(5_000, seed=10 + i, vehicle_sysid=i + 1, spare_sysids=(1, 2)) for i in range(2)]
    rejected = [reference_parse(d)[1] for d in per_vehicle]
    daemon, result, elapsed = run_under_fire(tmp_path, per_vehicle)
    assert not result.interrupted
    assert len(result.coverage_per_stage) == CFG.stages
    assert result.upload_failures == 0 and result.vehicles_lost == 0 and result.missions_mismatched == 0
    assert abs(result.coverage - clean_coverage) < SPREAD, (result.coverage, clean_coverage)
    bad = [v.link.bad_frames for v in daemon.fleet.vehicles]
    assert bad == rejected
    strangers = sum(n for topic, n in result.frames.items() if topic.split("/")[2] not in ("1", "2"))
    assert strangers > 0  # the valid frames of other sysids were received (and logged), not believed
    print(
        f"\nserve flood: 2 x 5000 datagrams, rejected {bad} (Link.bad_frames), {strangers} valid frames of "
        f"other sysids logged; coverage {result.coverage:.4f} vs clean {clean_coverage:.4f}; run {elapsed:.1f} s"
    )


@pytest.mark.xfail(
    strict=True,
    reason="known open item: serve's udpout vehicle links (mission_io/link.py Link._poll_udp, planner/fleet.py "
    "Fleet._demux) take a valid GLOBAL_POSITION_INT claiming sysid 1 or 2 from any address as that vehicle's "
    "position (forged positions far away end in ServeResult.tracks: a point at -71048 cells), and a forged "
    "MISSION_ITEM_INT of sysid 1 during a read-back makes a missions_mismatched re-plan",
)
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
