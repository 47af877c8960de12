"""sim_vehicle --signing-key: peers with the key fly it (ours and pymavlink's mavutil), others are refused."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from decsmu_base.georef import Georef
from mission_io.client import MissionClient
from mission_io.errors import MissionIoError
from mission_io.link import Link
from mission_io.link import mavlink2 as M
from mission_io.missions import path_to_items
from mission_io.signing import Signing, load_key, write_key

START_LAT, START_LON = 21.5, -158.0  # as conftest.py

HOME = Georef(START_LAT, START_LON, 200.0)


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "fleet.key"
    write_key(path)
    return path


def mission(n: int = 4):
    return path_to_items([(i, 0) for i in range(1, n + 1)], HOME)


def test_with_the_key_a_ground_station_uploads_and_without_it_is_refused(vehicles, key_file, tmp_path):
    signing = Signing(load_key(key_file), state_path=tmp_path / "gcs.state")
    vehicle, link = vehicles(extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": signing})
    assert link.rejected == {}  # every frame of the vehicle was signed with our key
    items = mission()
    MissionClient(link, 1, item_timeout_s=0.3).upload(items)  # verified by reading it back; raises otherwise
    downloaded = MissionClient(link, 1, item_timeout_s=0.3).download()
    assert len(downloaded) == len(items) and all(a.same_as(b) for a, b in zip(downloaded, items))

    # Without the key: nothing we send is taken, and what the vehicle sends is refused here.
    with Link(vehicle.url) as plain:
        assert plain.wait_heartbeat(1, timeout_s=1.0) is None  # its unsigned frames make it no peer: no answer
        with pytest.raises(MissionIoError, match="timed out"):
            MissionClient(plain, 1, item_timeout_s=0.1, retries=2).upload(mission(2))
    with Link(vehicle.url, signing=Signing(bytes(range(50, 82)))) as wrong:
        assert wrong.wait_heartbeat(1, timeout_s=1.0) is None  # another key: no peer either
        wrong.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    time.sleep(0.3)
    held = MissionClient(link, 1, item_timeout_s=0.3).download()
    assert len(held) == len(items)  # the refused writes changed nothing
    summary = vehicle.stop()
    assert "refused" in summary and "0 unsigned" not in summary and "0 bad signature" not in summary


def test_a_pymavlink_ground_station_with_the_key_flies_it(vehicles, key_file, monkeypatch):
    """mavutil (pymavlink's own connection, not our Link) with setup_signing: heartbeat, mission count."""
    vehicle, link = vehicles(
        extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": Signing(load_key(key_file))}
    )
    monkeypatch.setenv("MAVLINK20", "1")
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vehicle.port}", source_system=254, dialect="common")
    try:
        gcs.setup_signing(load_key(key_file), sign_outgoing=True)
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
        beat = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert beat is not None and beat.get_srcSystem() == 1 and beat.get_signed()
        gcs.mav.mission_request_list_send(1, 1, 0)
        count = gcs.recv_match(type="MISSION_COUNT", blocking=True, timeout=3)
        assert count is not None and count.count == 0
        assert gcs.mav.signing.badsig_count == 0 and gcs.mav.signing.goodsig_count > 0
    finally:
        gcs.close()


def test_the_vehicle_keeps_its_timestamps_across_a_restart(vehicles, key_file):
    first, link = vehicles(
        extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": Signing(load_key(key_file))}
    )
    last = max(int.from_bytes(m.get_msgbuf()[-12:-6], "little") for m in link.recv(0.5))
    first.stop()
    state = key_file.with_name(key_file.name + ".1.state")
    assert state.exists() and load_key(key_file).hex() not in state.read_text()
    second, link2 = vehicles(
        extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": Signing(load_key(key_file))}
    )
    first_new = min(int.from_bytes(m.get_msgbuf()[-12:-6], "little") for m in link2.recv(0.5))
    assert first_new > last


def test_a_mavsdk_station_without_signing_gets_no_answer_from_a_signed_vehicle(vehicles, key_file):
    """MAVSDK 4.1 has no signing API: a signed vehicle never takes it as a peer, so it finds no system."""
    mavsdk = pytest.importorskip("mavsdk")
    vehicle, _ = vehicles(
        extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": Signing(load_key(key_file))}
    )
    gcs = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert int(gcs.add_any_connection(f"udpout://127.0.0.1:{vehicle.port}")) == 0
        assert gcs.first_autopilot(3.0) is None
    finally:
        gcs.destroy()
    assert "refused 0 unsigned" not in vehicle.stop()  # its heartbeats were counted and dropped


def test_with_signing_the_endpoint_probes_have_no_effect(vehicles, key_file):
    """The issue's vehicle probes, unsigned and wrongly signed, at a signed vehicle: heartbeats from
    12 ports, every mission write and SET_MESSAGE_INTERVAL. None is answered or changes anything."""
    import socket

    key = load_key(key_file)
    vehicle, link = vehicles(
        speedup=20.0, extra_args=["--signing-key", str(key_file)], link_kwargs={"signing": Signing(key)}
    )
    MissionClient(link, 1, item_timeout_s=0.3).upload(mission())

    def count_positions(seconds):
        n, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            n += sum(m.get_type() == "GLOBAL_POSITION_INT" for m in link.recv(0.05))
        return n / seconds

    before = count_positions(1.0)
    rogues = []
    for i in range(12):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        codec = M.MAVLink(None, srcSystem=255, srcComponent=190)
        if i % 2:  # half of them sign, with another key
            codec.signing.secret_key, codec.signing.sign_outgoing = bytes(range(60, 92)), True
            codec.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        rogues.append((sock, codec))
    probes = [
        lambda: M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
        lambda: M.MAVLink_mission_count_message(1, 1, 2, 0),
        lambda: M.MAVLink_mission_clear_all_message(1, 1, 0),
        lambda: M.MAVLink_mission_set_current_message(1, 1, 2),
        lambda: M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 1e30, 0, 0, 0, 0, 0),
        lambda: M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 2500, 0, 0, 0, 0, 0),
        lambda: M.MAVLink_command_long_message(1, 1, M.MAV_CMD_MISSION_START, 0, 2, 0, 0, 0, 0, 0, 0),
    ]
    sent, n, end = 0, 0, time.monotonic() + 3.0
    while time.monotonic() < end:
        for sock, codec in rogues:
            sock.sendto(bytes(probes[n % len(probes)]().pack(codec)), ("127.0.0.1", vehicle.port))
            sent += 1
        n += 1
        count_positions(0.1)  # paces the rogues (~10 rounds a second) while the owner reads on
    during = count_positions(1.0)
    for sock, _ in rogues:
        sock.settimeout(0.05)
        with pytest.raises(TimeoutError):
            sock.recvfrom(65535)  # nothing was ever sent to a rogue: no peer, no ACK, no telemetry
        sock.close()
    held = MissionClient(link, 1, item_timeout_s=0.3).download()
    assert len(held) == len(mission())  # the mission is the owner's
    assert before > 70 and during > 0.85 * before and during < 1.15 * before, (before, during)
    summary = vehicle.stop()
    refused = {
        why: int(k) for k, why in (part.split(" ", 1) for part in summary.split("signing refused ")[1].split(", "))
    }
    assert refused["unsigned"] + refused["bad signature"] >= sent - 12 and refused["bad signature"] > 0, summary
