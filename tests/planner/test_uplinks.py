"""Serve's transfer bookkeeping without sockets: Uplinks against a MissionServer vehicle over an
in-memory MAVLink wire, time driven by the now_s values passed in."""

from types import SimpleNamespace

from decsmu_base.georef import Georef
from mission_io.client import MissionClient
from mission_io.link import mavlink2
from mission_io.missions import path_to_items, same_mission
from mission_io.server import MissionServer
from planner.serve.scheduler import Record, Say, Upload
from planner.serve.uplinks import Send, Uplinks
from testing.wire import Wire

GEO = Georef(21.829324, -158.366117, 800.0, 120.0)
CELLS_A = [(10, 10), (11, 11), (12, 12)]
A = path_to_items(CELLS_A, GEO)
B = path_to_items([(20, 20), (21, 21), (22, 22), (23, 23)], GEO)
GCS = Wire(255, 190, 1, 1)
VEHICLE = Wire(1, 1, 255, 190)


class Scheduler:
    """What Uplinks asks of the scheduler: the pending plan's cells, told when a transfer ends."""

    def __init__(self, cells):
        self.vehicles = [SimpleNamespace(pending=SimpleNamespace(cells=cells), awaiting_current=None, seq_offset=0)]
        self.finished, self.mismatched, self.abandoned = [], [], []

    def transfer_abandoned(self, retries):
        self.abandoned.append(retries)

    def upload_finished(self, index, now_s, **outcome):
        self.finished.append(outcome)
        self.vehicles[index].pending = None
        return [Say("uploaded")]

    def mission_mismatch(self, index, now_s, why):
        self.mismatched.append(why)
        return [Say(why)]


def uplinks(verify=True, cells=CELLS_A):
    link = SimpleNamespace(source_system=255, codec=SimpleNamespace(srcComponent=190))
    scheduler = Scheduler(cells)
    return Uplinks(scheduler, [MissionClient(link, 1)], verify=verify, horizon_steps=2), scheduler


def run(ups, server, now, *, until, dt=0.05, tamper=None, lost=(), max_s=60.0):
    """Poll and exchange with the vehicle until `until(now)` -> (actions, frames sent, time);
    frames of the types in `lost` do not reach it."""
    actions, sent = [], []
    while not until(now):
        assert now < max_s, "the transfers never ended"
        out, now = ups.poll(now), round(now + dt, 6)
        while out:
            item = out.pop(0)
            if not isinstance(item, Send):
                actions.append(item)
                continue
            for msg in GCS(item.messages):
                sent.append(msg)
                if msg.get_type() in lost:
                    continue
                for reply in VEHICLE(server.handle(msg, now)):
                    if tamper is not None:
                        tamper(server)
                    out += ups.handle(0, reply, now)
    return actions, sent, now


def idle(ups):
    return lambda _now: all(up.transfer is None and up.queued is None and up.current is None for up in ups)


def test_an_upload_is_read_back_and_counted_verified():
    ups, scheduler = uplinks()
    server = MissionServer(1, 1)
    ups.queue(Upload(0, 1, A))
    actions, sent, _ = run(ups, server, 0.0, until=idle(ups))
    assert same_mission(server.items, A)
    assert scheduler.finished == [{"retries": 0, "error": None, "verified_by_download": False}]
    # the read-back's outcome is logged for replay's counts
    assert actions == [Say("uploaded"), Record("/planner/verify", {"sysid": 1, "result": "verified"}, "decsmu.Event")]
    assert "MISSION_REQUEST_LIST" in [m.get_type() for m in sent]  # the read-back
    assert ups.uploads_verified == 1 and ups.missions_mismatched == 0
    assert ups.paths() == [CELLS_A[-2:]]  # the plan's last horizon_steps cells: the new ones


def test_without_verify_nothing_is_read_back():
    ups, _ = uplinks(verify=False)
    ups.queue(Upload(0, 1, A))
    _, sent, _ = run(ups, MissionServer(1, 1), 0.0, until=idle(ups))
    assert "MISSION_REQUEST_LIST" not in [m.get_type() for m in sent]
    assert ups.uploads_verified == 0


def test_a_vehicle_found_holding_another_mission_is_a_mismatch_for_the_scheduler():
    ups, scheduler = uplinks()
    server = MissionServer(1, 1)
    ups.queue(Upload(0, 1, A))

    def splice(server):  # the vehicle holds something else by the time it is asked
        if server.items and len(server.items) == len(A):
            server.items = tuple(B)

    actions, _, _ = run(ups, server, 0.0, until=idle(ups), tamper=splice)
    assert ups.missions_mismatched == 1 and ups.uploads_verified == 0
    assert scheduler.mismatched == [f"holds 4 items unlike the {len(A)} sent"]
    assert actions[-1] == Say(scheduler.mismatched[0])


def test_the_next_mission_drops_a_running_read_back_with_a_cancel_not_a_wait():
    ups, scheduler = uplinks()
    server = MissionServer(1, 1)
    ups.queue(Upload(0, 1, A))
    run(ups, server, 0.0, until=lambda _now: ups[0].verifying is not None, lost={"MISSION_REQUEST_LIST"})
    scheduler.vehicles[0].pending = SimpleNamespace(cells=[(20, 20), (23, 23)])
    ups.queue(Upload(0, 2, B))
    [cancel, skipped, *start] = ups.poll(1.0)
    assert skipped == Record("/planner/verify", {"sysid": 1, "result": "skipped"}, "decsmu.Event")
    assert cancel.index == 0 and [(m.get_type(), m.type) for m in cancel.messages] == [
        ("MISSION_ACK", mavlink2.MAV_MISSION_OPERATION_CANCELLED)
    ]
    assert ups.verifies_skipped == 1 and ups[0].verifying is None
    assert [m.get_type() for m in start[0].messages] == ["MISSION_COUNT"]  # the next upload at once


def test_cancel_ends_every_running_transfer():
    ups, _ = uplinks()
    ups.queue(Upload(0, 1, A))
    ups.poll(0.0)
    [send] = ups.cancel(0.1)
    assert [(m.get_type(), m.type) for m in send.messages] == [
        ("MISSION_ACK", mavlink2.MAV_MISSION_OPERATION_CANCELLED)
    ]


def test_a_newer_plan_cancels_an_older_upload_still_running_and_is_told_alone():
    """A vehicle lost during an upload and heard again is re-planned (the scheduler has dropped the
    old plan): the old transfer is cancelled, its result is never told against the new plan, and
    the vehicle ends holding the new mission."""
    ups, scheduler = uplinks(cells=[(20, 20), (23, 23)])
    server = MissionServer(1, 1)
    ups.queue(Upload(0, 1, A))
    run(ups, server, 0.0, until=lambda now: now >= 0.1, lost={"MISSION_ITEM_INT"})  # A's items lost
    assert ups[0].current is not None and ups[0].transfer is not None
    ups.queue(Upload(0, 2, B))
    [cancel, *_] = ups.poll(0.2)
    assert [(m.get_type(), m.type) for m in cancel.messages] == [
        ("MISSION_ACK", mavlink2.MAV_MISSION_OPERATION_CANCELLED)
    ]
    for msg in GCS(cancel.messages):
        server.handle(msg, 0.2)
    run(ups, server, 0.25, until=idle(ups))
    assert ups.uploads_superseded == 1 and scheduler.abandoned == [0]  # its retries still counted (none yet)
    assert len(scheduler.finished) == 1 and scheduler.finished[0]["error"] is None  # B's, once
    assert same_mission(server.items, B)
    assert ups.uploads_verified == 1 and ups.missions_mismatched == 0
