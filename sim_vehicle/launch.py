"""Start `sim_vehicle` processes from Python (the planner daemon, the tests and the benchmark).

    with spawn_vehicle(sysid=1, lat_deg=21.5, lon_deg=-158.0, heading_deg=135.0, speedup=20.0,
                       uid=0x5EED) as vehicle:
        link = Link(vehicle.url)                 # udpout:127.0.0.1:PORT, the port the vehicle bound
        link.wait_heartbeat(vehicle.sysid)

Ports: by default (port=0) the vehicle binds a port the OS chooses and prints, once bound,
exactly one stdout line ``sim_vehicle: sysid N listening on udp HOST:PORT``; `spawn_vehicle`
waits for that line (ready_timeout_s, 10 s by default) and `VehicleProcess.port` is the real port.
No port is ever guessed free and then bound by someone else first. An explicit port (SITL-style
14560 + 10 * instance) works too, and is confirmed by the same line. A vehicle that exits or says
nothing in time raises `VehicleStartError`, naming the vehicle, its exit code and its stderr (a
silent one is stopped first).

Starting many: `spawn_vehicle(..., wait=False)` returns at once; `vehicle.wait_ready()` later
reads the line (or use `spawn_vehicles`, which does exactly that for a list), so the start-up
times overlap.

`uid` is reported as AUTOPILOT_VERSION.uid: a planner can check that whoever answers on the port
is the vehicle it started. `VehicleProcess.stop()` ends the process it started (SIGTERM, then
SIGKILL) and returns its one-line summary from stderr; `exit_code` is None while it runs.

Many in one process: `spawn_swarm(specs)` starts one ``sim_vehicle --count N`` (sim_vehicle.swarm)
for consecutive sysids, their starts and uids given on its stdin (--starts -), optionally on a
lockstep clock file (decsmu_base.clock); it waits for the N listening lines, and
`VehicleProcess.members()` gives a per-vehicle view (`SwarmMember`: url, exit_code, stop) of it.
Stderr goes to an unnamed temporary file, so a chatty process never blocks on a full pipe.

`free_udp_port` / `udp_port_is_free` stay for compatibility only: a port found free can be taken
before the vehicle binds it; pass port=0 instead.
"""

from __future__ import annotations

import json
import os
import re
import select
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Any

from decsmu_base.clock import ClockFile
from sim_vehicle.errors import SimVehicleError

__all__ = [
    "DEFAULT_READY_TIMEOUT_S",
    "SwarmMember",
    "VehicleProcess",
    "VehicleStartError",
    "free_udp_port",
    "spawn_swarm",
    "spawn_vehicle",
    "spawn_vehicles",
    "udp_port_is_free",
]

DEFAULT_READY_TIMEOUT_S = 10.0
_LISTENING = re.compile(r"^sim_vehicle: sysid (\d+) listening on udp (\S+):(\d+)$")


class VehicleStartError(SimVehicleError, RuntimeError):
    """A vehicle process that exited, or said nothing, before it was listening."""

    def __init__(self, message: str, sysid: int, exit_code: int | None, stderr: str) -> None:
        super().__init__(message)
        self.sysid = sysid
        self.exit_code = exit_code
        self.stderr = stderr


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port the OS considers free right now (racy: prefer spawn_vehicle(port=0))."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def udp_port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether UDP `port` can be bound right now (SITL-style fixed ports may be taken)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


