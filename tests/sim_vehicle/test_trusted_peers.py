"""Who the vehicle listens to: the measured attacks on its ground station, each with zero effect on
the owner (its telemetry rates, its mission uploads). Real vehicle processes on OS-assigned ports,
real UDP sockets on 127.0.0.1; the attackers are plain sockets that pack their own frames. The
timer rules (owner and watcher timeouts) are checked in-process with a chosen wall clock."""

import random
import socket
import subprocess
import sys
import time

import pytest
from conftest import START_LAT, START_LON

from benchmarks.vehicle import _FLOODER
from decsmu_base.georef import Georef
from mission_io.client import MissionClient
from mission_io.link import Link, new_codec, parse_datagram
from mission_io.link import mavlink2 as M
from mission_io.missions import path_to_items
from sim_vehicle.vehicle import (
    MAX_PEERS,
    OWNER_TIMEOUT_S,
    PEER_TIMEOUT_S,
    SimVehicle,
    VehicleConfig,
)

HOME = Georef(START_LAT, START_LON, 1.0)


def mission(offset):
    lat, lon = HOME.xy_m_to_latlon(1000.0, 400.0)
    georef = Georef(lat, lon, 800.0, 120.0)
    return path_to_items([(offset, 0), (offset + 1, 1), (offset + 2, 1)], georef)


class Rogue:
    """Another ground station: its own socket (its own address), any sysid it likes (255 by default,
    the owner's own), frames packed by itself."""

    def __init__(self, port, sysid=255, compid=190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.vehicle = ("127.0.0.1", port)
        self.tx = M.MAVLink(None, sysid, compid)
        self.rx = new_codec(sysid, compid)

    def send(self, msg):
        self.sock.sendto(bytes(msg.pack(self.tx)), self.vehicle)

    def command(self, command, p1=0.0, p2=0.0):
        self.send(M.MAVLink_command_long_message(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0))

    def received(self, wait_s=0.3):
        """Everything the vehicle sent to this socket within wait_s."""
        out = []
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            out.extend(parse_datagram(self.rx, data)[0])
        return out

    def close(self):
        self.sock.close()


@pytest.fixture
def rogues():
    made = []

    def make(port, n=1, **kw):
        made.extend(Rogue(port, **kw) for _ in range(n))
        return made[-n:]

    yield make
    for r in made:
        r.close()


def watch(link, seconds, kinds=("GLOBAL_POSITION_INT",)):
    """What the owner receives in `seconds`, beating at 1 Hz as a ground station does -> {kind: count}
    and every message."""
    counts = {k: 0 for k in kinds}
    msgs = []
    link.poll()  # what queued before the window is not counted in it
    end = time.monotonic() + seconds
    next_beat = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_beat:
            link.send_heartbeat()
            next_beat = time.monotonic() + 1.0
        for msg in link.recv(min(0.1, end - time.monotonic())):
            msgs.append(msg)
            if msg.get_type() in counts:
                counts[msg.get_type()] += 1
    return counts, msgs


def rate(link, seconds, kind="GLOBAL_POSITION_INT"):
    return watch(link, seconds, (kind,))[0][kind] / seconds


# -- 1. heartbeats from 12 ports do not evict the owner ------------------------------------------------


def test_heartbeats_from_twelve_ports_leave_the_owner_its_telemetry(vehicles, rogues):
    vehicle, link = vehicles(speedup=20.0)  # 5 Hz simulated: 100 positions/s to the owner
    before = rate(link, 1.0)
    crowd = rogues(vehicle.port, n=12)
    during = 0.0
    end = time.monotonic() + 3.0
    counts = {"GLOBAL_POSITION_INT": 0}
    while time.monotonic() < end:  # every rogue beats at 10 Hz for 3 s, as the measured attack
        for r in crowd:
            r.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        got, _ = watch(link, 0.1)
        counts["GLOBAL_POSITION_INT"] += got["GLOBAL_POSITION_INT"]
    during = counts["GLOBAL_POSITION_INT"] / 3.0
    heard = [any(m.get_type() == "GLOBAL_POSITION_INT" for m in r.received(0.3)) for r in crowd]
    assert before > 70 and during > 0.85 * before, (before, during)  # measured before the fix: 1-6/s
    assert sum(heard) == MAX_PEERS - 1  # the first 7 newcomers watch; the other 5 are refused
    assert heard[: MAX_PEERS - 1] == [True] * (MAX_PEERS - 1)
    MissionClient(link, 1).upload(mission(0))  # and it still writes
    summary = vehicle.stop()
    assert summary.count("peer list full") == 1, summary  # one line, not one per datagram
    assert "refused frames" in summary


# -- 2. a second ground station (same sysid, other address) cannot write --------------------------------


WRITES = (
    ("MISSION_COUNT", lambda r: r.send(M.MAVLink_mission_count_message(1, 1, 2, 0))),
    ("MISSION_CLEAR_ALL", lambda r: r.send(M.MAVLink_mission_clear_all_message(1, 1, 0))),
    ("MISSION_SET_CURRENT", lambda r: r.send(M.MAVLink_mission_set_current_message(1, 1, 2))),
    ("DO_SET_MISSION_CURRENT", lambda r: r.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 2)),
    ("MISSION_START", lambda r: r.command(M.MAV_CMD_MISSION_START, 1)),
    ("SET_MESSAGE_INTERVAL", lambda r: r.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 5e4)),
)


