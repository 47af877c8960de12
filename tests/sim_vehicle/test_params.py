"""sim_vehicle's parameters (mavlink.io parameter protocol) from pymavlink, MAVProxy and MAVSDK.

PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET, answered with PARAM_VALUE (REAL32). A set
takes effect at once (the ground speed follows the airspeed), a bad value is refused with the
unchanged PARAM_VALUE and a STATUSTEXT, and only the owner ground station writes.
"""

import math
import shutil
import sys
import time
from pathlib import Path

import pytest
from conftest import START_LAT, START_LON

from decsmu_base.georef import Georef
from mission_io.link import Link
from mission_io.link import mavlink2 as M
from sim_vehicle.launch import spawn_vehicle
from sim_vehicle.vehicle import PARAM_LIST_INTERVAL_S, PARAMS, SimVehicle, VehicleConfig

HOME = Georef(START_LAT, START_LON, 1.0)
NAMES = [name for name, _ in PARAMS]
REAL32 = M.MAV_PARAM_TYPE_REAL32


def collect(link, seconds, kinds):
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out += [(time.monotonic(), m) for m in link.recv(end - time.monotonic()) if m.get_type() in kinds]
    return out


def param_set(link, name, value, param_type=REAL32, sysid=1):
    link.send(M.MAVLink_param_set_message(sysid, 1, name.encode(), value, param_type))


def values(msgs):
    return [(m.param_id, m.param_value, m.param_index) for _, m in msgs if m.get_type() == "PARAM_VALUE"]


def ground_speed_m_s(link, seconds=1.0):
    """(speed from vx/vy, speed from the positions' change over time_boot_ms) of the stream."""
    positions = [m for _, m in collect(link, seconds, {"GLOBAL_POSITION_INT"})]
    assert len(positions) >= 5
    reported = math.hypot(positions[-1].vx, positions[-1].vy) / 100.0
    xy = [HOME.latlon_to_xy_m(m.lat / 1e7, m.lon / 1e7) for m in positions[-5:]]
    track_m = sum(math.dist(a, b) for a, b in zip(xy, xy[1:]))
    return reported, track_m / ((positions[-1].time_boot_ms - positions[-5].time_boot_ms) / 1000.0)


# -- pymavlink (our Link) --------------------------------------------------------------------------


def test_request_list_answers_every_parameter_paced(vehicles):
    vehicle, link = vehicles(speedup=5.0)
    link.send(M.MAVLink_param_request_list_message(1, 1))
    msgs = collect(link, 1.0, {"PARAM_VALUE"})
    assert [m.param_id for _, m in msgs] == NAMES  # ids up to 16 characters, in index order
    assert all(m.param_count == len(PARAMS) and m.param_type == REAL32 for _, m in msgs)
    assert [m.param_index for _, m in msgs] == list(range(len(PARAMS)))
    by_name = {m.param_id: m.param_value for _, m in msgs}
    # conftest's vehicles fly 10 deg/s; no --acceptance-radius-m: 1.5 turn radii
    assert by_name == {
        "AIRSPEED_M_S": 25.0,
        "TURN_RATE_DEG_S": 10.0,
        "ACCEPT_RADIUS_M": pytest.approx(1.5 * 25.0 / math.radians(10.0), rel=1e-6),
        "POSITION_RATE_HZ": 5.0,
        "ATTITUDE_RATE_HZ": 5.0,
    }
    # paced, not one burst: PARAM_LIST_INTERVAL_S of wall time apart (a wake may come up to 10 ms late)
    gaps = [b - a for (a, _), (b, _) in zip(msgs, msgs[1:])]
    assert all(gap > 0.5 * PARAM_LIST_INTERVAL_S for gap in gaps), gaps


