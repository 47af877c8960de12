import math
import random

import pytest

from sim_vehicle.dynamics import State, compass_deg_to_theta, step, theta_to_compass_deg, wrap_pi

V = 25.0
W = math.radians(10.0)


def test_straight_step_is_eq4_exactly():
    s = step(State(1.0, 2.0, 0.3), 0.0, 0.02, V, W)
    assert s.x_m == 1.0 + 0.02 * V * math.cos(0.3)
    assert s.y_m == 2.0 + 0.02 * V * math.sin(0.3)
    assert s.theta_rad == pytest.approx(0.3, abs=1e-15)


def test_position_uses_the_old_heading_then_heading_turns():
    s = step(State(0.0, 0.0, 0.0), W, 1.0, V, W)
    assert (s.x_m, s.y_m) == (V, 0.0)
    assert s.theta_rad == pytest.approx(W)


def test_turn_rate_is_clipped_both_ways():
    assert step(State(0, 0, 0), 100.0, 0.1, V, W).theta_rad == pytest.approx(0.1 * W)
    assert step(State(0, 0, 0), -100.0, 0.1, V, W).theta_rad == pytest.approx(-0.1 * W)


def test_speed_is_constant_and_turn_never_exceeds_the_limit_for_any_command():
    rng = random.Random(7)
    s = State(0.0, 0.0, 0.0)
    for _ in range(2000):
        nxt = step(s, rng.uniform(-5, 5), 0.02, V, W)
        assert math.hypot(nxt.x_m - s.x_m, nxt.y_m - s.y_m) == pytest.approx(0.02 * V, rel=1e-12)
        assert abs(wrap_pi(nxt.theta_rad - s.theta_rad)) <= 0.02 * W + 1e-12
        s = nxt


def test_full_turn_at_the_limit_is_a_circle_of_radius_v_over_omega():
    s = State(0.0, 0.0, 0.0)
    dt = 0.01
    steps = round(2 * math.pi / W / dt)
    max_y = 0.0
    for _ in range(steps):
        s = step(s, W, dt, V, W)
        max_y = max(max_y, s.y_m)
    assert math.hypot(s.x_m, s.y_m) < 1.0
    assert max_y == pytest.approx(2 * V / W, rel=1e-3)


@pytest.mark.parametrize(
    "compass,theta", [(0, math.pi / 2), (90, 0.0), (180, -math.pi / 2), (270, -math.pi), (45, math.pi / 4)]
)
def test_compass_and_theta(compass, theta):
    assert compass_deg_to_theta(compass) == pytest.approx(theta)
    assert theta_to_compass_deg(compass_deg_to_theta(compass)) == pytest.approx(compass % 360)
