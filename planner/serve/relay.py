"""The frames on `planner serve`'s links: every frame a vehicle sends is recorded and forwarded to the
watching ground stations (--out); the frames of those go to the vehicle they are for.

Used by the daemon's stage loop and by the lifecycles before and after it (planner.serve.lives).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

from mission_io.link import Link, mavlink2, target_of
from mission_io.recorder import Recorder
from planner.serve.fleet import Fleet, FleetVehicle
from planner.serve.log import FrameRecorder

__all__ = ["Relay"]

Message = mavlink2.MAVLink_message


class Relay:
    """The vehicle links (`fleet`) and the ground stations' (`gcs`), their frames recorded."""

    def __init__(
        self,
        fleet: Fleet,
        frame_recorder: FrameRecorder,
        recorder: Recorder,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.fleet = fleet
        self.now = now  # the loop's clock (the daemon's: own vehicles' paced time, or wall time)
        self.frame_recorder = frame_recorder
        self.recorder = recorder
        self.gcs: list[Link] = []
        self.heard_any = False  # a vehicle answered (a frame from the sysid it was told apart by)

    def open_gcs(self, url: str) -> None:
        """A watching ground station (--out): it sees every frame the vehicles send."""
        self.gcs.append(self.frame_recorder.open_link(url, "gcs"))

    def links(self) -> list[Link]:
        return [*self.fleet.links, *self.gcs]

    def frames_rejected(self) -> int:
        return sum(sum(link.rejected.values()) for link in self.links())

    def wait(self, timeout_s: float) -> float:
        """Wait at most timeout_s for frames, then read the loop's clock: every frame sent before
        that time is in the sockets for `frames` (own vehicles answer before their clock moves on)."""
        self.fleet.select(timeout_s, also=self.gcs)
        return self.now()

    def frames(self) -> Iterator[tuple[FleetVehicle | None, Message]]:
        """Each frame from a vehicle link, once it is received (`received`); then pass on the
        ground stations' frames."""
        for v, _link, msg in self.fleet.poll():
            self.received(v, msg)
            yield v, msg
        self.pump_gcs()

    def received(self, v: FleetVehicle | None, msg: Message) -> None:
        """Every frame received from a vehicle link: logged, forwarded to the ground stations (--out)."""
        raw = bytes(msg.get_msgbuf())
        self.frame_recorder.record(msg, "rx", v.name if v else "unknown", raw)
        for gcs in self.gcs:
            gcs.send_raw(raw, target_system=0)  # a watching ground station sees everything
        if v is not None and msg.get_srcSystem() == v.sysid:
            self.heard_any = True
            if msg.get_type() == "GLOBAL_POSITION_INT":
                self.recorder.record_location(v.sysid, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, time.time_ns())

    def pump_gcs(self) -> None:
        """Frames from a watching ground station (--out) go to the vehicle they are for."""
        for gcs in self.gcs:
            for msg in gcs.poll():
                raw = bytes(msg.get_msgbuf())
                self.frame_recorder.record(msg, "rx", "gcs", raw)
                target = target_of(msg)
                for link in {id(v.link): v.link for v in self.fleet.vehicles if target in (0, v.sysid)}.values():
                    link.send_raw(raw, target_system=target)
