"""decsmu_base.clock: paced time that yields (adaptive) and waits for serve (lockstep), on a fake wall clock."""

import os

import pytest

from decsmu_base.clock import DEFAULT_MAX_LATE_S, ClockError, ClockFile, FollowerClock, SimClock


class Wall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_a_clock_that_keeps_up_runs_at_the_wall_clock():
    wall = Wall()
    clock = SimClock(wall=wall)
    for _ in range(100):
        clock.wait_s(clock.now() + 0.01)
        wall.t += 0.01
    assert clock.now() == pytest.approx(1.0)
    assert clock.yielded_s == 0.0 and clock.speedup_ratio() == pytest.approx(1.0)


def test_a_planned_sleep_is_not_lateness_but_a_starved_wake_counts_only_max_late():
    wall = Wall()
    clock = SimClock(wall=wall)
    clock.now()
    clock.wait_s(5.0)  # nothing due for 5 s: a long sleep as planned
    wall.t += 5.0
    assert clock.now() == pytest.approx(5.0)
    clock.wait_s(5.01)
    wall.t += 2.01  # woke 2 s later than planned: the process was not scheduled
    assert clock.now() == pytest.approx(5.01 + DEFAULT_MAX_LATE_S)
    assert clock.yielded_s == pytest.approx(2.0 - DEFAULT_MAX_LATE_S)
    assert clock.speedup_ratio() < 0.75


def test_lockstep_holds_the_vehicles_within_slack_of_the_follower_and_never_goes_back():
    wall = Wall()
    shared = ClockFile.create(0.025, slots=2)
    try:
        vehicles = [SimClock(shared=ClockFile.open(shared.path), slot=k, wall=wall) for k in range(2)]
        follower = FollowerClock(shared, wall=wall)
        for _ in range(10):  # nobody follows yet: free running
            wall.t += 0.01
            for clock in vehicles:
                clock.now()
        assert shared.slot_s(0) == pytest.approx(0.1)
        assert follower.now() == pytest.approx(0.1)  # serve reads: from now on the vehicles wait for it
        for _ in range(100):
            wall.t += 0.01
            times = [clock.now() for clock in vehicles]
        assert times == [pytest.approx(0.125)] * 2  # 25 ms of slack past serve's reading, no more
        assert vehicles[0].held_s == pytest.approx(1.0 - 0.025)
        assert vehicles[0].wait_s(10.0) <= 0.002  # held: it looks again soon
        assert follower.now() == pytest.approx(0.125)
        wall.t += 0.01
        assert vehicles[0].now() == pytest.approx(0.135)
        assert follower.now() == pytest.approx(0.125)  # the slowest live slot is serve's time
        assert shared.slowest() == 1
        shared.drop(1)
        assert follower.now() == pytest.approx(0.135)
        wall.t += 40.0
        assert follower.stalled_s() == pytest.approx(40.0)
    finally:
        shared.close()


def test_a_file_that_is_not_a_clock_is_refused_by_name(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_bytes(b"hello, this is not a clock file at all")
    for path in (bad, tmp_path / "missing"):
        with pytest.raises(ClockError, match=str(path)):
            ClockFile.open(path)
    assert bad.read_bytes().startswith(b"hello")  # read, never changed
    shared = ClockFile.create(0.01)
    try:
        with pytest.raises(ClockError, match="slot 3"):
            SimClock(shared=shared, slot=3)
        assert oct(os.fstat(shared.fd).st_mode & 0o777) == "0o600"  # mkstemp's: only its owner
        # no name: a serve killed while its vehicles start leaves nothing in /dev/shm
        assert os.fstat(shared.fd).st_nlink == 0 and str(shared.path) == f"/dev/fd/{shared.fd}"
    finally:
        shared.close()
