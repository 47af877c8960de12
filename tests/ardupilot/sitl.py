"""Start and stop ArduPlane SITL instances (ArduPilot's fixed-wing autopilot, software in the loop)
for tests and benchmarks.

The binary is an external test tool (GPLv3, not part of this project); this module only runs it.

Finding it: :func:`find_arduplane` looks at the environment variable ``ARDUPLANE_SITL``, then
for ``arduplane`` on ``PATH``, then for ``<repo root>/../shared/sitl/arduplane``. Its parameter
file is ``ARDUPLANE_PARM`` or ``plane.parm`` beside the binary (:func:`find_plane_parm`).

Each instance:

* runs in its own temporary folder (it writes ``eeprom.bin`` and ``terrain/`` there), with its
  stdout and stderr in ``<folder>/arduplane.log``;
* gets its own instance number ``-I`` (random in 20..199). Whatever ``--serial0`` says, ArduPlane
  SITL opens TCP 5762+10*I and 5763+10*I and UDP 5501+10*I on 0.0.0.0; they are checked free by
  binding them before the start, the number is held with a lock file in the temp directory
  for the instance's life (so parallel test runs on one machine do not pick the same one), and
  when the process still dies at start because a port was taken (``bind failed``), another
  number is tried;
* sends its MAVLink to ``udpclient:127.0.0.1:<gcs_port>`` (the ground station listens there, e.g.
  pymavlink ``udpin:127.0.0.1:<gcs_port>``); several instances may share one ``gcs_port`` and are
  told apart by their sysid;
* starts with ``-w`` (saved parameters wiped), ``--defaults plane.parm,<folder>/nolog.parm``
  (``LOG_BACKEND_TYPE 0``: no data-flash logs) plus any ``extra_params``.

Usage::

    from tests.ardupilot.sitl import start_arduplanes

    with start_arduplanes([(47.0, 8.0, 400.0, 90.0), (47.0, 8.01, 400.0, 90.0)],
                          gcs_port=14550, speedup=10) as planes:
        for p in planes:
            print(p.sysid, p.instance, p.workdir)
    # all stopped (terminate, then kill), waited for, their folders removed

or one at a time::

    with ArduPlaneSitl(home=(47.0, 8.0, 400.0, 90.0), gcs_port=14550, sysid=1) as plane:
        ...
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

ENV_BINARY = "ARDUPLANE_SITL"
ENV_PARM = "ARDUPLANE_PARM"
REPO_ROOT = Path(__file__).resolve().parents[2]

#: instance numbers tried, [INSTANCE_MIN, INSTANCE_MAX); ports go up to 5763 + 10*199 = 7753
INSTANCE_MIN, INSTANCE_MAX = 20, 200
#: a start is given up after this many instance numbers whose ports were taken
MAX_INSTANCE_TRIES = 12
#: what the process prints once its fixed ports are bound (ArduPilot SITL's own wording)
_BOUND_MARKER = "SERIAL2 on TCP port"
_BIND_FAILED = "bind failed"

Home = Sequence[float]  # (lat_deg, lon_deg, alt_m_amsl, heading_deg)


def find_arduplane() -> Path | None:
    """The ArduPlane SITL binary: ``$ARDUPLANE_SITL``, ``arduplane`` on PATH, or a ``sitl/``
    folder beside the repository (see the module docstring); None when none is there (tests then skip)."""
    env = os.environ.get(ENV_BINARY)
    if env:
        p = Path(env).expanduser()
        return p.resolve() if p.is_file() and os.access(p, os.X_OK) else None
    which = shutil.which("arduplane")
    if which:
        return Path(which).resolve()
    for folder in REPO_ROOT.parents:  # a shared/sitl/ folder beside the checkout or above it
        cand = folder / "shared" / "sitl" / "arduplane"
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand.resolve()
    return None


def find_plane_parm(binary: Path | None = None) -> Path | None:
    """The default parameter file: ``$ARDUPLANE_PARM``, else ``plane.parm`` beside the binary."""
    env = os.environ.get(ENV_PARM)
    if env:
        p = Path(env).expanduser()
        return p.resolve() if p.is_file() else None
    binary = binary or find_arduplane()
    if binary is None:
        return None
    p = binary.parent / "plane.parm"
    return p if p.is_file() else None


def missing_reason() -> str | None:
    """Why ArduPlane SITL cannot run here (for pytest.skip), or None when it can."""
    binary = find_arduplane()
    if binary is None:
        return (
            f"ArduPlane SITL binary not found (set {ENV_BINARY}, put `arduplane` on PATH, "
            f"or place it at <repo root>/../shared/sitl/arduplane)"
        )
    if find_plane_parm(binary) is None:
        return f"plane.parm not found beside {binary} (set {ENV_PARM})"
    return None


def instance_ports(instance: int) -> dict[str, tuple[str, int]]:
    """The fixed ports ArduPlane SITL opens on 0.0.0.0 for ``-I instance`` (when --serial0 is given):
    {'serial1': ('tcp', 5762+10I), 'serial2': ('tcp', 5763+10I), 'rc_in': ('udp', 5501+10I)}."""
    return {
        "serial1": ("tcp", 5762 + 10 * instance),
        "serial2": ("tcp", 5763 + 10 * instance),
        "rc_in": ("udp", 5501 + 10 * instance),
    }


def ports_free(instance: int) -> bool:
    """True when every fixed port of ``instance`` can be bound on 0.0.0.0 right now."""
    for proto, port in instance_ports(instance).values():
        kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError:
                return False
    return True


class _InstanceLock:
    """An advisory lock file per instance number, so concurrent runs on one machine (other pytest
    sessions, benchmarks) do not hand the same ``-I`` to two processes between the port check and
    the bind."""

    def __init__(self, instance: int):
        import fcntl

        self.instance = instance
        self.path = Path(tempfile.gettempdir()) / f"arduplane-sitl-instance-{instance}.lock"
        self._fh = open(self.path, "a+")  # noqa: SIM115 - held for the instance's life
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._fh.close()
            raise

    def release(self) -> None:
        if not self._fh.closed:
            self._fh.close()  # closing drops the flock; the file itself is left (harmless, tiny)


_in_use: set[int] = set()  # instance numbers held by this Python process


def _reserve_instance(rng: random.Random, avoid: set[int]) -> _InstanceLock:
    candidates = [i for i in range(INSTANCE_MIN, INSTANCE_MAX) if i not in _in_use and i not in avoid]
    rng.shuffle(candidates)
    for inst in candidates:
        if not ports_free(inst):
            continue
        try:
            lock = _InstanceLock(inst)
        except OSError:
            continue
        _in_use.add(inst)
        return lock
    raise RuntimeError(f"no free ArduPlane SITL instance number in {INSTANCE_MIN}..{INSTANCE_MAX - 1}")


class SitlStartError(RuntimeError):
    """An instance died at start (the message ends with the tail of its log)."""


class ArduPlaneSitl:
    """One ArduPlane SITL process in its own temporary folder. A context manager: ``start()`` on
    enter, ``stop()`` on exit.

    ``home`` is (lat_deg, lon_deg, alt_m_amsl, heading_deg). ``extra_params`` are written into the
    extra defaults file beside ``LOG_BACKEND_TYPE 0`` (e.g. ``{"SIM_WIND_SPD": 5}``). After
    ``start()``: ``instance``, ``workdir``, ``log_path``, ``process`` are set."""

    def __init__(
        self,
        home: Home,
        *,
        gcs_port: int,
        sysid: int = 1,
        speedup: float = 10.0,
        workdir_root: str | os.PathLike | None = None,
        binary: str | os.PathLike | None = None,
        parm: str | os.PathLike | None = None,
        extra_params: Mapping[str, float] | None = None,
        extra_args: Iterable[str] = (),
        gcs_host: str = "127.0.0.1",
        start_timeout_s: float = 10.0,
        keep_workdir: bool = False,
    ):
        if len(home) != 4:
            raise ValueError("home is (lat_deg, lon_deg, alt_m, heading_deg)")
        self.home = tuple(float(v) for v in home)
        self.gcs_port = int(gcs_port)
        self.gcs_host = gcs_host
        self.sysid = int(sysid)
        self.speedup = float(speedup)
        self.workdir_root = Path(workdir_root) if workdir_root is not None else None
        self.binary = Path(binary) if binary is not None else find_arduplane()
        if self.binary is None:
            raise FileNotFoundError(missing_reason())
        self.parm = Path(parm) if parm is not None else find_plane_parm(self.binary)
        if self.parm is None:
            raise FileNotFoundError(f"plane.parm not found beside {self.binary} (set {ENV_PARM})")
        self.extra_params = dict(extra_params or {})
        self.extra_args = list(extra_args)
        self.start_timeout_s = float(start_timeout_s)
        self.keep_workdir = keep_workdir
        self.instance: int | None = None
        self.workdir: Path | None = None
        self.log_path: Path | None = None
        self.process: subprocess.Popen | None = None
        self._lock: _InstanceLock | None = None
        self._log_fh = None

    # ----------------------------------------------------------------- info
    @property
    def url(self) -> str:
        """Where a ground station listens for this vehicle (pymavlink connection string)."""
        return f"udpin:{self.gcs_host}:{self.gcs_port}"

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def log_tail(self, n_chars: int = 2000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-n_chars:]

    def command(self) -> list[str]:
        """The command line (needs ``instance`` and ``workdir``, i.e. after reservation)."""
        lat, lon, alt, hdg = self.home
        return [
            str(self.binary),
            "--model",
            "plane",
            "--home",
            f"{lat:.8f},{lon:.8f},{alt:.2f},{hdg:.1f}",
            "--speedup",
            f"{self.speedup:g}",
            "-I",
            str(self.instance),
            "--sysid",
            str(self.sysid),
            "--defaults",
            f"{self.parm},{self.workdir / 'nolog.parm'}",
            "--serial0",
            f"udpclient:{self.gcs_host}:{self.gcs_port}",
            "-w",
            *self.extra_args,
        ]

    # ----------------------------------------------------------------- life
    def start(self, rng: random.Random | None = None) -> ArduPlaneSitl:
        """Start the process; returns once its fixed ports are bound. Tries another instance
        number when it dies at start because a port was taken; raises :class:`SitlStartError`
        (with the log tail) when it dies for another reason or never gets there."""
        if self.alive():
            return self
        rng = rng or random.Random()
        tried: set[int] = set()
        last_tail = ""
        for _ in range(MAX_INSTANCE_TRIES):
            self._lock = _reserve_instance(rng, tried)
            self.instance = self._lock.instance
            tried.add(self.instance)
            self.workdir = Path(tempfile.mkdtemp(prefix=f"arduplane-I{self.instance}-", dir=self.workdir_root))
            (self.workdir / "nolog.parm").write_text(
                "LOG_BACKEND_TYPE 0\n" + "".join(f"{k} {v}\n" for k, v in self.extra_params.items())
            )
            self.log_path = self.workdir / "arduplane.log"
            self._log_fh = open(self.log_path, "wb")  # noqa: SIM115
            self.process = subprocess.Popen(
                self.command(),
                cwd=self.workdir,
                stdin=subprocess.DEVNULL,
                stdout=self._log_fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            state = self._wait_bound()
            if state == "ok":
                return self
            last_tail = self.log_tail()
            self.stop()
            if state != "port":
                raise SitlStartError(
                    f"ArduPlane SITL (sysid {self.sysid}, -I {self.instance}) "
                    f"{'died at start' if state == 'died' else 'did not bind its ports in time'}; "
                    f"log tail:\n{last_tail}"
                )
        raise SitlStartError(f"ArduPlane SITL: ports taken on {len(tried)} instance numbers; last log:\n{last_tail}")

    def _wait_bound(self) -> str:
        """'ok' once the ports are bound, 'port' when it died of a taken port, 'died', 'timeout'."""
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            text = self.log_tail(8000)
            if _BIND_FAILED in text:
                return "port"
            if self.process.poll() is not None:
                return "died"
            if _BOUND_MARKER in text:
                return "ok"
            time.sleep(0.05)
        return "timeout"

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Terminate (SIGTERM), kill after ``timeout_s``, wait, close the log, release the instance
        number and remove the folder (unless keep_workdir). Returns the exit code. Idempotent."""
        rc = None
        if self.process is not None:
            if self.process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    self.process.terminate()
                try:
                    self.process.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        self.process.kill()
                    self.process.wait(timeout_s)
            rc = self.process.returncode
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        if self._lock is not None:
            _in_use.discard(self._lock.instance)
            self._lock.release()
            self._lock = None
        if self.workdir is not None and not self.keep_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)
        return rc

    def __enter__(self) -> ArduPlaneSitl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __repr__(self) -> str:
        return (
            f"ArduPlaneSitl(sysid={self.sysid}, instance={self.instance}, home={self.home}, "
            f"gcs_port={self.gcs_port}, pid={self.pid})"
        )


