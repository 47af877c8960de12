"""Fuzz the config loader (planner/config.py load_config): only ConfigError / PlannerError with a
one-line message may come out, whatever the file holds.

    python fuzz/fuzz_config.py -atheris_runs=100000        # corpus: fuzz/corpus/config
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._common import main, one_line  # noqa: E402


def load():
    from planner.config import load_config
    from planner.errors import PlannerError

    path = Path(tempfile.mkdtemp(prefix="fuzz-config-")) / "config.yaml"

    def one_input(data: bytes) -> None:
        path.write_bytes(data)
        try:
            load_config(path)
        except Exception as exc:  # noqa: BLE001 - which type it is, is the test
            one_line(exc, PlannerError)

    return one_input


if __name__ == "__main__":
    main("config", load, include=("yaml",))
