"""`sim_vehicle`: one simulated fixed-wing vehicle per process, SITL-style.

    sim_vehicle --instance N  (or -I N)           # sysid N+1, UDP 127.0.0.1:14560+10N
    sim_vehicle --instance 2 --lat 21.5 --lon -158.0 --heading-deg 135 --speedup 20
    sim_vehicle --cell 0 0 --map-georef maps/island.yaml --heading-deg 135
    sim_vehicle --out udpout:127.0.0.1:14550       # also send to a listening ground station
    sim_vehicle --sysid 3 --port 0 --uid 77       # the OS picks a free port; stdout says which
    sim_vehicle --start ground --conventions ardupilot   # on the ground, disarmed, as ArduPlane
    sim_vehicle --serial /dev/ttyUSB0:57600        # over a serial device (a radio, a pty), not UDP
    sim_vehicle -I 0 --count 16 --out udpout:10.0.0.5:14550   # 16 vehicles in one process (sysid 1-16)

As soon as the socket is bound, stdout gets exactly one line (flushed), the only one it ever gets
(with --count N, N lines, one per vehicle in sysid order: sim_vehicle.swarm):
    sim_vehicle: sysid N listening on udp HOST:PORT
which is how `sim_vehicle.launch.spawn_vehicle` learns the port (no race for a "free" port);
with --serial it is ``sim_vehicle: sysid N listening on serial DEVICE at BAUD baud``.
Everything else goes to stderr. Any value a user can get wrong is reported in one line on
stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, NoReturn

from decsmu_base.clock import ClockFile, SimClock
from decsmu_base.errors import BaseError
from decsmu_base.flight import ACCEPTANCE_RADIUS_CELLS
from decsmu_base.georef import Georef, read_georef_yaml
from mission_io.errors import MissionIoError
from sim_vehicle.config import CONVENTIONS, DEFAULT_PORT_BASE, GCS_WRITES, PORT_STRIDE, PREARM_S, STARTS, VehicleConfig
from sim_vehicle.errors import SimVehicleError
from sim_vehicle.swarm import Swarm
from sim_vehicle.vehicle import SimVehicle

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
    p.add_argument(
        "--count",
        type=int,
        default=None,
        help="simulate N vehicles in this process, as ArduPilot's multi-instance SITL: instances I..I+N-1, "
        "sysid (--sysid or I+1) + k, UDP port (--port or %d + %d*I) + %d*k (--port 0: each the OS's choice); "
        "one clock for all (default 1, or as many as --starts lists)" % (DEFAULT_PORT_BASE, PORT_STRIDE, PORT_STRIDE),
    )
    p.add_argument(
        "--starts",
        default=None,
        metavar="FILE",
        help="with --count: a JSON list, an object per vehicle with any of lat_deg, lon_deg, heading_deg, uid "
        "(- reads standard input); default: vehicle k starts k x --spacing-m east of the start",
    )
    p.add_argument(
        "--spacing-m",
        type=float,
        default=50.0,
        help="with --count and no --starts: metres east between one vehicle's start and the next (default %(default)s)",
    )
    p.add_argument(
        "--clock",
        default=None,
        metavar="FILE",
        help="run in lockstep with the planner that made this clock file (planner serve's own vehicles, "
        "given /dev/fd/N of an inherited descriptor; decsmu_base.clock); default: a clock of its own, which slows down when the CPU cannot keep up",
    )
    p.add_argument(
        "--clock-slot", type=int, default=0, help="this process's slot in --clock's file (default %(default)s)"
    )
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
    p.add_argument(
        "--speedup",
        type=float,
        default=d.speedup,
        help="simulated time / wall time, a ceiling: a machine that cannot keep up slows the clock (default %(default)s)",
    )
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
        help="mission upload: wait per item before re-requesting, s of paced time (wall time while the machine "
        "keeps up: decsmu_base.clock) (default %(default)s)",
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


def _starts(args: argparse.Namespace) -> list[dict[str, Any]]:
    """--starts: one object per vehicle (SimVehicleError naming what is wrong)."""
    if args.starts is None:
        return []
    where = "standard input" if args.starts == "-" else args.starts
    try:
        text = sys.stdin.read() if args.starts == "-" else Path(args.starts).read_text(encoding="utf-8")
        starts = json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SimVehicleError(f"--starts {where}: {getattr(exc, 'strerror', None) or exc}") from None
    keys = {"lat_deg", "lon_deg", "heading_deg", "uid"}
    if not isinstance(starts, list) or not starts or not all(isinstance(x, dict) for x in starts):
        raise SimVehicleError(f"--starts {where}: expected a JSON list of objects, one per vehicle")
    for k, start in enumerate(starts):
        unknown = set(start) - keys
        if unknown:
            raise SimVehicleError(
                f"--starts {where}: vehicle {k}: unknown key {sorted(unknown)[0]!r} (known: {', '.join(sorted(keys))})"
            )
        for key, value in start.items():
            if isinstance(value, bool) or not isinstance(value, int if key == "uid" else (int, float)):
                raise SimVehicleError(f"--starts {where}: vehicle {k}: {key} must be a number, not {value!r}")
    return starts


def swarm_configs(args: argparse.Namespace) -> list[VehicleConfig]:
    """The one vehicle's config, or with --count / --starts each vehicle's (sim_vehicle.swarm's numbering)."""
    first = config_from_args(args)
    starts = _starts(args)
    count = args.count if args.count is not None else max(1, len(starts))
    if count < 1:
        raise SimVehicleError(f"--count {count} must be at least 1")
    if starts and len(starts) != count:
        raise SimVehicleError(f"--starts lists {len(starts)} vehicles, --count says {count}")
    if count == 1 and not starts:
        return [first]
    if first.serial is not None:
        raise SimVehicleError("--serial carries one vehicle: --count needs UDP ports")
    if first.sysid + count - 1 > 255:
        raise SimVehicleError(f"--count {count} from sysid {first.sysid} goes past sysid 255")
    if first.port and first.port + PORT_STRIDE * (count - 1) > 65535:
        raise SimVehicleError(f"--count {count} from UDP port {first.port} goes past port 65535")
    home = Georef(first.lat_deg, first.lon_deg, 1.0, first.altitude_m)
    configs = []
    for k in range(count):
        start = starts[k] if starts else {}
        lat, lon = home.xy_m_to_latlon(k * args.spacing_m, 0.0) if not starts else (first.lat_deg, first.lon_deg)
        configs.append(
            replace(
                first,
                sysid=first.sysid + k,
                port=first.port + PORT_STRIDE * k if first.port else 0,
                lat_deg=start.get("lat_deg", lat),
                lon_deg=start.get("lon_deg", lon),
                heading_deg=start.get("heading_deg", first.heading_deg),
                uid=start.get("uid", first.uid + k if first.uid else 0),
            ).validate()
        )
    return configs


def _clock(args: argparse.Namespace) -> SimClock:
    return SimClock(shared=ClockFile.open(args.clock), slot=args.clock_slot) if args.clock else SimClock()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    vehicles: list[SimVehicle] = []
    try:
        configs = swarm_configs(args)
        clock = _clock(args)
        for config in configs:
            vehicles.append(SimVehicle(config, clock))
    except (SimVehicleError, MissionIoError, BaseError) as exc:
        for vehicle in vehicles:
            vehicle.close()
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if args.exit_with_parent:
        _exit_with_parent()
    try:
        for vehicle in vehicles:
            print(vehicle.listening_line(), flush=True)
    except OSError:
        pass  # nobody reads stdout (closed): the vehicles fly on regardless
    c = vehicles[0].config
    if len(vehicles) == 1:
        print(
            f"{PROG}: sysid {c.sysid} at {c.lat_deg:.7f}, {c.lon_deg:.7f} heading {c.heading_deg:g} deg, "
            f"{vehicles[0].where()}, speedup {c.speedup:g}"
            + (f", start {c.start}, {c.conventions} conventions" if c.autopilot_life else ""),
            file=sys.stderr,
            flush=True,
        )
    else:
        print(
            f"{PROG}: {len(vehicles)} vehicles, sysid {c.sysid}-{vehicles[-1].config.sysid}, UDP {c.host} ports "
            + (f"{c.port}+{PORT_STRIDE}k" if c.port else "of the OS's choice")
            + f", speedup {c.speedup:g} (a ceiling)"
            + (", in lockstep with " + args.clock if args.clock else ""),
            file=sys.stderr,
            flush=True,
        )
    swarm = Swarm(vehicles, clock, duration_s=c.duration_s)
    signal.signal(signal.SIGTERM, swarm.stop)
    signal.signal(signal.SIGINT, swarm.stop)
    swarm.run()
    for vehicle in vehicles:
        print(vehicle.summary(), file=sys.stderr, flush=True)
    if len(vehicles) > 1:
        print(f"{PROG}: paced time ran at {clock.speedup_ratio():.3f} of the wall clock", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