def test_request_read_by_id_and_by_index_and_unknown_ones_are_ignored(vehicles):
    vehicle, link = vehicles(speedup=5.0)
    link.send(M.MAVLink_param_request_read_message(1, 1, b"TURN_RATE_DEG_S", -1))
    link.send(M.MAVLink_param_request_read_message(1, 1, b"IGNORED", 3))  # an index wins over the id
    link.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    link.send(M.MAVLink_param_request_read_message(1, 1, b"", 77))
    link.send(M.MAVLink_param_request_read_message(2, 1, b"AIRSPEED_M_S", -1))  # another system's
    assert values(collect(link, 1.0, {"PARAM_VALUE"})) == [("TURN_RATE_DEG_S", 10.0, 1), ("POSITION_RATE_HZ", 5.0, 3)]


def test_set_airspeed_applies_at_once_and_the_ground_speed_follows(vehicles):
    vehicle, link = vehicles(speedup=10.0)
    assert ground_speed_m_s(link) == (pytest.approx(25.0, abs=0.02), pytest.approx(25.0, rel=0.02))
    param_set(link, "AIRSPEED_M_S", 32.0)
    assert values(collect(link, 0.5, {"PARAM_VALUE"})) == [("AIRSPEED_M_S", 32.0, 0)]
    assert ground_speed_m_s(link) == (pytest.approx(32.0, abs=0.02), pytest.approx(32.0, rel=0.02))
    link.send(M.MAVLink_param_request_read_message(1, 1, b"AIRSPEED_M_S", -1))
    assert values(collect(link, 0.5, {"PARAM_VALUE"})) == [("AIRSPEED_M_S", 32.0, 0)]


@pytest.mark.parametrize(
    "name,value,param_type,why",
    [
        ("AIRSPEED_M_S", 500.0, REAL32, "must be in (0, 400]"),
        ("AIRSPEED_M_S", math.nan, REAL32, "must be in (0, 400]"),
        ("TURN_RATE_DEG_S", 0.0, REAL32, "must be in (0, 360]"),
        ("ACCEPT_RADIUS_M", -5.0, REAL32, "must be > 0"),
        ("POSITION_RATE_HZ", 0.0, REAL32, "positions cannot be off"),
        ("ATTITUDE_RATE_HZ", 101.0, REAL32, "must be in [0, 100]"),
        ("AIRSPEED_M_S", 30.0, M.MAV_PARAM_TYPE_INT32, "REAL32 only"),
    ],
)
def test_a_bad_value_is_refused_with_the_unchanged_value_and_a_statustext(vehicles, name, value, param_type, why):
    vehicle, link = vehicles(speedup=5.0)
    before = dict(zip(NAMES, [25.0, 10.0, pytest.approx(214.859, abs=1e-3), 5.0, 5.0]))
    param_set(link, name, value, param_type)
    msgs = collect(link, 0.5, {"PARAM_VALUE", "STATUSTEXT"})
    assert values(msgs) == [(name, before[name], NAMES.index(name))]
    # the refusal; not the start's "loitering at ..." notice, which may come after a quick first reply
    [text] = [m.text for _, m in msgs if m.get_type() == "STATUSTEXT" and not m.text.startswith("loitering")]
    assert text.startswith(name) and why in text


def test_only_the_owner_sets_watchers_read(vehicles):
    vehicle, owner = vehicles(speedup=5.0)
    with Link(vehicle.url) as watcher:  # another port: a watcher
        assert watcher.wait_heartbeat(1, 5.0) is not None
        param_set(watcher, "AIRSPEED_M_S", 40.0)
        watcher.send(M.MAVLink_param_request_read_message(1, 1, b"AIRSPEED_M_S", -1))
        msgs = collect(watcher, 0.5, {"PARAM_VALUE", "STATUSTEXT"})
        assert values(msgs) == [("AIRSPEED_M_S", 25.0, 0)] * 2  # the unchanged value, then the read
        assert [m.text for _, m in msgs if m.get_type() == "STATUSTEXT"] == [
            "Param set AIRSPEED_M_S denied: not the owner"
        ]
        assert values(collect(owner, 0.2, {"PARAM_VALUE"})) == []  # answers go to their asker only
        param_set(owner, "AIRSPEED_M_S", 40.0)  # the owner's set: every peer hears the new value
        assert values(collect(watcher, 0.5, {"PARAM_VALUE"})) == [("AIRSPEED_M_S", 40.0, 0)]
    assert "1 denied writes" in vehicle.stop()