def assert_denied(answers):
    acks = [m.type for m in answers if m.get_type() == "MISSION_ACK"]
    results = [m.result for m in answers if m.get_type() == "COMMAND_ACK"]
    texts = [m.text for m in answers if m.get_type() == "STATUSTEXT" and "not the owner" in m.text]
    assert acks == [M.MAV_MISSION_DENIED] * 2  # MISSION_COUNT and MISSION_CLEAR_ALL
    assert results == [M.MAV_RESULT_DENIED] * 3  # the two mission commands and SET_MESSAGE_INTERVAL
    assert len(texts) == 1  # MISSION_SET_CURRENT has no ACK: the unchanged MISSION_CURRENT and a text
    assert not any(m.get_type() == "MISSION_REQUEST_INT" for m in answers)


def test_a_second_ground_station_with_the_same_sysid_is_denied_during_and_after_an_upload(vehicles, rogues):
    vehicle, link = vehicles(speedup=20.0)
    client = MissionClient(link, 1)
    first = mission(0)
    client.upload(first)
    [rogue] = rogues(vehicle.port)  # sysid 255 compid 190: exactly the owner's, from another port
    rogue.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    # The owner opens an upload by hand; the rogue tries every write, then meddles with the upload.
    second = mission(5)
    link.send(M.MAVLink_mission_count_message(1, 1, len(second), 0))
    request = link.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", 2.0)
    assert request is not None and request.seq == 0
    for _, write in WRITES:
        write(rogue)
    rogue.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0))  # not its upload
    answers = rogue.received(0.5)
    assert_denied(answers)
    _, owner_got = watch(link, 0.3, ())
    assert not any(m.get_type() in ("MISSION_ACK", "COMMAND_ACK", "STATUSTEXT") for m in owner_got)  # none for it
    for it in second:  # the owner's upload goes on as if nothing happened
        link.send(
            M.MAVLink_mission_item_int_message(
                1, 1, it.seq, it.frame, it.command, 0, 1, 0, 0, 0, 0, it.x, it.y, it.z, 0
            )
        )
        reply = link.wait_for(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), 2.0)
    assert reply.get_type() == "MISSION_ACK" and reply.type == M.MAV_MISSION_ACCEPTED
    # Idle now: the rogue may read the mission, but still not write.
    rogue.received(0.2)
    for _, write in WRITES:
        write(rogue)
    assert_denied(rogue.received(0.5))
    with Link(vehicle.url) as reader:  # 255/190 too, from a third address
        assert [it.seq for it in MissionClient(reader, 1).download()] == [0, 1, 2]
    held = client.download()
    assert all(a.same_as(b) for a, b in zip(held, second)) and len(held) == 3
    assert rate(link, 1.0) > 70  # its SET_MESSAGE_INTERVAL (ATTITUDE at 20 Hz) changed nothing either
    assert "12 denied writes" in vehicle.stop()  # (the rogue's cancel was not a write: ignored)


# -- 3. rogue MISSION_COUNTs that are never continued do not block the owner ------------------------------


