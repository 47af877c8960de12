"""The ground side (mission_io.client) against mavlink.io "Mission Protocol", rule by rule, and
client against server through a seeded lossy wire.

Real MAVLink 2 bytes through in-memory wires (no sockets); time is driven by the now_s values
passed in, never by sleeping (the one blocking-helper test runs on a fake link at 50 ms timeouts).
"""

import random
import socket
import time

import pytest

from decsmu_base.georef import Georef
from mission_io.client import ClearTransfer, DownloadTransfer, MissionClient, TransferSettings, UploadTransfer
from mission_io.link import mavlink2, new_codec
from mission_io.missions import path_to_items, same_mission
from mission_io.protocol import (
    MissionProtocolError,
    MissionTimeoutError,
    MissionUploadError,
    MissionVerifyError,
)
from mission_io.server import MissionServer
from testing.wire import Wire

M = mavlink2
GEO = Georef(21.829324, -158.366117, 800.0, 120.0)
OLD = path_to_items([(1, 1), (2, 2)], GEO)
A = path_to_items([(10, 10), (11, 11), (12, 12)], GEO)
B = path_to_items([(20, 20), (21, 21), (22, 22)], GEO)  # same length as A
C = path_to_items([(30, 30), (31, 31), (32, 32), (33, 33), (34, 34)], GEO)  # longer
S = TransferSettings(255, 190, 1, 1)  # the spec's 1500 ms and 5 retries


GCS = Wire(255, 190, 1, 1)
OTHER_GCS = Wire(254, 190, 1, 1)
VEHICLE = Wire(1, 1, 255, 190)
VEHICLE_TO_OTHER = Wire(1, 1, 254, 190)
OTHER_VEHICLE = Wire(2, 1, 255, 190)


def req(seq, mission_type=0, legacy=False):
    if legacy:
        return M.MAVLink_mission_request_message(255, 190, seq, mission_type)
    return M.MAVLink_mission_request_int_message(255, 190, seq, mission_type)


def vack(result, mission_type=0):
    return M.MAVLink_mission_ack_message(255, 190, result, mission_type)


def feed(transfer, *msgs, now=0.0, wire=VEHICLE):
    """Vehicle messages into the transfer -> what it sends, decoded at the vehicle."""
    out = []
    for msg in wire(list(msgs)):
        out.extend(transfer.handle(msg, now))
    return GCS(out)


def kinds(msgs):
    return [m.get_type() for m in msgs]


same = same_mission  # as mission_io compares a read-back


def run_until_done(transfer, now, step):
    """Poll a transfer that hears nothing until it ends -> (messages it sent, time it ended)."""
    sent = []
    while not transfer.done:
        now = round(now + step, 6)
        sent.extend(GCS(transfer.poll(now)))
    return sent, now


def server_with(items):
    server = MissionServer(1, 1)
    if items:
        exchange(UploadTransfer(items, S), server)
        assert same(server.items, items)
    return server


def exchange(transfer, server, now=0.0, *, to_vehicle=None, to_ground=None, dt=0.05, max_s=200.0, log=None):
    """Run a transfer against the server; `to_vehicle(msg)` / `to_ground(msg)` -> False drops a message."""
    up = GCS(transfer.start(now))
    while not transfer.done and now < max_s:
        if log is not None:
            log.extend(up)
        replies = []
        for msg in up:
            if to_vehicle is None or to_vehicle(msg):
                replies.extend(server.handle(msg, now))
        replies.extend(server.poll(now))
        up = []
        for msg in VEHICLE(replies):
            if to_ground is None or to_ground(msg):
                up.extend(transfer.handle(msg, now))
        now = round(now + dt, 6)
        up = GCS(up + transfer.poll(now))
    if log is not None:
        log.extend(up)
    for msg in up:  # what the last step sent still reaches the vehicle
        if to_vehicle is None or to_vehicle(msg):
            server.handle(msg, now)
    return now


def no_acks(msg):
    return msg.get_type() != "MISSION_ACK"


class StubLink:
    """What MissionClient needs of a Link to build transfers."""

    source_system = 255
    codec = new_codec(255, 190)


# -- upload ------------------------------------------------------------------------------------


def test_upload_sends_the_count_answers_each_request_and_succeeds_on_the_final_ack():
    t = UploadTransfer(A, S)
    [n] = GCS(t.start(0.0))
    assert (n.get_type(), n.count, n.mission_type, n.target_system, n.target_component) == ("MISSION_COUNT", 3, 0, 1, 1)
    for seq in range(3):
        [it] = feed(t, req(seq))
        assert it.get_type() == "MISSION_ITEM_INT" and it.seq == seq and (it.x, it.y) == (A[seq].x, A[seq].y)
    assert not t.done
    assert feed(t, vack(M.MAV_MISSION_ACCEPTED)) == []
    assert t.done and t.error is None and t.retries == 0 and not t.verified_by_download
    assert t.ready_at_s == 0.0


