"""`planner serve`: DECSMU in closed loop over MAVLink, every frame recorded to MCAP.

The thin I/O shell around the parts that tests drive on their own:

- `planner.serve.fleet`: the vehicles (started here on OS-assigned ports, or connected to by
  udpout / udpin / tcp URLs), told apart by sysid, their processes watched;
- `planner.serve.relay`: every frame received recorded and forwarded to the ground stations (--out),
  theirs to the vehicle they are for;
- `planner.serve.lives`: each vehicle's lifecycle before the first stage (parameters, fix, fence,
  takeoff) and after the last (--on-finish);
- `planner.serve.scheduler`: the sans-IO DMPC loop (fed a vehicle, a message and the time; returns
  uploads, set-currents, log events and lines for the user), on what `planner.serve.tracking`
  knows of each vehicle;
- `planner.serve.uplinks`: the mission transfers (`mission_io.client`), one at a time per vehicle,
  with the vehicle's own timeout waited out after a cancelled one, and the read-back;
- `planner.serve.log` and `planner.serve.report`: the frames and events recorded, the
  ServeResult, the per-stage status.

One thread, one select loop. Clocks: serve's own vehicles (sim_vehicle processes of up to
`vehicles_per_process` each) run in lockstep with serve on a shared clock file
(decsmu_base.clock): serve times them on their paced time, and they never run more than half an
item timeout ahead of serve's last look at it. So a busy or starved machine slows the simulation
down (the speed-up is a ceiling; the result's `effective_speedup` says what it reached) instead of
turning into lost frames, failed uploads or lost vehicles. For them the mission protocol's item
timeout is scaled to the speed-up (they run their timers at it too); every other vehicle keeps
its own clock, and serve times it on the wall clock, with the spec's 1500 ms item timeout
(`upload_item_timeout_s` to change it), whatever speed-up the simulation runs at. Every mission ends with NAV_LOITER_UNLIM at its last cell, so a vehicle
whose planner falls behind or dies circles inside the flyable area; at the end (or Ctrl-C)
vehicles serve connected to are left loitering there, its own are stopped.

The live view (`foxglove_port`, `planner.serve.live`) subscribes to the recorder: it gets every
location, GeoJSON and event message the log gets, as the same bytes, and its server runs on
threads of its own, so the loop never waits for a viewer.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from decsmu_base.clock import ClockFile, FollowerClock
from decsmu_base.signals import deferrable
from decsmu_base.text import plural
from mission_io.client import MAX_READ_TIMEOUT_S, MissionClient
from mission_io.link import GCS_COMPONENT_ID, GCS_SYSTEM_ID, Link, mavlink2
from mission_io.protocol import DEFAULT_ITEM_TIMEOUT_S
from mission_io.recorder import (
    GEOJSON_SCHEMA,
    LOCATION_FIX_SCHEMA,
    MAP_AREA_TOPIC,
    PLAN_PATHS_TOPIC,
    Recorder,
    RecorderError,
    location_topic,
)
from mission_io.signing import Signing
from planner.config import MAX_SPEEDUP, PlannerConfig
from planner.core.decsmu import Grid
from planner.core.maps import MissionMap
from planner.errors import PlannerError
from planner.serve.fleet import Fleet, FleetVehicle, expected_vehicles, own_vehicle_args, own_vehicle_specs
from planner.serve.lives import HEARTBEAT_PERIOD_S, Lives
from planner.serve.log import (
    SEARCHED_TOPIC,
    STATUS_TOPIC,
    VEHICLES_TOPIC,
    FrameRecorder,
    read_resume_state,
    write_header,
)
from planner.serve.relay import Relay
from planner.serve.report import ServeResult, StageReporter
from planner.serve.scheduler import Record, Say, Scheduler, SetCurrent, Upload
from planner.serve.uplinks import Send, Uplinks, item_timeouts_s

__all__ = ["Daemon", "ServeResult", "check_not_resumed_log", "resolve_speedup", "serve"]

# Own vehicles whose lockstep clock has not moved for this long (wall) are lost: their process is
# stopped or hung (a starved one still moves it, slowly).
CLOCK_STALL_S = 30.0
# The lockstep clock's slack, as a share of the shortest step timer (lockstep_slack_s):
# below a half, with a margin for the reading each side may take while a frame is on its way.
LOCKSTEP_SLACK = 0.4

UNSIGNED_WARNING = (
    "warning: telemetry is unauthenticated (no --signing-key): anyone who can reach these links can forge "
    "what the vehicles report; implausible positions and progress are refused, forgery is stopped by "
    "signing (docs/security.md)"
)


class _Stop(BaseException):
    """SIGTERM, turned into a clean stop like Ctrl-C (a BaseException, as KeyboardInterrupt is:
    no `except Exception` on its way swallows it); also raised by the loop for a stop signal whose
    own exception was dropped (_signals_stop)."""


def resolve_speedup(cfg: PlannerConfig, cell_size_m: float) -> float:
    """The configured speed-up, or (None) the one that makes a cell of flight take 50 ms of wall time
    (at most what sim_vehicle runs)."""
    if cfg.speedup is not None:
        return cfg.speedup
    return min(MAX_SPEEDUP, cell_size_m / cfg.airspeed_m_s / 0.05)


def _live_view(mission_map: MissionMap, own_sysids: range | list[int], host: str | None, port: int) -> Any:
    """The Foxglove live view's server (planner.serve.live), its topics announced; a port in use fails here."""
    from planner.serve.live import DEFAULT_HOST, LiveView

    return LiveView(
        host or DEFAULT_HOST,
        port,
        name=f"planner serve {mission_map.name}",
        topics={
            MAP_AREA_TOPIC: GEOJSON_SCHEMA,
            SEARCHED_TOPIC: GEOJSON_SCHEMA,
            PLAN_PATHS_TOPIC: GEOJSON_SCHEMA,
            "/planner/stage": "decsmu.Stage",
            STATUS_TOPIC: "decsmu.Status",
            **{location_topic(sysid): LOCATION_FIX_SCHEMA for sysid in own_sysids},
        },
    )


