"""DECSMU's modes beside the boustrophedon and greedy baselines and the lower bound: coverage after
the budget, stages to 95 and 99 % (the runs and options of benchmarks.efficiency).

    python -m benchmarks.baselines [--maps ...] [--budget 100] [--extend 200] [--jobs N] [--out FILE] [--config FILE]
"""

from __future__ import annotations

import sys

from benchmarks.common import bench_main
from benchmarks.efficiency import baselines_main, build_parser

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    return bench_main(build_parser("python -m benchmarks.baselines", "bench-baselines.md"), baselines_main, argv)


if __name__ == "__main__":
    sys.exit(main())