def test_upload_renumbers_items_from_zero():
    t = UploadTransfer(A[1:], S)
    t.start(0.0)
    [it] = feed(t, req(0))
    assert it.seq == 0 and it.x == A[1].x


def test_upload_of_count_zero_succeeds_on_its_ack():
    t = UploadTransfer([], S)
    [n] = GCS(t.start(0.0))
    assert n.count == 0
    feed(t, vack(M.MAV_MISSION_ACCEPTED))
    assert t.done and t.error is None


def test_upload_legacy_request_gets_the_int_item():
    # mavlink/mavlink#1389 deprecates MISSION_ITEM: a GCS answers a legacy request with MISSION_ITEM_INT
    t = UploadTransfer(A, S)
    t.start(0.0)
    [it] = feed(t, req(0, legacy=True))
    assert it.get_type() == "MISSION_ITEM_INT" and it.x == A[0].x


def test_upload_against_the_server_replaces_its_mission():
    server = server_with(OLD)
    t = UploadTransfer(C, S)
    exchange(t, server)
    assert t.error is None and same(server.items, C)


# -- no splicing ---------------------------------------------------------------------------------


def test_no_splicing_the_first_request_answered_must_be_seq_zero():
    t = UploadTransfer(A, S)
    t.start(0.0)
    assert feed(t, req(1)) == [] and feed(t, req(2)) == []
    assert [m.seq for m in feed(t, req(0))] == [0]


def test_no_splicing_a_request_beyond_highest_answered_plus_one_is_stale():
    t = UploadTransfer(C, S)
    t.start(0.0)
    feed(t, req(0))
    assert feed(t, req(2)) == []
    assert [m.seq for m in feed(t, req(1))] == [1]
    assert feed(t, req(4)) == []
    assert t.highest_sent == 1


def test_no_splicing_repeated_requests_are_answered_again_without_restarting_the_timer():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), now=0.1)
    feed(t, req(1), now=0.2)
    assert [m.seq for m in feed(t, req(0), now=1.0)] == [0]  # the vehicle lost item 0 and asks again
    assert [m.seq for m in feed(t, req(1), now=1.1)] == [1]
    assert [m.seq for m in GCS(t.poll(1.7))] == [1]  # the timer runs from the last progress (0.2 s)


def test_no_splicing_requests_from_another_sysid_another_mission_type_or_out_of_range_are_ignored():
    t = UploadTransfer(A, S)
    t.start(0.0)
    assert feed(t, req(0), wire=OTHER_VEHICLE) == []
    assert feed(t, req(0, mission_type=M.MAV_MISSION_TYPE_FENCE)) == []
    assert feed(t, req(0, mission_type=M.MAV_MISSION_TYPE_RALLY)) == []
    assert feed(t, req(3)) == [] and feed(t, req(65535)) == []
    assert feed(t, M.MAVLink_mission_request_int_message(77, 190, 0, 0)) == []  # addressed to another GCS
    assert t.highest_sent == -1


def test_no_splicing_stale_request_from_an_earlier_transfer_is_never_answered_with_the_new_missions_item():
    # Transfer 1 (A) gave up while the vehicle was at seq 2; transfer 2 (B) starts.
    first = UploadTransfer(A, S)
    first.start(0.0)
    feed(first, req(0), req(1), req(2))
    run_until_done(first, 0.0, 0.5)
    second = UploadTransfer(B, S)
    second.start(20.0)
    assert feed(second, req(2), now=20.1) == []  # the vehicle's open transfer 1 asks for seq 2
    assert feed(second, req(1), now=20.2) == []
    [it] = feed(second, req(0), now=20.3)
    assert (it.seq, it.x) == (0, B[0].x)
    assert feed(second, req(2), now=20.4) == []


def test_no_splicing_requests_before_a_held_back_count_are_ignored():
    t = UploadTransfer(A, S, not_before_s=5.0)
    assert t.start(0.0) == [] and t.waiting and not t.started
    assert feed(t, req(0), now=1.0) == [] and feed(t, vack(M.MAV_MISSION_ACCEPTED), now=1.0) == []
    assert not t.done


