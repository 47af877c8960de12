"""MAVSDK 4.1 (a ground station we did not write) against sim_vehicle on UDP loopback."""

import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.plugins.mission_raw.mission_raw import MissionRaw  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import Telemetry  # noqa: E402

from decsmu_base.georef import Georef  # noqa: E402
from mission_io.missions import path_to_items  # noqa: E402
from sim_vehicle.launch import spawn_vehicle  # noqa: E402

START_LAT, START_LON = 21.5, -158.0
HOME = Georef(START_LAT, START_LON, 1.0)


@pytest.fixture
def station():
    # port 0: the vehicle binds a port the OS chooses and spawn_vehicle reads it back.
    # 10 deg/s: the orbit geometry below is worked out for it (the default is serve's 45)
    vehicle = spawn_vehicle(
        sysid=1,
        lat_deg=START_LAT,
        lon_deg=START_LON,
        heading_deg=90.0,
        speedup=10.0,
        extra_args=["--max-turn-rate-deg-s", "10"],
    )
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(gcs.add_any_connection(f"udpout://127.0.0.1:{vehicle.port}")) == 0  # ConnectionResult.SUCCESS
        system = gcs.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover sim_vehicle"
        yield system, vehicle
    finally:
        gcs.destroy()
        vehicle.stop()


def test_mavsdk_streams_positions_that_match_the_simulation(station):
    system, vehicle = station
    telemetry = Telemetry(system)
    samples = []
    end = time.monotonic() + 6.0
    while time.monotonic() < end and len(samples) < 4:
        p = telemetry.position()
        if p.latitude_deg == p.latitude_deg:  # not NaN: the first position has arrived
            samples.append((time.monotonic(), p))
        time.sleep(0.3)
    assert len(samples) >= 3
    xy = [HOME.latlon_to_xy_m(p.latitude_deg, p.longitude_deg) for _, p in samples]
    for (east_m, south_m), (_, p) in zip(xy, samples):
        # No mission: it orbits its start (the loiter radius is 215 m; from the centre it swings
        # out to at most 2 turn radii, 286 m), instead of flying off.
        assert math.hypot(east_m, south_m) < 2 * 25.0 / math.radians(10.0) + 5.0
        assert p.relative_altitude_m == pytest.approx(120.0, abs=0.01)
    assert xy[0] != xy[-1]
    # 25 m/s of simulated time at 10x along the track (0.3 s wall is 75 m, a 20 deg arc of the
    # circle, whose chord is 0.5 % shorter); MAVSDK's sampling adds up to a position period of jitter.
    track_m = sum(math.dist(a, b) for a, b in zip(xy, xy[1:]))
    assert track_m / (samples[-1][0] - samples[0][0]) == pytest.approx(250.0, rel=0.25)


def _raw(item):
    return RawItem(
        seq=item.seq,
        frame=item.frame,
        command=item.command,
        current=1 if item.seq == 0 else 0,
        autocontinue=item.autocontinue,
        param1=0.0,
        param2=0.0,
        param3=0.0,
        param4=0.0,
        x=item.x,
        y=item.y,
        z=item.z,
        mission_type=0,
    )


def _fields(raw):
    return (
        raw.seq,
        raw.frame,
        raw.command,
        raw.current,
        raw.autocontinue,
        raw.param1,
        raw.param2,
        raw.param3,
        raw.param4,
        raw.x,
        raw.y,
        raw.z,
        raw.mission_type,
    )


def test_mavsdk_mission_raw_upload_download_identical_then_clear(station):
    system, _ = station
    mission_raw = MissionRaw(system)
    georef = Georef(START_LAT + 0.01, START_LON, 800.0, 120.0)
    items = [_raw(it) for it in path_to_items([(0, 0), (1, 1), (2, 2), (3, 2), (4, 2), (5, 1), (6, 0)], georef)]
    mission_raw.upload_mission(items)
    downloaded = mission_raw.download_mission()
    assert [_fields(d) for d in downloaded] == [_fields(i) for i in items]
    mission_raw.clear_mission()
    assert mission_raw.download_mission() == []


def test_mavsdk_flies_one_vehicle_of_a_swarm_process_through_a_lossy_radio():
    """`sim_vehicle --count 3`: MAVSDK, through a radio losing 5 % each way, talks to vehicle 2
    on its own port as to a lone vehicle (its sysid, its position, a mission round trip), and
    vehicles 1 and 3, which share the process, hold no mission of it.

    MAVSDK 4.1 uploading waits for the vehicle to re-request a lost item, but only for about five
    of its timeouts (0.5 s of wall time by default), while the spec's default for the vehicle's
    re-request is 1.5 s: two losses on one item end its upload with TIMEOUT (once in a loaded
    suite at 10 % loss). The vehicles re-request after 0.4 s here."""
    from mission_io.client import MissionClient
    from mission_io.link import Link
    from mission_io.proxy import Impairment, LossyProxy
    from sim_vehicle.launch import spawn_swarm

    starts = {s: (START_LAT, START_LON + 0.02 * (s - 2)) for s in (1, 2, 3)}
    swarm = spawn_swarm(
        [{"sysid": s, "lat_deg": lat, "lon_deg": lon, "heading_deg": 90.0} for s, (lat, lon) in starts.items()],
        speedup=5.0,
        extra_args=["--mission-item-timeout-s", "0.4"],
    )
    gcs = None
    try:
        assert sorted(swarm.addresses) == [1, 2, 3] and len({p for _, p in swarm.addresses.values()}) == 3
        with LossyProxy(swarm.addresses[2], impairment=Impairment(drop=0.05), seed=11) as proxy:
            gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            assert int(gcs.add_any_connection(f"udpout://127.0.0.1:{proxy.port}")) == 0
            system = gcs.first_autopilot(15.0)
            assert system is not None, "MAVSDK did not discover vehicle 2 of the swarm"
            assert system.get_system_id() == 2
            telemetry = Telemetry(system)
            end = time.monotonic() + 10.0
            p = telemetry.position()
            while p.latitude_deg != p.latitude_deg and time.monotonic() < end:  # NaN until the first one
                time.sleep(0.1)
                p = telemetry.position()
            # it orbits its own start (within 2 turn radii at serve's 45 deg/s, plus a margin), not another's
            here = Georef(*starts[2], 1.0).latlon_to_xy_m(p.latitude_deg, p.longitude_deg)
            assert math.hypot(*here) < 300.0, here
            mission_raw = MissionRaw(system)
            georef = Georef(START_LAT + 0.01, START_LON, 800.0, 120.0)
            items = [_raw(it) for it in path_to_items([(0, 0), (1, 1), (2, 2), (3, 2), (4, 2)], georef)]
            mission_raw.upload_mission(items)
            assert [_fields(d) for d in mission_raw.download_mission()] == [_fields(i) for i in items]
            assert proxy.stats.up.dropped + proxy.stats.down.dropped > 0
        for sysid in (1, 3):
            host, port = swarm.addresses[sysid]
            with Link(f"udpout:{host}:{port}") as link:
                assert link.wait_heartbeat(sysid, 10.0) is not None
                assert MissionClient(link, sysid).download() == []
    finally:
        if gcs is not None:
            gcs.destroy()
        swarm.stop()
