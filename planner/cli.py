"""The `planner` command: run, serve, sweep, keygen, replay. A user error: one line on stderr, exit 2."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from decsmu_base.errors import GeorefError
from decsmu_base.text import plural
from mission_io.errors import MissionIoError
from planner.config import FITNESSES, OPTIMIZERS, PlannerConfig, load_config
from planner.core.maps import DEFAULT_THRESHOLD, MissionMap, load_map
from planner.errors import ConfigError, PlannerError, ResourceError
from planner.outputs import check_not_input, check_output_path, write_json
from planner.study.engine import add_engine_options

__all__ = ["main"]

EXIT_USAGE = 2
_DEFAULTS = PlannerConfig()  # the defaults --help shows: PlannerConfig's own, never copied here
# Config keys the command line sets, and the option that sets each: a bad value names the option.
_OPTION_OF_KEY = {
    "seed": "--seed",
    "optimizer": "--optimizer",
    "fitness": "--fitness",
    "n_uavs": "--uavs",
    "stages": "--stages",
    "speedup": "--speedup",
    "takeoff": "--takeoff",
    "on_finish": "--on-finish",
    "fence": "--fence",
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("decsmu-planner")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (decsmu-planner is not installed: pip install -e .)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other user error
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _grid_size(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid size {text!r} is not COLSxROWS, e.g. 100x100") from None
    return cols, rows


def _add_map_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--map",
        required=True,
        help="the mission map: PNG raster, shape YAML, or an area: GeoJSON, KML or QGroundControl .plan (with "
        "--cell-m or --altitude-m/--fov-deg; docs/maps.md) (maps/island.png, maps/circle.yaml, "
        "maps/example-area.geojson); required",
    )
    p.add_argument(
        "--invert", action="store_true", help="PNG: light pixels are the mission area (default: dark pixels are)"
    )
    p.add_argument(
        "--threshold",
        type=int,
        default=DEFAULT_THRESHOLD,
        help=f"PNG: grey level below which a pixel is mission (default {DEFAULT_THRESHOLD})",
    )
    p.add_argument(
        "--grid-size", type=_grid_size, help="resample the map to COLSxROWS cells (default: the map's own grid)"
    )
    p.add_argument(
        "--cell-m",
        type=float,
        metavar="M",
        help="area maps: the side of a cell in metres (default: none; required unless --altitude-m and --fov-deg "
        "give it)",
    )
    p.add_argument(
        "--altitude-m",
        type=float,
        metavar="A",
        help="flight altitude in metres: the georeference's (default: the map's, else 120); with --fov-deg, an "
        "area map's cell size 2 A tan(F/2) / (2r + 1), the camera footprint over the 2r + 1 cells of the view window",
    )
    p.add_argument(
        "--fov-deg",
        type=float,
        metavar="F",
        help="area maps: the camera's field of view in degrees (square footprint), with --altitude-m: sets the "
        "cell size (default: none, give --cell-m)",
    )


def _add_config_options(p: argparse.ArgumentParser) -> None:
    d = _DEFAULTS
    p.add_argument(
        "--config",
        help="YAML file of PlannerConfig keys (docs/configuration.md); the options below override it "
        "(default: none, the built-in defaults)",
    )
    # A default below is the one of a run without --config; with one, the file's value is.
    p.add_argument("--seed", type=int, help=f"seed of the random numbers (DE's draws) (default {d.seed})")
    p.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        help=f"exact: try all 3^H paths of a stage; de: the paper's DE/rand/1 (default {d.optimizer})",
    )
    p.add_argument(
        "--fitness",
        choices=FITNESSES,
        help=f"paper: the paper's Eq. 19 exactly; guided: Eq. 19 plus attraction to the unsearched frontier; "
        f"territory: holes and lanes first, own territory first (planner/core/fitness/territory.py) (default {d.fitness})",
    )
    p.add_argument("--uavs", type=int, dest="n_uavs", metavar="N", help=f"number of UAVs, NU (default {d.n_uavs})")
    p.add_argument(
        "--stages", type=int, metavar="N", help=f"planning stages; each plans and flies H moves (default {d.stages})"
    )


def _config(args: argparse.Namespace) -> PlannerConfig:
    """--config and the options over it; a bad option value is reported by its option, not its key."""
    given = {key: getattr(args, key, None) for key in _OPTION_OF_KEY}  # None: not given (run has no --speedup)
    try:
        return load_config(args.config, **given)
    except ConfigError as exc:
        if exc.key in _OPTION_OF_KEY and given[exc.key] is not None:  # the option's value, not the file's
            reason = str(exc).removeprefix(f"config key {exc.key!r}: ")
            raise ConfigError(f"{_OPTION_OF_KEY[exc.key]}: {reason}", key=exc.key) from None
        raise


def sensor_cell_m(altitude_m: float, fov_deg: float, view_radius_cells: int) -> float:
    """The cell whose view window (2r + 1 cells) spans the camera's footprint, 2 A tan(F/2)."""
    return 2.0 * altitude_m * math.tan(math.radians(fov_deg) / 2.0) / (2 * view_radius_cells + 1)