def test_no_splicing_restart_with_a_same_length_mission_after_a_lost_cancel():
    server = server_with(OLD)
    first = UploadTransfer(A, S)
    items_heard = []

    def lose_after_two_items(msg):  # the vehicle hears the count and two items, then nothing (no cancel)
        if msg.get_type() == "MISSION_ITEM_INT":
            items_heard.append(msg.seq)
        return msg.get_type() == "MISSION_COUNT" or (msg.get_type() == "MISSION_ITEM_INT" and len(items_heard) <= 2)

    now = exchange(first, server, to_vehicle=lose_after_two_items, max_s=5.0)
    assert not first.done and server.receiving
    second = UploadTransfer(B, S)  # started at once (not waiting): this vehicle restarts on a count
    exchange(second, server, now)
    assert second.error is None and same(server.items, B)


def test_no_splicing_restart_with_a_longer_mission_after_a_lost_cancel():
    server = server_with(OLD)
    first = UploadTransfer(A, S)
    now = exchange(first, server, to_vehicle=lambda m: m.get_type() != "MISSION_ITEM_INT" or m.seq < 2, max_s=5.0)
    assert server.receiving
    second = UploadTransfer(C, S)
    exchange(second, server, now)
    assert second.error is None and same(server.items, C)


# -- results ------------------------------------------------------------------------------------


def test_result_an_accepted_before_the_last_item_went_out_is_stale():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, vack(M.MAV_MISSION_ACCEPTED))
    feed(t, req(0), req(1))
    feed(t, vack(M.MAV_MISSION_ACCEPTED))
    assert not t.done
    feed(t, req(2), vack(M.MAV_MISSION_ACCEPTED))
    assert t.done and t.error is None


@pytest.mark.parametrize(
    "result",
    [
        M.MAV_MISSION_DENIED,
        M.MAV_MISSION_NO_SPACE,
        M.MAV_MISSION_UNSUPPORTED,
        M.MAV_MISSION_OPERATION_CANCELLED,
        M.MAV_MISSION_ERROR,
    ],
)
def test_result_an_error_ack_ends_the_upload_with_its_result(result):
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), now=0.1)
    assert feed(t, vack(result), now=0.2) == []  # the vehicle ended it: no cancel needed
    assert t.done and isinstance(t.error, MissionUploadError) and t.error.result == result
    assert t.error.result_name in str(t.error) and t.cancelled_at_s is None
    # DENIED: the vehicle is busy with another transfer; wait out its timeout before trying again.
    assert t.ready_at_s == pytest.approx(0.2 + (9.0 if result == M.MAV_MISSION_DENIED else 0.0))


def test_an_out_of_sequence_ack_ends_the_upload_only_if_the_vehicle_stops_asking():
    # ArduPlane asked for item 0 twice; our second answer came when it wanted item 1: it sent
    # MISSION_ACK(INVALID_SEQUENCE) and went on asking (measured at speed-up 40).
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), now=0.1)
    assert feed(t, vack(M.MAV_MISSION_INVALID_SEQUENCE), now=0.11) == [] and not t.done
    feed(t, req(1), now=0.12)
    assert not t.done
    feed(t, req(2), vack(M.MAV_MISSION_ACCEPTED), now=0.13)
    assert t.done and t.error is None
    silent = UploadTransfer(A, S)
    silent.start(0.0)
    feed(silent, req(0), vack(M.MAV_MISSION_INVALID_SEQUENCE), now=0.1)
    assert silent.poll(0.1 + S.item_timeout_s / 2) == [] and not silent.done
    assert silent.poll(0.1 + S.item_timeout_s) == []  # nothing asked since: it ended the upload
    assert silent.done and silent.error.result == M.MAV_MISSION_INVALID_SEQUENCE


def test_result_acks_from_another_sysid_or_mission_type_are_ignored():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, vack(M.MAV_MISSION_DENIED), wire=OTHER_VEHICLE)
    feed(t, vack(M.MAV_MISSION_DENIED, M.MAV_MISSION_TYPE_FENCE))
    assert not t.done


# -- timeouts and retries ------------------------------------------------------------------------


def test_timeouts_re_send_the_step_after_item_timeout_and_retries_count_every_re_send():
    t = UploadTransfer(A, S)
    t.start(0.0)
    assert t.poll(1.49) == []
    assert kinds(GCS(t.poll(1.5))) == ["MISSION_COUNT"] and t.retries == 1
    feed(t, req(0), now=2.0)  # progress: the step's retries start afresh, the count goes on
    for k in range(5):
        assert t.poll(2.0 + 1.5 * k + 1.49) == []
        [again] = GCS(t.poll(2.0 + 1.5 * (k + 1)))
        assert again.get_type() == "MISSION_ITEM_INT" and again.seq == 0
    assert t.retries == 6 and not t.done
    feed(t, req(1), req(2), vack(M.MAV_MISSION_ACCEPTED), now=10.0)
    assert t.done and t.error is None and t.retries == 6