class ArduPlaneFleet(list):
    """The list :func:`start_arduplanes` returns; also a context manager that stops them all."""

    def stop(self) -> None:
        errors = []
        for plane in self:
            try:
                plane.stop()
            except Exception as e:  # noqa: BLE001 - stop the others anyway
                errors.append(e)
        if errors:
            raise errors[0]

    def __enter__(self) -> ArduPlaneFleet:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_arduplanes(
    homes: Sequence[Home],
    *,
    gcs_port: int,
    speedup: float = 10.0,
    workdir_root: str | os.PathLike | None = None,
    first_sysid: int = 1,
    **kwargs,
) -> ArduPlaneFleet:
    """Start one ArduPlane SITL per home (lat, lon, alt_m, heading_deg), sysid ``first_sysid + i``,
    all sending to ``udpclient:127.0.0.1:gcs_port``. Other keywords go to :class:`ArduPlaneSitl`
    (binary, parm, extra_params, extra_args, start_timeout_s, keep_workdir). When one fails to
    start, those already started are stopped and the error is raised."""
    fleet = ArduPlaneFleet()
    try:
        for i, home in enumerate(homes):
            plane = ArduPlaneSitl(
                home, gcs_port=gcs_port, sysid=first_sysid + i, speedup=speedup, workdir_root=workdir_root, **kwargs
            )
            fleet.append(plane)
            plane.start()
    except BaseException:
        fleet.stop()
        raise
    return fleet


def free_udp_port(host: str = "127.0.0.1") -> socket.socket:
    """A UDP socket bound to a port the OS chose (``.getsockname()[1]``); close it and give the
    port to pymavlink's ``udpin`` (or use the port while keeping it, for a raw receiver)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


__all__ = [
    "ArduPlaneFleet",
    "ArduPlaneSitl",
    "SitlStartError",
    "find_arduplane",
    "find_plane_parm",
    "free_udp_port",
    "instance_ports",
    "missing_reason",
    "ports_free",
    "start_arduplanes",
]
