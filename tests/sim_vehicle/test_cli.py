import math
import re
import subprocess
import sys

import pytest

from decsmu_base.georef import Georef
from planner.config import PlannerConfig
from sim_vehicle.cli import build_parser, config_from_args


def config(*argv):
    return config_from_args(build_parser().parse_args(list(argv)))


def test_instance_gives_sysid_and_port_sitl_style():
    c = config("--instance", "3")
    assert (c.sysid, c.port, c.host) == (4, 14590, "127.0.0.1")
    c = config("--instance", "3", "--sysid", "42", "--port", "20000")
    assert (c.sysid, c.port) == (42, 20000)


def test_defaults():
    c = config()
    assert (c.sysid, c.port, c.speedup, c.sim_rate_hz, c.airspeed_m_s, c.max_turn_rate_deg_s) == (
        1,
        14560,
        1.0,
        50.0,
        25.0,
        45.0,
    )
    assert c.effective_acceptance_radius_m == pytest.approx(1.5 * 25.0 / math.radians(45.0))
    assert c.max_wall_rate_hz == 100.0


def test_defaults_are_serves():
    """A hand-started vehicle flies as serve's own: the same turn rate, and with a georef the same
    acceptance radius (a share of the cell); the numbers live in decsmu_base.flight."""
    cfg = PlannerConfig()
    c = config("--cell", "3", "4", "--map-georef", "maps/circle.yaml")
    assert (c.airspeed_m_s, c.max_turn_rate_deg_s) == (cfg.airspeed_m_s, cfg.max_turn_rate_deg_s)
    assert c.effective_acceptance_radius_m == pytest.approx(cfg.acceptance_radius_cells * 200.0)  # 70 m
    assert (
        config("--cell", "3", "4", "--map-georef", "maps/circle.yaml", "--acceptance-radius-m", "9").acceptance_radius_m
        == 9
    )


def test_short_instance_option():
    c = config("-I", "3")
    assert (c.sysid, c.port) == (4, 14590)


def test_cell_start_uses_the_georef():
    c = config("--cell", "99", "0", "--map-georef", "maps/island.yaml", "--heading-deg", "225")
    lat, lon = Georef(21.829324, -158.366117, 800.0).cell_to_latlon(99, 0)
    assert (c.lat_deg, c.lon_deg, c.altitude_m, c.heading_deg) == (pytest.approx(lat), pytest.approx(lon), 120.0, 225.0)


@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["--speedup", "0"], "--speedup"),
        (["--speedup", "nan"], "--speedup"),
        (["--sysid", "256"], "--sysid"),
        (["--port", "70000"], "--port"),
        (["--instance", "-1"], "--instance"),
        (["--instance", "5000"], "--instance 5000 is outside 0..254"),
        (["-I", "255"], "--instance 255 is outside 0..254"),
        (["--instance", "6600", "--sysid", "5"], "--instance"),
        (["--max-wall-rate-hz", "0"], "--max-wall-rate-hz"),
        (["--lat", "95", "--lon", "0"], "--lat"),
        (["--lat", "10"], "--lat and --lon"),
        (["--cell", "1", "2"], "--map-georef"),
        (["--cell", "1", "2", "--map-georef", "/nonexistent.yaml"], "nonexistent"),
        (["--cell", "500", "5", "--map-georef", "maps/island.yaml"], "outside the 100x100 map"),
        (["--cell", "-1", "5", "--map-georef", "maps/circle.yaml"], "outside the 100x100 map"),
        (["--max-turn-rate-deg-s", "-3"], "--max-turn-rate-deg-s"),
        (["--airspeed-m-s", "0"], "--airspeed-m-s"),
        (["--out", "tcp:1.2.3.4:5"], "--out"),
        (["--speedup", "fast"], "invalid float"),
        (["--bogus"], "unrecognized"),
    ],
)
def test_bad_values_are_one_line_and_exit_2(argv, fragment):
    run = subprocess.run(
        [sys.executable, "-m", "sim_vehicle", *argv, "--duration-s", "0.5"], capture_output=True, text=True, timeout=20
    )
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sim_vehicle: error:") and fragment in lines[0]
    assert "Traceback" not in run.stderr


def test_port_in_use_is_one_line_and_exit_2():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        run = subprocess.run(
            [sys.executable, "-m", "sim_vehicle", "--port", str(port), "--duration-s", "0.5"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and str(port) in run.stderr


def test_port_zero_and_uid():
    c = config("--port", "0", "--uid", str(2**64 - 1))
    assert (c.port, c.uid) == (0, 2**64 - 1)
    assert config().uid == 0


@pytest.mark.parametrize("uid", ["-1", str(2**64)])
def test_uid_outside_uint64_is_refused(uid):
    run = subprocess.run(
        [sys.executable, "-m", "sim_vehicle", "--uid", uid, "--duration-s", "0.5"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert run.returncode == 2 and run.stderr.startswith("sim_vehicle: error: --uid") and run.stdout == ""


def test_port_zero_prints_one_stdout_line_with_the_port_bound():
    run = subprocess.run(
        [sys.executable, "-m", "sim_vehicle", "--sysid", "12", "--port", "0", "--duration-s", "0.3"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert run.returncode == 0
    [line] = run.stdout.splitlines()
    match = re.fullmatch(r"sim_vehicle: sysid 12 listening on udp 127\.0\.0\.1:(\d+)", line)
    assert match is not None and int(match.group(1)) != 0
    assert f"127.0.0.1:{match.group(1)}" in run.stderr  # the start-up line names the same port


def test_help_describes_loiter_and_the_port_line():
    text = " ".join(build_parser().format_help().split())
    for fragment in ("NAV_LOITER_UNLIM", "never flies off", "listening on udp HOST:PORT", "--uid", "0 = any free port"):
        assert fragment in text