def test_timeouts_follow_the_callers_settings():
    t = UploadTransfer(A, TransferSettings(255, 190, 1, 1, item_timeout_s=0.25, retries=2))
    t.start(0.0)
    sent, end = run_until_done(t, 0.0, 0.05)
    assert kinds(sent) == ["MISSION_COUNT", "MISSION_COUNT", "MISSION_ACK"] and end == pytest.approx(0.75)
    assert t.retries == 2 and isinstance(t.error, MissionTimeoutError)
    assert t.ready_at_s == pytest.approx(0.75 + 0.25 * 3)


def test_timeouts_give_up_with_operation_cancelled_then_timeout_error():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), req(1), now=0.5)
    sent, end = run_until_done(t, 0.5, 0.25)
    assert kinds(sent) == ["MISSION_ITEM_INT"] * 5 + ["MISSION_ACK"] and all(m.seq == 1 for m in sent[:5])
    cancel = sent[-1]
    assert cancel.type == M.MAV_MISSION_OPERATION_CANCELLED and (cancel.target_system, cancel.mission_type) == (1, 0)
    assert isinstance(t.error, MissionTimeoutError) and isinstance(t.error, TimeoutError)
    assert end == pytest.approx(0.5 + 6 * 1.5) and t.cancelled_at_s == end == t.finished_at_s
    assert t.ready_at_s == pytest.approx(end + 1.5 * 6)  # the vehicle's own timeout, waited out
    assert t.poll(end + 100) == [] and feed(t, req(2), now=end + 1) == []  # done is done


def test_timeouts_vehicle_timeout_is_a_setting():
    settings = TransferSettings(255, 190, 1, 1, 1.5, 5, vehicle_timeout_s=20.0)
    assert S.vehicle_timeout_s == 9.0 and settings.vehicle_timeout_s == 20.0
    t = UploadTransfer(A, settings)
    t.start(0.0)
    run_until_done(t, 0.0, 0.5)
    assert t.ready_at_s == pytest.approx(t.cancelled_at_s + 20.0)


# -- cancel ---------------------------------------------------------------------------------------


def test_cancel_by_the_caller_sends_operation_cancelled():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0))
    [cancel] = GCS(t.cancel(3.0))
    assert cancel.get_type() == "MISSION_ACK" and cancel.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert t.done and isinstance(t.error, MissionProtocolError) and t.cancelled_at_s == 3.0
    assert t.ready_at_s == pytest.approx(12.0) and t.cancel(4.0) == []


def test_a_dropped_download_ends_with_operation_cancelled_and_holds_nothing_back():
    """`drop` (serve's read-back overtaken by the next mission): the ACK that ends the vehicle's
    side, and no wait for the vehicle's timeout before the next upload, unlike `cancel`."""
    t = DownloadTransfer(S)
    t.start(0.0)
    [cancel] = GCS(t.drop(2.0))
    assert cancel.get_type() == "MISSION_ACK" and cancel.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert t.done and isinstance(t.error, MissionProtocolError) and t.cancelled_at_s is None
    assert t.ready_at_s == 2.0 and t.drop(3.0) == []
    unstarted = DownloadTransfer(S, not_before_s=10.0)
    unstarted.start(0.0)
    assert unstarted.drop(1.0) == [] and unstarted.done


def test_cancel_of_a_transfer_that_never_sent_anything_sends_nothing():
    t = UploadTransfer(A, S, not_before_s=10.0)
    t.start(0.0)
    assert t.cancel(1.0) == [] and t.done and t.ready_at_s == 1.0


def test_cancel_reaches_the_server_which_goes_idle_at_once():
    server = server_with(OLD)
    t = UploadTransfer(A, S)
    now = exchange(t, server, to_vehicle=lambda m: m.get_type() != "MISSION_ITEM_INT" or m.seq < 1, max_s=3.0)
    assert server.receiving
    for msg in GCS(t.cancel(now)):
        server.handle(msg, now)
    assert not server.receiving and same(server.items, OLD)


# -- wait out the vehicle's timeout -----------------------------------------------------------------


