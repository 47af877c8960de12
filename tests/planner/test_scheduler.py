"""The serve scheduler without sockets: fed vehicles, messages and times, it returns actions."""

import itertools
from pathlib import Path

import numpy as np

from mission_io.link import mavlink2, new_codec, parse_datagram
from mission_io.missions import MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT
from planner.config import PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import load_map
from planner.serve.scheduler import Record, Scheduler, SetCurrent, Upload

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
SPEEDUP = 160.0


def frame(sysid, msg):
    """`msg` as vehicle `sysid` sent it: real MAVLink 2 bytes, decoded."""
    codec = new_codec(sysid, 1)
    [decoded], bad = parse_datagram(new_codec(255, 190), bytes(msg.pack(codec)))
    assert bad == 0
    return decoded


_BOOT_MS = itertools.count(0, 60_000)  # a vehicle's clock: a minute of flight between two reports


def position(sysid, cell, heading_deg=90.0, time_boot_ms=None):
    lat, lon = CIRCLE.georef.cell_to_latlon(*cell)
    boot = next(_BOOT_MS) if time_boot_ms is None else time_boot_ms
    msg = mavlink2.MAVLink_global_position_int_message(
        boot, round(lat * 1e7), round(lon * 1e7), 120000, 120000, 0, 0, 0, round(heading_deg * 100) % 36000
    )
    return frame(sysid, msg)


def reached(sysid, seq):
    return frame(sysid, mavlink2.MAVLink_mission_item_reached_message(seq))


def heartbeat(sysid):
    return frame(
        sysid,
        mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0, 4, 3),
    )


def scheduler(cfg=None, n=2, starts=((30, 30), (70, 70))):
    cfg = cfg or PlannerConfig(n_uavs=n, stages=3)
    s = Scheduler(Grid.for_config(CIRCLE.mission, cfg), CIRCLE.georef, cfg, n, speedup=SPEEDUP, min_lead_wall_s=0.0)
    for i in range(n):
        s.identify(i, i + 1, 0.0)
        s.on_message(i, position(i + 1, starts[i]), 0.0)
    return s


def uploads(actions):
    return [a for a in actions if isinstance(a, Upload)]


def fly_mission(s, index, now, upto=None):
    """Vehicle `index` flies its mission's waypoints (positions and MISSION_ITEM_REACHED)."""
    v = s.vehicles[index]
    actions = []
    last = len(v.cells) if upto is None else upto
    for seq in range(v.target, last):
        actions += s.on_message(index, position(v.sysid, v.cells[seq]), now)
        actions += s.on_message(index, reached(v.sysid, seq), now)
    return actions


def test_every_mission_ends_in_a_loiter_inside_the_flyable_area():
    s = scheduler()
    [a, b] = uploads(s.tick(0.0))
    for up in (a, b):
        assert [it.command for it in up.items[:-1]] == [MAV_CMD_NAV_WAYPOINT] * (len(up.items) - 1)
        last, loiter = up.items[-2], up.items[-1]
        assert loiter.command == MAV_CMD_NAV_LOITER_UNLIM and (loiter.x, loiter.y) == (last.x, last.y)
        col, row = CIRCLE.georef.latlon_to_cell(loiter.lat_deg, loiter.lon_deg)
        assert s.grid.is_flyable(col, row)
        # the first stage starts from the cell ahead, then the H planned cells
        assert len(up.items) == 1 + s.cfg.horizon_steps + 1


def test_stages_complete_when_every_vehicle_flew_its_plan_and_coverage_comes_from_positions():
    s = scheduler()
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.01)
    assert not s.stages
    fly_mission(s, 0, 1.0)
    assert not s.stages  # vehicle 2 has not ended stage 1
    actions = fly_mission(s, 1, 2.0)
    [stage] = [a for a in actions if isinstance(a, Record) and a.topic == "/planner/stage"]
    assert stage.data["stage"] == 1 and len(s.stages) == 1
    assert s.stages[0].coverage == s.coverage() > 0.0
    assert s.stages[0].ended_s == 2.0 and not s.stages[0].late


def test_a_failed_upload_is_replanned_after_a_back_off_not_in_a_tight_loop():
    s = scheduler()
    [a, _] = uploads(s.tick(0.0))
    s.upload_finished(a.index, 0.1, retries=5, error="sysid 1: upload refused: MAV_MISSION_DENIED")
    assert s.upload_failures == 1 and s.upload_retries == 5
    assert uploads(s.tick(0.1)) == [] and uploads(s.tick(0.3)) == []
    [again] = uploads(s.tick(0.36))  # 0.25 s later
    assert again.index == a.index
    s.upload_finished(a.index, 0.4, error="busy")
    assert uploads(s.tick(0.85)) == []  # doubled: 0.5 s
    assert len(uploads(s.tick(0.91))) == 1


