"""The plausibility gate (planner/serve/plausibility.py) alone and in the scheduler: a position or a
mission progress the vehicle cannot have flown is refused, counted, logged, and never searched."""

from pathlib import Path

import numpy as np

from mission_io.link import mavlink2
from planner.config import PlannerConfig
from planner.serve.plausibility import PositionGate, distance_m, mission_distance_m, progress_refusal
from planner.serve.scheduler import Record, Say
from tests.planner.test_scheduler import SPEEDUP, frame, position, reached, scheduler, uploads

MAPS = Path(__file__).resolve().parents[2] / "maps"
AIRSPEED = 25.0
LAT, LON = 47.0, 8.0


def north_of(lat, lon, metres):
    return lat + metres / 111_195.0, lon


def test_a_position_17_km_away_one_second_later_is_refused_a_real_step_is_not():
    gate = PositionGate()
    assert gate.check(LAT, LON, 10_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None  # the first: taken
    step = north_of(LAT, LON, 30.0)  # 30 m in 1 s: 25 m/s
    assert gate.check(*step, 11_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None
    far = north_of(*step, 17_000.0)
    why = gate.check(*far, 12_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP)
    assert why is not None and "17000 m" in why and "70 m/s" in why
    # the refused one is not a new reference: the next real report is judged from the last accepted
    assert gate.check(*north_of(*step, 50.0), 13_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None


def test_reports_queued_on_a_loaded_machine_carry_their_own_clock():
    """Ten reports read in one batch (one wall time) are judged by their time_boot_ms: none refused."""
    gate = PositionGate()
    lat, lon = LAT, LON
    for k in range(10):
        assert gate.check(lat, lon, 1_000 * k, 5.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None
        lat, lon = north_of(lat, lon, AIRSPEED)


def test_a_clock_that_goes_back_is_judged_by_wall_time_times_the_speed_up():
    gate = PositionGate()
    gate.check(LAT, LON, 500_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP)
    # rebooted: 1 s of wall time at 160x is 160 s of flight, 11.2 km at most
    assert gate.check(*north_of(LAT, LON, 10_000), 1_000, 1.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None
    gate2 = PositionGate()
    gate2.check(LAT, LON, 500_000, 0.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP)
    assert gate2.check(*north_of(LAT, LON, 12_000), 1_000, 1.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is not None
    gate2.reset()  # lost and back: its first position is a new start
    assert gate2.check(*north_of(LAT, LON, 12_000), 1_000, 1.0, airspeed_m_s=AIRSPEED, speedup=SPEEDUP) is None


def test_progress_ahead_of_what_it_could_fly_is_refused():
    cells = [(0, 0), (1, 0), (2, 0), (3, 1)]
    assert mission_distance_m(cells, 2, 200.0) == 400.0
    assert abs(mission_distance_m(cells, 3, 200.0) - (400.0 + 200.0 * 2**0.5)) < 1e-9
    assert progress_refusal(400.0, 10.0, airspeed_m_s=AIRSPEED, start_slack_m=0.0) is None
    assert progress_refusal(800.0, 10.0, airspeed_m_s=AIRSPEED, start_slack_m=0.0) is not None
    assert progress_refusal(800.0, 10.0, airspeed_m_s=AIRSPEED, start_slack_m=200.0) is None
    assert abs(distance_m(*north_of(LAT, LON, 1000.0), LAT, LON) - 1000.0) < 1.0


def test_the_scheduler_refuses_a_forged_position_counts_it_logs_it_and_never_searches_it():
    s = scheduler(PlannerConfig(n_uavs=2, stages=3))
    assert s.vehicles[0].airspeed_m_s == s.cfg.airspeed_m_s
    s.tick(0.0)
    before = s.covered.copy()
    v = s.vehicles[0]
    # 17 km away (85 cells of 200 m), one second of the vehicle's clock after its last report
    last_boot = 0
    forged = [position(1, (30 + 85 // 1.4, 30 + 85 // 1.4), time_boot_ms=last_boot + 1000 * k) for k in range(1, 4)]
    actions = []
    for msg in forged:
        actions += s.on_message(0, msg, 0.1)
    assert s.positions_refused == 3 and s.positions_applied == 2  # the two starting positions only
    assert np.array_equal(s.covered, before)
    records = [a for a in actions if isinstance(a, Record)]
    assert [r.topic for r in records] == ["/planner/position_refused"] * 3
    assert records[0].data["sysid"] == 1 and records[0].data["time_boot_ms"] == 1000
    warnings = [a.text for a in actions if isinstance(a, Say)]
    assert len(warnings) == 1 and "position refused" in warnings[0]  # said once, counted always
    assert v.cell == (30, 30)


def test_the_scheduler_refuses_progress_it_could_not_have_flown():
    s = scheduler(PlannerConfig(n_uavs=2, stages=3))
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    v = s.vehicles[0]
    last = len(v.cells) - 1
    # the end of its mission (8 cells along it) reported 1 ms of wall time (0.16 s of flight) after the plan
    actions = s.on_message(0, reached(1, last), 0.001)
    assert s.progress_refused == 1 and v.target == 0 and v.stages_done == 0
    assert [a.topic for a in actions if isinstance(a, Record)] == ["/planner/progress_refused"]
    # MISSION_CURRENT running ahead is refused the same way
    s.on_message(0, frame(1, mavlink2.MAVLink_mission_current_message(last + 1)), 0.002)
    assert s.progress_refused == 2 and v.target == 0
    # flown for real (a second of wall time is 160 s of flight: 8 cells take ~70 s), it counts
    s.on_message(0, reached(1, last), 1.0)
    assert v.target == last + 1 and v.stages_done == 1