def test_wait_out_the_next_upload_holds_its_count_back_until_ready_at():
    client = MissionClient(StubLink(), 1)
    first = client.begin_upload(A)
    first.start(0.0)
    _, end = run_until_done(first, 0.0, 0.5)
    assert client.ready_at_s == pytest.approx(end + 9.0) == first.ready_at_s
    second = client.begin_upload(B)
    assert second.not_before_s == client.ready_at_s
    assert second.start(end + 1.0) == [] and second.waiting
    assert feed(second, req(0), now=end + 2.0) == []  # the old transfer's request: nothing of B goes out
    assert second.poll(client.ready_at_s - 0.01) == []
    [n] = GCS(second.poll(client.ready_at_s))
    assert n.get_type() == "MISSION_COUNT" and second.started_s == client.ready_at_s
    assert second.poll(client.ready_at_s + 1.49) == []  # its own timer starts with the count


def test_wait_out_is_not_needed_after_a_success_or_a_refusal():
    client = MissionClient(StubLink(), 1)
    ok = client.begin_upload(A)
    ok.start(0.0)
    feed(ok, req(0), req(1), req(2), vack(M.MAV_MISSION_ACCEPTED), now=1.0)
    refused = client.begin_upload(A)
    assert refused.not_before_s == 1.0
    refused.start(2.0)
    feed(refused, vack(M.MAV_MISSION_NO_SPACE), now=2.0)
    assert client.ready_at_s == 2.0
    busy = client.begin_upload(A)
    busy.start(3.0)
    feed(busy, vack(M.MAV_MISSION_DENIED), now=3.0)
    assert client.ready_at_s == 12.0


def test_wait_out_settle_s_pauses_after_every_upload_for_links_that_hold_messages_back():
    client = MissionClient(StubLink(), 1, settle_s=0.6)
    ok = client.begin_upload(A)
    ok.start(0.0)
    feed(ok, req(0), req(1), req(2), vack(M.MAV_MISSION_ACCEPTED), now=1.0)
    assert ok.ready_at_s == client.ready_at_s == pytest.approx(1.6)
    late = client.begin_upload(B)
    assert late.start(1.0) == [] and kinds(GCS(late.poll(1.6))) == ["MISSION_COUNT"]
    for msg in GCS(late.cancel(2.0)):
        assert msg.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert client.ready_at_s == pytest.approx(2.0 + 9.0)  # the vehicle's timeout is the longer wait


class LoopLink:
    """A Link stand-in for the blocking helpers: an in-process MissionServer behind real MAVLink bytes."""

    source_system = 255

    def __init__(self, server):
        self.codec = new_codec(255, 190)
        self.server = server
        self.deaf = False
        self.sent = []
        self.inbox = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # never readable: select just waits

    def fileno(self):
        return self._sock.fileno()

    def send(self, msg):
        now = time.monotonic()
        self.sent.append((now, msg))
        if not self.deaf:
            for got in GCS([msg]):
                self.inbox.extend(VEHICLE(self.server.handle(got, now)))

    def poll(self):
        self.inbox.extend(VEHICLE(self.server.poll(time.monotonic())))
        out, self.inbox = self.inbox, []
        return out

    def close(self):
        self._sock.close()


def test_wait_out_blocking_upload_waits_by_itself():
    server = MissionServer(1, 1, item_timeout_s=0.05, retries=2)
    link = LoopLink(server)
    seen = []
    client = MissionClient(link, 1, item_timeout_s=0.05, retries=2, on_message=seen.append)
    try:
        link.deaf = True
        with pytest.raises(MissionTimeoutError):
            client.upload(A)
        cancelled_at, cancel = link.sent[-1]
        assert cancel.get_type() == "MISSION_ACK" and cancel.type == M.MAV_MISSION_OPERATION_CANCELLED
        assert client.ready_at_s == pytest.approx(cancelled_at + 0.15)
        link.deaf = False
        ready_at, first_count_at = client.ready_at_s, len(link.sent)
        transfer = client.upload(B)
        count_at, count = link.sent[first_count_at]
        assert count.get_type() == "MISSION_COUNT" and count_at >= ready_at
        assert transfer.error is None and same(server.items, B) and "MISSION_ACK" in kinds(seen)
    finally:
        link.close()


# -- the final ACK lost -----------------------------------------------------------------------------


def test_lost_final_ack_vehicle_holds_the_mission_success_by_download():
    server = server_with(OLD)
    t = UploadTransfer(A, S)
    log = []
    exchange(t, server, to_ground=no_acks, log=log)
    assert t.done and t.error is None and t.verified_by_download and same(server.items, A)
    assert t.retries >= 5
    sent = kinds(log)
    assert "MISSION_REQUEST_LIST" in sent and sent.count("MISSION_REQUEST_INT") == 3
    assert log[-1].get_type() == "MISSION_ACK" and log[-1].type == M.MAV_MISSION_ACCEPTED  # the download's end
    assert t.ready_at_s == t.finished_at_s


