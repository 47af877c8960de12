"""tcp: and tcpin: Links over real loopback sockets: stream framing, reconnection, select, routing."""

from __future__ import annotations

import select
import socket
import time

import pytest

import mission_io.link.tcp as link_tcp_module
from mission_io.link import Link
from mission_io.link import mavlink2 as M

FAST = dict(reconnect_min_s=0.02, reconnect_max_s=0.1)


def frame(msg: M.MAVLink_message, sysid: int, compid: int = 1, seq: int = 0) -> bytes:
    codec = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    codec.seq = seq
    return bytes(msg.pack(codec))


def heartbeat(sysid: int, seq: int = 0) -> bytes:
    msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    return frame(msg, sysid, seq=seq)


def position(sysid: int, seq: int) -> bytes:
    return frame(M.MAVLink_global_position_int_message(seq, 10, 20, 30, 40, 1, 2, 3, 4), sysid, seq=seq)


def statustext(sysid: int, text: str, seq: int = 0) -> bytes:
    return frame(M.MAVLink_statustext_message(6, text.encode()), sysid, seq=seq)


class Server:
    """A small TCP server on an OS-assigned loopback port (SITL's 5760, played by a test)."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.listen(4)
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.url = f"tcp:127.0.0.1:{self.port}"

    def accept(self) -> socket.socket:
        conn, _ = self.sock.accept()
        conn.settimeout(1.0)
        return conn

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


def pump(link: Link, count: int, timeout_s: float = 1.0) -> list[M.MAVLink_message]:
    got: list[M.MAVLink_message] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        got.extend(link.recv(deadline - time.monotonic()))
    return got


def read_frames(conn: socket.socket, count: int) -> list[M.MAVLink_message]:
    parser = M.MAVLink(None)
    out: list[M.MAVLink_message] = []
    while len(out) < count:
        out.extend(parser.parse_buffer(conn.recv(4096)) or [])
    return out


def test_frames_split_across_reads_and_several_in_one_read(server):
    received = []
    with Link(server.url, on_receive=lambda m, raw: received.append(raw), **FAST) as link:
        assert link.wait_connected(1.0) and link.connected
        conn = server.accept()
        first, second, third = position(1, 0), heartbeat(1, 1), statustext(1, "split me", 2)
        for i in range(0, len(first) - 1):  # a frame byte by byte: nothing until its last byte
            conn.sendall(first[i : i + 1])
            time.sleep(0.001)
            assert link.poll() == []
        conn.sendall(first[-1:] + second[:4])
        assert [m.get_type() for m in pump(link, 1)] == ["GLOBAL_POSITION_INT"]
        conn.sendall(second[4:] + third + heartbeat(1, 3) + heartbeat(1, 4))  # the rest and 3 more in one send
        got = pump(link, 4)
        assert [m.get_type() for m in got] == ["HEARTBEAT", "STATUSTEXT", "HEARTBEAT", "HEARTBEAT"]
        assert [m.get_seq() for m in got] == [1, 2, 3, 4]
        assert received[:3] == [first, second, third]  # raw bytes as they came
        assert link.bad_frames == 0
        assert link.sysids == [1] and link.address_of(1) == ("127.0.0.1", server.port)

        link.send_heartbeat()  # and the other way
        link.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert [m.get_type() for m in read_frames(conn, 2)] == ["HEARTBEAT", "COMMAND_LONG"]
        conn.close()


def test_junk_in_the_stream_costs_only_itself(server):
    with Link(server.url, **FAST) as link:
        assert link.wait_connected(1.0)
        conn = server.accept()
        corrupt = bytearray(statustext(1, "corrupt", 1))
        corrupt[-1] ^= 0xFF
        fake_start = b"\xfd\xff\x00\x00"  # a start marker whose length byte promises 255 bytes
        stream = heartbeat(1, 0) + b"junk\x00\x01" + bytes(corrupt) + fake_start + heartbeat(1, 2) + position(1, 3)
        conn.sendall(stream)
        got = pump(link, 1)
        for seq in range(4, 20):  # the vehicle keeps talking: the fake frame's 255 bytes come, fail, resync
            conn.sendall(heartbeat(1, seq))
            got.extend(link.poll())
        got.extend(pump(link, 19 - len(got)))
        assert [m.get_seq() for m in got] == [0, *range(2, 20)]
        assert got[2].get_type() == "GLOBAL_POSITION_INT"
        assert 2 <= link.bad_frames <= 4
        conn.close()


def test_an_unknown_message_id_is_passed_on_only_when_it_looks_like_a_frame(server):
    unknown = b"\xfd\x01\x00\x00\x05\x01\x01\x39\x30\x00\x07\x12\x34"  # msgid 12345: no CRC to check
    with Link(server.url, **FAST) as link:
        assert link.wait_connected(1.0)
        conn = server.accept()
        conn.sendall(heartbeat(1, 4) + unknown)
        assert [m.get_type() for m in pump(link, 2, timeout_s=0.1)] == ["HEARTBEAT"]  # waits for what follows
        conn.sendall(heartbeat(1, 6))
        got = pump(link, 2)
        assert [m.get_type() for m in got] == ["UNKNOWN_12345", "HEARTBEAT"]
        assert bytes(got[0].get_msgbuf()) == unknown
        conn.sendall(unknown + b"trailing junk" + heartbeat(1, 7))  # not followed by a frame: junk
        assert [m.get_type() for m in pump(link, 1)] == ["HEARTBEAT"]
        assert link.bad_frames >= 1
        conn.close()


def test_refused_at_start_then_reconnects_when_the_server_comes(server):
    port = server.port
    server.close()  # an OS-assigned port with nobody listening: refused
    with Link(f"tcp:127.0.0.1:{port}", **FAST) as link:
        assert not link.connected
        for _ in range(5):
            assert link.poll() == []
            link.send_heartbeat()  # never raises: dropped and counted
            time.sleep(0.01)
        assert link.frames_dropped >= 1 and link.connections_made == 0
        assert select.select([link], [], [], 0.05)[0] == []  # disconnected: never readable
        late = Server(port)
        try:
            assert link.wait_connected(1.0) and link.connections_made == 1
            conn = late.accept()
            conn.sendall(heartbeat(7))
            assert select.select([link], [], [], 1.0)[0] == [link]  # readable when data came
            assert [m.get_srcSystem() for m in link.poll()] == [7]
            conn.close()
        finally:
            late.close()


def test_a_dropped_connection_is_silence_then_reconnects(server):
    with Link(server.url, **FAST) as link:
        assert link.wait_connected(1.0)
        conn = server.accept()
        conn.sendall(heartbeat(3))
        assert len(pump(link, 1)) == 1 and link.sysids == [3]
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        conn.close()  # a reset, as when SITL is killed
        deadline = time.monotonic() + 1.0
        while link.connected and time.monotonic() < deadline:
            link.poll()
            link.send_heartbeat()
        # the peer is gone: what it was is forgotten, sends are dropped, nothing raised
        assert link.sysids == [] and link.address_of(3) is None
        assert link.wait_connected(1.0) and link.connections_made == 2  # it came back on its own
        conn = server.accept()
        conn.sendall(heartbeat(3))
        assert [m.get_srcSystem() for m in pump(link, 1)] == [3]
        link.send_heartbeat()
        assert read_frames(conn, 1)[0].get_type() == "HEARTBEAT"
        server.close()  # EOF this time, and nobody listening any more: refused, retried, silent
        conn.shutdown(socket.SHUT_RDWR)
        conn.close()
        assert pump(link, 1, timeout_s=0.2) == []
        assert not link.connected and link.connections_made == 2


def test_frames_sent_while_connecting_go_out_once_connected(server):
    with Link(server.url, **FAST) as link:
        link.send_heartbeat()  # the connect is still in flight: queued
        conn = server.accept()
        assert link.wait_connected(1.0)
        link.poll()
        assert read_frames(conn, 1)[0].get_type() == "HEARTBEAT"
        assert link.frames_dropped == 0
        conn.close()


def test_a_peer_that_does_not_read_never_blocks_the_sender(server, monkeypatch):
    monkeypatch.setattr(link_tcp_module, "MAX_TCP_QUEUE", 4096)
    server.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    with Link(server.url, **FAST) as link:
        assert link.wait_connected(1.0)
        conn = server.accept()
        link._clients[0].sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        big = statustext(1, "x" * 50)
        start = time.monotonic()
        for _ in range(20000):
            link.send_raw(big)
            if link.frames_dropped:
                break
        assert link.frames_dropped >= 1 and time.monotonic() - start < 2.0
        assert link.connected
        # the stream is still whole: the reader sees complete frames only
        conn.settimeout(0.2)
        parser = M.MAVLink(None)
        frames = []
        try:
            while True:
                frames.extend(parser.parse_buffer(conn.recv(65536)) or [])
        except socket.timeout:
            pass
        assert frames and all(m.get_type() == "STATUSTEXT" for m in frames)
        conn.close()


def test_tcpin_many_clients_routed_by_sysid():
    with Link("tcpin:127.0.0.1:0") as link:
        port = link.local_address[1]
        clients = [socket.create_connection(("127.0.0.1", port), timeout=1.0) for _ in range(2)]
        try:
            assert link.wait_connected(1.0)
            for sysid, client in zip((1, 2), clients):
                client.sendall(heartbeat(sysid))
            assert {m.get_srcSystem() for m in pump(link, 2)} == {1, 2}
            assert link.sysids == [1, 2] and link.connections_made == 2
            assert link.address_of(2) == clients[1].getsockname()
            link.send(M.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            link.send_heartbeat()
            assert [m.get_type() for m in read_frames(clients[1], 2)] == ["COMMAND_LONG", "HEARTBEAT"]
            assert [m.get_type() for m in read_frames(clients[0], 1)] == ["HEARTBEAT"]
            clients[0].close()
            deadline = time.monotonic() + 1.0
            while 1 in link.sysids and time.monotonic() < deadline:
                link.recv(0.05)
            assert link.sysids == [2] and link.address_of(1) is None
            link.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            assert link.frames_dropped == 1
        finally:
            for client in clients:
                client.close()


def test_a_tcp_link_and_a_tcpin_link_talk():
    with Link("tcpin:127.0.0.1:0", source_system=1, source_component=1) as vehicle:
        with Link(f"tcp://127.0.0.1:{vehicle.local_address[1]}", **FAST) as gcs:
            assert gcs.wait_connected(1.0) and vehicle.wait_connected(1.0)
            vehicle.send_heartbeat()  # untargeted: every connected client, heard or not
            hb = gcs.wait_heartbeat(sysid=1, timeout_s=1.0)
            assert hb is not None and hb.get_srcSystem() == 1
            assert vehicle.wait_for(lambda m: m.get_type() == "HEARTBEAT", 1.0).get_srcSystem() == 255
        assert select.select([vehicle], [], [], 0.05)[0] in ([], [vehicle])
    assert vehicle.fileno() == -1 and vehicle.poll() == []
