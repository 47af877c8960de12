"""Fuzz the MAVLink frame parsers: mission_io.link.parse_datagram (one UDP datagram) and the TCP
stream parser (_StreamParser, the same bytes fed in pieces). Neither may raise, parse_datagram
leaves no state behind, and the stream parser holds at most one partial frame.

    pip install -e '.[fuzz]'
    python fuzz/fuzz_frames.py -atheris_runs=100000        # corpus: fuzz/corpus/frames (seeded)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._common import main  # noqa: E402

MAX_FRAME = 280  # MAVLink 2: 10 header + 255 payload + 2 CRC + 13 signature


def load():
    from mission_io.link import _StreamParser, new_codec, parse_datagram

    codec = new_codec(0, 0)

    def one_input(data: bytes) -> None:
        good, bad = parse_datagram(codec, data)
        assert bad >= 0 and codec.buf_len() == 0, "parse_datagram left bytes in the codec"
        parser = _StreamParser()
        step = 1 + (data[0] % 64 if data else 0)
        for i in range(0, len(data), step):
            parser.feed(data[i : i + step])
        assert len(parser.codec.buf) <= MAX_FRAME + step, f"stream parser holds {len(parser.codec.buf)} bytes"

    return one_input


if __name__ == "__main__":
    main("frames", load, include=("pymavlink",))