def test_lost_final_ack_vehicle_does_not_hold_the_mission_verify_error():
    server = server_with(OLD)
    t = UploadTransfer(A, S)
    log = []

    def last_item_lost(msg):
        return not (msg.get_type() == "MISSION_ITEM_INT" and msg.seq == 2)

    exchange(t, server, to_vehicle=last_item_lost, to_ground=no_acks, log=log)
    assert isinstance(t.error, MissionVerifyError) and not t.verified_by_download
    assert same(server.items, OLD)
    end = [(m.get_type(), m.type) for m in log[-2:]]
    assert end == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED), ("MISSION_ACK", M.MAV_MISSION_OPERATION_CANCELLED)]
    assert not server.receiving  # the cancel closed the vehicle's half-done upload
    assert t.ready_at_s == pytest.approx(t.finished_at_s + 9.0)


def test_lost_final_ack_a_late_accept_during_the_read_back_is_success():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), req(1), req(2), now=0.0)
    for k in range(1, 6):
        [again] = GCS(t.poll(1.5 * k))
        assert again.seq == 2
    [rl] = GCS(t.poll(9.0))
    assert rl.get_type() == "MISSION_REQUEST_LIST" and t.verifying
    [r0] = feed(t, M.MAVLink_mission_count_message(255, 190, 3, 0), now=9.1)
    assert r0.get_type() == "MISSION_REQUEST_INT" and r0.seq == 0
    [cancel] = feed(t, vack(M.MAV_MISSION_ACCEPTED), now=9.2)
    assert cancel.type == M.MAV_MISSION_OPERATION_CANCELLED  # the download it abandons
    assert t.done and t.error is None and not t.verified_by_download


def test_lost_final_ack_read_back_with_its_own_retries_then_timeout():
    t = UploadTransfer(A, S)
    t.start(0.0)
    feed(t, req(0), req(1), req(2), now=0.0)
    sent, end = run_until_done(t, 0.0, 0.25)
    # read_attempts (3) downloads, one after the other, each cancelled after its own 5 retries
    assert kinds(sent) == ["MISSION_ITEM_INT"] * 5 + (["MISSION_REQUEST_LIST"] * 6 + ["MISSION_ACK"]) * 3
    assert all(m.type == M.MAV_MISSION_OPERATION_CANCELLED for m in sent if m.get_type() == "MISSION_ACK")
    assert isinstance(t.error, MissionTimeoutError) and t.retries == 5 + 3 * 5 and t.cancelled_at_s == end
    assert "3 read-backs timed out (5 retries of 250 ms each)" in str(t.error)
    assert end == pytest.approx(6 * 1.5 + 3 * 6 * 0.25)  # the read-backs step at read_timeout_s (0.25 s)


def test_lost_final_ack_a_read_back_that_timed_out_is_started_again_and_settles_it():
    server = server_with(OLD)
    t = UploadTransfer(A, S)
    log = []
    lost = {"items": 0}

    def first_read_back_lost(msg):  # the final ACK, and every item of the first read-back
        if msg.get_type() == "MISSION_ACK":
            return False
        if msg.get_type() == "MISSION_ITEM_INT" and t.read_attempts == 1:
            lost["items"] += 1
            return False
        return True

    exchange(t, server, to_ground=first_read_back_lost, log=log)
    assert t.done and t.error is None and t.verified_by_download and t.read_attempts == 2
    assert lost["items"] == 6 and kinds(log).count("MISSION_REQUEST_LIST") == 2
    assert same(server.items, A)


def test_lost_final_ack_of_an_empty_mission_is_verified_by_a_count_of_zero():
    server = server_with(OLD)
    t = UploadTransfer([], S)
    exchange(t, server, to_ground=no_acks)
    assert t.error is None and t.verified_by_download and server.items == ()


# -- download --------------------------------------------------------------------------------------


def test_download_requests_each_item_in_order_ignores_duplicates_and_ends_with_ack():
    server = server_with(A)
    d = DownloadTransfer(S)
    [rl] = GCS(d.start(0.0))
    assert rl.get_type() == "MISSION_REQUEST_LIST" and rl.mission_type == 0
    [n] = VEHICLE(server.handle(rl, 0.0))
    [r0] = feed(d, n)
    assert (r0.get_type(), r0.seq) == ("MISSION_REQUEST_INT", 0)
    items = [
        VEHICLE(server.handle(GCS([M.MAVLink_mission_request_int_message(1, 1, s, 0)])[0], 0.0))[0] for s in range(3)
    ]
    assert [m.seq for m in feed(d, items[0])] == [1]
    assert feed(d, items[0]) == [] and feed(d, items[2]) == []  # duplicate, out of order: ignored
    assert feed(d, n) == []  # a stale count after the first
    assert [m.seq for m in feed(d, items[1])] == [2]
    [end] = feed(d, items[2])
    assert end.get_type() == "MISSION_ACK" and end.type == M.MAV_MISSION_ACCEPTED
    assert d.done and d.error is None and same(d.items, A)


