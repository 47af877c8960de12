"""Serve's mission transfers, one vehicle at a time: sans-IO bookkeeping around `mission_io.client`.

Each vehicle has one `Uplink`: at most one transfer running and the next upload queued behind it
(an upload holds its MISSION_COUNT back by itself until the vehicle's own timeout is waited out
after a cancelled one). With `upload_verify` a mission is read back while the vehicle flies it:
MAVLink items carry no transfer id, so a late duplicate on a lossy link can splice two missions,
and a read-back that finds one makes the scheduler re-plan that vehicle. A read-back still running
when the next mission is ready is dropped, not waited for.

`Uplinks` is fed the time and the vehicles' messages and returns what to do, in the order it
happened: `Send` (frames for one vehicle) and the scheduler's actions for the transfers that
ended. It never touches a socket or a clock.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace

from decsmu_base.text import plural
from mission_io.client import DownloadTransfer, MissionClient, MissionTransfer
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, same_mission
from mission_io.protocol import DEFAULT_ITEM_TIMEOUT_S
from planner.config import PlannerConfig
from planner.serve.actions import Action, Record, SetCurrent, Upload
from planner.serve.scheduler import Scheduler

__all__ = ["Send", "Uplink", "Uplinks", "item_timeouts_s"]


Message = mavlink2.MAVLink_message


def _normal(item: MissionItem) -> MissionItem:
    """An item as compared after a read-back: the _INT frames as their float twins (ArduPilot
    returns frame 3 for an uploaded 6)."""
    return replace(item, frame=_FLOAT_FRAME.get(item.frame, item.frame))


_FLOAT_FRAME = {
    mavlink2.MAV_FRAME_GLOBAL_INT: mavlink2.MAV_FRAME_GLOBAL,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
}


def item_timeouts_s(cfg: PlannerConfig, cell_wall_s: float) -> tuple[float, float]:
    """The mission protocol's item timeout (own vehicles, every other vehicle): serve's own vehicles
    run their protocol timers at the speed-up (half a cell of flight, 50 ms to the spec's 1.5 s),
    everyone else on the wall clock (the spec's 1.5 s); `upload_item_timeout_s` sets both."""
    own_s = cfg.upload_item_timeout_s or min(DEFAULT_ITEM_TIMEOUT_S, max(0.05, 0.5 * cell_wall_s))
    return own_s, cfg.upload_item_timeout_s or DEFAULT_ITEM_TIMEOUT_S


@dataclass(frozen=True)
class Send:
    """Frames for vehicle `index`, in order."""

    index: int
    messages: list[Message]


class Uplink:
    """One vehicle's mission client: at most one transfer at a time, the next upload queued."""

    def __init__(self, client: MissionClient) -> None:
        self.client = client
        self.transfer: MissionTransfer | None = None
        self.current: Upload | None = None  # the upload the running transfer carries
        self.queued: Upload | None = None  # the next one, not started
        self.verifying: list | None = None  # the items the running download must find
        self.setting_current: list | None = None  # a set-current runs (keeps_current vehicles); then verify these
        self.sent_paths = array("i")  # col, row, col, row, ...: the new cells of each mission sent


class Uplinks:
    """Every vehicle's `Uplink` (index order) and what their transfers tell `scheduler`."""

    def __init__(
        self, scheduler: Scheduler, clients: Sequence[MissionClient], *, verify: bool, horizon_steps: int
    ) -> None:
        self.scheduler = scheduler
        self.verify = verify
        self.horizon_steps = horizon_steps
        self._uplinks = [Uplink(client) for client in clients]
        self.uploads_verified = 0  # read back after the upload and found exactly as sent
        self.missions_mismatched = 0  # read back and found different (spliced): re-planned and replaced
        self.verifies_skipped = 0  # read-backs dropped because the next mission was ready first
        self.uploads_superseded = 0  # uploads cancelled for a newer one (the vehicle was lost meanwhile)

    def __iter__(self) -> Iterator[Uplink]:
        return iter(self._uplinks)

    def __getitem__(self, index: int) -> Uplink:
        return self._uplinks[index]

    def queue(self, upload: Upload) -> None:
        """The next mission for its vehicle: replaces one queued and not started; the next poll
        starts it, and cancels a read-back or an older upload still running (see poll)."""
        self._uplinks[upload.index].queued = upload

    def paths(self) -> list[list[tuple[int, int]]]:
        """The waypoints each vehicle was sent, in order."""
        return [list(zip(up.sent_paths[0::2], up.sent_paths[1::2])) for up in self._uplinks]

    def poll(self, now_s: float) -> list[Send | Action]:
        """Start what is queued, time out what is late."""
        out: list[Send | Action] = []
        for index, up in enumerate(self._uplinks):
            if up.verifying is not None and up.queued is not None and up.transfer is not None:
                # The next mission replaces the one being read back: it must not wait for the check
                # (dropped, not cancelled: a cancel would hold the next upload for the vehicle's timeout).
                assert isinstance(up.transfer, DownloadTransfer)
                out.append(Send(index, up.transfer.drop(now_s)))
                up.transfer = up.verifying = None
                self.verifies_skipped += 1
                out.append(self._verify_record(index, "skipped"))
            elif up.current is not None and up.queued is not None:
                # A newer plan while an upload runs: the scheduler has given the old one up (the
                # vehicle was lost and rejoined), so its result must not be told against the new
                # plan. Cancelled (the client then waits out the vehicle before the next count).
                assert up.transfer is not None
                out.append(Send(index, up.transfer.cancel(now_s)))
                self.scheduler.transfer_abandoned(up.transfer.retries)
                out.append(
                    Record(
                        "/planner/upload_superseded",
                        {
                            "sysid": up.client.target_system,
                            "stage": up.current.stage,
                            "retries": up.transfer.retries,
                        },
                        "decsmu.Upload",
                    )
                )
                up.transfer = up.current = None
                self.uploads_superseded += 1
            if up.transfer is None and up.queued is not None:
                up.current, up.queued = up.queued, None
                up.transfer = up.client.begin_upload(up.current.items)
                out.append(Send(index, up.transfer.start(now_s)))
            if up.transfer is not None:
                out.append(Send(index, up.transfer.poll(now_s)))
                out += self._finish(index, now_s)
        return out

    def handle(self, index: int, msg: Message, now_s: float) -> list[Send | Action]:
        """A message from vehicle `index`, for its running transfer."""
        up = self._uplinks[index]
        if up.transfer is None:
            return []
        return [Send(index, up.transfer.handle(msg, now_s)), *self._finish(index, now_s)]

    def cancel(self, now_s: float) -> list[Send]:
        """Cancel every transfer still running: the vehicle keeps the mission it holds."""
        return [Send(i, up.transfer.cancel(now_s)) for i, up in enumerate(self._uplinks) if up.transfer is not None]

    def _finish(self, index: int, now_s: float) -> list[Send | Action]:
        up = self._uplinks[index]
        transfer = up.transfer
        if transfer is None or not transfer.done:
            return []
        up.transfer = None
        if up.verifying is not None:
            return self._verified(index, up, transfer, now_s)
        if up.setting_current is not None:
            items, up.setting_current = up.setting_current, None
            self.scheduler.current_confirmed(index)
            if transfer.error is not None:
                return self.scheduler.mission_mismatch(
                    index, now_s, f"its current item was not confirmed: {transfer.error}"
                )
            return self._begin_verify(index, up, items, now_s)
        upload, up.current = up.current, None
        assert upload is not None
        error = None if transfer.error is None else str(transfer.error)
        pending = self.scheduler.vehicles[index].pending
        if error is None and pending is not None:
            up.sent_paths.extend(x for cell in pending.cells[-self.horizon_steps :] for x in cell)
        out: list[Send | Action] = list(
            self.scheduler.upload_finished(
                index, now_s, retries=transfer.retries, error=error, verified_by_download=transfer.verified_by_download
            )
        )
        v = self.scheduler.vehicles[index]
        if error is None and v.awaiting_current is not None:
            # A vehicle that keeps its current index over an upload (ArduPilot): the mission was
            # renumbered, so set the item it must fly to, until MISSION_CURRENT says so.
            out = [a for a in out if not isinstance(a, SetCurrent)]
            up.setting_current = upload.items
            up.transfer = up.client.begin_set_current(v.awaiting_current + v.seq_offset)
            out.append(Send(index, up.transfer.start(now_s)))
            return out
        if error is None and not transfer.verified_by_download:
            out += self._begin_verify(index, up, upload.items, now_s)
        return out

    def _begin_verify(self, index: int, up: Uplink, items: list, now_s: float) -> list[Send | Action]:
        """Read it back while the vehicle flies it: a mission spliced by a late duplicate on a
        lossy link (MAVLink items carry no transfer id) is caught and replaced."""
        if not self.verify:
            return []
        up.verifying = items
        up.transfer = up.client.begin_download()
        return [Send(index, up.transfer.start(now_s))]

    def _verified(self, index: int, up: Uplink, download: MissionTransfer, now_s: float) -> list[Action]:
        items, up.verifying = up.verifying, None
        if download.error is not None:
            return [self._verify_record(index, "unread")]  # a lossy link: the ACK said it holds it
        held = download.items
        if self.scheduler.vehicles[index].seq_offset:  # item 0 is the vehicle's home: its own, not ours
            held, items = held[1:], items[1:]
        if same_mission([_normal(i) for i in held], [_normal(i) for i in items]):
            self.uploads_verified += 1
            return [self._verify_record(index, "verified")]
        self.missions_mismatched += 1
        why = f"holds {plural(len(held), 'item')} unlike the {len(items)} sent"
        differ = [(h, i) for h, i in zip(held, items) if not _normal(h).same_as(_normal(i))]
        if differ and len(held) == len(items):
            h, i = differ[0]
            why += f"; item {i.seq}: held {h}, sent {i}"
        return [self._verify_record(index, "mismatched"), *self.scheduler.mission_mismatch(index, now_s, why)]

    def _verify_record(self, index: int, result: str) -> Record:
        """`/planner/verify`: how a read-back ended (verified, mismatched, unread, skipped), for replay's counts."""
        return Record(
            "/planner/verify", {"sysid": self._uplinks[index].client.target_system, "result": result}, "decsmu.Event"
        )