def test_with_gcs_writes_any_a_watcher_sets(vehicles):
    vehicle, owner = vehicles(speedup=5.0, extra_args=["--gcs-writes", "any"])
    with Link(vehicle.url) as watcher:
        assert watcher.wait_heartbeat(1, 5.0) is not None
        param_set(watcher, "TURN_RATE_DEG_S", 30.0)
        assert values(collect(owner, 0.5, {"PARAM_VALUE"})) == [("TURN_RATE_DEG_S", 30.0, 1)]


def test_position_rate_parameter_changes_the_stream(vehicles):
    vehicle, link = vehicles(speedup=20.0)  # 5 Hz simulated: 100/s of wall time
    param_set(link, "POSITION_RATE_HZ", 1.0)
    assert values(collect(link, 0.3, {"PARAM_VALUE"})) == [("POSITION_RATE_HZ", 1.0, 3)]
    assert 30 <= len(collect(link, 2.0, {"GLOBAL_POSITION_INT"})) <= 50  # 1 Hz simulated at 20x: 20/s


def test_a_lossy_link_gets_the_missing_ones_by_index(vehicles):
    """A ground station that lost some of the list re-reads the missing indexes (as MAVProxy and MAVSDK do)."""
    vehicle, link = vehicles(speedup=5.0, link_kwargs={"loss_rate": 0.4, "loss_seed": 3})
    link.send(M.MAVLink_param_request_list_message(1, 1))
    got = {m.param_index: m.param_value for _, m in collect(link, 0.5, {"PARAM_VALUE"})}
    for _ in range(30):
        missing = [i for i in range(len(PARAMS)) if i not in got]
        if not missing:
            break
        for i in missing:
            link.send(M.MAVLink_param_request_read_message(1, 1, b"", i))
        got.update({m.param_index: m.param_value for _, m in collect(link, 0.2, {"PARAM_VALUE"})})
    assert sorted(got) == list(range(len(PARAMS)))


# -- in-process: effects that need the vehicle's state ---------------------------------------------


def test_a_slower_turn_rate_keeps_the_orbit_flyable():
    vehicle = SimVehicle(VehicleConfig(port=0, lat_deg=START_LAT, lon_deg=START_LON, max_turn_rate_deg_s=45.0))
    sent = []
    gcs = M.MAVLink(None, 255, 190)
    try:
        for _ in range(50):
            sent += [out.msg for out in vehicle.core.step()]
        assert vehicle.flight.orbit.radius_m == pytest.approx(1.5 * 25.0 / math.radians(45.0))
        msg = M.MAVLink_param_set_message(1, 1, b"TURN_RATE_DEG_S", 5.0, REAL32)
        msg.pack(gcs)
        sent += [out.msg for out in vehicle.core.handle(msg, time.monotonic())]
        assert vehicle.flight.max_turn_rate_rad_s == pytest.approx(math.radians(5.0))
        # the acceptance radius keeps its value (48 m), the loiter radius is 1.5 new turn radii
        assert vehicle.flight.acceptance_radius_m == pytest.approx(1.5 * 25.0 / math.radians(45.0))
        assert vehicle.flight.orbit.radius_m == pytest.approx(1.5 * 25.0 / math.radians(5.0))
        assert [(m.param_id, m.param_value) for m in sent if m.get_type() == "PARAM_VALUE"] == [
            ("TURN_RATE_DEG_S", 5.0)
        ]
    finally:
        vehicle.sock.close()


# -- MAVProxy ---------------------------------------------------------------------------------------


def _mavproxy() -> str:
    found = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    if not Path(found).exists():
        pytest.skip("MAVProxy is not installed (pip install -e '.[interop]')")
    return found