class Daemon:
    """The closed loop. `run()` returns a ServeResult; vehicles we started are stopped at the end."""

    def __init__(
        self,
        mission_map: MissionMap,
        cfg: PlannerConfig,
        *,
        log_path: Path,
        vehicle_urls: list[str] | None = None,
        out_urls: list[str] | None = None,
        resume_log: str | Path | None = None,
        log_errors: str = "warn",
        keep_tracks: bool = True,
        on_status: Callable[[str, int], None] | None = None,
        verbose: bool = False,
        on_message: Callable[[str], None] | None = None,
        signing_key: str | Path | None = None,
        foxglove_port: int | None = None,
        foxglove_host: str | None = None,
        log_exists: str = "fail",
    ) -> None:
        check_not_resumed_log(resume_log, log_path)
        if mission_map.georef is None:
            raise PlannerError(
                f"map {mission_map.source}: serve needs a georeference (a YAML beside the map, see README)"
            )
        if log_errors not in ("warn", "stop"):
            raise PlannerError(f"--log-errors {log_errors!r}: expected warn or stop")
        self.map = mission_map
        self.georef = mission_map.georef
        self.cfg = cfg
        self.grid = Grid.for_config(mission_map, cfg)  # its no-fly cells with it
        self.speedup = resolve_speedup(cfg, self.georef.cell_size_m)
        cell_wall_s = self.georef.cell_size_m / cfg.airspeed_m_s / self.speedup
        self.own_item_timeout_s, self.other_item_timeout_s = item_timeouts_s(cfg, cell_wall_s)
        self.on_status = on_status
        self.verbose = verbose
        self.on_message = on_message
        self.vehicle_urls = vehicle_urls or []
        self.out_urls = out_urls or []
        self.resume_log = resume_log
        self.keep_tracks = keep_tracks
        if resume_log is not None and not self.vehicle_urls:
            raise PlannerError("--resume continues with the vehicles of the crashed run: give them with --vehicle URL")
        self.resume_state = read_resume_state(resume_log) if resume_log is not None else None
        # One signing state for every link: the ground station's one timestamp clock and stream set.
        self.signing_key = Path(signing_key).resolve() if signing_key is not None else None
        self.signing = (
            Signing.from_key_file(signing_key, sysid=GCS_SYSTEM_ID, component=GCS_COMPONENT_ID)
            if signing_key is not None
            else None
        )
        self.result = ServeResult(cfg, mission_map.n_mission_cells, str(log_path), speedup=self.speedup)
        self.scheduler: Scheduler | None = None
        self._stop_signalled = False  # set by SIGINT or SIGTERM (_signals_stop)
        self.uplinks: Uplinks | None = None
        self.reporter: StageReporter | None = None
        self._clients: dict[int, MissionClient] = {}  # per vehicle index (_client)
        self.clock: FollowerClock | None = None  # own vehicles' lockstep clock (_start_vehicles)
        self._next_exit_check_s = 0.0
        # The vehicle URLs first, then the live view: a bad URL or a port in use fails here, before
        # a vehicle starts or a log is made.
        expected = expected_vehicles(self.vehicle_urls, cfg.n_uavs)
        self.live = None
        if foxglove_port is not None:
            own = [] if self.vehicle_urls else range(1, cfg.n_uavs + 1)  # others' sysids: known when heard
            self.live = _live_view(mission_map, own, foxglove_host, foxglove_port)
        try:
            self.recorder = Recorder(
                log_path,
                profile="decsmu",
                on_error=self._log_failed if log_errors == "warn" else None,
                on_record=self.live.publish if self.live is not None else None,
                exists=log_exists,
            )
            self.result.log_path = str(self.recorder.path)  # the file written (a suffixed name: see Recorder)
            self._log_created = _file_identity(self.recorder.path)
        except BaseException:
            if self.live is not None:
                self.live.close()
            raise
        self.frame_recorder = FrameRecorder(self.recorder, self.result.frames, cfg, self.signing, self._say)
        self.fleet = Fleet(self.frame_recorder.open_link, expected=expected, warn=self._say)
        self.relay = Relay(self.fleet, self.frame_recorder, self.recorder, now=self.now)
        self.lives = Lives(
            cfg,
            self.grid,
            self.georef,
            self.relay,
            self.recorder,
            self.result,
            say=self._say,
            check_stop=self._check_stop,
            zones_lonlat=getattr(mission_map, "zones_lonlat", None) or (),
            now=self.now,
        )

    @property
    def gcs(self) -> list[Link]:
        """The watching ground stations' links (--out)."""
        return self.relay.gcs

    def now(self) -> float:
        """The time the loop runs on: own vehicles' paced time (lockstep), else the wall clock. A
        vehicle process that exited no longer holds the others' time (checked every 0.1 s)."""
        if self.clock is None:
            return time.monotonic()
        wall = time.monotonic()
        if wall >= self._next_exit_check_s:
            self._next_exit_check_s = wall + 0.1
            for v, _ in self.fleet.exited():
                if v.clock_slot is not None:
                    self.clock.shared.drop(v.clock_slot)
        return self.clock.now()

    def _check_stop(self) -> None:
        if self._stop_signalled:
            raise _Stop()

    # --- recording ----------------------------------------------------------------------------

    def _log_failed(self, error: RecorderError) -> None:
        self.result.log_error = str(error)
        self._say(f"warning: recording stopped, the mission goes on: {error}")

    def _say(self, text: str, detail: bool = False) -> None:
        """A line for the user: warnings always, details with -v."""
        if detail and not self.verbose:
            return
        if self.on_message is not None:
            self.on_message(text)
        else:
            print(text, file=sys.stderr)

    # --- start-up -----------------------------------------------------------------------------

    def _start_vehicles(self) -> None:
        if self.vehicle_urls:
            self.fleet.connect(self.vehicle_urls)
        else:
            n_processes = -(-self.cfg.n_uavs // self.cfg.vehicles_per_process)
            shared = ClockFile.create(lockstep_slack_s(self.own_item_timeout_s), slots=n_processes)
            try:
                self.fleet.start_own(
                    own_vehicle_specs(self.map, self.cfg),
                    speedup=self.speedup,
                    extra_args=own_vehicle_args(
                        self.cfg,
                        self.georef,
                        self.speedup,
                        item_timeout_s=self.own_item_timeout_s,
                        signing_key=self.signing_key,
                    ),
                    per_process=self.cfg.vehicles_per_process,
                    clock=shared,
                )
            finally:
                shared.release()  # inherited by every process that started (or none did)
            self.clock = FollowerClock(shared)
            self.result.clock = "lockstep"
        position_interval_s = (
            self.georef.cell_size_m / self.cfg.airspeed_m_s / self.cfg.positions_per_cell / self.speedup
        )
        self.fleet.wait_until_complete(
            self.relay.received,
            position_interval_s=position_interval_s,
            fix_timeout_s=self.cfg.ready_timeout_s if self.vehicle_urls else 0.0,
            follow_clock=self.now if self.clock is not None else None,
        )
        self.fleet.check_starts(self.grid, self.georef)

    def _client(self, v: FleetVehicle) -> MissionClient:
        """Vehicle v's one mission client (lifecycle and stage loop alike): one transfer at a time,
        and the wait after a cancelled one is remembered across both."""
        if v.index not in self._clients:
            timeout = self.own_item_timeout_s if v.own else self.other_item_timeout_s
            self._clients[v.index] = MissionClient(
                v.link, v.sysid, item_timeout_s=timeout, retries=self.cfg.upload_retries
            )
        return self._clients[v.index]

    def _make_scheduler(self, now: float) -> None:
        vehicles = self.fleet.vehicles
        own = all(v.own for v in vehicles)
        scheduler = Scheduler(
            self.grid,
            self.georef,
            self.cfg,
            len(vehicles),
            speedup=self.speedup,
            names=[v.name for v in vehicles],
            # a back-off long enough for a vehicle's own transfer timeout
            backoff_scale=1.0 if not own else max(0.05, self.own_item_timeout_s / DEFAULT_ITEM_TIMEOUT_S),
            keep_tracks=self.keep_tracks,
        )
        for v in vehicles:
            scheduler.identify(v.index, v.sysid, now)
        self.uplinks = Uplinks(
            scheduler,
            [self._client(v) for v in vehicles],
            verify=self.cfg.upload_verify,
            horizon_steps=self.cfg.horizon_steps,
        )
        self.lives.configure(scheduler)
        self.reporter = StageReporter(
            scheduler,
            self.recorder,
            self.result,
            frames_rejected=self.relay.frames_rejected,
            on_status=self.on_status,
        )
        self.scheduler = scheduler
        self._record_vehicles()
        if self.resume_state is not None:
            self._resume(now)
        for v in vehicles:
            for msg in v.early_positions:
                self._apply(scheduler.on_message(v.index, msg, now))
            v.early_positions = []

    def _record_vehicles(self) -> None:
        """`VEHICLES_TOPIC`: which frames are whose (replay marks the same positions serve applies)."""
        vehicles = [
            {
                "sysid": v.sysid,
                "link": v.name,
                "own": v.own,
                # the positions heard before planning that serve applies now: [lat e7, lon e7, time_boot_ms]
                "early": [[m.lat, m.lon, m.time_boot_ms] for m in v.early_positions],
            }
            for v in self.fleet.vehicles
        ]
        self.recorder.record_event(VEHICLES_TOPIC, {"vehicles": vehicles}, time.time_ns(), schema_name="decsmu.Event")

    def _resume(self, now: float) -> None:
        state, scheduler = self.resume_state, self.scheduler
        by_sysid = {v.sysid: v.index for v in self.fleet.vehicles}
        unknown = sorted(set(by_sysid) - set(state.positions))
        if unknown:
            self._say(f"--resume: sysid {unknown} flew nothing in {self.resume_log}; it starts with an empty map")
        state.apply(scheduler, self.georef, by_sysid, now)
        self.reporter.resumed(self.resume_log, state.stages, time.time_ns())
        self._say(
            f"resumed {self.resume_log}: {plural(len(state.stages), 'stage')} flown, coverage {100 * scheduler.coverage():.2f} %"
        )

    # --- the loop -----------------------------------------------------------------------------

    def _apply(self, actions: list) -> None:
        now_ns = time.time_ns()
        for action in actions:
            if isinstance(action, Send):
                self.uplinks[action.index].client.send_all(action.messages)
            elif isinstance(action, Upload):
                self.uplinks.queue(action)
            elif isinstance(action, SetCurrent):
                v = self.fleet.vehicles[action.index]
                v.link.send(mavlink2.MAVLink_mission_set_current_message(v.sysid, 1, action.seq))
            elif isinstance(action, Record):
                self.recorder.record_event(action.topic, action.data, now_ns, schema_name=action.schema)
                if action.topic == "/planner/upload" and action.data.get("ok"):
                    self.recorder.record_geojson("/plan/paths", self.scheduler.paths_geojson(), now_ns)
                    self.lives.mission_uploaded(self.scheduler.index_of(action.data["sysid"]))
            elif isinstance(action, Say):
                self._say(action.text, action.detail)
        self.reporter.report()

    def _pump(self, timeout_s: float) -> float:
        """Wait at most timeout_s, read the clock, then handle every frame received by then; the
        reading, for the loop's next turn (its timers never see a time whose frames are unread)."""
        now = self.relay.wait(timeout_s)
        for v, msg in self.relay.frames():
            if v is None:
                continue
            self._apply(self.uplinks.handle(v.index, msg, now))
            self._apply(self.scheduler.on_message(v.index, msg, now))
            self.lives.on_message(v.index, msg, now)
        return now

    def _check_liveness(self, now: float) -> None:
        scheduler = self.scheduler
        for v, code in self.fleet.exited():
            self._apply(scheduler.vehicle_lost(v.index, f"its process exited with code {code}", now))
        self._apply(scheduler.check_silence(now))
        if not scheduler.alive():
            raise PlannerError("every vehicle is lost")

    def _loop(self) -> None:
        next_beat = 0.0
        now = self._pump(0.0)
        while True:
            self._check_stop()
            if self.clock is not None and self.clock.stalled_s() > CLOCK_STALL_S:
                # A process stopped or hung holds paced time still, so its silence would never count:
                # its vehicles are lost, and the others' time runs on without it.
                stalled = f"its simulation clock has not moved for {self.clock.stalled_s():.0f} s of wall time"
                slot = self.clock.shared.slowest()
                self.clock.shared.drop(slot)
                for v in self.fleet.vehicles:
                    if v.clock_slot == slot:
                        self._apply(self.scheduler.vehicle_lost(v.index, stalled, now))
                self._check_liveness(now)
            if now >= next_beat:
                self.fleet.heartbeat()
                for gcs in self.gcs:
                    gcs.send_heartbeat()
                self._check_liveness(now)
                self.reporter.record_status(time.time_ns())
                next_beat = now + HEARTBEAT_PERIOD_S
            self._apply(self.uplinks.poll(now))
            self._apply(self.scheduler.tick(now))
            self._apply(self.uplinks.poll(now))
            self.lives.poll(now)
            if self.scheduler.finished:
                return
            now = self._pump(0.005)

    def run(self) -> ServeResult:
        with _signals_stop(self):
            self._run()
        return self.result

    def _run(self) -> None:
        try:
            if self.live is not None:
                self._say(f"live view: {self.live.url} (Foxglove: Open connection, Foxglove WebSocket)")
            if self.signing is None:
                self._say(UNSIGNED_WARNING)
            write_header(self.recorder, self.map, self.cfg, self.speedup, time.time_ns())
            # the key's public fingerprint only: the key itself never reaches the log
            self.recorder.add_metadata(
                "signing",
                {
                    "enabled": str(self.signing is not None),
                    "key_fingerprint": self.signing.fingerprint if self.signing is not None else "",
                },
            )
            for url in self.out_urls:
                self.relay.open_gcs(url)
            self._start_vehicles()
            self.lives.prepare(self._client)
            self._make_scheduler(self.now())
            self._loop()
            self.lives.finish(self.uplinks)
        except (KeyboardInterrupt, _Stop):
            self.result.interrupted = True
        finally:
            try:
                self._shutdown()
            finally:
                if self.live is not None:  # after the summary: a viewer sees it
                    self.live.close()

    def _shutdown(self) -> None:
        self.frame_recorder.closing = True  # a failed recording (--log-errors stop) no longer raises
        if _main_thread():  # a second Ctrl-C must not leave vehicles running or the log unfinished
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        r = self.result
        if self.scheduler is not None:
            r.take(self.scheduler, self.uplinks)
            # Cancel a transfer still running: the vehicle keeps the mission it holds (ending in a loiter).
            for send in self.uplinks.cancel(self.now()):
                self.uplinks[send.index].client.send_all(send.messages)
        for link in self.relay.links():
            r.frames_rejected.update(link.rejected)
        r.signing = self.signing is not None
        if self.clock is not None:
            r.effective_speedup = round(self.speedup * self.clock.speedup_ratio(), 3)
        if self.signing is not None:
            self.signing.save()
            for text in self.signing.warnings:
                self._say(f"warning: {text}")
        self.fleet.close()
        for gcs in self.gcs:
            gcs.close()
        try:
            if self.reporter is not None:
                self.reporter.close(time.time_ns())
            self.recorder.record_event(
                "/planner/summary",
                {k: val for k, val in r.to_json().items() if k not in ("config", "paths")},
                time.time_ns(),
                schema_name="decsmu.Summary",
            )
            self.recorder.close()
        except RecorderError as exc:  # --log-errors stop: the mission stopped with the log
            r.log_error = str(exc)
        if not self.relay.heard_any:  # nobody ever answered: a log of our own heartbeats helps no one
            self._remove_own_log()

    def _remove_own_log(self) -> None:
        """Unlink the log, only if it is still the file this run created (never one it read, or
        one that replaced it meanwhile)."""
        path = Path(self.result.log_path)
        if self._log_created is not None and _file_identity(path) == self._log_created:
            path.unlink(missing_ok=True)


def lockstep_slack_s(own_item_timeout_s: float) -> float:
    """How far (paced seconds) serve's own vehicles may run ahead of serve's last reading of their
    clock. A frame and its answer see at most one reading between them on each side (each side
    reads, or publishes, its time and then drains its sockets), so the shortest step timer serve
    and its vehicles run (a download's) is never reached while the answer is on its way, as long
    as 2 x slack is under it. So a starved process costs time, never a re-sent step."""
    return LOCKSTEP_SLACK * min(own_item_timeout_s, MAX_READ_TIMEOUT_S)


def _file_identity(path: str | Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def check_not_resumed_log(resume_log: str | Path | None, log_path: str | Path) -> None:
    """`--resume X --log X` (or X through a symlink, another spelling): the log a run continues is
    read, never written; refused before anything is opened."""
    if resume_log is None:
        return
    same = Path(resume_log).resolve() == Path(log_path).resolve()
    if not same and os.path.exists(resume_log) and os.path.lexists(log_path):
        try:
            same = os.path.samefile(resume_log, log_path)
        except OSError:
            same = False
    if same:
        raise PlannerError(
            f"--log {log_path} is the log --resume {resume_log} continues: it is read, never written; "
            "give another --log (or none: a new name is chosen)"
        )


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


@contextmanager
def _signals_stop(daemon: Daemon) -> Iterator[None]:
    """Inside (on the main thread), SIGINT raises KeyboardInterrupt (where Python's own handler had
    it) and SIGTERM `_Stop`, and both set daemon._stop_signalled, which its loop checks each turn:
    Python prints and drops an exception raised while it runs a finalizer (__del__, a weakref
    callback), and a signal's handler can run there. A signal during a write of the log waits for
    the write to end. Both handlers are restored after."""
    if not _main_thread():
        yield
        return

    @deferrable  # never inside a write of the log (decsmu_base.signals): it stays whole
    def stop(signum: int, _frame: object) -> None:
        daemon._stop_signalled = True
        raise KeyboardInterrupt() if signum == signal.SIGINT else _Stop()

    handlers = signal.getsignal(signal.SIGINT), signal.signal(signal.SIGTERM, stop)
    if handlers[0] is signal.default_int_handler:  # not where SIGINT is ignored (a background job) or taken
        signal.signal(signal.SIGINT, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def serve(mission_map: MissionMap, cfg: PlannerConfig, **options: Any) -> ServeResult:
    """Run the closed loop (see the module docstring) and return what happened; `options` are Daemon's."""
    return Daemon(mission_map, cfg, **options).run()
