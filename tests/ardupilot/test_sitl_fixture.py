"""The launcher starts two real ArduPlane SITL instances, both heartbeat to one UDP port, and they
stop cleanly."""

import os
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .sitl import free_udp_port

pytestmark = pytest.mark.arduplane

HOMES = [(47.0, 8.0, 400.0, 90.0), (47.0, 8.01, 400.0, 90.0)]


def _heartbeats(sock, want_sysids, timeout_s):
    """{sysid: HEARTBEAT} from the autopilots (component 1) until every wanted sysid has one."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    seen = {}
    sock.settimeout(0.2)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not want_sysids <= seen.keys():
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                seen.setdefault(msg.get_srcSystem(), msg)
    return seen


def test_two_instances_heartbeat_and_stop(arduplanes):
    with free_udp_port() as sock:
        port = sock.getsockname()[1]
        fleet = arduplanes(HOMES, gcs_port=port, speedup=10)
        assert [p.sysid for p in fleet] == [1, 2]
        assert len({p.instance for p in fleet}) == 2
        assert all(p.alive() for p in fleet)
        seen = _heartbeats(sock, {1, 2}, timeout_s=20.0)
        assert set(seen) == {1, 2}, [p.log_tail() for p in fleet]
        for hb in seen.values():
            assert hb.type == mavlink.MAV_TYPE_FIXED_WING
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        pids = [p.pid for p in fleet]
        dirs = [p.workdir for p in fleet]
        assert all(d.is_dir() and (d / "arduplane.log").exists() for d in dirs)
        fleet.stop()
    for pid, plane in zip(pids, fleet):
        assert not plane.alive()
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # reaped: no such process any more
    assert not any(d.exists() for d in dirs)
