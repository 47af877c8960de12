"""MAVProxy (headless) loads a QGC WPL file written by mission_io into sim_vehicle and lists it back.

Marked `mavproxy` (excluded by default: MAVProxy pulls in opencv and friends). Run with
    pip install -e '.[interop]' && pytest -m mavproxy tests/mission_io/test_interop_mavproxy.py
"""

import re
import shutil
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.mavproxy
pexpect = pytest.importorskip("pexpect")

from decsmu_base.georef import Georef  # noqa: E402
from mission_io.client import MissionClient  # noqa: E402
from mission_io.link import Link  # noqa: E402
from mission_io.missions import items_to_cells, path_to_items, read_wpl, write_wpl  # noqa: E402
from sim_vehicle.launch import spawn_vehicle  # noqa: E402

OAHU = Georef(21.829324, -158.366117, 800.0, 120.0)
PATH = [(10, 10), (11, 11), (12, 12), (13, 12), (14, 12), (15, 11), (16, 10)]
LIST_LINE = re.compile(r"^(\d+) (\d+) (-?\d+\.\d+) (-?\d+\.\d+) (-?\d+\.\d+) p1=.* cur=(\d) auto=(\d)", re.M)


def _mavproxy() -> str:
    found = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    if not Path(found).exists():
        pytest.skip("MAVProxy is not installed (pip install -e '.[interop]')")
    return found


def test_mavproxy_wp_load_of_our_wpl_then_wp_list_shows_the_same_items(tmp_path):
    mavproxy = _mavproxy()
    items = path_to_items(PATH, OAHU)
    wpl = tmp_path / "stage.waypoints"
    write_wpl(wpl, items)
    vehicle = spawn_vehicle(sysid=1, lat_deg=21.5, lon_deg=-158.0, speedup=5.0)  # an OS-assigned port
    child = _mavproxy_on(mavproxy, vehicle.port, tmp_path)
    try:
        child.expect("online system 1")
        # its own parameter fetch on connecting ends first: its lines, printed from another thread,
        # otherwise land inside the listed waypoints' lines (seen once in five runs)
        child.expect(r"Received \d+ parameters")
        _wp_load_then_list(child, wpl, len(items))
        text = ""
        while len(LIST_LINE.findall(text)) < len(items):
            child.expect(r"auto=\d")
            text += child.before + child.after
        listed = LIST_LINE.findall(text)
        assert [(int(c), int(f)) for c, f, *_ in listed] == [(16, 6)] * len(items)
        for (_, _, lat, lon, alt, _, auto), item in zip(listed, items):
            assert round(float(lat) * 1e7) == item.x and round(float(lon) * 1e7) == item.y
            assert float(alt) == item.z and int(auto) == 1
        saved = tmp_path / "listed.waypoints"
        child.sendline(f"wp save {saved}")
        child.expect(r"Saved (\d+) waypoints")
        back = read_wpl(saved)
        # pymavlink's mavwp.save writes degrees with %f: 6 decimals, so 1e-6 deg is all it keeps.
        assert [(b.seq, b.frame, b.command, b.z) for b in back] == [(i.seq, i.frame, i.command, i.z) for i in items]
        assert all(abs(b.x - i.x) <= 5 and abs(b.y - i.y) <= 5 for b, i in zip(back, items))
        assert items_to_cells(back, OAHU) == PATH
        with Link(vehicle.url) as link:  # and the vehicle itself holds exactly our items
            assert link.wait_heartbeat(1, 10.0) is not None
            held = MissionClient(link, 1).download()
        assert [(h.x, h.y, h.z, h.frame) for h in held] == [(i.x, i.y, i.z, i.frame) for i in items]
        child.sendline("exit")
    finally:
        child.close(force=True)
        vehicle.stop()


