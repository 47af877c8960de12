"""The loss-injecting UDP proxy on real loopback sockets (OS-assigned ports only)."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mission_io.proxy import Impairment, LossyProxy, ProxyError, parse_host_port

ROOT = Path(__file__).resolve().parents[2]


class Endpoint:
    """A UDP socket on an OS-assigned loopback port that collects what it receives in a thread."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.received = []  # (monotonic time, payload, sender)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def address(self):
        return self.sock.getsockname()

    def _run(self):
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            self.received.append((time.monotonic(), data, addr))

    def payloads(self):
        return [data for _, data, _ in self.received]

    def send(self, data, address):
        self.sock.sendto(data, address)

    def close(self):
        self._stop = True
        self._thread.join(2)
        self.sock.close()


@pytest.fixture
def ends():
    ground, vehicle = Endpoint(), Endpoint()
    yield ground, vehicle
    ground.close()
    vehicle.close()


def numbered(n):
    return [b"%06d" % i for i in range(n)]


def send_all(sender, payloads, address, proxy, direction="up"):
    """Send paced (no loss in the OS buffers), then wait until the proxy has forwarded all it will."""
    for k, data in enumerate(payloads):
        sender.send(data, address)
        if k % 50 == 49:
            time.sleep(0.005)
    stats = getattr(proxy.stats, direction)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and stats.received < len(payloads):
        time.sleep(0.01)
    time.sleep(0.15)  # the last forwarded datagrams reach the receiver thread


def proxy_address(proxy):
    return ("127.0.0.1", proxy.port)


def run_upstream(seed, n, impairment, ends_pair=None):
    ground, vehicle = ends_pair or (Endpoint(), Endpoint())
    try:
        with LossyProxy(vehicle.address, up=impairment, seed=seed) as proxy:
            send_all(ground, numbered(n), proxy_address(proxy), proxy)
            return vehicle.payloads(), proxy.snapshot()
    finally:
        if ends_pair is None:
            ground.close()
            vehicle.close()


def test_loss_rate_is_right_for_a_seed_and_counts_match_what_arrived():
    got, stats = run_upstream(seed=7, n=2000, impairment=Impairment(drop=0.1))
    # 2000 Bernoulli(0.1) draws: mean 200, sd 13.4; +-4 sd
    assert 145 <= stats.up.dropped <= 255
    assert stats.up.received == 2000
    assert len(got) == stats.up.forwarded == 2000 - stats.up.dropped
    assert len(set(got)) == len(got) and got == sorted(got)  # nothing else was done to them
    assert stats.up.duplicated == stats.up.reordered == stats.up.delayed == 0


def test_the_same_seed_gives_the_same_losses_and_another_seed_others():
    imp = Impairment(drop=0.3, duplicate=0.1, reorder=0.1)
    first, s1 = run_upstream(seed=11, n=400, impairment=imp)
    second, s2 = run_upstream(seed=11, n=400, impairment=imp)
    other, _ = run_upstream(seed=12, n=400, impairment=imp)
    assert first == second  # same datagrams, same copies, same order
    assert s1.up == s2.up
    assert other != first
    assert 0.2 < s1.up.dropped / 400 < 0.4


def test_duplicates_and_reorder_are_observed_and_counted():
    got, stats = run_upstream(seed=3, n=1000, impairment=Impairment(duplicate=0.2, reorder=0.2))
    assert stats.up.dropped == 0
    copies = len(got) - len(set(got))
    assert copies == stats.up.duplicated and 120 < copies < 280
    assert set(got) == set(numbered(1000))
    # a reordered datagram arrives right after the one that overtook it
    order = [int(p) for p in dict.fromkeys(got)]
    overtaken = sum(1 for a, b in zip(order, order[1:]) if b < a)
    assert overtaken == stats.up.reordered and 100 < overtaken < 260
    assert len(got) == stats.up.forwarded


def test_certain_impairments_give_exact_patterns():
    swapped, stats = run_upstream(seed=0, n=6, impairment=Impairment(reorder=1.0, reorder_hold_ms=5000))
    assert swapped == [b"000001", b"000000", b"000003", b"000002", b"000005", b"000004"]
    assert stats.up.reordered == 3
    doubled, stats = run_upstream(seed=0, n=3, impairment=Impairment(duplicate=1.0))
    assert doubled == [b"000000", b"000000", b"000001", b"000001", b"000002", b"000002"]
    assert stats.up.duplicated == 3
    lost, stats = run_upstream(seed=0, n=50, impairment=Impairment(drop=1.0))
    assert lost == [] and stats.up.dropped == 50 and stats.up.forwarded == 0


def test_a_held_datagram_that_nothing_overtakes_is_released_late_not_lost(ends):
    ground, vehicle = ends
    with LossyProxy(vehicle.address, up=Impairment(reorder=1.0, reorder_hold_ms=150), seed=0) as proxy:
        sent = time.monotonic()
        ground.send(b"last ack", proxy_address(proxy))
        deadline = time.monotonic() + 2
        while not vehicle.received and time.monotonic() < deadline:
            time.sleep(0.005)
        assert vehicle.payloads() == [b"last ack"]
        assert 0.14 <= vehicle.received[0][0] - sent < 1.0
        assert proxy.stats.up.delayed == 1 and proxy.stats.up.reordered == 0


