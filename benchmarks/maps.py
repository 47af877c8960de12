"""`python -m benchmarks.maps`: decode a big PNG with a grid size, in a fresh process each time,
and report wall time, peak RSS growth and tracemalloc's peak (BENCHMARKS.md "Big map files").

Without --map it writes the bench's own PNG into a temporary folder: a black ellipse on white,
1-bit, --size COLSxROWS pixels (default 20000x20000, 400 Mpx, a few hundred KB on disk).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from planner.errors import PlannerError

__all__ = ["main"]

_PROBE = """
import json, resource, sys, time, tracemalloc
from planner.core.maps import load_map
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
if sys.argv[3] == "1":
    tracemalloc.start()
t0 = time.perf_counter()
m = load_map(sys.argv[1], grid_size=tuple(int(v) for v in sys.argv[2].split("x")))
seconds = time.perf_counter() - t0
print(json.dumps({
    "seconds": seconds,
    "rss_growth_bytes": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024,
    "rss_peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    "traced_peak_bytes": tracemalloc.get_traced_memory()[1] if sys.argv[3] == "1" else None,
    "mission_cells": m.n_mission_cells,
}))
"""


def _size(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not COLSxROWS") from None
    return cols, rows


def _write_bench_png(path: Path, cols: int, rows: int) -> None:
    """A black ellipse on white, 1-bit, written a strip at a time (never the whole image)."""
    import struct
    import zlib

    import numpy as np

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    deflater = zlib.compressobj(9)
    x = (np.arange(cols) + 0.5 - cols / 2) / (0.4 * cols)
    with path.open("wb") as out:
        out.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", cols, rows, 1, 0, 0, 0, 0)))
        for r0 in range(0, rows, 256):
            y = (np.arange(r0, min(r0 + 256, rows)) + 0.5 - rows / 2) / (0.4 * rows)
            white = (x[None, :] ** 2 + y[:, None] ** 2) >= 1.0
            packed = np.packbits(white, axis=1)
            lines = np.concatenate([np.zeros((len(y), 1), dtype=np.uint8), packed], axis=1).tobytes()
            out.write(chunk(b"IDAT", deflater.compress(lines)))
        out.write(chunk(b"IDAT", deflater.flush()) + chunk(b"IEND", b""))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.maps", description=__doc__.splitlines()[0])
    p.add_argument("--map", help="a PNG to decode (default: the bench's own, written to a temporary folder)")
    p.add_argument("--size", type=_size, default=(20000, 20000), help="the bench PNG's COLSxROWS pixels")
    p.add_argument("--grid-size", type=_size, default=(2000, 2000), help="COLSxROWS cells (default 2000x2000)")
    p.add_argument("--repeat", type=int, default=3, help="fresh processes per figure (default 3)")
    args = p.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(args.map) if args.map else Path(tmp) / "bench-big.png"
            if not args.map:
                t0 = time.perf_counter()
                _write_bench_png(path, *args.size)
                print(
                    f"wrote {path.name}: {args.size[0]}x{args.size[1]} px, 1-bit, {path.stat().st_size:,} bytes, {time.perf_counter() - t0:.1f} s"
                )
            grid = f"{args.grid_size[0]}x{args.grid_size[1]}"
            print(f"decode {path.name} with --grid-size {grid}: {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}")
            for traced in ("0", "1"):
                for _ in range(args.repeat):
                    proc = subprocess.run(
                        [sys.executable, "-c", _PROBE, str(path), grid, traced], capture_output=True, text=True
                    )
                    if proc.returncode:
                        raise PlannerError(proc.stderr.strip().splitlines()[-1])
                    r = json.loads(proc.stdout)
                    traced_text = (
                        f", tracemalloc peak {r['traced_peak_bytes'] / 1e6:.1f} MB" if r["traced_peak_bytes"] else ""
                    )
                    print(
                        f"  {'with' if traced == '1' else 'without'} tracemalloc: {r['seconds']:.2f} s, peak RSS "
                        f"{r['rss_peak_bytes'] / 1e6:.0f} MB (+{r['rss_growth_bytes'] / 1e6:.0f} MB over the imports)"
                        f"{traced_text}, {r['mission_cells']:,} mission cells"
                    )
    except PlannerError as exc:
        print(f"benchmarks.maps: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
