"""Link: frame sequence numbers, alone and shared between Links that speak as one ground station."""

from __future__ import annotations

import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from mission_io.errors import MissionIoError
from mission_io.link import Link, LinkError, SequenceCounter

T0_US = 1_700_000_000_000_000


def gcs_links(count: int, **kwargs) -> list[tuple[Link, list[bytes]]]:
    """`count` Links as the planner daemon opens them (one per vehicle, all 255/190), each with
    the frames it sent."""
    out = []
    for i in range(count):
        sent: list[bytes] = []
        link = Link(f"udpout:127.0.0.1:{40000 + i}", on_send=lambda msg, raw, sent=sent: sent.append(raw), **kwargs)
        out.append((link, sent))
    return out


def send_round_robin(links: list[tuple[Link, list[bytes]]], frames_per_link: int) -> list[bytes]:
    merged: list[bytes] = []
    for _ in range(frames_per_link):
        for link, sent in links:
            link.send_heartbeat()
            merged.append(sent[-1])
    return merged


def mavloss(frames: list[bytes], tmp_path: Path) -> tuple[int, int]:
    """(packets, lost) for 255/190 as pymavlink's mavloss tool reports them for a tlog of `frames`."""
    tlog = tmp_path / "merged.tlog"
    tlog.write_bytes(b"".join(struct.pack(">Q", T0_US + i) + frame for i, frame in enumerate(frames)))
    result = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavloss", "--dialect", "common", "--sysid", "255", str(tlog)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "MAVLINK20": "1"},
        check=True,
    )
    total = re.search(r"Total[^:]*: (\d+) packets, (\d+) lost", result.stdout)
    assert total is not None, result.stdout + result.stderr
    return int(total[1]), int(total[2])


def seqs(frames: list[bytes]) -> list[int]:
    return [frame[4] for frame in frames]  # MAVLink 2: magic, len, incompat, compat, seq


def test_links_sharing_a_counter_send_one_consecutive_sequence(tmp_path):
    sequence = SequenceCounter()
    links = gcs_links(3, sequence=sequence)
    try:
        merged = send_round_robin(links, 100)  # 300 frames: the seq wraps past 255
    finally:
        for link, _ in links:
            link.close()
    assert seqs(merged) == [i % 256 for i in range(300)]
    assert sequence.next_seq == 300 % 256
    assert mavloss(merged, tmp_path) == (300, 0)


def test_links_without_a_shared_counter_each_count_from_zero(tmp_path):
    links = gcs_links(3)
    try:
        merged = send_round_robin(links, 10)
    finally:
        for link, _ in links:
            link.close()
    for _, sent in links:
        assert seqs(sent) == list(range(10))
    packets, lost = mavloss(merged, tmp_path)
    assert packets == 30 and lost > 10 * packets  # why a daemon with one Link per vehicle shares a counter


def test_shared_counter_starts_where_asked_and_is_validated():
    sequence = SequenceCounter(254)
    assert [sequence.take() for _ in range(3)] == [254, 255, 0]
    for bad in (-1, 256, 1.5, True):
        with pytest.raises(LinkError, match="0..255") as caught:
            SequenceCounter(bad)
        assert isinstance(caught.value, MissionIoError)


def test_simulated_loss_drops_about_its_share_both_ways_and_is_seeded():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        peer.bind(("127.0.0.1", 0))
        peer.settimeout(0.1)  # loopback delivers at once: a short quiet time ends the drain
        url = f"udpout:127.0.0.1:{peer.getsockname()[1]}"
        counts = []
        for _ in range(2):
            link = Link(url, loss_rate=0.25, loss_seed=7)
            for _ in range(200):
                link.send_heartbeat()
            counts.append(link.frames_lost)
            arrived = 0
            try:
                while True:
                    peer.recvfrom(65535)
                    arrived += 1
            except socket.timeout:
                pass
            assert arrived + link.frames_lost == 200
            link.close()
        assert counts[0] == counts[1] and 25 < counts[0] < 75
    with pytest.raises(LinkError):
        Link("udpout:127.0.0.1:9", loss_rate=1.0)