def test_download_of_count_zero_is_done_at_once_with_ack():
    d = DownloadTransfer(S)
    d.start(0.0)
    [end] = feed(d, M.MAVLink_mission_count_message(255, 190, 0, 0))
    assert end.type == M.MAV_MISSION_ACCEPTED and d.done and d.items == [] and d.error is None


def test_download_ignores_counts_of_other_mission_types_and_stale_counts():
    d = DownloadTransfer(S)
    d.start(0.0)
    assert feed(d, M.MAVLink_mission_count_message(255, 190, 4, M.MAV_MISSION_TYPE_FENCE)) == []
    [r0] = feed(d, M.MAVLink_mission_count_message(255, 190, 2, 0))
    assert r0.seq == 0 and d.count == 2
    assert feed(d, M.MAVLink_mission_count_message(255, 190, 7, 0)) == [] and d.count == 2


def test_download_through_loss_and_duplicates():
    server = server_with(C)
    rng = random.Random(5)
    d = DownloadTransfer(S)
    exchange(d, server, to_vehicle=lambda m: rng.random() > 0.3, to_ground=lambda m: rng.random() > 0.3)
    assert d.error is None and same(d.items, C)


def test_download_error_ack_ends_it_and_giving_up_cancels():
    d = DownloadTransfer(S)
    d.start(0.0)
    feed(d, vack(M.MAV_MISSION_DENIED))
    assert isinstance(d.error, MissionUploadError) and d.error.result == M.MAV_MISSION_DENIED
    d = DownloadTransfer(S)
    d.start(0.0)
    feed(d, M.MAVLink_mission_count_message(255, 190, 2, 0))
    sent, _ = run_until_done(d, 0.0, 0.5)
    assert kinds(sent) == ["MISSION_REQUEST_INT"] * 5 + ["MISSION_ACK"] and d.retries == 5
    assert sent[-1].type == M.MAV_MISSION_OPERATION_CANCELLED and isinstance(d.error, MissionTimeoutError)


# -- clear ----------------------------------------------------------------------------------------


def test_clear_ends_on_the_ack_and_a_timeout_sends_no_cancel():
    server = server_with(A)
    c = ClearTransfer(S)
    exchange(c, server)
    assert c.error is None and server.items == ()
    c = ClearTransfer(S)
    c.start(0.0)
    sent, _ = run_until_done(c, 0.0, 0.5)
    assert kinds(sent) == ["MISSION_CLEAR_ALL"] * 5 and isinstance(c.error, MissionTimeoutError)
    c = ClearTransfer(S)
    c.start(0.0)
    feed(c, vack(M.MAV_MISSION_ERROR))
    assert isinstance(c.error, MissionUploadError) and c.error.result == M.MAV_MISSION_ERROR


# -- a second ground station -------------------------------------------------------------------------


def test_second_ground_station_is_denied_while_ours_runs_and_ours_completes():
    server = server_with(OLD)
    ours = UploadTransfer(A, S)
    theirs = UploadTransfer(B, TransferSettings(254, 190, 1, 1))
    for msg in GCS(ours.start(0.0)):
        [r0] = VEHICLE(server.handle(msg, 0.0))
    for msg in OTHER_GCS(theirs.start(0.1)):
        for reply in VEHICLE_TO_OTHER(server.handle(msg, 0.1)):
            theirs.handle(reply, 0.1)
    assert isinstance(theirs.error, MissionUploadError) and theirs.error.result == M.MAV_MISSION_DENIED
    assert theirs.ready_at_s == pytest.approx(0.1 + 9.0)
    up = GCS(ours.handle(r0, 0.2))
    for _ in range(10):
        replies = VEHICLE([reply for msg in up for reply in server.handle(msg, 0.3)])
        up = GCS([out for reply in replies for out in ours.handle(reply, 0.3)])
    assert ours.error is None and same(server.items, A)


# -- randomized: client against server through a lossy wire ----------------------------------------------


