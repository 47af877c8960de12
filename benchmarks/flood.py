"""`python -m benchmarks.flood`: what a flood at the planner's vehicle links costs `planner serve`.

The same serve run (own vehicles, one seed) twice or more in one process: clean, then while
another process sends datagrams as fast as it can (or at --rate-hz) to every vehicle link of the
planner: forged GLOBAL_POSITION_INT claiming the vehicles' sysids (valid frames, from a foreign
address) and junk (random bytes, truncated and bit-flipped frames). Printed per run: the
planner's CPU seconds (this process: serve's loop and recorder; the vehicles are other
processes), wall time, coverage, gaps, uploads, and the frames its links refused. With
--signing-key the fleet signs, and the forged frames are refused as unsigned too.
"""

from __future__ import annotations

import multiprocessing
import os
import random
import socket
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.common import machine, serve_bench_parser, serve_figures
from decsmu_base.text import plural
from mission_io.link import mavlink2
from planner.catalogue import resolve_map
from planner.config import load_config
from planner.core.maps import load_map


def _flood(ports: list[tuple[str, int]], rate_hz: float, seconds: float, seed: int, sent) -> None:
    """Child process: send forged and junk datagrams to `ports` for `seconds`; report the count."""
    rng = random.Random(seed)
    codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    forged = []
    for sysid in range(1, 9):
        codec.srcSystem = sysid
        forged.append(bytes(mavlink2.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0).pack(codec)))
    junk = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))) for _ in range(64)]
    for frame in forged[:4]:
        flipped = bytearray(frame)
        flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
        junk += [bytes(flipped), frame[: len(frame) // 2]]
    pool = forged + junk
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    count, start = 0, time.monotonic()
    end = start + seconds
    while (now := time.monotonic()) < end:
        if rate_hz > 0 and count >= (now - start) * rate_hz:
            time.sleep(0.001)
            continue
        raw = pool[count % len(pool)]
        for port in ports:
            try:
                sock.sendto(raw, port)
            except OSError:
                pass
        count += 1
    sent.value = count * len(ports)


def _run(mission_map, cfg, *, flood_rate_hz: float | None, signing_key: str | None, seed: int) -> dict:
    from planner.serve.daemon import Daemon

    with tempfile.TemporaryDirectory() as tmp:
        daemon = Daemon(
            mission_map,
            cfg,
            log_path=Path(tmp) / "flood.mcap",
            signing_key=signing_key,
            keep_tracks=False,
            on_message=lambda text: None,
        )
        box: dict = {}
        worker = threading.Thread(target=lambda: box.update(result=daemon.run()))
        cpu0, wall0 = time.process_time(), time.monotonic()
        worker.start()
        spawn = multiprocessing.get_context("spawn")  # no fork of a process with threads and sockets
        sent = spawn.Value("q", 0)
        flooder = None
        if flood_rate_hz is not None:
            while daemon.scheduler is None and worker.is_alive():
                time.sleep(0.005)
            ports = [v.link.local_address for v in daemon.fleet.vehicles if v.link.local_address]
            flooder = spawn.Process(target=_flood, args=(ports, flood_rate_hz, 3600.0, seed, sent), daemon=True)
            flooder.start()
        worker.join()
        if flooder is not None:
            flooder.terminate()  # SIGTERM: its count is lost; the refusals below are what arrived
            flooder.join()
        cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - wall0
    r = box["result"]
    return {
        "flood": "none" if flood_rate_hz is None else ("max" if flood_rate_hz == 0 else f"{flood_rate_hz:g}/s"),
        **serve_figures(r, cpu_s, wall_s),
        "rejected": dict(r.frames_rejected),
        "sent": sent.value,
    }


def main(argv: list[str] | None = None) -> int:
    p = serve_bench_parser("python -m benchmarks.flood", __doc__.split("\n\n")[0])
    p.add_argument(
        "--rates-hz",
        default="0",
        help="flood rates to try, datagrams/s per planner port, comma-separated; 0 = as fast as one process can "
        "(default 0)",
    )
    p.add_argument("--signing-key", help="fly signed with this key file (planner keygen FILE)")
    args = p.parse_args(argv)
    cfg = load_config(None, stages=args.stages, n_uavs=args.n_uavs, seed=args.seed)
    mission_map = load_map(resolve_map(args.map))
    rates = [float(x) for x in args.rates_hz.split(",") if x.strip()]
    print(
        f"serve under flood: {machine()}; {time.strftime('%Y-%m-%d %H:%M')}; map {mission_map.source}, "
        f"{plural(cfg.n_uavs, 'UAV')}, {plural(cfg.stages, 'stage')}, seed {cfg.seed}, signing {'on' if args.signing_key else 'off'}"
    )
    rows = [_run(mission_map, cfg, flood_rate_hz=None, signing_key=args.signing_key, seed=1)]
    rows += [_run(mission_map, cfg, flood_rate_hz=r, signing_key=args.signing_key, seed=1) for r in rates]
    print(
        "| flood | planner CPU s | wall s | CPU share | coverage | gaps median / max s | uploads (failed) | refused |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        refused = ", ".join(f"{n} {why}" for why, n in sorted(row["rejected"].items())) or "0"
        print(
            f"| {row['flood']} | {row['cpu_s']:.2f} | {row['wall_s']:.1f} | {100 * row['cpu_s'] / row['wall_s']:.0f} % | "
            f"{100 * row['coverage']:.2f} % | {row['gap_median_s']:.1f} / {row['gap_max_s']:.1f} | "
            f"{row['uploads']} ({row['failed']}) | {refused} |"
        )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
