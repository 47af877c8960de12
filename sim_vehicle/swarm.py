"""Many simulated vehicles in one process, on one clock: `sim_vehicle --count N`.

ArduPilot's multi-instance SITL is the convention: with `-I K --count N` the vehicles are instances
K .. K+N-1, vehicle k has sysid K+1+k (or --sysid S: S+k) and UDP port 14560 + 10 (K+k) (or --port P:
P + 10 k; --port 0: each the OS's choice). Each is a whole `SimVehicle` (its own socket, MAVLink
behaviour, peers, signing state) exactly as when it runs alone; the process prints each one's
``sim_vehicle: sysid N listening on udp HOST:PORT`` line on stdout, in order, and serves them all
from one loop (an epoll selector over their sockets). Starts: `--starts FILE` (or - for stdin) is
a JSON list with an object per vehicle (keys lat_deg, lon_deg, heading_deg, uid, all optional);
without it, vehicle k starts k x --spacing-m east of the start, on its heading.

Time: one `decsmu_base.clock.SimClock` for every vehicle of the process (adaptive: a starved
process slows down; with --clock FILE in lockstep with the planner that created the file). So the
speed-up is a ceiling: with more vehicles than the CPU can fly at it, the simulation runs slower,
and no protocol timer of theirs expires for lack of CPU.
"""

from __future__ import annotations

import math
import selectors
import time
from collections.abc import Sequence

from decsmu_base.clock import SimClock
from sim_vehicle.vehicle import MIN_WAKE_S, SimVehicle

__all__ = ["Swarm"]

# Between the vehicles' turns the sockets are read every this many vehicles, so a frame waits for
# at most that many vehicles' simulation steps, not all of them (a reply's delay in paced time).
POLL_EVERY = 8
# The longest sleep: a stop signal's handler only sets a flag, and select is resumed after it (PEP 475),
# so the loop must look at the flag again soon even when nothing is due (waiting for a ground station).
MAX_WAIT_S = 0.2


class Swarm:
    """The loop of one or more `SimVehicle`s on one clock, until duration_s (wall) or `stop()`."""

    def __init__(self, vehicles: Sequence[SimVehicle], clock: SimClock, *, duration_s: float | None = None) -> None:
        self.vehicles = list(vehicles)
        self.clock = clock
        self.duration_s = duration_s
        self._running = True

    def stop(self, *_args: object) -> None:
        self._running = False

    def _running_all(self) -> bool:
        return self._running and all(v._running for v in self.vehicles)

    def run(self) -> None:
        clock, vehicles = self.clock, self.vehicles
        wall_end = time.monotonic() + self.duration_s if self.duration_s is not None else math.inf
        selector = selectors.DefaultSelector()
        for v in vehicles:
            selector.register(v._channel(), selectors.EVENT_READ, v)
        try:
            now = clock.now()
            for v in vehicles:
                if not v.config.wait_for_gcs:
                    v.begin(now)
            while self._running_all():
                if time.monotonic() >= wall_end:
                    break
                # Each reading of the clock (in lockstep: published to serve) is followed at once by
                # the frames received by then, answered before the next reading: so a frame and its
                # answer see at most one reading of this side between them.
                now = clock.now()
                _drain(selector, now)
                due = math.inf
                for k, v in enumerate(vehicles):
                    if v.due_s() <= now:
                        v.service(now)
                    due = min(due, v.due_s())
                    if k % POLL_EVERY == POLL_EVERY - 1:  # what came meanwhile is answered now, not a turn later
                        _drain(selector, now)
                wait = min(clock.wait_s(due, min_s=MIN_WAKE_S), max(0.0, wall_end - time.monotonic()), MAX_WAIT_S)
                selector.select(wait)  # woken by a frame or the next due step: the next turn reads both
        finally:
            selector.close()
            for v in vehicles:
                v.close()


def _drain(selector: selectors.BaseSelector, now: float) -> None:
    """Every vehicle whose socket holds frames reads and answers them at paced time `now`."""
    for key, _ in selector.select(0):
        key.data._receive(now)
