"""Fuzz the map loader (planner/core/maps.py load_map): only MapError / PlannerError with a one-line
message may come out. The first byte says what the rest is: b"P" a PNG, b"Y" a shape-map YAML,
anything else a PNG and its georeference sidecar YAML, split at the first b"\\0YAML\\0".

    python fuzz/fuzz_map.py -atheris_runs=100000 -rss_limit_mb=2048   # corpus: fuzz/corpus/map
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._common import main, one_line  # noqa: E402


def load():
    from planner.core.maps import load_map
    from planner.errors import PlannerError

    tmp = Path(tempfile.mkdtemp(prefix="fuzz-map-"))
    png, shape = tmp / "map.png", tmp / "shape.yaml"

    def one_input(data: bytes) -> None:
        kind, rest = data[:1], data[1:]
        png.with_suffix(".yaml").unlink(missing_ok=True)
        if kind == b"Y":
            shape.write_bytes(rest)
            path = shape
        else:
            image, _, sidecar = rest.partition(b"\0YAML\0")
            png.write_bytes(image)
            if kind != b"P":
                png.with_suffix(".yaml").write_bytes(sidecar)
            path = png
        try:
            load_map(path)
        except Exception as exc:  # noqa: BLE001 - which type it is, is the test
            one_line(exc, PlannerError)

    return one_input


if __name__ == "__main__":
    main("map", load, include=("PIL", "yaml", "shapely"))
