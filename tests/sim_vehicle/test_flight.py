"""sim_vehicle.flight.Flight, the pure flying half of SimVehicle: what each step returns."""

from __future__ import annotations

import math

import pytest

from mission_io.missions import MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT
from sim_vehicle.dynamics import State
from sim_vehicle.flight import Flight, Target

V_M_S, RATE_RAD_S, ACCEPT_M = 25.0, math.radians(45.0), 70.0


def make_flight() -> Flight:
    return Flight(
        State(0.0, 0.0, 0.0),  # heading east
        100.0,
        airspeed_m_s=V_M_S,
        max_turn_rate_rad_s=RATE_RAD_S,
        acceptance_radius_m=ACCEPT_M,
        climb_rate_m_s=5.0,
        dt_s=0.1,
    )


def fly(flight: Flight, version: int, seq: int, seconds: float) -> tuple[int, list[tuple[float, int, bool]]]:
    """Step as SimVehicle does: -> the current seq after, and (time, seq, waypoint) per event."""
    events = []
    for k in range(round(seconds / flight.dt_s)):
        flight.update_plan(version, seq)
        got = flight.step(seq)
        if got is not None:
            events.append((round((k + 1) * flight.dt_s, 1), *got))
            if got[1]:
                seq = got[0] + 1
    return seq, events


def test_waypoints_are_reached_in_order_inside_the_acceptance_radius_then_it_orbits_the_last():
    f = make_flight()
    f.set_targets(
        [Target(1000.0, 0.0, 100.0, MAV_CMD_NAV_WAYPOINT, 0.0), Target(2000.0, 0.0, 150.0, MAV_CMD_NAV_WAYPOINT, 0.0)]
    )
    seq, events = fly(f, 1, 0, 100.0)
    assert [(s, w) for _, s, w in events] == [(0, True), (1, True)]
    # straight east at 25 m/s: each one reached as it crosses its acceptance circle
    assert events[0][0] == pytest.approx((1000.0 - ACCEPT_M) / V_M_S, abs=0.11)
    assert events[1][0] == pytest.approx((2000.0 - ACCEPT_M) / V_M_S, abs=0.11)
    assert seq == 2 and f.orbit is not None and f.orbit.seq is None  # past the last: the idle orbit about it
    assert (f.orbit.x_m, f.orbit.y_m, f.orbit.z_m) == (2000.0, 0.0, 150.0)
    assert f.altitude_m == pytest.approx(150.0)  # climbed to the items' z at up to 5 m/s
    assert f.update_plan(1, 2) is None  # the same plan: no second "loitering" announcement


def test_a_loiter_item_is_reached_once_on_its_circle_and_stays_current():
    f = make_flight()
    f.set_targets([Target(3000.0, 0.0, 100.0, MAV_CMD_NAV_LOITER_UNLIM, -400.0)])
    seq, events = fly(f, 1, 0, 600.0)
    assert [(s, w) for _, s, w in events] == [(0, False)] and seq == 0
    assert f.orbit.radius_m == 400.0 and not f.orbit.clockwise  # param3 < 0: counter-clockwise
    r = math.hypot(f.state.x_m - 3000.0, f.state.y_m)
    assert r == pytest.approx(400.0, rel=0.05)


def test_no_mission_means_an_orbit_where_it_is_announced_once_and_refit_keeps_it_flyable():
    f = make_flight()
    orbit = f.update_plan(0, 0)
    assert orbit is not None and (orbit.x_m, orbit.y_m) == (0.0, 0.0)
    assert orbit.radius_m == pytest.approx(
        max(1.5 * V_M_S / RATE_RAD_S, ACCEPT_M)
    )  # 1.5 R, at least the acceptance radius
    f.max_turn_rate_rad_s = math.radians(5.0)
    f.refit_orbit()
    assert f.orbit.radius_m == pytest.approx(1.5 * V_M_S / math.radians(5.0))
