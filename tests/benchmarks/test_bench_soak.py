"""`python -m benchmarks.soak`: the memory soak of serve (RSS samples, structure sizes, tracemalloc)."""

import os
import sys
from array import array
from dataclasses import dataclass, field

import numpy as np
import pytest

from benchmarks import soak
from benchmarks.common import deep_sizeof, rss_bytes
from planner.catalogue import DEFAULT_MAPS


def test_rss_of_this_process_and_of_a_process_that_is_gone():
    assert rss_bytes() > 10 * 2**20  # a Python with numpy is well over 10 MB
    assert rss_bytes(os.getpid()) > 0
    assert rss_bytes(2**22 + 12345) == 0  # beyond pid_max: no such process


@dataclass
class _Record:
    values: list[float] = field(default_factory=list)
    track: array = field(default_factory=lambda: array("d"))


def test_deep_sizeof_follows_containers_dataclasses_and_counts_shared_objects_once():
    empty = deep_sizeof([])
    cells = [(c, c + 1) for c in range(1000)]
    size = deep_sizeof(cells)
    # each 2-tuple is ~56 bytes plus its slot in the list; small ints are shared but counted once
    assert 56 * 1000 < size - empty < 120 * 1000
    assert deep_sizeof([cells, cells]) < size + 200  # the same list twice is counted once

    r = _Record()
    before = deep_sizeof(r)
    r.track.extend(range(10_000))
    r.values.extend(float(i) for i in range(1000))
    grown = deep_sizeof(r) - before
    assert 80_000 + 32_000 <= grown < 80_000 + 50_000  # 8 B per double in the array, ~40 B per float in the list
    arr = np.zeros(100_000)
    assert deep_sizeof(arr) >= arr.nbytes


def test_deep_sizeof_does_not_materialise_instance_dicts():
    """Measuring must not grow what it measures: Python 3.11+ keeps attributes inline until __dict__ is read."""
    import gc
    from tracemalloc import get_traced_memory, start, stop

    deep_sizeof([_Record() for _ in range(2000)])  # fills the interpreter's tuple free lists first
    records = [_Record() for _ in range(2000)]
    gc.collect()
    start()
    deep_sizeof(records)
    held = get_traced_memory()[0]
    stop()
    assert held < 20_000  # a materialised dict per record would be 2000 x 64 B or more


def test_parser_and_bad_arguments(capsys):
    args = soak.build_parser().parse_args([])
    assert (args.map, args.stages, args.every, args.warmup, args.tracemalloc) == ("circle", 1000, 50, 100, False)
    assert soak.main(["--stages", "10", "--warmup", "10"]) == 2
    assert "warmup" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        soak.build_parser().parse_args(["--serve-soak"])  # the benchmark is the module: no flag


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmRSS from /proc")
def test_short_soak_prints_the_tables_and_every_structure(tmp_path, capsys):
    out = tmp_path / "soak.json"
    code = soak.main(
        ["--stages", "4", "--uavs", "2", "--every", "2", "--warmup", "2", "--json", str(out)]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "finished 4 of 4 stages" in text
    assert "| stage | wall s | planner RSS MB |" in text
    assert "RSS growth stage 2 -> 4" in text
    for name in ("mcap Writer chunk indexes", "scheduler tracks", "uplinks sent_paths", "scheduler.upload_latency_s"):
        assert name in text
    import json

    samples = json.loads(out.read_text())["samples"]
    assert [s["stage"] for s in samples] == [2, 4]
    assert all(s["rss"] > 0 for s in samples)
    assert samples[-1]["structures"]["scheduler.stages (StageRecord)"][0] == 4


def test_soak_main_takes_a_namespace_of_maps(capsys):
    """A Namespace with a list of maps and no map (a caller's own options) soaks the first."""
    import argparse

    args = argparse.Namespace(
        config=None, maps=list(DEFAULT_MAPS), serve_soak=True, stages=2, every=1, warmup=1, tracemalloc=False
    )
    assert soak.soak_main(args) == 0
    text = capsys.readouterr().out
    assert "maps/circle.yaml, 4 UAVs, 2 stages" in text and "finished 2 of 2 stages" in text
