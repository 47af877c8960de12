"""`python -m benchmarks.live`: what the live view (`planner serve --foxglove`) costs `planner serve`.

The same serve run (own vehicles, one seed) in one process: without the live view; with its
server and no client; with a Foxglove WebSocket client (another process) subscribed to every
channel and reading all; with a client that subscribes to every channel and then never reads.
Printed per run: the planner's CPU seconds (this process: serve's loop, recorder and the live
server's threads; vehicles and client are other processes), wall time, coverage, gaps, uploads,
the messages handed to the live view and the mean time a hand-over took, the messages the client
received, and the time the searched area's GeoJSON took per stage (logged with or without the
live view).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import machine, serve_bench_parser, serve_figures
from planner.catalogue import resolve_map
from planner.config import load_config
from planner.core.maps import load_map

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _client(port: int, read: bool, ready, received, received_bytes) -> None:
    """Child process: connect, subscribe to every channel as advertised; read all (or stop reading)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    subscriptions = 0
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
            ready.set()
            while True:
                frame = ws.recv()
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        subs = [
                            {"id": subscriptions + i + 1, "channelId": c["id"]} for i, c in enumerate(op["channels"])
                        ]
                        subscriptions += len(subs)
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    received.value += 1
                    received_bytes.value += len(frame)
                if not read and subscriptions:
                    time.sleep(3600)  # a stalled viewer: the parent terminates it
    except ConnectionClosed:
        pass


def _run(mission_map, cfg, *, live: str) -> dict:
    import planner.serve.report as report_module
    from planner.serve.daemon import Daemon

    geojson_s: list[float] = []
    build = report_module.searched_geojson

    def timed_searched(*args):
        t0 = time.perf_counter()
        try:
            return build(*args)
        finally:
            geojson_s.append(time.perf_counter() - t0)

    report_module.searched_geojson = timed_searched
    spawn = multiprocessing.get_context("spawn")  # no fork of a process with threads and sockets
    received, received_bytes, ready = spawn.Value("q", 0), spawn.Value("q", 0), spawn.Event()
    client = None
    publish_s = [0.0, 0]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            daemon = Daemon(
                mission_map,
                cfg,
                log_path=Path(tmp) / "live.mcap",
                keep_tracks=False,
                on_message=lambda text: None,
                foxglove_port=None if live == "off" else 0,
            )
            if daemon.live is not None:
                publish = daemon.live.publish

                def timed_publish(*args):
                    t0 = time.perf_counter()
                    publish(*args)
                    publish_s[0] += time.perf_counter() - t0
                    publish_s[1] += 1

                daemon.recorder._on_record = timed_publish  # the same subscriber, timed
            if live in ("client", "stalled client"):
                client = spawn.Process(
                    target=_client,
                    args=(daemon.live.port, live == "client", ready, received, received_bytes),
                    daemon=True,
                )
                client.start()
                if not ready.wait(30):
                    raise RuntimeError("the client did not connect")
            box: dict = {}
            worker = threading.Thread(target=lambda: box.update(result=daemon.run()))
            cpu0, wall0 = time.process_time(), time.monotonic()
            worker.start()
            worker.join()
            cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - wall0
    finally:
        report_module.searched_geojson = build
        if client is not None:
            client.join(5 if live == "client" else 0)
            if client.is_alive():
                client.terminate()
                client.join()
    r = box["result"]
    return {
        "live": live,
        **serve_figures(r, cpu_s, wall_s),
        "published": publish_s[1],
        "publish_us": 1e6 * publish_s[0] / publish_s[1] if publish_s[1] else None,
        "received": received.value,
        "received_kb": received_bytes.value / 1024,
        "searched_ms": 1000 * float(np.median(geojson_s)) if geojson_s else 0.0,
        "searched_max_ms": 1000 * float(np.max(geojson_s)) if geojson_s else 0.0,
    }


def main(argv: list[str] | None = None) -> int:
    p = serve_bench_parser("python -m benchmarks.live", __doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=1, help="runs of each kind, interleaved (default 1)")
    args = p.parse_args(argv)
    cfg = load_config(None, stages=args.stages, n_uavs=args.n_uavs, seed=args.seed)
    mission_map = load_map(resolve_map(args.map))
    print(
        f"serve with the live view: {machine()}; {time.strftime('%Y-%m-%d %H:%M')}; map {mission_map.source}, "
        f"{cfg.n_uavs} UAVs, {cfg.stages} stages, seed {cfg.seed}"
    )
    kinds = ("off", "server, no client", "client", "stalled client")
    rows = [_run(mission_map, cfg, live=kind) for _ in range(args.repeat) for kind in kinds]
    print(
        "| live view | planner CPU s | wall s | coverage | gaps median / max s | uploads (failed) "
        "| handed to the live view (mean us) | client received | searched-area GeoJSON median / max ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        handed = f"{row['published']} ({row['publish_us']:.1f})" if row["publish_us"] is not None else "-"
        got = f"{row['received']} ({row['received_kb']:.0f} KiB)" if row["live"] != "off" else "-"
        print(
            f"| {row['live']} | {row['cpu_s']:.2f} | {row['wall_s']:.1f} | {100 * row['coverage']:.2f} % | "
            f"{row['gap_median_s']:.1f} / {row['gap_max_s']:.1f} | {row['uploads']} ({row['failed']}) | {handed} | "
            f"{got} | {row['searched_ms']:.1f} / {row['searched_max_ms']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