def test_stalled_rogue_uploads_never_hold_off_the_owners(vehicles, rogues):
    vehicle, link = vehicles(speedup=20.0)
    [rogue] = rogues(vehicle.port, sysid=254)
    client = MissionClient(link, 1, item_timeout_s=0.3, retries=3)
    times = []
    for k in range(6):
        rogue.send(M.MAVLink_mission_count_message(1, 1, 5, 0))  # never continued (measured: one per 5 s)
        t0 = time.monotonic()
        transfer = client.upload(mission(k), verify=False)
        times.append(time.monotonic() - t0)
        assert transfer.retries == 0
        rogue.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    answers = rogue.received(0.3)
    assert max(times) < 0.5, times
    assert not any(m.get_type() == "MISSION_REQUEST_INT" for m in answers)  # nothing opened for it
    assert {m.type for m in answers if m.get_type() == "MISSION_ACK"} == {M.MAV_MISSION_DENIED}


# -- 4. forged SET_MESSAGE_INTERVAL; and the owner's own is bounded --------------------------------------


def test_a_forged_set_message_interval_changes_no_rate(vehicles, rogues):
    vehicle, link = vehicles(speedup=20.0)
    kinds = ("GLOBAL_POSITION_INT", "ATTITUDE")
    before, _ = watch(link, 1.0, kinds)
    [rogue] = rogues(vehicle.port)
    rogue.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)  # off
    rogue.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5e4)  # 4x
    assert [m.result for m in rogue.received(0.3) if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_DENIED] * 2
    after, _ = watch(link, 1.0, kinds)
    for kind in kinds:
        assert after[kind] == pytest.approx(before[kind], rel=0.15), (before, after)


def test_the_owners_set_message_interval_is_bounded_in_wall_time(vehicles):
    vehicle, link = vehicles(speedup=5.0)  # 5 Hz simulated = 25 positions/s of wall time

    def ask(msg_id, interval_us):
        link.send(
            M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0)
        )
        ack = link.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 2.0)
        return ack.result

    assert ask(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == M.MAV_RESULT_DENIED  # never off
    assert ask(M.MAVLINK_MSG_ID_HEARTBEAT, -1) == M.MAV_RESULT_DENIED
    assert ask(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1) == M.MAV_RESULT_ACCEPTED  # 1 MHz asked ...
    assert 40 <= rate(link, 2.0) <= 60  # ... 50 Hz of wall time given (4x would be 100/s at 5x)
    assert ask(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) == M.MAV_RESULT_ACCEPTED  # back to the default
    assert 20 <= rate(link, 2.0) <= 30


# -- 5. fuzz cannot start a transfer that blocks the owner ------------------------------------------------


def fuzz_datagrams(rng, n):
    """Junk, bit-flipped frames and, one in four, valid frames of mission messages with random fields
    (a MAVLink-aware fuzzer re-computes the CRC), from random systems and from 255/190."""
    samples = [
        lambda: M.MAVLink_mission_count_message(rng.choice([0, 1]), rng.choice([0, 1]), rng.randrange(65536), 0),
        lambda: M.MAVLink_mission_clear_all_message(1, 1, rng.choice([0, 255])),
        lambda: M.MAVLink_mission_set_current_message(1, 1, rng.randrange(65536)),
        lambda: M.MAVLink_mission_ack_message(1, 1, rng.randrange(20), 0),
        lambda: M.MAVLink_mission_item_int_message(1, 1, rng.randrange(5), 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0),
        lambda: M.MAVLink_command_long_message(
            1, 1, rng.choice([176, 191, 224, 300, 511, 512]), 0, rng.random(), 0, 0, 0, 0, 0, 0
        ),
    ]
    codecs = [M.MAVLink(None, rng.choice([255, rng.randrange(1, 256)]), rng.randrange(256)) for _ in range(16)]
    out = []
    for i in range(n):
        frame = bytearray(rng.choice(samples)().pack(rng.choice(codecs)))
        if i % 4 == 0:
            out.append(bytes(frame))
        elif i % 4 == 1:
            for _ in range(rng.randint(1, 4)):
                frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
            out.append(bytes(frame))
        elif i % 4 == 2:
            out.append(bytes(frame[: rng.randrange(1, len(frame))]))
        else:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 120))))
    return out