def test_the_next_stage_is_the_remaining_waypoints_then_h_new_ones_and_passed_ones_are_skipped():
    cfg = PlannerConfig(n_uavs=2, stages=3, upload_lead_waypoints=2)
    s = scheduler(cfg)
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    v = s.vehicles[0]
    n = len(v.cells)
    fly_mission(s, 0, 1.0, upto=n - 2)  # two waypoints left: time to plan
    [up] = [u for u in uploads(s.tick(1.0)) if u.index == 0]
    assert len(up.items) == 2 + cfg.horizon_steps + 1
    fly_mission(s, 0, 1.1, upto=n - 1)  # it passes one more during the upload
    actions = s.upload_finished(0, 1.2)
    assert [a for a in actions if isinstance(a, SetCurrent)] == [SetCurrent(0, 1)]


def test_a_vehicle_is_lost_once_with_its_cause_and_rejoins_where_it_is():
    cfg = PlannerConfig(n_uavs=2, stages=5, vehicle_timeout_s=5.0)
    s = scheduler(cfg)
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    s.on_message(0, heartbeat(1), 6.0)
    lost = s.check_silence(6.0)
    assert [a.data["cause"] for a in lost if isinstance(a, Record) and a.topic == "/planner/vehicle_lost"] == [
        "no heartbeat for 6.0 s"
    ]
    s.on_message(0, heartbeat(1), 20.0)
    assert s.check_silence(7.0) == [] and s.check_silence(20.0) == []  # lost once, not every second
    assert [v.sysid for v in s.alive()] == [1]
    # it comes back elsewhere (restarted): re-planned from where it reports, not from its old mission
    actions = s.on_message(1, heartbeat(2), 21.0)
    assert any(isinstance(a, Record) and a.topic == "/planner/vehicle_rejoined" for a in actions)
    s.on_message(1, position(2, (50, 20), heading_deg=180.0), 21.0)
    [up] = [u for u in uploads(s.tick(21.0)) if u.index == 1]
    first = CIRCLE.georef.latlon_to_cell(up.items[0].lat_deg, up.items[0].lon_deg)
    assert first == (50, 21)  # the cell ahead of it, heading south
    assert len(s.vehicles_lost) == 1 and s.rejoins == 1 and len(s.alive()) == 2


def test_a_stalled_vehicle_declared_lost_logs_its_stages_with_when_they_really_ended():
    cfg = PlannerConfig(n_uavs=2, stages=4, vehicle_timeout_s=5.0)
    s = scheduler(cfg)
    records = []
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    fly_mission(s, 0, 1.0)
    # vehicle 2 reached nothing for longer than the stall time: re-planned from where it is, and
    # the stage it abandons ends now (a report that never came must not hold the swarm back)
    actions = s.tick(1.0)
    records += actions
    for up in uploads(actions):
        s.upload_finished(up.index, 1.0)
    records += fly_mission(s, 0, 2.0)  # vehicle 1 ended stage 2; vehicle 2 says nothing more
    s.on_message(0, heartbeat(1), 8.0)
    records += s.check_silence(8.0)
    stages = [a.data for a in records if isinstance(a, Record) and a.topic == "/planner/stage"]
    assert [d["stage"] for d in stages] == [1, 2]
    assert [d["ended_s"] for d in stages] == [1.0, 2.0] and [d["late"] for d in stages] == [False, True]
    assert stages[0]["coverage"] < stages[1]["coverage"]  # not one figure for both


def test_neighbour_tracks_are_compared_at_the_same_times():
    s = scheduler()
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    j = s.vehicles[1]
    remaining, track = s._track_of(j, offset=3)
    # its cells 3.. first, then straight on from its last one along its end heading
    assert len(track) == s.cfg.horizon_steps
    assert np.array_equal(track[: len(j.cells) - 3], np.array(j.cells[3:]))
    assert np.array_equal(remaining, np.array(j.cells))


