"""`sim_vehicle`: one simulated fixed-wing vehicle per process, SITL-style.

    sim_vehicle --instance N  (or -I N)           # sysid N+1, UDP 127.0.0.1:14560+10N
    sim_vehicle --instance 2 --lat 21.5 --lon -158.0 --heading-deg 135 --speedup 20
    sim_vehicle --cell 0 0 --map-georef maps/island.yaml --heading-deg 135
    sim_vehicle --out udpout:127.0.0.1:14550       # also send to a listening ground station
    sim_vehicle --sysid 3 --port 0 --uid 77       # the OS picks a free port; stdout says which
    sim_vehicle --start ground --conventions ardupilot   # on the ground, disarmed, as ArduPlane
    sim_vehicle --serial /dev/ttyUSB0:57600        # over a serial device (a radio, a pty), not UDP

As soon as the socket is bound, stdout gets exactly one line (flushed), the only one it ever gets:
    sim_vehicle: sysid N listening on udp HOST:PORT
which is how `sim_vehicle.launch.spawn_vehicle` learns the port (no race for a "free" port);
with --serial it is ``sim_vehicle: sysid N listening on serial DEVICE at BAUD baud``.
Everything else goes to stderr. Any value a user can get wrong is reported in one line on
stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from decsmu_base.errors import GeorefError
from decsmu_base.flight import ACCEPTANCE_RADIUS_CELLS
from decsmu_base.georef import read_georef_yaml
from mission_io.errors import MissionIoError
from sim_vehicle.config import CONVENTIONS, DEFAULT_PORT_BASE, GCS_WRITES, PORT_STRIDE, PREARM_S, STARTS, VehicleConfig
from sim_vehicle.errors import SimVehicleError
from sim_vehicle.vehicle import SimVehicle, main_loop

__all__ = ["build_parser", "config_from_args", "main"]

PROG = "sim_vehicle"
MAX_INSTANCE = 254  # sysid N+1 is at most 255


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    d = VehicleConfig()
    p = _OneLineParser(
        prog=PROG,
        description="A SITL-style simulated non-hoverable (fixed-wing) "
        "vehicle flying Eq. 4 kinematics, speaking MAVLink 2 over UDP (or a serial device: --serial). It flies mission items in "
        "order: NAV_WAYPOINT (16) and NAV_LOITER_UNLIM (17: orbit at |param3| m, clockwise for "
        "param3 >= 0, for ever). After the last item, or with no mission, it never flies off: it "
        "orbits the last waypoint (or where it is) at max(1.5 turn radii, acceptance radius) and "
        "says so in a STATUSTEXT. Once bound it prints one line on stdout: "
        "'sim_vehicle: sysid N listening on udp HOST:PORT'.",
    )
    p.add_argument(
        "-I",
        "--instance",
        type=int,
        default=0,
        help="instance number N in 0..%d: sysid N+1, UDP port %d + %d*N (default 0)"
        % (MAX_INSTANCE, DEFAULT_PORT_BASE, PORT_STRIDE),
    )
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default instance+1)")
    p.add_argument("--host", default=d.host, help="address to bind (default %(default)s, loopback)")
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="UDP port to listen on, 0 = any free port (the OS's choice, printed on stdout; "
        "default %d + %d*instance)" % (DEFAULT_PORT_BASE, PORT_STRIDE),
    )
    p.add_argument(
        "--uid",
        type=int,
        default=d.uid,
        help="uint64 reported as AUTOPILOT_VERSION.uid, so a planner can check that whoever answers "
        "is the vehicle it started (default %(default)s)",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing: sign everything sent, refuse frames not signed with this key "
        "(a file of 64 hex digits, mode 0600: `planner keygen FILE`; default: no signing)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="URL",
        help="also send to a listening ground station, e.g. udpout:127.0.0.1:14550 (as SITL --out)",
    )
    p.add_argument(
        "--serial",
        default=None,
        metavar="DEVICE:BAUD",
        help="speak MAVLink on this serial device instead of a UDP port, e.g. /dev/ttyUSB0:57600 (also "
        "serial:DEVICE:BAUD or MAVProxy's DEVICE,BAUD); the device is its one peer, sent to from the start "
        "(default: UDP)",
    )
    p.add_argument("--lat", type=float, default=None, help=f"start latitude, deg (default {d.lat_deg})")
    p.add_argument("--lon", type=float, default=None, help=f"start longitude, deg (default {d.lon_deg})")
    p.add_argument(
        "--cell",
        type=int,
        nargs=2,
        metavar=("COL", "ROW"),
        default=None,
        help="start at this map cell's centre (needs --map-georef)",
    )
    p.add_argument(
        "--map-georef",
        default=None,
        metavar="PATH.yaml",
        help="map georeference YAML (north_west_corner_lat_deg, north_west_corner_lon_deg, cell_size_m, altitude_m)",
    )
    p.add_argument(
        "--heading-deg", type=float, default=d.heading_deg, help="start compass heading, deg (default %(default)s)"
    )
    p.add_argument(
        "--altitude-m",
        type=float,
        default=None,
        help=f"start altitude above home, m (default the georef's altitude_m, else {d.altitude_m}); with "
        "--start ground the altitude TAKEOFF mode climbs to",
    )
    p.add_argument(
        "--airspeed-m-s", type=float, default=d.airspeed_m_s, help="constant airspeed, m/s (default %(default)s)"
    )
    p.add_argument(
        "--max-turn-rate-deg-s",
        type=float,
        default=d.max_turn_rate_deg_s,
        help="maximum turn rate, deg/s (default %(default)s, as planner serve's vehicles)",
    )
    p.add_argument(
        "--acceptance-radius-m",
        type=float,
        default=None,
        help="waypoint acceptance radius, m (default with --map-georef %g x the cell size, as planner serve's "
        "vehicles; else 1.5 turn radii = 1.5*airspeed/turn rate: %.0f m); the default loiter radius is the larger "
        "of this and 1.5 turn radii" % (ACCEPTANCE_RADIUS_CELLS, d.effective_acceptance_radius_m),
    )
    p.add_argument(
        "--sim-rate-hz",
        type=float,
        default=d.sim_rate_hz,
        help="simulation steps per simulated second (default %(default)s)",
    )
    p.add_argument("--speedup", type=float, default=d.speedup, help="simulated time / wall time (default %(default)s)")
    p.add_argument(
        "--position-rate-hz",
        type=float,
        default=d.position_rate_hz,
        help="GLOBAL_POSITION_INT rate in simulated time, 0 = off, capped by --max-wall-rate-hz (default %(default)s)",
    )
    p.add_argument(
        "--attitude-rate-hz",
        type=float,
        default=d.attitude_rate_hz,
        help="ATTITUDE rate in simulated time, 0 = off, capped by --max-wall-rate-hz (default %(default)s)",
    )
    p.add_argument(
        "--max-wall-rate-hz",
        type=float,
        default=d.max_wall_rate_hz,
        help="cap on each telemetry stream (GLOBAL_POSITION_INT, ATTITUDE) in WALL time, whatever the speed-up: "
        "at --speedup 160 a 5 Hz stream would be 800 messages/s (default %(default)s)",
    )
    p.add_argument(
        "--mission-item-timeout-s",
        type=float,
        default=1.5,
        help="mission upload: wait per item before re-requesting, wall s (default %(default)s)",
    )
    p.add_argument(
        "--mission-retries",
        type=int,
        default=5,
        help="mission upload: re-requests before the upload is cancelled (default %(default)s)",
    )
    p.add_argument(
        "--duration-s", type=float, default=None, help="exit after this many wall seconds (default: run until killed)"
    )
    p.add_argument(
        "--exit-with-parent", action="store_true", help="stop when the process that started this one dies (Linux)"
    )
    p.add_argument(
        "--wait-for-gcs",
        action="store_true",
        help="hold the simulation clock at 0 until a ground station first talks to it (as SITL waits for its "
        "connection); with --out, heartbeats go there meanwhile so a listening ground station hears it",
    )
    p.add_argument(
        "--gcs-writes",
        choices=GCS_WRITES,
        default=d.gcs_writes,
        help="who may change the mission, its current item and stream intervals: 'owner' (the first ground "
        "station heard, or --out's; the others only read and watch) or 'any' (any ground station while no "
        "upload runs, as stock autopilots) (default %(default)s)",
    )
    p.add_argument(
        "--start",
        choices=STARTS,
        default=d.start,
        help="'air': born flying at --altitude-m, armed, in its mission mode (the default); 'ground': standing "
        "at its position, disarmed, in MANUAL, ready to arm %g s of simulated time after start; it takes off "
        "when armed in AUTO with a NAV_TAKEOFF current (or in TAKEOFF mode, to --altitude-m)" % PREARM_S,
    )
    p.add_argument(
        "--conventions",
        choices=CONVENTIONS,
        default=d.conventions,
        help="'generic' (the default): MAV_AUTOPILOT_GENERIC, the mission from item 0; 'ardupilot': "
        "MAV_AUTOPILOT_ARDUPILOTMEGA, mission item 0 is home (the first flown is 1), an upload keeps the "
        "current item, ArduPlane's mode numbers in custom_mode, and AIRSPEED_CRUISE, ROLL_LIMIT_DEG, WP_RADIUS, FENCE_ENABLE",
    )
    return p


def _map_size(meta: dict, georef_path: Path) -> tuple[int, int] | None:
    """(cols, rows) of the map a georeference belongs to: a shape map's grid_size_cells, or the
    size of the PNG beside it with the same stem; None when neither can be read."""
    size = meta.get("grid_size_cells")
    if isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size):
        return size[0], size[1]
    png = georef_path.with_suffix(".png")
    try:
        from PIL import Image

        with Image.open(png) as image:
            return image.size
    except (OSError, ValueError):
        return None


def _check_cell_on_map(cell: Sequence[int], meta: dict, georef_path: Path) -> None:
    size = _map_size(meta, georef_path)
    if size is not None and not (0 <= cell[0] < size[0] and 0 <= cell[1] < size[1]):
        raise SimVehicleError(f"--cell {cell[0]} {cell[1]} is outside the {size[0]}x{size[1]} map of {georef_path}")


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    """Parsed arguments -> a validated VehicleConfig; SimVehicleError / MissionIoError on bad values."""
    if not 0 <= args.instance <= MAX_INSTANCE:
        raise SimVehicleError(f"--instance {args.instance} is outside 0..{MAX_INSTANCE} (sysid N+1 <= 255)")
    sysid = args.instance + 1 if args.sysid is None else args.sysid
    if args.serial is not None and args.port is not None:
        raise SimVehicleError("give either --port (UDP) or --serial (a serial device), not both")
    port = DEFAULT_PORT_BASE + PORT_STRIDE * args.instance if args.port is None else args.port
    defaults = VehicleConfig()
    lat, lon, altitude, acceptance = defaults.lat_deg, defaults.lon_deg, defaults.altitude_m, None
    if args.cell is not None:
        if args.map_georef is None:
            raise SimVehicleError("--cell needs --map-georef")
        if args.lat is not None or args.lon is not None:
            raise SimVehicleError("give either --cell or --lat/--lon, not both")
        georef, meta = read_georef_yaml(args.map_georef)
        _check_cell_on_map(args.cell, meta, Path(args.map_georef))
        lat, lon = georef.cell_to_latlon(*args.cell)
        altitude = georef.altitude_m
        acceptance = ACCEPTANCE_RADIUS_CELLS * georef.cell_size_m
    elif args.map_georef is not None:
        raise SimVehicleError("--map-georef is used only with --cell")
    elif (args.lat is None) != (args.lon is None):
        raise SimVehicleError("--lat and --lon go together")
    elif args.lat is not None:
        lat, lon = args.lat, args.lon
    return VehicleConfig(
        sysid=sysid,
        host=args.host,
        port=port,
        out=args.out,
        serial=args.serial,
        lat_deg=lat,
        lon_deg=lon,
        heading_deg=args.heading_deg,
        altitude_m=altitude if args.altitude_m is None else args.altitude_m,
        airspeed_m_s=args.airspeed_m_s,
        max_turn_rate_deg_s=args.max_turn_rate_deg_s,
        acceptance_radius_m=acceptance if args.acceptance_radius_m is None else args.acceptance_radius_m,
        sim_rate_hz=args.sim_rate_hz,
        speedup=args.speedup,
        position_rate_hz=args.position_rate_hz,
        attitude_rate_hz=args.attitude_rate_hz,
        max_wall_rate_hz=args.max_wall_rate_hz,
        duration_s=args.duration_s,
        mission_item_timeout_s=args.mission_item_timeout_s,
        mission_retries=args.mission_retries,
        wait_for_gcs=args.wait_for_gcs,
        uid=args.uid,
        signing_key=args.signing_key,
        gcs_writes=args.gcs_writes,
        start=args.start,
        conventions=args.conventions,
    ).validate()


def _exit_with_parent() -> None:
    """Ask Linux for SIGTERM when the process that started us dies, even by SIGKILL, so a killed
    planner leaves no vehicles flying (elsewhere: a no-op)."""
    parent = os.getppid()
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before we asked
        os.kill(os.getpid(), signal.SIGTERM)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        vehicle = SimVehicle(config_from_args(args))
    except (SimVehicleError, MissionIoError, GeorefError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if args.exit_with_parent:
        _exit_with_parent()
    c = vehicle.config
    try:
        print(vehicle.listening_line(), flush=True)
    except OSError:
        pass  # nobody reads stdout (closed): the vehicle flies on regardless
    print(
        f"{PROG}: sysid {c.sysid} at {c.lat_deg:.7f}, {c.lon_deg:.7f} heading {c.heading_deg:g} deg, "
        f"{vehicle.where()}, speedup {c.speedup:g}"
        + (f", start {c.start}, {c.conventions} conventions" if c.autopilot_life else ""),
        file=sys.stderr,
        flush=True,
    )
    main_loop(vehicle)
    return 0


if __name__ == "__main__":
    sys.exit(main())
