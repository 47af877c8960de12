"""Hostile MAVLink datagrams built from real frames, for tests/hostile and the fuzz/ targets.

Real frames: a mission upload and download run between the project's own `MissionClient`
transfers and `MissionServer` (packed by the codecs the Link and the vehicle use), the telemetry
`SimVehicle` builds (HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE, SYS_STATUS, MISSION_CURRENT,
AUTOPILOT_VERSION, HOME_POSITION) and the commands a planner sends; or frames captured from a
running vehicle (`hostile_datagrams(frames=...)`).

`hostile_datagrams(n, seed)` turns them into n datagrams, the kinds taken in turn (so the counts
per kind are fixed) and every random choice drawn from one `random.Random(seed)`:

- damaged (every one must be rejected): bit flips, truncation, a wrong length byte, a bad CRC,
  damaged MAVLink 1 frames, the signed flag set without a new CRC, random bytes, empty datagrams;
- valid frames (correct CRC) with absurd contents: MISSION_COUNT 65535 / 1001, MISSION_ITEM_INT
  and MISSION_ITEM with lat 91e7, lon 181e7, NaN / inf altitude and params, seqs never requested
  or out of order, MISSION_REQUEST_INT 65535, MISSION_SET_CURRENT 65535, SET_MESSAGE_INTERVAL with
  negative / NaN / inf intervals (and huge ones for ATTITUDE and unknown ids), REQUEST_MESSAGE and
  DO_SET_MISSION_CURRENT with NaN / inf / huge params, target sysid 0 and 255, source sysids 0,
  77, 255; signed frames with a garbage signature and a correct CRC; MAVLink 1 frames;
- unknown message ids (no CRC extra to check: delivered as UNKNOWN_<id> by design);
- several frames per datagram (valid ones among damaged ones);
- optionally (kind "own_sysid") valid frames claiming the vehicle's own sysid (positions far
  away, heartbeats), which the vehicle ignores and a planner must not believe from another address.

Valid frames that legitimately change a vehicle's mission or its position stream (MISSION_CLEAR_ALL,
MISSION_COUNT 0..1000, an in-range set-current, SET_MESSAGE_INTERVAL(GLOBAL_POSITION_INT) > 0)
are never built valid: unsigned MAVLink lets anyone send them, so they are not "hostile input",
and `changes_vehicle_state` lets a test check that no mutation produced one by chance.
"""

from __future__ import annotations

import math
import random
import struct
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from pymavlink.generator.mavcrc import x25crc

from mission_io.link import mavlink2, new_codec, parse_datagram
from mission_io.missions import MissionItem

__all__ = [
    "ATTACKER_SYSID",
    "DAMAGED_KINDS",
    "Datagram",
    "KINDS",
    "VALID_KINDS",
    "changes_vehicle_state",
    "conversation_frames",
    "hostile_datagrams",
    "reference_parse",
    "sample_mission",
]

