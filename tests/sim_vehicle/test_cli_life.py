"""sim_vehicle's --start and --conventions options."""

import subprocess
import sys

from sim_vehicle.cli import build_parser, config_from_args
from sim_vehicle.errors import VehicleConfigError
from sim_vehicle.vehicle import VehicleConfig


def config(*argv):
    return config_from_args(build_parser().parse_args(list(argv)))


def test_default_is_born_in_the_air_with_generic_conventions():
    c = config()
    assert (c.start, c.conventions, c.autopilot_life) == ("air", "generic", False)


def test_ground_and_ardupilot_switch_the_autopilot_life_on():
    assert config("--start", "ground").autopilot_life
    assert config("--conventions", "ardupilot").autopilot_life
    c = config("--start", "ground", "--conventions", "ardupilot")
    assert (c.start, c.conventions) == ("ground", "ardupilot")


def test_bad_values_are_one_line_errors():
    for argv in (["--start", "water"], ["--conventions", "px4"]):
        done = subprocess.run([sys.executable, "-m", "sim_vehicle", *argv], capture_output=True, text=True)
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and argv[0] in done.stderr
    for field, value in (("start", "water"), ("conventions", "px4")):
        try:
            VehicleConfig(**{field: value}).validate()
        except VehicleConfigError as exc:
            assert f"--{field}" in str(exc)
        else:
            raise AssertionError("accepted")