def _wp_load_then_list(child, wpl: Path, count: int, list_tries: int = 1) -> None:
    """MAVProxy `wp load` of a WPL file (all items sent, ACCEPTED), then `wp list` asks for them all.

    MAVProxy re-requests missing items but not a MISSION_COUNT lost on the way back: on a lossy
    link `wp list` is typed again after 3 s, as its user would (`list_tries` times at most)."""
    child.sendline(f"wp load {wpl}")
    child.expect(r"Sent all (\d+) waypoints")
    assert int(child.match.group(1)) == count
    child.expect("ACCEPTED")
    for _ in range(list_tries - 1):
        child.sendline("wp list")
        if child.expect([r"Requesting (\d+) waypoints", pexpect.TIMEOUT], timeout=3.0) == 0:
            break
    else:
        child.sendline("wp list")
        child.expect(r"Requesting (\d+) waypoints")
    assert int(child.match.group(1)) == count


def _mavproxy_on(mavproxy: str, port: int, cwd: Path):
    return pexpect.spawn(
        mavproxy,
        [
            f"--master=udpout:127.0.0.1:{port}",
            "--no-state",
            "--mav20",
            "--default-modules=wp,param,mode,link,cmdlong,signing",
        ],
        cwd=str(cwd),
        encoding="utf-8",
        timeout=30,
    )


def test_mavproxy_with_the_fleet_passphrase_flies_a_signed_vehicle_and_without_it_hears_nothing(tmp_path):
    """`planner keygen --passphrase` makes the key MAVProxy's `signing key PASSPHRASE` uses (one word: MAVProxy
    takes the first)."""
    from mission_io.signing import key_from_passphrase, write_key

    mavproxy = _mavproxy()
    key_file = tmp_path / "fleet.key"
    write_key(key_file, key_from_passphrase("correct-horse-battery-staple"))
    vehicle = spawn_vehicle(
        sysid=1, lat_deg=21.5, lon_deg=-158.0, speedup=5.0, extra_args=["--signing-key", str(key_file)]
    )
    items = path_to_items(PATH, OAHU)
    wpl = tmp_path / "stage.waypoints"
    write_wpl(wpl, items)
    child = _mavproxy_on(mavproxy, vehicle.port, tmp_path)
    try:
        with pytest.raises(pexpect.TIMEOUT):  # unsigned, its heartbeats make it no peer: nothing comes back
            child.expect("online system 1", timeout=4)
        child.sendline("signing key correct-horse-battery-staple")
        child.expect("Setup signing key")
        child.expect("online system 1")
        _wp_load_then_list(child, wpl, len(items))
        child.sendline("exit")
    finally:
        child.close(force=True)
        summary = vehicle.stop()
    assert "signing refused" in summary and "0 unsigned" not in summary, summary


def test_mavproxy_loads_a_mission_into_one_vehicle_of_a_swarm_process_through_a_lossy_radio(tmp_path):
    """`sim_vehicle --count 3`: MAVProxy, through a radio losing 5 % each way, sees vehicle 3 on its
    own port as a lone vehicle and loads our WPL into it; vehicle 1, in the same process, keeps none."""
    from mission_io.proxy import Impairment, LossyProxy
    from sim_vehicle.launch import spawn_swarm

    mavproxy = _mavproxy()
    items = path_to_items(PATH, OAHU)
    wpl = tmp_path / "stage.waypoints"
    write_wpl(wpl, items)
    swarm = spawn_swarm(
        [dict(sysid=s, lat_deg=21.5, lon_deg=-158.0 + 0.02 * s, heading_deg=90.0) for s in (1, 2, 3)], speedup=5.0
    )
    try:
        with LossyProxy(swarm.addresses[3], impairment=Impairment(drop=0.05), seed=7) as proxy:
            child = _mavproxy_on(mavproxy, proxy.port, tmp_path)
            try:
                child.expect("online system 3")
                child.expect(r"Received \d+ parameters")
                _wp_load_then_list(child, wpl, len(items), list_tries=5)
                child.sendline("exit")
            finally:
                child.close(force=True)
            assert proxy.stats.up.dropped + proxy.stats.down.dropped > 0
        for sysid, expected in ((3, len(items)), (1, 0)):
            with Link("udpout:%s:%d" % swarm.addresses[sysid]) as link:
                assert link.wait_heartbeat(sysid, 10.0) is not None
                held = MissionClient(link, sysid).download()
            assert len(held) == expected, (sysid, len(held))
        assert swarm.exit_code is None
    finally:
        swarm.stop()
