"""Start `sim_vehicle` processes from Python (the planner daemon, the tests and the benchmark).

    with spawn_vehicle(sysid=1, port=free_udp_port(), lat_deg=21.5, lon_deg=-158.0,
                       heading_deg=135.0, speedup=20.0) as vehicle:
        link = Link(vehicle.url)                 # udpout:127.0.0.1:PORT
        link.wait_heartbeat(vehicle.sysid)

`VehicleProcess.stop()` ends the process it started (SIGTERM, then SIGKILL) and returns its
one-line summary from stderr.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["VehicleProcess", "free_udp_port", "udp_port_is_free", "spawn_vehicle"]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port the OS considers free right now."""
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
    process: subprocess.Popen[str]
    sysid: int
    port: int
    host: str = "127.0.0.1"
    _stderr: str | None = None

    @property
    def url(self) -> str:
        """The endpoint a ground station uses to reach this vehicle."""
        return f"udpout:{self.host}:{self.port}"

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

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
        self._stderr = err or ""
        return self._stderr

    def __enter__(self) -> VehicleProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def spawn_vehicle(
    *,
    sysid: int,
    port: int,
    lat_deg: float | None = None,
    lon_deg: float | None = None,
    heading_deg: float = 0.0,
    speedup: float = 1.0,
    extra_args: Sequence[str] = (),
    host: str = "127.0.0.1",
) -> VehicleProcess:
    """Start one `python -m sim_vehicle` with these options (see `sim_vehicle --help` for the rest)."""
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
    ]
    if lat_deg is not None and lon_deg is not None:
        args += ["--lat", repr(lat_deg), "--lon", repr(lon_deg)]
    args += list(extra_args)
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return VehicleProcess(process, sysid, port, host)
