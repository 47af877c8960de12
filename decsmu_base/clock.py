"""Simulated time that yields: the speed-up is a ceiling, not a promise.

Every simulated vehicle reads its time from a `SimClock` (sim_vehicle, many vehicles or one); it
counts in "paced seconds": simulated seconds / speed-up, i.e. wall seconds when the machine keeps
up. Two rules slow it down instead of letting a starved CPU break a protocol timer:

- **Adaptive**: a wake that comes later than planned (the process was not scheduled, or a step took
  long) counts at most `max_late_s` of its lateness. A vehicle starved for two seconds sees
  `max_late_s`, not two seconds, pass: its mission-protocol and peer timers never expire because
  the CPU was elsewhere.
- **Lockstep** (serve's own vehicles): the clock lives in a small shared file (`ClockFile`) that the
  vehicles' process advances and `planner serve` follows. Each time serve reads it, serve's
  reading is published; the vehicles' clock never runs more than the file's `slack_s` ahead of
  it. So when serve is busy (planning a stage, writing its log, starved), its vehicles wait for it,
  as ArduPilot's SITL physics waits for its autopilot in lockstep, and serve times its own
  vehicles on the same clock (`FollowerClock`). Both sides read their time and then handle
  every frame received by then before reading again; with a slack under half the shortest step
  timer, no timer of either side can then expire while an answer is on its way.

Vehicles serve did not start (an ArduPilot, MAVSDK, a fleet on another host) keep their own clocks;
serve times them on the wall clock, as the MAVLink spec says.

Serve's vehicles may run in several processes (`planner serve`'s `vehicles_per_process`): each
advances its own slot of the file, and serve's time is the slowest live slot's (a process that
exits is dropped). The file has no name: serve creates it, removes its name at once and passes
its open descriptor to the vehicle processes it starts (``--clock /dev/fd/N``), so a serve killed
at any moment leaves nothing behind. The file is little-endian int64s: a magic number, slack (ns), serve's last
reading (ns; -1 before serve follows), the number of slots, then each slot's time (ns). Each
is written whole, by one side only.
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from decsmu_base.errors import BaseError

__all__ = [
    "DEFAULT_MAX_LATE_S",
    "ClockError",
    "ClockFile",
    "FollowerClock",
    "SimClock",
]

DEFAULT_MAX_LATE_S = 0.02  # a wake later than planned counts at most this much of its lateness
HELD_POLL_S = 0.002  # held for the follower (lockstep): how soon to look again
_MAGIC = 0x44454353_4D55434B  # "DECSMUCK"
_HEADER = "<qqqq"
_SLOTS = 3  # int64 index of the slot count; slot k is at _SLOTS + 1 + k
_NOT_FOLLOWED = -1


class ClockError(BaseError):
    """A clock file that is missing, too short or not one of ours."""


class ClockFile:
    """The shared lockstep clock (module docstring): created by the follower (serve), opened by the vehicles."""

    def __init__(self, path: Path, fd: int, size: int, *, keep_fd: bool = False) -> None:
        self.path = path
        self.fd: int | None = fd if keep_fd else None  # held open for children to inherit (`create`)
        try:
            self._map = mmap.mmap(fd, size)
        finally:
            if not keep_fd:
                os.close(fd)
        self.slots = self._read(_SLOTS)
        self.live = set(range(self.slots))  # the slots serve's time is the minimum of (`drop`)

    @classmethod
    def create(cls, slack_s: float, slots: int = 1) -> ClockFile:
        """A new clock file of `slots` vehicle processes, without a name: created exclusively (in
        /dev/shm where there is one) and unlinked at once. `fd` stays open until `release()`: a
        child given it (Popen's ``pass_fds``) opens the file as `path`, ``/dev/fd/<fd>``."""
        shm = "/dev/shm"
        directory = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else None
        fd, name = tempfile.mkstemp(prefix="decsmu-clock-", dir=directory)
        os.unlink(name)
        data = struct.pack(_HEADER, _MAGIC, int(slack_s * 1e9), _NOT_FOLLOWED, slots) + bytes(8 * slots)
        try:
            os.write(fd, data)
        except OSError:
            os.close(fd)
            raise
        return cls(Path(f"/dev/fd/{fd}"), fd, len(data), keep_fd=True)

    @classmethod
    def open(cls, path: str | Path) -> ClockFile:
        """ClockError naming the file if it cannot be used."""
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as exc:
            raise ClockError(f"clock file {path}: {exc.strerror or exc}") from None
        size = os.fstat(fd).st_size
        header = struct.calcsize(_HEADER)
        first = os.pread(fd, header, 0) if size >= header else b""
        magic, _, _, slots = struct.unpack(_HEADER, first) if first else (0, 0, 0, 0)
        if magic != _MAGIC or not 0 < slots <= 4096 or size < header + 8 * slots:
            os.close(fd)
            raise ClockError(f"clock file {path}: not a clock file ({size} bytes)")
        return cls(Path(path), fd, header + 8 * slots)

    def _read(self, slot: int) -> int:
        return struct.unpack_from("<q", self._map, 8 * slot)[0]

    def _write(self, slot: int, value: int) -> None:
        struct.pack_into("<q", self._map, 8 * slot, value)

    @property
    def slack_s(self) -> float:
        return self._read(1) / 1e9

    def slot_s(self, slot: int) -> float:
        """Vehicle process `slot`'s time."""
        return self._read(_SLOTS + 1 + slot) / 1e9

    def set_slot_s(self, slot: int, value: float) -> None:
        self._write(_SLOTS + 1 + slot, int(value * 1e9))

    def vehicles_s(self) -> float:
        """The slowest live slot's time (the last one's when none is live)."""
        return min((self.slot_s(k) for k in self.live), default=self.slot_s(self.slots - 1))

    def slowest(self) -> int:
        """The live slot that holds serve's time (the last slot when none is live)."""
        return min(self.live, key=self.slot_s, default=self.slots - 1)

    def drop(self, slot: int) -> None:
        """Slot `slot`'s process is gone: serve's time no longer waits for it."""
        self.live.discard(slot)

    @property
    def follower_s(self) -> float | None:
        ns = self._read(2)
        return None if ns == _NOT_FOLLOWED else ns / 1e9

    @follower_s.setter
    def follower_s(self, value: float) -> None:
        self._write(2, int(value * 1e9))

    def release(self) -> None:
        """Close the descriptor `create` kept for the children (every side keeps its mapping)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def close(self) -> None:
        self.release()
        self._map.close()


class SimClock:
    """The vehicles' clock (module docstring): `now()` in paced seconds from 0, adaptive, and in
    lockstep with a follower when it has a `ClockFile`. `wait_s(due)` is how long to sleep for a
    wake at paced time `due` (the lateness of the next `now()` is measured against it)."""

    def __init__(
        self,
        *,
        max_late_s: float = DEFAULT_MAX_LATE_S,
        shared: ClockFile | None = None,
        slot: int = 0,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        if shared is not None and not 0 <= slot < shared.slots:
            raise ClockError(f"clock slot {slot} is outside the file's 0..{shared.slots - 1}")
        self.max_late_s = max_late_s
        self.shared = shared
        self.slot = slot
        self._wall = wall
        self._wall_s = wall()
        self._due_wall_s = self._wall_s
        self._now_s = 0.0
        self.wall0_s = self._wall_s
        self.held_s = 0.0  # paced time not run for the follower (lockstep)
        self._held = False  # the last `now()` was held for the follower
        self.yielded_s = 0.0  # lateness not counted (adaptive)

    def now(self) -> float:
        wall = self._wall()
        elapsed = max(0.0, wall - self._wall_s)
        late = max(0.0, wall - max(self._due_wall_s, self._wall_s))
        if late > self.max_late_s:
            self.yielded_s += late - self.max_late_s
            elapsed -= late - self.max_late_s
        self._wall_s = self._due_wall_s = wall
        target = self._now_s + elapsed
        self._held = False
        if self.shared is not None:
            follower = self.shared.follower_s
            if follower is not None and target > follower + self.shared.slack_s:
                bound = max(self._now_s, follower + self.shared.slack_s)
                self.held_s += target - bound
                target, self._held = bound, True
            self.shared.set_slot_s(self.slot, target)
        self._now_s = target
        return target

    def wait_s(self, due_s: float, min_s: float = 0.0) -> float:
        """Wall seconds to sleep until paced time `due_s` (0 if due, at least min_s if not; inf for
        never); the next `now()` is not late before then."""
        wait = max(0.0, due_s - self._now_s)
        if 0.0 < wait < min_s:
            wait = min_s
        if self._held:
            wait = min(wait, HELD_POLL_S)  # held for the follower: look again soon
        self._due_wall_s = self._wall_s + wait
        return wait

    def speedup_ratio(self) -> float:
        """Paced time / wall time since the start (1.0: it kept up)."""
        wall = self._wall_s - self.wall0_s
        return self._now_s / wall if wall > 0 else 1.0


class FollowerClock:
    """Serve's view of a `ClockFile`: `now()` is the vehicles' paced time, and reading it tells
    them serve has got this far. `stalled_s()`: wall seconds since the time last moved."""

    def __init__(self, shared: ClockFile, wall: Callable[[], float] = time.monotonic) -> None:
        self.shared = shared
        self._wall = wall
        self._last_s = shared.vehicles_s()
        self._moved_wall_s = wall()
        self.first_wall_s: float | None = None
        self.first_s = 0.0

    def now(self) -> float:
        now = max(self._last_s, self.shared.vehicles_s())  # never backwards (a slot dropped)
        wall = self._wall()
        if self.first_wall_s is None:
            self.first_wall_s, self.first_s = wall, now
        if now != self._last_s:
            self._last_s, self._moved_wall_s = now, wall
        self.shared.follower_s = now
        return now

    def stalled_s(self) -> float:
        return self._wall() - self._moved_wall_s

    def speedup_ratio(self) -> float:
        """Paced time / wall time since the first reading (1.0: the vehicles kept up)."""
        if self.first_wall_s is None:
            return 1.0
        wall = self._wall() - self.first_wall_s
        return (self._last_s - self.first_s) / wall if wall > 0 else 1.0
