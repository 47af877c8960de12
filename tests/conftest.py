"""What the whole suite shares: SIGINT handled even when the suite was started with it ignored, and
the long end-to-end runs marked `slow`.

`python -m pytest` (the README's test command) runs in parallel (pytest-xdist, `-n auto` in
pyproject) and leaves out `slow`; `python -m pytest -m slow` runs those; CI runs both. A test is
slow when it took 6 s or more on these 2 cores, or loads the machine with a flood or a real autopilot
(their figures: `python -m pytest --durations=60`). The ArduPlane SITL tests also run one at a time
(xdist group `arduplane`): each starts up to three autopilots.
"""

from __future__ import annotations

import signal

import pytest

SLOW = (
    "tests/ardupilot/",
    "tests/hostile/test_flood_link.py",
    "tests/hostile/test_flood_serve.py",
    "tests/hostile/test_flood_vehicle.py",
    "tests/e2e/test_probes.py",
    "tests/e2e/test_lossy_links.py::test_uploads_through_a_lossy_link_never_splice",
    "tests/e2e/test_serve_links.py::test_a_restarted_vehicle_is_lost_once_then_rejoins_where_it_is",
    "tests/e2e/test_serve_links.py::test_four_planners_started_at_once_each_fly_their_own_vehicles",
    "tests/e2e/test_serve_links.py::test_resume_after_the_planner_was_killed",
    "tests/e2e/test_serve_links.py::test_mavsdk_ground_station_watches_through_out_and_downloads_the_planned_mission",
    "tests/e2e/test_replay_agrees.py::test_lossy_links",
    "tests/e2e/test_replay_agrees.py::test_lost_and_rejoined",
    "tests/e2e/test_serve_takeoff.py",
    "tests/e2e/test_serve_areas.py",
    "tests/planner/test_cli_polish.py::test_an_error_inside_the_progress_block_is_the_only_line",
    "tests/planner/test_served.py::test_territory_covers_faster_than_guided_in_serves_loop",
    "tests/planner/test_fleet_scale.py::test_random_small_maps_never_crash_and_only_fallbacks_leave_the_flyable_area",
    "tests/benchmarks/test_bench_smoke.py::test_an_installed_wheel_finds_its_maps",
    "tests/sim_vehicle/test_trusted_peers.py::test_heartbeats_from_twelve_ports_leave_the_owner_its_telemetry",
    "tests/sim_vehicle/test_trusted_peers.py::test_a_flood_of_20000_datagrams_a_second_leaves_the_owner_its_stream_and_uploads",
    "tests/sim_vehicle/test_trusted_peers.py::test_ten_thousand_fuzz_datagrams_then_a_normal_upload_goes_through_at_once",
    "tests/sim_vehicle/test_life.py::test_nav_land_lands_stops_and_disarms_and_set_current_moves_the_index",
    "tests/sim_vehicle/test_life.py::test_rtl_brings_it_back_to_orbit_home",
    "tests/mission_io/test_logs_damage.py::test_random_flipped_bytes_lose_at_most_the_chunk_they_hit",
)


def pytest_configure(config: pytest.Config) -> None:
    # A job started in the background (`cmd &`) inherits SIGINT ignored, and Python then installs no
    # KeyboardInterrupt handler: the tests of Ctrl-C (in process, and in the children they start,
    # which inherit the disposition) need the default one.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    config.addinivalue_line("markers", "slow: a long end-to-end run; left out of `python -m pytest`, run by `-m slow`")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    slow = pytest.mark.slow
    for item in items:
        if item.nodeid.startswith(SLOW):
            item.add_marker(slow)
        if item.nodeid.startswith("tests/ardupilot/"):
            item.add_marker(pytest.mark.xdist_group("arduplane"))
