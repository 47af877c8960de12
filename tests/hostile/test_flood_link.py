"""10,000 hostile datagrams at the planner's `Link` (udpin and udpout) and its TCP stream parser:
no exception, every rejected frame counted in `bad_frames`, every valid one delivered, and the
real peer still reachable afterwards."""

from __future__ import annotations

import socket
import time

import pytest

from mission_io.link import Link, _StreamParser, mavlink2, new_codec
from testing.hostile import KINDS, OWN_SYSID_KIND, hostile_datagrams, reference_parse

DATAGRAMS = hostile_datagrams(10_000, seed=2, kinds=(*KINDS, OWN_SYSID_KIND), vehicle_sysid=5)
VALID, REJECTED, _ = reference_parse(DATAGRAMS)


def drain(link: Link, until_bad: int, until_msgs: int, timeout_s: float = 10.0) -> list:
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (link.bad_frames < until_bad or len(got) < until_msgs):
        got.extend(link.recv(0.05))
    return got


def flood(link: Link, address, sender: socket.socket) -> list:
    got = []
    for i, d in enumerate(DATAGRAMS):
        sender.sendto(d.data, address)
        if i % 50 == 49:
            got.extend(link.poll())  # read as they come: the kernel buffer drops nothing
    return got + drain(link, REJECTED, len(VALID) - len(got))


def heartbeat_from(sock: socket.socket, address, sysid: int) -> None:
    codec = new_codec(sysid, 1)
    sock.sendto(bytes(mavlink2.MAVLink_heartbeat_message(1, 8, 0, 0, 4, 3).pack(codec)), address)


@pytest.mark.parametrize("mode", ["udpin", "udpout"])
def test_a_link_counts_every_rejected_frame_and_keeps_its_peer(mode):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        vehicle.settimeout(5.0)
        url = "udpin:127.0.0.1:0" if mode == "udpin" else f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"
        with Link(url) as link:
            address = ("127.0.0.1", link.local_address[1])
            heartbeat_from(vehicle, address, 9)
            assert link.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0) is not None
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
                started = time.monotonic()
                if mode == "udpin":  # a listening port hears everyone
                    got = flood(link, address, attacker)
                else:
                    # udpout is connected to its peer: from anywhere else nothing arrives at all...
                    for d in DATAGRAMS[:1000]:
                        attacker.sendto(d.data, address)
                    assert link.recv(0.2) == [] and link.bad_frames == 0
                    got = flood(link, address, vehicle)  # ...so the hostile bytes come from the peer itself
                elapsed = time.monotonic() - started
            assert link.bad_frames == REJECTED
            assert len(got) == len(VALID)
            assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in VALID]
            # the real peer (sysid 9, never claimed by the flood) is where it was, and is answered there
            heartbeat_from(vehicle, address, 9)
            assert link.wait_for(lambda m: m.get_srcSystem() == 9, 2.0) is not None
            if mode == "udpin":
                assert link.address_of(9) == vehicle.getsockname()
            link.send(mavlink2.MAVLink_mission_request_list_message(9, 1, 0))
            raw, _ = vehicle.recvfrom(65535)
            assert raw[0] == 0xFD
    print(f"\n{mode}: {len(DATAGRAMS)} datagrams in {elapsed:.2f} s, {REJECTED} rejected, {len(VALID)} valid delivered")


def test_the_tcp_stream_parser_survives_the_datagrams_as_one_stream():
    """The same bytes as one TCP stream, cut at seeded random points: no exception, nothing swallowed
    behind the damage for long (a resync happens one byte after a bad frame's start)."""
    import random

    stream = b"".join(d.data for d in DATAGRAMS)
    rng = random.Random(3)
    parser = _StreamParser()
    good, bad, pos = [], 0, 0
    while pos < len(stream):
        step = rng.randint(1, 600)
        msgs, n_bad = parser.feed(stream[pos : pos + step])
        good.extend(msgs)
        bad += n_bad
        pos += step
    assert bad > 1000
    # good frames after the flood: they may wait for the bytes a damaged length byte promised (at
    # most one frame's worth, 280 bytes), then every one is delivered; nothing piles up
    codec = new_codec(9, 1)
    heartbeats = []
    for _ in range(20):
        msgs, _ = parser.feed(bytes(mavlink2.MAVLink_heartbeat_message(1, 8, 0, 0, 4, 3).pack(codec)))
        heartbeats.extend(m for m in msgs if m.get_srcSystem() == 9 and m.get_type() == "HEARTBEAT")
        assert len(parser.codec.buf) <= 280 + 21
    assert len(heartbeats) == 20
    assert len(parser.codec.buf) == 0
