import pytest

from mission_io.link import Link
from sim_vehicle.launch import spawn_vehicle

START_LAT, START_LON = 21.5, -158.0
# The tests' geometry (turn radius 143 m, loiter radius 215 m) is worked out for 10 deg/s, the
# vehicle's default until it took serve's 45 deg/s; a test's own extra_args come after and win.
TURN_RATE_ARGS = ("--max-turn-rate-deg-s", "10")


@pytest.fixture
def vehicles():
    """A factory: vehicles(sysid=..., speedup=..., extra_args=[...]) -> (VehicleProcess, Link) that
    has answered a heartbeat; every process started is stopped at the end. Each vehicle binds a
    port the OS chooses (port 0) and reports it, so tests beside other jobs never race for one."""
    started = []

    def start(
        *,
        sysid=1,
        speedup=20.0,
        heading_deg=90.0,
        lat_deg=START_LAT,
        lon_deg=START_LON,
        extra_args=(),
        link_kwargs=None,
    ):
        vehicle = spawn_vehicle(
            sysid=sysid,
            lat_deg=lat_deg,
            lon_deg=lon_deg,
            heading_deg=heading_deg,
            speedup=speedup,
            extra_args=[*TURN_RATE_ARGS, *extra_args],
        )
        link = Link(vehicle.url, **(link_kwargs or {}))
        started.append((vehicle, link))
        assert link.wait_heartbeat(sysid, timeout_s=10.0) is not None, vehicle.stop()
        return vehicle, link

    yield start
    for vehicle, link in started:
        link.close()
        vehicle.stop()