ATTACKER_SYSID = 77
VEHICLE_SYSID = 1
GCS = (255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
MAX_ITEMS = 1000  # sim_vehicle's default --max-mission-items

DAMAGED_KINDS = (
    "bit_flip",
    "truncated",
    "wrong_length",
    "bad_crc",
    "mavlink1_damaged",
    "signed_bad_crc",
    "random_bytes",
    "empty",
)
VALID_KINDS = ("absurd_valid", "mavlink1", "signed_garbage_signature", "target_0_255", "unknown_msgid")
MIXED_KINDS = ("multi_frame",)
KINDS = DAMAGED_KINDS + VALID_KINDS + MIXED_KINDS
OWN_SYSID_KIND = "own_sysid"


@dataclass(frozen=True)
class Datagram:
    kind: str
    data: bytes


def sample_mission(lat_deg: float = 21.5, lon_deg: float = -158.0, n: int = 5) -> list[MissionItem]:
    items = [MissionItem.waypoint(i, lat_deg + 0.002 * i, lon_deg + 0.001 * i, 100.0) for i in range(n - 1)]
    items.append(MissionItem.loiter_unlimited(n - 1, lat_deg + 0.01, lon_deg, 100.0))
    return items


def _pack(msg: mavlink2.MAVLink_message, src: tuple[int, int], seq: int = 0, *, v1: bool = False) -> bytes:
    codec = new_codec(*src)
    codec.seq = seq
    return bytes(msg.pack(codec, force_mavlink1=v1))


def conversation_frames() -> list[bytes]:
    """Real frames: an upload and a download (client <-> server), vehicle telemetry, planner commands."""
    from mission_io.client import DownloadTransfer, TransferSettings, UploadTransfer
    from mission_io.server import MissionServer
    from sim_vehicle.vehicle import SimVehicle, VehicleConfig

    gcs_codec, veh_codec = new_codec(*GCS), new_codec(VEHICLE_SYSID, 1)
    rx_gcs, rx_veh = new_codec(0, 0), new_codec(0, 0)
    frames: list[bytes] = []

    def wire(msgs: Iterable[mavlink2.MAVLink_message], codec: mavlink2.MAVLink, rx: mavlink2.MAVLink) -> list:
        out = []
        for msg in msgs:
            raw = bytes(msg.pack(codec))
            codec.seq = (codec.seq + 1) % 256
            frames.append(raw)
            got, bad = parse_datagram(rx, raw)
            assert bad == 0 and len(got) == 1
            out.extend(got)
        return out

    server = MissionServer(VEHICLE_SYSID, 1)
    settings = TransferSettings(*GCS, VEHICLE_SYSID)
    for transfer in (UploadTransfer(sample_mission(), settings), DownloadTransfer(settings)):
        pending = wire(transfer.start(0.0), gcs_codec, rx_veh)
        while pending and not transfer.done:
            replies = wire([r for m in pending for r in server.handle(m, 0.0)], veh_codec, rx_gcs)
            pending = wire([r for m in replies for r in transfer.handle(m, 0.0)], gcs_codec, rx_veh)
        assert transfer.done and transfer.error is None, transfer.error
    vehicle = SimVehicle(VehicleConfig(sysid=VEHICLE_SYSID, port=0, lat_deg=21.5, lon_deg=-158.0))
    try:
        telemetry = [
            vehicle.heartbeat(),
            vehicle.global_position_int(),
            vehicle.attitude(),
            vehicle.sys_status(),
            vehicle.server.mission_current(),
            vehicle.autopilot_version(),
            vehicle.home_position(),
            vehicle.statustext("loitering at 21.500000,-158.000000 r=80m"),
            mavlink2.MAVLink_mission_item_reached_message(0),
        ]
    finally:
        vehicle.sock.close()
    wire(telemetry, veh_codec, rx_gcs)
    commands = [
        mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        _command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
        _command(mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, 2),
        mavlink2.MAVLink_mission_set_current_message(VEHICLE_SYSID, 1, 1),
        mavlink2.MAVLink_mission_clear_all_message(VEHICLE_SYSID, 1, 0),
    ]
    wire(commands, gcs_codec, rx_veh)
    return frames


def _command(command: int, p1: float = 0.0, p2: float = 0.0, target: int = VEHICLE_SYSID) -> mavlink2.MAVLink_message:
    return mavlink2.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)


# --- what must never get through valid -----------------------------------------------------------


def changes_vehicle_state(msg: mavlink2.MAVLink_message) -> bool:
    """A valid message that (legitimately, in unsigned MAVLink) changes a vehicle's mission, its
    current item or its position stream: the generator must never let one through."""
    kind = msg.get_type()
    if kind == "MISSION_CLEAR_ALL":
        return True
    if kind == "MISSION_COUNT":
        return msg.mission_type == 0 and msg.count <= MAX_ITEMS
    if kind == "MISSION_SET_CURRENT":
        return msg.seq < 1000
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        if msg.command in (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink2.MAV_CMD_MISSION_START):
            return math.isfinite(msg.param1) and -1 <= msg.param1 < 1000
        if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            p1, p2 = msg.param1, msg.param2
            return math.isfinite(p1) and int(p1) == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and 0 < p2 < math.inf
    return False