def test_a_plan_on_its_mission_keeps_sd_from_the_neighbours_after_its_own_remaining_waypoints(monkeypatch):
    """_maybe_plan hands plan_one the neighbours' positions at the times of the new stage's steps:
    after the planning vehicle's remaining waypoints (not from the neighbour's next waypoint)."""
    import planner.serve.scheduler as scheduler_module

    s = scheduler(starts=((30, 30), (34, 30)))  # in range of each other
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    v, neighbour = s.vehicles
    fly_mission(s, 0, 1.0, upto=len(v.cells) - s.lead_waypoints)
    remaining = len(v.cells) - v.target
    assert remaining == s.lead_waypoints > 1  # an offset of 1 would be the bug the issue named
    calls = []
    real = scheduler_module.plan_one

    def spy(grid, local, col, row, heading, published, tracks, *rest):
        calls.append(((col, row), tracks.copy()))
        return real(grid, local, col, row, heading, published, tracks, *rest)

    monkeypatch.setattr(scheduler_module, "plan_one", spy)
    assert uploads(s.tick(1.0))
    (start, tracks), *_ = calls
    assert start == tuple(v.cells[-1])  # the new stage starts after the remaining waypoints
    assert np.array_equal(tracks[0], s._track_of(neighbour, offset=remaining)[1])
    assert not np.array_equal(tracks[0], s._track_of(neighbour, offset=1)[1])


def test_same_seed_same_plans_and_a_vehicle_plans_from_its_own_map_only():
    plans = []
    for _ in range(2):
        s = scheduler(PlannerConfig(n_uavs=2, stages=3, comm_distance_cells=0.0))
        plans.append([[(it.x, it.y) for it in up.items] for up in uploads(s.tick(0.0))])
        # out of range (cd = 0): vehicle 1's map holds only what vehicle 1 saw
        seen_by_2 = s.local[1] & ~s.local[0]
        assert seen_by_2.any() and not (s.local[0] & seen_by_2).any()
    assert plans[0] == plans[1]


def test_memory_stays_flat_per_stage():
    s = scheduler(PlannerConfig(n_uavs=2, stages=30))
    now = 0.0
    for _ in range(30):
        for up in uploads(s.tick(now)):
            s.upload_finished(up.index, now)
        for i in range(2):
            fly_mission(s, i, now)
        now += 1.0
    assert len(s.stages) >= 25
    assert all(len(v.stage_ends) <= 2 for v in s.vehicles)
    assert not s._stage_plan_time or max(s._stage_plan_time) > len(s.stages)


def test_the_upload_lead_covers_a_quarter_second_of_wall_time_at_high_speed_ups():
    cfg = PlannerConfig(n_uavs=1, upload_lead_waypoints=2)
    grid = Grid.for_config(CIRCLE.mission, cfg)
    # 200 m cells at 25 m/s: 8 s of flight a cell; at 160x that is 50 ms of wall time
    assert Scheduler(grid, CIRCLE.georef, cfg, 1, speedup=160.0).lead_waypoints == 5
    assert Scheduler(grid, CIRCLE.georef, cfg, 1, speedup=1000.0).lead_waypoints == cfg.horizon_steps
    assert Scheduler(grid, CIRCLE.georef, cfg, 1, speedup=1.0).lead_waypoints == 2  # real time: as configured


def test_the_last_stage_ends_even_when_its_end_report_is_lost():
    cfg = PlannerConfig(n_uavs=1, stages=1)
    s = scheduler(cfg, n=1)
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    v = s.vehicles[0]
    fly_mission(s, 0, 0.1, upto=len(v.cells) - 1)  # the last MISSION_ITEM_REACHED is lost
    assert not s.finished and s.tick(0.2) == []
    actions = s.tick(0.1 + s.stall_s + 0.01)  # nothing heard of it for the stall time: the stage is over
    assert s.finished and [a.data["stage"] for a in actions if isinstance(a, Record)] == [1]


def test_a_stage_ended_by_several_vehicles_in_one_batch_has_the_coverage_after_the_last():
    s = scheduler(PlannerConfig(n_uavs=2, stages=2))
    for up in uploads(s.tick(0.0)):
        s.upload_finished(up.index, 0.0)
    v1, v2 = s.vehicles
    fly_mission(s, 0, 1.0, upto=len(v1.cells) - 1)
    fly_mission(s, 1, 1.0, upto=len(v2.cells) - 1)
    # one receive batch (one time): vehicle 1 ends its stage, vehicle 2 reports a new cell, then ends it
    s.on_message(0, position(1, v1.cells[-1]), 2.0)
    s.on_message(0, reached(1, len(v1.cells) - 1), 2.0)
    s.on_message(1, position(2, v2.cells[-1]), 2.0)
    actions = s.on_message(1, reached(2, len(v2.cells) - 1), 2.0)
    [stage] = [a.data for a in actions if isinstance(a, Record) and a.topic == "/planner/stage"]
    assert stage["coverage"] == s.coverage()  # as replay rebuilds it from the log at that moment
