"""SerialLink: both URL forms, one-line errors for a device that is not there, frames both ways
over pseudo-terminals (split, glued, behind junk), the rate it says and the rate a radio imposes."""

from __future__ import annotations

import os
import time
import tty

import pytest

from mission_io.errors import MissionIoError
from mission_io.link import (
    MAX_SERIAL_QUEUE,
    Endpoint,
    Link,
    LinkError,
    SerialLink,
    check_serial_device,
    mavlink2,
    new_codec,
    parse_endpoint,
    serial_bytes_per_s,
)
from testing.pty_bridge import PtyBridge


@pytest.fixture
def pty_pair():
    """(master fd, slave device path) of one raw pty pair, closed after the test."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def _item(seq: int) -> mavlink2.MAVLink_message:
    return mavlink2.MAVLink_mission_item_int_message(
        1, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0, 469451415 + seq, 80830752, 120.0, 0
    )


def _frames(n: int, sysid: int = 1) -> bytes:
    codec = new_codec(sysid, 1)
    return b"".join(bytes(_item(i).pack(codec)) for i in range(n))


def _read_all(fd: int, want: int, timeout_s: float = 2.0) -> bytes:
    data, deadline = b"", time.monotonic() + timeout_s
    while len(data) < want and time.monotonic() < deadline:
        try:
            data += os.read(fd, 65536)
        except BlockingIOError:
            time.sleep(0.01)
    return data


# --- URLs -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "url,device,baud",
    [
        ("serial:/dev/ttyUSB0:57600", "/dev/ttyUSB0", 57600),
        ("SERIAL:///dev/ttyACM0:115200", "/dev/ttyACM0", 115200),  # MAVSDK's serial:// form
        ("/dev/ttyUSB0,57600", "/dev/ttyUSB0", 57600),  # MAVProxy's --master=DEVICE,BAUD
        ("COM3,57600", "COM3", 57600),
        (" /dev/ttyAMA0,921600\n", "/dev/ttyAMA0", 921600),
        # by-path names hold colons: the baud is after the last one (or after the comma)
        (
            "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0:57600",
            "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0",
            57600,
        ),
        (
            "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0,57600",
            "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0",
            57600,
        ),
    ],
)
def test_both_serial_forms_parse_and_print_as_serial_urls(url, device, baud):
    endpoint = parse_endpoint(url)
    assert endpoint == Endpoint("serial", device, baud)
    assert (endpoint.device, endpoint.baud, endpoint.transport, endpoint.listens) == (device, baud, "serial", False)
    assert str(endpoint) == f"serial:{device}:{baud}" and parse_endpoint(str(endpoint)) == endpoint


@pytest.mark.parametrize(
    "url,fragment",
    [
        ("/dev/ttyUSB0", "a serial device needs its baud rate"),
        ("serial:/dev/ttyUSB0", "is not serial:DEVICE:BAUD"),
        ("serial::57600", "has no serial device"),
        ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a number"),
        ("serial:/dev/ttyUSB0:0", "baud rate 0 is outside 50..20000000"),
        ("/dev/ttyUSB0,", "baud rate '' is not a number"),
        ("serial:/dev/tty USB0:9600", "device '/dev/tty USB0' is not a device path"),
    ],
)
def test_bad_serial_urls_are_one_line_errors(url, fragment):
    with pytest.raises(LinkError) as caught:
        parse_endpoint(url)
    assert fragment in str(caught.value) and "\n" not in str(caught.value)
    with pytest.raises(LinkError):
        Link(url)


def test_a_udp_only_caller_refuses_serial():
    with pytest.raises(LinkError, match="mode 'serial' is not one of udp, udpin, udpout"):
        parse_endpoint("/dev/ttyUSB0,57600", modes=("udpin", "udpout"))


# --- devices that are not there -------------------------------------------------------------


def test_a_missing_device_is_one_line_naming_it_and_the_os_error():
    with pytest.raises(LinkError) as caught:
        Link("serial:/dev/nonexistent:57600")
    text = str(caught.value)
    assert "/dev/nonexistent" in text and "No such file or directory" in text and "\n" not in text
    assert isinstance(caught.value, MissionIoError)
    with pytest.raises(LinkError, match="/dev/nonexistent.*No such file or directory"):
        check_serial_device("/dev/nonexistent,57600")


def test_a_file_that_is_no_serial_port_is_refused_before_it_is_opened(tmp_path):
    path = tmp_path / "not-a-tty"
    path.write_bytes(b"")
    with pytest.raises(LinkError, match="not a serial port"):
        check_serial_device(f"serial:{path}:57600")
    with pytest.raises(LinkError, match="not a serial port"):
        Link(f"serial:{path}:57600")
    check_serial_device("udpout:127.0.0.1:14560")  # not serial: nothing to check


# --- frames over a pty ----------------------------------------------------------------------


def test_frames_both_ways_over_a_pty_split_glued_and_behind_junk(pty_pair):
    master, device = pty_pair
    received = []
    with Link(f"serial:{device}:57600", on_receive=lambda msg, raw: received.append(raw)) as link:
        assert isinstance(link, SerialLink) and link.connected and link.peers == [(device, 57600)]
        stream = b"\x00junk\xfd\x01" + _frames(20)
        for i in range(0, len(stream), 7):  # frames split across reads, several in one read
            os.write(master, stream[i : i + 7])
        msgs, deadline = [], time.monotonic() + 3
        while len(msgs) < 20 and time.monotonic() < deadline:
            msgs += link.recv(0.2)
        assert [m.seq for m in msgs] == list(range(20)) and len(received) == 20
        assert link.sysids == [1] and link.address_of(1) == (device, 57600)
        assert link.bytes_received == len(stream)

        link.send_heartbeat()
        link.send(_item(3))
        data = _read_all(master, want=link.bytes_sent)
        parsed = new_codec(0, 0).parse_buffer(data) or []
        assert [m.get_type() for m in parsed] == ["HEARTBEAT", "MISSION_ITEM_INT"]
        assert parsed[0].get_srcSystem() == 255 and link.bytes_sent == len(data)


def test_the_link_says_its_rate():
    assert serial_bytes_per_s(57600) == 5760 and serial_bytes_per_s(115200) == 11520
    with Link("udpout:127.0.0.1:14560") as udp:
        assert udp.bytes_per_s is None and udp.rate_text is None and udp.describe() == "udpout 127.0.0.1:14560"


def test_describe_names_the_device_and_its_rate(pty_pair):
    _, device = pty_pair
    with Link(f"{device},57600") as link:
        assert link.bytes_per_s == 5760
        assert link.rate_text == "57600 baud (5,760 bytes/s)"
        assert link.describe() == f"serial {device} at 57600 baud (5,760 bytes/s)"


def test_a_device_nobody_reads_drops_whole_frames_and_never_blocks(pty_pair):
    _, device = pty_pair
    with Link(f"serial:{device}:57600") as link:
        frame = bytes(_item(5).pack(new_codec(255, 190)))
        t0 = time.monotonic()
        for _ in range(4000):  # ~200 KB: the pty's buffer, then the Link's queue, then drops
            link.send(_item(5))
        assert time.monotonic() - t0 < 5
        assert link.frames_dropped > 0 and link.bytes_sent > 0 and 0 < link.queued_bytes <= MAX_SERIAL_QUEUE
        taken = link.bytes_sent + link.queued_bytes
        assert taken % len(frame) == 0 and taken // len(frame) + link.frames_dropped == 4000  # whole frames


def test_a_device_in_use_is_refused_naming_the_lock(pty_pair):
    _, device = pty_pair
    with Link(f"serial:{device}:57600"):
        with pytest.raises(LinkError, match=f"{device}.*in use: another program holds its lock"):
            Link(f"serial:{device}:57600")


def test_a_device_that_goes_away_is_silence_then_it_is_opened_again(tmp_path):
    """As a USB radio unplugged and plugged in again: its udev name (a symlink) goes, then comes back."""
    radio = tmp_path / "radio"
    master, slave = os.openpty()
    tty.setraw(slave)
    radio.symlink_to(os.ttyname(slave))
    link = Link(f"serial:{radio}:57600", reconnect_min_s=0.05, reconnect_max_s=0.1)
    fds = []
    try:
        os.close(master)  # unplugged: the far end hangs up, the name goes
        os.close(slave)
        radio.unlink()
        deadline = time.monotonic() + 3
        while link.connected and time.monotonic() < deadline:
            link.recv(0.05)
        assert not link.connected and link.peers == [] and link.connections_made == 1
        dropped = link.frames_dropped
        link.send_heartbeat()  # no device: dropped and counted, never raised
        assert link.frames_dropped == dropped + 1
        assert link.recv(0.2) == []

        master, slave = os.openpty()  # plugged in again
        fds += [master, slave]
        tty.setraw(slave)
        radio.symlink_to(os.ttyname(slave))
        deadline = time.monotonic() + 3
        while not link.connected and time.monotonic() < deadline:
            link.recv(0.05)
        assert link.connected and link.connections_made == 2
        os.write(master, _frames(3))
        msgs, deadline = [], time.monotonic() + 3
        while len(msgs) < 3 and time.monotonic() < deadline:
            msgs += link.recv(0.2)
        assert [m.seq for m in msgs] == [0, 1, 2]
    finally:
        link.close()
        for fd in fds:
            os.close(fd)
    assert link.fileno() == -1


# --- through a 57,600-baud radio ------------------------------------------------------------


def test_a_57600_baud_bridge_carries_frames_at_its_rate_and_no_faster():
    with PtyBridge(57600) as bridge:
        a = Link(f"serial:{bridge.device_a}:57600")
        b = Link(f"{bridge.device_b},57600", source_system=1, source_component=1)
        try:
            t0 = time.monotonic()
            for i in range(300):
                b.send(_item(i % 256))
            got, deadline = [], time.monotonic() + 10
            while len(got) < 300 and time.monotonic() < deadline:
                got += a.recv(0.2)
                b.poll()  # the queue drains as the device takes it
            elapsed = time.monotonic() - t0
            sent = b.bytes_sent
            assert len(got) == 300 and a.bad_frames == 0
            assert a.bytes_received == sent == bridge.bytes_forwarded()["b->a"]
            # the bridge's bucket starts full (20 ms of bytes): nothing can be faster than that
            assert elapsed >= (sent - 0.02 * 5760) / 5760
            assert bridge.max_bytes_per_s() <= 5760 and bridge.error is None
            a.send_heartbeat()
            assert b.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0) is not None
        finally:
            a.close()
            b.close()


def test_a_lossy_bridge_garbles_frames_and_the_parser_resynchronises():
    with PtyBridge(115200, loss_rate=0.002, seed=7) as bridge:
        a = Link(f"serial:{bridge.device_a}:115200")
        b = Link(f"serial:{bridge.device_b}:115200", source_system=1, source_component=1)
        try:
            for i in range(300):
                b.send(_item(i % 256))
            got, deadline = [], time.monotonic() + 10
            while time.monotonic() < deadline and bridge.bytes_forwarded()["b->a"] + bridge.bytes_lost() < b.bytes_sent:
                got += a.recv(0.1)
                b.poll()
            got += a.recv(0.3)
            assert bridge.bytes_lost() > 0
            assert 200 < len(got) < 300 and a.bad_frames > 0  # what was hit is lost, the rest comes through
        finally:
            a.close()
            b.close()
