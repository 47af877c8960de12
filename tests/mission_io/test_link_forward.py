"""A forwarder built from two Links (the module docstring's recipe), over real loopback sockets:
a ground station sees the vehicles' frames byte-identical and its commands reach the vehicle
they address."""

from __future__ import annotations

import select
import socket
import time

from mission_io.link import Link, target_of
from mission_io.link import mavlink2 as M


def frame(msg: M.MAVLink_message, sysid: int, compid: int = 1, seq: int = 0) -> bytes:
    codec = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    codec.seq = seq
    return bytes(msg.pack(codec))


def vehicle_frames(sysid: int) -> list[bytes]:
    """What a vehicle says: heartbeat, position, text, a message outside the common dialect, and a
    signed frame (the signature must survive forwarding)."""
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    signer = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1_000_000
    signer.seq = 5
    return [
        frame(hb, sysid, seq=0),
        frame(M.MAVLink_global_position_int_message(1000, 10, 20, 30, 40, 1, 2, 3, 4), sysid, seq=1),
        frame(M.MAVLink_statustext_message(6, b"hello from %d" % sysid), sysid, seq=2),
        b"\xfd\x01\x00\x00\x03" + bytes([sysid]) + b"\x01\x39\x30\x00\x07\x12\x34",  # msgid 12345, seq 3
        bytes(M.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(signer)),
    ]


class Forwarder:
    """The recipe: vehicle frames -> gcs.send_raw(raw); GCS frames -> the vehicle they address."""

    def __init__(self, vehicles: Link, gcs: Link) -> None:
        self.vehicles, self.gcs = vehicles, gcs

    def step(self, timeout_s: float = 0.02) -> None:
        select.select([self.vehicles, self.gcs], [], [], timeout_s)
        for msg in self.vehicles.poll():  # every ground station sees everything, as MAVProxy's outputs
            self.gcs.send_raw(msg.get_msgbuf(), target_system=0)
        for msg in self.gcs.poll():
            self.vehicles.send_raw(msg.get_msgbuf(), target_system=target_of(msg))

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.step()


def udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65535))
        except BlockingIOError:
            return out


def test_a_gcs_sees_the_vehicles_frames_byte_identical_and_commands_reach_their_vehicle():
    vehicle1, vehicle2, gcs_sock = udp_socket(), udp_socket(), udp_socket()
    recorded = []
    try:
        with (
            Link("udpin:127.0.0.1:0", on_send=lambda m, raw: recorded.append((m.get_type(), raw))) as vehicles,
            Link(f"udpout:127.0.0.1:{gcs_sock.getsockname()[1]}") as gcs,
        ):
            forwarder = Forwarder(vehicles, gcs)
            from_vehicles = vehicle_frames(1) + vehicle_frames(2)
            for raw in vehicle_frames(1):
                vehicle1.sendto(raw, vehicles.local_address)
            for raw in vehicle_frames(2):
                vehicle2.sendto(raw, vehicles.local_address)
            forwarder.run(0.1)
            at_gcs = drain(gcs_sock)
            assert sorted(at_gcs) == sorted(from_vehicles)  # byte-identical: sysid, seq, signature kept
            assert [f for f in at_gcs if f[5] == 1] == vehicle_frames(1)  # each vehicle's order kept
            assert vehicles.sysids == [1, 2]

            # The GCS answers from its own port (the udpout Link hears it there).
            gcs_codec = M.MAVLink(None, srcSystem=255, srcComponent=190)
            gcs_hb = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs_codec))
            to_2 = bytes(M.MAVLink_mission_count_message(2, 1, 3, 0).pack(gcs_codec))
            to_1 = bytes(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_codec))
            gcs_address = gcs.local_address[1]
            for raw in (gcs_hb, to_2, to_1):
                gcs_sock.sendto(raw, ("127.0.0.1", gcs_address))
            forwarder.run(0.1)
            assert drain(vehicle1) == [gcs_hb, to_1]
            assert drain(vehicle2) == [gcs_hb, to_2]
            assert [kind for kind, _ in recorded] == ["HEARTBEAT", "MISSION_COUNT", "COMMAND_LONG"]  # once per frame
            assert [raw for _, raw in recorded] == [gcs_hb, to_2, to_1]
            assert vehicles.frames_dropped == 0 and gcs.frames_dropped == 0
    finally:
        for sock in (vehicle1, vehicle2, gcs_sock):
            sock.close()


def test_the_same_forwarder_over_tcp_sitl_to_a_gcs_that_connects():
    """Vehicle: a TCP server, as SITL's 5760; GCS: connects to our tcpin port, as QGC would."""
    sitl = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sitl.bind(("127.0.0.1", 0))
    sitl.listen(1)
    sitl.settimeout(1.0)
    try:
        with (
            Link(f"tcp:127.0.0.1:{sitl.getsockname()[1]}", reconnect_min_s=0.02) as vehicle,
            Link("tcpin:127.0.0.1:0") as gcs,
        ):
            assert vehicle.wait_connected(1.0)
            sitl_conn, _ = sitl.accept()
            qgc = socket.create_connection(gcs.local_address, timeout=1.0)
            assert gcs.wait_connected(1.0)
            forwarder = Forwarder(vehicle, gcs)
            stream = b"".join(vehicle_frames(1))
            sitl_conn.sendall(stream[:17])  # a frame cut across TCP segments
            forwarder.run(0.03)
            sitl_conn.sendall(stream[17:])
            forwarder.run(0.1)
            qgc.settimeout(0.2)
            seen = b""
            while len(seen) < len(stream):
                seen += qgc.recv(65536)
            assert seen == stream  # the unknown frame waited for the signed one behind it, then both went

            gcs_codec = M.MAVLink(None, srcSystem=255, srcComponent=190)
            command = bytes(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_codec))
            qgc.sendall(command[:5])
            forwarder.run(0.03)
            qgc.sendall(command[5:])
            forwarder.run(0.1)
            sitl_conn.settimeout(0.5)
            assert sitl_conn.recv(65536) == command
            qgc.close()
            sitl_conn.close()
    finally:
        sitl.close()