def test_ten_thousand_fuzz_datagrams_then_a_normal_upload_goes_through_at_once(vehicles, rogues):
    vehicle, link = vehicles(speedup=20.0)
    [fuzzer] = rogues(vehicle.port)
    rng = random.Random(5)
    for i, data in enumerate(fuzz_datagrams(rng, 10_000)):
        fuzzer.sock.sendto(data, fuzzer.vehicle)
        if i % 500 == 499:
            time.sleep(0.02)  # the vehicle's socket buffer holds ~1 MB; pace the burst a little
    time.sleep(0.3)
    link.poll()
    t0 = time.monotonic()
    transfer = MissionClient(link, 1, item_timeout_s=0.3, retries=3).upload(mission(2))
    assert time.monotonic() - t0 < 1.0 and transfer.retries == 0  # measured before the fix: refused 5.5 s
    assert rate(link, 1.0) > 70
    assert vehicle.alive()


def test_a_fuzzed_count_from_the_owners_own_address_is_restarted_by_its_next_upload(vehicles):
    vehicle, link = vehicles(speedup=20.0)
    link.send(M.MAVLink_mission_count_message(1, 1, 777, 0))  # as if fuzzed: the owner's address and ids
    assert link.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", 2.0) is not None
    transfer = MissionClient(link, 1, item_timeout_s=0.3, retries=3).upload(mission(1))
    assert transfer.retries == 0 and len(MissionClient(link, 1).download()) == 3


# -- 6. a flood cannot stall the clock, nor the owner's stream and uploads ----------------------------


# the benchmark's flooder (benchmarks.vehicle --flood): half valid frames, half junk, at a given rate
FLOODER = _FLOODER


