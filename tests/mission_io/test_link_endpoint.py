"""parse_endpoint: every mode in the forms users write (MAVProxy/SITL `:`, MAVSDK `://`), and
one-line LinkErrors that name the bad part."""

from __future__ import annotations

import socket

import pytest

from mission_io.errors import MissionIoError
from mission_io.link import UDP_MODES, Endpoint, Link, LinkError, parse_endpoint


@pytest.mark.parametrize(
    "url,expected",
    [
        ("udpin:0.0.0.0:14550", ("udpin", "0.0.0.0", 14550)),
        ("udpin://0.0.0.0:14550", ("udpin", "0.0.0.0", 14550)),
        ("udp:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550)),
        ("udp://:14540", ("udpin", "127.0.0.1", 14540)),  # MAVSDK's old form; loopback here unless an address is named
        ("udpout:127.0.0.1:14560", ("udpout", "127.0.0.1", 14560)),
        ("UDPOUT://localhost:14560", ("udpout", "localhost", 14560)),
        ("tcp:127.0.0.1:5760", ("tcp", "127.0.0.1", 5760)),
        ("tcp://sitl-host.example:5760", ("tcp", "sitl-host.example", 5760)),
        ("tcpin:0.0.0.0:5763", ("tcpin", "0.0.0.0", 5763)),
        ("tcpin://127.0.0.1:0", ("tcpin", "127.0.0.1", 0)),  # listening modes: 0 = any free port
        ("udpin:127.0.0.1:0", ("udpin", "127.0.0.1", 0)),
        ("  udpout:127.0.0.1:65535\n", ("udpout", "127.0.0.1", 65535)),
    ],
)
def test_every_mode_parses_with_colon_or_slashes(url, expected):
    endpoint = parse_endpoint(url)
    assert (endpoint.mode, endpoint.host, endpoint.port) == expected
    assert parse_endpoint(str(endpoint)) == endpoint


@pytest.mark.parametrize(
    "url,fragment",
    [
        ("", "is not MODE:HOST:PORT"),
        ("udpin", "is not MODE:HOST:PORT"),
        (":127.0.0.1:14550", "is not MODE:HOST:PORT"),
        ("serialx:/dev/ttyUSB0:57600", "mode 'serialx' is not one of serial, tcp, tcpin, udp, udpin, udpout"),
        ("tcpout://127.0.0.1:5760", "mode 'tcpout'"),
        ("udpin:14550", "is not udpin:HOST:PORT"),
        ("tcp://:5760", "has no host"),
        ("udpout::14550", "has no host"),
        ("udpout:[::1]:14550", "IPv6"),
        ("udpout:bad host:14550", "host 'bad host' is not a host name or IPv4 address"),
        ("tcp:127.0.0.1/x:5760", "host '127.0.0.1/x'"),
        ("udpout:127.0.0.1:abc", "port 'abc' is not a number"),
        ("udpout:127.0.0.1:", "port '' is not a number"),
        ("udpout:127.0.0.1:-5", "port '-5' is not a number"),
        ("udpout:127.0.0.1:0", "port 0 is outside 1..65535"),
        ("tcp:127.0.0.1:70000", "port 70000 is outside 1..65535"),
        ("tcpin:0.0.0.0:65536", "port 65536 is outside 0..65535"),
    ],
)
def test_bad_urls_are_one_line_errors_naming_the_bad_part(url, fragment):
    with pytest.raises(LinkError) as caught:
        parse_endpoint(url)
    text = str(caught.value)
    assert fragment in text and "\n" not in text
    assert isinstance(caught.value, MissionIoError) and isinstance(caught.value, OSError)
    with pytest.raises(LinkError):
        Link(url)


def test_a_caller_can_narrow_the_modes():
    assert parse_endpoint("udp:127.0.0.1:14550", modes=UDP_MODES).mode == "udpin"
    with pytest.raises(LinkError, match="mode 'tcp' is not one of udp, udpin, udpout"):
        parse_endpoint("tcp:1.2.3.4:5", modes=UDP_MODES)


def test_endpoint_properties():
    assert Endpoint("udpin", "0.0.0.0", 14550).listens and Endpoint("tcpin", "h", 1).listens
    assert not Endpoint("tcp", "h", 1).listens and not Endpoint("udpout", "h", 1).listens
    assert [parse_endpoint(f"{m}:127.0.0.1:5").transport for m in ("udp", "udpout", "tcp", "tcpin")] == [
        "udp",
        "udp",
        "tcp",
        "tcp",
    ]


@pytest.mark.parametrize("kind,mode", [(socket.SOCK_DGRAM, "udpin"), (socket.SOCK_STREAM, "tcpin")])
def test_a_port_in_use_is_a_link_error(kind, mode):
    with socket.socket(socket.AF_INET, kind) as taken:
        taken.bind(("127.0.0.1", 0))
        if kind == socket.SOCK_STREAM:
            taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(LinkError, match=f"cannot open {mode}:127.0.0.1:{port}: "):
            Link(f"{mode}:127.0.0.1:{port}")


def test_listening_on_port_zero_reports_the_port_it_got():
    for mode in ("udpin", "tcpin"):
        with Link(f"{mode}:127.0.0.1:0") as link:
            host, port = link.local_address
            assert host == "127.0.0.1" and port > 0
