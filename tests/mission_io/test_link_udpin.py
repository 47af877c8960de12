"""udpin with many peers: one listening port, vehicles told apart by sysid, over real loopback sockets."""

from __future__ import annotations

import socket
import time

import pytest

import mission_io.link.base as link_base_module
from mission_io.link import Link
from mission_io.link import mavlink2 as M


def frame(msg: M.MAVLink_message, sysid: int, compid: int = 1, seq: int = 0) -> bytes:
    codec = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    codec.seq = seq
    return bytes(msg.pack(codec))


def heartbeat(sysid: int, seq: int = 0) -> bytes:
    msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    return frame(msg, sysid, seq=seq)


class FakeVehicle:
    """A bare UDP socket on an OS-assigned port that speaks as `sysid`."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.3)

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send_to(self, link: Link, data: bytes | None = None) -> None:
        self.sock.sendto(heartbeat(self.sysid) if data is None else data, link.local_address)

    def received(self, quiet_s: float = 0.05) -> list[bytes]:
        """Every datagram that arrived, waiting until none has come for quiet_s."""
        out = []
        self.sock.settimeout(quiet_s)
        try:
            while True:
                out.append(self.sock.recv(65535))
        except socket.timeout:
            return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fleet():
    opened: list = []

    def make(*sysids: int) -> list[FakeVehicle]:
        vehicles = [FakeVehicle(s) for s in sysids]
        opened.extend(vehicles)
        return vehicles

    yield make
    for v in opened:
        v.close()


def poll_until(link: Link, count: int, timeout_s: float = 1.0) -> list[M.MAVLink_message]:
    got: list[M.MAVLink_message] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        got.extend(link.recv(deadline - time.monotonic()))
    return got


def command(target: int) -> M.MAVLink_message:
    return M.MAVLink_command_long_message(target, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)


def decode(raw: bytes) -> M.MAVLink_message:
    return M.MAVLink(None).decode(bytearray(raw))


def test_one_port_many_vehicles_routed_by_sysid(fleet):
    sent = []
    with Link("udpin:127.0.0.1:0", on_send=lambda m, raw: sent.append(m.get_type())) as link:
        one, two, three = fleet(1, 2, 3)
        junk = fleet(99)[0]
        assert link.sysids == [] and not link.connected
        for v in (one, two, three):
            v.send_to(link)
        junk.send_to(link, b"\x00\x01 no frame here \xfd\x09")
        assert {m.get_srcSystem() for m in poll_until(link, 3)} == {1, 2, 3}
        assert link.sysids == [1, 2, 3] and link.connected
        assert [link.address_of(s) for s in (1, 2, 3)] == [one.address, two.address, three.address]
        assert link.address_of(99) is None and link.address_of(7) is None
        assert sorted(link.peers) == sorted([one.address, two.address, three.address])
        assert link.bad_frames >= 1

        link.send(command(2))  # addressed: only vehicle 2 hears it
        link.send_heartbeat()  # no target: every peer, once each
        link.send(M.MAVLink_mission_request_list_message(0, 0, 0))  # target 0: broadcast too
        got = {v.sysid: [decode(raw) for raw in v.received()] for v in (one, two, three, junk)}
        assert [m.get_type() for m in got[2]] == ["COMMAND_LONG", "HEARTBEAT", "MISSION_REQUEST_LIST"]
        assert got[2][0].target_system == 2
        assert [m.get_type() for m in got[1]] == ["HEARTBEAT", "MISSION_REQUEST_LIST"]
        assert [m.get_type() for m in got[3]] == ["HEARTBEAT", "MISSION_REQUEST_LIST"]
        assert got[99] == []  # a sender of junk is not a peer
        assert link.frames_dropped == 0

        link.send(command(7))  # a system never heard: dropped and counted, still seen by on_send
        assert all(v.received(0.02) == [] for v in (one, two, three, junk))
        assert link.frames_dropped == 1 and sent[-1] == "COMMAND_LONG"


def test_a_vehicle_heard_from_a_new_port_moves_there_once_the_old_one_is_silent(fleet, monkeypatch):
    monkeypatch.setattr(link_base_module, "ROUTE_HOLD_S", 0.3)
    warnings = []
    with Link("udpin:127.0.0.1:0", on_warning=warnings.append) as link:
        old, new = fleet(5, 5)
        old.send_to(link)
        poll_until(link, 1)
        assert link.address_of(5) == old.address
        new.send_to(link)  # a second sender claiming sysid 5 while it speaks: refused, said once
        new.send_to(link)
        assert link.recv(0.1) == [] and link.address_of(5) == old.address
        assert link.rejected["foreign address"] == 2 and len(warnings) == 1 and "sysid 5 claimed" in warnings[0]
        time.sleep(0.35)  # the old address silent for ROUTE_HOLD_S: e.g. the vehicle restarted
        new.send_to(link)
        poll_until(link, 1)
        assert link.address_of(5) == new.address and link.peers == [new.address]
        link.send_heartbeat()
        link.send(command(5))
        assert len(new.received()) == 2 and old.received(0.02) == []
        link.forget(5)
        assert link.sysids == [] and link.address_of(5) is None


def test_several_sysids_behind_one_address_get_one_copy(fleet):
    with Link("udpin:127.0.0.1:0") as link:
        router = fleet(1)[0]  # e.g. MAVProxy forwarding two vehicles from one port
        router.send_to(link, heartbeat(1) + heartbeat(2))
        poll_until(link, 2)
        assert link.sysids == [1, 2] and link.address_of(1) == link.address_of(2) == router.address
        link.send_heartbeat()
        link.send(command(2))
        assert [decode(raw).get_type() for raw in router.received()] == ["HEARTBEAT", "COMMAND_LONG"]


def test_frames_that_fail_their_check_never_make_a_peer(fleet):
    with Link("udpin:127.0.0.1:0") as link:
        corrupt, unknown, truncated = fleet(1, 2, 3)
        good = bytearray(heartbeat(1))
        good[-1] ^= 0xFF  # bad CRC
        corrupt.send_to(link, bytes(good))
        # A well-formed frame of a message id outside the dialect carries no checkable CRC.
        unknown.send_to(link, b"\xfd\x01\x00\x00\x00\x02\x01\x39\x30\x00\x07\x12\x34")
        truncated.send_to(link, heartbeat(3)[:-3])
        time.sleep(0.05)
        msgs = link.poll()
        assert [m.get_type() for m in msgs] == ["UNKNOWN_12345"]  # delivered (a forwarder passes it on)
        assert link.sysids == [] and link._peer is None
        assert link.bad_frames == 2
        link.send_heartbeat()
        assert link.frames_dropped == 1
        assert all(v.received(0.02) == [] for v in (corrupt, unknown, truncated))


def test_the_single_peer_of_today_still_works_and_junk_does_not_steal_it(fleet):
    with Link("udpin:127.0.0.1:0") as link:
        link.send_heartbeat()  # nobody heard yet: nowhere to send
        assert link.frames_dropped == 1
        gcs, junk = fleet(200, 201)
        gcs.send_to(link)
        assert link.wait_connected(1.0)
        assert [m.get_srcSystem() for m in link.poll()] == [200]  # kept for poll by wait_connected
        junk.send_to(link, b"garbage")
        link.poll()
        assert link._peer == gcs.address  # the last address heard with a valid frame
        link.send_heartbeat()
        assert len(gcs.received()) == 1 and junk.received(0.02) == []


def test_simulated_loss_applies_to_each_copy_and_never_makes_a_peer(fleet):
    vehicles = fleet(*range(1, 11))
    with Link("udpin:127.0.0.1:0", loss_rate=0.5, loss_seed=3) as link:
        for v in vehicles:
            v.send_to(link)
        time.sleep(0.05)
        heard = link.poll()
        assert len(link.sysids) == len(heard) == 10 - link.frames_lost  # a lost datagram is never seen
        assert 0 < link.frames_lost < 10
        before = link.frames_lost
        for _ in range(20):
            link.send_heartbeat()
        arrived = sum(len(v.received(0.01)) for v in vehicles)
        assert arrived + (link.frames_lost - before) == 20 * len(link.sysids)
