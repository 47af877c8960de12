import math

import pytest

from decsmu_base.georef import Georef
from mission_io.missions import path_to_items
from sim_vehicle.dynamics import State, step
from sim_vehicle.guidance import (
    default_acceptance_radius_m,
    distance_m,
    loiter_radius_m,
    min_turn_radius_m,
    orbit_clockwise_for,
    orbit_turn_rate_command,
    turn_rate_command,
)

V = 25.0
W = math.radians(10.0)


def fly(targets, state, acceptance_m, dt=0.02, max_s=2000.0):
    """Dynamics + guidance, no sockets -> (reached seqs in order, sim time)."""
    reached, seq, t = [], 0, 0.0
    while seq < len(targets) and t < max_s:
        tx, ty = targets[seq]
        state = step(state, turn_rate_command(state.x_m, state.y_m, state.theta_rad, tx, ty, W), dt, V, W)
        t += dt
        if distance_m(state.x_m, state.y_m, tx, ty) <= acceptance_m:
            reached.append(seq)
            seq += 1
    return reached, t


def test_turn_command_sign_and_saturation():
    assert turn_rate_command(0, 0, 0.0, 100, 100, W) == pytest.approx(W)  # left, saturated
    assert turn_rate_command(0, 0, 0.0, 100, -100, W) == pytest.approx(-W)
    assert turn_rate_command(0, 0, 0.0, 1000, 1, W) == pytest.approx(2.0 * math.atan2(1, 1000))
    assert turn_rate_command(0, 0, 0.0, -100, 1e-9, W) == pytest.approx(W)  # behind: turn, never reverse


def test_default_acceptance_is_one_and_a_half_turn_radii():
    assert default_acceptance_radius_m(V, 10.0) == pytest.approx(1.5 * V / W)


def test_grid_path_with_45_degree_turns_is_flown_in_order():
    georef = Georef(21.829324, -158.366117, 800.0)
    path = [(10, 10), (11, 11), (12, 12), (13, 12), (14, 12), (15, 11), (16, 10)]
    targets = []
    for item in path_to_items(path, georef):
        east, south = georef.latlon_to_xy_m(item.lat_deg, item.lon_deg)
        targets.append((east, -south))
    x0, y0 = targets[0][0] - 800.0, targets[0][1] + 800.0
    reached, t = fly(targets, State(x0, y0, -math.pi / 4), default_acceptance_radius_m(V, 10.0))
    assert reached == list(range(7))
    # Pass-through: shorter than flying the legs centre to centre (5 diagonal, 2 straight legs).
    assert t < (5 * 800 * math.sqrt(2) + 2 * 800) / V


def test_waypoint_inside_the_turn_circle_is_still_captured():
    reached, t = fly([(0.0, 60.0)], State(0.0, 0.0, 0.0), default_acceptance_radius_m(V, 10.0))
    assert reached == [0]


def test_waypoint_behind_is_reached_by_turning_around():
    reached, t = fly([(-2000.0, 0.0)], State(0.0, 0.0, 0.0), 50.0)
    assert reached == [0] and t < (2000 + 2 * math.pi * V / W + 200) / V


def orbit(state, cx, cy, radius, clockwise, seconds, dt=0.02):
    """Dynamics + orbit guidance -> the distances from the centre and the commanded rates, per step."""
    distances, rates = [], []
    for _ in range(round(seconds / dt)):
        rate = orbit_turn_rate_command(state.x_m, state.y_m, state.theta_rad, cx, cy, radius, clockwise, V, W)
        state = step(state, rate, dt, V, W)
        distances.append(math.hypot(state.x_m - cx, state.y_m - cy))
        rates.append(rate)
    return distances, rates


@pytest.mark.parametrize("clockwise", [True, False])
@pytest.mark.parametrize("radius_turn_radii", [1.0, 1.5, 3.0, 10.0])
@pytest.mark.parametrize(
    "start",
    [State(0.0, 0.0, 0.0), State(5000.0, 3000.0, 2.0), State(-800.0, 0.0, math.pi), State(0.0, 300.0, 0.0)],
)
def test_orbit_converges_within_the_turn_rate_limit(clockwise, radius_turn_radii, start):
    radius = radius_turn_radii * V / W
    distances, rates = orbit(start, 0.0, 0.0, radius, clockwise, 600.0)
    assert max(abs(r) for r in rates) <= W  # never more than Eq. 4 can fly
    assert all(abs(d - radius) < 0.5 for d in distances[-5000:])  # the last 100 s on the circle


def test_orbit_direction_follows_the_flag():
    for clockwise, sign in ((True, -1.0), (False, 1.0)):
        _, rates = orbit(State(0.0, 0.0, 0.0), 0.0, 0.0, 400.0, clockwise, 300.0)
        assert rates[-1] == pytest.approx(sign * V / 400.0, rel=1e-3)  # theta turns counter-clockwise


@pytest.mark.parametrize("bearing_off_deg", range(-90, 91, 15))
def test_a_vehicle_arriving_at_its_last_waypoint_stays_inside_the_loiter_circle(bearing_off_deg):
    """It reached the waypoint at the acceptance radius (= the loiter radius), heading up to 90 deg
    off the waypoint; turning the shorter way, it never leaves the circle by more than a metre."""
    radius = default_acceptance_radius_m(V, 10.0)
    theta = math.pi + math.radians(bearing_off_deg)  # at (radius, 0), 0 deg heads straight at the centre
    clockwise = orbit_clockwise_for(radius, 0.0, theta, 0.0, 0.0)
    distances, _ = orbit(State(radius, 0.0, theta), 0.0, 0.0, radius, clockwise, 300.0)
    assert max(distances) < radius + 1.0


def test_orbit_clockwise_for_takes_the_shorter_turn():
    assert orbit_clockwise_for(0.0, 0.0, 0.0, 100.0, -10.0)  # heading east, centre ahead on the right
    assert not orbit_clockwise_for(0.0, 0.0, 0.0, 100.0, 10.0)
    assert orbit_clockwise_for(0.0, 0.0, 0.0, 0.0, 0.0)  # at the centre: clockwise


def test_loiter_radius_rules():
    r_min = min_turn_radius_m(V, W)
    assert r_min == pytest.approx(143.239, abs=1e-3)
    assert loiter_radius_m(0.0, V, W, 50.0) == pytest.approx(1.5 * r_min)
    assert loiter_radius_m(-100.0, V, W, 50.0) == pytest.approx(1.5 * r_min)  # unflyable
    assert loiter_radius_m(-150.0, V, W, 50.0) == 150.0  # the sign is the direction, not the size
    assert loiter_radius_m(0.0, V, W, 600.0) == 600.0
    assert loiter_radius_m(float("inf"), V, W, 50.0) == pytest.approx(1.5 * r_min)