def reference_parse(datagrams: Sequence[Datagram]) -> tuple[list[mavlink2.MAVLink_message], int, Counter]:
    """(every valid message, bad frames, bad frames per kind) as `parse_datagram` counts them."""
    codec = new_codec(0, 0)
    good: list[mavlink2.MAVLink_message] = []
    bad_total = 0
    per_kind: Counter = Counter()
    for d in datagrams:
        msgs, bad = parse_datagram(codec, d.data)
        good.extend(msgs)
        bad_total += bad
        per_kind[d.kind] += bad
    return good, bad_total, per_kind


# --- mutations ----------------------------------------------------------------------------------


def _is_v2(frame: bytes) -> bool:
    return frame[0] == mavlink2.PROTOCOL_MARKER_V2


def _crc_span(frame: bytes) -> int:
    """Where the CRC starts (the signature, if any, follows it)."""
    if _is_v2(frame):
        return 10 + frame[1]
    return 6 + frame[1]


def _msgid(frame: bytes) -> int:
    if _is_v2(frame):
        return frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[5]


def _with_crc(frame: bytearray) -> bytes:
    """`frame` (a whole frame, signature included) with its CRC made right for its bytes."""
    end = _crc_span(bytes(frame))
    crc = x25crc(bytes(frame[1:end]))
    crc.accumulate(bytes([mavlink2.mavlink_map[_msgid(bytes(frame))].crc_extra]))
    frame[end : end + 2] = struct.pack("<H", crc.crc)
    return bytes(frame)


