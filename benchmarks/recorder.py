"""Measure the recorder's throughput: ``python -m benchmarks.recorder [--messages N]``.

Records a realistic mix of real MAVLink 2 frames (GLOBAL_POSITION_INT, ATTITUDE, HEARTBEAT,
MISSION_ITEM_INT from several vehicles, packed and parsed by pymavlink as the daemon receives
them), prints messages/s and the file size, then reads the file back with ``iter_log`` and
checks the counts per topic.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mission_io.logs import scan_log
from mission_io.recorder import DEFAULT_CHUNK_SIZE_BYTES, Recorder

_POOL_SIZE = 4000
_VEHICLES = 4


def message_pool(size: int = _POOL_SIZE, vehicles: int = _VEHICLES, seed: int = 1) -> list[mavlink2.MAVLink_message]:
    """Parsed messages as a receiver gets them: 40% position, 40% attitude, 10% heartbeat, 10% mission items."""
    rng = random.Random(seed)
    senders = [mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1) for sysid in range(1, vehicles + 1)]
    parser = mavlink2.MAVLink(None)
    pool = []
    for i in range(size):
        sender = senders[i % vehicles]
        kind = rng.random()
        if kind < 0.4:
            msg = mavlink2.MAVLink_global_position_int_message(
                i * 100,
                473977000 + rng.randrange(100000),
                85456000 + rng.randrange(100000),
                120000,
                100000,
                1500,
                -300,
                10,
                rng.randrange(36000),
            )
        elif kind < 0.8:
            msg = mavlink2.MAVLink_attitude_message(
                i * 100,
                rng.uniform(-0.5, 0.5),
                rng.uniform(-0.3, 0.3),
                rng.uniform(-math.pi, math.pi),
                0.01,
                0.02,
                0.03,
            )
        elif kind < 0.9:
            msg = mavlink2.MAVLink_heartbeat_message(1, 3, 0x59, 10, 4, 3)
        else:
            msg = mavlink2.MAVLink_mission_item_int_message(
                0,
                0,
                i % 50,
                6,
                16,
                0,
                1,
                0.0,
                5.0,
                0.0,
                math.nan,
                473977000 + rng.randrange(100000),
                85456000 + rng.randrange(100000),
                100.0,
                0,
            )
        frame = msg.pack(sender)
        pool.append(parser.decode(bytearray(frame)))
    return pool


def run(messages: int, path: Path, compression: str, chunk_size_bytes: int) -> bool:
    pool = message_pool()
    directions = ("rx", "tx")
    start_ns = time.time_ns()
    t0 = time.perf_counter()
    with Recorder(path, compression=compression, chunk_size_bytes=chunk_size_bytes) as recorder:
        for i in range(messages):
            recorder.record_mavlink(
                pool[i % _POOL_SIZE], direction=directions[i & 1], link="vehicle1", log_time_ns=start_ns + i * 50_000
            )
        written = recorder.counts
    elapsed = time.perf_counter() - t0
    size = path.stat().st_size
    print(
        f"recorded {messages} messages in {elapsed:.2f} s: {messages / elapsed:,.0f} messages/s "
        f"({compression}, chunks of {chunk_size_bytes // 1024} KiB)"
    )
    print(f"file {path}: {size / 1e6:.1f} MB, {size / messages:.0f} bytes/message")

    t0 = time.perf_counter()
    scan = scan_log(path)
    elapsed = time.perf_counter() - t0
    print(f"read back {scan.message_count} messages in {elapsed:.2f} s: {scan.message_count / elapsed:,.0f} messages/s")
    ok = scan.complete and scan.counts == written
    print("counts per topic match" if ok else f"MISMATCH: complete={scan.complete} damage={scan.damage}")
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recorder", description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=200_000)
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    parser.add_argument("--chunk-size-kib", type=int, default=DEFAULT_CHUNK_SIZE_BYTES // 1024)
    parser.add_argument("--out", type=Path, help="keep the recording here (default: a temporary file)")
    args = parser.parse_args(argv)
    if args.out is not None:
        ok = run(args.messages, args.out, args.compression, args.chunk_size_kib * 1024)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            ok = run(args.messages, Path(tmp) / "bench.mcap", args.compression, args.chunk_size_kib * 1024)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