@dataclass
class VehicleProcess:
    """One `sim_vehicle` process we started. `port` is 0 until `wait_ready()` has read the port
    the vehicle bound (spawn_vehicle waits unless told not to)."""

    process: subprocess.Popen[str]
    sysid: int
    port: int
    host: str = "127.0.0.1"
    uid: int = 0
    ready: bool = False
    count: int = 1  # vehicles in the process (spawn_swarm): sysid .. sysid + count - 1
    addresses: dict[int, tuple[str, int]] = field(default_factory=dict)  # sysid -> (host, port) bound
    stderr_file: IO[bytes] | None = None
    _stderr: str | None = None
    _stdout_buffer: bytes = b""

    def members(self) -> list[SwarmMember]:
        """One view per vehicle of the process, in sysid order."""
        return [SwarmMember(self, self.sysid + k) for k in range(self.count)]

    @property
    def url(self) -> str:
        """The endpoint a ground station uses to reach this vehicle."""
        if not self.ready:
            self.wait_ready()
        return f"udpout:{self.host}:{self.port}"

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def name(self) -> str:
        if self.count > 1:
            return f"sim_vehicle sysid {self.sysid}-{self.sysid + self.count - 1} (pid {self.pid})"
        return f"sim_vehicle sysid {self.sysid} (pid {self.pid})"

    @property
    def exit_code(self) -> int | None:
        """None while the process runs; then its exit code (negative: killed by that signal)."""
        return self.process.poll()

    def alive(self) -> bool:
        return self.process.poll() is None

    def wait_ready(self, timeout_s: float = DEFAULT_READY_TIMEOUT_S) -> int:
        """Read the vehicle's "listening on udp HOST:PORT" line -> the port it bound.

        Raises VehicleStartError if the process exits first or says nothing for timeout_s (then it
        is stopped, so no silent vehicle is left behind)."""
        if self.ready:
            return self.port
        stdout = self.process.stdout
        if stdout is None:
            raise VehicleStartError(f"{self.name}: started without a stdout pipe", self.sysid, self.exit_code, "")
        fd = stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while len(self.addresses) < self.count:
            while b"\n" not in self._stdout_buffer:
                left = deadline - time.monotonic()
                if left <= 0:
                    err = self.stop()
                    raise VehicleStartError(
                        f"{self.name} did not say it was listening within {timeout_s:g} s; stopped it"
                        + _stderr_tail(err),
                        self.sysid,
                        self.exit_code,
                        err,
                    )
                ready, _, _ = select.select([fd], [], [], min(left, 0.1))
                if not ready:
                    continue
                chunk = os.read(fd, 4096)
                if not chunk:  # end of file: the process is gone (or closed stdout)
                    self._failed_at_start()
                self._stdout_buffer += chunk
            raw, self._stdout_buffer = self._stdout_buffer.split(b"\n", 1)
            line = raw.decode("utf-8", "replace").strip()
            match = _LISTENING.match(line)
            expected = self.sysid + len(self.addresses)
            if match is None or int(match.group(1)) != expected:
                err = self.stop()
                raise VehicleStartError(
                    f"{self.name}: expected 'sim_vehicle: sysid {expected} listening on udp HOST:PORT' on stdout, "
                    f"got {line!r}; stopped it" + _stderr_tail(err),
                    self.sysid,
                    self.exit_code,
                    err,
                )
            self.addresses[expected] = (match.group(2), int(match.group(3)))
        self.host, self.port = self.addresses[self.sysid]
        self.ready = True
        return self.port

    def _failed_at_start(self) -> None:
        try:
            self.process.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        err = self.stop()
        raise VehicleStartError(
            f"{self.name} exited with code {self.exit_code} before it was listening" + _stderr_tail(err),
            self.sysid,
            self.exit_code,
            err,
        )

    def stop(self, timeout_s: float = 5.0) -> str:
        """Stop the process (idempotent) -> what it wrote on stderr."""
        if self._stderr is not None:
            return self._stderr
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout_s)
        _, err = self.process.communicate()
        if self.stderr_file is not None:
            self.stderr_file.seek(0)
            err = self.stderr_file.read().decode("utf-8", "replace")
            self.stderr_file.close()
        self._stderr = err or ""
        return self._stderr

    def __enter__(self) -> VehicleProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


@dataclass
class SwarmMember:
    """One vehicle of a `VehicleProcess` that flies several (spawn_swarm): its address, and the
    process it shares (stopping one stops them all)."""

    swarm: VehicleProcess
    sysid: int

    @property
    def url(self) -> str:
        host, port = self.swarm.addresses[self.sysid]
        return f"udpout:{host}:{port}"

    @property
    def process(self) -> subprocess.Popen[str]:
        return self.swarm.process

    @property
    def pid(self) -> int:
        return self.swarm.pid

    @property
    def exit_code(self) -> int | None:
        return self.swarm.exit_code

    def alive(self) -> bool:
        return self.swarm.alive()

    def stop(self, timeout_s: float = 5.0) -> str:
        return self.swarm.stop(timeout_s)


def _stderr_tail(err: str, max_chars: int = 2000) -> str:
    err = err.strip()
    if not err:
        return " (nothing on stderr)"
    return ": " + (err if len(err) <= max_chars else "..." + err[-max_chars:])