def test_a_flood_of_20000_datagrams_a_second_leaves_the_owner_its_stream_and_uploads(vehicles):
    vehicle, link = vehicles(speedup=20.0)
    before = rate(link, 1.0)
    flooder = subprocess.Popen(
        [sys.executable, "-c", FLOODER, str(vehicle.port), "20000", "4.0"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert flooder.stdout.readline().strip() == "flooding"
        time.sleep(0.5)
        counts, msgs = watch(link, 1.5)
        positions = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
        transfer = MissionClient(link, 1, item_timeout_s=0.3, retries=5).upload(mission(3))
        sent = int(flooder.communicate(timeout=10)[0].split()[-1])
    finally:
        flooder.kill()
        flooder.wait(timeout=10)
    assert sent > 50_000  # ~20,000/s for 4 s
    during = counts["GLOBAL_POSITION_INT"] / 1.5
    assert during > 0.8 * before, (before, during)
    sim_s = (positions[-1].time_boot_ms - positions[0].time_boot_ms) / 1000.0
    assert sim_s > 0.8 * 20.0 * 1.4  # the clock kept up (1.5 s wall at 20x, less the edges)
    assert transfer.retries <= 1
    summary = vehicle.stop()
    lag = float(summary.split("max lag ")[1].split(" s")[0])
    # Simulated seconds: < 250 ms of wall time behind at 20x. Alone it stays under 0.8 s (40 ms); two
    # suites at once on 2 cores beside the flooder gave 1.24 s. A flood that held the loop would lag
    # by whole seconds of wall time (tens of simulated seconds).
    assert lag < 5.0, summary


# -- the timer rules, in-process with a chosen wall clock ----------------------------------------------


@pytest.fixture
def sim():
    vehicle = SimVehicle(VehicleConfig(port=0, lat_deg=START_LAT, lon_deg=START_LON))
    yield vehicle
    vehicle.sock.close()


def heartbeat_from(sysid=255, compid=190):
    msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    msg.pack(M.MAVLink(None, sysid, compid))
    return msg


def test_the_first_sender_owns_and_keeps_it_while_alive_then_a_silent_owner_is_replaced(sim):
    owner, other = ("127.0.0.1", 1000), ("127.0.0.1", 2000)
    assert sim.core.admit(owner, heartbeat_from(), 0.0) is True
    assert sim.core.admit(other, heartbeat_from(), 0.5) is False  # same sysid/compid, other address: a watcher
    assert sim.core.admit(owner, heartbeat_from(250), 1.0) is False  # another system behind its address
    assert sim.core.admit(owner, heartbeat_from(), 4.0) is True
    assert sim.core.admit(other, heartbeat_from(), 4.0 + OWNER_TIMEOUT_S) is False  # silent exactly the timeout
    assert sim.core.admit(other, heartbeat_from(), 4.1 + OWNER_TIMEOUT_S) is True  # silent longer: replaced
    assert sim.owner == (other, (255, 190)) and owner in sim.watchers and sim.owner_changes == 1
    assert sim.core.admit(owner, heartbeat_from(), 5.0 + OWNER_TIMEOUT_S) is False  # back: it watches now


def test_watchers_give_way_only_when_silent(sim):
    sim.core.admit(("127.0.0.1", 1000), heartbeat_from(), 0.0)
    for port in range(2001, 2001 + MAX_PEERS - 1):
        assert sim.core.admit(("127.0.0.1", port), heartbeat_from(), 1.0) is False
    assert sim.core.admit(("127.0.0.1", 3000), heartbeat_from(), 2.0) is None  # full: refused
    for port in range(2002, 2001 + MAX_PEERS - 1):
        sim.core.admit(("127.0.0.1", port), heartbeat_from(), 1.0 + PEER_TIMEOUT_S)  # all but 2001 speak
    sim.core.admit(("127.0.0.1", 1000), heartbeat_from(), 1.0 + PEER_TIMEOUT_S)
    assert sim.core.admit(("127.0.0.1", 3000), heartbeat_from(), 1.1 + PEER_TIMEOUT_S) is False  # 2001's place
    assert ("127.0.0.1", 2001) not in sim.watchers and len(sim.watchers) == MAX_PEERS - 1
    assert sim.refused_frames == 1


def test_a_new_owner_cancels_the_silent_owners_open_upload(sim):
    old, new = ("127.0.0.1", 1000), ("127.0.0.1", 2000)
    sim.core.admit(old, heartbeat_from(), 0.0)
    count = M.MAVLink_mission_count_message(1, 1, 3, 0)
    count.pack(M.MAVLink(None, 255, 190))
    sim.core.handle(count, 0.0, old)
    assert sim.server.receiving and sim.server.transfer_source == old
    assert sim.core.admit(new, heartbeat_from(), 0.1 + OWNER_TIMEOUT_S) is True
    assert not sim.server.receiving  # the new owner's upload is not held off by the old one's


def test_a_ground_station_restarted_on_another_port_owns_the_vehicle_at_once(vehicles):
    """A planner that exits (or is killed) closes its port: the vehicle hears "port unreachable"
    (Linux) and releases it, so a restarted planner need not wait OWNER_TIMEOUT_S to write."""
    if not sys.platform.startswith("linux"):
        pytest.skip("port-unreachable reports are read on Linux only")
    vehicle, link = vehicles(speedup=20.0)
    MissionClient(link, 1).upload(mission(0))
    link.close()
    time.sleep(0.2)  # the vehicle sends 100 positions/s to the closed port
    with Link(vehicle.url) as restarted:
        assert restarted.wait_heartbeat(1, timeout_s=5.0) is not None
        t0 = time.monotonic()
        MissionClient(restarted, 1, item_timeout_s=0.3, retries=3).upload(mission(4))
        assert time.monotonic() - t0 < 1.0
    assert "closed its port" in vehicle.stop()


def test_a_frame_of_an_unknown_message_id_does_not_take_the_owner_slot():
    """Ids outside the dialect carry no checkable CRC: such a datagram, first at a fresh vehicle, must
    not make its sender the owner (the real ground station's upload then goes through at once)."""
    from sim_vehicle.launch import spawn_vehicle

    vehicle = spawn_vehicle(sysid=1, lat_deg=START_LAT, lon_deg=START_LON, speedup=20.0, extra_args=["--wait-for-gcs"])
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
            junk.sendto(bytes.fromhex("FD000000004142777777AABB"), ("127.0.0.1", vehicle.port))
        time.sleep(0.2)
        with Link(vehicle.url) as link:
            assert link.wait_heartbeat(1, timeout_s=5.0) is not None
            MissionClient(link, 1, item_timeout_s=0.3, retries=2).upload(mission(0))
    finally:
        summary = vehicle.stop()
    assert "0 owner changes" in summary and "0 denied writes" in summary, summary


def test_positions_cannot_be_slowed_to_nothing(vehicles):
    vehicle, link = vehicles(speedup=20.0)
    link.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 1e15, 0, 0, 0, 0, 0))
    time.sleep(0.3)
    assert rate(link, 2.0) >= 0.9  # at least one a second of wall time (MAX_POSITION_WALL_INTERVAL_S)
