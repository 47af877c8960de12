"""`python -m benchmarks.replay LOG --times 3`: how long `planner replay` takes to summarise a
log (seconds per summary) and the process's peak resident memory (BENCHMARKS.md, "Replay")."""

from __future__ import annotations

import argparse
import resource
import sys
import time
from collections.abc import Sequence

from planner.replay.analysis import replay

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Seconds per replay summary of LOG, and the process's peak RSS."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.replay", description=main.__doc__)
    parser.add_argument("log")
    parser.add_argument("--times", type=int, default=3)
    args = parser.parse_args(argv)
    if args.times < 1:
        parser.error(f"--times {args.times}: at least 1")
    rss_before_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    seconds = []
    for _ in range(args.times):
        t0 = time.perf_counter()
        s = replay(args.log)
        seconds.append(time.perf_counter() - t0)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{args.log}: {s.messages_read} messages, {s.stage_numbers[-1] if s.stage_numbers else 0} stages, "
        f"{len(s.vehicles)} vehicles, coverage {100 * s.coverage:.2f} % (agrees with planner: {s.coverage_agrees})"
    )
    print(f"summary        {' '.join(f'{x:.2f}' for x in seconds)} s (best {min(seconds):.2f} s)")
    print(f"peak RSS       {peak_mb:.1f} MB (after imports, before the first summary: {rss_before_mb:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