def spawn_vehicle(
    *,
    sysid: int,
    port: int = 0,
    lat_deg: float | None = None,
    lon_deg: float | None = None,
    heading_deg: float = 0.0,
    speedup: float = 1.0,
    extra_args: Sequence[str] = (),
    host: str = "127.0.0.1",
    uid: int = 0,
    wait: bool = True,
    ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S,
) -> VehicleProcess:
    """Start one `python -m sim_vehicle` with these options (see `sim_vehicle --help` for the rest).

    port=0 (the default): the OS chooses; with wait (the default) this returns once the vehicle is
    listening, with `port` the port it bound. Raises VehicleStartError (see the module docstring)."""
    args = [
        sys.executable,
        "-m",
        "sim_vehicle",
        "--sysid",
        str(sysid),
        "--port",
        str(port),
        "--host",
        host,
        "--heading-deg",
        repr(heading_deg),
        "--speedup",
        repr(speedup),
        "--uid",
        str(uid),
    ]
    if lat_deg is not None and lon_deg is not None:
        args += ["--lat", repr(lat_deg), "--lon", repr(lon_deg)]
    args += list(extra_args)
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vehicle = VehicleProcess(process, sysid, port, host, uid)
    if wait:
        vehicle.wait_ready(ready_timeout_s)
    return vehicle


def spawn_vehicles(
    specs: Sequence[Mapping[str, Any]], *, ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S
) -> list[VehicleProcess]:
    """Start one vehicle per spawn_vehicle keyword set, all at once, then wait until each listens.
    If one fails, every one started is stopped and its VehicleStartError raised."""
    fleet: list[VehicleProcess] = []
    try:
        for spec in specs:
            fleet.append(spawn_vehicle(**{**spec, "wait": False}))
        deadline = time.monotonic() + ready_timeout_s
        for vehicle in fleet:
            vehicle.wait_ready(max(0.1, deadline - time.monotonic()))
    except BaseException:
        for vehicle in fleet:
            vehicle.stop()
        raise
    return fleet


def spawn_swarm(
    specs: Sequence[Mapping[str, Any]],
    *,
    speedup: float = 1.0,
    extra_args: Sequence[str] = (),
    host: str = "127.0.0.1",
    clock: ClockFile | None = None,
    clock_slot: int = 0,
    wait: bool = True,
    ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S,
) -> VehicleProcess:
    """One ``sim_vehicle --count len(specs)`` for specs of consecutive sysids (keys sysid, lat_deg,
    lon_deg, heading_deg, uid), each on a port of the OS's choice; on the lockstep `clock` (slot
    `clock_slot`; the process inherits its descriptor) if given. Raises VehicleStartError as spawn_vehicle."""
    first = int(specs[0]["sysid"])
    if [int(spec["sysid"]) for spec in specs] != list(range(first, first + len(specs))):
        raise ValueError("spawn_swarm: the sysids must be consecutive")
    starts = [{k: spec[k] for k in ("lat_deg", "lon_deg", "heading_deg", "uid") if k in spec} for spec in specs]
    args = [
        sys.executable,
        "-m",
        "sim_vehicle",
        "--sysid",
        str(first),
        "--count",
        str(len(specs)),
        "--port",
        "0",
        "--host",
        host,
        "--speedup",
        repr(speedup),
        "--starts",
        "-",
    ]
    pass_fds: tuple[int, ...] = ()
    if clock is not None:
        if clock.fd is None:
            raise ValueError("spawn_swarm: the clock's descriptor was released (ClockFile.create's, before release())")
        args += ["--clock", str(clock.path), "--clock-slot", str(clock_slot)]
        pass_fds = (clock.fd,)
    args += list(extra_args)
    stderr_file = tempfile.TemporaryFile()
    process = subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr_file, text=True, pass_fds=pass_fds
    )
    vehicle = VehicleProcess(process, first, 0, host, count=len(specs), stderr_file=stderr_file)
    try:
        assert process.stdin is not None
        process.stdin.write(json.dumps(starts))
        process.stdin.close()
        process.stdin = None  # closed: communicate() must not flush it
    except OSError:
        pass  # it exited already: wait_ready says why
    if wait:
        vehicle.wait_ready(ready_timeout_s)
    return vehicle