def test_delay_and_jitter(ends):
    ground, vehicle = ends
    with LossyProxy(vehicle.address, up=Impairment(delay_ms=80, jitter_ms=40), seed=5) as proxy:
        lags = []
        for k in range(10):
            sent = time.monotonic()
            ground.send(b"%d" % k, proxy_address(proxy))
            while len(vehicle.received) <= k and time.monotonic() - sent < 2:
                time.sleep(0.002)
            lags.append(vehicle.received[k][0] - sent)
        assert all(0.079 <= lag < 0.4 for lag in lags), lags
        assert max(lags) - min(lags) > 0.005  # jitter: not all the same
        assert proxy.stats.up.delayed == 10


def test_both_directions_replies_go_to_the_last_ground_address(ends):
    ground, vehicle = ends
    other_ground = Endpoint()
    try:
        imp_down = Impairment(drop=0.25)
        with LossyProxy(vehicle.address, down=imp_down, seed=9) as proxy:
            # before any ground station, the vehicle's datagrams have nowhere to go
            ground.send(b"hello", proxy_address(proxy))
            deadline = time.monotonic() + 2
            while not vehicle.received and time.monotonic() < deadline:
                time.sleep(0.005)
            [(_, data, proxy_side)] = vehicle.received
            assert data == b"hello" and proxy_side != proxy_address(proxy)  # its own vehicle-facing socket
            send_all(vehicle, numbered(800), proxy_side, proxy, direction="down")
            got = ground.payloads()
            stats = proxy.snapshot()
            assert stats.down.received == 800 and 140 <= stats.down.dropped <= 260
            assert len(got) == 800 - stats.down.dropped == stats.down.forwarded
            assert stats.up.received == 1 and stats.up.dropped == 0  # the up direction is clean
            # a second ground station speaks: replies now go to it
            other_ground.send(b"me now", proxy_address(proxy))
            time.sleep(0.1)
            assert proxy.ground_peer == other_ground.address
            for _ in range(20):
                vehicle.send(b"reply", proxy_side)
            time.sleep(0.15)
            assert other_ground.payloads().count(b"reply") == 20 - (proxy.stats.down.dropped - stats.down.dropped)
            # a stranger writing to the vehicle-facing socket is not forwarded
            before = proxy.stats.down.received
            other_ground.send(b"not the vehicle", proxy_side)
            time.sleep(0.1)
            assert proxy.stats.down.received == before
    finally:
        other_ground.close()


def test_stop_is_clean_and_idempotent(ends):
    ground, vehicle = ends
    proxy = LossyProxy(vehicle.address, impairment=Impairment(delay_ms=2000), seed=1).start()
    port = proxy.port
    ground.send(b"queued", proxy_address(proxy))  # still in the delay queue when we stop
    time.sleep(0.05)
    started = time.monotonic()
    proxy.stop()
    assert time.monotonic() - started < 1.0
    assert not proxy._thread.is_alive() and proxy.error is None
    proxy.stop()  # again: nothing happens
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))  # the port is free again
    time.sleep(0.1)
    assert vehicle.received == []
    never_started = LossyProxy(vehicle.address)
    never_started.stop()
    with pytest.raises(ProxyError, match="started already"):
        started_twice = LossyProxy(vehicle.address).start()
        try:
            started_twice.start()
        finally:
            started_twice.stop()


def test_bad_settings_are_refused():
    with pytest.raises(ProxyError, match="drop probability"):
        Impairment(drop=1.5)
    with pytest.raises(ProxyError, match="delay_ms"):
        Impairment(delay_ms=float("nan"))
    with pytest.raises(ProxyError, match="HOST:PORT"):
        parse_host_port("14560")
    with pytest.raises(ProxyError, match="outside 1..65535"):
        parse_host_port("127.0.0.1:0")
    assert parse_host_port("udpout:localhost:14560") == ("127.0.0.1", 14560)
    with pytest.raises(ProxyError, match="seed"):
        LossyProxy("127.0.0.1:9", seed=1.5)


def _command(*args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "mission_io.proxy", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        **kwargs,
    )


def test_the_command_prints_its_port_forwards_and_reports_on_sigterm(ends):
    ground, vehicle = ends
    host, port = vehicle.address
    proc = _command("--to", f"{host}:{port}", "--drop", "0.5,0", "--seed", "4")
    try:
        line = proc.stdout.readline()
        assert line.startswith("mission_io.proxy: listening on udp 127.0.0.1:"), line
        proxy_port = int(line.split("udp 127.0.0.1:")[1].split()[0])
        for k in range(200):
            ground.send(b"%d" % k, ("127.0.0.1", proxy_port))
        time.sleep(0.3)
        assert 60 < len(vehicle.received) < 140
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert f"ground->vehicle: 200 in, {len(vehicle.received)} out, {200 - len(vehicle.received)} dropped" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--drop", "0.1"], "the following arguments are required: --to"),
        (["--to", "127.0.0.1"], "is not HOST:PORT"),
        (["--to", "127.0.0.1:70000"], "outside 1..65535"),
        (["--to", "127.0.0.1:9", "--drop", "1.2"], "--drop 1.2 is outside [0, 1]"),
        (["--to", "127.0.0.1:9", "--reorder", "0.1,0.2,0.3"], "is not VALUE or UP,DOWN"),
        (["--to", "127.0.0.1:9", "--jitter-ms", "-3"], "--jitter-ms -3 is outside"),
        (["--to", "127.0.0.1:9", "--seed", "x"], "invalid int value"),
        (["--to", "127.0.0.1:9", "--listen", "127.0.0.1:99999"], "outside 0..65535"),
    ],
)
def test_the_command_refuses_bad_arguments_in_one_line(args, message):
    proc = _command(*args)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 2
    assert err.count("\n") == 1 and err.startswith("mission_io.proxy: error: ") and message in err, err