@pytest.mark.mavproxy
def test_mavproxy_param_show_and_set(tmp_path):
    pexpect = pytest.importorskip("pexpect")
    vehicle = spawn_vehicle(sysid=1, lat_deg=START_LAT, lon_deg=START_LON, speedup=5.0)  # an OS-assigned port
    child = pexpect.spawn(
        _mavproxy(),
        [
            f"--master=udpout:127.0.0.1:{vehicle.port}",
            "--no-state",
            "--mav20",
            "--default-modules=param,link,cmdlong",
        ],
        cwd=str(tmp_path),
        encoding="utf-8",
        timeout=30,
    )
    try:
        child.expect(r"Received (\d+) parameters")  # MAVProxy fetches the list by itself
        assert int(child.match.group(1)) == len(PARAMS)
        child.sendline("param show *")
        shown = {}
        while len(shown) < len(PARAMS):
            child.expect(r"([A-Z_]{4,16}) +(-?[0-9.]+)\r\n")
            shown[child.match.group(1)] = float(child.match.group(2))
        assert shown == {
            "AIRSPEED_M_S": 25.0,
            "TURN_RATE_DEG_S": 45.0,
            "ACCEPT_RADIUS_M": pytest.approx(47.746, abs=1e-3),
            "POSITION_RATE_HZ": 5.0,
            "ATTITUDE_RATE_HZ": 5.0,
        }
        child.sendline("param set AIRSPEED_M_S 900")  # refused: MAVProxy shows the vehicle's STATUSTEXT and gives up
        child.expect(r"AIRSPEED_M_S 900.0 must be in \(0, 400\]")
        child.expect(r"Failed to set AIRSPEED_M_S to 900")
        child.sendline("param set AIRSPEED_M_S 31.5")
        child.sendline("param fetch AIRSPEED_M_S")
        child.expect(r"AIRSPEED_M_S = 31.5000000")
        child.sendline("exit")
    finally:
        child.close(force=True)
    with Link(vehicle.url) as link:  # the vehicle flies the new airspeed
        assert link.wait_heartbeat(1, 10.0) is not None
        [(_, position)] = collect(link, 0.5, {"GLOBAL_POSITION_INT"})[-1:]
        assert math.hypot(position.vx, position.vy) == pytest.approx(3150, abs=2)
    vehicle.stop()


# -- MAVSDK -----------------------------------------------------------------------------------------


def test_mavsdk_param_plugin_gets_all_and_sets_a_float():
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.param.param import Param
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    vehicle = spawn_vehicle(sysid=1, lat_deg=START_LAT, lon_deg=START_LON, heading_deg=90.0, speedup=10.0)
    gcs = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert int(gcs.add_any_connection(f"udpout://127.0.0.1:{vehicle.port}")) == 0
        system = gcs.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover sim_vehicle"
        param = Param(system)
        every = param.get_all_params()
        assert {p.name: p.value for p in every.float_params} == {
            "AIRSPEED_M_S": 25.0,
            "TURN_RATE_DEG_S": 45.0,
            "ACCEPT_RADIUS_M": pytest.approx(47.746, abs=1e-3),
            "POSITION_RATE_HZ": 5.0,
            "ATTITUDE_RATE_HZ": 5.0,
        }
        assert not every.int_params
        param.set_param_float("AIRSPEED_M_S", 20.0)
        assert param.get_param_float("AIRSPEED_M_S") == 20.0
        telemetry = Telemetry(system)
        end = time.monotonic() + 5.0
        speed = None
        while time.monotonic() < end:
            v = telemetry.velocity_ned()
            speed = math.hypot(v.north_m_s, v.east_m_s)
            if abs(speed - 20.0) < 0.05:
                break
            time.sleep(0.1)
        assert speed == pytest.approx(20.0, abs=0.05)
        with pytest.raises(Exception):  # refused: MAVSDK reports the failed set
            param.set_param_float("AIRSPEED_M_S", 900.0)
        assert param.get_param_float("AIRSPEED_M_S") == 20.0
    finally:
        gcs.destroy()
        vehicle.stop()
