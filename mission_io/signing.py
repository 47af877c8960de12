"""MAVLink 2 message signing, as https://mavlink.io/en/guide/message_signing.html defines it.

A signed frame carries 13 more bytes: link id (1), timestamp (6, little-endian, 10 us units since
2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(secret key + the frame up to and including
the timestamp). The header's incompatibility flag 0x01 says it is signed.

`Signing` is the signing state of one process (one key, one timestamp clock, for all its links):

- Sending: `stamp(codec, link_id)` before a codec packs a frame makes pymavlink sign it with the
  next timestamp, max(the clock, the last timestamp used + 1, the newest accepted one).
- Receiving: `check(msg)` -> None (accepted) or why not: ``unsigned`` (no signature, MAVLink 1
  included), ``bad signature`` (not made with our key), ``replayed`` (a timestamp not newer than the
  last accepted one of its stream (link id, sysid, compid), or a new stream more than a minute
  behind our clock). The signature is checked before the timestamp moves a stream on, so a
  forged frame cannot advance a stream and lock its real sender out (pymavlink 2.4's own check
  does it the other way round; this module does not use it). Frames of message ids outside the
  dialect are checked the same way (pymavlink lets them through unchecked).
- Across restarts: the state file (`state_path`, JSON, mode 0600) keeps the timestamp and every
  stream's last accepted timestamp; it is written at most every `SAVE_PERIOD_S` (the spec asks
  for at least once a minute) and on `save()`. On start the clock is max(now, stored + 1), and a
  replay of a frame recorded before the restart is refused as stale. A state file that cannot be
  read or written is not fatal: the wall clock alone still gives increasing timestamps, and the
  caller is told once (`warnings`).

Key file format (`load_key`, `write_key`, `planner keygen FILE`): one line of 64 hex digits (the
32-byte secret key), optionally followed by a newline; lines starting with ``#`` are comments.
The file must not be readable by group or others (mode 0600, as ssh insists for its keys). A
passphrase gives the key MAVProxy (``signing setup PASSPHRASE``), QGroundControl and Mission
Planner derive from it: SHA-256 of its UTF-8 bytes (`key_from_passphrase`).

The key is secret: nothing here prints or logs it; SETUP_SIGNING frames (which carry a key) must
not be recorded either (mission_io.recorder redacts them).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
import time
from collections.abc import Callable
from pathlib import Path

from decsmu_base.signals import held
from mission_io.errors import MissionIoError

__all__ = [
    "KEY_BYTES",
    "REJECT_REASONS",
    "Signing",
    "SigningError",
    "key_from_passphrase",
    "load_key",
    "timestamp_now",
    "write_key",
]

KEY_BYTES = 32
EPOCH_2015_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamp's epoch
TICKS_PER_S = 100_000  # the timestamp's unit is 10 us
NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S  # a new stream may lag our clock by a minute (the spec)
SAVE_PERIOD_S = 10.0
SIGNATURE_BYTES = 13
MAX_STREAMS = 4096  # streams remembered; the oldest are forgotten beyond (a new one must be within a minute)
_IFLAG_SIGNED = 0x01
_V2_MARKER = 0xFD
REJECT_REASONS = ("unsigned", "bad signature", "replayed")


class SigningError(MissionIoError):
    """A key file that cannot be read, written or used."""


def timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """The signing timestamp of this moment: 10 us units since 2015-01-01 UTC."""
    return int(max(0.0, clock() - EPOCH_2015_S) * TICKS_PER_S)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup``, QGC and Mission Planner make of a passphrase."""
    if not passphrase:
        raise SigningError("the passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in a key file (format: see the module docstring); SigningError says what is wrong."""
    path = Path(path)
    try:
        info = path.stat()
        if stat.S_ISDIR(info.st_mode):
            raise SigningError(f"signing key {path} is a directory, not a key file")
        if info.st_mode & 0o077:
            raise SigningError(
                f"signing key {path} can be read by others (mode {stat.S_IMODE(info.st_mode):04o}): chmod 600 {path}"
            )
        text = path.read_text(encoding="ascii")
    except SigningError:
        raise
    except UnicodeDecodeError:
        raise SigningError(
            f"signing key {path} is not text: expected 64 hex digits (planner keygen writes one)"
        ) from None
    except OSError as exc:
        raise SigningError(f"cannot read signing key {path}: {exc.strerror or exc}") from None
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if len(lines) != 1 or len(lines[0]) != 2 * KEY_BYTES:
        raise SigningError(f"signing key {path}: expected one line of {2 * KEY_BYTES} hex digits")
    try:
        key = bytes.fromhex(lines[0])
    except ValueError:
        raise SigningError(f"signing key {path}: expected one line of {2 * KEY_BYTES} hex digits") from None
    if not any(key):
        raise SigningError(f"signing key {path} is all zeros, which MAVLink reads as 'signing off'")
    return key


def write_key(path: str | Path, key: bytes | None = None, *, overwrite: bool = False) -> bytes:
    """Write a key file (mode 0600; a random key unless one is given) and return the key."""
    path = Path(path)
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    if len(key) != KEY_BYTES or not any(key):
        raise SigningError(f"a signing key is {KEY_BYTES} bytes, not all zeros")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise SigningError(f"{path} exists: not overwritten (remove it first, or --force)") from None
    except OSError as exc:
        raise SigningError(f"cannot write signing key {path}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w", encoding="ascii") as out:
        os.fchmod(out.fileno(), 0o600)
        out.write(f"# MAVLink 2 signing key (32 bytes, hex); keep it secret\n{key.hex()}\n")
    return key


class Signing:
    """One process's signing state (see the module docstring): key, clock, streams, counts."""

    def __init__(
        self,
        key: bytes,
        *,
        state_path: str | Path | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if len(key) != KEY_BYTES:
            raise SigningError(f"a signing key is {KEY_BYTES} bytes, not {len(key)}")
        self._key = bytes(key)
        self._clock = clock
        self.state_path = Path(state_path) if state_path is not None else None
        self.streams: dict[tuple[int, int, int], int] = {}
        self.timestamp = timestamp_now(clock)
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.warnings: list[str] = []  # trouble with the state file, for the caller to say once
        self._saved_at_s = -SAVE_PERIOD_S
        self._dirty = False
        if self.state_path is not None:
            self._load()

    @classmethod
    def from_key_file(cls, path: str | Path, *, sysid: int, component: int = 0) -> Signing:
        """The key of `path`, with its state kept beside it in PATH.SYSID[-COMPONENT].state."""
        suffix = f".{sysid}" + (f"-{component}" if component else "") + ".state"
        return cls(load_key(path), state_path=Path(str(path) + suffix))

    def __repr__(self) -> str:  # never the key
        return f"<Signing key {self.fingerprint} timestamp {self.timestamp}>"

    @property
    def fingerprint(self) -> str:
        """A short public name of the key (first 8 hex digits of SHA-256 of it), for logs and messages."""
        return hashlib.sha256(b"decsmu-key-id" + self._key).hexdigest()[:8]

    # --- sending ----------------------------------------------------------------------------------

    def next_timestamp(self) -> int:
        self.timestamp = max(self.timestamp + 1, timestamp_now(self._clock))
        self._dirty = True
        self._maybe_save()
        return self.timestamp

    def stamp(self, codec, link_id: int = 0) -> None:  # codec: a pymavlink MAVLink
        """Make `codec` sign the next frame it packs (pymavlink signs with codec.signing)."""
        signing = codec.signing
        signing.secret_key = self._key
        signing.sign_outgoing = True
        signing.link_id = link_id
        signing.allow_unsigned_callback = None
        signing.timestamp = self.next_timestamp()

    # --- receiving --------------------------------------------------------------------------------

    def check(self, msg) -> str | None:  # msg: a decoded pymavlink message
        """None if `msg` is signed with our key and new; else the reason (one of REJECT_REASONS), counted."""
        frame = bytes(msg.get_msgbuf())
        # the stream is the frame's own sysid / compid (header bytes 5, 6): pymavlink reads 0 for ids
        # outside the dialect, which would put every such sender on one stream
        ids = (frame[5], frame[6]) if len(frame) > 6 else (msg.get_srcSystem(), msg.get_srcComponent())
        reason = self._verdict(frame, *ids)
        if reason is None:
            self.accepted += 1
        else:
            self.rejected[reason] += 1
        return reason

    def _verdict(self, frame: bytes, sysid: int, compid: int) -> str | None:
        if len(frame) < 12 + SIGNATURE_BYTES or frame[0] != _V2_MARKER or not frame[2] & _IFLAG_SIGNED:
            return "unsigned"
        if len(frame) != 10 + frame[1] + 2 + SIGNATURE_BYTES:
            return "bad signature"
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad signature"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is not None and timestamp <= last:
            return "replayed"
        if last is None and timestamp + NEW_STREAM_WINDOW_TICKS < self.timestamp:
            return "replayed"
        if last is None and len(self.streams) >= MAX_STREAMS:
            self.streams.pop(next(iter(self.streams)))
        self.streams[stream] = timestamp
        self.timestamp = max(self.timestamp, timestamp)
        self._dirty = True
        self._maybe_save()
        return None

    # --- persistence ------------------------------------------------------------------------------

    def _load(self) -> None:
        assert self.state_path is not None
        try:
            data = json.loads(self.state_path.read_text(encoding="utf-8"))
            stored = int(data["timestamp"])
            streams = {tuple(int(x) for x in k.split(",")): int(v) for k, v in data.get("streams", {}).items()}
        except FileNotFoundError:
            return
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            self.warnings.append(f"signing state {self.state_path} unreadable ({exc}): starting from the clock")
            return
        self.timestamp = max(self.timestamp, stored + 1)
        self.streams = {k: v for k, v in streams.items() if len(k) == 3}

    def _maybe_save(self) -> None:
        if self.state_path is not None and time.monotonic() - self._saved_at_s >= SAVE_PERIOD_S:
            self.save()

    def save(self) -> None:
        """Write the state file now (atomically: a crash leaves the old one or the new one)."""
        if self.state_path is None or not self._dirty:
            return
        self._saved_at_s = time.monotonic()
        data = {
            "timestamp": self.timestamp,
            "streams": {",".join(map(str, k)): v for k, v in self.streams.items()},
        }
        tmp = self.state_path.with_name(self.state_path.name + f".{os.getpid()}.tmp")
        try:
            with held():  # a stop signal waits: no temporary file is left behind
                tmp.unlink(missing_ok=True)
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
                with os.fdopen(fd, "w", encoding="utf-8") as out:
                    json.dump(data, out)
                os.replace(tmp, self.state_path)
                self._dirty = False
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if not self.warnings:
                self.warnings.append(f"cannot save signing state {self.state_path}: {exc.strerror or exc}")


def _bench(frames: int = 20_000) -> str:
    """`python -m mission_io.signing`: microseconds a frame to pack, sign, decode and check."""
    import timeit

    from pymavlink.dialects.v20 import common as mavlink2

    key = secrets.token_bytes(KEY_BYTES)
    msg = mavlink2.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9)
    codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    pack_us = timeit.timeit(lambda: msg.pack(codec), number=frames) / frames * 1e6
    sender = Signing(key)

    def signed() -> bytes:
        sender.stamp(codec)
        return bytes(msg.pack(codec))

    sign_us = timeit.timeit(signed, number=frames) / frames * 1e6
    raw = [signed() for _ in range(frames)]
    decoder = mavlink2.MAVLink(None)
    start = time.perf_counter()
    decoded = [decoder.decode(bytearray(r)) for r in raw]
    decode_us = (time.perf_counter() - start) / frames * 1e6
    receiver = Signing(key)
    start = time.perf_counter()
    accepted = sum(receiver.check(m) is None for m in decoded)
    check_us = (time.perf_counter() - start) / frames * 1e6
    return (
        f"{frames} GLOBAL_POSITION_INT frames: pack {pack_us:.1f} us, pack signed {sign_us:.1f} us "
        f"(+{sign_us - pack_us:.1f}); decode {decode_us:.1f} us, signature + timestamp check {check_us:.1f} us; "
        f"{accepted} accepted"
    )


if __name__ == "__main__":
    print(_bench())