class LossyWire(Wire):
    """Drops, duplicates and holds back (by 1 to `max_delay` ticks, delivered after that tick's fresh
    messages) at random, and is dead during outages (`down_until`), as a radio out of range."""

    def __init__(self, rng, *ids, drop=0.3, dup=0.3, reorder=0.3, max_delay=1):
        super().__init__(*ids)
        self.rng, self.drop, self.dup, self.reorder, self.max_delay = rng, drop, dup, reorder, max_delay
        self.held = {}  # tick -> messages
        self.tick = 0
        self.down_until = -1.0

    def send(self, msgs, now):
        self.tick += 1
        fresh = []
        for msg in self(msgs):
            if now < self.down_until or self.rng.random() < self.drop:
                continue
            for _ in range(2 if self.rng.random() < self.dup else 1):
                if self.rng.random() < self.reorder:
                    self.held.setdefault(self.tick + self.rng.randint(1, self.max_delay), []).append(msg)
                else:
                    fresh.append(msg)
        return fresh + self.held.pop(self.tick, [])


def lossy_session(seed, uploads=60, dt=0.05, max_delay=1, settle_s=0.0):
    """Many uploads of different missions, client against server, through two lossy wires.

    Checks on the way: every commit on the vehicle is exactly one whole uploaded mission (never
    a mix), and every success of the client means the vehicle holds exactly those items.
    Returns the outcomes ('ok', 'verified', or the error's class name).
    """
    rng = random.Random(seed)
    up_wire = LossyWire(rng, 255, 190, 1, 1, max_delay=max_delay)
    down_wire = LossyWire(rng, 1, 1, 255, 190, max_delay=max_delay)
    server = MissionServer(1, 1)
    client = MissionClient(StubLink(), 1, settle_s=settle_s)
    uploaded, outcomes = [], []
    now, version = 0.0, server.version
    for _ in range(uploads):
        n = rng.randint(2, 6)  # often the same length as the previous one
        items = path_to_items([(rng.randrange(90), rng.randrange(90)) for _ in range(n)], GEO)
        uploaded.append(items)
        transfer = client.begin_upload(items)  # waits out the vehicle by itself after a failure
        up = transfer.start(now)
        while not transfer.done:
            if rng.random() < 0.004:  # an outage of one direction or both, 1 to 12 s
                for wire in rng.choice([(up_wire,), (down_wire,), (up_wire, down_wire)]):
                    wire.down_until = now + rng.uniform(1.0, 12.0)
            replies = []
            for msg in up_wire.send(up, now):
                replies.extend(server.handle(msg, now))
            replies.extend(server.poll(now))
            if server.version != version:  # a commit: exactly one whole uploaded mission, never a mix
                version = server.version
                assert any(same(server.items, m) for m in uploaded), f"seed {seed}: a spliced mission"
            up = []
            for msg in down_wire.send(replies, now):
                up.extend(transfer.handle(msg, now))
            now = round(now + dt, 6)
            up.extend(transfer.poll(now))
            assert now < 100_000
        if transfer.error is None:
            assert same(server.items, transfer.items), f"seed {seed}: success, but the vehicle holds another mission"
        outcomes.append(
            "verified"
            if transfer.verified_by_download
            else "ok"
            if transfer.error is None
            else type(transfer.error).__name__
        )
    return outcomes


def test_randomized_lossy_wire_never_mixes_missions_and_success_means_the_vehicle_holds_them():
    outcomes = []
    for seed in range(8):
        outcomes += lossy_session(seed)
    # The sessions went through every path: plain success, success by read-back, failures.
    assert outcomes.count("ok") > len(outcomes) // 2
    assert "verified" in outcomes and "MissionTimeoutError" in outcomes, sorted(set(outcomes))


def test_against_a_model_of_mavsdks_receiver_success_means_it_holds_the_mission():
    """testing.mavsdk_model (MAVSDK 4.1's MissionRawServer as measured): at 10 % loss each way
    every upload completes; at 30 % an OK always means the vehicle holds the mission, and no
    read-back runs out while it does (read_attempts); what fails is the vehicle giving up."""
    from collections import Counter

    from testing.mavsdk_model import upload_once

    items = path_to_items([(10 + i, 10 + i % 3) for i in range(10)], GEO)
    settings = TransferSettings(255, 190, 1, 1, item_timeout_s=0.6)
    for loss, uploads in ((0.1, 100), (0.3, 150)):
        rng = random.Random(7)
        kinds = Counter(upload_once(items, settings, rng, loss)[0] for _ in range(uploads))  # asserts OK => held
        if loss == 0.1:
            assert kinds == {"ok": uploads}, kinds
        else:
            assert kinds["ok"] >= 0.85 * uploads and kinds["client gave up"] <= 2 and kinds["read-back"] <= 1, kinds