def _cell_m(args: argparse.Namespace, cfg: PlannerConfig) -> float | None:
    """--cell-m, or the cell --altitude-m and --fov-deg give; None when neither."""
    for option, value in (("--cell-m", args.cell_m), ("--altitude-m", args.altitude_m), ("--fov-deg", args.fov_deg)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise PlannerError(f"{option} {value:g} must be a finite number > 0")
    if args.fov_deg is None:
        return args.cell_m
    if args.cell_m is not None:
        raise PlannerError("--cell-m and --fov-deg both set the cell size: give one of them")
    if args.altitude_m is None:
        raise PlannerError("--fov-deg needs --altitude-m: the cell size is 2 A tan(F/2) / (2r + 1)")
    if not args.fov_deg < 180.0:
        raise PlannerError(f"--fov-deg {args.fov_deg:g} must be under 180")
    return sensor_cell_m(args.altitude_m, args.fov_deg, cfg.view_radius_cells)


def _map(args: argparse.Namespace, cfg: PlannerConfig) -> MissionMap:
    """Load --map; a grid the planner could not hold is refused before a pixel is decoded, and a
    run whose planning is estimated long says so on stderr (planner.budget)."""
    from planner import budget

    available_bytes = budget.available_memory_bytes()

    cell_m = _cell_m(args, cfg)

    def check_grid(cols: int, rows: int) -> None:
        what = f"--grid-size {cols}x{rows}" if args.grid_size else f"map {args.map} ({cols}x{rows} cells)"
        if cell_m is None:
            budget.check_memory(cols, rows, cfg, what, available_bytes)
            return
        try:  # an area map: its grid comes from the cell size
            budget.check_memory(cols, rows, cfg, f"{what[:-1]} of {cell_m:g} m)", available_bytes)
        except ResourceError as exc:
            raise ResourceError(str(exc).replace("a smaller --grid-size", "a larger --cell-m")) from None

    mission_map = load_map(
        args.map,
        invert=args.invert,
        threshold=args.threshold,
        grid_size=args.grid_size,
        check_grid=check_grid,
        cell_m=cell_m,
        altitude_m=args.altitude_m,
    )
    estimate = budget.estimate_line(*mission_map.grid_size_cells, cfg)
    if estimate:
        print(f"planner: {estimate}", file=sys.stderr, flush=True)
    return mission_map


def _write_outputs(
    args: argparse.Namespace, mission_map: MissionMap, result: Any, paths: list[np.ndarray], title: str
) -> None:
    """--json and --plot, shared by run and serve (their results have the same core fields)."""
    if args.json:
        data = result.to_json()
        data["map"] = mission_map.source
        write_json(args.json, data)
        print(f"wrote JSON {args.json}")
    if args.plot:
        from planner.replay.plot import plot_mission

        plot_mission(
            args.plot,
            mission_map.mission,
            result.covered,
            paths,
            result.coverage_per_stage,
            result.turns_per_uav,
            title=title,
        )
        print(f"wrote plot {args.plot}")


def _check_outputs(args: argparse.Namespace) -> None:
    check_output_path(args.json, option="--json")
    check_output_path(args.plot, option="--plot", suffix=".png")


def _cmd_run(args: argparse.Namespace) -> int:
    from planner.progress import progress
    from planner.study.export import check_export_dir, export_names, run_exports, write_export_dir
    from planner.study.offline import run_offline

    _check_outputs(args)
    if args.export:
        check_not_input(args.export, [p for p in (args.map, args.config) if p], option="--export")
        check_export_dir(args.export)
    cfg = _config(args)
    mission_map = _map(args, cfg)
    if args.export:  # before the run, not after it: the georeference and the names the export takes
        if mission_map.georef is None:
            raise PlannerError(
                f"--export {args.export}: map {mission_map.source} has no georeference "
                "(north_west_corner_lat_deg, north_west_corner_lon_deg, cell_size_m: docs/maps.md)"
            )
        check_export_dir(args.export, export_names(range(1, cfg.n_uavs + 1)))
    starts = mission_map.start_array(cfg.n_uavs)
    with progress(cfg.stages, desc=mission_map.name, unit="stage", disable=args.quiet, leave=False) as bar:

        def on_stage(k: int, cov: float) -> None:
            bar.set_postfix_str(f"coverage {100 * cov:.2f} %", refresh=False)
            bar.update(1)

        # the map itself, not its mission array: Grid.for_config takes its forbidden (no-fly) cells with it
        result = run_offline(mission_map, starts, cfg, on_stage)
    times_ms = 1000.0 * np.asarray(result.planning_time_per_stage_s)
    no_fly = f" ({plural(mission_map.n_forbidden_cells, 'no-fly cell')})" if mission_map.forbidden is not None else ""
    print(
        f"map {mission_map.source}: {plural(result.mission_cells, 'mission cell')}{no_fly}, {plural(cfg.n_uavs, 'UAV')}, "
        f"{plural(cfg.stages, 'stage')}, "
        f"optimizer {cfg.optimizer}, fitness {cfg.fitness}, seed {cfg.seed}"
    )
    print(f"coverage        {100 * result.coverage:.2f} %")
    print(f"turns per UAV   {' '.join(str(t) for t in result.turns_per_uav)}")
    print(
        f"planning time   median {np.median(times_ms):.2f} ms, mean {times_ms.mean():.2f} ms, max {times_ms.max():.2f} ms per stage"
    )
    if result.de_checked_stages:
        print(f"DE exact optimum {result.de_optimum_stages}/{result.de_checked_stages} UAV-stages")
    _write_outputs(
        args,
        mission_map,
        result,
        list(result.paths),
        f"{mission_map.name}: {cfg.fitness} + {cfg.optimizer}, seed {cfg.seed}",
    )
    if args.export:
        files, warnings = run_exports(
            mission_map, result.paths, margin_cells=cfg.flyable_margin_cells, cruise_speed_m_s=cfg.airspeed_m_s
        )
        write_export_dir(args.export, files)
        print(f"wrote exports {args.export}: {', '.join(files)}")
        for line in warnings:
            print(f"planner: warning: --export: {line}", file=sys.stderr)
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import time

    from planner.progress import progress
    from planner.serve.daemon import Daemon, check_not_resumed_log

    _check_outputs(args)
    check_output_path(args.log, option="--log", suffix=".mcap")
    if args.foxglove_host == "":
        raise PlannerError("--foxglove-host is empty: give an address, e.g. 127.0.0.1")
    if args.foxglove_host is not None and args.foxglove is None:
        raise PlannerError("--foxglove-host is the live view's address: give --foxglove [PORT] too")
    if args.log:
        check_not_resumed_log(args.resume, args.log)
    inputs = [p for p in (args.map, args.config, args.resume, args.signing_key) if p]
    for option in ("json", "plot", "log"):
        check_not_input(getattr(args, option, None), inputs, option=f"--{option}")
    if args.log and os.path.lexists(args.log):
        raise PlannerError(f"--log {args.log}: exists; it is not overwritten (give another path, or remove it)")
    cfg = _config(args)
    mission_map = _map(args, cfg)
    log_path = (
        Path(args.log)
        if args.log
        else Path("logs") / f"{mission_map.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap"
    )
    who = (
        f"{plural(len(args.vehicle), 'vehicle')} at {', '.join(args.vehicle)}"
        if args.vehicle
        else plural(cfg.n_uavs, "simulated vehicle")
    )
    signing = ""
    if args.signing_key:
        from mission_io.signing import Signing, load_key

        signing = f", signing on (key {Signing(load_key(args.signing_key)).fingerprint})"
    bar = None
    early: list[str] = []

    def on_status(text: str, stage: int) -> None:
        if bar is not None:
            bar.set_postfix_str(text, refresh=False)
            bar.update(stage - bar.n)

    def on_message(text: str) -> None:
        if bar is not None:
            bar.write(text)
        else:
            early.append(text)

    # The log is created here, exclusively (a default name that is taken gets a suffix, an explicit
    # --log that exists is refused), before any vehicle starts: the line below names the file written.
    daemon = Daemon(
        mission_map,
        cfg,
        log_path=log_path,
        log_exists="fail" if args.log else "suffix",
        vehicle_urls=args.vehicle or None,
        out_urls=args.out or None,
        resume_log=args.resume,
        log_errors=args.log_errors,
        keep_tracks=bool(args.plot),  # every position, only for the plot: memory stays flat otherwise
        on_status=on_status,
        verbose=args.verbose,
        on_message=on_message,
        signing_key=args.signing_key,
        foxglove_port=args.foxglove,
        foxglove_host=args.foxglove_host,
    )
    print(
        f"planner serve: map {mission_map.source} ({plural(mission_map.n_mission_cells, 'mission cell')}), {who}, "
        f"{plural(cfg.stages, 'stage')}, log {daemon.result.log_path}{signing}",
        flush=True,
    )
    with progress(cfg.stages, desc="stage", unit="stage", disable=args.quiet) as progress_bar:
        bar = progress_bar
        for text in early:
            bar.write(text)
        result = daemon.run()
    times_ms = 1000.0 * np.asarray(result.planning_time_per_stage_s or [0.0])
    gaps = np.asarray(result.gaps_s or [0.0])
    latency_ms = 1000.0 * np.asarray(result.upload_latency_s or [0.0])
    print(
        ("interrupted after" if result.interrupted else "finished")
        + f" {len(result.coverage_per_stage)} of {plural(cfg.stages, 'stage')}"
    )
    print(f"coverage        {100 * result.coverage:.2f} % (from the positions the vehicles reported)")
    print(f"turns per UAV   {' '.join(str(t) for t in result.turns_per_uav)}")
    print(f"planning time   median {np.median(times_ms):.2f} ms per stage")
    print(
        f"missions        {result.uploads} uploaded, {plural(result.upload_retries, 'retry')}, "
        f"{result.upload_failures} failed; "
        f"upload median {np.median(latency_ms):.1f} ms"
    )
    print(
        f"gaps            median {np.median(gaps):.2f} s, max {gaps.max():.2f} s (simulated) between a stage's last waypoint and the next"
    )
    if result.effective_speedup is not None:
        print(
            f"speed-up        {result.effective_speedup:.0f}x reached of {result.speedup:.0f}x (its own vehicles "
            "in lockstep with serve: a machine that cannot keep up slows them)"
        )
    if result.vehicles_lost:
        rejoined = f", {result.vehicles_rejoined} rejoined" if result.vehicles_rejoined else ""
        print(
            f"vehicles lost   {result.vehicles_lost} (sysid {' '.join(map(str, result.vehicles_lost_sysids))}){rejoined}"
        )
    if result.positions_refused or result.progress_refused:
        print(
            f"refused         {plural(result.positions_refused, 'position')}, "
            f"{plural(result.progress_refused, 'mission progress report')} the vehicles could not have flown (not used)"
        )
    if result.signing or result.frames_rejected:
        refused = ", ".join(f"{n} {why}" for why, n in sorted(result.frames_rejected.items())) or "none"
        print(f"frames refused  {refused}" + (" (signing on)" if result.signing else " (signing off)"))
    if not Path(result.log_path).exists():  # serve removes a log of nothing but its own heartbeats
        print(f"no log written to {result.log_path} (no vehicle answered)")
    elif result.log_error:
        print(f"wrote log {result.log_path} (recording stopped: {result.log_error})")
    else:
        print(f"wrote log {result.log_path}")
    # tracks are continuous cell coordinates; the plot puts cell (c, r) at c + 0.5
    _write_outputs(
        args,
        mission_map,
        result,
        [t - 0.5 for t in result.tracks],
        f"{mission_map.name}: flown by the vehicles (serve)",
    )
    return 130 if result.interrupted else 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from planner.study.sweep import sweep_main

    return sweep_main(args)


def _cmd_keygen(args: argparse.Namespace) -> int:
    import getpass

    from mission_io.signing import Signing, key_from_passphrase, write_key

    key = None
    if args.passphrase:
        text = getpass.getpass("passphrase: ") if sys.stdin.isatty() else sys.stdin.readline().rstrip("\r\n")
        key = key_from_passphrase(text)
    key = write_key(args.file, key, overwrite=args.force)
    print(f"wrote {args.file} (mode 0600): signing key {Signing(key).fingerprint}; give the same file to every vehicle")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from planner.replay.report import run_cli

    return run_cli(args)


def build_parser() -> argparse.ArgumentParser:
    d_stages = _DEFAULTS.stages
    parser = _Parser(prog="planner", description="DECSMU multi-UAV coverage-search mission planner")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}", help="print the version")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run one mission offline (no MAVLink)")
    _add_map_options(run)
    _add_config_options(run)
    run.add_argument(
        "--json", help="write coverage, per-stage figures, turns, paths and config to this JSON file (default: none)"
    )
    run.add_argument("--plot", help="write a Fig. 8-style PNG (paths, searched area, coverage curve) (default: none)")
    run.add_argument(
        "--export",
        metavar="DIR",
        help="write uav{sysid}.plan (QGroundControl), uav{sysid}.waypoints (WPL 110: MAVProxy, Mission Planner) "
        "and mission.kml (Google Earth) into DIR, made if missing; no file is overwritten (default: none)",
    )
    run.add_argument("-q", "--quiet", action="store_true", help="no progress line (default: progress on stderr)")
    run.set_defaults(func=_cmd_run)

    srv = sub.add_parser("serve", help="closed loop over MAVLink with simulated (or given) vehicles, recorded to MCAP")
    _add_map_options(srv)
    _add_config_options(srv)
    srv.add_argument("--speedup", type=float, help="simulated time / wall time (default: a cell of flight takes 50 ms)")
    srv.add_argument("--log", help="MCAP log path (default logs/<map>-<UTC time>.mcap)")
    srv.add_argument(
        "--vehicle",
        action="append",
        metavar="URL",
        help="connect to running vehicles instead of starting them (repeatable): udpout:127.0.0.1:14560 (one vehicle), "
        "udpin:0.0.0.0:14550 (every vehicle sending there, told apart by sysid; waits for --uavs), tcp:127.0.0.1:5760, "
        "serial:/dev/ttyUSB0:57600 or MAVProxy's /dev/ttyUSB0,57600 (a radio or USB autopilot, one vehicle) "
        "(default: start one sim_vehicle per UAV)",
    )
    srv.add_argument(
        "--out",
        action="append",
        metavar="URL",
        help="forward the vehicles' traffic to a ground station (repeatable), e.g. udpout:127.0.0.1:14550 for "
        "QGroundControl or MAVProxy; its commands reach the vehicles (default: none)",
    )
    srv.add_argument(
        "--takeoff",
        action="store_true",
        default=None,
        help="vehicles on the ground: upload home, a NAV_TAKEOFF and the first stage, ARM them and switch them to "
        "their mission mode (docs/ardupilot.md; default: arm nothing, wait until each is armed and "
        "flying and take it over in the air)",
    )
    srv.add_argument(
        "--on-finish",
        choices=("loiter", "rtl", "land"),
        help="after the last stage: loiter at the last waypoint, return to launch, or land at home (default loiter)",
    )
    srv.add_argument(
        "--fence",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="upload the flyable area (the map plus its margin) as an inclusion geofence and enable it "
        "(default: on with --takeoff, off without)",
    )
    srv.add_argument(
        "--resume",
        metavar="LOG",
        help="continue the mission of a crashed serve from its MCAP log (searched map and stages), with --vehicle "
        "(default: a new mission)",
    )
    srv.add_argument(
        "--log-errors",
        choices=("warn", "stop"),
        default="warn",
        help="when the log cannot be written (a full disk): warn once and fly on (default), or stop the mission",
    )
    srv.add_argument(
        "--json",
        help="write coverage, per-stage figures, turns, paths, uploads, retries and gaps to this JSON file "
        "(default: none)",
    )
    srv.add_argument("--plot", help="write a Fig. 8-style PNG of what the vehicles flew (default: none)")
    srv.add_argument("-q", "--quiet", action="store_true", help="no status line (default: one on stderr)")
    srv.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also report each upload (latency, retries, gap) and every failure (default: warnings only)",
    )
    srv.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign every MAVLink frame with this key and refuse unsigned or wrongly signed ones "
        "(docs/security.md; `planner keygen FILE` makes one; default: no signing)",
    )
    srv.add_argument(
        "--foxglove",
        nargs="?",
        const=8765,
        type=int,
        metavar="PORT",
        help="live view: a Foxglove WebSocket server on PORT (default 8765, 0: the OS chooses) with the log's "
        "positions, areas, paths, coverage and status (needs `pip install -e '.[live]'`; docs/serve.md, live view)",
    )
    srv.add_argument(
        "--foxglove-host",
        metavar="ADDRESS",
        help="the address the live view listens on (default 127.0.0.1: this host only)",
    )
    srv.set_defaults(func=_cmd_serve)

    keygen = sub.add_parser("keygen", help="write a MAVLink 2 signing key file (mode 0600) for --signing-key")
    keygen.add_argument("file", metavar="FILE", help="the key file to write (refused if it exists, unless --force)")
    keygen.add_argument(
        "--passphrase",
        action="store_true",
        help="derive the key from a passphrase read from stdin, as MAVProxy's `signing setup`, QGroundControl "
        "and Mission Planner do (SHA-256 of it); default: 32 random bytes",
    )
    keygen.add_argument("--force", action="store_true", help="overwrite FILE if it exists (default: refuse)")
    keygen.set_defaults(func=_cmd_keygen)

    sw = sub.add_parser(
        "sweep", help="the paper's Fig. 6: coverage and turns over NU x H x seeds, to a CSV (resumable), table, plots"
    )
    sw.add_argument("--uavs", default="2,3,4,5", help="fleet sizes NU, comma-separated (default 2,3,4,5)")
    sw.add_argument("--horizon", default="3,5,7,9,11,13,15", help="plan steps H, comma-separated (default 3,5,...,15)")
    sw.add_argument("--runs", type=int, default=30, help="seeds 0..runs-1 per combination (default 30)")
    sw.add_argument(
        "--maps",
        nargs="+",
        default=["circle"],
        help="map names in maps/ or paths, comma- or space-separated (default circle)",
    )
    sw.add_argument("--stages", type=int, help=f"stages per run (default: the config's, {d_stages})")
    sw.add_argument("--config", help="YAML config every run starts from (default: the defaults)")
    sw.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        default="de",
        help="de (default, the paper's Fig. 6; overrides the config's) or exact (H <= 9 only)",
    )
    sw.add_argument(
        "--fitness", choices=FITNESSES, help=f"territory, guided or paper (default: the config's, {_DEFAULTS.fitness})"
    )
    sw.add_argument(
        "--out",
        required=True,
        help="CSV of one row per run, appended as each finishes; rerun with the same file to skip finished runs; required",
    )
    sw.add_argument(
        "--plot",
        metavar="PREFIX|DIR",
        help="write Fig. 6a/6b-style PNGs per map: PREFIX-<map>-coverage.png and -turns.png, or into DIR (default: none)",
    )
    add_engine_options(sw)
    sw.set_defaults(func=_cmd_sweep)

    rep = sub.add_parser("replay", help="summarise, plot, export, compare or recover MCAP logs recorded by serve")
    rep.add_argument("logs", nargs="+", metavar="LOG", help="a log; two logs to compare them; with --recover: IN OUT")
    rep.add_argument(
        "--plot", help="write a Fig. 8-10-style PNG (flown paths, searched area, coverage, turns) (default: none)"
    )
    rep.add_argument("--json", help="write the summary and the plot's figures as JSON (default: none)")
    rep.add_argument("--csv", metavar="DIR", help="write one CSV per MAVLink message type into DIR (default: none)")
    rep.add_argument(
        "--geojson", help="write flown tracks and planned paths as a GeoJSON FeatureCollection (default: none)"
    )
    rep.add_argument(
        "--tlog", help="write the recorded MAVLink frames as a tlog (mavlogdump, MAVExplorer) (default: none)"
    )
    rep.add_argument(
        "--export",
        metavar="DIR",
        help="write the missions sent to each vehicle, joined stage after stage, as uav{sysid}.plan, "
        "uav{sysid}.waypoints and one mission.kml into DIR, made if missing; no file is overwritten (default: none)",
    )
    rep.add_argument(
        "--at", type=int, metavar="STAGE", help="analyse the log up to the end of this stage (default: every stage)"
    )
    rep.add_argument(
        "--from-s", type=float, help="analyse from this many seconds after the log start (default: the start)"
    )
    rep.add_argument(
        "--to-s", type=float, help="analyse up to this many seconds after the log start (default: the end)"
    )
    rep.add_argument(
        "--recover",
        action="store_true",
        help="write a valid MCAP (OUT) from what can be read of IN (default: summarise)",
    )
    rep.set_defaults(func=_cmd_replay)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (PlannerError, MissionIoError, GeorefError) as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `planner ... | head`: the reader has gone, which is not an error
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
