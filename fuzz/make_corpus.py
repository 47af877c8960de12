"""Write the seeded corpus of every fuzz target to fuzz/corpus/ (not committed: rebuilt on demand).

    python fuzz/make_corpus.py [DIR]

frames: real frames (a mission upload and download between MissionClient transfers and
MissionServer, sim_vehicle telemetry, planner commands) and hostile datagrams made of them
(testing/hostile.py, seed 0); mission: the same frames, one conversation per file;
map: the repository's maps (PNG and YAML) and small PNGs of every mode; config: YAML configs.
"""

from __future__ import annotations

import hashlib
import io
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._common import CORPUS, ROOT  # noqa: E402


def _write(directory: Path, blobs) -> int:
    directory.mkdir(parents=True, exist_ok=True)
    n = 0
    for blob in blobs:
        (directory / hashlib.sha1(blob).hexdigest()[:16]).write_bytes(blob)
        n += 1
    return n


def frame_seeds() -> list[bytes]:
    from testing.hostile import conversation_frames, hostile_datagrams

    frames = conversation_frames()
    return frames + [d.data for d in hostile_datagrams(400, seed=0, frames=frames)]


def mission_seeds() -> list[bytes]:
    """Conversations as the mission target reads them: a mode byte 0 (raw frames) + frames."""
    from testing.hostile import conversation_frames, hostile_datagrams

    frames = conversation_frames()
    valid = [d.data for d in hostile_datagrams(200, seed=5, frames=frames, kinds=("absurd_valid",))]
    return [b"\x00" + b"".join(frames)] + [b"\x00" + b"".join(frames[:12]) + v for v in valid]


def map_seeds() -> list[bytes]:
    from PIL import Image

    seeds = []
    for path in sorted((ROOT / "maps").iterdir()):
        if path.suffix == ".png" and path.stat().st_size < 200_000:
            seeds.append(b"P" + path.read_bytes())
        elif path.suffix == ".yaml":
            seeds.append(b"Y" + path.read_bytes())
    for mode, size in (("L", (20, 10)), ("RGBA", (8, 8)), ("P", (16, 16)), ("1", (9, 7)), ("I;16", (5, 5))):
        out = io.BytesIO()
        Image.new(mode, size).save(out, format="PNG")
        seeds.append(b"P" + out.getvalue())
    return seeds


def config_seeds() -> list[bytes]:
    return [
        b"",
        b"n_uavs: 2\nstages: 3\n",
        b"optimizer: de\npopulation_size: 20\ngenerations: 10\nhorizon_steps: 12\n",
        b"speedup: 100.0\nupload_item_timeout_s: 0.2\nupload_verify: false\nlink_loss_rate: 0.1\n",
        b"margin_cells: 3\nw1: 0.6\nw2: 0.4\nw3: 1\nw4: 0\nseed: 7\nfitness: paper\n",
        b"{n_uavs: [1, 2], stages: {a: 1}, w1: .nan, w2: .inf}\n",
    ]


def write_corpus(root: Path = CORPUS) -> dict[str, int]:
    counts = {
        "frames": _write(root / "frames", frame_seeds()),
        "mission": _write(root / "mission", mission_seeds()),
        "map": _write(root / "map", map_seeds()),
        "config": _write(root / "config", config_seeds()),
    }
    return counts


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else CORPUS
    for name, n in write_corpus(target).items():
        print(f"{target / name}: {n} seeds")
