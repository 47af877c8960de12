"""The vehicle without its socket (sans-IO, as mission_io's MissionServer): messages and the time go
in (the socket loop's paced time, decsmu_base.clock: wall time while the machine keeps up), the
messages to send come out, each with the addresses it goes to.

    core = VehicleCore(config, now_s=time.monotonic())
    core.receive(datagram, now_s, source) / core.handle(msg, now_s, source) -> [Outgoing]
    core.start(now_s); then core.tick(now_s) -> [Outgoing] whenever now_s >= core.next_tick_s()

`tick` flies the simulation steps due (simulated time = speedup * (paced) time since `start`, in fixed
steps of 1 / sim_rate_hz), sends the telemetry due, and runs the mission and parameter protocols'
timers. Nothing here reads a clock or touches a socket (sim_vehicle.vehicle does).

Flight (sim_vehicle.flight.Flight, pure, which planner.serve.served flies too): constant airspeed, turn
rate limited (Eq. 4); toward the current mission item.
- NAV_WAYPOINT (16): reached inside acceptance_radius_m (MISSION_ITEM_REACHED, then the next).
- NAV_LOITER_UNLIM (17): orbit the item's lat/lon at radius |param3|, clockwise for param3 >= 0
  (MAVLink: positive = clockwise; 0 takes the default radius, clockwise as ArduPilot), counter-
  clockwise for param3 < 0. A radius below the minimum turn radius V / omega_max (or 0) becomes the
  default loiter radius, max(1.5 V / omega_max, acceptance radius). The item never completes: it
  stays current (MISSION_CURRENT seq = its seq, ACTIVE); MISSION_ITEM_REACHED is sent once, when the
  vehicle is first on the orbit (within 5 % of the radius, at least 5 m).
- After the last item the vehicle never flies off: it orbits the last item's position at the default
  loiter radius (MISSION_CURRENT seq = count, COMPLETE). With no mission (at start, or after a clear)
  it orbits the point where it was when it ran out (MISSION_CURRENT NO_MISSION; a clear while it
  already loiters keeps that circle). Either way it sends one STATUSTEXT "loitering at LAT,LON r=Rm"
  when it starts, and turns the way that needs the smaller turn (clockwise from the centre itself).
  A new mission ends the loiter (a completed upload restarts at item 0).
autocontinue is not honoured: a fixed-wing cannot wait. Altitude follows the current item's z at up
to climb_rate_m_s (frames 0, 3 and 6 all read as metres above home; home is at sea level); the
loiter after the last item keeps the last item's z, the loiter without a mission the altitude it had.

Flight by mode (the autopilot life, sim_vehicle.commands): MANUAL straight and level (standing on the
ground); AUTO the mission; RTL orbits home at its altitude, LOITER and GUIDED where the mode began
(the default loiter radius); TAKEOFF climbs out to --altitude-m on its heading, then LOITER.
Disarmed, or not in AUTO / TAKEOFF, or in AUTO without a NAV_TAKEOFF current, it stays on the
ground. Mission items beside 16 and 17: NAV_TAKEOFF (22) takes off (on the ground, or climbs in the
air) to its z at the climb angle param1 (0: 15 deg) along its heading (sim_vehicle.flight has the
figures: a 100 m ground roll, then a straight climb), then MISSION_ITEM_REACHED and the next item;
NAV_LAND (21) glides (4 deg) to its lat/lon, touches down (MISSION_ITEM_REACHED), rolls to a stop,
disarms and says "Land complete". Waypoints are flown at their z.

--conventions ardupilot: mission item 0 is home: an uploaded item 0 is replaced by the vehicle's home
(NAV_WAYPOINT, frame 0, its start lat/lon, altitude 0: home is at sea level), which a download
returns; the first item flown is 1; an upload keeps the current seq (at least 1), as ArduPlane does
in flight: the new mission's item at that seq is flown next, or, when the upload is shorter, the
item being flown is finished first (MISSION_CURRENT keeps its seq): a ground station that renumbers
sends MISSION_SET_CURRENT after the upload.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NamedTuple

from mission_io.link import mavlink2, new_codec, parse_datagram
from mission_io.missions import MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF
from mission_io.protocol import _addressed_to
from mission_io.signing import Signing
from sim_vehicle.commands import Commands
from sim_vehicle.config import COMPONENT_ID, VehicleConfig
from sim_vehicle.flight import mission_targets
from sim_vehicle.params import PARAM_MESSAGES, Parameters
from sim_vehicle.peers import MISSION_WRITES, PeerPolicy
from sim_vehicle.state import Address, Reply, VehicleState, answers
from sim_vehicle.telemetry import WARNING, Telemetry, statustext

__all__ = ["MAX_STEPS_PER_WAKE", "Outgoing", "VehicleCore"]

# Catch-up is bounded per tick so the socket is served even when the CPU cannot keep up.
MAX_STEPS_PER_WAKE = 2000


class Outgoing(NamedTuple):
    """One message to send and the addresses it goes to (it is encoded once, even for none)."""

    msg: mavlink2.MAVLink_message
    to: tuple[Address, ...]


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class VehicleCore:
    """One vehicle's behaviour: `handle` / `receive` what comes in, `tick` the clock (the module docstring).

    `now_s`: wall seconds (any monotonic clock); `fixed_peer`: the --out address, resolved;
    `signing`: the key's state (sim_vehicle.vehicle signs what is sent with it); `log`: operator lines."""

    def __init__(
        self,
        config: VehicleConfig,
        *,
        now_s: float,
        fixed_peer: Address | None = None,
        signing: Signing | None = None,
        log: Callable[[str], None] = _stderr,
    ) -> None:
        self.config = config.validate()
        self.state = s = VehicleState.new(self.config)
        self.telemetry = Telemetry(s)
        self.params = Parameters(s, self.telemetry)
        self.commands = Commands(s, self.telemetry)
        self.peers = PeerPolicy(
            config.sysid, now_s=now_s, fixed_peer=fixed_peer, signing=signing, gcs_writes=config.gcs_writes, log=log
        )
        self._rx_codec = new_codec(0, 0)  # decodes what we receive; never holds the key
        self._mission_version = -1
        self.wall0_s = now_s  # wall time of simulated time 0 (`start`)
        self.max_lag_s = 0.0  # how far behind the wall clock a tick found the simulation (simulated s)
        self._out: list[Outgoing] = []

    # -- what goes out -------------------------------------------------------------------------

    def _emit(self, replies: list[Reply], peers: list[Address] | None = None) -> None:
        """Queue replies; `to` None resolves to every peer now (or to `peers`, the list as it was)."""
        everyone = tuple(self.peers.send_to if peers is None else peers)
        self._out.extend(Outgoing(msg, everyone if to is None else (to,)) for msg, to in replies)

    def _flush(self) -> list[Outgoing]:
        out, self._out = self._out, []
        return out

    # -- what comes in -------------------------------------------------------------------------

    def receive(self, data: bytes, now_s: float, source: Address) -> list[Outgoing]:
        """One datagram from `source` -> what to send (bad frames are counted, never answered)."""
        msgs, bad = parse_datagram(self._rx_codec, data)
        self.state.bad_frames += bad
        for msg in msgs:
            self._handle(msg, now_s, source)
        return self._flush()

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, source: Address | None = None) -> list[Outgoing]:
        """One decoded message from `source` (None: in-process, as the owner) -> what to send."""
        self._handle(msg, now_s, source)
        return self._flush()

    def _handle(self, msg: mavlink2.MAVLink_message, now_s: float, source: Address | None) -> None:
        if not self.peers.accept(msg):
            return
        owner = True if source is None else self.admit(source, msg, now_s)
        if owner is None:
            return
        try:
            self._dispatch(msg, now_s, source, owner)
        except Exception:  # a message pymavlink decoded but we cannot use must not stop the flight
            self.state.bad_frames += 1

    def admit(self, source: Address, msg: mavlink2.MAVLink_message, now_s: float) -> bool | None:
        """Peer bookkeeping for one accepted frame (PeerPolicy.admit) -> True from the owner, False from
        a watcher, None refused. What it has to say goes out with the next `handle` / `tick`."""
        before = self.peers.send_to
        admission = self.peers.admit(source, (msg.get_srcSystem(), msg.get_srcComponent()), now_s)
        if admission.owner_replaced:  # an upload of the old owner still open must not hold off the new one
            server = self.state.server
            partner = server.transfer_source  # read first: the cancel ends the transfer
            self._emit(answers(server.cancel_upload(), partner), before)
        if admission.report is not None:
            self._emit([Reply(statustext(admission.report, WARNING))])
        return admission.owner

    def peer_gone(self, addr: Address) -> list[Outgoing]:
        """`addr`'s port was reported closed (PeerPolicy.peer_gone) -> what to send."""
        before = self.peers.send_to
        if self.peers.peer_gone(addr):  # its partner is gone: nobody to tell but the peers
            self._emit(answers(self.state.server.cancel_upload(), None), before)
        return self._flush()

    def _dispatch(self, msg: mavlink2.MAVLink_message, now_s: float, addr: Address | None, owner: bool) -> None:
        """One accepted frame from `addr` (None: in-process, as the owner)."""
        s = self.state
        if msg.get_srcSystem() == s.config.sysid:
            return
        may_write = self.peers.may_write(msg, addr, owner, s.server)
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._emit(self.commands.handle_command(msg, addr, may_write))
        elif kind in PARAM_MESSAGES:
            self._emit(self.params.handle(msg, addr, may_write))
        elif kind == "SET_MODE":
            self._emit(self.commands.handle_set_mode(msg, addr, may_write))
        elif kind in MISSION_WRITES and not may_write:
            self._emit(answers(self._write_refusal(msg), addr))
        else:
            self._emit(answers(s.server.handle(msg, now_s, addr), addr))
            self._sync_mission()

    def _write_refusal(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        """What a sender that may not write gets: MISSION_ACK DENIED (MISSION_COUNT, MISSION_CLEAR_ALL;
        mavlink.io's answer to a busy vehicle), or, for MISSION_SET_CURRENT (which has no ACK), the
        unchanged MISSION_CURRENT and a STATUSTEXT."""
        s = self.state
        if not _addressed_to(msg, s.config.sysid, COMPONENT_ID):
            return []
        s.denied_writes += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_SET_CURRENT":
            return [s.server.mission_current(), statustext("Mission set current denied: not the owner", WARNING)]
        return [mavlink2.MAVLink_mission_ack_message(*src, mavlink2.MAV_MISSION_DENIED, msg.mission_type)]

    # -- the clock -----------------------------------------------------------------------------

    def start(self, now_s: float) -> None:
        """Simulated time 0 is wall time `now_s`; the first beat is due at once."""
        self.wall0_s = self.telemetry.next_beat_s = now_s
        self._sync_mission()

    def tick(self, now_s: float) -> list[Outgoing]:
        """The simulation steps due at wall time `now_s` (at most MAX_STEPS_PER_WAKE), the 1 Hz beat,
        the mission upload's timers and the paced parameter list -> what to send."""
        s, c = self.state, self.config
        target_steps = int(c.speedup * (now_s - self.wall0_s) / s.dt_s)
        # How far behind the wall clock it woke (simulated s): what a loaded machine costs.
        self.max_lag_s = max(self.max_lag_s, (target_steps - s.steps - 1) * s.dt_s)
        for _ in range(min(target_steps - s.steps, MAX_STEPS_PER_WAKE)):
            self._step()
        self._emit([Reply(msg) for msg in self.telemetry.beat(now_s)])
        partner = s.server.transfer_source
        self._emit(answers(s.server.poll(now_s), partner))
        self._emit(self.params.poll(now_s))
        return self._flush()

    def next_tick_s(self) -> float:
        """The wall time `tick` is next due: the next simulation step, beat or parameter answer."""
        s = self.state
        due = min(self.wall0_s + (s.steps + 1) * s.dt_s / self.config.speedup, self.telemetry.next_beat_s)
        param_due = self.params.next_due_s
        return due if param_due is None else min(due, param_due)

    def step(self) -> list[Outgoing]:
        """One simulation step of 1 / sim_rate_hz simulated seconds -> what to send."""
        self._step()
        return self._flush()

    # -- flying --------------------------------------------------------------------------------

    def _sync_mission(self) -> None:
        s = self.state
        if s.server.version == self._mission_version:
            return
        self._mission_version = s.server.version
        targets = mission_targets(list(s.server.items), s.home)
        seq, old = s.server.current_seq, s.flight.targets
        if s.server.keep_current and len(targets) <= seq < len(old):
            # ArduPlane: an upload shorter than the current index changes nothing it flies (it ends that item first)
            targets += old[len(targets) : seq + 1]
        s.flight.set_targets(targets)

    def _update_plan(self) -> None:
        """What to fly whenever the mission or its current item changed (Flight.update_plan)."""
        s = self.state
        self._sync_mission()
        orbit = s.flight.update_plan(self._mission_version, s.server.current_seq)
        if orbit is not None:
            lat, lon = s.home.xy_m_to_latlon(orbit.x_m, -orbit.y_m)
            self._emit([Reply(statustext(f"loitering at {lat:.6f},{lon:.6f} r={orbit.radius_m:.0f}m"))])

    def _reached(self, reached: tuple[int, bool] | None) -> None:
        if reached is not None:
            server = self.state.server
            seq, waypoint = reached
            self._emit([Reply(mavlink2.MAVLink_mission_item_reached_message(seq))])
            if waypoint:
                server.current_seq = seq + 1
            self._emit([Reply(server.mission_current())])

    def _step_life(self) -> None:
        """One step with the autopilot life (the module docstring, "Flight by mode")."""
        s = self.state
        f, mode = s.flight, s.mode
        self._sync_mission()
        s.steps += 1
        if f.phase == "rollout":  # whatever the mode: it rolls to a stop, then disarms
            if f.step_rollout():
                self.commands.disarm()
                self._emit([Reply(statustext("Land complete"))])
                self._emit(self.commands.life_heartbeat())
        elif not s.armed or (f.on_ground and mode not in ("AUTO", "TAKEOFF")):
            f.step_still()
        elif mode == "AUTO":
            self._step_auto()
        elif mode == "TAKEOFF":
            if f.step_takeoff(s.config.altitude_m):
                self.commands.set_mode("LOITER")
                self._emit(self.commands.life_heartbeat())
        elif mode == "MANUAL":
            f.step_straight()
        else:  # RTL, LOITER, GUIDED: the orbit taken when the mode began
            if f.orbit is None or f.orbit.seq is not None:
                f.hold_orbit(*((0.0, 0.0) if mode == "RTL" else (f.state.x_m, f.state.y_m)))
            f.step(s.server.current_seq)

    def _step_auto(self) -> None:
        s = self.state
        f, seq = s.flight, s.server.current_seq
        target = f.targets[seq] if seq < len(f.targets) else None
        command = None if target is None else target.command
        if command == MAV_CMD_NAV_TAKEOFF:
            if f.step_takeoff(target.z_m, target.param1):
                self._reached((seq, True))
        elif f.on_ground:
            f.step_still()  # AUTO on the ground flies nothing but a takeoff
        elif command == MAV_CMD_NAV_LAND:
            if f.step_land(target):
                self._reached((seq, True))
        else:
            self._update_plan()
            self._reached(f.step(seq))

    def _step(self) -> None:
        s = self.state
        if s.life:
            self._step_life()
        else:
            self._update_plan()
            s.steps += 1
            self._reached(s.flight.step(s.server.current_seq))
        f = s.flight
        if s.fence.check(f.state.x_m, f.state.y_m, f.on_ground, s.time_boot_ms()):
            self._emit([Reply(statustext("Fence breached", mavlink2.MAV_SEVERITY_CRITICAL))])
        self._emit([Reply(msg) for msg in self.telemetry.streams()])
