import math

import pytest

from mission_io.georef import Georef
from mission_io.missions import path_to_items
from sim_vehicle.dynamics import State, step
from sim_vehicle.guidance import default_acceptance_radius_m, distance_m, turn_rate_command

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
