"""Fuzz the vehicle's mission item path: MissionServer.handle (mission_io/server.py) with decoded
frames, and its timers (poll). Two input modes (first byte even / odd):

- raw: the rest is datagrams of frames (real conversations in the corpus), decoded by
  parse_datagram as the vehicle does, each message handled;
- built: the rest drives a byte reader that picks mission messages (MISSION_COUNT, MISSION_ITEM_INT,
  MISSION_ITEM, MISSION_REQUEST*, MISSION_ACK, MISSION_CLEAR_ALL, MISSION_SET_CURRENT), fills every
  field (NaN, inf, extremes), picks the source (mostly the ground station 255/190), packs the frame
  with a real CRC and decodes it again, so the server always gets a decoded, valid frame.

Nothing may raise; the active mission only ever holds items the server accepts.

    python fuzz/fuzz_mission.py -atheris_runs=100000        # corpus: fuzz/corpus/mission
"""

from __future__ import annotations

import math
import struct
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._common import main  # noqa: E402
from mission_io.recorder import INTEGER_RANGES  # noqa: E402

KINDS = (
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
)
_SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45, 91.0, 181.0)


class _Bytes:
    """A deterministic reader of fuzz bytes (atheris's FuzzedDataProvider, without atheris)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def left(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int) -> bytes:
        out = self.data[self.pos : self.pos + n].ljust(n, b"\0")
        self.pos += n
        return out

    def byte(self) -> int:
        return self.take(1)[0]

    def int_in(self, lo: int, hi: int) -> int:
        span = hi - lo + 1
        width = max(1, (span.bit_length() + 7) // 8)
        return lo + int.from_bytes(self.take(width), "little") % span

    def float32(self) -> float:
        pick = self.byte()
        if pick < 64:
            return _SPECIAL_FLOATS[pick % len(_SPECIAL_FLOATS)]
        return struct.unpack("<f", self.take(4))[0]


def load():
    from mission_io.link import mavlink2, new_codec, parse_datagram
    from mission_io.protocol import ACCEPTED_COMMANDS, ACCEPTED_FRAMES
    from mission_io.server import MissionServer

    classes = {cls.msgname: cls for cls in mavlink2.mavlink_map.values() if getattr(cls, "msgname", "") in KINDS}
    rx = new_codec(0, 0)
    sources = ((255, 190), (255, 190), (255, 190), (77, 1), (1, 1), (0, 0))

    def build(reader: _Bytes):
        cls = classes[KINDS[reader.byte() % len(KINDS)]]
        args = []
        for name, kind in zip(cls.fieldnames, cls.fieldtypes):
            if kind in ("float", "double"):
                args.append(reader.float32())
            elif name in ("target_system", "target_component"):
                args.append((0, 1, 1, 1, 255, 77)[reader.byte() % 6])
            elif name == "seq" or name == "count":
                args.append(reader.int_in(0, 8) if reader.byte() < 200 else reader.int_in(0, 65535))
            else:
                lo, hi = INTEGER_RANGES.get(kind, (0, 255))
                args.append(reader.int_in(lo, hi) if reader.byte() >= 128 else reader.int_in(0, 20))
        codec = new_codec(*sources[reader.byte() % len(sources)])
        raw = bytes(cls(*args).pack(codec))
        decoded, bad = parse_datagram(rx, raw)
        assert bad == 0 and len(decoded) == 1, "a packed frame did not decode"
        return decoded[0]

    def one_input(data: bytes) -> None:
        if not data:
            return
        server = MissionServer(1, 1, max_items=16)
        now = 0.0
        if data[0] % 2 == 0:
            msgs = parse_datagram(rx, data[1:])[0]
        else:
            reader, msgs = _Bytes(data[1:]), []
            while reader.left() > 0 and len(msgs) < 64:
                msgs.append(build(reader))
        for msg in msgs:
            now += 0.4
            server.handle(msg, now)
            server.poll(now)
        for item in server.items:
            assert item.frame in ACCEPTED_FRAMES and item.command in ACCEPTED_COMMANDS, item
            assert abs(item.x) <= 900_000_000 and abs(item.y) <= 1_800_000_000 and math.isfinite(item.z), item
        assert server.current_seq <= max(len(server.items), 0) or not server.items

    return one_input


if __name__ == "__main__":
    main("mission", load, include=("pymavlink",))