class _Mutator:
    def __init__(
        self, rng: random.Random, frames: Sequence[bytes], vehicle_sysid: int, spare_sysids: Sequence[int] = ()
    ) -> None:
        self.rng = rng
        self.frames = list(frames)
        self.v2 = [f for f in self.frames if _is_v2(f)]
        self.vehicle_sysid = vehicle_sysid
        # valid frames that change no state: kept whole inside multi-frame datagrams
        codec = new_codec(0, 0)
        self.harmless = []
        for f in self.frames:
            msgs, bad = parse_datagram(codec, f)
            if not bad and msgs and not changes_vehicle_state(msgs[0]) and msgs[0].get_srcSystem() not in spare_sysids:
                self.harmless.append(f)

    def frame(self) -> bytes:
        return self.rng.choice(self.frames)

    def make(self, kind: str) -> bytes:
        return getattr(self, kind)()

    # damaged
    def bit_flip(self) -> bytes:
        data = bytearray(self.frame())
        for i in self.rng.sample(range(len(data) * 8), self.rng.randint(1, 8)):  # distinct bits: none undone
            data[i // 8] ^= 1 << (i % 8)
        return bytes(data)

    def truncated(self) -> bytes:
        data = self.frame()
        return data[: self.rng.randrange(1, len(data))]

    def wrong_length(self) -> bytes:
        data = bytearray(self.frame())
        old = data[1]
        data[1] = self.rng.choice(
            [v for v in (0, 1, (old - 1) % 256, (old + 1) % 256, 255, self.rng.randrange(256)) if v != old] or [0]
        )
        return bytes(data)

    def bad_crc(self) -> bytes:
        data = bytearray(self.frame())
        end = _crc_span(bytes(data))
        data[end + self.rng.randrange(2)] ^= self.rng.randrange(1, 256)
        return bytes(data)

    def mavlink1_damaged(self) -> bytes:
        data = bytearray(self.mavlink1())
        i = self.rng.randrange(1, len(data))
        data[i] ^= 1 << self.rng.randrange(8)
        return bytes(data)

    def signed_bad_crc(self) -> bytes:
        data = bytearray(self.rng.choice(self.v2))
        data[2] |= mavlink2.MAVLINK_IFLAG_SIGNED
        return bytes(data) + self.rng.randbytes(13)

    def random_bytes(self) -> bytes:
        data = bytearray(self.rng.randbytes(self.rng.randint(1, 300)))
        if self.rng.random() < 0.5:
            data[0] = self.rng.choice((mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2))
        return bytes(data)

    def empty(self) -> bytes:
        return b"" if self.rng.random() < 0.5 else bytes([mavlink2.PROTOCOL_MARKER_V2])

    # valid, absurd
    def _src(self) -> tuple[int, int]:
        return self.rng.choice(((ATTACKER_SYSID, 1), (0, 0), (255, 0), GCS, (ATTACKER_SYSID, 190)))

    def _target(self) -> int:
        return self.rng.choice((0, 255, self.vehicle_sysid, ATTACKER_SYSID))

    def _absurd_message(self) -> mavlink2.MAVLink_message:
        rng = self.rng
        nan, inf = math.nan, math.inf
        weird = rng.choice((nan, inf, -inf, 1e30, -1e30, 3.4e38, -1.0, 0.0))
        t = self._target()
        seq = rng.choice((0, 1, 7, 999, 1000, 65535, rng.randrange(65536)))
        choice = rng.randrange(12)
        if choice == 0:
            return mavlink2.MAVLink_mission_count_message(t, 1, rng.choice((65535, MAX_ITEMS + 1, 40000)), 0)
        if choice == 1:
            return mavlink2.MAVLink_mission_count_message(t, 1, rng.randrange(65536), rng.choice((1, 2, 3, 255)))
        if choice in (2, 3):
            x = rng.choice((910_000_000, -910_000_000, 2**31 - 1, -(2**31), 0))
            y = rng.choice((1_810_000_000, -1_810_000_000, 2**31 - 1, 0))
            return mavlink2.MAVLink_mission_item_int_message(
                t, 1, seq, rng.choice((0, 3, 6, 255)), rng.choice((16, 17, 0, 65535)), rng.randrange(256),
                rng.randrange(256), weird, weird, weird, weird, x, y, rng.choice((nan, inf, -inf, 1e30)),
                rng.choice((0, 0, 1, 255)),
            )  # fmt: skip
        if choice == 4:
            return mavlink2.MAVLink_mission_item_message(
                t, 1, seq, 3, 16, 0, 1, weird, weird, weird, weird,
                rng.choice((nan, inf, 91.0, 1e30)), rng.choice((nan, -inf, 181.0)), rng.choice((nan, inf)), 0,
            )  # fmt: skip
        if choice == 5:
            return mavlink2.MAVLink_mission_request_int_message(t, 1, rng.choice((65535, 1000, 5000)), 0)
        if choice == 6:
            return mavlink2.MAVLink_mission_set_current_message(t, 1, rng.choice((65535, 1000, 40000)))
        if choice == 7:
            msg_id = rng.choice((mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_ATTITUDE))
            return _command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, rng.choice((-1.0, -1e9, nan, inf, -inf)), t)
        if choice == 8:
            msg_id = rng.choice((mavlink2.MAVLINK_MSG_ID_ATTITUDE, 0xFFFFFF, -5, 1e30, nan, inf))
            return _command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, rng.choice((1e30, 3.4e38, 2**31, 1e9)), t)
        if choice == 9:
            return _command(mavlink2.MAV_CMD_REQUEST_MESSAGE, rng.choice((nan, inf, -inf, 1e30, -1, 16777215)), 0, t)
        if choice == 10:
            command = rng.choice((mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink2.MAV_CMD_MISSION_START))
            return _command(command, rng.choice((nan, inf, -inf, 1e30, -1e30, -5.0, 65535.0)), 0, t)
        return mavlink2.MAVLink_mission_ack_message(t, 1, rng.choice((0, 1, 15, 255)), rng.choice((0, 1, 255)))

    def absurd_valid(self) -> bytes:
        return _pack(self._absurd_message(), self._src(), self.rng.randrange(256))

    def target_0_255(self) -> bytes:
        rng = self.rng
        t = rng.choice((0, 255))
        msg = rng.choice(
            (
                mavlink2.MAVLink_mission_request_list_message(t, 0, 0),
                mavlink2.MAVLink_mission_request_int_message(t, 0, rng.randrange(65536), 0),
                mavlink2.MAVLink_mission_ack_message(t, 0, rng.randrange(256), 0),
                _command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, t),
                _command(rng.randrange(65536), rng.random(), 0, t),
            )
        )
        if changes_vehicle_state(msg):
            msg = mavlink2.MAVLink_mission_request_list_message(t, 0, 0)
        return _pack(msg, self._src(), rng.randrange(256))

    def mavlink1(self) -> bytes:
        rng = self.rng
        msg = rng.choice(
            (
                mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                mavlink2.MAVLink_mission_request_list_message(self._target(), 0, 0),
                mavlink2.MAVLink_mission_count_message(self._target(), 0, 65535, 0),
                mavlink2.MAVLink_mission_item_int_message(
                    self._target(), 1, rng.randrange(65536), 3, 16, 0, 1, 0, 0, 0, 0, 910_000_000, 0, math.nan, 0
                ),
                _command(mavlink2.MAV_CMD_REQUEST_MESSAGE, math.nan, 0, self._target()),
            )
        )
        return _pack(msg, self._src(), rng.randrange(256), v1=True)

    def signed_garbage_signature(self) -> bytes:
        data = bytearray(self.rng.choice([f for f in self.harmless if _is_v2(f)]))
        data[2] |= mavlink2.MAVLINK_IFLAG_SIGNED
        return _with_crc(data + bytearray(self.rng.randbytes(13)))

    def unknown_msgid(self) -> bytes:
        rng = self.rng
        msgid = rng.choice([i for i in (12345, 0xFFFFFF, 60000, 5000, 42999, 299) if i not in mavlink2.mavlink_map])
        payload = rng.randbytes(rng.randint(0, 255))
        sysid, compid = self._src()
        header = struct.pack(
            "<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256), sysid, compid, msgid & 0xFFFF, msgid >> 16
        )
        return header + payload + rng.randbytes(2)

    def multi_frame(self) -> bytes:
        parts = []
        for _ in range(self.rng.randint(2, 6)):
            pick = self.rng.random()
            if pick < 0.35:
                parts.append(self.rng.choice(self.harmless))
            elif pick < 0.55:
                parts.append(self.absurd_valid())
            else:
                parts.append(self.make(self.rng.choice(("bit_flip", "truncated", "wrong_length", "bad_crc"))))
        return b"".join(parts)

    def own_sysid(self) -> bytes:
        """Valid frames claiming the vehicle's sysid: positions far away (and 91e7), heartbeats."""
        rng = self.rng
        if rng.random() < 0.8:
            lat = rng.choice((910_000_000, -910_000_000, rng.randrange(-900_000_000, 900_000_000)))
            lon = rng.randrange(-1_800_000_000, 1_800_000_000)
            msg = mavlink2.MAVLink_global_position_int_message(
                rng.randrange(2**32), lat, lon, rng.randrange(-(2**31), 2**31), 0, 0, 0, 0, rng.randrange(65536)
            )
        else:
            msg = mavlink2.MAVLink_heartbeat_message(1, 8, 0, 0, 4, 3)
        return _pack(msg, (self.vehicle_sysid, 1), rng.randrange(256))


def hostile_datagrams(
    n: int = 10_000,
    seed: int = 0,
    *,
    frames: Sequence[bytes] | None = None,
    kinds: Sequence[str] = KINDS,
    vehicle_sysid: int = VEHICLE_SYSID,
    spare_sysids: Sequence[int] = (),
) -> list[Datagram]:
    """n datagrams, kinds in turn (n // len(kinds) of each, the first n % len(kinds) one more).

    `spare_sysids`: no valid frame claims these sysids (real frames of theirs are only used
    damaged), for a receiver that cannot tell a forged frame of them from theirs (serve's links)."""
    rng = random.Random(seed)
    frames = frames if frames is not None else conversation_frames()
    mutator = _Mutator(rng, frames, vehicle_sysid, spare_sysids)
    return [Datagram(kinds[i % len(kinds)], mutator.make(kinds[i % len(kinds)])) for i in range(n)]
