"""sim_vehicle.launch: OS-assigned ports read back from the vehicle, clear start-up errors."""

import subprocess
import sys
import time

import pytest

from mission_io.link import Link
from sim_vehicle.launch import VehicleProcess, VehicleStartError, spawn_vehicle, spawn_vehicles


def fake(code):
    """A process standing in for a vehicle (stdout and stderr piped as spawn_vehicle does)."""
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return VehicleProcess(process, 9, 0)


def test_a_silent_process_times_out_is_stopped_and_named():
    vehicle = fake("import sys, time; print('warming up', file=sys.stderr, flush=True); time.sleep(60)")
    t0 = time.monotonic()
    with pytest.raises(VehicleStartError) as info:
        vehicle.wait_ready(0.5)
    assert time.monotonic() - t0 < 8.0
    message = str(info.value)
    assert "sysid 9" in message and "within 0.5 s" in message and "warming up" in message
    assert not vehicle.alive() and vehicle.exit_code is not None  # stopped, not left behind
    assert info.value.stderr.strip() == "warming up"


def test_a_process_that_exits_gives_its_exit_code_and_stderr():
    vehicle = fake("import sys; print('sim_vehicle: error: no', file=sys.stderr); sys.exit(3)")
    with pytest.raises(VehicleStartError) as info:
        vehicle.wait_ready(5.0)
    assert info.value.exit_code == 3 and vehicle.exit_code == 3
    assert "exited with code 3" in str(info.value) and "sim_vehicle: error: no" in str(info.value)


def test_a_wrong_first_line_is_refused():
    vehicle = fake("import time; print('hello', flush=True); time.sleep(60)")
    with pytest.raises(VehicleStartError, match="got 'hello'"):
        vehicle.wait_ready(5.0)
    assert not vehicle.alive()


def test_spawn_without_waiting_then_many_at_once():
    one = spawn_vehicle(sysid=3, wait=False, speedup=5.0)
    try:
        assert not one.ready and one.port == 0
        port = one.wait_ready()
        assert one.ready and port != 0 and one.url == f"udpout:127.0.0.1:{port}"
        assert one.wait_ready() == port  # idempotent
    finally:
        one.stop()
    fleet = spawn_vehicles([dict(sysid=s, speedup=5.0, uid=1000 + s) for s in (1, 2, 3)])
    try:
        assert len({v.port for v in fleet}) == 3 and all(v.ready and v.exit_code is None for v in fleet)
        for v in fleet:
            link = Link(v.url)
            try:
                assert link.wait_heartbeat(v.sysid, timeout_s=10.0) is not None
            finally:
                link.close()
    finally:
        for v in fleet:
            v.stop()
    assert all(v.exit_code is not None for v in fleet)


def test_spawn_vehicles_stops_every_one_when_one_fails():
    with pytest.raises(VehicleStartError) as info:
        spawn_vehicles([dict(sysid=1), dict(sysid=2, extra_args=["--airspeed-m-s", "0"])])
    assert info.value.sysid == 2 and "--airspeed-m-s" in str(info.value)
